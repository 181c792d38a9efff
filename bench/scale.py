"""``skyherd bench scale``: how the headless simulation grows with the fleet, end to end.

Each size runs as its own ``skyherd simulate scale:N --duration S --json`` process pinned to one
core (``taskset``, one BLAS thread), and the figure is the process's whole wall time -- Python
start, imports, scenario load and placement, the loop, the metrics -- per simulated second,
with the loop's own share and the controller's (gate + tick) share of it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time

from skyherd.sim.scale import SIZES


def _run(n: int, duration_s: float, method: str | None) -> dict:
    cmd = [sys.executable, "-m", "skyherd.services.cli", "simulate", f"scale:{n}", "--duration", str(duration_s),
           "--json"]
    if method:
        cmd += ["--method", method]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0", *cmd]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"skyherd simulate scale:{n} failed: {out.stderr[-2000:]}")
    s = json.loads(out.stdout)
    ticks = s["sim_s"] * 30.0  # scale:N runs the default 30 Hz
    return {
        "robots": n, "method": s["method"], "sim_s": s["sim_s"], "process_s": round(wall, 3),
        "s_per_sim_s": round(wall / s["sim_s"], 4), "speedup": round(s["sim_s"] / wall, 2),
        "command_wall_s": round(s["wall_s"], 3), "loop_s": round(s["loop_wall_s"], 3),
        "controller_share": round(s["tick_ms"] * 1e-3 * ticks / wall, 3),
        "tick_ms": round(s["tick_ms"], 3),
    }


def bench_scale(sizes: tuple[int, ...] = SIZES, duration_s: float | None = None, method: str | None = None,
                progress: bool = False) -> list[dict]:
    """Rows per size; ``growth`` on each row after the first: the exponent p of cost ~ N^p
    from the previous size (N log N between 1000 and 3000 is p ~ 1.13)."""
    # A short untimed run first: on a fresh checkout the first process compiles the numba
    # kernels into their cache (seconds), and the first row counted it (12.8x at 100 robots on
    # a fresh venv against 29x warm, and a negative growth to 300).
    if progress:
        print("bench scale: warming the compiled kernels' cache ...", file=sys.stderr, flush=True)
    _run(min(sizes), 1.0, method)
    rows = []
    for n in sizes:
        if progress:
            print(f"bench scale: {n} robots ...", file=sys.stderr, flush=True)
        # 60 s simulated, as the run issue 16 timed: the fixed costs (start, load, the limit) count too.
        rows.append(_run(n, duration_s or 60.0, method))
    for prev, row in zip(rows, rows[1:]):
        row["growth"] = round(math.log(row["s_per_sim_s"] / prev["s_per_sim_s"]) / math.log(row["robots"] / prev["robots"]),
                              2)
    return rows
