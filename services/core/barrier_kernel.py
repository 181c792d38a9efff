"""The barrier filter's per-robot programme compiled for large fleets (numba).

:func:`.safety.barrier_filter` builds every robot's half-planes and solves its two-variable
programme with whole-array numpy operations. That is exact and quick for tens of robots, but at
a thousand each tick is some sixty array passes over (N, K) and (N, K^2) blocks, and the
candidate search costs K^2 per robot whatever the robot needs: 10-16 ms a tick at 1000 robots
(issue 16). A robot's programme is a few dozen flops once its neighbours are known, so here it
is written once, per robot, and compiled: the same constraints, the same candidates (the nominal
command, each live line's projection, each pair's vertex) visited in the same order, the same
tie rule, so both paths give the same commands (``tests/core/test_barrier_kernel.py`` holds them
to 1e-9 on random crowds, walls, latency and priorities). Robots whose nominal command breaks no
constraint leave after K dot products; the vertex search runs only for the few with two or more
live constraints.

numba is the tool because the work is a loop over robots with early exits, which numpy cannot
express without doing every robot's worst case; the compiled functions are cached on disk
(``cache=True``), so a process pays the compilation once per machine, not per start. Without
numba (:data:`AVAILABLE` False) the numpy path serves every size.
"""

from __future__ import annotations

import math

import numpy as np

from .safety import INFEASIBLE

try:
    import numba
except ImportError:  # optional: the numpy path is complete on its own
    numba = None

AVAILABLE = numba is not None


def _njit(f):
    return numba.njit(cache=True, nogil=True)(f) if numba is not None else f


@_njit
def _solve(A, b, m, x0x, x0y, live, cx, cy):
    """The exact optimum of ``min |x - x0|^2 s.t. A[k] . x <= b[k]`` over the ``live`` rows of
    the first ``m``: ``(x, y, violation)``. Candidates in the order :func:`.safety.qp2_batch`
    visits them: ``x0``, the projections, the vertices (i < j); the nearest feasible one wins,
    the first on a tie; if none is feasible, the least violating."""
    nl = 0
    for k in range(m):
        if live[k]:
            live[nl] = k  # compact: live[:nl] now holds the indices of the live rows
            nl += 1
    bmax = 0.0
    for t in range(nl):
        bmax = max(bmax, abs(b[live[t]]))
    tol = 1e-9 * (1.0 + bmax)
    nc = 0
    cx[nc], cy[nc] = x0x, x0y
    nc += 1
    for t in range(nl):
        k = live[t]
        ax, ay = A[k, 0], A[k, 1]
        nrm2 = ax * ax + ay * ay
        f = (ax * x0x + ay * x0y - b[k]) / nrm2
        cx[nc], cy[nc] = x0x - f * ax, x0y - f * ay
        nc += 1
    for s in range(nl):
        i = live[s]
        for t in range(s + 1, nl):
            j = live[t]
            det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
            if abs(det) < 1e-12:  # parallel lines: no vertex
                continue
            cx[nc] = (b[i] * A[j, 1] - b[j] * A[i, 1]) / det
            cy[nc] = (A[i, 0] * b[j] - A[j, 0] * b[i]) / det
            nc += 1
    # The nearest feasible candidate, the first on a tie: a candidate no nearer than the best so
    # far is not tested, and a test stops at the first line it breaks. Only if none holds
    # (rounding) is every candidate's violation needed: the least violating then.
    best, best_cost = -1, np.inf
    for c in range(nc):
        cost = (cx[c] - x0x) ** 2 + (cy[c] - x0y) ** 2
        if not cost < best_cost:
            continue
        holds = True
        for t in range(nl):
            k = live[t]
            if A[k, 0] * cx[c] + A[k, 1] * cy[c] - b[k] > tol:
                holds = False
                break
        if holds:
            best, best_cost = c, cost
    if best >= 0:
        worst = -np.inf
        for t in range(nl):
            k = live[t]
            worst = max(worst, A[k, 0] * cx[best] + A[k, 1] * cy[best] - b[k])
        return cx[best], cy[best], max(worst, 0.0)
    least, least_viol = 0, np.inf
    for c in range(nc):
        worst = -np.inf
        for t in range(nl):
            k = live[t]
            worst = max(worst, A[k, 0] * cx[c] + A[k, 1] * cy[c] - b[k])
        if worst > tol and worst < least_viol:  # among those that break a line, as before
            least, least_viol = c, worst
    return cx[least], cy[least], max(least_viol, 0.0)


