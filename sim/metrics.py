"""Run metrics: physical lower bounds on the time to formation, settling and actuation checks.

Pure numpy/scipy, no I/O. World frame, metres, seconds, radians.

The two time bounds answer "how fast could *any* controller have reached the formation?": a
formation is a target shape ``q`` placed anywhere in the plane by a rotation ``R(theta)`` and a
translation ``t`` (no reflection, no scale), and each robot ``i`` must cover at least the
straight-line distance ``|start_i - (R q_i + t)|`` at no more than ``v_max``.
"""

from __future__ import annotations

import math

import numpy as np

from .kinematics import COMPILED_FROM, closest_pair, compiled_sim

__all__ = [
    "min_enclosing_circle",
    "omega_sign_flips_per_min",
    "settled_path_m",
    "time_limit_assigned_s",
    "time_limit_s",
    "wheel_infeasible_fraction",
]

# Containment slack of the enclosing-circle tests, relative to the point set's extent.
_MEC_REL_TOL: float = 1e-12
# Below this |cross| / (|ab| |ac|) (sine of the angle at a) three points count as collinear.
_COLLINEAR_SIN: float = 1e-12
# First block scanned for a point outside the current circle; blocks then double (keeps the
# vectorised scan within a constant factor of the element-wise Welzl loop: expected O(N)).
_SCAN_BLOCK: int = 64
# Up to this many points the scalar Welzl loops beat the vectorised scans.
_PY_WELZL_MAX: int = 256

_TIME_GRID: int = 720        # rotations sampled by time_limit_s (step 0.5 deg)
_TIME_REFINE: int = 4        # grid local minima always refined by time_limit_s
_TIME_REFINE_MAX: int = 12   # ... plus those the Lipschitz bound cannot rule out, up to this many
_ASSIGN_GRID: int = 180      # rotations sampled by time_limit_assigned_s (step 2 deg)
_ASSIGN_REFINE: int = 3      # grid local minima refined by time_limit_assigned_s
_ASSIGN_ALTERNATIONS: int = 30
_ASSIGN_POLISH_ROUNDS: int = 3
_MOVING: float = 1e-9        # |v| (m/s) or |omega| (rad/s) above which a robot is commanded to move


# ---------------------------------------------------------------------------------------------
# Minimum enclosing circle
# ---------------------------------------------------------------------------------------------


def _first_outside(p: np.ndarray, lo: int, hi: int, c: np.ndarray, r: float, tol: float) -> int:
    """Smallest index in ``[lo, hi)`` of a point farther than ``r + tol`` from ``c``; -1 if none."""
    lim = (r + tol) ** 2
    block = _SCAN_BLOCK
    while lo < hi:
        end = min(hi, lo + block)
        d = p[lo:end] - c
        out = np.flatnonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] > lim)
        if out.size:
            return lo + int(out[0])
        lo = end
        block *= 2
    return -1


def _circle2(ax: float, ay: float, bx: float, by: float) -> tuple[float, float, float]:
    cx, cy = 0.5 * (ax + bx), 0.5 * (ay + by)
    return cx, cy, float(np.hypot(ax - cx, ay - cy))


def _circle3(ax: float, ay: float, bx: float, by: float, cx: float, cy: float
             ) -> tuple[float, float, float]:
    """Circle through a, b, c; for (near-)collinear points the circle on the farthest pair."""
    abx, aby, acx, acy = bx - ax, by - ay, cx - ax, cy - ay
    cross = abx * acy - aby * acx
    nab, nac = abx * abx + aby * aby, acx * acx + acy * acy
    if abs(cross) <= _COLLINEAR_SIN * np.sqrt(nab * nac):
        nbc = (cx - bx) ** 2 + (cy - by) ** 2
        if nab >= nac and nab >= nbc:
            return _circle2(ax, ay, bx, by)
        if nac >= nbc:
            return _circle2(ax, ay, cx, cy)
        return _circle2(bx, by, cx, cy)
    ux = (acy * nab - aby * nac) / (2.0 * cross)
    uy = (abx * nac - acx * nab) / (2.0 * cross)
    return ax + ux, ay + uy, float(np.hypot(ux, uy))


