"""Issue 10: crowded and crossing scenes -- no deadlock, no breach, no chatter, feasible commands,
near the physical limit. Each bug the issue reports has a test here that fails with the old
controller (the paper's gyroscopic term, still selectable as ``avoidance.method``)."""

import json

import msgspec
import numpy as np
import pytest

from skyherd.services.cli import main
from skyherd.services.simulation import simulate
from skyherd.sim import suite
from skyherd.sim.scenario import load


def run(name, scale="lab", camera="static", faults=False, method="cbf", assignment="fixed", seed=0, **noise):
    sc = suite.build(suite.Case(name, scale, camera, faults, seed), method=method, assignment=assignment)
    if noise:
        sc = msgspec.structs.replace(sc, noise=msgspec.structs.replace(sc.noise, **noise))
    return simulate(sc, record_pairwise=False)


def safe(r) -> bool:
    return r.collisions == 0 and r.min_distance_m >= r.safety_radius_m


@pytest.mark.parametrize("name", suite.CASES)
def test_every_case_converges_safely_near_the_limit_with_assignment(name):
    r = run(name, assignment="optimal")
    assert r.converged_s is not None and safe(r), r.summary()
    if r.limit_ratio is not None:  # swap8 starts in formation once robots are interchangeable
        assert r.limit_ratio <= 2.5, r.summary()


@pytest.mark.parametrize("name, scale", [("swap8", "lab"), ("swap8", "paper"), ("away10", "paper"),
                                         ("crowd16_line", "lab"), ("cluster12_ring", "paper")])
def test_fixed_ids_cross_and_converge_without_breach(name, scale):
    r = run(name, scale)
    assert r.converged_s is not None and safe(r) and not r.deadlocked, r.summary()


@pytest.mark.parametrize("scale", ["lab", "paper"])
def test_rows_swapping_head_on_pass_each_other_instead_of_stopping_face_to_face(scale):
    """Issue 10: "in the swap case each robot's turn towards its goal cancels its avoidance
    turn". With the barrier filter alone the columns still met face to face: the filter slowed
    both robots of a pair along their common line, the deadlock rules backed them off after
    0.4-1.5 s, and the swap took 2.4x (lab) / 2.3x (paper) the physical limit. Keeping right
    of oncoming robots before the barrier acts: under 1.6x."""
    off = suite.build(suite.Case("swap8", scale, "static", False, 0))
    off = msgspec.structs.replace(off, avoidance=msgspec.structs.replace(off.avoidance, anticipate_s=0.0))
    old = simulate(off, record_pairwise=False)
    assert old.converged_s is not None and old.limit_ratio > 2.0, old.summary()
    new = run("swap8", scale)
    assert new.converged_s is not None and safe(new) and new.limit_ratio < 1.6, new.summary()


@pytest.mark.parametrize("scale", ["lab", "paper"])
def test_robots_pass_a_robot_standing_in_their_way_instead_of_sliding_round_it_for_seconds(scale):
    """Rows of three whose end robots swap places round the middle one, standing at its goal
    (``pass12``, a case the suite did not have). The barrier only let the ends slide along the
    middle robot's disc; the slide turned each until its goal lay behind, it flipped to driving
    backwards, and the slide turned it back: 7 s of that, 5.8x (lab) / 5.2x (paper) the
    physical limit. Aiming past it on a tangent, each end on its own right: 2.0x / 2.1x."""
    on = suite.build(suite.Case("pass12", scale, "static", False, 0), duration_s=25.0)  # converged by 15 s
    off = msgspec.structs.replace(on, avoidance=msgspec.structs.replace(on.avoidance, pass_standing=False))
    old = simulate(off, record_pairwise=False)
    assert old.converged_s is not None and old.limit_ratio > 4.0, old.summary()
    new = simulate(on, record_pairwise=False)
    assert new.converged_s is not None and safe(new) and new.limit_ratio < 2.5, new.summary()


