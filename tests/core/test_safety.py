"""The barrier-certificate safety filter: the exact 2-D programme, the constraint split, limits."""

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize

from skyherd.services.core.safety import (Limits, SafetyParams, barrier_filter, feasible_scale, frame_gamma,
                                          oncoming_turns, qp2_batch, saturate, turns_around_standing)
from skyherd.sim.kinematics import step_unicycle


def test_qp2_matches_a_general_solver_on_random_programmes(rng):
    R, K = 60, 5
    a = rng.normal(size=(R, K, 2))
    x_feas = rng.normal(size=(R, 2))  # every programme has this feasible point
    b = np.einsum("rkc,rc->rk", a, x_feas) + rng.uniform(0.0, 1.0, (R, K))
    x0 = rng.normal(scale=3.0, size=(R, 2))
    x, viol = qp2_batch(a, b, x0)
    assert (viol <= 1e-9).all()
    for r in range(R):
        cons = [{"type": "ineq", "fun": (lambda y, k=k: b[r, k] - a[r, k] @ y)} for k in range(K)]
        ref = minimize(lambda y: np.sum((y - x0[r]) ** 2), x_feas[r], constraints=cons, method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 200})
        assert np.sum((x[r] - x0[r]) ** 2) <= ref.fun + 1e-7
        assert (a[r] @ x[r] <= b[r] + 1e-9).all()


def test_qp2_keeps_a_feasible_nominal_and_pads_are_ignored():
    a = np.zeros((1, 3, 2))
    a[0, 0] = [1.0, 0.0]
    b = np.array([[5.0, 1.0, 1.0]])
    x, viol = qp2_batch(a, b, np.array([[2.0, -3.0]]))
    assert x.tolist() == [[2.0, -3.0]] and viol.tolist() == [0.0]


def test_qp2_infeasible_returns_the_least_violating_candidate():
    a = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    b = np.array([[-1.0, -1.0]])  # x <= -1 and x >= 1: empty
    x, viol = qp2_batch(a, b, np.array([[0.0, 0.0]]))
    assert viol[0] == pytest.approx(1.0) and x[0, 0] == pytest.approx(0.0)  # in the middle: both by 1


def test_feasible_scale_keeps_the_curvature_and_respects_the_wheels():
    lim = Limits(0.2, 3.64, wheel_base_m=0.11, wheel_max_mps=0.2)
    v = np.array([0.2, 0.1, 0.0, -0.2, 0.05])
    w = np.array([0.0, 2.0, 3.64, 1.0, 0.5])
    sv, sw = saturate(v, w, lim)
    assert (np.abs(sv) + np.abs(sw) * 0.055 <= 0.2 + 1e-12).all()
    assert (np.abs(sv) <= 0.2 + 1e-12).all() and (np.abs(sw) <= 3.64 + 1e-12).all()
    moving = np.abs(v) > 0
    assert np.allclose(sw[moving] / sv[moving], w[moving] / v[moving])  # curvature kept
    assert feasible_scale(np.array([0.05]), np.array([0.5]), lim)[0] == 1.0  # inside: untouched


def _two_facing(gap: float, heading_offset: float = 0.0):
    p = np.array([0.0, gap + 0j])
    # image headings: robot 0 faces +x (towards robot 1), robot 1 faces -x
    h = np.array([0.0 + heading_offset, np.pi + heading_offset])
    return p, h


def test_head_on_pair_cannot_close_below_the_barrier_radius():
    params, lim = SafetyParams(safety_m=0.8), Limits(1.0, 3.0)
    p, h = _two_facing(1.5)
    res = barrier_filter(p, h, np.ones(2), np.zeros(2), np.ones(2, bool), params, lim)
    assert res.active.all()
    q = p + params.lookahead_m * np.exp(1j * h)
    # d/dt |q0 - q1|^2 >= -gamma h, each robot taking its half
    d = q[0] - q[1]
    u = np.exp(1j * h)
    qdot = res.v * u + res.omega * params.lookahead_m * (-1j * u)
    hdot = 2 * np.real(np.conj(d) * (qdot[0] - qdot[1]))
    hval = abs(d) ** 2 - params.radius_m ** 2
    assert hdot >= -params.gamma * hval - 1e-9


