import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.services.core.avoidance import AvoidanceParams
from skyherd.services.core.formation import ControllerParams, FormationController, Hold
from skyherd.sim.camera import CameraPose, project

from skyherd.sim.detection import ideal as see

TARGET_WORLD = np.array([[-10.0, -8.0], [-10.0, -3.0], [-5.0, -8.0], [-5.0, -3.0], [-7.5, -1.0]])
TARGET_CAM = CameraPose(-7.5, -5.5, 0.5, 20.0)


def controller(avoid: bool = True, **kw) -> FormationController:
    params = ControllerParams(avoidance=AvoidanceParams(enabled=avoid), **kw)
    return FormationController(project(TARGET_WORLD, TARGET_CAM), TARGET_CAM.height, params)


@pytest.mark.parametrize("avoid", [False, True])
def test_commands_invariant_to_camera_planar_pose(avoid, rng):
    pose = np.column_stack([rng.uniform(-12, -3, (5, 2)), rng.uniform(-np.pi, np.pi, 5)])
    pose[1, :2] = pose[0, :2] + [0.9, 0.4]  # a close pair, so the avoidance term is active
    outs = []
    for cam in [CameraPose(-7, -6, 0.0, 20.0), CameraPose(-4, -3, 2.5, 20.0), CameraPose(-9, -8, -1.2, 20.0)]:
        z, h = see(pose, cam)
        res = controller(avoid).tick(z, cam.height, h)
        assert (res.status == Hold.ACTIVE).all()
        outs.append((res.v, res.omega))
    for v, w in outs[1:]:
        assert_allclose(v, outs[0][0], rtol=1e-9, atol=1e-12)
        assert_allclose(w, outs[0][1], rtol=1e-9, atol=1e-12)
    if avoid:
        assert np.any(controller(True).tick(*see(pose, CameraPose(0, 0, 0, 20))[:1], 20.0,
                                            see(pose, CameraPose(0, 0, 0, 20))[1]).omega_ca != 0)


def test_in_formation_means_no_motion():
    """Robots exactly in the target formation, anywhere and rotated, seen by any camera."""
    c, s = np.cos(0.8), np.sin(0.8)
    world = TARGET_WORLD @ np.array([[c, -s], [s, c]]).T + [3.0, -2.0]
    pose = np.column_stack([world, np.zeros(5)])
    z, h = see(pose, CameraPose(-5, -4, 1.0, 20.0))
    res = controller().tick(z, 20.0, h)
    assert_allclose(res.v, 0, atol=1e-9)
    assert res.scale == pytest.approx(1.0)
    assert_allclose(res.rho_m, 0, atol=1e-9)


def test_target_taken_at_another_height_keeps_true_size():
    """The target photo is from 20 m; flying at 35 m the formation must still be 5 m wide."""
    pose = np.column_stack([TARGET_WORLD, np.zeros(5)])
    z, h = see(pose, CameraPose(-6, -5, 0.3, 35.0))
    res = controller().tick(z, 35.0, h)
    assert_allclose(res.rho_m, 0, atol=1e-9)  # already at its true size: nowhere to go
    assert res.scale == pytest.approx(1.0)


def _frame(n_missing: int = 0):
    pose = np.column_stack([TARGET_WORLD + [[1, 0.5], [0, 1], [0.5, 0], [-1, 0], [0, -1]], np.zeros(5)])
    z, h = see(pose, TARGET_CAM)
    return z, h


@pytest.mark.parametrize("case", ["none_visible", "one_visible", "coincident", "nan_and_inf", "absent_from_target",
                                  "all_at_origin", "huge", "partial_at_origin", "tiny_height"])
