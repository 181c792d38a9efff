"""``skyherd bench telemetry``: what Rerun telemetry costs the control processes.

For N robots the whole stack runs as processes (static camera, 30 Hz, the latency benchmark's
scenario), three times per round: telemetry off; on, as a stack runs it (the recorder process
logs the control stages from Zenoh, the other services log themselves, everything recorded to
``.rrd``, the heaviest sink); and ``inline`` (the control processes log themselves too). Over the same wall-clock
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

from skyherd.bench.latency import _scenario_file
from skyherd.deploy.launcher import ProcessStack
from skyherd.deploy.monitor import observe
from skyherd.services.telemetry import TelemetryPlan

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
            watched = CONTROL + (("recorder",) if "recorder" in stack.procs else ())
            cpu0 = {s: _cpu_s(stack.procs[s].pid) for s in watched}
            time.sleep(seconds)
            cpu1 = {s: _cpu_s(stack.procs[s].pid) for s in watched}
            with mon._lock:
                frames = len(set(mon.obs.ack_seqs)) - start
        finally:
            rt.close()
    return {s: (cpu1[s] - cpu0[s]) / max(frames, 1) * 1e6 for s in watched} | {"frames": frames}


MODES: tuple[str, ...] = ("off", "on", "inline")


def bench_telemetry(sizes: tuple[int, ...] = SIZES, seconds: float = 8.0, rounds: int = 3,
                    progress: bool = False) -> list[dict]:
    """Rows ``{robots, process, off_us, on_us, ratio, inline_us, inline_ratio}``: CPU microseconds
    per commanded frame."""
    if not Path("/proc/self/stat").exists():
        raise SystemExit("skyherd bench telemetry: needs /proc (Linux) to read per-process CPU time")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            path = _scenario_file(n, Path(tmp))
            runs: dict[str, list[dict]] = {m: [] for m in MODES}
            for r in range(rounds):
                order = MODES if r % 2 == 0 else MODES[::-1]  # drift hits every mode alike
                for mode in order:
                    if progress:
                        print(f"bench telemetry: {n} robots, round {r + 1}/{rounds}, telemetry {mode} ...",
                              file=sys.stderr)
                    plan = None
                    if mode != "off":
                        plan = TelemetryPlan(save_dir=str(Path(tmp) / f"rrd{n}-{r}-{mode}"), inline=mode == "inline")
                    runs[mode].append(_measure(path, n, plan, seconds))

            def med(mode: str, proc: str) -> float:
                if proc == "all":
                    return float(np.median([sum(m[p] for p in CONTROL) for m in runs[mode]]))
                return float(np.median([m.get(proc, 0.0) for m in runs[mode]]))

            for proc in CONTROL + ("all",):
                off, on, inline = med("off", proc), med("on", proc), med("inline", proc)
                rows.append({"robots": n, "process": proc if proc != "all" else "camera+controller+bridge",
                             "off_us": round(off, 1), "on_us": round(on, 1), "ratio": round(on / off, 3),
                             "inline_us": round(inline, 1), "inline_ratio": round(inline / off, 3),
                             "frames": int(np.median([m["frames"] for m in runs["on"]]))})
            rows.append({"robots": n, "process": "recorder (its own CPU)", "off_us": 0.0,
                         "on_us": round(med("on", "recorder"), 1), "ratio": None, "inline_us": 0.0,
                         "inline_ratio": None, "frames": int(np.median([m["frames"] for m in runs["on"]]))})
    return rows