def _welzl_py(p: np.ndarray, tol: float) -> tuple[float, float, float, tuple[int, ...]]:
    """Incremental (Welzl) MEC of ``p`` in the given order, scalar loops (fast for small n)."""
    xs, ys = p[:, 0].tolist(), p[:, 1].tolist()
    cx, cy, r, sup = xs[0], ys[0], 0.0, (0,)
    for i in range(1, len(xs)):
        if (xs[i] - cx) ** 2 + (ys[i] - cy) ** 2 <= (r + tol) ** 2:
            continue
        cx, cy, r, sup = xs[i], ys[i], 0.0, (i,)           # p[i] is on the circle of p[:i+1]
        for j in range(i):
            if (xs[j] - cx) ** 2 + (ys[j] - cy) ** 2 <= (r + tol) ** 2:
                continue
            cx, cy, r = _circle2(xs[i], ys[i], xs[j], ys[j])
            sup = (i, j)                                  # ... and so is p[j]
            for k in range(j):
                if (xs[k] - cx) ** 2 + (ys[k] - cy) ** 2 > (r + tol) ** 2:
                    cx, cy, r = _circle3(xs[i], ys[i], xs[j], ys[j], xs[k], ys[k])
                    sup = (i, j, k)
    return cx, cy, r, sup


def _welzl_np(p: np.ndarray, tol: float) -> tuple[float, float, float, tuple[int, ...]]:
    """The same algorithm with vectorised scans for the next outside point (large n)."""
    n = p.shape[0]
    c, r, sup = p[0].copy(), 0.0, (0,)
    i = _first_outside(p, 1, n, c, r, tol)
    while i >= 0:
        c, r, sup = p[i].copy(), 0.0, (i,)
        j = _first_outside(p, 0, i, c, r, tol)
        while j >= 0:
            *cc, r = _circle2(*p[i], *p[j])
            c, sup = np.array(cc), (i, j)
            k = _first_outside(p, 0, j, c, r, tol)
            while k >= 0:
                *cc, r = _circle3(*p[i], *p[j], *p[k])
                c, sup = np.array(cc), (i, j, k)
                k = _first_outside(p, k + 1, j, c, r, tol)
            j = _first_outside(p, j + 1, i, c, r, tol)
        i = _first_outside(p, i + 1, n, c, r, tol)
    return float(c[0]), float(c[1]), r, sup


def _mec(points: np.ndarray, order: np.ndarray, tol: float | None = None
         ) -> tuple[np.ndarray, float, np.ndarray]:
    """MEC of finite (n, 2) ``points`` visited in ``order``: ``(centre (2,), r, support idx)``.

    The support (1 to 3 indices into ``points``) is a subset whose MEC is the answer. Exact for
    any order (``order`` only sets the running time); no input checks.
    """
    p = points[order]
    mid = 0.5 * (p.min(axis=0) + p.max(axis=0))    # centre the data: conditioning of the tests
    p = p - mid
    if tol is None:
        tol = _MEC_REL_TOL * float(np.abs(p).max())
    if p.shape[0] <= _PY_WELZL_MAX:
        cx, cy, r, sup = _welzl_py(p, tol)
    elif (kernel := compiled_sim()) is not None:  # the scalar loops compiled: the same circle
        cx, cy, r, s, m = kernel.welzl(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), float(tol),
                                       _COLLINEAR_SIN, 2.0)
        sup = tuple(int(i) for i in s[:m])
    else:
        cx, cy, r, sup = _welzl_np(p, tol)
    return np.array([cx + mid[0], cy + mid[1]]), r, order[list(sup)]