def test_degenerate_inputs_hold_with_reason_and_never_raise(case):
    """Issue 11 M2: coordinates near 1e308 and a height of 5e-324 raised ZeroDivisionError inside
    the fit; so did every robot at exactly the image origin once the fit returned Python complex."""
    ctl = controller()
    z, h = _frame()
    height = 20.0
    if case in ("all_at_origin", "huge", "partial_at_origin", "tiny_height"):
        if case == "all_at_origin":
            z[:] = 0.0
        elif case == "huge":
            z *= 1e306
        elif case == "partial_at_origin":
            z[:] = 0.0
            z[4] = np.nan  # the fit's partial path, no cached means
        else:
            height = 5e-324
        res = ctl.tick(z, height, h)
        assert set(res.status.tolist()) <= {Hold.DEGENERATE, Hold.NOT_DETECTED}
        assert (res.v == 0).all() and (res.omega == 0).all()
        return
    if case == "none_visible":
        z[:] = np.nan
        expect = {i: Hold.NOT_DETECTED for i in range(5)}
    elif case == "one_visible":
        z[1:] = np.nan
        expect = {0: Hold.TOO_FEW, 1: Hold.NOT_DETECTED}
    elif case == "coincident":
        z[:] = z[0]
        expect = {i: Hold.DEGENERATE for i in range(5)}
    elif case == "nan_and_inf":
        z[0, 0] = np.nan
        z[1, 1] = np.inf
        h[2] = np.nan
        expect = {0: Hold.NOT_DETECTED, 1: Hold.NOT_DETECTED, 3: Hold.ACTIVE}
    else:
        target = project(TARGET_WORLD, TARGET_CAM)
        target[4] = np.nan
        ctl = FormationController(target, 20.0)
        expect = {4: Hold.NOT_IN_TARGET, 0: Hold.ACTIVE}
    res = ctl.tick(z, 20.0, h)
    for i, code in expect.items():
        assert res.status[i] == code, (i, res.reasons[i])
        if code >= Hold.NOT_DETECTED:
            assert res.v[i] == 0 and res.omega[i] == 0
    assert np.isfinite(res.v).all() and np.isfinite(res.omega).all()
    assert all(isinstance(r, str) and r for r in res.reasons)


def test_missing_heading_probes_then_estimates_from_motion():
    from skyherd.sim.kinematics import step_unicycle

    ctl = controller(heading="motion")
    pose = np.column_stack([TARGET_WORLD + [[2, 0], [0, 2], [-2, 0], [0, -2], [1, 1]], np.full(5, 0.4)])
    cam = TARGET_CAM
    z, _ = see(pose, cam)
    res = ctl.tick(z, cam.height, None, 0.1)
    assert (res.status == Hold.PROBING).all()
    assert (res.v <= ctl.params.probe_speed + 1e-12).all() and (res.omega == 0).all()
    for _ in range(20):  # 2 s at the probe speed: 0.2 m, more than the 5 cm minimum step
        pose = step_unicycle(pose, res.v, res.omega, 0.1)
        res = ctl.tick(see(pose, cam)[0], cam.height, None, 0.1)
    assert (res.status == Hold.ACTIVE).all()


def test_bad_shapes_raise_clear_errors():
    ctl = controller()
    with pytest.raises(ValueError, match="shape"):
        ctl.tick(np.zeros((3, 2)), 20.0)
    with pytest.raises(ValueError, match="height_m"):
        ctl.tick(np.zeros((5, 2)), 0.0)


@pytest.mark.parametrize("pixel_std", [0.0, 0.5, 1.0, 2.0])
def test_goal_dead_band_follows_the_measured_noise(pixel_std, rng):
    """Robots standing at their goals under detector noise: the dead-band becomes ~3 sigma in
    metres at this height (never below the configured one), so noise alone does not move them."""
    from skyherd.services.core.gating import DetectionGate

    ctl = controller()
    gate = DetectionGate(5)
    pose = np.column_stack([TARGET_WORLD, np.zeros(5)])
    cam = TARGET_CAM
    fx = 900.0
    moved = 0.0
    for _ in range(300):
        z, h = see(pose, cam)
        z = z + rng.normal(0.0, pixel_std / fx, z.shape)
        g = gate.filter(z, cam.height, 1 / 30, h)
        res = ctl.tick(g.points, cam.height, g.heading, 1 / 30, None, g.motion)
        moved += float(np.abs(res.v).sum()) / 30
    sigma_m = pixel_std / fx * cam.height
    assert ctl.goal_band_m >= ctl.params.gains.goal_deadband_m
    if pixel_std > 0.5:
        assert ctl.goal_band_m == pytest.approx(3.0 * sigma_m, rel=0.35)
    assert moved < 0.05  # metres driven by all robots together over 10 s


def test_a_parked_robot_missed_for_a_frame_stays_parked():
    """Parked a little off its goal (inside twice the band, where a parked robot stays), not
    detected for one frame (a dropout), seen again where it was: it stays put. It used to come
    back unparked, be judged by the moving robots' rule and drive off (the suite's 6-8 cm)."""
    ctl = controller()
    pose = np.column_stack([TARGET_WORLD, np.zeros(5)])
    cam = TARGET_CAM
    for _ in range(10):  # in formation: every robot parks
        z, h = see(pose, cam)
        res = ctl.tick(z, cam.height, h, 1 / 30)
    assert (res.status == Hold.AT_GOAL).all()
    band = ctl.goal_band_m
    pose[0, 1] += 2.0 * band  # robot 0 nudged: its error lands between the band and twice it
    for _ in range(30):
        z, h = see(pose, cam)
        res = ctl.tick(z, cam.height, h, 1 / 30)
    assert res.status[0] == Hold.AT_GOAL and band < res.rho[0] * cam.height < 2.0 * band
    z, h = see(pose, cam)
    z[0], h[0] = np.nan, np.nan  # one frame without robot 0
    ctl.tick(z, cam.height, h, 1 / 30)
    z, h = see(pose, cam)
    res = ctl.tick(z, cam.height, h, 1 / 30)
    assert res.status[0] == Hold.AT_GOAL and res.v[0] == 0.0 and res.omega[0] == 0.0