@_njit
def _mark_live(A, b, ax0, r0, inside, live, rows):
    """Mark in ``live`` which of the first ``rows`` constraints can be active at the optimum:
    ``(how many, the last of them)``. Zero is feasible (every b >= 0), so the optimum lies within
    ``|x0| = r0`` of x0 and a constraint that holds on that disc cannot be active; a robot
    already ``inside`` a barrier keeps every non-degenerate one."""
    nl = 0
    one = -1
    for k in range(rows):
        if inside:
            on = A[k, 0] != 0.0 or A[k, 1] != 0.0
        else:
            on = ax0[k] + np.hypot(A[k, 0], A[k, 1]) * r0 > b[k]
        live[k] = 1 if on else 0
        if on:
            nl += 1
            one = k
    return nl, one


@_njit
def _project(A, b, k, va, wa):
    """``x0 = (va, wa)`` projected on the line of constraint ``k`` (it is violated): ``(x, y, 0)``."""
    ax, ay = A[k, 0], A[k, 1]
    f = (ax * va + ay * wa - b[k]) / (ax * ax + ay * ay)
    return va - f * ax, wa - f * ay, 0.0


@_njit
def filter_rows(qx, qy, ux, uy, idx, valid, act, commanded, v, w, inflate, priority, use_priority,
                D, l, lam, gamma, walls, use_walls, reach, driftx, drifty, active, violation, resting, use_resting):
    """Filter the commands ``v, w`` of the robots ``act`` in place (see :func:`.safety.barrier_filter`
    for the meaning of every argument; ``commanded``: movable with a known heading, the robots that
    take a share of a pair's budget). Sets ``active`` and ``violation`` for every robot whose
    nominal command broke a constraint."""
    K = idx.shape[1]
    M = K + 4
    A = np.empty((M, 2))
    b = np.empty(M)
    ax0 = np.empty(M)
    live = np.empty(M, dtype=np.int64)
    cand = 1 + M + M * (M - 1) // 2
    cx, cy = np.empty(cand), np.empty(cand)
    coef = -2.0 * l / lam
    for r in range(act.shape[0]):
        i = act[r]
        va, wa = v[i], lam * w[i]
        m = 0
        for c in range(K):
            if not valid[i, c]:
                continue
            j = idx[i, c]
            dx, dy = qx[i] - qx[j], qy[i] - qy[j]
            rad = D + inflate[i] + inflate[j]
            h = dx * dx + dy * dy - rad * rad
            if not commanded[j]:
                share = 1.0
            elif use_priority:
                share = priority[i] / (priority[i] + priority[j])
            else:
                share = 0.5
            # conj(d) u: its real part d.u, its imaginary part d.(-i u) (the mirrored left normal)
            du_re = dx * ux[i] + dy * uy[i]
            du_im = dx * uy[i] - dy * ux[i]
            A[m, 0], A[m, 1] = -2.0 * du_re, coef * du_im
            b[m] = share * gamma * h
            if use_resting and resting[i] and resting[j] and b[m] < 0.0:
                b[m] = 0.0  # two robots at rest: closing is barred, parting not asked
            m += 1
        pairs = m  # rows before this are pairs, after it walls
        if use_walls:
            # The four sides, inward normals 1, -1, i, -i: conj(n) u and conj(n) drift.
            for s in range(4):
                if s == 0:
                    hw, nre, nim, dr = qx[i] - walls[0], ux[i], uy[i], driftx[i]
                elif s == 1:
                    hw, nre, nim, dr = walls[1] - qx[i], -ux[i], -uy[i], -driftx[i]
                elif s == 2:
                    hw, nre, nim, dr = qy[i] - walls[2], uy[i], -ux[i], drifty[i]
                else:
                    hw, nre, nim, dr = walls[3] - qy[i], -uy[i], ux[i], -drifty[i]
                hw -= l + inflate[i]
                if hw < reach:
                    A[m, 0], A[m, 1] = -nre, (-l / lam) * nim
                    b[m] = gamma * hw + dr
                    m += 1
        bad = False
        worst = -np.inf
        inside = False
        for k in range(m):
            ax0[k] = A[k, 0] * va + A[k, 1] * wa
            if ax0[k] > b[k]:
                bad = True
            worst = max(worst, ax0[k] - b[k])
            if b[k] < 0.0:
                inside = True
        if not bad:
            continue
        r0 = np.hypot(va, wa)
        nl, one = _mark_live(A, b, ax0, r0, inside, live, m)
        if nl == 0:  # only degenerate constraints (coincident points): keep x0
            xv, xw, vi = va, wa, max(worst, 0.0)
        elif nl == 1:  # the projection on the one live line (it is violated)
            xv, xw, vi = _project(A, b, one, va, wa)
        else:
            xv, xw, vi = _solve(A, b, m, va, wa, live, cx, cy)
            if vi > INFEASIBLE and m > pairs:
                # No command keeps both the neighbours and the view: the neighbours win (a robot
                # out of sight is held; two robots pressed together against a wall collide).
                nl, one = _mark_live(A, b, ax0, r0, inside, live, pairs)
                if nl == 1:
                    xv, xw, vi = _project(A, b, one, va, wa)
                elif nl > 1:
                    xv, xw, vi = _solve(A, b, pairs, va, wa, live, cx, cy)
        v[i], w[i] = xv, xw / lam
        active[i] = True
        violation[i] = vi