def _mec_few(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MECs of A sets of m <= 3 points, (A, m, 2), in closed form: centres (A, 2), radii (A,)."""
    m = p.shape[1]
    if m == 1:
        return p[:, 0].copy(), np.zeros(p.shape[0])
    if m == 2:
        c = 0.5 * (p[:, 0] + p[:, 1])
        return c, np.linalg.norm(p[:, 0] - c, axis=-1)
    a, b, cc = p[:, 0], p[:, 1], p[:, 2]
    cands_c, cands_r = [], []
    for u, w, third in ((a, b, cc), (a, cc, b), (b, cc, a)):     # a side's circle, if it holds the third
        mid = 0.5 * (u + w)
        r = np.linalg.norm(u - mid, axis=-1)
        holds = np.linalg.norm(third - mid, axis=-1) <= r * (1.0 + 1e-12)
        cands_c.append(mid)
        cands_r.append(np.where(holds, r, np.inf))
    ab, ac = b - a, cc - a
    cross = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]
    nab, nac = (ab * ab).sum(-1), (ac * ac).sum(-1)
    ok = np.abs(cross) > _COLLINEAR_SIN * np.sqrt(nab * nac)
    den = np.where(ok, 2.0 * cross, 1.0)
    u = np.stack([(ac[:, 1] * nab - ab[:, 1] * nac) / den, (ab[:, 0] * nac - ac[:, 0] * nab) / den], -1)
    cands_c.append(a + u)
    cands_r.append(np.where(ok, np.linalg.norm(u, axis=-1), np.inf))     # else a side holds it
    rr = np.stack(cands_r, -1)
    pick = rr.argmin(-1)
    rows = np.arange(p.shape[0])
    return np.stack(cands_c, 1)[rows, pick], rr[rows, pick]


def _mec_of_one(p: np.ndarray) -> tuple[np.ndarray, float]:
    """:func:`_mec_few` of one set of m <= 3 points (m, 2) in scalar arithmetic, the same
    operations in the same order (the same bits): a time limit asks it of one support per
    rotation, 720 times, where the batched form's ~30 array calls cost 0.15 ms each time."""
    m = p.shape[0]
    if m == 1:
        return p[0].copy(), 0.0
    pts = [(float(x), float(y)) for x, y in p]
    if m == 2:
        (ax, ay), (bx, by) = pts
        cx, cy = 0.5 * (ax + bx), 0.5 * (ay + by)
        ex, ey = ax - cx, ay - cy
        return np.array([cx, cy]), math.sqrt(ex * ex + ey * ey)
    a, b, c = pts
    best_c, best_r = (0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])), math.inf  # argmin's first, if all are inf
    for (ux, uy), (wx, wy), (tx, ty) in ((a, b, c), (a, c, b), (b, c, a)):  # a side's circle, if it holds the third
        mx, my = 0.5 * (ux + wx), 0.5 * (uy + wy)
        ex, ey = ux - mx, uy - my
        r = math.sqrt(ex * ex + ey * ey)
        fx, fy = tx - mx, ty - my
        if math.sqrt(fx * fx + fy * fy) <= r * (1.0 + 1e-12) and r < best_r:
            best_c, best_r = (mx, my), r
    abx, aby, acx, acy = b[0] - a[0], b[1] - a[1], c[0] - a[0], c[1] - a[1]
    cross = abx * acy - aby * acx
    nab, nac = abx * abx + aby * aby, acx * acx + acy * acy
    if abs(cross) > _COLLINEAR_SIN * math.sqrt(nab * nac):
        den = 2.0 * cross
        ux, uy = (acy * nab - aby * nac) / den, (abx * nac - acx * nab) / den
        r = math.sqrt(ux * ux + uy * uy)
        if r < best_r:
            best_c, best_r = (a[0] + ux, a[1] + uy), r
    return np.array(best_c), best_r


def _mec_warm(points: np.ndarray, support: np.ndarray | None, order: np.ndarray,
              tol: float) -> tuple[np.ndarray, float, np.ndarray]:
    """``_mec`` trying a guessed support first: if its MEC holds every point it is the answer."""
    if support is not None:
        c, r = _mec_of_one(points[support])
        d = points - c
        if (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).max() <= (r + tol) ** 2:
            return c, float(r), support
        order = np.concatenate([support, order[~np.isin(order, support)]])
    return _mec(points, order, tol)


def _mec_batch(p: np.ndarray, order: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """MECs of A point sets (A, n, 2): centres (A, 2), radii (A,).

    Neighbouring sets (e.g. successive rotations) tend to share a support: one full MEC per
    distinct support, whose closed-form circle is then tested on every set still open.
    """
    n_sets = p.shape[0]
    centres, radii = np.empty((n_sets, 2)), np.empty(n_sets)
    todo = np.arange(n_sets)
    while todo.size:
        c, r, sup = _mec(p[todo[0]], order, tol)
        centres[todo[0]], radii[todo[0]] = c, r
        rest = todo[1:]
        cc, rr = _mec_few(p[rest][:, sup])
        d = p[rest] - cc[:, None, :]
        held = (d[..., 0] ** 2 + d[..., 1] ** 2).max(axis=1) <= (rr + tol) ** 2
        centres[rest[held]], radii[rest[held]] = cc[held], rr[held]
        todo = rest[~held]
    return centres, radii


def min_enclosing_circle(points: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Smallest circle containing all (N, 2) finite ``points`` (N >= 1): ``(cx, cy, r)``.

    Randomised incremental (Welzl) algorithm, iterative (no recursion limit), expected O(N).
    Exact up to a containment slack of 1e-12 times the points' extent; duplicates and
    collinear points are fine (three collinear support points fall back to the farthest pair).
    ``seed`` fixes the visiting order; the circle does not depend on it.

    >>> min_enclosing_circle(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.5]]))
    (1.0, 0.0, 1.0)
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"points must be (N>=1, 2), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    order = np.random.default_rng(seed).permutation(p.shape[0])
    c, r, _ = _mec(p, order)
    return float(c[0]), float(c[1]), float(r)