@pytest.mark.parametrize("label", ["ring40/paper/static", "ring40/lab/spiral", "ring40/lab/static/assign"])
def test_robots_inside_a_ring_packed_to_the_barrier_radius_get_out_to_it(label):
    """``ring40``, a case the suite did not have: 40 random starts to a ring whose goals are 1.05
    safety radii apart (1.02 barrier radii). Robots starting inside it must leave through their
    own slot, between goals with no room to steer: without spreading the ring first they
    circled inside it on their detours, 4.4 m in the last 10 s, and half the runs never formed
    (with assignment: none)."""
    r = simulate(suite.from_label(label), record_pairwise=False)
    assert r.converged_s is not None and safe(r) and r.limit_ratio < 2.6, r.summary()
    assert r.settled_path_m < 0.05, r.summary()


@pytest.mark.parametrize("label", ["ring40/paper/static/faults", "ring40/paper/spiral/faults/assign"])
def test_robots_parked_a_barrier_radius_apart_are_not_shoved_by_noise(label):
    """ring40's goals stand 1.02 barrier radii apart: at paper scale 1 px of noise (7 cm) read
    parked neighbours inside the radius, the filter pushed them apart, and robots at their goals
    drove 15 cm in the last 10 s; with assignment a pair came to 0.996 safety radii. Robots at
    rest are no longer pushed apart by each other."""
    r = simulate(suite.from_label(label), record_pairwise=False)
    assert r.converged_s is not None and safe(r), r.summary()
    assert r.settled_path_m < 0.05, r.summary()


def test_robots_arriving_face_to_face_reach_goals_a_fitted_barrier_radius_apart():
    """An unseen case: two columns of ten GRITSBots 0.189 m apart swapping sides under the
    spiralling camera. The barrier radius was fitted to 0.185 m (goals 0.189 m apart), but two
    robots arriving face to face have their look-ahead points 2 l = 28 mm nearer than their
    centres: four stopped 8 mm short and swung forwards and backwards there, 17.6 cm in the
    last 10 s. The look-ahead is now fitted so that D + 2 l fits between the goals too."""
    from skyherd.sim.scenario import from_dict

    ys = np.linspace(-0.85, 0.85, 10).tolist()
    sc = from_dict({
        "name": "columns", "duration_s": 45.0, "camera": {"height_m": 5.0},
        "trajectory": {"kind": "spiral", "radius_m": 0.05, "radius_end_m": 0.2, "speed_mps": 0.06, "yaw_rate_dps": 4.0},
        "robots": {"preset": "gritsbot", "poses": [[-1.2, y, -90.0] for y in ys] + [[1.2, y, 90.0] for y in ys]},
        "target": {"world_points": [[1.2, y] for y in ys] + [[-1.2, y] for y in ys],
                   "camera": {"x": 0.0, "y": 0.0, "yaw_deg": 0.0, "height_m": 5.0}},
        "controller": {"v_max_mps": 0.2}, "avoidance": {"safety_radius_m": 0.15},
        "vision": {"dictionary": "DICT_4X4_100"}}, "columns")
    a = sc.avoidance
    assert a.safety_radius_m + 4 * a.lookahead_m + a.margin_m <= 0.189
    r = simulate(sc, record_pairwise=False)
    assert r.converged_s is not None and safe(r), r.summary()
    assert r.settled_path_m < 0.05, r.summary()


def test_a_parked_robot_by_the_view_border_is_not_kicked_by_noise_in_the_image_motion():
    """A 3.6 m line nearly as wide as a static camera's view, with 1 px of noise and the
    detector faults: the image's own motion fitted on one frame pair is noise divided by the
    frame time, and its rotation noise times the line's half-length read 1.1-1.9 m/s of drift
    at the end robot. The view's wall then drove that robot, parked 0.4 m inside it, at up to
    v_max for a frame at a time: 24 cm in the last 10 s. The walls now get the image motion
    low-passed over 0.3 s."""
    r = run("crowd16_line", "paper", faults=True, seed=1)
    assert r.converged_s is not None and safe(r), r.summary()
    assert r.settled_path_m < 0.05, r.summary()


def test_square_of_twenty_deadlocked_the_paper_method_and_converges_with_the_barrier_filter():
    """Issue 10: at lab scale the 20-robot square (goals 0.24 m apart) never converged: pairs
    locked at exactly the safety radius + the hard-coded 0.1 m brake margin. Reproduced with
    the old controller (gyroscopic term, 0.1 m margin, the old default gains)."""
    sc = suite.build(suite.Case("square20", "lab", "static", False, 0), method="gyroscopic")
    sc = msgspec.structs.replace(sc, controller=msgspec.structs.replace(sc.controller, k_v=0.5, k_omega=1.5),
                                 avoidance=msgspec.structs.replace(sc.avoidance, stop_margin_m=0.1))
    old = simulate(sc, record_pairwise=False)
    assert old.converged_s is None and old.at_goal < 10
    assert old.min_distance_m == pytest.approx(0.15 + 0.1, abs=0.03)  # locked at the brake distance
    new = run("square20", "lab")
    assert new.converged_s is not None and safe(new) and new.at_goal == 20


