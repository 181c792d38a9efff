"""``skyherd bench robustness``: a live stack under bad input and lost services, in figures.

The stack runs under the supervisor (``skyherd up``, every service its own process, restarts and
the health watch on), fig5 at 3x speed, no drone. Two matrices:

* **malformed input**: every kind of bad payload the hardening work found (garbage, untagged,
  the wrong type, 20 MB, v = 1e308 past the bridge, a batch from the future, a frame numbered
  far ahead, targets that would hold every frame, an 8 MiB e-stop source) on every key it could
  reach, plus garbage on 20 000 distinct robot keys; then: handler exceptions (the services'
  ``errors``), payloads refused, each service's RSS growth, log growth, and whether the
  formation still converges.
* **loss**: for the camera, the controller and the bridge, a kill (SIGKILL) and a freeze
  (SIGSTOP), and the router killed. Each case first hands the controller a new target so the
  robots are moving, then: time from the loss to every robot at zero (the fleet's own reported
  speeds), to commands flowing again (the bridge's acks), to the formation reached again.

Targets (issue 11): 0 handler exceptions, every robot at zero within 200 ms of any control loss,
the formation reached again within 15 s.
"""

from __future__ import annotations

import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from skyherd.protocol.keys import Keys
from skyherd.protocol.messages import (CommandAck, CommandBatch, Codec, Detections, EStop, FrameHeader, RobotStates,
                                       Target, VelocityCommand)

FLEET = "robust"
SPEED = 3.0


