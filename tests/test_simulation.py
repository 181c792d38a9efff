"""The paper's three experiments, reproduced closed-loop (Sec. IV, Figs. 5-6)."""

import msgspec
import numpy as np
import pytest

from skyherd.services.simulation import converged_time, count_collisions, simulate
from skyherd.sim.scenario import load


@pytest.mark.parametrize("name", ["fig5", "fig6", "square20"])
def test_scenarios_converge_without_collision(name):
    sc = load(name)
    res = simulate(sc)
    assert res.formation_error_m < sc.metrics.tolerance_m
    assert res.converged_s is not None and res.converged_s < 0.8 * sc.duration_s
    assert res.collisions == 0
    assert res.min_distance_m > sc.avoidance.safety_radius_m
    # The formation error fell by orders of magnitude from where it started.
    assert res.trace.formation_error[0] > 20 * res.formation_error_m
    # Pairwise homographies converge to H^d (Fig. 5, bottom row).
    pw = np.asarray(res.trace.pairwise)
    hd = np.asarray(res.trace.hd)
    assert np.nanmax(np.abs(pw[-1] - hd[-1])) < 0.02
    assert np.nanmax(np.abs(pw[0] - hd[0])) > 0.1


def test_square20_avoidance_keeps_the_safety_radius_where_none_comes_closer():
    sc = load("square20")
    with_ca = simulate(sc, avoidance=True)
    without = simulate(sc, avoidance=False)
    r = sc.avoidance.safety_radius_m
    assert with_ca.min_distance_m > r
    assert without.min_distance_m < r
    assert without.collisions > with_ca.collisions == 0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_square20_other_random_placements(seed):
    res = simulate(load("square20"), seed=seed, record_pairwise=False)
    assert res.converged_s is not None and res.collisions == 0
    assert res.min_distance_m > 0.8


def test_fig5_converges_under_detection_noise_and_dropouts():
    sc = load("fig5")
    noisy = msgspec.structs.replace(sc, noise=msgspec.structs.replace(sc.noise, pixel_std=0.5, heading_std_deg=2.0,
                                                                      dropout=0.1))
    res = simulate(noisy)
    assert res.formation_error_m < sc.metrics.tolerance_m and res.collisions == 0


@pytest.mark.parametrize("name", ["fig5", "fig6"])
def test_headings_from_image_motion_with_the_drones_reported_motion(name):
    sc = load(name)
    c = msgspec.structs.replace(sc.controller, heading="motion", camera_motion="known")
    res = simulate(msgspec.structs.replace(sc, controller=c))
    assert res.formation_error_m < sc.metrics.tolerance_m and res.collisions == 0


def test_headings_from_image_motion_with_a_static_camera():
    sc = load("fig5")
    static = msgspec.structs.replace(sc, trajectory=msgspec.structs.replace(sc.trajectory, kind="static"),
                                     controller=msgspec.structs.replace(sc.controller, heading="motion"))
    res = simulate(static)
    assert res.formation_error_m < sc.metrics.tolerance_m


def test_convergence_time_and_collision_counting():
    t = np.arange(6.0)
    assert converged_time(t, np.array([5, 3, 0.05, 0.2, 0.05, 0.01]), 0.1) == 4.0
    assert converged_time(t, np.array([5, 3, 0.05, 0.2, 0.05, 0.3]), 0.1) is None
    # inside the tolerance only in the last second of the run: not held, not converged
    assert converged_time(t, np.array([5, 3, 0.05, 0.2, 0.3, 0.05]), 0.1) is None
    assert converged_time(t, np.array([5, 3, 0.05, 0.2, 0.3, 0.05]), 0.1, hold_s=0.0) == 5.0
    # Two robots touch twice (two separate contacts), a third never.
    x = np.array([3, 0.5, 0.4, 3, 0.5, 3])
    poses = np.zeros((6, 3, 3))
    poses[:, 1, 0] = x
    poses[:, 2, 0] = 10
    assert count_collisions(poses, radius=0.3) == 2