@_njit
def symmetric_lists(idx, valid):
    """Neighbour lists (N, K) made symmetric (see :func:`.safety.symmetric`): where i lists j but
    j does not list i, i is appended to j's row in extra columns. Returns ``(idx, valid)``."""
    n, k = idx.shape
    extra = np.zeros(n, dtype=np.int64)
    missing = np.zeros((n, k), dtype=np.bool_)
    width = k
    for i in range(n):
        for c in range(k):
            if not valid[i, c]:
                continue
            j = idx[i, c]
            found = False
            for e in range(k):
                if valid[j, e] and idx[j, e] == i:
                    found = True
                    break
            if not found:
                missing[i, c] = True
                extra[j] += 1
                width = max(width, k + extra[j])
    return _appended(idx, valid, missing, width)


@_njit
def _appended(idx, valid, missing, width):
    """The lists (N, k) widened to ``width``, with ``i`` appended to row ``j`` wherever ``i``
    lists ``j`` and ``missing`` says ``j`` does not list ``i``."""
    n, k = idx.shape
    out = np.zeros((n, width), dtype=np.int64)
    ok = np.zeros((n, width), dtype=np.bool_)
    fill = np.empty(n, dtype=np.int64)
    for i in range(n):
        fill[i] = k
        for c in range(k):
            out[i, c], ok[i, c] = idx[i, c], valid[i, c]
    for i in range(n):  # by row, then column: the order safety.symmetric appends in
        for c in range(k):
            if missing[i, c]:
                j = idx[i, c]
                out[j, fill[j]], ok[j, fill[j]] = i, True
                fill[j] += 1
    return out, ok


# Neighbour search on a grid of cells at least ``c`` wide: every point within ``c`` of a point
# lies in its own cell or one of the eight around it, and the three cells of a grid row next to
# it are stored together, so a query is three runs through a counting-sorted index. A k-d tree
# answers any query; this answers the fixed-radius one the filter and the contact count ask
# every tick in a fraction of its time (1000 robots: ~0.15 ms against 1.6-4.8 ms for the tree's
# k-nearest query). The grid spans the points' bounding box; where that would take more than
# four cells per point (a far outlier) the cells grow, which costs candidates, never answers.


@_njit
def _cells(wx, wy, c, n):
    """``(nx, ny, c)``: columns and rows of cells at least ``c`` wide over a box ``wx`` by ``wy``,
    no more than ``4 n + 64`` cells (a far outlier makes them larger: it costs candidates, never
    answers). Sized in floats before any integer, so coordinates as large as 1e300 cannot
    overflow the count (they wrote past the end of the cell array); a box wider than a float
    holds, or an infinite ``c``, is one cell; ``c = 0`` (no pair is that near) any size."""
    if not c > 0.0:
        c = 1.0
    if not (math.isfinite(wx) and math.isfinite(wy)) or c == math.inf:
        return 1, 1, math.inf
    cap = 4 * n + 64
    while (wx / c + 1.0) * (wy / c + 1.0) > 4.0 * cap:  # then the integer count is above cap too
        c *= 1.5
    nx, ny = int(wx / c) + 1, int(wy / c) + 1
    while nx * ny > cap:
        c *= 1.5
        nx, ny = int(wx / c) + 1, int(wy / c) + 1
    return nx, ny, c


