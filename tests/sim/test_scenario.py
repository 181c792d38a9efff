import pytest

from skyherd.sim.scenario import ScenarioError, World, builtin_names, camera_specs, load, parse

GOOD = """
name = "t"
[robots]
poses = [[0.0, 0.0, 0.0], [2.0, 0.0, 90.0]]
[target]
world_points = [[0.0, 1.0], [3.0, 1.0]]
camera = { x = 0.0, y = 0.0, height_m = 20.0 }
"""


def test_builtins_load_with_expected_sizes():
    assert builtin_names() == ["fig5", "fig6", "relay", "square20", "wide40"]
    sizes = {name: World.from_scenario(load(name)).n for name in builtin_names()}
    assert sizes == {"fig5": 4, "fig6": 6, "relay": 15, "square20": 20, "wide40": 40}
    cams = {name: [c.name for c in camera_specs(load(name))] for name in builtin_names()}
    assert cams == {"fig5": ["cam0"], "fig6": ["cam0"], "relay": ["left", "middle", "right"], "square20": ["cam0"],
                    "wide40": ["west", "east"]}
    fig5 = load("fig5")
    assert sorted(map(tuple, fig5.target.world_points)) == [(-10, -8), (-10, -3), (-5, -8), (-5, -3)]
    assert fig5.trajectory.kind == "circle" and load("fig6").trajectory.kind == "spiral"


def test_minimal_file_takes_defaults():
    sc = parse(GOOD.encode(), "t.toml")
    assert sc.avoidance.enabled and sc.avoidance.method == "cbf" and sc.target.assignment == "fixed"
    # Derived from the safety radius (0.8 m) and the speed limits (1 m/s, 3 rad/s).
    c, a = sc.controller, sc.avoidance
    assert c.k_omega == 3.0 and c.k_v == pytest.approx(2.4) and c.k_omega > c.k_v
    assert c.goal_deadband_m == pytest.approx(0.02) and sc.metrics.tolerance_m == pytest.approx(0.1)
    assert a.influence_m == pytest.approx(2.0) and a.lookahead_m == pytest.approx(0.08)
    assert c.gate_margin_m == pytest.approx(0.25)


@pytest.mark.parametrize("edit, key, words", [
    ("[camera]\nheigth_m = 3.0\n", "camera.heigth_m", "unknown key"),
    ("[controller]\nk_v = \"fast\"\n", "controller.k_v", "expected `float | null`"),
    ("[avoidance]\ngamma = 20.0\n", "avoidance.gamma", "below 0.5"),
    ("[avoidance]\nmethod = \"magic\"\n", "avoidance.method", "Invalid enum"),
    ("[avoidance]\nbrake_m = 0.5\n", "avoidance.brake_m", "must lie between"),
    ("[camera]\nheight_m = -1.0\n", "camera.height_m", "> 0"),
    ("[controller]\nk_v = 2.0\nk_omega = 1.0\n", "controller.k_omega", "must exceed"),
    ("[trajectory]\nkind = \"zigzag\"\n", "trajectory.kind", "Invalid enum"),
    ("[noise]\ndropout = 1.5\n", "noise.dropout", "< 1"),
    ("[avoidance]\ninfluence_m = 0.5\nsafety_radius_m = 0.8\n", "avoidance.influence_m", "must exceed"),
])
def test_errors_name_file_key_and_expectation(edit, key, words):
    with pytest.raises(ScenarioError) as err:
        parse((GOOD + edit).encode(), "my.toml")
    msg = str(err.value)
    assert msg.startswith("my.toml:") and key in msg and words in msg, msg


@pytest.mark.parametrize("old, new, key", [
    ("[2.0, 0.0, 90.0]", "[2.0, 0.0, nan]", "robots.poses[1][2]"),  # ran, with NaN distances reported
    ("[0.0, 1.0], [3.0", "[nan, 1.0], [3.0", "target.world_points[0][0]"),
    ('name = "t"', 'name = "t"\nduration_s = inf', "duration_s"),  # a traceback
    ('name = "t"', 'name = "t"\n[noise]\npixel_std = inf', "noise.pixel_std"),  # ran, never converged
    ('name = "t"', 'name = "t"\n[trajectory]\nkind = "static"\nyaw_rate_dps = -inf', "trajectory.yaw_rate_dps"),
    ('name = "t"', 'name = "t"\n[ros2]\nqos_depth = nan', "ros2.qos_depth"),  # a free-form table: walked too
])
def test_numbers_that_are_not_finite_are_refused_by_key(old, new, key):
    with pytest.raises(ScenarioError) as err:
        parse(GOOD.replace(old, new, 1).encode(), "my.toml")
    assert str(err.value).startswith(f"my.toml: key `{key}`: expected a finite number"), err.value


