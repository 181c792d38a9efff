"""``skyherd health-watch``: restarts a service that is running but no longer reports.

supervisord restarts a process that exits. A process that hangs (a deadlock, a SIGSTOP, a
stuck driver call) keeps its pid and its RUNNING state forever: ``skyherd status`` said
"alive" for ~10 s, then NO, and nothing happened. Every service reports its health once a
second; this process, supervised with the others, listens to those reports and, when a
service that supervisord says is RUNNING has been silent for ``--silent-s`` while others still
report (so it is the service, not the network or the router), kills it (SIGKILL to its process
group, which works on a stopped process too). supervisord then starts it again as it would
after a crash. The robots are at zero meanwhile: the bridge's watchdog sees no fresh commands
(or, for a frozen bridge, the fleet's own firmware timeout).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from skyherd.protocol.keys import Keys, service_role, status_service_of
from skyherd.protocol.messages import ServiceHealth

from .runtime import Runtime, add_common_args, log, serve, setup_logging, zenoh_config

WATCHED_EXCEPT = frozenset({"vehicle", "viewer", "health-watch"})  # no Zenoh health of their own


class HealthWatch:
    """Decides, from health arrival times and supervisord's table, whom to restart."""

    def __init__(self, silent_s: float = 5.0, grace_s: float = 15.0):
        self.silent_after_s, self.grace_s = silent_s, grace_s
        self.heard: dict[str, float] = {}  # service -> monotonic time of its last report
        self._lock = threading.Lock()

    def on_health(self, msg: ServiceHealth, key: str = "") -> None:
        if key and status_service_of(key) != msg.service:
            return  # a report for another service than its key names: forged, not a sign of life
        with self._lock:
            self.heard[msg.service] = time.monotonic()

    def silence(self, name: str, now: float) -> float:
        with self._lock:
            return now - self.heard.get(name, -float("inf"))

    def forget(self, name: str) -> None:
        """A restarted service starts its silence afresh (after the grace period)."""
        with self._lock:
            self.heard.pop(name, None)

    def frozen(self, procs: list[dict], now: float | None = None) -> list[dict]:
        """The supervised processes to restart: RUNNING for longer than the grace period, silent
        for ``silent_after_s`` while some other service was heard within it."""
        now = time.monotonic() if now is None else now
        with self._lock:
            heard = dict(self.heard)
        someone_fresh = any(now - t < self.silent_after_s for t in heard.values())
        out = []
        for p in procs:
            name = p["name"]
            if service_role(name)[0] in WATCHED_EXCEPT or p.get("statename") != "RUNNING":
                continue
            if p["now"] - p["start"] < self.grace_s:  # just (re)started: give it time to report
                continue
            last = heard.get(name, -float("inf"))
            if now - last >= self.silent_after_s and someone_fresh:
                out.append(p)
        return out


def watch(rt: Runtime, run_dir: Path, stop: threading.Event, silent_s: float, grace_s: float) -> None:
    import os
    import signal

    from skyherd.deploy.supervisor import RunDir, processes

    run = RunDir(run_dir)
    hw = HealthWatch(silent_s, grace_s)
    rt.subscribe(rt.keys.status_all, ServiceHealth, hw.on_health)
    while not stop.wait(1.0):
        try:
            procs = processes(run)
        except OSError:
            continue  # supervisord busy or going down
        now = time.monotonic()
        for p in hw.frozen(procs, now):
            log.warning("health-watch: %s (pid %s) RUNNING but silent for %.0f s: killing it for supervisord to "
                        "restart", p["name"], p["pid"], min(hw.silence(p["name"], now), 1e9))
            try:
                os.killpg(os.getpgid(p["pid"]), signal.SIGKILL)
            except (ProcessLookupError, PermissionError) as exc:
                log.warning("health-watch: could not kill %s: %s", p["name"], exc)
                continue
            rt.counters["restarts"] += 1
            hw.forget(p["name"])


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd health-watch", description=__doc__.splitlines()[0])
    add_common_args(parser, scenario=False)
    parser.add_argument("--run-dir", required=True, help="the stack's run dir (its supervisord socket)")
    parser.add_argument("--silent-s", type=float, default=5.0, help="restart after this long without a report")
    parser.add_argument("--grace-s", type=float, default=15.0, help="never within this long of a (re)start")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)

    def run(stop: threading.Event) -> None:
        with Runtime("health-watch", Keys(args.fleet), zenoh_config(args)) as rt:
            watch(rt, Path(args.run_dir).resolve(), stop, args.silent_s, args.grace_s)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