@_njit
def _cell(offset, c, cells):
    """The cell (0 to ``cells - 1``) of a point ``offset`` >= 0 from the grid's origin."""
    if c == math.inf:
        return 0
    return min(int(offset / c), cells - 1)


@_njit
def _grid(x, y, c):
    """``(ix, iy, order, start, ny)``: each point's cell (-1: not finite), the points sorted by
    cell, and where each cell's run starts in ``order`` (cell id ``ix * ny + iy``)."""
    n = x.shape[0]
    ix, iy, order, start, ny, _, _, _ = _grid_of(x, y, c, np.ones(n, dtype=np.bool_), np.zeros(n, dtype=np.int64), 1)
    return ix, iy, order, start, ny


@_njit
def _grid_of(x, y, c, use, layer, layers):
    """:func:`_grid` of the finite points with ``use`` (the others get cell -1), and the grid's
    origin and cell size ``(..., x0, y0, c)``, so that other points can be placed in it. Each
    point also lies in one of ``layers`` layers (``layer``, 0 to ``layers - 1``), stored one
    after another: cell id ``layer * nx * ny + ix * ny + iy``."""
    n = x.shape[0]
    x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
    for i in range(n):
        if use[i] and np.isfinite(x[i]) and np.isfinite(y[i]):
            x0, x1 = min(x0, x[i]), max(x1, x[i])
            y0, y1 = min(y0, y[i]), max(y1, y[i])
    if not x0 <= x1:
        x0 = x1 = y0 = y1 = 0.0
    nx, ny, c = _cells(x1 - x0, y1 - y0, c, n)
    cells = nx * ny
    ix = np.full(n, -1, dtype=np.int64)
    iy = np.full(n, -1, dtype=np.int64)
    count = np.zeros(layers * cells + 1, dtype=np.int64)
    for i in range(n):
        if use[i] and np.isfinite(x[i]) and np.isfinite(y[i]):
            ix[i], iy[i] = _cell(x[i] - x0, c, nx), _cell(y[i] - y0, c, ny)
            count[layer[i] * cells + ix[i] * ny + iy[i] + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    order = np.empty(start[-1], dtype=np.int64)
    for i in range(n):
        if ix[i] >= 0:
            cell = layer[i] * cells + ix[i] * ny + iy[i]
            order[fill[cell]] = i
            fill[cell] += 1
    return ix, iy, order, start, ny, x0, y0, c


@_njit
def _keep_nearest(bd, bj, cnt, k, d2, j):
    """Insert ``(d2, j)`` into the ``cnt`` best so far (``bd``, ``bj``: sorted by distance, then
    index; at most ``k``) if it is among the ``k`` smallest in that order; the new count. The
    order is total, so the lists do not depend on the order the points are visited in."""
    if cnt == k and (d2 > bd[k - 1] or (d2 == bd[k - 1] and j > bj[k - 1])):
        return cnt
    t = cnt if cnt < k else k - 1
    while t > 0 and (bd[t - 1] > d2 or (bd[t - 1] == d2 and bj[t - 1] > j)):
        bd[t], bj[t] = bd[t - 1], bj[t - 1]
        t -= 1
    bd[t], bj[t] = d2, j
    return cnt + 1 if cnt < k else cnt


@_njit
def knn_within(x, y, k, reach):
    """The ``k`` nearest other points strictly within ``reach`` of each point, nearest first
    (equal distances: lower index first): ``(idx (N, k), valid (N, k))``; the lists
    :func:`.safety.nearest_neighbours` gives, up to the order of equal distances (it keeps
    the pairs' order there)."""
    n = x.shape[0]
    idx = np.zeros((n, k), dtype=np.int64)
    valid = np.zeros((n, k), dtype=np.bool_)
    if n < 2 or k <= 0:
        return idx, valid
    ix, iy, order, start, ny = _grid(x, y, reach)
    nx = (start.shape[0] - 1) // ny
    bd = np.empty(k)
    bj = np.empty(k, dtype=np.int64)
    r2 = reach * reach
    for i in range(n):
        if ix[i] < 0:
            continue
        cnt = 0
        for gx in range(max(ix[i] - 1, 0), min(ix[i] + 2, nx)):
            row = gx * ny
            for s in range(start[row + max(iy[i] - 1, 0)], start[row + min(iy[i] + 2, ny)]):
                j = order[s]
                if j == i:
                    continue
                ex, ey = x[i] - x[j], y[i] - y[j]
                d2 = ex * ex + ey * ey
                if d2 < r2:
                    cnt = _keep_nearest(bd, bj, cnt, k, d2, j)
        for t in range(cnt):
            idx[i, t], valid[i, t] = bj[t], True
    return idx, valid


@_njit
def _pairs_pass(x, y, r2, ix, iy, order, start, ny, pi, pj, pd, store):
    """Count (and with ``store``, write) the pairs ``i < j`` closer than ``sqrt(r2)``."""
    n = x.shape[0]
    nx = (start.shape[0] - 1) // ny
    m = 0
    for i in range(n):
        if ix[i] < 0:
            continue
        for gx in range(max(ix[i] - 1, 0), min(ix[i] + 2, nx)):
            row = gx * ny
            for s in range(start[row + max(iy[i] - 1, 0)], start[row + min(iy[i] + 2, ny)]):
                j = order[s]
                ex, ey = x[i] - x[j], y[i] - y[j]
                d2 = ex * ex + ey * ey
                # distance first: "j > i" alone is a coin toss the branch predictor loses half
                # the time, "near" is rare and predictable (a pass at 1000 points: 75 -> 57 us)
                if d2 < r2 and j > i:
                    if store:
                        pi[m], pj[m], pd[m] = i, j, np.sqrt(d2)
                    m += 1
    return m


@_njit
def pairs_within(x, y, r):
    """Every pair ``i < j`` strictly closer than ``r``: ``(i, j, distance)``."""
    ix, iy, order, start, ny = _grid(x, y, r)
    none_i, none_d = np.empty(0, dtype=np.int64), np.empty(0)
    m = _pairs_pass(x, y, r * r, ix, iy, order, start, ny, none_i, none_i, none_d, False)
    pi, pj, pd = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m)
    _pairs_pass(x, y, r * r, ix, iy, order, start, ny, pi, pj, pd, True)
    return pi, pj, pd