def test_a_robot_that_cannot_move_leaves_the_whole_budget_to_its_neighbour():
    """Two moving robots each close at half the allowed rate; against one that stands, the
    other may close at the whole rate: the pair's closing speed is the same."""
    params, lim = SafetyParams(safety_m=0.8), Limits(1.0, 3.0)
    p, h = _two_facing(1.4)
    both = barrier_filter(p, h, np.ones(2), np.zeros(2), np.ones(2, bool), params, lim)
    alone = barrier_filter(p, h, np.ones(2), np.zeros(2), np.array([True, False]), params, lim)
    assert alone.v[1] == 0.0 and both.active.all()
    assert alone.v[0] == pytest.approx(both.v[0] + both.v[1])


@pytest.mark.parametrize("n", [2, 20])  # the numpy programme and the compiled rows
def test_robots_at_rest_inside_the_radius_are_not_pushed_apart_but_a_moving_one_is(n):
    """Parked neighbours whose goals stand about D apart read inside D on noise: the filter
    shoved them (0.5-0.8 m driven in the last 10 s at their goals). A pair at rest is left at
    rest; a robot that drives keeps its whole constraint, and its resting neighbour still makes
    room when the budget says so."""
    params, lim = SafetyParams(safety_m=0.8), Limits(1.0, 3.0)
    D = params.radius_m
    # a column of robots 0.97 D apart (look-ahead points), facing +x: all inside each other's radius
    p = (np.arange(n) * 0.97 * D) * 1j - params.lookahead_m
    h = np.zeros(n)
    zero = np.zeros(n)
    pushed = barrier_filter(p, h, zero, zero, np.ones(n, bool), params, lim)
    assert np.abs(pushed.omega).max() > 0.1  # without the rest rule: shoved apart (turned: the points move sideways)
    rest = barrier_filter(p, h, zero, zero, np.ones(n, bool), params, lim, resting=np.ones(n, bool))
    assert np.abs(rest.v).max() == 0.0 and np.abs(rest.omega).max() == 0.0
    # robot 1 drives towards robot 0 (v < 0 along -y? its heading is +x: turn it to face robot 0)
    h2 = h.copy()
    h2[1] = -np.pi / 2  # facing -y, towards robot 0
    v_nom = zero.copy()
    v_nom[1] = 0.5
    resting = np.ones(n, bool)
    resting[1] = False
    res = barrier_filter(p, h2, v_nom, zero, np.ones(n, bool), params, lim, resting=resting)
    q = p + params.lookahead_m * np.exp(1j * h2)
    u = np.exp(1j * h2)
    qdot = res.v * u + res.omega * params.lookahead_m * (-1j * u)
    d = q[1] - q[0]
    assert 2 * np.real(np.conj(d) * (qdot[1] - qdot[0])) >= -1e-9  # the driving robot may not close in


def test_priority_shifts_the_split_but_the_pair_still_meets_the_barrier():
    params, lim = SafetyParams(safety_m=0.8), Limits(1.0, 3.0)
    p, h = _two_facing(1.4)
    res = barrier_filter(p, h, np.ones(2), np.zeros(2), np.ones(2, bool), params, lim, priority=np.array([5.0, 1.0]))
    assert res.v[0] > res.v[1]  # the robot with the right of way gives up less
    q = p + params.lookahead_m * np.exp(1j * h)
    u = np.exp(1j * h)
    qdot = res.v * u + res.omega * params.lookahead_m * (-1j * u)
    d = q[0] - q[1]
    hdot = 2 * np.real(np.conj(d) * (qdot[0] - qdot[1]))
    assert hdot >= -params.gamma * (abs(d) ** 2 - params.radius_m ** 2) - 1e-9