@pytest.mark.parametrize("name", ["fig5", "square20"])
def test_converges_with_lost_frames_missed_markers_and_outliers(name):
    """The issue's robustness case: 10 % frames lost, 10 % markers missed, 5 % outliers."""
    sc = load(name)
    faulty = msgspec.structs.replace(sc, noise=msgspec.structs.replace(sc.noise, dropout=0.1, frame_drop=0.1,
                                                                       outlier=0.05))
    res = simulate(faulty, record_pairwise=False)
    assert res.frames_dropped > 0 and res.detections_rejected > 0
    assert res.formation_error_m < sc.metrics.tolerance_m and res.converged_s is not None
    assert res.collisions == 0 and res.min_distance_m > 0.8
    # And without the gate the outliers do throw the paper's controller off (the barrier
    # filter's aligned law is dragged less, but the gate is what removes them).
    off = msgspec.structs.replace(faulty, controller=msgspec.structs.replace(faulty.controller, reject_outliers=False))
    paper_on = simulate(faulty, record_pairwise=False, method="gyroscopic")
    paper_off = simulate(off, record_pairwise=False, method="gyroscopic")
    assert paper_off.formation_error_m > paper_on.formation_error_m * 2


def test_robots_crossing_with_half_a_second_of_latency_keep_the_safety_radius():
    """Commands acting 0.5 s after their frame (``noise.latency_s``): the robots keep moving
    meanwhile. A filter that ignores it let the 8-robot swap come to 0.71 m of 0.75 m. The
    radii it widens by half a second of travel make the swap slow (about 40 s; 9 s without
    latency), so it gets 90 s."""
    sc = load("suite:swap8/paper")
    sc = msgspec.structs.replace(sc, duration_s=90.0, noise=msgspec.structs.replace(sc.noise, latency_s=0.5))
    res = simulate(sc, record_pairwise=False)
    assert res.min_distance_m >= sc.avoidance.safety_radius_m
    assert res.converged_s is not None


@pytest.mark.parametrize("pitch", [0.85, 0.9])
def test_robots_placed_in_a_formation_closer_than_the_barrier_radius_stay_in_it(pitch):
    """An unseen case: 20 robots standing in their target, columns 0.889 m apart at s = 0.75.
    The filter kept look-ahead points s + 2 l + margin = 0.94 m apart, so it drove them out of
    the formation (3 m in the last 10 s, never converged); left unset, l and margin are now
    fitted to the target's closest goals. Here 10 robots in columns 0.85 and 0.9 m apart."""
    from skyherd.sim.scenario import parse

    poses = [[x, i * pitch, 90.0] for x in (-3.0, 3.0) for i in range(5)]
    text = (f'name = "cols"\nduration_s = 12.0\n[camera]\nheight_m = 20.0\n[robots]\nposes = {poses}\n'
            f'footprint_radius_m = 0.3\n[target]\nworld_points = {[p[:2] for p in poses]}\n'
            f'camera = {{ x = 0.0, y = 0.0, height_m = 20.0 }}\n[avoidance]\nsafety_radius_m = 0.75\n')
    res = simulate(parse(text.encode(), "cols.toml"))
    assert res.converged_s == 0.0 and res.settled_path_m < 1e-6 and res.min_distance_m == pytest.approx(pitch)


@pytest.mark.parametrize("gap_m", [6.0, 3.0])
def test_two_robots_under_detection_faults_form_and_stand_still(gap_m):
    """An unseen case: two robots 6 m apart whose target is the same pair (in formation from the
    start, or 3 m apart to close up), under the suite's faults (outliers, swaps, dropouts, lost
    frames, 1 px). The detection gate's fast path took any two detections, as two points always
    fit one similarity: an outlier moved both goals, and the pair in formation drove 0.76 m in
    its last 10 s."""
    from skyherd.sim.scenario import parse

    text = (f'name = "pair"\nduration_s = 30.0\n[camera]\nheight_m = 25.0\n[robots]\n'
            f'poses = [[-3.0, 0.0, -90.0], [3.0, 0.0, 90.0]]\nfootprint_radius_m = 0.275\n'
            f'[target]\nworld_points = [[{-gap_m / 2}, 0.0], [{gap_m / 2}, 0.0]]\n'
            f'camera = {{ x = 0.0, y = 0.0, height_m = 25.0 }}\n[avoidance]\nsafety_radius_m = 0.75\n'
            f'[noise]\npixel_std = 1.0\ndropout = 0.1\noutlier = 0.05\nswap = 0.01\nframe_drop = 0.1\n')
    res = simulate(parse(text.encode(), "pair.toml"), record_pairwise=False)
    assert res.converged_s is not None and res.converged_s < 15.0
    assert res.settled_path_m < 0.05, res.settled_path_m