def test_a_detected_robot_outside_the_target_is_still_an_obstacle():
    """It is held at zero (NOT_IN_TARGET) but stands where it stands: the others avoid it."""
    target = project(TARGET_WORLD[:4], TARGET_CAM)
    target = np.vstack([target, [np.nan, np.nan]])  # robot 4 is not in the formation
    ctl = FormationController(target, TARGET_CAM.height, ControllerParams())
    pose = np.column_stack([TARGET_WORLD[:4] + [[0, -3], [0, 3], [0, -3], [0, 3]], np.zeros(4)])
    pose = np.vstack([pose, [pose[0, 0], pose[0, 1] + 1.0, 0.0]])  # 1 m ahead of robot 0 (facing +y)
    z, h = see(pose, TARGET_CAM)
    free = ctl.tick(np.vstack([z[:4], [np.nan, np.nan]]), TARGET_CAM.height, np.append(h[:4], np.nan))
    ctl2 = FormationController(target, TARGET_CAM.height, ControllerParams())
    blocked = ctl2.tick(z, TARGET_CAM.height, h)
    assert blocked.status[4] == Hold.NOT_IN_TARGET and blocked.v[4] == 0.0
    assert free.v[0] > 0.5 and blocked.v[0] < 0.5 * free.v[0]


def test_without_avoidance_the_direction_of_travel_keeps_its_hysteresis():
    params = ControllerParams(avoidance=AvoidanceParams(enabled=False))
    target = project(TARGET_WORLD[:2], TARGET_CAM)
    ctl = FormationController(target, TARGET_CAM.height, params)
    goals = TARGET_WORLD[:2]
    signs = []
    for off_deg in (110.0, 95.0):  # the goal 110, then 95 degrees off the forward axis
        a = np.radians(off_deg)
        # heading phi (forward (-sin phi, cos phi)) such that the goal (straight +y) is off_deg away
        pose = np.column_stack([goals - [0, 2.0], np.full(2, -a)])
        pose[1] = [goals[1, 0], goals[1, 1], 0.0]  # robot 1 sits on its goal
        z, h = see(pose, TARGET_CAM)
        signs.append(np.sign(ctl.tick(z, TARGET_CAM.height, h, 1 / 30).v[0]))
    assert signs == [-1.0, -1.0]  # backwards at 110, and still at 95 (inside the hysteresis)


def test_assignment_with_a_target_photographed_from_another_height():
    """The slots are compared at the current height's scale: robots already in the shape, named
    in another order, from a camera at twice the target photo's height, keep still."""
    from skyherd.services.core.gating import DetectionGate

    target = project(TARGET_WORLD, TARGET_CAM)
    ctl = FormationController(target, TARGET_CAM.height, ControllerParams(assignment="optimal"))
    order = np.array([3, 0, 4, 1, 2])
    pose = np.column_stack([TARGET_WORLD[order], np.zeros(5)])
    high = CameraPose(TARGET_CAM.x, TARGET_CAM.y, TARGET_CAM.yaw, 2 * TARGET_CAM.height)
    gate = DetectionGate(5)
    for _ in range(3):
        z, h = see(pose, high)
        g = gate.filter(z, high.height, 1 / 30, h)
        res = ctl.tick(g.points, high.height, g.heading, 1 / 30, None, g.motion)
    assert (ctl.perm == order).all()
    assert np.nanmax(res.rho_m) < 1e-6 and (res.v == 0).all()