def test_faults_breached_the_safety_radius_with_the_paper_method_never_with_the_filter():
    """Issue 10: under pixel noise, dropouts, outliers, swaps and lost frames the paper's term
    let robots inside the safety radius; the barrier filter does not."""
    old = run("crowd30_circle", "paper", faults=True, method="gyroscopic")
    assert old.min_distance_m < old.safety_radius_m
    for name, camera in [("crowd30_circle", "static"), ("crowd20_circle", "spiral")]:
        r = run(name, "paper", camera, faults=True, assignment="optimal")
        assert safe(r) and r.converged_s is not None, r.summary()


def test_robots_stand_still_after_convergence_under_one_pixel_of_noise():
    """Issue 10: 1 px of noise is ~2.8 cm at 25 m, above a 2 cm constant dead-band: robots kept
    driving and flipping omega. The dead-band now follows the measured noise."""
    r = run("cluster12_ring", "paper", assignment="optimal", pixel_std=1.0)
    assert r.converged_s is not None and r.converged_s < r.sim_s - 10.0
    assert r.settled_path_m < 0.05, r.summary()
    assert r.omega_flips_per_min < 10.0
    old = run("cluster12_ring", "paper", method="gyroscopic", assignment="optimal", pixel_std=1.0)
    assert old.settled_path_m > 0.05 and old.omega_flips_per_min > 30  # the old constant band: still driving


@pytest.mark.parametrize("method", ["cbf", "gyroscopic"])
def test_commands_respect_the_differential_drive(method):
    """Issue 10: v and omega were limited separately, asking more than the wheels can give."""
    r = run("cluster12_ring", "lab", method=method)
    assert r.infeasible_fraction == 0.0
    assert max(r.path_length_m) > 0.5  # they did drive