@_njit
def _neighbours_pass(x, y, who, r2, qx, qy, order, start, ny, out_b, out_j, store):
    """Count (and with ``store``, write) the pairs :func:`neighbours_of` gives; ``qx, qy``: each
    query's cell in the grid of the points it may list (which may lie beyond it)."""
    nx = (start.shape[0] - 1) // ny
    m = 0
    for b in range(who.shape[0]):
        i = who[b]
        if qx[b] < -1 or qx[b] > nx or qy[b] < -1 or qy[b] > ny:
            continue  # no cell of the grid within one of it (also: not finite)
        first = m
        for gx in range(max(qx[b] - 1, 0), min(qx[b] + 2, nx)):
            row = gx * ny
            for s in range(start[row + max(qy[b] - 1, 0)], start[row + min(qy[b] + 2, ny)]):
                j = order[s]
                ex, ey = x[i] - x[j], y[i] - y[j]
                if ex * ex + ey * ey < r2 and j != i:  # the rare, predictable test first
                    if store:  # into this query's run, kept sorted by j
                        out_b[m] = b
                        t = m
                        while t > first and out_j[t - 1] > j:
                            out_j[t] = out_j[t - 1]
                            t -= 1
                        out_j[t] = j
                    m += 1
    return m


@_njit
def neighbours_of(x, y, who, among, r):
    """For each query ``who[b]``, the points ``j`` with ``among[j]``, ``j != who[b]``, strictly
    within ``r`` of it: ``(b, j)`` ordered by ``b``, then ``j`` (the order ``np.nonzero`` gives
    on the dense (B, N) block it replaces). Only the points ``among`` enter the grid: the
    robots standing still, say, when moving ones ask which stand in their way."""
    _, _, order, start, ny, x0, y0, c = _grid_of(x, y, r, among, np.zeros(x.shape[0], dtype=np.int64), 1)
    nx = (start.shape[0] - 1) // ny
    qx, qy = np.empty(who.shape[0], dtype=np.int64), np.empty(who.shape[0], dtype=np.int64)
    for b in range(who.shape[0]):
        i = who[b]
        if c == math.inf:  # one cell holds every point
            qx[b] = qy[b] = 0 if np.isfinite(x[i]) and np.isfinite(y[i]) else -2
        elif np.isfinite(x[i]) and np.isfinite(y[i]):
            # floor, not truncation: a query left of the grid's origin lies in a negative cell
            # (clamped as floats: one 1e300 away must not overflow the integer)
            qx[b] = int(min(max(math.floor((x[i] - x0) / c), -2.0), nx + 1.0))
            qy[b] = int(min(max(math.floor((y[i] - y0) / c), -2.0), ny + 1.0))
        else:
            qx[b] = qy[b] = -2
    none = np.empty(0, dtype=np.int64)
    m = _neighbours_pass(x, y, who, r * r, qx, qy, order, start, ny, none, none, False)
    out_b, out_j = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64)
    _neighbours_pass(x, y, who, r * r, qx, qy, order, start, ny, out_b, out_j, True)
    return out_b, out_j