def test_goals_are_placed_inside_the_view_and_a_target_too_large_for_it_is_said():
    """Eq. (7) puts the goals on the robots' centroid; with the crowd off to one side, a target
    nearly as wide as the view had goals outside the image, and the robot sent there was lost
    to the camera for good (suite case crowd16_line/s1 never converged). The placement is now
    translated into the view; the shape is untouched."""
    target = np.column_stack([np.linspace(-0.3, 0.3, 5), np.zeros(5)])
    view = (-0.4, 0.4, -0.25, 0.25)
    z = target + [0.25, 0.1]  # the robots in formation, but off-centre
    free = FormationController(target, 20.0, ControllerParams(goals_in_view=False)).tick(z, 20.0, np.zeros(5))
    assert free.goals_c.real.max() > 0.5  # beyond the view: where the old placement sent a robot
    ctl = FormationController(target, 20.0, ControllerParams(view_margin=0.05))
    res = ctl.tick(z, 20.0, np.zeros(5), view=view)
    k = 0.05 * 0.5
    assert res.goals_c.real.max() <= 0.4 - k + 1e-12 and res.goals_c.real.min() >= -0.4 + k - 1e-12
    assert_allclose(np.diff(res.goals_c), np.diff(free.goals_c))  # translated, not reshaped
    from skyherd.services.core.homography import goal_points_c

    assert_allclose(goal_points_c(*res.desired, ctl.target_at(20.0)), res.goals_c, atol=1e-12)  # H^d says so too
    assert ctl.fits_view
    wide = FormationController(target * 3, 20.0, ControllerParams())
    res = wide.tick(z * 3, 20.0, np.zeros(5), view=view)
    assert not wide.fits_view and abs(res.goals_c.real.mean()) < 1e-9  # centred on the image


def test_a_dense_target_with_goals_inside_it_is_approached_spread_then_contracted():
    """At a grid pitch of 1.8 safety radii no robot fits between two parked ones, so a robot
    bound for an inside goal waited for its neighbours to make room (crowd50_grid: 7.3x the
    limit). Such a target is placed spread to a pitch a robot can pass through, and contracts
    once every robot is near its goal; rings, lines and squares (no inside goal) are not."""
    from skyherd.services.core.safety import SafetyParams

    def plan(points, **kw):
        safety = SafetyParams(safety_m=0.15, lookahead_m=0.015, margin_m=0.0075)
        ctl = FormationController(np.asarray(points) / 5.0, 5.0, ControllerParams(safety=safety, **kw))
        return ctl, ctl._spread

    g = np.stack(np.meshgrid(np.arange(10), np.arange(5)), -1).reshape(-1, 2) * 0.27
    ctl, scale = plan(g)
    assert scale == pytest.approx(2.1 * 0.1875 / 0.27)
    ring = np.column_stack([np.cos(np.linspace(0, 6.28, 30, endpoint=False)), np.sin(np.linspace(0, 6.28, 30, endpoint=False))])
    assert plan(ring * 1.1)[1] == 1.0  # every goal on the hull
    assert plan(np.column_stack([np.arange(16) * 0.24, np.zeros(16)]))[1] == 1.0  # a line: no inside
    assert plan(g * 2)[1] == 1.0  # wide enough already
    assert plan(g, assignment="optimal")[1] == 1.0  # interchangeable robots take the nearest goals
    # Placed spread: goals at the scale about the target's centroid. It contracts only while
    # every robot stands within one pitch of its goal, to the true size and no further.
    z = (g - g.mean(axis=0)) * scale / 5.0  # the robots on their spread goals
    res = ctl.tick(z, 5.0, np.zeros(50), dt=1 / 30)
    assert np.abs(res.goals_c - as_c(z)).max() * 5.0 < 1e-9
    for _ in range(100):
        ctl.tick(z, 5.0, np.zeros(50), dt=0.1)  # the robots stay put: the goals move off them...
    assert 1.0 < ctl._spread < scale  # ...and contraction waits for the robots
    speeds, r_max = [], np.abs(as_c(g) - as_c(g).mean()).max()
    for _ in range(1000):
        z = np.column_stack([res.goals_c.real, res.goals_c.imag])  # robots that keep up
        before = ctl._spread
        res = ctl.tick(z, 5.0, np.zeros(50), dt=0.1)
        speeds.append((before - ctl._spread) * r_max / 0.1)  # the outermost goal's inward speed
    assert ctl._spread == 1.0
    # Near full speed: the outermost goal contracts at 0.9 v_max (at 0.5 crowd50_grid spent 6 s
    # of its 33 contracting).
    v_max = ctl.params.gains.v_max
    assert max(speeds) == pytest.approx(0.9 * v_max, rel=0.02)
    assert_allclose(np.abs(res.goals_c - res.goals_c.mean()), np.abs(as_c(g / 5.0) - as_c(g / 5.0).mean()), atol=1e-9)


