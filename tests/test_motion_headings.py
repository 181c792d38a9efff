"""Headings from image motion (``[controller] heading = "motion"``: markers without an
orientation), headless: what a fourth round of cases the suite never saw broke."""

import pytest

from skyherd.services.simulation import simulate
from skyherd.sim.scenario import parse

COLUMN = [[0.0, -4.0 + k, 0.0] for k in range(9)]  # nine robots in a column, all facing +y...
WEDGE = [[-abs(k - 4) * 1.25, (k - 4) * 1.25] for k in range(9)]  # ...to a wedge opening to -x


def _scenario(name: str, scale: float, extra: str = "", trajectory: str = 'kind = "static"',
              robots: str | None = None, target=None) -> str:
    """A paper-scale case (safety 0.75 m, 1 m/s, camera 25 m) shrunk by ``scale``."""
    poses = robots or f"poses = {[[x * scale, y * scale, h] for x, y, h in COLUMN]}"
    pts = target or [[x * scale, y * scale] for x, y in WEDGE]
    h = 25.0 * scale
    return f"""
name = "{name}"
duration_s = 30.0
[camera]
height_m = {h}
[trajectory]
{trajectory}
[robots]
{poses}
footprint_radius_m = {0.275 * scale}
[target]
world_points = {pts}
camera = {{ x = 0.0, y = 0.0, height_m = {h} }}
[controller]
v_max_mps = {1.0 * scale}
omega_max_rps = 3.0
heading = "motion"
[avoidance]
safety_radius_m = {0.75 * scale}
{extra}
"""


def _run(text: str):
    sc = parse(text.encode(), "test.toml")
    r = simulate(sc)
    return r, r.min_distance_m / sc.avoidance.safety_radius_m


def test_a_turning_camera_is_taken_out_of_headings_from_motion():
    # The image turns at 0.5 rad/s and the drone does not say so: its turn read as the robots'
    # own motion gave headings that drove two of them into each other (0.49 safety radii, one
    # collision, never formed). The robots' sightings less their commanded motion show the turn.
    r, closest = _run(_scenario("turning", 1.0, trajectory='kind = "circle"\nradius_m = 0.5\nspeed_mps = 0.25\n'
                                                         'yaw_follows_path = true'))
    assert r.collisions == 0 and closest >= 1.0, closest
    assert r.converged_s is not None and r.settled_path_m < 0.05


def test_robots_closer_than_the_old_fixed_probe_clearance_still_probe():
    # At lab scale (0.15 m safety radius) robots 0.225 m apart: a probe needed 0.1 m clear beyond
    # the safety distance (twice the fixed 5 cm step), nobody probed and nothing ever moved.
    r, closest = _run(_scenario("lab", 0.2))
    assert r.converged_s is not None and closest >= 1.0, (r.converged_s, closest)


def test_headings_from_motion_under_pixel_noise_keep_the_safety_radius():
    # 1 px is 2.8 cm at 25 m: a heading from a 5 cm step was off by up to 90 degrees and the
    # filter steered by it (0.977 safety radii, never formed, 5.9 m driven in the last 10 s).
    grid = [[x, y] for y in (-2.25, -0.75, 0.75, 2.25) for x in (-2.25, -0.75, 0.75, 2.25)]
    r, closest = _run(_scenario(
        "noisy", 1.0, extra="[noise]\npixel_std = 1.0",
        robots="random = { count = 16, center = [0.0, 0.0], size_m = [15.0, 1.5], min_separation_m = 1.125 }",
        target=grid).replace("duration_s = 30.0", "duration_s = 40.0"))
    assert closest >= 1.0 and r.collisions == 0, closest
    assert r.converged_s is not None and r.settled_path_m < 0.05, (r.converged_s, r.settled_path_m)