ONCOMING_SECTORS: int = 8  # directions of travel the oncoming rule's grid is split into


@_njit
def oncoming_turns(x, y, vx, vy, who, radius, horizon, head_on_cos, reach, side_bias):
    """:func:`.safety.oncoming_turns` robot by robot over a cell grid (the same pairs, tests
    and tie rule; square roots only for pairs in conflict): at 1000 robots the numpy pair
    arrays cost 1.5 ms a tick.

    Only moving robots are traffic, so only they enter the grid, and each cell's robots are
    kept apart by their direction of travel (:data:`ONCOMING_SECTORS` sectors): a robot visits
    only the sectors within ``acos(head_on_cos)`` of its opposite, 3-4 of 8. At 1000 robots
    that is 0.42 -> 0.24 ms a tick; finer sectors or cells cost more in short, unpredictable
    loops than they save in robots visited (16 sectors of half-reach cells: 0.30 ms)."""
    n = x.shape[0]
    out = np.zeros(n)
    S = ONCOMING_SECTORS
    turn = 2.0 * math.pi
    moving = np.zeros(n, dtype=np.bool_)
    sector = np.zeros(n, dtype=np.int64)
    for j in range(n):
        if vx[j] != 0.0 or vy[j] != 0.0:
            moving[j] = True
            sector[j] = min(int((math.atan2(vy[j], vx[j]) + math.pi) / turn * S), S - 1)
    ix, iy, order, start, ny, _, _, _ = _grid_of(x, y, reach, moving, sector, S)
    cells = (start.shape[0] - 1) // S
    nx = cells // ny
    # the points in (sector, cell) order: the inner loop then reads memory in sequence
    m = order.shape[0]
    xs, ys, vxs, vys, ss = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for s in range(m):
        j = order[s]
        xs[s], ys[s], vxs[s], vys[s] = x[j], y[j], vx[j], vy[j]
        ss[s] = math.hypot(vx[j], vy[j])
    # The cone of directions a robot's oncoming traffic may have, about its opposite (a little
    # wider, for the rounding of the angles: the dot-product test below still decides).
    if head_on_cos <= -1.0:
        half = math.pi
    else:
        half = math.acos(min(head_on_cos, 1.0)) + 1e-6
    r2 = reach * reach
    rad2 = radius * radius
    for b in range(who.shape[0]):
        i = who[b]
        if ix[i] < 0:
            continue  # not seen, or not moving
        xi, yi, vxi, vyi = x[i], y[i], vx[i], vy[i]
        si = math.hypot(vxi, vyi)
        rightward = 0.0
        leftward = 0.0
        away = math.atan2(vyi, vxi)  # its opposite is away + pi: sectors from (away - half) + pi on
        k_lo = int(math.floor((away - half + math.pi + math.pi) / turn * S))
        k_hi = int(math.floor((away + half + math.pi + math.pi) / turn * S))
        if k_hi - k_lo >= S - 1:
            k_lo, k_hi = 0, S - 1
        for kk in range(k_lo, k_hi + 1):
            base = (kk % S) * cells
            for gx in range(max(ix[i] - 1, 0), min(ix[i] + 2, nx)):
                row = base + gx * ny
                for s in range(start[row + max(iy[i] - 1, 0)], start[row + min(iy[i] + 2, ny)]):
                    dx, dy = xs[s] - xi, ys[s] - yi
                    if dx * dx + dy * dy >= r2:
                        continue
                    if not -(vxi * vxs[s] + vyi * vys[s]) > head_on_cos * si * ss[s]:
                        continue  # not oncoming (nor i itself: its own velocity is not opposite)
                    wx, wy = vxs[s] - vxi, vys[s] - vyi
                    closing = -(dx * wx + dy * wy)
                    if not closing > 0.0:
                        continue
                    t = min(closing / max(wx * wx + wy * wy, 1e-300), horizon)
                    ex, ey = dx + wx * t, dy + wy * t
                    if not ex * ex + ey * ey < rad2:
                        continue
                    right = ey * (vxi / si) - ex * (vyi / si)  # + where j passes on i's right
                    dist = max(math.sqrt(dx * dx + dy * dy), 1e-300)
                    if right > side_bias * radius:
                        leftward = max(leftward, math.asin(min((radius - right) / dist, 1.0)))
                    else:
                        rightward = max(rightward, math.asin(min((radius + right) / dist, 1.0)))
        out[i] = -leftward if leftward > rightward else rightward
    return out