def test_a_ring_packed_to_the_barrier_radius_is_spread_so_robots_inside_can_leave():
    """Robots starting inside a ring leave it through their own slot, between the goals either
    side (~2 pitch apart), where each needs 2 D. A ring of 40 at 1.02 D never formed in half the
    runs (robots circling inside it on their detours): it is spread to 1.25 D first. The suite's
    rings (1.23 D and up) are not."""
    from skyherd.services.core.safety import SafetyParams

    D = 0.15 + 2 * 0.015 + 0.0075
    def plan(points):
        safety = SafetyParams(safety_m=0.15, lookahead_m=0.015, margin_m=0.0075)
        return FormationController(np.asarray(points) / 5.0, 5.0, ControllerParams(safety=safety))._spread

    def ring(n, chord):
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return chord / (2 * np.sin(np.pi / n)) * np.column_stack([np.cos(a), np.sin(a)])

    assert plan(ring(40, 1.02 * D)) == pytest.approx(1.25 / 1.02)
    assert plan(ring(20, 1.14 * D)) == pytest.approx(1.25 / 1.14)
    assert plan(ring(20, 1.16 * D)) == 1.0 and plan(ring(30, 1.23 * D)) == 1.0
    # a line a rounding off straight has a hull with every goal on it, and nobody inside: not
    # spread (found by a review: a 30 deg line 1e-9 off took the ring's spread)
    line = np.arange(16)[:, None] * 1.0 * D * np.array([np.cos(0.52), np.sin(0.52)])
    line += 1e-9 * D * np.random.default_rng(0).normal(size=line.shape)
    assert plan(line) == 1.0
    # ...and only round robots inside it: the first frame decides (robots standing in two
    # columns a radius apart, none inside, were driven out and back)
    safety = SafetyParams(safety_m=0.15, lookahead_m=0.015, margin_m=0.0075)
    g = ring(40, 1.02 * D) / 5.0
    at_goals = FormationController(g, 5.0, ControllerParams(safety=safety))
    at_goals.tick(g, 5.0, np.zeros(40))
    assert at_goals._spread == 1.0
    inside = FormationController(g, 5.0, ControllerParams(safety=safety))
    z = g.copy()
    z[0] *= 0.5  # one robot halfway to the centre
    inside.tick(z, 5.0, np.zeros(40))
    assert inside._spread == pytest.approx(1.25 / 1.02)


def test_a_spread_target_is_spread_no_wider_than_the_view():
    """An unseen case: 60 robots bound for a 12 x 5 grid at 1.6 safety radii under a camera at
    5 m. Spread to 2.1 D the grid was wider than the image, so its goals were centred, off the
    robots, turning with the image, and the crowd chased them to the border for good. The
    spread is now capped where the placed shape fits the view."""
    from skyherd.services.core.safety import SafetyParams

    safety = SafetyParams(safety_m=0.15, lookahead_m=0.015, margin_m=0.0075)
    g = np.stack(np.meshgrid(np.arange(12), np.arange(5)), -1).reshape(-1, 2) * 0.24
    g = g - g.mean(axis=0)
    ctl = FormationController(g / 5.0, 5.0, ControllerParams(safety=safety, view_margin=0.03))
    assert ctl._spread > 1.5  # what the pitch alone asks for
    view = (-0.64, 0.64, -0.4, 0.4)  # 6.4 x 4 m at 5 m
    k = 0.03 * 0.8  # the margin: 3 % of the short side
    bw, bh = 1.28 - k, 0.8 - k  # where the filter's walls stand: half the margin in
    capped = 0
    for turn in (0.0, 0.7, 1.6):
        z = as_c(g / 5.0) * np.exp(1j * turn)  # the robots on the true shape, turned
        ctl = FormationController(g / 5.0, 5.0, ControllerParams(safety=safety, view_margin=0.03))
        full = ctl._spread
        res = ctl.tick(np.column_stack([z.real, z.imag]), 5.0, np.zeros(60), view=view)
        x0, y0 = np.ptp(z.real), np.ptp(z.imag)  # the true shape's extent at this turn
        want = min(full, 1.0 / max(x0 / bw, y0 / bh))  # as spread as the view allows
        capped += want < full
        assert np.ptp(res.goals_c.real) == pytest.approx(want * x0) and np.ptp(res.goals_c.imag) == pytest.approx(want * y0)
        assert np.ptp(res.goals_c.real) <= bw + 1e-9 and np.ptp(res.goals_c.imag) <= bh + 1e-9
        assert ctl.fits_view  # the target fits; only its spread was capped (no warning to give)
        assert res.goals_c.real.min() >= view[0] + k / 2 - 1e-9 and res.goals_c.imag.max() <= view[3] - k / 2 + 1e-9
    assert capped == 2  # turned, it did not fit spread


def as_c(p):
    return p[:, 0] + 1j * p[:, 1]