class Watcher:
    """Truth and acks with their wall stamps, and the formation error against a shape."""

    def __init__(self, session: zenoh.Session, keys: Keys, shape: np.ndarray):
        from skyherd.services.core.homography import rigid_alignment_rms

        self._rms = rigid_alignment_rms
        self.shape = shape
        self.truth: list[tuple[int, float, float]] = []  # (stamp_ns, max |v|, formation error)
        self.acks: list[int] = []  # accepted_ns
        self._lock = threading.RLock()  # wait()'s predicates call first_after() under it
        tc, ac = Codec(RobotStates), Codec(CommandAck)

        def on_truth(s):
            try:
                m = tc.decode(s.payload.to_bytes())
            except msgspec.DecodeError:  # this bench's own junk on the truth key
                return
            xy = np.column_stack([m.x, m.y])
            with self._lock:
                self.truth.append((m.stamp_ns, float(np.max(np.abs(m.v))), float(self._rms(xy, self.shape))))

        def on_ack(s):
            try:
                accepted = ac.decode(s.payload.to_bytes()).accepted_ns
            except msgspec.DecodeError:
                return
            with self._lock:
                self.acks.append(accepted)

        self._subs = [session.declare_subscriber(keys.truth, on_truth), session.declare_subscriber(keys.acks, on_ack)]

    def wait(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                if predicate(self):
                    return True
            time.sleep(0.02)
        return False

    def first_after(self, t_ns: int, what: str, cond) -> float | None:
        """Seconds from ``t_ns`` to the first truth (or ack) after it meeting ``cond``."""
        with self._lock:
            rows = list(self.truth) if what == "truth" else [(a, 0.0, 0.0) for a in self.acks]
        for stamp, v, err in rows:
            if stamp > t_ns and cond(v, err):
                return (stamp - t_ns) * 1e-9
        return None


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _counters(run_dir: str) -> dict[str, dict]:
    from skyherd.deploy import supervisor

    _, rows = supervisor.status(run_dir)
    return {r["service"]: r["counters"] for r in rows}


def malformed(session: zenoh.Session, keys: Keys, seconds: float = 0.0, distinct: int = 20_000) -> int:
    """Every bad payload on every key; then garbage on ``distinct`` robot keys (repeated for
    ``seconds`` when given: a soak). Returns how many payloads were put."""
    junk = [b"", b"\xff\xfe garbage", msgspec.msgpack.encode({"engaged": True, "source": "untagged"}),
            Codec(EStop).encode(EStop(engaged=False, source="x"))]  # the wrong type on every key but estop's
    now = time.time_ns()
    typed = {
        keys.robot_cmd(0): [Codec(VelocityCommand).encode(VelocityCommand(robot=0, v=1e308, omega=-1e308,
                                                                          issued_ns=now))],
        keys.commands: [Codec(CommandBatch).encode(CommandBatch(header=FrameHeader(seq=10**9, stamp_ns=now + 10**10),
                                                                ids=[0], v=[1.0], omega=[0.0], status=[0]))],
        keys.detections: [Codec(Detections).encode(Detections(header=FrameHeader(seq=10**8, stamp_ns=now),
                                                              height_m=20.0, ids=[0, 1], x=[0.0, 0.1], y=[0.0, 0.1],
                                                              heading=[0.0, 0.0])),
                          # a robot 1e300 away: it once reached the controller's cell grids
                          msgspec.msgpack.encode({"type": "Detections/1", "header": {"seq": 10**8 + 1, "stamp_ns": now},
                                                  "height_m": 20.0, "ids": [0, 1], "x": [0.0, 1e300], "y": [0.0, 0.1],
                                                  "heading": [0.0, 0.0]})],
        keys.target_set: [msgspec.msgpack.encode({"type": "Target/1", "ids": [0, 1], "x": [0.0, 1e308],
                                                  "y": [0.0, 0.0], "height_m": 5e-324})],
        keys.estop("x"): [Codec(EStop).encode(EStop(engaged=True, source="x" * (8 << 20)))],
    }
    big = b"\x00" * (20 << 20)
    n = 0
    end = time.monotonic() + seconds
    first = True
    while first or time.monotonic() < end:
        for key in (keys.detections, keys.commands, keys.target_set, keys.estop("x"), keys.robot_cmd(0), keys.acks,
                    keys.truth):
            for data in junk if key != keys.estop("x") else junk[:3]:
                session.put(key, data)
                n += 1
            for data in typed.get(key, []) if first else []:
                session.put(key, data)
                n += 1
        if first:
            session.put(keys.detections, big)
            n += 1
        for i in range(distinct):
            session.put(keys.robot_cmd(1000 + i), junk[1])
        n += distinct
        first = False
    return n


def _set_target(session, keys: Keys, target: Target) -> None:
    session.put(keys.target_set, Codec(Target).encode(target))


def bench_robustness(progress: bool = False) -> list[dict]:
    from skyherd.deploy import supervisor
    from skyherd.deploy.launcher import free_port
    from skyherd.services.target import target_shape_m
    from skyherd.sim.scenario import World, load

    def say(msg):
        if progress:
            print(f"bench robustness: {msg}", flush=True, file=sys.stderr)

    world = World.from_scenario(load("fig5"))
    tol = world.scenario.metrics.tolerance_m
    start = Target(ids=list(range(world.n)), x=world.target_image[:, 0].tolist(), y=world.target_image[:, 1].tolist(),
                   height_m=world.target_height_m, source="bench: scenario")
    wide = Target(ids=start.ids, x=(world.target_image[:, 0] * 1.4).tolist(), y=(world.target_image[:, 1] * 1.4).tolist(),
                  height_m=world.target_height_m, source="bench: 1.4x")
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="skyherd-robust-") as tmp:
        run_dir = str(Path(tmp) / "run")
        port = free_port()
        say("starting the stack")
        supervisor.up("fig5", run_dir=run_dir, port=port, fleet=FLEET, speed=SPEED, drone=False)
        keys = Keys(FLEET)
        try:
            from skyherd.services.runtime import client_config

            with zenoh.open(client_config(f"tcp/127.0.0.1:{port}")) as session:
                w = Watcher(session, keys, world.target_shape_m)
                if not w.wait(lambda o: o.truth and o.truth[-1][2] < tol, 60):
                    raise RuntimeError("the stack did not reach the formation to begin with")
                # -- malformed input
                say("malformed input")
                pids = {p["name"]: p["pid"] for p in supervisor.processes(supervisor.RunDir(Path(run_dir)))}
                rss0 = {n: _rss_mb(p) for n, p in pids.items()}
                logs0 = _dir_bytes(Path(run_dir) / "logs")
                errors0 = sum(c.get("errors", 0) for c in _counters(run_dir).values())
                t0 = time.monotonic()
                sent = malformed(session, keys)
                time.sleep(2.0)
                counters = _counters(run_dir)
                rss1 = {n: _rss_mb(p) for n, p in pids.items()}
                still = w.wait(lambda o: o.truth and o.truth[-1][2] < tol, 20)
                rows.append({
                    "case": "malformed input", "payloads": sent, "put_s": round(time.monotonic() - t0, 1),
                    "exceptions": sum(c.get("errors", 0) for c in counters.values()) - errors0,
                    "refused": sum(c.get("rejected", 0) + c.get("future_batch", 0) + c.get("targets_refused", 0)
                                   for c in counters.values()),
                    "rss_growth_mb": round(max(rss1[n] - rss0[n] for n in pids), 1),
                    "log_growth_kb": round((_dir_bytes(Path(run_dir) / "logs") - logs0) / 1024, 1),
                    "formation_after": "kept" if still else "LOST",
                })
                # -- loss
                shape = {id(start): world.target_shape_m, id(wide): target_shape_m(wide, world.n)}
                goal = start
                cases = [(s, k) for s in ("camera", "controller", "bridge") for k in ("kill", "freeze")]
                cases.append(("router", "kill"))
                for service, how in cases:
                    say(f"{how} {service}")
                    goal = wide if goal is start else start
                    w.shape = shape[id(goal)]
                    _set_target(session, keys, goal)
                    w.wait(lambda o: o.truth and o.truth[-1][1] > 0.2, 10)  # moving
                    pid = {p["name"]: p["pid"] for p in supervisor.processes(supervisor.RunDir(Path(run_dir)))}[service]
                    t_loss = time.time_ns()
                    os.kill(pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
                    w.wait(lambda o: o.first_after(t_loss, "truth", lambda v, e: v == 0.0) is not None, 5)
                    zero = w.first_after(t_loss, "truth", lambda v, e: v == 0.0)
                    back = None
                    after = (zero or 0.0) + 0.1  # commands again: the first ack once the robots were at zero
                    if w.wait(lambda o: o.first_after(t_loss + int(after * 1e9), "acks", lambda v, e: True) is not None,
                              40):
                        back = after + w.first_after(t_loss + int(after * 1e9), "acks", lambda v, e: True)
                    again = None
                    if w.wait(lambda o: o.first_after(t_loss, "truth", lambda v, e: e < tol) is not None, 60):
                        again = w.first_after(t_loss, "truth", lambda v, e: e < tol)
                    if how == "freeze":
                        try:
                            os.kill(pid, signal.SIGCONT)  # if health-watch has not already replaced it
                        except ProcessLookupError:
                            pass
                    rows.append({"case": f"{how} {service}", "to_zero_ms": None if zero is None else round(zero * 1e3),
                                 "to_commands_s": None if back is None else round(back, 1),
                                 "to_formation_s": None if again is None else round(again, 1)})
                    # Whoever came back must be settled before the next case.
                    w.wait(lambda o: o.truth and o.truth[-1][2] < tol and o.truth[-1][1] == 0.0, 30)
                    time.sleep(16.0 if service != "router" else 5.0)  # health-watch's grace after a restart
        finally:
            supervisor.down(run_dir)
    return rows
