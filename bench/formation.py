"""``skyherd bench formation``: the formation suite (:mod:`skyherd.sim.suite`), one row per case x method.

Each run is the headless closed loop (:func:`~.simulation.simulate`); runs go to a process pool
(one worker per core) and a progress bar counts them. A row holds what issue 10 asks to see:
converged_s, the physical limit and the ratio to it, minimum distance, collisions, deadlock,
the path driven in the last 10 s, wheel-infeasible commands and the controller's cost per tick.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from skyherd.sim import suite

METHODS: tuple[str, ...] = ("cbf", "gyroscopic")


def run_case(args: tuple) -> dict:
    """One suite run -> its row (module level: runs in a worker process)."""
    from skyherd.services.simulation import simulate

    case, method, assignment, heading = args
    sc = suite.build(case, method=method, assignment=assignment, heading=heading)
    r = simulate(sc, record_pairwise=False)
    return {
        "case": case.name, "scale": case.scale, "camera": case.camera, "faults": case.faults, "seed": case.seed,
        "method": method + ("+assign" if assignment == "optimal" else "") + ("+motion" if heading == "motion" else ""),
        "robots": r.robots,
        "converged_s": r.converged_s, "limit_s": round(r.limit_s, 3) if r.limit_s else r.limit_s,
        "limit_ratio": None if r.limit_ratio is None else round(r.limit_ratio, 3),
        "min_distance_m": round(r.min_distance_m, 4), "safety_radius_m": r.safety_radius_m,
        "breach": bool(r.min_distance_m < r.safety_radius_m), "collisions": r.collisions,
        "deadlocked": r.deadlocked, "at_goal": r.at_goal, "formation_error_m": round(r.formation_error_m, 4),
        "settled_path_m": round(r.settled_path_m, 4), "omega_flips_per_min": round(r.omega_flips_per_min, 1),
        "infeasible_fraction": r.infeasible_fraction, "tick_ms": round(r.tick_ms, 3),
        "cameras": r.cameras, "robots_ever_unseen": r.robots_ever_unseen, "handovers": r.handovers,
        "heading_error_deg": r.heading_error_deg,
    }


def bench_formation(cases: list[suite.Case], methods=METHODS, assignment: bool = False, workers: int | None = None,
                    progress: bool = True, heading: str = "measured") -> list[dict]:
    """Rows for every case x method (x assignment on, when asked), in the order given;
    ``heading = "motion"``: every robot's heading from its image motion instead of its marker."""
    jobs = [(c, m, "fixed", heading) for c in cases for m in methods]
    if assignment:
        jobs += [(c, "cbf", "optimal", heading) for c in cases]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    bar = None
    if progress:
        from skyherd.services.progress import progress_bar

        bar = progress_bar(total=len(jobs), unit="run", desc="bench formation", leave=False)
    rows: list[dict | None] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_case, j): k for k, j in enumerate(jobs)}
        from concurrent.futures import as_completed

        for f in as_completed(futures):
            rows[futures[f]] = f.result()
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return rows  # type: ignore[return-value]


def summarise(rows: list[dict]) -> list[dict]:
    """Per method: runs, converged, median and worst limit_ratio (a run that never converged
    counts as infinitely slow; one that starts in formation, limit 0, has no ratio), breaches,
    collisions, deadlocks, worst settled path, worst tick."""
    out = []
    def group(r: dict) -> str:
        return r["method"] + (" multi-cam" if r.get("cameras", 1) > 1 else "")

    for m in dict.fromkeys(group(r) for r in rows):
        rs = [r for r in rows if group(r) == m]
        ratios = np.array([np.inf if r["converged_s"] is None else r["limit_ratio"] for r in rs
                           if r["converged_s"] is None or r["limit_ratio"] is not None] or [np.nan])
        conv = [r for r in rs if r["converged_s"] is not None]
        out.append({
            "method": m, "runs": len(rs), "converged": len(conv),
            "median_ratio": float(np.median(ratios)), "worst_ratio": float(ratios.max()),
            "breaches": sum(r["breach"] for r in rs), "collisions": sum(r["collisions"] for r in rs),
            "deadlocked": sum(r["deadlocked"] for r in rs),
            "min_distance_over_safety": min(r["min_distance_m"] / r["safety_radius_m"] for r in rs),
            "worst_settled_path_m": max((r["settled_path_m"] for r in conv), default=None),
            "worst_tick_ms": max(r["tick_ms"] for r in rs),
            "robots_ever_unseen": sum(r.get("robots_ever_unseen", 0) for r in rs),
            "worst_heading_error_deg": max((r["heading_error_deg"] for r in rs if r.get("heading_error_deg") is not None),
                                           default=None),
        })
    return out


