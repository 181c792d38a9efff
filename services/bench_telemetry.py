"""``skyherd bench telemetry``: what Rerun telemetry costs the control processes.

For N robots the whole stack runs as processes (static camera, 30 Hz, the latency benchmark's
scenario), twice per round: telemetry off, and telemetry on (every service recording to an
``.rrd``, the heaviest sink: everything is encoded and written). Over the same wall-clock
window the CPU time of each control process -- camera, controller, bridge -- is read from
``/proc/<pid>/task/*/schedstat`` (all its threads: the telemetry thread and Rerun's own
included) and divided by the frames commanded. Threads that end within the window are missed:
the stack's do not. ``ratio = on / off`` per process; rounds alternate off/on.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .bench_latency import _scenario_file
from .launcher import ProcessStack
from .monitor import observe
from .telemetry import TelemetryPlan

CONTROL: tuple[str, ...] = ("camera", "controller", "bridge")
SIZES: tuple[int, ...] = (20, 100)


def _cpu_s(pid: int) -> float:
    """On-CPU seconds of a process, all its threads, to the nanosecond (the scheduler's own
    accounting, ``/proc/<pid>/task/*/schedstat``; ``/proc/<pid>/stat`` counts in 10 ms ticks)."""
    total = 0
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/schedstat") as f:
                total += int(f.read().split()[0])
        except (FileNotFoundError, ProcessLookupError):
            pass  # a thread that ended in between
    return total * 1e-9


def _measure(path: Path, n: int, plan: TelemetryPlan | None, seconds: float) -> dict[str, float]:
    from skyherd.sim.scenario import World, load

    world = World.from_scenario(load(path))
    with ProcessStack(str(path), fleet=f"tel{n}", telemetry=plan) as stack:
        rt, mon = observe(stack.endpoint, stack.fleet, world.target_shape_m)
        try:
            mon.wait_for(lambda o: len(o.ack_seqs) > 30, 20.0)
            time.sleep(1.0)  # warm: imports done, first chunks written
            with mon._lock:
                start = len(set(mon.obs.ack_seqs))
            cpu0 = {s: _cpu_s(stack.procs[s].pid) for s in CONTROL}
            time.sleep(seconds)
            cpu1 = {s: _cpu_s(stack.procs[s].pid) for s in CONTROL}
            with mon._lock:
                frames = len(set(mon.obs.ack_seqs)) - start
        finally:
            rt.close()
    return {s: (cpu1[s] - cpu0[s]) / max(frames, 1) * 1e6 for s in CONTROL} | {"frames": frames}


def bench_telemetry(sizes: tuple[int, ...] = SIZES, seconds: float = 8.0, rounds: int = 3,
                    progress: bool = False) -> list[dict]:
    """Rows ``{robots, process, off_us, on_us, ratio}``: CPU microseconds per commanded frame."""
    if not Path("/proc/self/stat").exists():
        raise SystemExit("skyherd bench telemetry: needs /proc (Linux) to read per-process CPU time")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            path = _scenario_file(n, Path(tmp))
            runs: dict[str, list[dict]] = {"off": [], "on": []}
            for r in range(rounds):
                for mode in (("off", "on") if r % 2 == 0 else ("on", "off")):  # drift hits both alike
                    if progress:
                        print(f"bench telemetry: {n} robots, round {r + 1}/{rounds}, telemetry {mode} ...",
                              file=sys.stderr)
                    plan = None
                    if mode == "on":
                        save_dir = Path(tmp) / f"rrd{n}-{r}"
                        plan = TelemetryPlan(save_dir=str(save_dir))
                    runs[mode].append(_measure(path, n, plan, seconds))
            for s in CONTROL + ("all",):
                def per_frame(m: dict) -> float:
                    return sum(m[p] for p in CONTROL) if s == "all" else m[s]

                off = float(np.median([per_frame(m) for m in runs["off"]]))
                on = float(np.median([per_frame(m) for m in runs["on"]]))
                rows.append({"robots": n, "process": s if s != "all" else "camera+controller+bridge",
                             "off_us": round(off, 1), "on_us": round(on, 1), "ratio": round(on / off, 3),
                             "frames": int(np.median([m["frames"] for m in runs["on"]]))})
    return rows