def test_a_negative_seed_is_refused():
    with pytest.raises(ScenarioError, match=r"key `seed`: expected `int` >= 0"):
        parse(GOOD.replace('name = "t"', 'name = "t"\nseed = -1').encode(), "my.toml")


def test_unknown_key_lists_the_allowed_ones():
    with pytest.raises(ScenarioError, match=r"expected one of: .*height_m"):
        parse((GOOD + "[camera]\nheigth_m = 3.0\n").encode(), "my.toml")


def test_structural_errors():
    with pytest.raises(ScenarioError, match="2 points but there are 3 robots"):
        parse(GOOD.replace("[2.0, 0.0, 90.0]", "[2.0, 0.0, 90.0], [1.0, 1.0, 0.0]").encode(), "x.toml")
    with pytest.raises(ScenarioError, match="outside the camera's view"):
        parse(GOOD.replace("[2.0, 0.0, 90.0]", "[200.0, 0.0, 90.0]").encode(), "x.toml")
    with pytest.raises(ScenarioError, match="missing required key `robots`"):
        parse(b'name = "x"\n[target]\nimage_points_px = [[1.0, 2.0]]\nheight_m = 3.0\n', "x.toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        parse(b"name = ", "x.toml")
    with pytest.raises(ScenarioError, match="x.toml: key `robots.random`: could not place 2 robots"):
        parse(GOOD.replace("poses = [[0.0, 0.0, 0.0], [2.0, 0.0, 90.0]]",
                           "random = { count = 2, size_m = [0.5, 0.5], min_separation_m = 1.0 }").encode(), "x.toml")


def test_missing_scenario_lists_builtins(tmp_path):
    with pytest.raises(ScenarioError, match="fig5, fig6, relay, square20, wide40"):
        load("nope")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load(tmp_path / "absent.toml")
    path = tmp_path / "mine.toml"
    path.write_text(GOOD)
    assert load(path).name == "t"


@pytest.mark.parametrize("table, line, key, words", [
    ("[robots]", "wheel_base_m = 0.1", "robots.wheel_base_m", "needs both"),
    ("[robots]", "preset = \"turtle\"", "robots.preset", "expected one of: 'gritsbot'"),
    ("[target]", "assignment = \"greedy\"", "target.assignment", "Invalid enum"),
])
def test_errors_in_the_required_tables(table, line, key, words):
    text = GOOD.replace(table, f"{table}\n{line}")
    with pytest.raises(ScenarioError) as err:
        parse(text.encode(), "my.toml")
    assert key in str(err.value) and words in str(err.value)


def _two_columns(pitch: float, extra: str = "", target_pitch: float | None = None) -> bytes:
    """Six robots in two columns ``pitch`` apart at paper scale (s = 0.75), the target the same
    columns at ``target_pitch`` (default: exactly where they start)."""
    tp = pitch if target_pitch is None else target_pitch
    poses = [[x, i * pitch, 90.0] for x in (-3.0, 3.0) for i in range(3)]
    goals = [[x, i * tp] for x in (-3.0, 3.0) for i in range(3)]
    return (f'name = "cols"\nduration_s = 12.0\n[camera]\nheight_m = 20.0\n[robots]\nposes = {poses}\n'
            f'footprint_radius_m = 0.3\n[target]\nworld_points = {goals}\n'
            f'camera = {{ x = 0.0, y = 0.0, height_m = 20.0 }}\n[avoidance]\nsafety_radius_m = 0.75\n{extra}').encode()


@pytest.mark.parametrize("text, key, words", [
    (_two_columns(1.0, "", 0.5), "target.world_points", "robots 0 and 1 are 0.5 m apart in the target, closer than "
                                                         "avoidance.safety_radius_m (0.75)"),
    (_two_columns(0.7, "", 1.0), "robots", "robots 0 and 1 start 0.7 m apart, closer than avoidance.safety_radius_m"),
    (_two_columns(1.0).replace(b"footprint_radius_m = 0.3", b"footprint_radius_m = 0.4"), "avoidance.safety_radius_m",
     "twice robots.footprint_radius_m"),
    (_two_columns(0.85, "lookahead_m = 0.1\nmargin_m = 0.05\n"), "target.world_points",
     "closer than the barrier filter keeps their look-ahead points"),
    # between s and s / 0.98: no look-ahead fits, and nothing was fitted (a helper's goals at 1.01 s)
    (_two_columns(1.0, "", 0.7575), "target.world_points",
     "needs goals more than avoidance.safety_radius_m / 0.98 = 0.7653 m apart"),
])
def test_geometry_no_controller_can_satisfy_is_a_load_error(text, key, words):
    """Found by trying unseen scenarios: each of these loaded, then never converged (or began
    in breach, or collided while 'converged')."""
    with pytest.raises(ScenarioError) as err:
        parse(text, "my.toml")
    assert f"key `{key}`" in str(err.value) and words in str(err.value), str(err.value)


def test_the_barrier_radius_is_fitted_to_a_target_closer_than_it():
    """Goals 0.85 m apart, s = 0.75: the derived look-ahead (0.075) and margin (0.0375) would
    keep look-ahead points 0.94 m apart; left unset, they shrink to fit 98 % of the closest goals
    -- with ``D + 2 l``, what two robots arriving face to face need (their look-ahead points
    ``2 l`` nearer than their centres), not ``D`` alone."""
    a = parse(_two_columns(0.85), "t.toml").avoidance
    assert a.safety_radius_m + 4 * a.lookahead_m + a.margin_m == pytest.approx(0.98 * 0.85)
    assert 0 < a.margin_m <= 0.0375 + 1e-12 and 0 < a.lookahead_m < 0.075
    a = parse(_two_columns(1.2), "t.toml").avoidance  # room enough: the usual derivation
    assert (a.lookahead_m, a.margin_m) == (pytest.approx(0.075), pytest.approx(0.0375))
    a = parse(_two_columns(0.85, "margin_m = 0.02\n"), "t.toml").avoidance  # a set margin is kept
    assert a.margin_m == 0.02 and 0.75 + 4 * a.lookahead_m + 0.02 == pytest.approx(0.98 * 0.85)
    # D fits but D + 2 l does not (goals 1.0 m apart): only the look-ahead shrinks
    a = parse(_two_columns(1.0), "t.toml").avoidance
    assert a.margin_m == pytest.approx(0.0375) and 0.75 + 4 * a.lookahead_m + 0.0375 == pytest.approx(0.98 * 1.0)


def test_the_fit_and_the_rules_follow_what_will_run():
    """A review: a gyroscopic file run with `--method cbf` was not fitted; with avoidance off,
    goals or starts closer than the safety radius are no fault; a random placement may not
    start robots closer than it, whatever the seed."""
    a = parse(_two_columns(0.85, 'method = "gyroscopic"\n'), "t.toml").avoidance
    assert a.safety_radius_m + 4 * a.lookahead_m + a.margin_m == pytest.approx(0.98 * 0.85)
    parse(_two_columns(1.0, "enabled = false\n", 0.5), "t.toml")  # loads
    parse(_two_columns(0.6, "enabled = false\n", 1.0), "t.toml")  # loads
    text = GOOD.replace("poses = [[0.0, 0.0, 0.0], [2.0, 0.0, 90.0]]",
                        "random = { count = 2, size_m = [6.0, 2.0], min_separation_m = 0.5 }")
    with pytest.raises(ScenarioError, match="robots.random.min_separation_m.*at least avoidance.safety_radius_m"):
        parse(text.encode(), "x.toml")


def test_gritsbot_preset_gives_the_wheel_model_and_its_limits():
    sc = parse(GOOD.replace("[robots]", "[robots]\npreset = \"gritsbot\"").encode(), "t.toml")
    r, c = sc.robots, sc.controller
    assert (r.footprint_radius_m, r.wheel_base_m, r.wheel_max_mps) == (0.055, 0.11, 0.2)
    assert c.v_max_mps == 0.2 and c.omega_max_rps == pytest.approx(3.636, abs=1e-3)


def test_stated_wheels_set_the_turn_rate_when_none_is_given():
    """A differential drive turns on the spot at 2 wheel_max / base. A file stating its wheels
    but no turn rate got 3 rad/s: a GRITSBot scaled x5 (3.64 rad/s) turned slower than its wheels
    allow and took 1.55x its limit on a line where the GRITSBot took 1.38x."""
    wheels = "[robots]\nwheel_base_m = 0.55\nwheel_max_mps = 1.0\nfootprint_radius_m = 0.25"
    c = parse(GOOD.replace("[robots]", wheels).encode(), "t.toml").controller
    assert c.omega_max_rps == pytest.approx(2 * 1.0 / 0.55)
    assert c.k_omega == pytest.approx(2 * 1.0 / 0.55)  # the gains follow
    given = parse((GOOD.replace("[robots]", wheels) + "[controller]\nomega_max_rps = 2.0\n").encode(), "t.toml").controller
    assert given.omega_max_rps == 2.0  # a stated rate is kept...
    fast = parse((GOOD.replace("[robots]", wheels) + "[controller]\nomega_max_rps = 9.0\n").encode(), "t.toml").controller
    assert fast.omega_max_rps == pytest.approx(2 * 1.0 / 0.55)  # ...within what the wheels allow
    assert parse(GOOD.encode(), "t.toml").controller.omega_max_rps == 3.0  # no wheels: 3 rad/s


@pytest.mark.parametrize("seed", [0, 7, 20])
def test_grid_dart_throwing_places_exactly_what_the_all_pairs_check_did(seed):
    """Same darts, same order, same verdicts: a seed's placement did not change with the grid."""
    import numpy as np

    from skyherd.sim.scenario import RandomPlacement, random_placement

    spec = RandomPlacement(count=40, center=(1.0, -2.0), size_m=(14.0, 9.0), min_separation_m=1.3)
    got = random_placement(spec, np.random.default_rng(seed))
    rng, pts = np.random.default_rng(seed), []
    while len(pts) < spec.count:
        cand = np.array([1.0 + (rng.random() - 0.5) * 14.0, -2.0 + (rng.random() - 0.5) * 9.0])
        if all(np.hypot(*(cand - q)) >= 1.3 for q in pts):
            pts.append(cand)
    heading = rng.uniform(-np.pi, np.pi, spec.count)
    assert np.array_equal(got, np.column_stack([np.array(pts), heading]))
    d = np.hypot(*(got[:, None, :2] - got[None, :, :2]).transpose(2, 0, 1))
    assert d[np.triu_indices(40, 1)].min() >= 1.3


TWO_CAMERAS = """
name = "two"
[[cameras]]
name = "a"
height_m = 20.0
trajectory = { kind = "static", center = [-10.0, 0.0] }
[[cameras]]
height_m = 25.0
fx = 800.0
trajectory = { kind = "circle", center = [10.0, 0.0], radius_m = 1.0, speed_mps = 0.2, keep_in_view = true }
[robots]
poses = [[-20.0, 0.0, 0.0], [0.0, 0.0, 90.0], [20.0, 0.0, 0.0]]
[target]
world_points = [[-20.0, 1.0], [0.0, 1.0], [20.0, 1.0]]
camera = { x = 0.0, y = 0.0, height_m = 60.0 }
"""


def test_cameras_array_each_with_its_own_lens_and_path():
    sc = parse(TWO_CAMERAS.encode(), "two.toml")
    a, b = sc.cameras
    assert (a.name, b.name) == ("a", "cam1")  # unnamed ones are numbered by position
    assert (a.height_m, b.height_m, b.fx) == (20.0, 25.0, 800.0)
    assert a.trajectory.kind == "static" and b.trajectory.keep_in_view and not a.trajectory.keep_in_view
    assert b.trajectory.max_height_m is None  # no climbing above the planned height
    # [camera] + [trajectory] mirror the first entry, so single-camera code keeps working.
    assert sc.camera.height_m == 20.0 and sc.trajectory.center == (-10.0, 0.0)
    world = World.from_scenario(sc)
    assert [r.name for r in world.cameras] == ["a", "cam1"]
    assert world.cameras[1].pose(0.0).height == 25.0 and world.camera_pose(0.0).x == -10.0
    # A single [camera] still loads, as one entry of the array.
    one = parse(GOOD.encode(), "t.toml")
    (only,) = camera_specs(one)
    assert only.name == "cam0" and only.height_m == one.camera.height_m and only.trajectory == one.trajectory


def test_cameras_array_errors_name_the_key():
    with pytest.raises(ScenarioError, match=r"\[camera\] \+ \[trajectory\].*not both"):
        parse((TWO_CAMERAS + "[camera]\nheight_m = 30.0\n").encode(), "x.toml")
    with pytest.raises(ScenarioError, match=r"cameras\[1\]\.name.*used twice"):
        parse(TWO_CAMERAS.replace("height_m = 25.0", 'name = "a"\nheight_m = 25.0').encode(), "x.toml")
    with pytest.raises(ScenarioError, match=r"cameras\[0\]\.name.*key chunk"):
        parse(TWO_CAMERAS.replace('name = "a"', 'name = "a/b"').encode(), "x.toml")
    with pytest.raises(ScenarioError, match=r"cameras\[1\]\.trajectory\.max_height_m"):
        parse(TWO_CAMERAS.replace("keep_in_view = true", "keep_in_view = true, max_height_m = 10.0").encode(), "x")
    # A robot no camera sees at the start: named, with every camera's pose.
    with pytest.raises(ScenarioError, match=r"robot\(s\) \[2\] start outside every camera's view.*a CameraPose"):
        parse(TWO_CAMERAS.replace("[20.0, 0.0, 0.0]]", "[60.0, 0.0, 0.0]]").encode(), "x.toml")