# ---------------------------------------------------------------------------------------------
# Time to formation: fixed assignment
# ---------------------------------------------------------------------------------------------


def _rot(theta: float) -> np.ndarray:
    co, si = np.cos(theta), np.sin(theta)
    return np.array([[co, -si], [si, co]])


def _grid_local_minima(values: np.ndarray) -> np.ndarray:
    """Indices of the local minima of a periodic sequence, best first."""
    left, right = np.roll(values, 1), np.roll(values, -1)
    idx = np.flatnonzero((values <= left) & (values <= right))
    return idx[np.argsort(values[idx], kind="stable")]


def _rotated(q: np.ndarray, thetas: np.ndarray) -> np.ndarray:
    """``R(theta) q`` for every angle: (A, n, 2)."""
    co, si = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    return np.stack([co * q[:, 0] - si * q[:, 1], si * q[:, 0] + co * q[:, 1]], axis=-1)


def _best_rotation(s: np.ndarray, q: np.ndarray, n_grid: int = _TIME_GRID,
                   rng: np.random.Generator | None = None) -> tuple[float, float, np.ndarray]:
    """``(r, theta, t)`` minimising the MEC radius r of ``s - (R(theta) q + t)`` (finite, equal n)."""
    n = s.shape[0]
    sm, qm = s.mean(axis=0), q.mean(axis=0)
    sc, qc = s - sm, q - qm
    order = (rng if rng is not None else np.random.default_rng(0)).permutation(n)
    tol = _MEC_REL_TOL * float(np.abs(sc).max() + np.abs(qc).max() + 1e-300)
    warm = [None]                                    # support of the last evaluation

    def radius(theta: float) -> float:
        c, r, warm[0] = _mec_warm(sc - qc @ _rot(theta).T, warm[0], order, tol)
        return r

    step = 2.0 * np.pi / n_grid
    grid = np.arange(n_grid) * step
    if n <= _PY_WELZL_MAX:
        _, radii = _mec_batch(sc[None] - _rotated(qc, grid), order, tol)
    else:
        # Many robots: one rotation at a time, each trying the last support first (the support
        # changes a few dozen times round the circle), instead of testing every open rotation
        # against each new support (1000 robots: 0.15 s against 0.36 s, the same radii).
        radii = np.array([radius(float(th)) for th in grid])
    best_r, best_th = float(radii.min()), float(grid[int(radii.argmin())])
    # r(theta) is L-Lipschitz with L = MEC radius of q: a grid minimum within L*step of the best
    # may hide the global minimum in its bracket, so those are refined too (capped).
    lip = _mec(qc, order)[1]
    minima = _grid_local_minima(radii)
    extra = minima[_TIME_REFINE:]
    extra = extra[radii[extra] <= best_r + lip * step][: _TIME_REFINE_MAX - _TIME_REFINE]
    for i in np.concatenate([minima[:_TIME_REFINE], extra]):
        th0 = float(grid[i])
        from scipy.optimize import minimize_scalar  # here, not at the top: services import this module

        res = minimize_scalar(lambda u, th0=th0: radius(th0 + u), bounds=(-step, step),
                              method="bounded", options={"xatol": 1e-12, "maxiter": 200})
        if res.fun < best_r:
            best_r, best_th = float(res.fun), th0 + float(res.x)
    best_th %= 2.0 * np.pi
    c, r, _ = _mec_warm(sc - qc @ _rot(best_th).T, warm[0], order, tol)
    t = c + sm - _rot(best_th) @ qm        # s - R q - t = (sc - R qc - c) + (sm - R qm - t)
    return r, best_th, t


