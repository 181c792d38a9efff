"""``skyherd bridge``: the safety layer between the controller and the robots.

Command batch in, one velocity per robot out, through each robot's own transport. Every command
is saturated to the bridge's limits; a watchdog gives a robot zero velocity when no fresh
command has arrived for ``--timeout`` (default 200 ms) and repeats the zero while it stays
stale; an e-stop (``skyherd estop``) stops every robot until released, across restarts: the sources
holding it are kept in a latch file (``--estop-latch``), read before the first command. Batches older than the
timeout on arrival, stamped more than 0.25 s in the future (the camera's and this host's clocks
must agree that well: chrony/NTP does), unknown robot ids and non-finite values are dropped and
counted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from typing import Protocol

from skyherd.protocol.keys import Keys, estop_of
from skyherd.protocol.messages import CommandAck, CommandBatch, EStop, VelocityCommand
from skyherd.sim.scenario import load

from .core.safety import scale_into_limits
from .telemetry import Telemetry, log_ack
from .runtime import (Publisher, Runtime, add_common_args, log, serve, setup_logging, write_atomically,
                      zenoh_config)

WATCHDOG_HZ: float = 50.0
FUTURE_SKEW_S: float = 0.25  # a batch stamped further ahead than this is refused (clock skew allowance)
STALE_REPEAT_S: float = 0.1  # while stale, the zero is re-sent this often (a lost zero is not final)


class RobotTransport(Protocol):
    """How a velocity reaches one robot (Zenoh here; serial, ROS, ... for other robots)."""

    def send(self, cmd: VelocityCommand) -> None: ...


class ZenohTransport:
    """One Zenoh key per robot: ``skyherd/<fleet>/robot/<id>/cmd``."""

    def __init__(self, rt: Runtime):
        self.rt = rt
        self._pubs: dict[int, Publisher] = {}

    def send(self, cmd: VelocityCommand) -> None:
        pub = self._pubs.get(cmd.robot)
        if pub is None:
            pub = self._pubs[cmd.robot] = self.rt.publisher(self.rt.keys.robot_cmd(cmd.robot), VelocityCommand)
        pub.put(cmd)


def read_latch(path: str) -> set[str]:
    """The sources holding the e-stop when the last bridge stopped. A latch that cannot be
    read holds the stop (as the operator's): a bridge must not start moving robots because its
    memory of an e-stop is damaged."""
    try:
        with open(path) as f:
            holding = json.load(f)["holding"]
        if not (isinstance(holding, list) and all(isinstance(h, str) and 0 < len(h) <= 64 for h in holding)):
            raise ValueError("'holding' must be a list of source names")
        return set(holding)
    except FileNotFoundError:
        return set()
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.error("bridge: e-stop latch %s unreadable (%s): e-stop ENGAGED as the operator's; "
                  "`skyherd estop --release` releases it", path, exc)
        return {"operator"}


def write_latch(path: str, holding: set[str]) -> None:
    write_atomically(path, json.dumps({"holding": sorted(holding), "stamp_ns": time.time_ns()}).encode())


ESTOP_DETAIL = "e-stop engaged ("
MAX_ESTOP_SOURCES = 32  # names of up to 64 characters: the list stays well inside a health detail


def estop_detail(holding: set[str]) -> str:
    """The bridge's health detail while the e-stop is engaged; :func:`estop_holders` reads it."""
    return f"{ESTOP_DETAIL}{', '.join(sorted(holding))})"


def estop_holders(detail: str) -> set[str]:
    """The sources holding the e-stop, from a bridge's health detail (empty: not engaged)."""
    if not detail.startswith(ESTOP_DETAIL):
        return set()
    return set(detail[len(ESTOP_DETAIL):].split(")", 1)[0].split(", "))


def default_latch(fleet: str) -> str:
    state = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return os.path.join(state, "skyherd", f"estop-{fleet}.json")


class BridgeService:
    name = "bridge"

    def __init__(self, rt: Runtime, robot_ids: list[int], v_max: float, omega_max: float, timeout_s: float = 0.2,
                 transport: RobotTransport | None = None, wheels: tuple[float, float] | None = None,
                 latch: str | None = None):
        if not (v_max > 0 and omega_max > 0 and timeout_s > 0):
            raise ValueError("v_max, omega_max and timeout_s must be > 0")
        if wheels is not None and not (wheels[0] > 0 and wheels[1] > 0):
            raise ValueError("wheels must be (wheel_base_m, wheel_max_mps), both > 0")
        self.wheels = wheels  # a differential drive: |v| + |omega| base / 2 <= wheel_max
        self.rt = rt
        self.robots = set(robot_ids)
        self.v_max, self.omega_max, self.timeout_s = v_max, omega_max, timeout_s
        self.transport = transport or ZenohTransport(rt)
        self.estops: set[str] = set()  # sources holding the e-stop; engaged while any does
        self.latch = latch  # where the e-stop state outlives this process (None: it does not)
        if latch is not None:
            self.estops = read_latch(latch)
            if self.estops:
                log.warning("bridge: e-stop LATCHED from %s: held by %s until released", latch,
                            ", ".join(sorted(self.estops)))
        self._fresh_at = {rid: -math.inf for rid in self.robots}  # monotonic time of the last fresh command
        self._zero_sent_at = {rid: -math.inf for rid in self.robots}
        self._lock = threading.Lock()
        self._ack = rt.publisher(rt.keys.acks, CommandAck)
        rt.subscribe(rt.keys.commands, CommandBatch, self.on_batch)
        rt.subscribe(rt.keys.estop_all, EStop, self.on_estop)

    def _zero(self, rid: int, reason: str) -> None:
        self.transport.send(VelocityCommand(robot=rid, v=0.0, omega=0.0, issued_ns=time.time_ns(), reason=reason))
        self._zero_sent_at[rid] = time.monotonic()

    def on_batch(self, batch: CommandBatch, key: str) -> None:
        # Accepted now: the latency ends here, so only the decoding before it counts as compute.
        now_ns = time.time_ns()
        decode_ns = time.perf_counter_ns() - self.rt.arrived_ns()
        age_s = (now_ns - batch.header.stamp_ns) * 1e-9
        with self._lock:
            if self.estop_engaged:
                self.rt.counters["estopped"] += 1
                return
            if age_s < -FUTURE_SKEW_S:
                # Never stale, so never timed out: a batch from the future would hold its command
                # until the watchdog saw no fresher one (issue 11 M5: accepted 30/30 at v_max).
                self.rt.reject(key, f"batch for frame {batch.header.seq} is stamped {-age_s:.3f} s in the future "
                                    f"(clocks more than {FUTURE_SKEW_S * 1e3:.0f} ms apart?)", "future_batch")
                return
            if age_s > self.timeout_s:
                self.rt.reject(key, f"batch for frame {batch.header.seq} is {age_s * 1e3:.0f} ms old "
                                    f"(timeout {self.timeout_s * 1e3:.0f} ms)", "stale_batch")
                return
            now = time.monotonic()
            sent = 0
            for rid, v, w in zip(batch.ids, batch.v, batch.omega):
                if rid not in self.robots:
                    self.rt.reject(key, f"unknown robot id {rid}", "unknown_robot")
                    continue
                if not (math.isfinite(v) and math.isfinite(w)):
                    self.rt.reject(key, f"non-finite command for robot {rid}", "invalid")
                    self._zero(rid, "invalid command")
                    continue
                v, w = self.limit(v, w)
                self.transport.send(VelocityCommand(robot=rid, v=v, omega=w, issued_ns=time.time_ns(),
                                                    header=batch.header))
                self._fresh_at[rid] = now
                sent += 1
            hdr = batch.header
            hdr.compute_ns += decode_ns
            ack = CommandAck(header=hdr, accepted_ns=now_ns, robots=sent)
            self._ack.put(ack)
            if self.rt.telemetry.wants(hdr.seq):
                self.rt.telemetry.submit(log_ack, ack)

    def limit(self, v: float, w: float) -> tuple[float, float]:
        return scale_into_limits(v, w, self.v_max, self.omega_max, self.wheels)

    @property
    def estop_engaged(self) -> bool:
        return bool(self.estops)

    def on_estop(self, msg: EStop, key: str) -> None:
        """Each source engages and releases its own stop: the drone adapter releasing its hold
        does not release an operator's. The source and the action are the key's
        (``bridge/estop/<source>/<engage|release>``, which the router's ACL binds to
        certificates); a payload that says otherwise is refused, not believed."""
        parsed = estop_of(key)
        if parsed is None:
            self.rt.reject(key, "not an e-stop key (bridge/estop/<source>/<engage|release>)")
            return
        source, engage = parsed
        if msg.engaged != engage or (msg.source and msg.source != source):
            self.rt.reject(key, f"e-stop payload (engaged={msg.engaged}, source={msg.source!r}) contradicts its key")
            return
        with self._lock:
            if msg.engaged and source not in self.estops and len(self.estops) >= MAX_ESTOP_SOURCES:
                # Robots are held already; a 33rd name would only grow the latch and push the
                # holders out of the health detail, where `skyherd estop` looks for its own.
                self.rt.reject(key, f"e-stop already held by {MAX_ESTOP_SOURCES} sources, the most there may be",
                               "estop_sources_full")
                return
            changed = (source in self.estops) != msg.engaged
            if msg.engaged:
                self.estops.add(source)
                for rid in self.robots:
                    self._zero(rid, f"e-stop ({source})")
                    self._fresh_at[rid] = -math.inf
            else:
                self.estops.discard(source)
            holding = sorted(self.estops)
            if changed and self.latch is not None:
                write_latch(self.latch, self.estops)  # before anyone is told it changed
        if changed:
            log.warning("bridge: e-stop %s by %s%s", "ENGAGED" if msg.engaged else "released", source,
                        f"; still held by {', '.join(holding)}" if holding and not msg.engaged else "")
            self.rt.counters["estop_engaged" if msg.engaged else "estop_released"] += 1
            self.watchdog()  # detail and state now, and a report at once: `skyherd estop` waits for it
            self.rt.report_now()

    def watchdog(self) -> int:
        """One watchdog pass: zero every stale robot (re-sent every STALE_REPEAT_S while stale).
        Returns how many robots are stale."""
        now = time.monotonic()
        stale = 0
        with self._lock:
            for rid in self.robots:
                if now - self._fresh_at[rid] > self.timeout_s:
                    stale += 1
                    if now - self._zero_sent_at[rid] >= STALE_REPEAT_S:
                        if self._zero_sent_at[rid] < self._fresh_at[rid]:
                            self.rt.counters["watchdog_stops"] += 1  # a transition, not a repeat
                        self._zero(rid, "e-stop" if self.estop_engaged else "watchdog: no fresh command")
            self.rt.degraded = self.estop_engaged or stale > 0
            self.rt.detail = (estop_detail(self.estops) if self.estop_engaged
                              else f"{stale} robot(s) without fresh commands" if stale else "")
        return stale

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / WATCHDOG_HZ
        while not stop.wait(period):
            self.watchdog()
        with self._lock:  # leaving: stop the robots rather than let them coast
            for rid in self.robots:
                self._zero(rid, "bridge shutting down")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd bridge", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--timeout", type=float, default=0.2, metavar="S",
                        help="watchdog: zero a robot after this long without a fresh command (default 0.2 s)")
    parser.add_argument("--v-max", type=float, default=None, help="speed limit, m/s (default: the scenario's)")
    parser.add_argument("--omega-max", type=float, default=None, help="turn-rate limit, rad/s (default: the scenario's)")
    parser.add_argument("--estop-latch", default=None, metavar="FILE",
                        help="where the e-stop state survives a restart (default $XDG_STATE_HOME/skyherd/"
                             "estop-FLEET.json, i.e. ~/.local/state/...; 'none': it does not)")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    sc = load(args.scenario)
    n = len(sc.robots.poses) if sc.robots.poses is not None else sc.robots.random.count

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args("bridge", args)
        with Runtime("bridge", Keys(args.fleet), zenoh_config(args), telemetry=telemetry) as rt:
            r = sc.robots
            wheels = (r.wheel_base_m, r.wheel_max_mps) if r.wheel_base_m is not None else None
            latch = args.estop_latch or default_latch(args.fleet)
            BridgeService(rt, list(range(n)), args.v_max or sc.controller.v_max_mps,
                          args.omega_max or sc.controller.omega_max_rps, args.timeout, wheels=wheels,
                          latch=None if latch == "none" else latch).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