def test_a_robot_out_of_sight_stays_an_obstacle_where_it_stands():
    """Static camera, a crowd contracting towards its goals, one robot no longer seen (held at
    zero, an obstacle at its last place). The motion the gate fits on the moving crowd is not
    the image's own (it "zooms"); the lost robot's remembered place must not be carried by it
    (it was carried 3 m off in a 40-robot line, and its neighbours drove into it)."""
    from skyherd.services.core.gating import DetectionGate, GateParams
    from skyherd.sim.kinematics import step_unicycle

    rng = np.random.default_rng(3)
    cam = CameraPose(0.0, 0.0, 0.0, 20.0)
    ring = 3.0 * np.exp(2j * np.pi * np.arange(10) / 10)
    target = project(np.column_stack([ring.real, ring.imag]), cam)
    ctl = FormationController(target, cam.height, ControllerParams())
    gate = DetectionGate(10, GateParams(v_max=1.0))
    # Everyone starts twice as far out as the ring: the crowd contracts all along.
    pose = np.column_stack([2.0 * ring.real + rng.normal(0, 0.2, 10), 2.0 * ring.imag + rng.normal(0, 0.2, 10),
                            rng.uniform(-np.pi, np.pi, 10)])
    dt = 1.0 / 30.0
    lost_at = None
    for k in range(150):
        z, h = see(pose, cam)
        if k >= 30:  # robot 0 is no longer detected (the gate coasts it 0.2 s, then it is held)
            z[0], h[0] = np.nan, np.nan
        if k == 40:
            lost_at = pose[0, :2].copy()
        g = gate.filter(z, cam.height, dt, h)
        res = ctl.tick(g.points, cam.height, g.heading, dt, None, g.motion)
        pose = step_unicycle(pose, res.v, res.omega, dt)
    assert res.status[0] == Hold.NOT_DETECTED and res.v[0] == 0.0
    assert np.allclose(pose[0, :2], lost_at)  # held: it did not move
    remembered = ctl._seen_at[0]
    truth = project(lost_at[None], cam)[0]
    # metres: 2.2 m when carried by the gate's motion; what is left is the gate's own coasting
    # of its first 0.2 s unseen, before the controller holds it
    assert abs(remembered - complex(*truth)) * cam.height < 0.1


def test_a_target_that_fits_the_view_only_turned_is_placed_turned():
    """A line 1.6 units long in a view 2.0 x 1.2 (calibrated): robots lined up across the short
    side put eq. (7)'s placement there, where it cannot fit; the placement turns to the nearest
    rotation that fits, inside the view, and keeps the robots' centroid."""
    n = 9
    line = np.column_stack([np.linspace(-0.8, 0.8, n), np.zeros(n)])
    cam = CameraPose(0.0, 0.0, 0.0, 10.0)
    target = line  # calibrated image points at the target's height
    ctl = FormationController(target, cam.height, ControllerParams())
    view = (-1.0, 1.0, -0.6, 0.6)
    # the robots along the image's y axis, the short side: the least-squares turn is 90 degrees
    z = np.column_stack([np.full(n, 0.05), np.linspace(-0.5, 0.5, n)])
    res = ctl.tick(z, cam.height, np.zeros(n), 1 / 30, view=view)
    g = res.goals
    k = ctl.params.view_margin * 1.2
    assert ctl.fits_view
    assert (g[:, 0] >= view[0] + k - 1e-9).all() and (g[:, 0] <= view[1] - k + 1e-9).all()
    assert (g[:, 1] >= view[2] + k - 1e-9).all() and (g[:, 1] <= view[3] - k + 1e-9).all()
    assert np.allclose(g.mean(axis=0), z.mean(axis=0), atol=1e-9)
    # in the view already: eq. (7)'s own placement, untouched
    z2 = np.column_stack([np.linspace(-0.6, 0.6, n), np.full(n, 0.1)])
    res2 = FormationController(target, cam.height, ControllerParams()).tick(z2, cam.height, np.zeros(n), 1 / 30,
                                                                            view=view)
    res3 = FormationController(target, cam.height, ControllerParams(goals_in_view=False)).tick(
        z2, cam.height, np.zeros(n), 1 / 30, view=view)
    assert np.allclose(res2.goals, res3.goals)


@pytest.mark.parametrize("backwards", [False, True])
def test_robots_driving_at_each_other_both_turn_right_whichever_way_they_drive(backwards):
    """Two robots 3 m apart on a line, each bound for the other's place (two more far off fix
    the placement): driving forwards, or backwards (each faced away from its goal), both turn
    right of their direction of travel -- world omega < 0 -- once they would meet inside the
    barrier radius within anticipate_s; with it off the law drives them straight at each other."""
    from skyherd.services.core.formation import DeadlockParams
    from skyherd.services.core.safety import SafetyParams
    from skyherd.sim.detection import ideal

    cam = CameraPose(0.0, 0.0, 0.0, 10.0)
    target = np.array([[1.5, 0.0], [-1.5, 0.0], [0.0, 6.0], [0.0, -6.0]])
    east, west = np.radians(-90.0), np.radians(90.0)  # headings from +y, counter-clockwise
    a, b = (west, east) if backwards else (east, west)
    pose = np.array([[-1.5, 0.0, a], [1.5, 0.0, b], [0.0, 6.0, 0.0], [0.0, -6.0, 0.0]])
    omega = {}
    for horizon in (2.0, 0.0):
        params = ControllerParams(method="cbf", safety=SafetyParams(0.8), deadlock=DeadlockParams(anticipate_s=horizon))
        ctl = FormationController(project(target, cam), cam.height, params)
        pts, heading = ideal(pose, cam)
        res = ctl.tick(pts, cam.height, heading, 1 / 30)
        assert np.all(np.sign(res.v[:2]) == (-1.0 if backwards else 1.0))
        omega[horizon] = res.omega[:2]
    assert np.all(omega[2.0] < -0.1), omega
    assert_allclose(omega[0.0], 0.0, atol=1e-9)