def test_simulate_json_reports_the_limit_the_ratio_and_the_settled_path(capsys):
    assert main(["simulate", "fig5", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["limit_s"] > 0 and s["limit_ratio"] == pytest.approx(s["converged_s"] / s["limit_s"])
    assert s["settled_path_m"] < 0.05 and s["method"] == "cbf" and s["deadlocked"] is False


def test_paper_experiments_stay_reproducible_with_the_gyroscopic_method():
    sc = load("fig5")
    sc = msgspec.structs.replace(sc, avoidance=msgspec.structs.replace(sc.avoidance, method="gyroscopic"))
    r = simulate(sc, record_pairwise=False)
    assert r.method == "gyroscopic" and r.converged_s is not None and r.min_distance_m > 0.8


def test_bench_formation_prints_rows_and_a_summary(capsys):
    assert main(["bench", "formation", "--cases", "away10", "--scales", "lab", "--cameras", "static",
                 "--faults", "off", "--methods", "cbf,gyroscopic", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["method"] for r in out["rows"]] == ["cbf", "gyroscopic"]
    keys = {"robots", "converged_s", "limit_s", "limit_ratio", "min_distance_m", "collisions", "deadlocked",
            "settled_path_m", "tick_ms"}
    assert keys <= set(out["rows"][0])
    cbf = next(s for s in out["summary"] if s["method"] == "cbf")
    assert cbf["converged"] == 1 and cbf["breaches"] == 0


def test_bench_formation_runs_the_suite_with_headings_from_motion(capsys):
    assert main(["bench", "formation", "--cases", "away10,relay", "--scales", "lab", "--cameras", "static",
                 "--faults", "off", "--methods", "cbf", "--heading", "motion", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["method"] for r in rows] == ["cbf+motion", "cbf+motion"]
    # how far the headings from motion were off: one camera reports it (none here: no noise), several not yet
    assert rows[0]["heading_error_deg"] is not None and rows[0]["heading_error_deg"] <= 2.0
    assert rows[1]["heading_error_deg"] is None
    assert suite.build(suite.Case("away10", "lab", "static", False, 0), heading="motion").controller.heading == "motion"
    assert suite.build(suite.Case("relay", "paper", "multi", False, 0), heading="motion").controller.heading == "motion"
    assert suite.build(suite.Case("away10", "lab", "static", False, 0)).controller.heading == "measured"


def test_bench_formation_refuses_an_unknown_case():
    with pytest.raises(SystemExit, match="unknown case"):
        main(["bench", "formation", "--cases", "crowd99"])


def test_suite_cases_start_clear_of_the_barrier_and_every_goal_fits_it():
    """Every case is solvable as posed: robots start outside the barrier radius of each other,
    and the target's points are far enough apart for robots at their goals to stand there."""
    from skyherd.sim.scenario import World

    for case in suite.cases(cameras=("static",), faults=(False,)):
        sc = suite.build(case)
        world = World.from_scenario(sc)
        a = sc.avoidance
        assert a.safety_radius_m == pytest.approx(0.15 * suite.SCALES[case.scale])
        barrier = a.safety_radius_m + 2 * a.lookahead_m + a.margin_m

        def closest(xy):
            d = np.hypot(*(xy[:, None] - xy[None, :]).transpose(2, 0, 1))
            return d[np.triu_indices(len(xy), 1)].min()

        assert closest(world.initial_pose[:, :2]) > barrier, case.label
        assert closest(world.target_shape_m) >= barrier + 2 * a.lookahead_m - 1e-9, case.label


def test_robots_driving_backwards_keep_a_right_heading_from_image_motion():
    """Without marker headings the heading comes from image motion; a robot driven backwards
    moves against its heading, which the estimate must account for, or it would turn away."""
    sc = suite.build(suite.Case("away10", "lab", "static", False, 0))
    sc = msgspec.structs.replace(sc, controller=msgspec.structs.replace(sc.controller, heading="motion"))
    r = simulate(sc, record_pairwise=False)
    assert r.converged_s is not None and safe(r), r.summary()
    assert (np.asarray(r.trace.v) < 0).any()  # it did drive backwards


def test_scale_scenarios_load_by_name_and_bench_scale_reports_the_whole_process():
    from skyherd.bench.scale import bench_scale
    from skyherd.sim.scale import scale_scenario

    sc = load("scale:300")
    assert sc.robots.random.count == 300 and len(sc.target.world_points) == 300
    assert scale_scenario(3000).vision.dictionary == "none"  # no predefined dictionary has 3000 ids
    rows = bench_scale(sizes=(100, 200), duration_s=2.0)
    assert [r["robots"] for r in rows] == [100, 200] and rows[0]["sim_s"] == pytest.approx(2.0)
    for r in rows:
        # the process's wall time holds the command's own, which holds the loop
        assert r["process_s"] >= r["command_wall_s"] >= r["loop_s"] > 0
        assert 0 < r["controller_share"] < 1
    assert "growth" in rows[1]


def test_simulate_wall_time_counts_the_whole_command(capsys):
    assert main(["simulate", "scale:200", "--duration", "1", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["sim_s"] == pytest.approx(1.0) and s["robots"] == 200
    assert s["wall_s"] > s["loop_wall_s"] > 0 and s["speedup"] == pytest.approx(s["sim_s"] / s["wall_s"])


def test_a_scale_label_that_is_not_a_number_is_a_clear_error():
    from skyherd.sim.scenario import ScenarioError

    with pytest.raises(ScenarioError, match="scale:N"):
        load("scale:many")


def test_a_line_nearly_as_wide_as_the_view_converges_with_every_robot_kept_in_sight():
    """crowd16_line seed 1 (an unseen case), its camera at 5 m (a 4 m short side for a 3.6 m
    line), never converged: the line was placed on the crowd's centroid, the end robot drove to
    a goal past the image border and was held, unseen, for the rest of the run. Goals kept
    inside the view, and the view's sides as barriers (the camera's drift included), keep
    every robot seen."""
    r = simulate(suite.build(suite.Case("crowd16_line", "lab", "static", False, 1), camera_m=5.0), record_pairwise=False)
    assert r.converged_s is not None and safe(r) and not r.deadlocked and r.at_goal == 16, r.summary()


def test_fifty_robots_to_fixed_slots_of_a_packed_grid_no_longer_wait_for_room():
    """Fixed ids, 50 random starts to a 10 x 5 grid at 1.8 safety radii: robots bound for the
    inside slots waited between parked ones that could not make room (74 s, 7.3x the limit).
    Spread first, then contracted: about half that."""
    r = run("crowd50_grid")
    assert r.converged_s is not None and safe(r) and r.limit_ratio < 4.5, r.summary()


RINGS_AT_6M5 = """
name = "rings_noise1_6m5"
description = "25 GRITSBots from random starts to two concentric rings, camera at 6.5 m, 1 px noise"
duration_s = 45
seed = 23
[camera]
height_m = 6.5
[trajectory]
kind = "static"
center = [0.0, 0.0]
[robots]
random = { count = 25, center = [0.0, 0.0], size_m = [2.9, 1.7], min_separation_m = 0.225 }
preset = "gritsbot"
[target]
world_points = [
  [0.45, 0.0], [0.3641, 0.2645], [0.1391, 0.428], [-0.1391, 0.428], [-0.3641, 0.2645],
  [-0.45, 0.0], [-0.3641, -0.2645], [-0.1391, -0.428], [0.1391, -0.428], [0.3641, -0.2645],
  [0.7841, 0.1589], [0.6516, 0.4641], [0.4065, 0.689], [0.0911, 0.7948], [-0.24, 0.7631],
  [-0.5297, 0.5995], [-0.7277, 0.3323], [-0.8, 0.0076], [-0.7339, -0.3185], [-0.5409, -0.5894],
  [-0.2544, -0.7585], [0.0761, -0.7964], [0.3934, -0.6966], [0.6427, -0.4763], [0.7809, -0.1737],
]
camera = { x = 0.0, y = 0.0, yaw_deg = 0.0, height_m = 6.5 }
[controller]
v_max_mps = 0.2
[avoidance]
safety_radius_m = 0.15
[noise]
pixel_std = 1.0
"""


def test_a_noise_band_wider_than_the_tolerance_still_parks_robots_inside_it(tmp_path):
    """An unseen case: 1 px at 6.5 m makes the noise-following dead-band ~22 mm, wider than the
    lab tolerance (s / 8 = 18.75 mm). Robots parked the first frame noise showed them inside the
    band, anywhere up to 22 mm out: every robot stood still and the formation error stayed at
    22 mm, never converged. A moving robot now parks only when its low-passed error is inside
    the band too, which it reaches close to its goal."""
    path = tmp_path / "rings.toml"
    path.write_text(RINGS_AT_6M5)
    r = simulate(load(str(path)), record_pairwise=False)
    assert r.converged_s is not None and not r.deadlocked, r.summary()
    assert r.formation_error_m < 0.75 * r.tolerance_m and r.at_goal >= 24
    assert safe(r) and r.settled_path_m < 0.05


CROSSROADS = """
name = "crossroads"
description = "4 robots 8 m out north, east, south and west, each bound across the middle"
duration_s = 40
seed = 0
[camera]
height_m = 25.0
[trajectory]
kind = "static"
center = [0.0, 0.0]
[robots]
poses = [[0, 8.0, 180], [8.0, 0, 90], [0, -8.0, 0], [-8.0, 0, -90]]
footprint_radius_m = 0.3
[target]
world_points = [[0.0, -3.0], [-3.0, 0.0], [3.0, 0.0], [0.0, 3.0]]
camera = { x = 0.0, y = 0.0, yaw_deg = 0.0, height_m = 25.0 }
[controller]
v_max_mps = 1.0
[avoidance]
safety_radius_m = 0.8
"""


def test_a_crowd_sliding_along_itself_without_progress_counts_as_held(tmp_path):
    """An unseen case: four robots meeting at a crossroads slid along each other at half speed
    for 25 s, the filter never slowing them enough to count as held, their goals (placed on the
    crowd) sliding with them; the group drifted 18 m and took 4.3x the limit. Constrained for
    stall_s without getting closer, a robot is held: the detours and the tie-break resolve it."""
    path = tmp_path / "crossroads.toml"
    path.write_text(CROSSROADS)
    r = simulate(load(str(path)), record_pairwise=False)
    assert r.converged_s is not None and safe(r), r.summary()
    assert r.limit_ratio < 2.5 and max(r.path_length_m) < 12.0, r.summary()
