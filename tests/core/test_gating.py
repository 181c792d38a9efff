import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.services.core.formation import ControllerParams, FormationController
from skyherd.services.core.gating import DetectionGate, GateParams
from skyherd.sim.camera import CameraPose, project
from skyherd.sim.detection import ideal

HEIGHT = 20.0
DT = 1 / 30


def fleet(n: int, rng) -> np.ndarray:
    return np.column_stack([rng.uniform(-8, 8, (n, 2)), rng.uniform(-np.pi, np.pi, n)])


def cameras(k: int):
    """A camera circling and turning, one pose per frame."""
    for i in range(k):
        t = i * DT
        yield CameraPose(2 * np.cos(0.25 * t), 2 * np.sin(0.25 * t), 0.3 + 0.25 * t, HEIGHT)


def run(gate, pose, frames, corrupt=None):
    out = []
    for i, cam in enumerate(frames):
        z, h = ideal(pose, cam)
        if corrupt is not None:
            z, h = corrupt(i, z.copy(), h.copy())
        out.append((gate.filter(z, cam.height, DT, h), ideal(pose, cam)))
    return out


def test_clean_frames_pass_untouched_after_one_confirming_frame(rng):
    pose = fleet(20, rng)
    results = run(DetectionGate(20), pose, list(cameras(30)))
    first, _ = results[0]
    assert first.pending.all() and np.isnan(first.points).all()  # nothing trusted on one sighting
    for res, (truth, heading) in results[1:]:
        assert not res.rejected.any() and not res.coasted.any()
        assert_allclose(res.points, truth)
        assert_allclose(res.heading, heading)
        assert res.motion is not None
        assert res.untracked.shape == (0, 2)  # everyone tracked


@pytest.mark.parametrize("n", [1, 2, 4, 20])
def test_a_wild_detection_is_rejected_and_the_robot_coasted(n, rng):
    pose = fleet(n, rng)

    def corrupt(i, z, h):
        if i == 10:
            z[min(1, n - 1)] = (0.3, -0.2)  # somewhere else in the image
        return z, h

    results = run(DetectionGate(n), pose, list(cameras(15)), corrupt)
    res, (truth, _) = results[10]
    k = min(1, n - 1)
    assert res.rejected[k] and res.rejected.sum() == 1 and res.coasted[k]
    # coasted exactly (the robots are still): carried by the image motion, or where it was last
    # frame when fewer than three robots give no motion
    assert_allclose(res.points[k], truth[k] if n >= 3 else results[9][0].points[k], atol=1e-9)
    assert_allclose(np.delete(res.points, k, 0), np.delete(truth, k, 0))
    assert not results[11][0].rejected.any()


def test_the_desired_homography_ignores_an_outlier_only_with_the_gate(rng):
    n = 20
    pose = fleet(n, rng)
    target = project(fleet(n, rng)[:, :2], CameraPose(0, 0, 0, HEIGHT))
    frames = list(cameras(12))

    def corrupt(i, z, h):
        if i == 11:
            z[3] = z[3] + (0.25, 0.1)  # 5 m off on the ground
        return z, h

    gate = DetectionGate(n)
    gated = run(gate, pose, frames, corrupt)[-1][0]
    cam = frames[-1]
    clean_z, clean_h = ideal(pose, cam)
    bad_z = clean_z.copy()
    bad_z[3] += (0.25, 0.1)

    def hd(z, h):
        A, t = FormationController(target, HEIGHT, ControllerParams()).tick(z, HEIGHT, h).desired
        return np.array([A.real, A.imag, t.real, t.imag])

    clean = hd(clean_z, clean_h)
    assert np.abs(hd(gated.points, gated.heading) - clean).max() < 1e-9
    assert np.abs(hd(bad_z, clean_h) - clean).max() > 1e-3  # what the outlier does unchecked


@pytest.mark.parametrize("n, a, b", [(10, 2, 7), (2, 0, 1)])
def test_swapped_ids_are_both_rejected(n, a, b, rng):
    """Two points always fit a similarity exactly, so the frame-to-frame fit cannot judge two
    robots: each is checked against its own track. (The fast path took any two detections: a
    pair already in formation drove 0.8 m in its last 10 s under the suite's faults.)"""
    pose = fleet(n, rng)

    def corrupt(i, z, h):
        if i == 5:
            z[[a, b]] = z[[b, a]]
            h[[a, b]] = h[[b, a]]
        return z, h

    res = run(DetectionGate(n), pose, list(cameras(6)), corrupt)[5][0]
    assert res.rejected[[a, b]].all() and res.rejected.sum() == 2 and res.coasted[[a, b]].all()