@pytest.mark.parametrize("middle_seen", [True, False])
def test_robots_aim_past_one_standing_in_their_way_seen_now_or_where_last_seen(middle_seen):
    """A row of three, 3 m long, whose ends swap places round the middle robot, which stands at
    its goal (two more far off fix the placement). Both ends turn right of their line -- world
    omega < 0 -- by the tangent to the middle robot's barrier disc, so they pass it on opposite
    sides; with pass_standing off they drive straight at it (the oncoming rule, which would
    also turn them, is off here). A robot not detected this frame stands where it was last
    seen: the same turns."""
    from skyherd.services.core.formation import DeadlockParams
    from skyherd.services.core.safety import SafetyParams
    from skyherd.sim.detection import ideal

    cam = CameraPose(0.0, 0.0, 0.0, 10.0)
    target = np.array([[1.5, 0.0], [0.0, 0.0], [-1.5, 0.0], [0.0, 6.0], [0.0, -6.0]])
    east, west = np.radians(-90.0), np.radians(90.0)  # headings from +y, counter-clockwise
    pose = np.array([[-1.5, 0.0, east], [0.0, 0.0, 0.0], [1.5, 0.0, west], [0.0, 6.0, 0.0], [0.0, -6.0, 0.0]])
    omega = {}
    for on in (True, False):
        params = ControllerParams(method="cbf", safety=SafetyParams(0.8),
                                  deadlock=DeadlockParams(anticipate_s=0.0, pass_standing=on))
        ctl = FormationController(project(target, cam), cam.height, params)
        pts, heading = ideal(pose, cam)
        res = ctl.tick(pts, cam.height, heading, 1 / 30)
        assert res.v[1] == 0.0  # the middle one is at its goal
        if not middle_seen:
            pts, heading = pts.copy(), heading.copy()
            pts[1], heading[1] = np.nan, np.nan
        res = ctl.tick(pts, cam.height, heading, 1 / 30)
        assert np.all(res.v[[0, 2]] > 0.0) and res.v[1] == 0.0
        omega[on] = res.omega[[0, 2]]
    assert np.all(omega[True] < -0.5) and np.all(np.abs(omega[False]) < 0.1), omega


def test_a_driving_robot_missed_for_a_frame_is_not_passed_as_if_it_stood():
    """Robot 1 drives east 1.6 m ahead of robot 0, both bound east. Missed by one frame, robot
    1 is an obstacle where it was last seen; it did not stand there, so robot 0 keeps its line
    (found by review: robot 0 swerved, omega 0 -> -1.09, for a robot driving away from it)."""
    from skyherd.services.core.formation import DeadlockParams
    from skyherd.services.core.safety import SafetyParams
    from skyherd.sim.detection import ideal

    cam = CameraPose(0.0, 0.0, 0.0, 10.0)
    east = np.radians(-90.0)
    pose = np.array([[-3.0, 0.0, east], [-1.4, 0.0, east], [0.0, 6.0, 0.0], [0.0, -6.0, 0.0]])
    target = np.array([[1.0, 0.0], [2.6, 0.0], [0.0, 6.0], [0.0, -6.0]])
    params = ControllerParams(method="cbf", safety=SafetyParams(0.8), deadlock=DeadlockParams(anticipate_s=0.0))
    ctl = FormationController(project(target, cam), cam.height, params)
    pts, heading = ideal(pose, cam)
    first = ctl.tick(pts, cam.height, heading, 1 / 30)
    assert np.all(first.v[:2] > 0.0) and abs(first.omega[0]) < 1e-6
    pts, heading = pts.copy(), heading.copy()
    pts[1], heading[1] = np.nan, np.nan
    res = ctl.tick(pts, cam.height, heading, 1 / 30)
    assert res.v[0] > 0.0 and abs(res.omega[0]) < 1e-6, res.omega