@_njit
def candidate_lists(x, y, r):
    """Every other point strictly within ``r`` of each point, as compressed rows: point ``i``'s
    are ``cand[start[i]:start[i + 1]]`` (in no particular order)."""
    n = x.shape[0]
    pi, pj, _ = pairs_within(x, y, r)
    start = np.zeros(n + 1, dtype=np.int64)
    for t in range(pi.shape[0]):
        start[pi[t] + 1] += 1
        start[pj[t] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:-1].copy()
    cand = np.empty(start[n], dtype=np.int64)
    for t in range(pi.shape[0]):
        i, j = pi[t], pj[t]
        cand[fill[i]] = j
        fill[i] += 1
        cand[fill[j]] = i
        fill[j] += 1
    return start, cand


@_njit
def pairs_in_lists(x, y, r, start, cand):
    """:func:`pairs_within` ``(x, y, r)`` with each point's search limited to its candidates
    ``cand[start[i]:start[i + 1]]`` (which list both ways round): every pair ``i < j``
    strictly closer than ``r`` among them, ``(i, j, distance)``, ordered by ``i``."""
    n = x.shape[0]
    r2 = r * r
    m = 0
    for i in range(n):
        for s in range(start[i], start[i + 1]):
            j = cand[s]
            ex, ey = x[i] - x[j], y[i] - y[j]
            if ex * ex + ey * ey < r2 and j > i:
                m += 1
    pi, pj, pd = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m)
    m = 0
    for i in range(n):
        for s in range(start[i], start[i + 1]):
            j = cand[s]
            ex, ey = x[i] - x[j], y[i] - y[j]
            d2 = ex * ex + ey * ey
            if d2 < r2 and j > i:
                pi[m], pj[m], pd[m] = i, j, np.sqrt(d2)
                m += 1
    return pi, pj, pd


@_njit
def largest_move(x, y, x0, y0):
    """The largest distance any point moved from ``(x0, y0)``; infinite if the sizes differ or a
    point became, or stopped being, finite."""
    n = x.shape[0]
    if x0.shape[0] != n:
        return np.inf
    worst = 0.0
    for i in range(n):
        now = np.isfinite(x[i]) and np.isfinite(y[i])
        then = np.isfinite(x0[i]) and np.isfinite(y0[i])
        if now != then:
            return np.inf
        if now:
            ex, ey = x[i] - x0[i], y[i] - y0[i]
            worst = max(worst, ex * ex + ey * ey)
    return np.sqrt(worst)


@_njit
def symmetric_knn_in_lists(x, y, k, reach, start, cand):
    """``symmetric_lists(*knn_within(x, y, k, reach))`` with each point's search limited to its
    candidates ``cand[start[i]:start[i + 1]]``: the same lists whenever those hold every point
    now within ``reach`` (a list's order is ``(distance, index)``, whatever the order visited).
    Whether j lists i needs no search of j's row: it does iff j's list has room or ``(d_ij, i)``
    comes before j's last entry -- one comparison where the search was a loop of unpredictable
    branches (1000 robots: 0.17 ms a tick)."""
    n = x.shape[0]
    idx = np.zeros((n, k), dtype=np.int64)
    dist = np.zeros((n, k))
    cnt = np.zeros(n, dtype=np.int64)
    r2 = reach * reach
    for i in range(n if n >= 2 and k > 0 else 0):
        if not (np.isfinite(x[i]) and np.isfinite(y[i])):
            continue
        c = 0
        bd, bj = dist[i], idx[i]
        for s in range(start[i], start[i + 1]):
            j = cand[s]
            ex, ey = x[i] - x[j], y[i] - y[j]
            d2 = ex * ex + ey * ey
            if d2 < r2:  # within reach (and finite)
                c = _keep_nearest(bd, bj, c, k, d2, j)
        cnt[i] = c
    # i lists j; does j list i? (d_ij is the same number either way round)
    extra = np.zeros(n, dtype=np.int64)
    missing = np.zeros((n, max(k, 0)), dtype=np.bool_)
    width = max(k, 0)
    for i in range(n):
        for t in range(cnt[i]):
            j = idx[i, t]
            d2 = dist[i, t]
            if cnt[j] == k and (d2 > dist[j, k - 1] or (d2 == dist[j, k - 1] and i > idx[j, k - 1])):
                missing[i, t] = True
                extra[j] += 1
                width = max(width, k + extra[j])
    valid = np.zeros((n, max(k, 0)), dtype=np.bool_)
    for i in range(n):
        valid[i, :cnt[i]] = True
    return _appended(idx, valid, missing, width)


