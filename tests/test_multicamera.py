"""Several flying cameras, one formation, closed loop headless (services/simulation.py)."""

import msgspec
import numpy as np
import pytest

from skyherd.services.simulation import simulate
from skyherd.sim.scenario import from_dict, load, revalidate


def shortened(name: str, duration_s: float, **noise):
    sc = load(name)
    sc = msgspec.structs.replace(sc, duration_s=duration_s, noise=msgspec.structs.replace(sc.noise, **noise))
    return revalidate(sc, name)


@pytest.mark.parametrize("name, duration_s", [("relay", 32.0), ("wide40", 16.0)])
def test_builtin_multicamera_scenarios_converge_without_collision(name, duration_s):
    r = simulate(shortened(name, duration_s))
    assert r.cameras == len(load(name).cameras) >= 2
    assert r.converged_s is not None and r.formation_error_m < r.tolerance_m, r.summary()
    assert r.collisions == 0 and r.min_distance_m >= r.safety_radius_m
    assert r.robots_ever_unseen == 0 and r.at_goal == r.robots
    assert r.limit_ratio is not None and r.limit_ratio < 1.5
    if name == "relay":
        assert r.handovers >= 8  # the outer robots leave the middle view for a neighbour's


def test_relay_converges_under_the_faults():
    r = simulate(shortened("relay", 40.0, pixel_std=1.0, dropout=0.1, outlier=0.05, swap=0.01, frame_drop=0.1), seed=2)
    assert r.converged_s is not None and r.collisions == 0 and r.min_distance_m >= r.safety_radius_m, r.summary()
    assert r.handovers < 30  # lost frames and detections are not handovers


def two_views(gap_m: float, keep: bool = False, line_m: float = 4.0) -> dict:
    """Six robots in a row under two static cameras ``gap_m`` apart (centre to centre) into a
    row ``line_m`` apart (their start is 3 m apart)."""
    xs = np.arange(6) * 3.0 - 7.5
    traj = {"kind": "static", "keep_in_view": keep, "max_height_m": 40.0}
    return {
        "name": "two", "duration_s": 25.0,
        "cameras": [{"name": "a", "height_m": 8.0, "trajectory": {**traj, "center": [-gap_m / 2, 0.0]}},
                    {"name": "b", "height_m": 8.0, "trajectory": {**traj, "center": [gap_m / 2, 0.0]}}],
        # the east half starts 1.5 m north of the west half: a formation must undo that
        "robots": {"poses": [[float(x), 1.5 * float(x > 0), 90.0] for x in xs], "footprint_radius_m": 0.2},
        "target": {"world_points": [[float(x) * line_m / 3.0, 1.5 * (i % 2)] for i, x in enumerate(xs)],
                   "camera": {"height_m": 60.0}},
    }


def test_one_formation_when_the_views_share_two_robots_and_parts_when_they_share_none():
    # At 8 m a camera sees 11.4 x 6.4 m. 6 m apart, the views overlap over 5.4 m: robots at
    # -1.5 and 1.5 are in both. 12 m apart they do not overlap at all.
    tied = simulate(from_dict(two_views(6.0, line_m=3.0), "tied"))
    assert tied.converged_s is not None and tied.formation_error_m < tied.tolerance_m, tied.summary()
    apart = simulate(from_dict(two_views(12.0, line_m=3.0), "apart"))
    # Each half reaches its own placement of its half of the shape, but not the one formation:
    # nothing ties the halves' placements together.
    assert apart.converged_s is None and apart.formation_error_m > 2 * apart.tolerance_m
    from skyherd.services.core.homography import rigid_alignment_rms
    pose = apart.trace.pose[-1][:, :2]
    shape = apart.world.target_shape_m
    for half in (slice(0, 3), slice(3, 6)):
        assert rigid_alignment_rms(pose[half], shape[half]) < apart.tolerance_m
    assert apart.collisions == 0


def test_robots_leaving_every_view_are_held_never_driven_blind():
    # The target row is 4/3 as long as the start: the outer robots are sent out of both views.
    r = simulate(from_dict(two_views(6.0, line_m=4.0), "out"))
    seen = np.asarray(r.trace.seen_by).any(axis=2)  # (T, N) inside some camera's image
    v, w = np.asarray(r.trace.v), np.asarray(r.trace.omega)
    assert r.robots_ever_unseen >= 2 and r.held_unseen_s > 0
    assert not (v[~seen] != 0).any() and not (w[~seen] != 0).any()  # held at zero while unseen
    # ... and they stop on the edge: no runaway beyond what one frame's motion takes.
    pose = np.asarray(r.trace.pose)[:-1]
    reach = 11.4 / 2 + 3.0  # the outer views' far edge
    assert np.abs(pose[:, :, 0]).max() < reach + 0.1
    assert r.collisions == 0


def test_keep_in_view_follows_the_robots_and_climbs():
    r = simulate(from_dict(two_views(6.0, keep=True, line_m=4.0), "keep"))
    assert r.robots_ever_unseen == 0, r.summary()
    assert r.converged_s is not None and r.collisions == 0
    cams = np.asarray(r.trace.cameras)  # (T, C, 4) x, y, yaw, height
    assert (cams[-1, 0, 0] < -3.0 - 0.5) and (cams[-1, 1, 0] > 3.0 + 0.5) or cams[-1, :, 3].max() > 8.5
    assert cams[:, :, 3].max() <= 40.0


def test_a_robot_out_of_every_view_is_reacquired_without_a_jump():
    # Camera b flies away and back: the two robots only it sees go unseen for seconds, then
    # come back into its view and are driven on from their new detections.
    d = two_views(6.0, line_m=3.0)
    d["cameras"][1]["trajectory"] = {"kind": "waypoints", "waypoints": [[3.0, 0.0], [21.0, 0.0], [3.0, 0.0]],
                                     "speed_mps": 6.0, "loop": False}
    r = simulate(from_dict(d, "away"))
    seen = np.asarray(r.trace.seen_by).any(axis=2)
    v = np.asarray(r.trace.v)
    gone = ~seen[:, 4] & ~seen[:, 5]
    dt = r.trace.t[1] - r.trace.t[0]
    assert gone.sum() * dt > 2.0  # seconds out of every view
    # Held once the gate's coast for a missed detection (0.2 s) has run out: with two robots
    # left in b's view it cannot fit b's image motion, so it cannot tell "left" from "missed".
    for i in (4, 5):
        last_seen = np.maximum.accumulate(np.where(seen[:, i], np.arange(len(seen)), -1))
        driven_blind = ~seen[:, i] & (v[:, i] != 0)
        assert ((np.arange(len(seen)) - last_seen)[driven_blind] * dt <= 0.2 + 1.5 * dt).all()
    pose = np.asarray(r.trace.pose)[:-1]
    # While out of view they do not move; once back they are driven again and the formation forms.
    k0, k1 = np.flatnonzero(gone)[[0, -1]]
    assert np.abs(pose[k1, 4:6, :2] - pose[k0, 4:6, :2]).max() < 0.05
    assert r.converged_s is not None and r.converged_s > r.trace.t[k1] and r.collisions == 0
    # No jump: the first commands after the return are the law's, bounded by the limits.
    after = v[k1 + 1:k1 + 30, 4:6]
    assert np.abs(after).max() <= r.world.scenario.controller.v_max_mps + 1e-9
