"""A safety filter with a guarantee: control barrier functions for unicycles, one tiny QP per robot.

Why a filter and not a steering term: the gyroscopic term of eqs. (14)-(16) only *steers*, so it
cannot promise a distance (measured: ``square20`` came to 0.37 m with it alone) and its brake
deadlocks in crowds. A control barrier function (CBF) turns "stay apart" into a linear
constraint on each robot's command, and the command nearest the nominal one that meets every
constraint is a quadratic programme small enough to solve in closed form.

The look-ahead point
--------------------
A unicycle's centre cannot move sideways, so a barrier on centres constrains v only and the
robot can do nothing but stop. The point ``q = p + l u`` a distance ``l`` ahead of the centre
(``u`` the forward unit vector) is fully actuated::

    q' = v u + omega l n,    n = the robot's left normal (world sense)

so (v, omega) -> q' is invertible for ``l > 0``. With ``D = safety + 2 l + margin`` and
``|p_i - p_j| >= |q_i - q_j| - 2 l``, keeping the look-ahead points ``D`` apart keeps the centres
at least ``safety + margin`` apart.

The barrier and its split
-------------------------
``h_ij = |q_i - q_j|^2 - D^2``. Forward invariance of ``h >= 0`` holds if
``h' >= -gamma h`` (Ames et al., 2017). ``h' = 2 (q_i - q_j) . (q_i' - q_j')`` is split between
the two robots: robot i takes ``2 (q_i - q_j) . q_i' >= -s_ij gamma h``, a share ``s_ij`` of the
budget, with ``s_ij = 1/2`` when j runs the same filter, 1 when j cannot be commanded (held, not
seen, parked by its own firmware): j then contributes nothing and i may use it all. Summing the two halves gives the pairwise condition,
so every pair stays safe however many constraints a robot has (the decentralised certificates of
Wang, Ames and Egerstedt, 2017). In (v, omega) each half is one half-plane::

    a . (v, omega) <= b,   a = -2 (d.u, l d.n),   b = s gamma h,   d = q_i - q_j.

``(v, omega) = 0`` satisfies every constraint while every ``h >= 0`` (``b >= 0``): the programme
is always feasible, and scaling a feasible command towards zero keeps it feasible. That is how
the wheel and speed limits are applied: the filtered command is scaled as a whole into them,
which keeps its curvature and its safety.

The programme
-------------
Minimise ``(v - v_n)^2 + lam^2 (omega - omega_n)^2`` over the half-planes of the robot's nearest
neighbours. In two dimensions the optimum of a strictly convex QP is the unconstrained minimum,
a projection on one constraint line, or a vertex of two: :func:`qp2_batch` evaluates them all
for every robot at once and keeps the best feasible one (exact, no iterations). If measurement
noise or a lost frame has already put a pair inside ``D`` (``b < 0``), the least-violating
candidate is used: it moves the pair apart.

Discrete time and stale data: the guarantee is the continuous-time one. Between frames the
condition holds only approximately; ``margin`` (derived: one frame of travel at v_max, at least
5 % of the safety distance) absorbs that step, and ``gamma dt`` stays well below 1. Latency is
not a step: from the moment a frame is taken until its command acts, every robot keeps moving
under the commands already sent, up to ``latency x speed`` away from where the frame saw it (a
loaded 2-core machine running the stack 3x faster than real time saw 0.5 s of latency and 1.5 s
between frames, simulated time, and the robots came to 0.45 m of 0.8 m). The caller passes
that distance per robot (``inflate_m``) and each pair's radius grows by it, so the discs round
the measured points hold the true positions; frames that come seldom lower ``gamma``
(:func:`frame_gamma`). A robot coasted by the outlier gate or a lost frame acts on positions up
to 0.2 s old; the margin does not cover that in general (the suite under 10 % lost frames and
10 % dropouts never came closer than 1.04 safety distances, which is a measurement, not a
bound).

All functions take image-frame complex points (see :mod:`.frames`) and work in metres: the caller
passes the camera height. Pure numpy and scipy's k-d tree; no I/O, no state between calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .avoidance import neighbour_pairs_ij
from .homography import as_real

# From this many robots the filter runs compiled, robot by robot (barrier_kernel): at 20 robots
# that is 0.2 ms against 1.2 ms (the suite's 248 runs gave the same figures either way, and
# their mean tick fell 1.06 -> 0.79 ms); below it the numpy path serves, and the paper's small
# fleets never import numba.
KERNEL_MIN_ROBOTS = 16
# A robot coming the other way that passes farther than this share of the barrier radius on a
# robot's right is kept on its right (both turn left, apart); nearer, or on its left, both keep
# right. Dead on is the usual head-on case, and a little slack there keeps 1 px of noise from
# flipping the pair's side frame to frame. Robots standing in the way are passed the same way.
SIDE_BIAS = 0.25

# A violation above this is a programme with no solution, not rounding (the numpy and the
# compiled path round differently, at 1e-17).
INFEASIBLE = 1e-9


def compiled_kernel():
    """:mod:`.barrier_kernel` if numba is installed, else None; imported on first use, since
    numba takes half a second to import and small fleets never need it."""
    from . import barrier_kernel

    return barrier_kernel if barrier_kernel.AVAILABLE else None


@dataclass(frozen=True)
class SafetyParams:
    """The filter's design, in metres and seconds. ``safety_m``: centre distance to keep;
    ``lookahead_m``: ``l`` above; ``margin_m``: added to the barrier radius for the frame step
    and noise; ``gamma``: barrier rate (1/s); ``neighbours``: nearest neighbours constrained per
    robot (six touch a disc in the plane); ``weight_m``: ``lam``, how a turn costs against a
    change of speed (m per rad); ``step_share``: the largest part of a pair's barrier one frame
    may use up, ``gamma T <= step_share`` for a frame period ``T`` (see :func:`frame_gamma`)."""

    safety_m: float = 0.8
    lookahead_m: float = 0.1
    margin_m: float = 0.05
    gamma: float = 3.0
    neighbours: int = 6
    weight_m: float = 0.1
    step_share: float = 0.5

    @property
    def radius_m(self) -> float:
        """``D``: the distance kept between look-ahead points."""
        return self.safety_m + 2.0 * self.lookahead_m + self.margin_m


def frame_gamma(params: SafetyParams, period_s: float) -> float:
    """The barrier rate for frames ``period_s`` apart: ``gamma``, or less when frames come so
    seldom that ``gamma T`` would exceed ``step_share``.

    A command is held for a whole frame, so the condition that holds is the discrete one,
    ``h_{k+1} >= (1 - gamma T) h_k`` to first order: with ``gamma T`` near or above 1 a pair
    can close its whole gap, or overshoot it, in one frame. At the nominal rate (30 Hz,
    ``gamma`` 3) ``gamma T`` is 0.1 and nothing changes; a starved camera or controller (1.5 s
    between frames was measured on a loaded machine) makes the filter wait for it."""
    if period_s > 0.0 and params.gamma * period_s > params.step_share:
        return params.step_share / period_s
    return params.gamma


@dataclass(frozen=True)
class Limits:
    """What the robot can do: ``|v| <= v_max``, ``|omega| <= omega_max`` and, for a differential
    drive, ``|v| + |omega| wheel_base / 2 <= wheel_max`` (each wheel's rim speed)."""

    v_max: float = 1.0
    omega_max: float = 3.0
    wheel_base_m: float | None = None
    wheel_max_mps: float | None = None


def scale_into_limits(v: float, w: float, v_max: float, omega_max: float,
                      wheels: tuple[float, float] | None = None) -> tuple[float, float]:
    """``(v, omega)`` scaled together into the limits: one factor keeps the curvature, so a
    robot asked for more than it can do still drives the path the controller planned (clipping
    each alone would turn it onto another). ``wheels`` = (base m, rim speed m/s) of a
    differential drive: ``|v| + |omega| base / 2 <= rim``.

    >>> scale_into_limits(2.0, 1.0, 1.0, 3.0)
    (1.0, 0.5)
    """
    use = max(abs(v) / v_max, abs(w) / omega_max, 1.0)
    if wheels is not None:
        base, rim = wheels
        use = max(use, (abs(v) + abs(w) * 0.5 * base) / rim)
    return v / use, w / use


def feasible_scale(v: np.ndarray, omega: np.ndarray, lim: Limits) -> np.ndarray:
    """Largest ``k`` in [0, 1] per robot with ``k (v, omega)`` inside the limits: one factor for
    both, so the curvature ``omega / v`` is kept."""
    # Each limit as "usage" (1 = at the limit); the largest usage above 1 sets the scale.
    use = np.maximum(np.abs(v) * (1.0 / lim.v_max), np.abs(omega) * (1.0 / lim.omega_max))
    if lim.wheel_base_m is not None and lim.wheel_max_mps is not None:
        wheel = (np.abs(v) + np.abs(omega) * (0.5 * lim.wheel_base_m)) * (1.0 / lim.wheel_max_mps)
        np.maximum(use, wheel, out=use)
    np.maximum(use, 1.0, out=use)
    return 1.0 / use


def saturate(v: np.ndarray, omega: np.ndarray, lim: Limits) -> tuple[np.ndarray, np.ndarray]:
    """``(v, omega)`` scaled together into the limits (:func:`feasible_scale`)."""
    k = feasible_scale(v, omega, lim)
    return v * k, omega * k


_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def qp2_batch(a: np.ndarray, b: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact solutions of ``min |x - x0|^2 s.t. a[r, k] . x <= b[r, k]`` for R independent
    two-variable programmes with K half-planes each (pad with ``a = 0, b = 1``).

    ``a`` (R, K, 2), ``b`` (R, K), ``x0`` (R, 2) -> ``x`` (R, 2) and the largest constraint
    violation of the chosen point (R,) (0 when feasible). Candidates: ``x0``, its projection on
    each line, each pairwise intersection; the nearest feasible one is optimal (in 2-D the
    active set of a strictly convex QP has at most two constraints in general position). Where
    none is feasible, the candidate with the smallest violation is returned.

    >>> x, viol = qp2_batch(np.array([[[1.0, 0.0]]]), np.array([[0.5]]), np.array([[2.0, 1.0]]))
    >>> x.tolist(), viol.tolist()
    ([[0.5, 1.0]], [0.0])
    """
    ax, ay = a[..., 0], a[..., 1]
    x0x, x0y = x0[:, :1], x0[:, 1:]
    R, K = b.shape
    nrm2 = ax * ax + ay * ay
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (ax * x0x + ay * x0y - b) / nrm2  # projection of x0 on each line (NaN: padding)
        px, py = x0x - f * ax, x0y - f * ay
        if K >= 2:
            if K not in _PAIRS:
                _PAIRS[K] = np.triu_indices(K, k=1)
            i, j = _PAIRS[K]
            axi, ayi, axj, ayj, bi, bj = ax[:, i], ay[:, i], ax[:, j], ay[:, j], b[:, i], b[:, j]
            det = axi * ayj - ayi * axj
            det[np.abs(det) < 1e-12] = np.nan  # parallel lines: no vertex
            vx = (bi * ayj - bj * ayi) / det
            vy = (axi * bj - axj * bi) / det
            cx = np.concatenate([x0x, px, vx], axis=1)
            cy = np.concatenate([x0y, py, vy], axis=1)
        else:
            cx, cy = np.concatenate([x0x, px], axis=1), np.concatenate([x0y, py], axis=1)
        viol = (ax[:, None, :] * cx[:, :, None] + ay[:, None, :] * cy[:, :, None] - b[:, None, :]).max(axis=2)
    viol[np.isnan(viol)] = np.inf
    tol = 1e-9 * (1.0 + np.abs(np.where(nrm2 > 0.0, b, 0.0)).max(axis=1, keepdims=True))  # padding aside
    cost = (cx - x0x) ** 2 + (cy - x0y) ** 2
    feasible = viol <= tol
    best = np.argmin(np.where(feasible, cost, np.inf), axis=1)
    none = ~feasible.any(axis=1)
    if none.any():
        best[none] = np.argmin(viol[none], axis=1)
    rows = np.arange(R)
    return np.column_stack([cx[rows, best], cy[rows, best]]), np.maximum(viol[rows, best], 0.0)


def nearest_neighbours(q: np.ndarray, k: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest other points within ``reach`` of each complex point (N,): indices
    (N, k) and a mask of valid entries (N, k). The pairs within reach come from the avoidance
    term's search (all pairs for small N, a k-d tree beyond); each robot's are then sorted by
    distance and the first k kept."""
    n = q.shape[0]
    k = min(k, n - 1)
    idx = np.zeros((n, max(k, 0)), dtype=np.int64)
    ok = np.zeros((n, max(k, 0)), dtype=bool)
    if k <= 0:
        return idx, ok
    i, j, _, dist = neighbour_pairs_ij(q, reach)
    o = np.argsort(i + dist * (0.999 / reach), kind="stable")  # by robot, then by distance (dist < reach)
    i, j = i[o], j[o]
    rank = np.arange(i.size) - np.searchsorted(i, i)
    keep = rank < k
    idx[i[keep], rank[keep]] = j[keep]
    ok[i[keep], rank[keep]] = True
    return idx, ok


def neighbours_of(q: np.ndarray, who: np.ndarray, r: float, among: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """For each query ``who[b]`` the points ``j`` of ``q`` (complex, (N,); only where ``among``,
    if given) other than itself strictly within ``r``: ``(b, j)``, by ``b`` then ``j``. The
    deadlock rules ask it of the held robots every tick; a dense (B, N) block is quick for a
    few robots and quadratic for a fleet, so large ones use the compiled cell grid."""
    n = q.shape[0]
    who = np.asarray(who, dtype=np.int64)
    if n >= KERNEL_MIN_ROBOTS and (kernel := compiled_kernel()) is not None:
        ok = np.ones(n, dtype=bool) if among is None else np.ascontiguousarray(among, dtype=bool)
        return kernel.neighbours_of(np.ascontiguousarray(q.real), np.ascontiguousarray(q.imag), who, ok, float(r))
    near = np.abs(q[None, :] - q[who, None]) < r
    if among is not None:
        near &= among[None, :]
    near[np.arange(who.size), who] = False
    return np.nonzero(near)


def oncoming_turns(q: np.ndarray, vel: np.ndarray, who: np.ndarray, radius_m: float, horizon_s: float,
                   head_on_cos: float = 0.7) -> np.ndarray:
    """Per robot (rad, + right, image angles): the turn that takes it clear of robots coming the
    other way within ``horizon_s``, before the barrier has to -- away from the side each passes
    on, and to the right when one comes (nearly) dead on: the rule of the road.

    ``q`` (N,) complex positions (metres, image frame); ``vel`` (N,) complex velocities the
    robots are about to drive (nominal commands, not yet filtered; non-finite: not traffic);
    ``who`` (N,) bool: robots that may be turned. A pair is oncoming when their velocities are
    within ``acos(head_on_cos)`` of opposite and both move. Held on straight lines, its closest
    approach ``e`` (j from i) comes within ``(0, horizon_s]``; if ``|e|`` is inside the barrier
    radius ``D``, robot i turns by ``asin(g / |q_j - q_i|)``, ``g`` the sideways offset still
    missing: ``D - r`` to the left when j passes at ``r > SIDE_BIAS D`` on its right, else
    ``D + r`` to the right (``r`` signed, + right). Seen from j the pair is the same, so both
    turn the same way round and apart; each turn alone would about half clear ``D``, both
    together clear it. Small at range, growing as they close, zero once passing; per robot the
    largest turn (the right one on a tie).

    Why: the barrier acts only when a pair is already close, and two robots meeting head-on
    are symmetric: the filter slows both along the line between them and neither turns (the
    issue's swap, omega = 0, v = 0), until the deadlock rules notice 0.4 s later and they back
    off and retry. Swapping rows of the suite took 2.1x the physical limit (median) that way."""
    out = np.zeros(q.shape[0])
    vel = np.where(np.isfinite(vel), vel, 0.0)  # a robot of unknown heading: not traffic
    idx = np.flatnonzero(who & np.isfinite(q))
    speed = np.abs(vel)
    if idx.size == 0 or horizon_s <= 0.0:
        return out
    reach = radius_m + 2.0 * horizon_s * float(speed.max(initial=0.0))
    if q.shape[0] >= KERNEL_MIN_ROBOTS and (kernel := compiled_kernel()) is not None:
        c_ = np.ascontiguousarray
        return kernel.oncoming_turns(c_(q.real), c_(q.imag), c_(vel.real), c_(vel.imag), idx.astype(np.int64),
                                     float(radius_m), float(horizon_s), float(head_on_cos), float(reach),
                                     float(SIDE_BIAS))
    b, j = neighbours_of(q, idx, reach)
    if not b.size:
        return out
    i = idx[b]
    vi, vj = vel[i], vel[j]
    moving = (speed[i] > 0.0) & (speed[j] > 0.0)
    opposite = -(vi.real * vj.real + vi.imag * vj.imag) > head_on_cos * speed[i] * speed[j]
    d = q[j] - q[i]
    w = vj - vi
    closing = -(d.real * w.real + d.imag * w.imag)  # > 0: the pair is getting closer
    t = np.minimum(closing / np.maximum(w.real * w.real + w.imag * w.imag, 1e-300), horizon_s)
    e = d + w * t  # j from i at their closest approach
    conflict = moving & opposite & (closing > 0.0) & (e.real * e.real + e.imag * e.imag < radius_m * radius_m)
    ui = vi / np.where(moving, speed[i], 1.0)
    right = e.imag * ui.real - e.real * ui.imag  # Im(e conj(u_i)): + where j passes on i's right (i u is right)
    left_of_it = right > SIDE_BIAS * radius_m
    gap = np.where(left_of_it, radius_m - right, radius_m + right)
    size = np.arcsin(np.minimum(gap / np.maximum(np.abs(d), 1e-300), 1.0))
    turn = np.where(conflict, np.where(left_of_it, -size, size), 0.0)
    # pairs come ordered by b: per robot the largest turn is a segment maximum (np.maximum.at
    # was half of this function's time at 1000 robots), the right one on a tie
    first = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    rightward = np.maximum.reduceat(np.maximum(turn, 0.0), first)
    leftward = np.maximum.reduceat(np.maximum(-turn, 0.0), first)
    out[idx[b[first]]] = np.where(leftward > rightward, -leftward, rightward)
    return out


def turns_around_standing(q: np.ndarray, goal: np.ndarray, who: np.ndarray, standing: np.ndarray,
                          radius_m: float, reach_m: float) -> np.ndarray:
    """Per robot of ``who`` (rad, + right, image angles): the turn off its straight line to
    ``goal`` that takes that line past the robots standing in its way, tangent to their discs
    of ``radius_m`` (the barrier radius).

    ``q``, ``goal`` (N,) complex (metres, image frame); ``standing`` (N,) bool: robots that
    are not moving (parked at their goals, held at zero). One stands in the way when it is
    ahead along the line, nearer than the goal, within ``reach_m``, less than ``radius_m``
    off the line, and its disc does not hold the goal (a goal it stands on is the barrier's
    and the right of way's to settle, not a detour's). Past one at distance ``d`` and angle
    ``phi`` off the line the robot aims at ``phi +- asin(radius / d)`` (90 degrees off it once
    inside the disc: along it); past several on one side, at the largest such turn; never more
    than 90 degrees off the line. The side is the right (the rule of the road), unless every
    robot in the way stands more than ``SIDE_BIAS`` of the radius right of the line: then the
    left, the short way. So two robots meeting at one standing within ``SIDE_BIAS`` of the
    radius of their common line take opposite sides of it, each its own right, and 1 px of
    noise does not flip the side of one standing dead on; one standing farther off their line
    is on the short side for both (it is clearly right for one of them and left for the
    other), and they pass it on the same side, where the oncoming rule turns them apart.

    Why: a robot parked in the straight path is an obstacle the barrier only slides along, and
    the slide turned the robot until its goal lay behind it, so it flipped to driving backwards,
    and the slide turned it back. Two robots swapping the ends of a row of three around its
    parked middle one flipped for 7 s that way (``pass12`` of the suite: 4.2-5.8x the physical
    limit; with the turn 2.0-2.2x, 2.6-3.2x under the detector faults)."""
    out = np.zeros(q.shape[0])
    idx = np.flatnonzero(who & np.isfinite(q) & np.isfinite(goal))
    if idx.size == 0 or not standing.any():
        return out
    b, j = neighbours_of(q, idx, float(reach_m), standing & np.isfinite(q))
    if not b.size:
        return out
    i = idx[b]
    g = goal[i] - q[i]
    way = np.abs(g)
    d = (q[j] - q[i]) * (g / np.maximum(way, 1e-300)).conjugate()  # j in the frame of i's line (x: along it)
    dist = np.abs(d)
    blocks = (d.real > 0.0) & (dist < way) & (np.abs(d.imag) < radius_m) & (np.abs(goal[i] - q[j]) >= radius_m)
    if not blocks.any():
        return out
    b, d, dist = b[blocks], d[blocks], dist[blocks]
    phi = np.angle(d)
    half = np.arcsin(np.minimum(radius_m / np.maximum(dist, 1e-300), 1.0))
    first = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])  # pairs come ordered by b
    right = np.maximum.reduceat(phi + half, first)  # + is a right turn in image angles
    left = np.minimum.reduceat(phi - half, first)
    # left only when every robot in the way stands clearly right of the line (+ imag: right)
    clearly_right = np.minimum.reduceat(d.imag, first) > SIDE_BIAS * radius_m
    # never more than abeam of the goal line: inside a disc a little off the line "along it"
    # was up to 120 deg off, the robot turning its back on its goal
    out[idx[b[first]]] = np.clip(np.where(clearly_right, left, right), -0.5 * np.pi, 0.5 * np.pi)
    return out


def _column(a: np.ndarray | None, n: int, fill: float) -> np.ndarray:
    """``a`` as a contiguous float64 (n,) array, or ``fill`` everywhere when it is None."""
    return np.full(n, fill) if a is None else np.ascontiguousarray(a, dtype=float)


def symmetric(idx: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour lists (N, K) made symmetric: where i lists j but j does not list i, i is added
    to j's list in extra columns. k nearest is not a symmetric relation, and the split of a
    pair's barrier holds only if both robots take their share."""
    n, k = idx.shape
    if k == 0:
        return idx, valid
    i = np.repeat(np.arange(n), k)[valid.ravel()]
    j = idx[valid]
    codes = np.sort(i * n + j)
    rev = j * n + i
    pos = np.minimum(np.searchsorted(codes, rev), codes.size - 1)
    missing = codes[pos] != rev
    if not missing.any():
        return idx, valid
    rows, cols = j[missing], i[missing]  # row `rows` must also list `cols`
    o = np.argsort(rows, kind="stable")
    rows, cols = rows[o], cols[o]
    rank = np.arange(rows.size) - np.searchsorted(rows, rows)
    extra = int(rank.max()) + 1
    out = np.concatenate([idx, np.zeros((n, extra), dtype=idx.dtype)], axis=1)
    ok = np.concatenate([valid, np.zeros((n, extra), dtype=bool)], axis=1)
    out[rows, k + rank] = cols
    ok[rows, k + rank] = True
    return out, ok


@dataclass(slots=True)
class FilterResult:
    v: np.ndarray
    omega: np.ndarray
    active: np.ndarray  # (N,) bool: a constraint changed this robot's command
    violation: np.ndarray  # (N,) > 0 when no command met every constraint


def _solve_live(A: np.ndarray, b: np.ndarray, x0: np.ndarray, live: np.ndarray, x: np.ndarray,
                viol: np.ndarray) -> None:
    """``min |x - x0|^2 s.t. A[r, k] . x <= b[r, k]`` over the ``live`` constraints of each row
    ``r``, written into ``x`` and ``viol`` for the rows with at least one (the others are left
    as given)."""
    count = live.sum(axis=1)
    # Most robots have one live constraint: the optimum is then the projection on its line (it
    # is violated, or the robot would not be here).
    one = np.flatnonzero(count == 1)
    if one.size:
        k1 = np.argmax(live[one], axis=1)
        a1, b1 = A[one, k1], b[one, k1]
        f = (np.einsum("rc,rc->r", a1, x0[one]) - b1) / np.einsum("rc,rc->r", a1, a1)
        x[one] = x0[one] - f[:, None] * a1
        viol[one] = 0.0
    # The candidate search grows with K^2: rows go in bands of live counts, so one robot with
    # many live constraints does not make every other robot pay for them.
    lo = 1
    for hi in (2, 4, int(count.max(initial=0))):
        many = np.flatnonzero((count > lo) & (count <= hi))
        lo = max(lo, hi)
        if not many.size:
            continue
        kk = int(count[many].max())
        order = np.argsort(~live[many], axis=1, kind="stable")[:, :kk]  # live ones first
        Am = np.take_along_axis(A[many], order[..., None], axis=1)
        bm = np.take_along_axis(b[many], order, axis=1)
        pad = ~np.take_along_axis(live[many], order, axis=1)
        Am[pad] = 0.0
        bm[pad] = 1.0
        x[many], viol[many] = qp2_batch(Am, bm, x0[many])


def barrier_filter(p: np.ndarray, heading: np.ndarray, v_nom: np.ndarray, omega_nom: np.ndarray,
                   movable: np.ndarray, params: SafetyParams, limits: Limits,
                   reach_m: float | None = None, priority: np.ndarray | None = None,
                   inflate_m: np.ndarray | None = None, gamma: float | None = None,
                   walls: tuple[float, float, float, float] | None = None,
                   drift: np.ndarray | None = None, neighbours=None, resting: np.ndarray | None = None,
                   unit: np.ndarray | None = None) -> FilterResult:
    """Filter nominal commands of N robots so that every pair keeps ``params.safety_m``.

    ``p`` (N,) complex positions in metres, image frame (the calibrated image point times the
    camera height); ``heading`` (N,) image headings (NaN: unknown, treated as not movable);
    ``v_nom, omega_nom`` (N,) nominal commands (world sense: omega > 0 turns left);
    ``movable`` (N,) bool: robots this filter commands (the others are obstacles standing
    still, and their neighbours take each whole constraint). ``priority`` (N,) > 0: a pair's
    budget ``gamma h`` is split in proportion to the robots' priorities, ``s_ij = p_i / (p_i +
    p_j)`` (equal priorities: halves), so a robot with the right of way may keep closing while
    its neighbour makes room; the shares of a pair still add to one. ``inflate_m`` (N,) >= 0:
    how far each robot may have moved, unseen, since its position was measured (the latency
    times the speed of its look-ahead point under the commands in force); a pair's radius grows
    to ``D + inflate_i + inflate_j``, so the measured positions stand for discs that hold the
    true ones. ``gamma`` overrides ``params.gamma`` (:func:`frame_gamma`). ``walls`` ``(x0, x1,
    y0, y1)`` (metres, image frame): the camera's view; each robot's centre is kept inside it
    by four more barriers of the same kind on its look-ahead point, ``h = (inward distance of
    q) - l - inflate`` with the whole budget (a wall does not yield), so no robot is driven out
    of sight. A wall that has moved past a robot (the camera moved) gives ``b < 0``: the
    least-violating command then drives it back in. ``drift`` (N,) complex, m/s: how fast the
    camera's own motion carries a still point at each robot across the image; the walls stand
    still in the image, so a robot near one must outrun it: ``n . (q' + drift) >= -gamma h``.
    ``neighbours``: a :class:`.barrier_kernel.NeighbourCache` the caller keeps from tick to
    tick (the compiled path then lists candidates once for many ticks; the same lists).
    ``resting`` (N,) bool: robots at their goals as far as noise can tell (the controller
    flags those parked and commanded zero, and those within the noise band of their goals); a
    pair of them inside the radius is not pushed apart (``b = max(b, 0)``: neither may close,
    neither must part). Measured, parked neighbours whose goals stand about ``D`` apart (the
    radius is fitted to a tight target) read inside it on every other frame of noise, and the
    filter shoved them: 0.5-0.8 m driven in the last 10 s by robots at their goals. Neither
    closing, they do not approach each other; a pair with one robot not resting keeps its
    whole constraint. ``unit`` (N,) complex:
    ``exp(i heading)`` where the caller has it already (any value where the heading is unknown).
    Returns commands inside ``limits``.

    In the image, world-left is ``-i u`` (the mirror), so ``q' = v u - i l omega u``.
    """
    n = p.shape[0]
    known = np.isfinite(heading)
    v = np.where(movable & known, v_nom, 0.0)
    w = np.where(movable & known, omega_nom, 0.0)
    active = np.zeros(n, dtype=bool)
    violation = np.zeros(n)
    act = np.flatnonzero(movable & known)
    if n >= 2 and act.size:
        l = params.lookahead_m
        u = np.exp(1j * np.where(known, heading, 0.0)) if unit is None else np.where(known, unit, 1.0 + 0j)
        q = np.where(known, p + l * u, p)  # unknown heading: the centre itself
        D = params.radius_m
        reach = reach_m if reach_m is not None else D + 2.0 * (limits.v_max + 1e-9) + 2.0 * l
        if inflate_m is not None:
            reach += 2.0 * float(inflate_m.max(initial=0.0))
        g = params.gamma if gamma is None else gamma
        if n >= KERNEL_MIN_ROBOTS and (kernel := compiled_kernel()) is not None:
            c = np.ascontiguousarray  # one layout, one compiled version: no compilation mid-run
            qx, qy = c(q.real), c(q.imag)
            k = int(min(params.neighbours, n - 1))
            if neighbours is not None:
                idx, valid = neighbours.lists(qx, qy, k, float(reach))
            else:
                idx, valid = kernel.symmetric_lists(*kernel.knn_within(qx, qy, k, float(reach)))
            kernel.filter_rows(
                qx, qy, c(u.real), c(u.imag), idx, valid, c(act, dtype=np.int64), c(movable & known), v, w,
                _column(inflate_m, n, 0.0), _column(priority, n, 1.0), priority is not None, float(D), float(l),
                float(params.weight_m), float(g), c(walls if walls is not None else (0.0,) * 4, dtype=float),
                walls is not None, float(reach), _column(None if drift is None else drift.real, n, 0.0),
                _column(None if drift is None else drift.imag, n, 0.0), active, violation,
                c(resting if resting is not None else np.zeros(n, dtype=bool), dtype=np.bool_), resting is not None)
            v, w = saturate(v, w, limits)
            return FilterResult(v, w, active, violation)
        idx, valid = symmetric(*nearest_neighbours(q, params.neighbours, reach))
        near_wall = None
        if walls is not None:
            # Inward distance of each active look-ahead point to the four sides (left, right, top,
            # bottom), less what keeps the centre inside; only sides within reach constrain.
            qa = q[act]
            wall_h = np.column_stack([qa.real - walls[0], walls[1] - qa.real, qa.imag - walls[2], walls[3] - qa.imag])
            wall_h -= l if inflate_m is None else l + inflate_m[act, None]
            near_wall = wall_h < reach
        if valid.any() or (near_wall is not None and near_wall.any()):
            idx, valid = idx[act], valid[act]
            d = q[act, None] - q[idx]  # (A, K) from each neighbour to the robot
            if inflate_m is None:
                h = d.real * d.real + d.imag * d.imag - D * D
            else:
                r = D + inflate_m[act, None] + inflate_m[idx]
                h = d.real * d.real + d.imag * d.imag - r * r
            if priority is None:
                share = np.full(idx.shape, 0.5)
            else:
                pi = priority[act, None]
                share = pi / (pi + priority[idx])
            share[~(movable[idx] & known[idx])] = 1.0
            # a . (v, omega) <= b with a = -2 (d.u, l d.n), d.u = Re(conj(d) u), n = -i u; in the
            # scaled variables x = (v, lam omega) the second component is divided by lam.
            du = d.conjugate() * u[act, None]
            lam = params.weight_m
            A = np.empty(idx.shape + (2,))
            A[..., 0] = -2.0 * du.real
            A[..., 1] = (-2.0 * l / lam) * du.imag  # Re(conj(d) (-i u)) = Im(conj(d) u)
            b = share * (params.gamma if gamma is None else gamma) * h
            if resting is not None:
                b = np.where(resting[act, None] & resting[idx], np.maximum(b, 0.0), b)
            A[~valid] = 0.0
            b[~valid] = 1.0
            if near_wall is not None:
                # n . q' >= -gamma h for the inward normal n: a = -(n.u, l n.(-i u)) in (v, lam omega).
                normals = np.array([1.0, -1.0, 1j, -1j])
                nu = normals.conjugate()[None, :] * u[act, None]  # Re: n.u, Im: n.(-i u)
                Aw = np.empty(nu.shape + (2,))
                Aw[..., 0] = -nu.real
                Aw[..., 1] = (-l / lam) * nu.imag
                bw = (params.gamma if gamma is None else gamma) * wall_h
                if drift is not None:
                    bw += (normals.conjugate()[None, :] * drift[act, None]).real
                Aw[~near_wall] = 0.0
                bw[~near_wall] = 1.0
                A = np.concatenate([A, Aw], axis=1)
                b = np.concatenate([b, bw], axis=1)
            va, wa = v[act], lam * w[act]
            # Only robots whose nominal command breaks a constraint need the programme.
            ax0 = A[..., 0] * va[:, None] + A[..., 1] * wa[:, None]
            bad = (ax0 > b).any(axis=1)
            if bad.any():
                A, b, ax0 = A[bad], b[bad], ax0[bad]
                x0 = np.column_stack([va[bad], wa[bad]])
                # Zero is feasible (every b >= 0), so the optimum lies within |x0| of x0: a
                # constraint that holds on that whole disc cannot be active, and only the others
                # enter the programme. A robot already inside a barrier (some b < 0) keeps all.
                r0 = np.hypot(x0[:, 0], x0[:, 1])[:, None]
                live = ax0 + np.hypot(A[..., 0], A[..., 1]) * r0 > b
                inside = (b < 0).any(axis=1)
                if inside.any():
                    live[inside] = (A[inside] != 0).any(axis=-1)
                # Rows with no live constraint (only degenerate ones: coincident points) keep x0.
                x, viol = x0.copy(), np.maximum((ax0 - b).max(axis=1), 0.0)
                _solve_live(A, b, x0, live, x, viol)
                if near_wall is not None:
                    # No command keeps both the neighbours and the view: the neighbours win (a
                    # robot out of sight is held; two robots pressed together against a wall
                    # collide). The programme again on the pair rows alone, as the kernel does.
                    K = idx.shape[1]
                    redo = np.flatnonzero((viol > INFEASIBLE) & live[:, K:].any(axis=1))
                    redo = redo[live[redo, :K].any(axis=1)]
                    if redo.size:
                        xr, vr = x[redo], viol[redo]
                        _solve_live(A[redo, :K], b[redo, :K], x0[redo], live[redo, :K], xr, vr)
                        x[redo], viol[redo] = xr, vr
                rows = act[bad]
                v[rows], w[rows] = x[:, 0], x[:, 1] / lam
                active[rows] = True
                violation[rows] = viol
    v, w = saturate(v, w, limits)
    return FilterResult(v, w, active, violation)