def test_a_lost_robot_coasts_then_is_reported_missing_alone(rng):
    pose = fleet(6, rng)
    gate = DetectionGate(6, GateParams(coast_s=0.1))

    def corrupt(i, z, h):
        if i >= 5:
            z[4] = np.nan
            h[4] = np.nan
        return z, h

    results = run(gate, pose, list(cameras(12)), corrupt)
    coasting = [bool(r.coasted[4]) for r, _ in results[5:]]
    assert coasting[:3] == [True, True, True] and not any(coasting[4:])
    for r, (truth, _) in results[5:]:
        assert_allclose(np.delete(r.points, 4, 0), np.delete(truth, 4, 0))  # the others unaffected
    assert np.isnan(results[-1][0].points[4]).all()


def test_a_track_gone_wrong_restarts_from_two_agreeing_sightings(rng):
    pose = fleet(8, rng)
    moved = pose.copy()
    moved[0, :2] += (3.0, 0.0)  # robot 0 really is somewhere else from frame 6 on (picked up)

    gate = DetectionGate(8)
    frames = list(cameras(10))
    seen = []
    for i, cam in enumerate(frames):
        z, h = ideal(pose if i < 6 else moved, cam)
        seen.append(gate.filter(z, cam.height, DT, h))
    assert seen[6].rejected[0]
    assert not seen[7].rejected[0] and np.isfinite(seen[7].points[0]).all()


@pytest.mark.parametrize("n", [1, 2])
def test_one_misdetection_cannot_start_a_track_of_one_or_two_robots(n):
    """A new track needs two sightings that agree: for one or two robots the second sighting was
    taken wherever it was (a detection 3 m off started robot 0's track, held there two frames)."""
    truth = np.array([[0.1, 0.1], [-0.2, 0.3]])[:n]
    wrong = truth.copy()
    wrong[0] = (0.45, -0.4)
    gate = DetectionGate(n)
    seen = [gate.filter(z, 5.0, DT) for z in (truth, wrong, truth, truth)]
    assert seen[1].pending[0] and np.isnan(seen[1].points[0]).all()
    assert seen[2].pending[0]  # the misdetection was no candidate to agree with either
    assert_allclose(seen[3].points[0], truth[0])
    if n == 2:
        assert_allclose(seen[1].points[1], truth[1])  # the other robot, seen twice alike, is used


def test_two_robots_moving_as_they_can_pass():
    gate = DetectionGate(2)
    a = np.array([[0.0, 0.0], [0.1, 0.0]])
    gate.filter(a, HEIGHT, DT)
    gate.filter(a, HEIGHT, DT)
    res = gate.filter(a + 0.001, HEIGHT, DT)
    assert not res.rejected.any() and np.isfinite(res.points).all()


def test_disabled_gate_is_the_identity(rng):
    z = rng.normal(size=(5, 2))
    res = DetectionGate(5, GateParams(enabled=False)).filter(z, HEIGHT, DT)
    assert_allclose(res.points, z)


def test_where_robots_with_no_track_were_sighted_is_reported(rng):
    """A robot whose sightings alternate with misdetections never gets a track (no two agree),
    but it is somewhere: the gate reports its sightings of this frame and the last, carried by
    the image motion, so the safety filter keeps clear of them. Tracked robots are not in it."""
    pose = fleet(6, rng)
    frames = list(cameras(10))
    gate = DetectionGate(6)
    for i, cam in enumerate(frames):
        truth, h = ideal(pose, cam)
        z = truth.copy()
        if i % 2:
            z[0] = (0.3 + 0.01 * i, -0.2)  # a misdetection, never twice at one place
        res = gate.filter(z, cam.height, DT, h)
        if i == 0:
            assert_allclose(res.untracked, truth)  # all new, in id order
            assert res.untracked_ids.tolist() == list(range(6))
            continue
        assert np.isnan(res.points[0]).all()
        assert np.hypot(*(res.untracked - truth[0]).T).min() < 1e-6  # its true place, every frame
        assert len(res.untracked) == 2  # this frame's sighting and the last's
        assert res.untracked_ids.tolist() == [0, 0]
        assert np.hypot(*(res.untracked[:, None] - truth[None, 1:]).transpose(2, 0, 1)).min() > 1e-3