class NeighbourCache:
    """The filter's neighbour lists, from candidate lists kept across ticks (Verlet lists).

    The k nearest neighbours within ``reach`` are searched among the points that were within
    ``reach + skin`` when the candidates were last listed; that holds every point now within
    ``reach`` as long as no point has moved more than half the unused skin since. Robots move a
    few centimetres a frame, so one listing serves many ticks, and each tick visits a point's
    ~15 candidates instead of the ~50 in the grid cells around it (1000 robots, in a run: the
    search and the symmetry 0.70 -> ~0.4 ms a tick). The lists are exactly
    :func:`knn_within`'s, made symmetric (:func:`symmetric_lists`); ``listings`` counts the times
    the candidates were listed."""

    def __init__(self, skin: float = 0.2):
        self.skin = skin  # a fraction of the reach
        self.listings = 0
        self._x0 = self._y0 = np.empty(0)
        self._r = -np.inf
        self._start = np.zeros(1, dtype=np.int64)
        self._cand = np.empty(0, dtype=np.int64)

    def lists(self, x: np.ndarray, y: np.ndarray, k: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
        self._listed(x, y, reach)
        return symmetric_knn_in_lists(x, y, k, reach, self._start, self._cand)

    def pairs(self, x: np.ndarray, y: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`pairs_within` ``(x, y, r)`` from the candidates (the same pairs, in another order)."""
        self._listed(x, y, r)
        return pairs_in_lists(x, y, r, self._start, self._cand)

    def _listed(self, x: np.ndarray, y: np.ndarray, reach: float) -> None:
        """List the candidates again unless they still hold every point within ``reach``."""
        moved = largest_move(x, y, self._x0, self._y0)
        if not (math.isfinite(self._r) and reach + 2.0 * moved <= self._r * (1.0 - 1e-9)):  # stale, never listed
            # (an infinite reach lists every time: inf <= inf would have kept lists of another size)
            self._r = reach * (1.0 + self.skin)
            self._start, self._cand = candidate_lists(x, y, self._r)
            self._x0, self._y0 = x.copy(), y.copy()
            self.listings += 1


KERNELS = (knn_within, symmetric_lists, filter_rows, pairs_within, neighbours_of, candidate_lists, largest_move,
           symmetric_knn_in_lists, oncoming_turns, pairs_in_lists) if AVAILABLE else ()


def warm() -> None:
    """Compile (or load from the disk cache) every kernel for the argument types the filter and
    the contact count pass, on a tiny problem: a cold compilation takes 10-20 s on a 2-core
    machine, which belongs before a controller's first frame, not in it."""
    if not AVAILABLE:
        return
    x = np.array([0.0, 0.5, 3.0])
    y = np.zeros(3)
    idx, valid = symmetric_lists(*knn_within(x, y, 2, 1.0))
    NeighbourCache().lists(x, y, 2, 1.0)
    NeighbourCache().pairs(x, y, 1.0)
    z = np.zeros(3)
    filter_rows(x, y, z + 1.0, z.copy(), idx, valid, np.arange(3, dtype=np.int64), np.ones(3, dtype=np.bool_),
                z + 1.0, z.copy(), z.copy(), z + 1.0, True, 0.4, 0.1, 0.1, 3.0, np.zeros(4), True, 1.0,
                z.copy(), z.copy(), np.zeros(3, dtype=np.bool_), z.copy(), np.zeros(3, dtype=np.bool_), False)
    pairs_within(x, y, 1.0)
    neighbours_of(x, y, np.arange(2, dtype=np.int64), np.ones(3, dtype=np.bool_), 1.0)
    oncoming_turns(x, y, z + 1.0, z.copy(), np.arange(2, dtype=np.int64), 0.4, 2.0, 0.7, 1.0, 0.25)