def test_a_team_too_small_to_fit_the_image_motion_still_finds_its_headings():
    # fig5: four robots, a circling and turning camera that does not report its motion. The image's
    # own motion cannot be fitted on four, and a step that had to match its commanded length was
    # never taken (the camera moved the sightings): every robot probed at 0.1 m/s for good.
    import msgspec
    import numpy as np

    from skyherd.sim.scenario import load, revalidate

    sc = load("fig5")
    sc = revalidate(msgspec.structs.replace(sc, duration_s=15.0, controller=msgspec.structs.replace(
        sc.controller, heading="motion")), "fig5 with headings from motion")
    r = simulate(sc)
    fastest = np.abs(np.array(r.trace.v)).max(axis=0)
    assert (fastest > 2.0 * 0.1 * sc.controller.v_max_mps).all(), fastest  # each drove on a heading
    assert r.collisions == 0


def test_a_spiralling_camera_leaves_headings_from_motion_exact_without_noise():
    # 30 robots from random starts to a ring under the suite's spiralling, yawing camera, which
    # does not report its motion; no noise. The image's motion was fitted along the estimated
    # headings, and the wrong ones biased it, which carried the anchors off, which made more of
    # them wrong -- and a fixed low-pass lagged the turning motion: a fifth of the headings
    # reversed, 95 % of moving robots' within 150 degrees. Fitted on step lengths alone and
    # low-passed as the noise needs, they are exact.
    from skyherd.sim import suite

    sc = suite.build(suite.Case("crowd30_circle", "lab", "spiral", False, 0), heading="motion", duration_s=20.0)
    r = simulate(sc, record_pairwise=False)
    assert r.heading_error_deg is not None and r.heading_error_deg <= 2.0, r.heading_error_deg
    assert r.collisions == 0 and r.min_distance_m >= sc.avoidance.safety_radius_m


def test_heading_errors_are_reported_only_for_headings_from_motion():
    from skyherd.sim import suite

    sc = suite.build(suite.Case("fig5", "lab", "static", False, 0), duration_s=2.0)
    assert simulate(sc, record_pairwise=False).heading_error_deg is None
    assert simulate(sc, record_pairwise=False).summary()["heading_error_deg"] is None


def test_the_heading_error_percentile_counts_whole_degrees_over_moving_robots():
    import numpy as np

    from skyherd.services.simulation import HeadingErrors

    h = HeadingErrors()
    assert h.percentile(95.0) is None
    truth = np.zeros(10)
    est = np.radians([0, 0, 0, 0, 0, 0, 0, 0, 10, 170.0])
    h.add(est, truth, np.ones(10, dtype=bool))
    assert h.percentile(80.0) == 0.0 and h.percentile(90.0) == 10.0 and h.percentile(100.0) == 170.0
    h.add(np.radians(np.full(10, 179.6)) - 2 * np.pi, truth, np.arange(10) < 5)  # wraps; 5 moving
    h.add(np.full(10, np.nan), truth, np.ones(10, dtype=bool))  # unknown headings: not counted
    assert h.counts.sum() == 15 and h.counts[180] == 5


def test_with_the_drones_motion_given_robots_probe_in_waves_until_the_noise_is_known():
    # Nine robots in a column 1.125 m apart, the drone's motion given (`camera_motion = "known"`),
    # the suite's faults. Without waves all nine probed at once, no robot stood for the
    # sighting noise to be fitted on, and every heading came from a 5 cm step under 2.8 cm of
    # noise: two robots met at 0.87 safety radii within the first second and a half.
    rows = [[0.0, -4.5 + 1.125 * k, 0.0] for k in range(9)]
    text = _scenario("waves", 1.0, extra="[noise]\npixel_std = 1.0\ndropout = 0.1\noutlier = 0.05\nswap = 0.01\n"
                                        "frame_drop = 0.1", robots=f"poses = {rows}\nwheel_base_m = 0.55\n"
                                                                    "wheel_max_mps = 1.0")
    text = text.replace('heading = "motion"', 'heading = "motion"\ncamera_motion = "known"')
    text = text.replace("duration_s = 30.0", "duration_s = 4.0\nseed = 1")
    r, closest = _run(text)
    assert closest >= 1.0 and r.collisions == 0, closest