@pytest.mark.parametrize("offset", [0.0, 0.02, -0.3])
def test_closed_loop_pairs_and_crowds_never_come_inside_the_safety_distance(offset, rng):
    """Nominal commands drive everyone at full speed through the middle: the filter alone keeps
    every centre distance above safety_m (discrete steps at 30 Hz, exact unicycle motion)."""
    params, lim = SafetyParams(safety_m=0.5, lookahead_m=0.05, margin_m=0.04), Limits(1.0, 3.0)
    n = 8
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    world = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang), ang + np.pi / 2 + offset])  # facing the centre
    dt, closest = 1 / 30, np.inf
    for _ in range(180):
        # world heading phi (forward (-sin, cos)) -> an image with the y axis flipped (the mirror)
        p = world[:, 0] - 1j * world[:, 1]
        fwd = -np.sin(world[:, 2]) - 1j * np.cos(world[:, 2])
        res = barrier_filter(p, np.angle(fwd), np.ones(n), np.zeros(n), np.ones(n, bool), params, lim)
        world = step_unicycle(world, res.v, res.omega, dt)
        dist = np.hypot(*(world[:, None, :2] - world[None, :, :2]).transpose(2, 0, 1))
        dist[np.diag_indices(n)] = np.inf
        closest = min(closest, dist.min())
    assert closest >= params.safety_m
    assert closest < 2.0  # they did come close: the filter was what held them apart


