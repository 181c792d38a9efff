"""``skyherd bench controller``: the cost of one controller tick against OpenCV's estimator.

Both are timed in the same process on the same points: the tick (fit + desired homography +
goals + control law + avoidance) and ``cv2.estimateAffinePartial2D(..., method=cv2.LMEDS)``,
which alone only fits the similarity. Each figure is the median over repeated batches.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from skyherd.services.core.avoidance import AvoidanceParams
from skyherd.services.core.formation import ControllerParams, FormationController
from skyherd.services.core.gating import DetectionGate

SIZES: tuple[int, ...] = (4, 20, 100, 1000)
SPACING_M: float = 2.0  # target grid spacing; avoidance influence 2 m, so neighbours interact


def _frame(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A mid-convergence frame: a grid target, the robots a rotated, shifted, perturbed copy."""
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * SPACING_M
    g = g - g.mean(axis=0)
    height = max(20.0, 1.6 * side * SPACING_M)  # the whole formation in view
    ang = 0.4
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    world_now = g @ R.T + (1.5, -0.7) + rng.normal(0, 0.6, g.shape)
    target = g / height
    points = world_now / height
    heading = rng.uniform(-np.pi, np.pi, n)
    return points, target, heading, height


def _per_call(fn: Callable[[], object], reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def _paired(a: Callable[[], object], b: Callable[[], object], budget_s: float, rounds: int = 9) -> tuple[float, float, float]:
    """Median seconds per call of ``a`` and of ``b`` and the median of their per-round ratio.

    Batches of the two alternate, so drift in the machine's speed (frequency, a neighbour's
    load) hits both alike; each batch lasts about ``budget_s / (2 rounds)``.
    """
    reps = []
    for fn in (a, b):
        fn()
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 0.01:
            fn()
            k += 1
        reps.append(max(1, int(budget_s / (2 * rounds) / ((time.perf_counter() - t0) / k))))
    ta, tb = [], []
    for _ in range(rounds):
        ta.append(_per_call(a, reps[0]))
        tb.append(_per_call(b, reps[1]))
    ratios = np.asarray(ta) / np.asarray(tb)
    return float(np.median(ta)), float(np.median(tb)), float(np.median(ratios))


def bench_controller(sizes: tuple[int, ...] = SIZES, seed: int = 0, budget_s: float = 0.6) -> list[dict]:
    """Rows ``{robots, tick_us, cv2_us, ratio, pairs_in_range, gate_us, paper_tick_us,
    paper_ratio, filter_us}``; ``ratio = tick / cv2``. ``tick`` is the default method (the
    barrier filter), ``paper_tick`` the paper's gyroscopic term; ``filter_us`` the safety filter
    alone on the same frame; ``gate_us`` the outlier gate's cost on a clean frame (the stage
    before the tick)."""
    from skyherd.services.core.safety import Limits, SafetyParams, barrier_filter

    import cv2
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    rows = []
    for n in sizes:
        points, target, heading, height = _frame(n, rng)
        ctl = FormationController(target, height, ControllerParams(avoidance=AvoidanceParams(enabled=True)))
        src, dst = points.astype(np.float64), target.astype(np.float64)
        tick, ref, ratio = _paired(lambda: ctl.tick(points, height, heading, 1 / 30),
                                   lambda: cv2.estimateAffinePartial2D(src, dst, method=cv2.LMEDS), budget_s)
        paper = FormationController(target, height, ControllerParams(avoidance=AvoidanceParams(enabled=True),
                                                                     method="gyroscopic"))
        paper_tick, _, paper_ratio = _paired(lambda: paper.tick(points, height, heading, 1 / 30),
                                             lambda: cv2.estimateAffinePartial2D(src, dst, method=cv2.LMEDS),
                                             budget_s)
        q = (points[:, 0] + 1j * points[:, 1]) * height
        vn, wn, mov = np.full(n, 1.0), np.zeros(n), np.ones(n, dtype=bool)
        sp, lim = SafetyParams(), Limits()
        reps = max(10, int(budget_s * 2_000 / max(n, 20)))
        filt = min(_per_call(lambda: barrier_filter(q, heading, vn, wn, mov, sp, lim), reps) for _ in range(3))
        pairs = len(cKDTree(points * height).query_pairs(ctl.params.avoidance.influence_m))
        gate = DetectionGate(n)
        gate.filter(points, height, 1 / 30, heading)
        reps = max(10, int(budget_s * 20_000 / n))
        gate_s = min(_per_call(lambda: gate.filter(points, height, 1 / 30, heading), reps) for _ in range(3))
        rows.append({"robots": n, "tick_us": round(tick * 1e6, 2), "cv2_us": round(ref * 1e6, 2),
                     "ratio": round(ratio, 3), "pairs_in_range": pairs, "gate_us": round(gate_s * 1e6, 2),
                     "paper_tick_us": round(paper_tick * 1e6, 2), "paper_ratio": round(paper_ratio, 3),
                     "filter_us": round(filt * 1e6, 2)})
    return rows