def _drive_at_a_robot_never_confirmed(pass_sightings: bool) -> tuple[float, float]:
    """Robot 0 drives from (-3, 0) to a goal past robot 1, which stands at the origin and whose
    every other detection is a misdetection somewhere else, so the gate never confirms it.
    Returns the closest the two come and where robot 0 is along x after 8 s (m)."""
    from skyherd.services.core.gating import DetectionGate
    from skyherd.sim.kinematics import step_unicycle

    world = np.array([[3.0, 0.0], [0.0, 0.0], [0.0, 4.0], [0.0, -4.0]])
    cam = CameraPose(0.0, 0.0, 0.0, 20.0)
    ctl = FormationController(project(world, cam), cam.height, ControllerParams())
    gate = DetectionGate(4)
    pose = np.array([[-3.0, 0.0, -np.pi / 2], [0.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, -4.0, 0.0]])  # 0 faces +x
    dt, closest = 1 / 30, np.inf
    for k in range(240):
        z, h = see(pose, cam)
        if k % 2:
            z[1] = (0.2 + 0.001 * k, -0.15)  # a misdetection, never twice at one place
        g = gate.filter(z, cam.height, dt, h)
        assert np.isnan(g.points[1]).all()  # robot 1 is never usable
        res = ctl.tick(g.points, cam.height, g.heading, dt, untracked=g.untracked if pass_sightings else None)
        pose = step_unicycle(pose, res.v, res.omega, dt)
        closest = min(closest, float(np.hypot(*(pose[0, :2] - pose[1, :2]))))
    return closest, float(pose[0, 0])


def test_a_robot_the_gate_never_confirmed_is_kept_clear_of():
    """Issue 10 (found at 10 Hz under detector faults): a robot whose sightings alternated with
    misdetections never got a track, the controller never saw it, and a neighbour drove at it at
    full speed (0.996 safety radii). The gate's sightings of robots with no track now reach the
    safety filter as robots standing there."""
    safety = ControllerParams().safety.safety_m
    closest, _ = _drive_at_a_robot_never_confirmed(pass_sightings=False)
    assert closest < safety  # the fault, without them: 0.17 m of 0.8
    closest, x = _drive_at_a_robot_never_confirmed(pass_sightings=True)
    assert closest >= safety
    assert x > 0.0  # not frozen behind it: on its way round



def test_a_sighting_on_top_of_a_robot_in_use_is_no_obstacle():
    """A misdetection of a robot with no track that lands on one of ours in use: two robots
    cannot stand within half a safety radius of each other, and as an obstacle it pushed that
    robot off at v_max (found by the review of the untracked sightings)."""
    world = np.array([[3.0, 0.0], [0.0, 0.0], [0.0, 4.0], [0.0, -4.0], [-3.0, 0.0]])
    cam = CameraPose(0.0, 0.0, 0.0, 20.0)
    target = project(world, cam)
    pts = target + 1e-4
    pts[4] = np.nan  # robot 4 has no track; 0-3 are near their goals
    out = []
    for sighting in (None, pts[[1]] + 1e-4, np.array([[0.0, 0.04]])):  # none, on robot 1, 0.8 m from it
        ctl = FormationController(target, cam.height, ControllerParams())
        out.append(ctl.tick(pts, cam.height, np.zeros(5), 1 / 30, untracked=sighting))
    assert_allclose(out[1].v, out[0].v)
    assert_allclose(out[1].omega, out[0].omega)
    assert not np.allclose(out[2].v, out[0].v)  # a sighting beside it still counts


def test_a_sighting_that_jumps_while_the_robot_stands_gives_it_no_heading(rng):
    # Headings from motion: a robot moved uncommanded (pushed) took the direction it was seen to
    # go as its heading. Its displacement says nothing about which way it faces, and in the
    # simulator, where nothing pushes, half of the headings so taken were reversed (swapped ids,
    # the image-motion fit's error adding up). Now such a robot is only anchored afresh.
    ctl = controller(heading="motion")
    pose = np.column_stack([TARGET_WORLD, np.full(5, 0.4)])  # in formation: nothing to drive
    cam = TARGET_CAM
    for _ in range(15):  # the sighting noise becomes known (ten fits and more)
        z, _ = see(pose, cam)
        res = ctl.tick(z + rng.normal(0.0, 2e-4, z.shape), cam.height, None, 1 / 30)
    assert (res.v == 0).all() and np.isnan(ctl.heading_estimates).all()
    z, _ = see(pose, cam)
    z[0] += 0.05  # a metre off at 20 m, for a frame
    ctl.tick(z, cam.height, None, 1 / 30)
    ctl.tick(see(pose, cam)[0], cam.height, None, 1 / 30)
    assert np.isnan(ctl.heading_estimates[0])