def _valid_pairs(start_xy: np.ndarray, target_shape_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(start_xy, dtype=float).reshape(-1, 2)
    q = np.asarray(target_shape_xy, dtype=float).reshape(-1, 2)
    if s.shape != q.shape:
        raise ValueError(f"start {s.shape} and target {q.shape} must both be (N, 2)")
    ok = np.isfinite(s).all(axis=1) & np.isfinite(q).all(axis=1)
    return s[ok], q[ok]


def time_limit_s(start_xy: np.ndarray, target_shape_xy: np.ndarray, v_max: float) -> float:
    """Lower bound (s) on the time for robot i to reach target point i of the shape, anywhere.

    ``min over theta, t of max_i |start_i - (R(theta) q_i + t)| / v_max`` (rotation and
    translation, no reflection, no scale): no controller with speed <= ``v_max`` (m/s) can form
    the shape sooner. For fixed theta the best t is the centre of the minimum enclosing circle
    of ``start_i - R q_i`` and the max distance its radius ``r(theta)``; ``r`` is minimised by a
    720-angle grid and bounded Brent refinement (``xatol`` 1e-12 rad) of the best grid minima.

    Accuracy: the value is ``r`` at a found angle, so never below the true minimum, and above it
    by at most ``L * pi / 720 / v_max`` with ``L`` the MEC radius of the shape (``r`` is
    L-Lipschitz in theta) should the grid miss the global basin; in the tests it agrees with a
    zoomed 100k-angle brute force to 1e-9 relative (observed <= 1e-12; a plain 100k grid is up
    to 3e-6 off at kinked minima), and exact copies give <= ~1e-11 m. Rows with NaN in either
    array are ignored; 0.0 with fewer than two valid rows (the translation places one robot).

    >>> sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    >>> time_limit_s(sq[:, ::-1] * [-1, 1] + 5.0, sq, 1.0) < 1e-9      # turned 90 deg, moved
    True
    >>> round(time_limit_s(np.array([[0.0, 0.0], [4.0, 0.0]]), np.array([[0.0, 0.0], [0.0, 10.0]]), 1.5), 9)
    2.0
    """
    if not v_max > 0.0:
        raise ValueError(f"v_max must be > 0, got {v_max}")
    s, q = _valid_pairs(start_xy, target_shape_xy)
    if s.shape[0] < 2:                      # one point: the translation alone places it
        return 0.0
    return _best_rotation(s, q)[0] / float(v_max)


# ---------------------------------------------------------------------------------------------
# Time to formation: interchangeable robots
# ---------------------------------------------------------------------------------------------


def _bottleneck(d: np.ndarray, ub: float = np.inf) -> tuple[float, np.ndarray, np.ndarray]:
    """Bottleneck assignment of cost matrix (m, k): ``(max cost, rows, cols)`` over min(m, k) pairs.

    Binary search over the distinct costs; the feasibility check at threshold c is a
    linear_sum_assignment on ``d**2`` with every entry above c priced out of reach (so among the
    bottleneck-optimal matchings it also returns one of least squared cost). ``ub``: a threshold
    known to be feasible (narrows the search, falls back to the full range if it is not).
    """
    m, k = d.shape
    lb = d.min(axis=1).max() if m <= k else 0.0
    if k <= m:
        lb = max(lb, d.min(axis=0).max())
    vals = np.unique(d)
    big = 4.0 * min(m, k) * (float(vals[-1]) ** 2 + 1.0)
    sq = d * d

    def attempt(c: float) -> tuple[np.ndarray, np.ndarray] | None:
        from scipy.optimize import linear_sum_assignment

        rows, cols = linear_sum_assignment(np.where(d <= c, sq, big))
        return (rows, cols) if d[rows, cols].max() <= c else None

    lo = int(np.searchsorted(vals, lb, side="left"))
    hi = len(vals) - 1
    best = None
    if np.isfinite(ub):
        h = int(np.searchsorted(vals, ub, side="right")) - 1
        if lo <= h < hi:
            best = attempt(float(vals[h]))
            if best is not None:
                hi = h
    if best is None:
        best = attempt(float(vals[hi]))
    if lo < hi:                                   # vals[lo] is the usual answer: try it first
        got = attempt(float(vals[lo]))
        if got is not None:
            best, hi = got, lo
        else:
            lo += 1
    while lo < hi:                                # invariant: vals[hi] feasible, best matches it
        mid = (lo + hi) // 2
        got = attempt(float(vals[mid]))
        if got is None:
            lo = mid + 1
        else:
            best, hi = got, mid
    rows, cols = best
    return float(d[rows, cols].max()), rows, cols


def _alternate(s: np.ndarray, q: np.ndarray, theta: float, t: np.ndarray,
               order_rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Local search at fixed theta: bottleneck assignment given t, then t = MEC centre; repeat.

    Returns ``(r, rows, cols, t)``; r (metres) never increases along the iterations.
    """
    rq = q @ _rot(theta).T
    best = (np.inf, None, None, t)
    order = order_rng.permutation(min(len(s), len(q)))
    tol = _MEC_REL_TOL * float(np.abs(s).max() + np.abs(q).max())
    support = None                      # row positions; rows are 0..m-1 whenever m <= k
    for _ in range(_ASSIGN_ALTERNATIONS):
        diff = s[:, None, :] - (rq[None, :, :] + t)
        d = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        _, rows, cols = _bottleneck(d, best[0])
        pairs = s[rows] - rq[cols]
        c, r, support = _mec_warm(pairs, support, order, tol)
        if not r < best[0] * (1.0 - 1e-12):
            break
        best = (r, rows, cols, c)
        t = c
    return best


def time_limit_assigned_s(start_xy: np.ndarray, target_shape_xy: np.ndarray, v_max: float) -> float:
    """``time_limit_s`` when robots are interchangeable (any robot may take any target point), s.

    Intended quantity: ``min over theta, t, permutations pi of max_i |start_i - (R q_pi(i) + t)|
    / v_max``. Computed by local search: for each of 180 angles, alternate a bottleneck
    assignment given t (start: the centroid difference) with t = MEC centre of the assigned
    differences until no improvement; the best angles are refined with bounded Brent, and the
    best permutation is polished by the exact fixed-assignment rotation search (then reassigned).

    Honest caveat: every value tried is achieved by an actual (theta, t, pi), so the result is an
    UPPER bound on that minimum (a local search may miss the global one) and hence not a
    guaranteed lower bound on the time; it is capped by ``time_limit_s`` (never exceeds it).
    NaN rows are dropped from each array separately (an unseen robot does not remove a target
    point; the true minimum is then still <= ``time_limit_s``, which drops whole pairs); with
    unequal counts (m robots, k points) the min(m, k) pairs of a partial assignment are used.
    0.0 when fewer than two pairs can be formed. About 0.5 s for N = 50, 1 s for N = 100.
    """
    if not v_max > 0.0:
        raise ValueError(f"v_max must be > 0, got {v_max}")
    s_all = np.asarray(start_xy, dtype=float).reshape(-1, 2)
    q_all = np.asarray(target_shape_xy, dtype=float).reshape(-1, 2)
    s = s_all[np.isfinite(s_all).all(axis=1)]
    q = q_all[np.isfinite(q_all).all(axis=1)]
    if min(len(s), len(q)) < 2:
        return 0.0
    v_max = float(v_max)
    fixed = time_limit_s(s_all, q_all, v_max) * v_max if s_all.shape == q_all.shape else np.inf
    rng = np.random.default_rng(0)
    sm, qm = s.mean(axis=0), q.mean(axis=0)

    found: list = [np.inf, 0.0, None, None]          # r, theta, rows, cols

    def run(theta: float, t: np.ndarray | None = None) -> float:
        if t is None:
            t = sm - _rot(theta) @ qm
        r, rows, cols, _ = _alternate(s, q, theta, t, rng)
        if r < found[0]:
            found[:] = [r, theta, rows, cols]
        return r

    step = 2.0 * np.pi / _ASSIGN_GRID
    grid = np.arange(_ASSIGN_GRID) * step
    radii = np.array([run(th) for th in grid])
    for i in _grid_local_minima(radii)[:_ASSIGN_REFINE]:
        th0 = float(grid[i])
        from scipy.optimize import minimize_scalar

        minimize_scalar(lambda u, th0=th0: run(th0 + u), bounds=(-step, step), method="bounded",
                        options={"xatol": 1e-6, "maxiter": 12})
    for _ in range(_ASSIGN_POLISH_ROUNDS):
        before = found[0]
        rows, cols = found[2], found[3]
        r, theta, t = _best_rotation(s[rows], q[cols], n_grid=360, rng=rng)
        if r < found[0]:
            found[:] = [r, theta, rows, cols]
        run(theta, t)                                  # reassign at the polished placement
        if not found[0] < before * (1.0 - 1e-9):
            break
    return float(min(found[0], fixed)) / v_max


# ---------------------------------------------------------------------------------------------
# Settling and actuation
# ---------------------------------------------------------------------------------------------


def _window(t: np.ndarray, window_s: float) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return t >= t[-1] - window_s


def path_lengths_m(poses) -> np.ndarray:
    """Path length (m) each robot drove through a sequence of (N, >= 2) poses (extra columns,
    e.g. heading, ignored), a step at a time: stacking a 3000-robot minute, 1800 poses, into
    one array cost seconds, this tens of ms. A step with a NaN end adds nothing.

    >>> path_lengths_m([np.array([[0.0, 0.0]]), np.array([[3.0, 4.0]]), np.array([[np.nan, 0.0]])])
    array([5.])
    """
    path = np.zeros(len(poses[0]))
    for prev, now in zip(poses, poses[1:]):
        dx, dy = now[:, 0] - prev[:, 0], now[:, 1] - prev[:, 1]
        step = np.sqrt(dx * dx + dy * dy)
        path += np.where(np.isnan(step), 0.0, step)
    return path


def settled_path_m(t: np.ndarray, pose_xy, window_s: float = 10.0) -> np.ndarray:
    """Path length (m) each robot drove in the last ``window_s`` seconds: shape (N,).

    Sum of the step lengths ``|xy[k+1] - xy[k]|`` between consecutive samples with
    ``t >= t[-1] - window_s`` (``t`` ascending); near zero once a formation has settled
    (dithering shows up here). ``pose_xy`` is (T, N, 2) or a list of T (N, 2) arrays (extra
    trailing columns, e.g. heading, are ignored); steps with a NaN end contribute 0.

    >>> settled_path_m(np.arange(4.0), np.array([[[0, 0]], [[3, 4]], [[3, 4]], [[3, 5]]]), 2.0)
    array([1.])
    """
    first = int(np.argmax(_window(t, window_s)))  # the window is the trace's tail
    return path_lengths_m(pose_xy[first:])


def omega_sign_flips_per_min(t: np.ndarray, omega: np.ndarray, window_s: float = 10.0,
                             eps: float = 1e-3) -> np.ndarray:
    """Sign changes of the turn rate per minute, per robot, over the last ``window_s`` s: (N,).

    Samples with ``|omega| < eps`` (rad/s) or NaN carry no sign and are skipped, so
    ``+, 0, -`` is one flip and ``+, 0, +`` none. The count is divided by the window length
    ``min(window_s, t[-1] - t[0])`` in minutes (zeros if that is 0). Chattering steering shows up
    here long before it shows in the pose.

    >>> omega_sign_flips_per_min(np.arange(7.0), np.array([[1, 1, 0, -1, 1e-4, -1, 1.0]]).T, 6.0)
    array([20.])
    """
    t = np.asarray(t, dtype=float)
    w = np.asarray(omega, dtype=float)
    w = w.reshape(w.shape[0], -1)[_window(t, window_s)]
    duration = min(float(window_s), float(t[-1] - t[0]))
    if duration <= 0.0 or w.shape[0] < 2:
        return np.zeros(w.shape[1])
    signed = np.abs(w) >= eps                      # False for NaN
    sgn = np.where(signed, np.sign(w), 0.0)
    rows = np.arange(w.shape[0])[:, None]
    last = np.maximum.accumulate(np.where(signed, rows, -1), axis=0)   # last signed row <= k
    prev = last[:-1]                                                    # ... strictly before k+1
    prev_sgn = np.where(prev >= 0, np.take_along_axis(sgn, np.maximum(prev, 0), axis=0), 0.0)
    flips = signed[1:] & (prev_sgn != 0.0) & (sgn[1:] != prev_sgn)
    return flips.sum(axis=0) / (duration / 60.0)


def wheel_infeasible_fraction(v: np.ndarray, omega: np.ndarray, wheel_base_m: float,
                              wheel_max_mps: float, tol: float = 1e-9) -> float:
    """Fraction of moving (time, robot) commands a differential drive cannot execute.

    A command ``(v, omega)`` needs wheel speeds ``v -+ omega * wheel_base_m / 2``, so it is
    infeasible when ``|v| + |omega| * wheel_base_m / 2 > wheel_max_mps + tol`` (m/s). Only
    samples commanded to move (``|v| > 1e-9`` or ``|omega| > 1e-9``) count; 0.0 if there are none.

    >>> wheel_infeasible_fraction(np.array([[0.0, 1.0, 0.5]]), np.array([[0.0, 0.0, 4.0]]), 0.5, 1.0)
    0.5
    """
    v = np.abs(np.asarray(v, dtype=float))
    w = np.abs(np.asarray(omega, dtype=float))
    moving = (v > _MOVING) | (w > _MOVING)
    n = int(moving.sum())
    if n == 0:
        return 0.0
    bad = moving & (v + w * (0.5 * float(wheel_base_m)) > float(wheel_max_mps) + tol)
    return float(bad.sum()) / n


def formation_error_m(xy: np.ndarray, shape: np.ndarray) -> float:
    """RMS distance of the robots ``xy`` (N, 2) from the target ``shape`` (N, 2) placed on them
    by the best rotation and translation (:func:`.homography.rigid_alignment_rms`); compiled
    for large fleets, where the dozen array passes cost 0.1 ms a step at 1000 robots."""
    if xy.shape[0] >= COMPILED_FROM and (kernel := compiled_sim()) is not None:
        c = np.ascontiguousarray
        return kernel.alignment_rms(c(xy[:, 0]), c(xy[:, 1]), c(shape[:, 0], dtype=float), c(shape[:, 1], dtype=float))
    from skyherd.services.core.homography import rigid_alignment_rms

    return rigid_alignment_rms(xy, shape)


class Contacts:
    """Footprint contacts and the closest pair, one time step at a time: ``update(xy)`` returns
    the smallest centre distance of this step and counts each pair once per time it *starts*
    to overlap (discs of ``radius``). All pairs up to 64 robots, a k-d tree or a cell grid
    beyond, so a step costs O(N log N) rather than O(N^2)."""

    def __init__(self, n: int, radius: float):
        self.n, self.limit = n, 2.0 * radius
        self.onsets = 0
        self._touching = np.zeros(0, dtype=np.int64)  # pair codes i * n + j, i < j, last step
        self._last = np.inf  # the closest distance of the last step
        self._pairs = None
        if n > 64:
            from skyherd.services.core.safety import compiled_kernel

            if (kernel := compiled_kernel()) is not None:
                # Candidate pairs kept across steps (listed again once some robot has moved a
                # quarter of the bound): a step then visits a robot's one or two candidates,
                # not every robot in the cells around it (1000 robots: 0.15 -> 0.10 ms a step, in a run).
                self._pairs = kernel.NeighbourCache(skin=0.5).pairs

    def update(self, xy: np.ndarray) -> float:
        n = self.n
        if n < 2:
            return float("inf")
        if n <= 64:
            d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
            i, j = np.triu_indices(n, k=1)
            dist = d[i, j]
            closest = float(dist.min())
            now = (i * n + j)[dist < self.limit]
        elif self._pairs is not None:
            # The closest pair moves little in a step: every pair closer than a bound somewhat
            # above the last closest distance, from a cell grid, holds it (or none is that
            # close, and the sweep answers, as on the first step).
            if not np.isfinite(self._last):
                self._last = closest_pair(xy)[0]
            x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
            i, j, dist = self._pairs(x, y, max(1.25 * self._last, self.limit) + 1e-9)
            if not dist.size:
                self._last = np.inf
                return self.update(xy)
            closest = float(dist.min())
            now = np.sort((i * n + j)[dist < self.limit])
        else:
            from scipy.spatial import cKDTree

            tree = cKDTree(xy, balanced_tree=False, compact_nodes=False)
            dd, _ = tree.query(xy, k=2)
            closest = float(dd[:, 1].min())
            if closest < self.limit:  # some pair touches: find them all
                pairs = tree.query_pairs(self.limit, output_type="ndarray")
                now = np.sort(pairs[:, 0] * n + pairs[:, 1])
            else:
                now = np.zeros(0, dtype=np.int64)
        if now.size:
            self.onsets += int(now.size - np.isin(now, self._touching, assume_unique=True).sum())
        self._touching = now
        self._last = closest
        return closest