def _ring_through_the_middle(period_s: float, latency_s: float, aware: bool) -> float:
    """The 8-robot ring at full speed through the middle, frames ``period_s`` apart whose
    commands act ``latency_s`` after the frame (held until the next one arrives); the filter
    told of both (``aware``) or not. Returns the closest centre distance."""
    params, lim = SafetyParams(safety_m=0.5, lookahead_m=0.05, margin_m=0.04), Limits(1.0, 3.0)
    n, dt = 8, 1 / 100
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    world = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang), ang + np.pi / 2])
    frame_every, lag = round(period_s / dt), round(latency_s / dt)
    in_force = (np.zeros(n), np.zeros(n))
    in_flight: list[tuple[int, tuple]] = []
    sent: list[np.ndarray] = []  # look-ahead point speeds of the commands sent
    closest = np.inf
    for k in range(round(6.0 / dt)):
        if k % frame_every == 0:
            p = world[:, 0] - 1j * world[:, 1]
            fwd = -np.sin(world[:, 2]) - 1j * np.cos(world[:, 2])
            inflate = latency_s * np.max(sent[-(lag // frame_every + 2):], axis=0) if aware and sent else None
            gamma = frame_gamma(params, period_s) if aware else None
            res = barrier_filter(p, np.angle(fwd), np.ones(n), np.zeros(n), np.ones(n, bool), params, lim,
                                 inflate_m=inflate, gamma=gamma)
            in_flight.append((k + lag, (res.v, res.omega)))
            sent.append(np.hypot(res.v, params.lookahead_m * res.omega))
        while in_flight and in_flight[0][0] <= k:
            in_force = in_flight.pop(0)[1]
        world = step_unicycle(world, *in_force, dt)
        dist = np.hypot(*(world[:, None, :2] - world[None, :, :2]).transpose(2, 0, 1))
        dist[np.diag_indices(n)] = np.inf
        closest = min(closest, dist.min())
    return closest


@pytest.mark.parametrize("period_s, latency_s", [(0.03, 0.5), (1.0, 0.0), (0.3, 0.3)])
def test_latency_and_slow_frames_are_allowed_for(period_s, latency_s):
    """What a loaded machine did to the live stack: commands acting late (robots moving on
    meanwhile) and frames seldom (a command held long). Told of both, the filter keeps the
    distance; not told, the same run breaches it (so the case is a real one)."""
    assert _ring_through_the_middle(period_s, latency_s, aware=False) < 0.5
    assert _ring_through_the_middle(period_s, latency_s, aware=True) >= 0.5


def test_frame_gamma_leaves_the_nominal_rate_alone():
    params = SafetyParams(gamma=3.0, step_share=0.5)
    assert frame_gamma(params, 1 / 30) == 3.0 and frame_gamma(params, 0.0) == 3.0
    assert frame_gamma(params, 1.0) == pytest.approx(0.5)


def test_unknown_headings_are_obstacles_not_commanded():
    params, lim = SafetyParams(), Limits()
    p, h = _two_facing(1.2)
    h[1] = np.nan
    res = barrier_filter(p, h, np.ones(2), np.zeros(2), np.ones(2, bool), params, lim)
    assert res.v[1] == 0.0 and res.omega[1] == 0.0 and res.active[0]


def test_every_pair_of_constraints_solved_is_exact_in_the_plane():
    """Vertices: the programme whose optimum is the intersection of two constraints."""
    a = np.array([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])
    b = np.array([[1.0, 1.0, 1.0]])
    x, _ = qp2_batch(a, b, np.array([[3.0, 2.0]]))
    assert np.allclose(x, [[1.0, 1.0]])
    for ax, ay in itertools.product([1.0, -1.0], repeat=2):
        x, viol = qp2_batch(np.array([[[ax, 0.0], [0.0, ay]]]), np.array([[0.0, 0.0]]), np.array([[ax, ay]]))
        assert np.allclose(x, 0.0) and viol[0] == 0.0


@pytest.mark.parametrize("n", [12, 200])
def test_filter_equals_the_plain_programme_over_all_neighbours(n, rng):
    """The filter prunes constraints that cannot be active and solves one-constraint robots by
    projection: its commands must equal the full programme's on every robot's neighbours."""
    from skyherd.services.core.safety import nearest_neighbours, symmetric

    params, lim = SafetyParams(safety_m=0.5, lookahead_m=0.05, margin_m=0.03), Limits(1.0, 3.0)
    side = np.sqrt(n) * 0.9
    p = rng.uniform(0, side, n) + 1j * rng.uniform(0, side, n)
    h = rng.uniform(-np.pi, np.pi, n)
    v, w = rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
    res = barrier_filter(p, h, v, w, np.ones(n, bool), params, lim)
    # reference: every neighbour constraint, the general candidate search, then the limits
    u = np.exp(1j * h)
    q = p + params.lookahead_m * u
    reach = params.radius_m + 2.0 * (lim.v_max + 1e-9) + 2.0 * params.lookahead_m
    idx, valid = symmetric(*nearest_neighbours(q, params.neighbours, reach))
    d = q[:, None] - q[idx]
    hh = np.abs(d) ** 2 - params.radius_m ** 2
    du = d.conjugate() * u[:, None]
    lam = params.weight_m
    A = np.stack([-2 * du.real, (-2 * params.lookahead_m / lam) * du.imag], axis=-1)
    b = 0.5 * params.gamma * hh
    A[~valid], b[~valid] = 0.0, 1.0
    x, _ = qp2_batch(A, b, np.column_stack([v, lam * w]))
    v_ref, w_ref = saturate(x[:, 0], x[:, 1] / lam, lim)
    assert np.allclose(res.v, v_ref, atol=1e-9) and np.allclose(res.omega, w_ref, atol=1e-9)
    assert res.active.sum() > 0


def test_neighbour_lists_are_made_symmetric(rng):
    from skyherd.services.core.safety import nearest_neighbours, symmetric

    q = rng.uniform(0, 20, 300) + 1j * rng.uniform(0, 20, 300)
    idx, valid = symmetric(*nearest_neighbours(q, 3, 5.0))
    pairs = {(i, int(j)) for i in range(300) for j, ok in zip(idx[i], valid[i]) if ok}
    assert pairs and all((j, i) in pairs for i, j in pairs)
    plain = nearest_neighbours(q, 3, 5.0)
    assert idx.shape[1] > plain[0].shape[1]  # some lists did need the other side added


def test_coincident_robots_get_finite_commands():
    params, lim = SafetyParams(), Limits()
    p = np.array([0.0, 0.0, 3.0]) + 0j
    h = np.zeros(3)
    res = barrier_filter(p, h, np.ones(3), np.zeros(3), np.ones(3, bool), params, lim)
    assert np.isfinite(res.v).all() and np.isfinite(res.omega).all()


def test_a_robot_driving_at_the_view_border_stops_inside_it():
    """The camera's view is a wall: a lone robot driving straight at its side is slowed so its
    centre never leaves the view, and one driving along the side is left alone."""
    params, lim = SafetyParams(safety_m=0.8, lookahead_m=0.1), Limits(1.0, 3.0)
    walls = (-5.0, 5.0, -3.0, 3.0)
    p, h = np.array([4.5 + 0j, -4.0 + 2.5j]), np.array([0.0, 0.0])  # facing +x: into the right side / along the top
    dt = 1 / 30
    for _ in range(90):
        res = barrier_filter(p, h, np.ones(2), np.zeros(2), np.ones(2, bool), params, lim, walls=walls)
        p = p + res.v * np.exp(1j * h) * dt
    assert p[0].real <= walls[1] + 1e-6 and p[0].real > 4.5  # it came up to the side and stopped
    assert p[1].real == pytest.approx(-4.0 + 90 * dt)  # along a side: not slowed


def test_a_parked_robot_the_camera_drifts_past_is_driven_back_into_view():
    """The walls stand still in the image, but the camera's motion carries a still robot across
    it (``drift``): a robot at rest near the side the image moves it towards drives inwards."""
    params, lim = SafetyParams(safety_m=0.8), Limits(1.0, 3.0)
    walls = (-5.0, 5.0, -3.0, 3.0)
    p, h = np.array([4.75 + 0j, -4.0 + 0j]), np.array([0.0, 0.0])  # 5 cm of barrier left: gamma h < drift
    drift = np.full(2, 0.5 + 0j)  # the image slides right at 0.5 m/s
    res = barrier_filter(p, h, np.zeros(2), np.zeros(2), np.ones(2, bool), params, lim, walls=walls, drift=drift)
    assert res.v[0] < -0.3  # backs away from the side it is carried towards
    assert res.v[1] == 0.0  # far from every side: still
    still = barrier_filter(p, h, np.zeros(2), np.zeros(2), np.ones(2, bool), params, lim, walls=walls)
    assert still.v[0] == 0.0  # without the drift, at rest inside the view is fine


@pytest.mark.parametrize("others", [0, 20])  # 2 robots: the numpy path; 22: the compiled one too
def test_when_the_view_and_a_neighbour_conflict_the_neighbour_wins(others):
    """A robot beyond the bottom wall (the view wants it in, +y) faces a parked neighbour closer
    than the barrier radius (the pair wants it out): no command keeps both. Separation wins --
    a robot out of sight is held, two pressed together collide (a 200-robot lab run against the
    view's walls came to 0.131 m at a 0.15 m safety radius)."""
    params = SafetyParams(safety_m=0.5, lookahead_m=0.05, margin_m=0.03)
    lim = Limits(1.0, 3.0)
    far = 20.0 + 3.0 * np.arange(others)  # idle robots well out of reach
    p = np.concatenate([[0.0 - 0.05j, 0.0 + 0.3j], far + 10j])  # look-ahead points 0.3 m apart, D = 0.63
    heading = np.concatenate([[np.pi / 2, np.nan], np.zeros(others)])  # robot 0 faces its neighbour (+y)
    v_nom = np.concatenate([[0.5, 0.0], np.zeros(others)])
    movable = np.concatenate([[True, False], np.ones(others, dtype=bool)])
    res = barrier_filter(p, heading, v_nom, np.zeros(2 + others), movable, params, lim,
                         walls=(-50.0, 100.0, 0.0, 50.0))
    assert res.active[0]
    # Moving along its heading +y closes on the neighbour: it backs away (out of view) instead.
    assert res.v[0] <= 1e-12


def test_robots_coming_head_on_both_turn_right_by_what_clears_the_radius():
    """Two robots driving straight at each other, 2 m apart, barrier radius 0.3 m: each turns
    right by asin(0.3 / 2) (image angles: + is a right turn; in the image, i u is right)."""
    q = np.array([0.0, 2.0 + 0.0j])
    vel = np.array([0.2 + 0j, -0.2 + 0j])
    turn = oncoming_turns(q, vel, np.ones(2, dtype=bool), 0.3, 10.0)
    np.testing.assert_allclose(turn, np.arcsin(0.3 / 2.0))
    # j passing 0.1 m on i's left (-y in the image, for i driving +x): both keep right, by
    # what is still missing, 0.2 m.
    q2 = np.array([0.0, 2.0 - 0.1j])
    np.testing.assert_allclose(oncoming_turns(q2, vel, np.ones(2, dtype=bool), 0.3, 10.0),
                               np.arcsin(0.2 / abs(q2[1])))
    # Only robots asked for are turned; their neighbour still counts as traffic.
    np.testing.assert_allclose(oncoming_turns(q, vel, np.array([True, False]), 0.3, 10.0),
                               [np.arcsin(0.15), 0.0])
    # A robot of unknown heading (NaN velocity) next to them is no traffic.
    q3, vel3 = np.append(q, 1.0 + 0.1j), np.append(vel, complex("nan"))
    np.testing.assert_allclose(oncoming_turns(q3, vel3, np.ones(3, dtype=bool), 0.3, 10.0),
                               [np.arcsin(0.15), np.arcsin(0.15), 0.0])


def test_robots_already_passing_right_of_each_other_turn_apart_not_across():
    """j passing 0.25 m on i's right (+y in the image): keeping right would take both across
    each other's lane (a gap of D + 0.25 to make); they turn left, apart, by the 0.05 m left.
    A toy run of the first version (always right) passed such a pair at 0.04 m."""
    q = np.array([0.0, 2.0 + 0.25j])
    vel = np.array([0.2 + 0j, -0.2 + 0j])
    turn = oncoming_turns(q, vel, np.ones(2, dtype=bool), 0.3, 10.0)
    np.testing.assert_allclose(turn, -np.arcsin(0.05 / abs(q[1])))
    # Straight on, the pair would pass at 0.25 m; each turned by its share it passes wider.
    q_i, q_j = q[0], q[1]
    step = 0.05
    closest = abs(q_j - q_i)
    for _ in range(200):
        t = oncoming_turns(np.array([q_i, q_j]), vel, np.ones(2, dtype=bool), 0.3, 10.0)
        q_i += step * vel[0] * np.exp(1j * t[0])  # image angles: + turns towards i u, the right
        q_j += step * vel[1] * np.exp(1j * t[1])
        closest = min(closest, abs(q_j - q_i))
    assert closest > 0.27


@pytest.mark.parametrize("case, q, vel", [
    ("beyond the horizon", [0.0, 5.0], [0.2, -0.2]),  # they would meet in 12.5 s, horizon 2 s
    ("passing clear", [0.0, 2.0 + 0.5j], [0.2, -0.2]),  # closest approach 0.5 m > 0.3 m
    ("already past", [0.0, -2.0], [0.2, -0.2]),  # moving apart
    ("same way", [0.0, 0.2], [0.3, 0.1]),  # catching up (in 1 s) is not oncoming
    ("crossing", [0.0, 0.3 - 0.3j], [0.2, 0.2j]),  # meeting at right angles in 1.5 s: the barrier's job
    ("one parked", [0.0, 0.3], [0.2, 0.0]),  # a standing robot (met in 1.5 s): turns_around_standing's
])
def test_traffic_that_is_not_oncoming_turns_no_one(case, q, vel):
    q, vel = np.array(q, dtype=complex), np.array(vel, dtype=complex)
    assert np.all(oncoming_turns(q, vel, np.ones(2, dtype=bool), 0.3, 2.0) == 0.0), case
    if case in ("crossing", "same way"):  # a conflict all the same: head_on_cos decides
        assert oncoming_turns(q, vel, np.ones(2, dtype=bool), 0.3, 2.0, head_on_cos=-1.01)[0] > 0.0, case


def test_oncoming_turns_find_the_same_pairs_through_the_cell_grid(rng):
    """From 16 robots the turns come from the compiled cell grid: the same as pair by pair."""
    from skyherd.services.core import safety

    n = 60
    q = rng.uniform(0, 4, n) + 1j * rng.uniform(0, 4, n)
    vel = 0.2 * np.exp(1j * rng.uniform(-np.pi, np.pi, n))
    vel[rng.random(n) < 0.1] = 0.0  # parked
    vel[rng.random(n) < 0.05] = complex("nan")  # heading unknown
    q[rng.random(n) < 0.05] = complex("nan")  # not seen
    who = rng.random(n) < 0.8
    fast = oncoming_turns(q, vel, who, 0.3, 2.0)
    # the dense block, as for a few robots
    dense = np.zeros(n)
    for i in np.flatnonzero(who):
        for j in range(n):
            if j != i:
                t = oncoming_turns(q[[i, j]], vel[[i, j]], np.array([True, False]), 0.3, 2.0)[0]
                if abs(t) > abs(dense[i]) or (abs(t) == abs(dense[i]) and t > 0):  # the largest, right on a tie
                    dense[i] = t
    assert safety.compiled_kernel() is not None, "numba is a dependency: the compiled path must run here"
    assert safety.KERNEL_MIN_ROBOTS <= n and np.count_nonzero(fast > 0) > 0 and np.count_nonzero(fast < 0) > 0
    np.testing.assert_allclose(fast, dense)


@pytest.mark.parametrize("head_on_cos", [-1.0, 0.0, 0.7, 0.999])
def test_oncoming_turns_through_the_direction_sectors_miss_no_pair(head_on_cos, rng):
    """The compiled grid keeps robots apart by direction of travel (sectors of 45 degrees):
    headings on the sectors' edges and every cone width find the pairs the pair-by-pair rule
    finds."""
    n = 80
    q = rng.uniform(0, 3, n) + 1j * rng.uniform(0, 3, n)
    edges = np.radians(45.0 * rng.integers(-4, 5, n)) + rng.choice([0.0, 1e-15, -1e-15, 1e-9], n)
    vel = 0.3 * np.exp(1j * edges)
    fast = oncoming_turns(q, vel, np.ones(n, dtype=bool), 0.3, 2.0, head_on_cos)
    dense = np.zeros(n)
    for i in range(n):
        for j in range(n):
            if j != i:
                t = oncoming_turns(q[[i, j]], vel[[i, j]], np.array([True, False]), 0.3, 2.0, head_on_cos)[0]
                if abs(t) > abs(dense[i]) or (abs(t) == abs(dense[i]) and t > 0):
                    dense[i] = t
    assert np.count_nonzero(dense) > 0 or head_on_cos == 0.999
    np.testing.assert_allclose(fast, dense)


def passing(q, goal, standing, radius=0.3, reach=5.0, who=None):
    q, goal = np.asarray(q, dtype=complex), np.asarray(goal, dtype=complex)
    who = np.asarray(standing) == 0 if who is None else np.asarray(who)
    return turns_around_standing(q, goal, who, np.asarray(standing, dtype=bool), radius, reach)


def test_a_robot_standing_dead_on_the_line_is_passed_on_the_right_on_a_tangent():
    """Robot 0 drives +x to its goal 2 m on; robot 1 stands 1 m ahead on the line, barrier
    radius 0.3 m: robot 0 aims asin(0.3 / 1) right of the line (image angles: + is right), the
    tangent to 1's disc. Robot 1 itself is not turned."""
    t = passing([0.0, 1.0], [2.0, 1.0], [False, True])
    np.testing.assert_allclose(t, [np.arcsin(0.3), 0.0])
    # A little left of the line (-y, 0.05 m): still right, by what clears it.
    t = passing([0.0, 1.0 - 0.05j], [2.0, 1.0], [False, True])
    np.testing.assert_allclose(t[0], np.angle(1.0 - 0.05j) + np.arcsin(0.3 / abs(1.0 - 0.05j)))
    # Clearly right of the line (0.2 m > 0.25 x 0.3 m): the short way, left, tangent too.
    t = passing([0.0, 1.0 + 0.2j], [2.0, 1.0], [False, True])
    np.testing.assert_allclose(t[0], np.angle(1.0 + 0.2j) - np.arcsin(0.3 / abs(1.0 + 0.2j)))
    assert t[0] < 0.0


def test_two_standing_robots_on_one_side_are_passed_round_both_and_a_disc_it_is_inside_along_it():
    # Two in the way, the farther one more to the left: the right turn clears both.
    q = [0.0, 1.0 - 0.1j, 1.5 - 0.05j]
    t = passing(q, [3.0, 0, 0], [False, True, True])
    need = [np.angle(d) + np.arcsin(0.3 / abs(d)) for d in (1.0 - 0.1j, 1.5 - 0.05j)]
    np.testing.assert_allclose(t[0], max(need))
    # Already inside a standing robot's disc (0.2 m < 0.3 m), it ahead: along the disc, 90 deg off it.
    t = passing([0.0, 0.2], [2.0, 0.2], [False, True])
    np.testing.assert_allclose(t[0], np.pi / 2)


@pytest.mark.parametrize("case, q, goal, reach", [
    ("beside the line", [0.0, 1.0 + 0.35j], [2.0, 0.0], 5.0),  # 0.35 m off: the line clears its disc
    ("behind", [0.0, -1.0], [2.0, 0.0], 5.0),
    ("beyond the goal", [0.0, 2.5], [2.0, 0.0], 5.0),
    ("standing on the goal", [0.0, 1.9], [2.0, 0.0], 5.0),  # its disc holds the goal: the barrier's to settle
    ("out of reach", [0.0, 1.5], [3.0, 0.0], 1.0),  # met later, turned then
])
def test_robots_standing_out_of_the_way_turn_no_one(case, q, goal, reach):
    assert np.all(passing(q, goal, [False, True], reach=reach) == 0.0), case
    # the same robot on the line, within reach, does turn it: the case is not empty
    assert passing([0.0, 0.7], [goal[0], 0.0], [False, True], reach=reach)[0] > 0.0, case


def test_blockers_on_both_sides_are_passed_right_and_a_turn_never_exceeds_abeam():
    # One clearly right of the line and one left of it: not every blocker is right, so right,
    # round the right-hand one too.
    q = [0.0, 1.0 + 0.15j, 1.2 - 0.1j]
    t = passing(q, [3.0, 0, 0], [False, True, True])
    need = [np.angle(d) + np.arcsin(0.3 / abs(d)) for d in (1.0 + 0.15j, 1.2 - 0.1j)]
    np.testing.assert_allclose(t[0], max(need))
    # Inside a disc a little right of the line: "along it" would be more than 90 deg off.
    t = passing([0.0, 0.25 + 0.05j], [2.0, 0.0], [False, True])
    assert np.angle(0.25 + 0.05j) + np.pi / 2 > np.pi / 2
    np.testing.assert_allclose(t[0], np.pi / 2)


def test_two_robots_meeting_at_a_standing_one_take_opposite_sides_of_it(rng):
    """Rows of three whose end robots swap places round the middle one: each aims right of it,
    so they pass it on opposite sides, whatever 1 px of noise does to a dead-on tie."""
    for _ in range(20):
        noise = rng.normal(scale=0.005, size=3) + 1j * rng.normal(scale=0.005, size=3)
        q = np.array([-0.5, 0.0, 0.5]) + noise
        t = passing(q, [0.5, 0.0, -0.5], [False, True, False])
        # each aims right of its line: 0 drives +x, its right is +y; 2 drives -x, its right is -y
        aim0, aim2 = np.angle(np.exp(1j * t[0])), np.angle(-np.exp(1j * t[2]))
        assert t[0] > 0 and t[2] > 0 and aim0 > 0 > aim2


def test_turns_around_standing_robots_are_the_same_through_the_cell_grid(rng):
    """From 16 robots the neighbours come from the compiled cell grid: the same turns as robot by
    robot among a few."""
    from skyherd.services.core import safety

    n = 60
    q = rng.uniform(0, 4, n) + 1j * rng.uniform(0, 4, n)
    goal = q + 1.5 * np.exp(1j * rng.uniform(-np.pi, np.pi, n))
    standing = rng.random(n) < 0.4
    q[rng.random(n) < 0.05] = complex("nan")  # not seen
    fast = turns_around_standing(q, goal, ~standing, standing, 0.3, 1.0)
    slow = np.zeros(n)
    for i in np.flatnonzero(~standing):
        near = np.flatnonzero(standing & (np.abs(q - q[i]) < 1.0))[:10]
        rows = np.r_[i, near]
        slow[i] = turns_around_standing(q[rows], goal[rows], np.arange(rows.size) == 0, standing[rows], 0.3, 1.0)[0]
    assert safety.KERNEL_MIN_ROBOTS <= n and safety.compiled_kernel() is not None
    assert np.count_nonzero(fast > 0) > 0 and np.count_nonzero(fast < 0) > 0
    np.testing.assert_allclose(fast, slow)