HIGH_CAMERA_RING = """
name = "ring15_h50"
duration_s = 30.0
seed = 0
[camera]
height_m = 50.0
[trajectory]
kind = "static"
[robots]
random = { count = 15, center = [0, 0], size_m = [14.0, 9.0], min_separation_m = 1.2 }
footprint_radius_m = 0.275
wheel_base_m = 0.55
wheel_max_mps = 1.0
[target]
world_points = [[4.0, 0.0], [3.6542, 1.6269], [2.6765, 2.9726], [1.2361, 3.8042], [-0.4181, 3.9781],
                [-2.0, 3.4641], [-3.2361, 2.3511], [-3.9126, 0.8316], [-3.9126, -0.8316], [-3.2361, -2.3511],
                [-2.0, -3.4641], [-0.4181, -3.9781], [1.2361, -3.8042], [2.6765, -2.9726], [3.6542, -1.6269]]
camera = { x = 0.0, y = 0.0, yaw_deg = 0.0, height_m = 50.0 }
[controller]
v_max_mps = 1.0
[avoidance]
safety_radius_m = 0.75
[noise]
pixel_std = 1.0
[vision]
dictionary = "none"
"""


def test_a_noise_band_twice_the_tolerance_still_converges(tmp_path):
    """1 px at 50 m is 5.6 cm: the raw noise band (3 sigma, 17 cm) is twice the tolerance (9.4 cm).
    Robots that parked on the raw error stood up to 17 cm out and the formation never converged;
    parking on the low-passed error against its own noise, it does, and stays still."""
    path = tmp_path / "ring15_h50.toml"
    path.write_text(HIGH_CAMERA_RING)
    r = simulate(load(path))
    assert r.converged_s is not None and r.formation_error_m < r.tolerance_m
    assert r.collisions == 0 and r.min_distance_m >= r.safety_radius_m
    assert r.settled_path_m < 0.05


def test_a_robot_its_neighbours_hold_near_its_goal_stands_still(tmp_path):
    """30 GRITSBots to a line 0.2 m apart (the barrier fitted to 98 % of that): one robot ends
    1-2 cm from its goal, held there by its parked neighbours. Its deadlock detour swung it up
    to 80 degrees off and back for ever (13 cm driven in the last 10 s); near its goal there is
    no detour, and it stands."""
    xs = ", ".join(f"[{-2.9 + 0.2 * i:.1f}, 0.0]" for i in range(30))
    path = tmp_path / "line30.toml"
    path.write_text(f"""
name = "line30"
duration_s = 60.0
seed = 0
[camera]
height_m = 5.0
[trajectory]
kind = "static"
[robots]
random = {{ count = 30, center = [0, 0], size_m = [6.0, 3.4], min_separation_m = 0.23 }}
preset = "gritsbot"
[target]
world_points = [{xs}]
camera = {{ x = 0.0, y = 0.0, yaw_deg = 0.0, height_m = 5.0 }}
[controller]
v_max_mps = 0.2
[avoidance]
safety_radius_m = 0.15
[vision]
dictionary = "none"
""")
    r = simulate(load(path))
    assert r.converged_s is not None and r.collisions == 0 and r.min_distance_m >= r.safety_radius_m
    assert r.settled_path_m < 0.05


def test_a_long_kernel_load_is_announced_on_a_terminal_and_a_quick_one_is_not(capsys):
    import time

    from skyherd.services.simulation import _compile_notice

    said = ""
    with _compile_notice(True, after_s=0.05):  # as a cold numba cache compiles for 10-20 s
        deadline = time.monotonic() + 10.0  # (a busy machine may be slow to run the notice)
        while "compiling the filter's kernels" not in said and time.monotonic() < deadline:
            time.sleep(0.05)
            said += capsys.readouterr().err
    assert "compiling the filter's kernels" in said
    with _compile_notice(True, after_s=0.5):
        pass
    with _compile_notice(False, after_s=0.0):
        time.sleep(0.1)
    time.sleep(0.6)
    assert capsys.readouterr().err == ""