def format_rows(rows: list[dict]) -> str:
    head = (f"{'case':16s} {'scale':5s} {'camera':6s} {'faults':6s} {'seed':>4s} {'method':15s} {'N':>3s} "
            f"{'conv s':>7s} {'limit s':>7s} {'ratio':>6s} {'min/safe':>8s} {'coll':>4s} {'dead':>4s} {'at goal':>7s} "
            f"{'settled':>7s} {'infeas':>6s} {'tick ms':>7s} {'cams':>4s} {'unseen':>6s} {'handover':>8s} {'heading':>7s}")
    lines = [head]
    for r in rows:
        conv = "never" if r["converged_s"] is None else f"{r['converged_s']:.1f}"
        ratio = "-" if r["limit_ratio"] is None else f"{r['limit_ratio']:.2f}"
        inf = "-" if r["infeasible_fraction"] is None else f"{100 * r['infeasible_fraction']:.0f}%"
        heading = "-" if r.get("heading_error_deg") is None else f"{r['heading_error_deg']:.0f} deg"
        lines.append(f"{r['case']:16s} {r['scale']:5s} {r['camera']:6s} {'yes' if r['faults'] else 'no':6s} "
                     f"{r['seed']:>4d} {r['method']:15s} {r['robots']:>3d} {conv:>7s} {r['limit_s']:>7.2f} {ratio:>6s} "
                     f"{r['min_distance_m'] / r['safety_radius_m']:>8.3f} {r['collisions']:>4d} "
                     f"{'yes' if r['deadlocked'] else 'no':>4s} {r['at_goal']:>3d}/{r['robots']:<3d} "
                     f"{r['settled_path_m']:>7.3f} {inf:>6s} "
                     f"{r['tick_ms']:>7.3f} {r.get('cameras', 1):>4d} {r.get('robots_ever_unseen', 0):>6d} "
                     f"{r.get('handovers', 0):>8d} {heading:>7s}")
    return "\n".join(lines)


def format_summary(summary: list[dict]) -> str:
    lines = [f"{'method':21s} {'runs':>4s} {'conv':>4s} {'median':>6s} {'worst':>6s} {'breach':>6s} {'coll':>4s} "
             f"{'dead':>4s} {'min/safe':>8s} {'settled':>7s} {'tick ms':>7s} {'unseen':>6s} {'heading':>7s}"]
    for s in summary:
        settled = "-" if s["worst_settled_path_m"] is None else f"{s['worst_settled_path_m']:.3f}"
        heading = "-" if s.get("worst_heading_error_deg") is None else f"{s['worst_heading_error_deg']:.0f} deg"
        lines.append(f"{s['method']:21s} {s['runs']:>4d} {s['converged']:>4d} {s['median_ratio']:>6.2f} "
                     f"{s['worst_ratio']:>6.2f} {s['breaches']:>6d} {s['collisions']:>4d} {s['deadlocked']:>4d} "
                     f"{s['min_distance_over_safety']:>8.3f} {settled:>7s} {s['worst_tick_ms']:>7.3f} "
                     f"{s.get('robots_ever_unseen', 0):>6d} {heading:>7s}")
    return "\n".join(lines)
