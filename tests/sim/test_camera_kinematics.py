import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.sim.camera import CameraPose, Intrinsics, heading_to_image, project, unproject
from skyherd.sim.detection import DetectionNoise, detect
from skyherd.sim.kinematics import pairwise_min_distance, step_unicycle
from skyherd.sim.trajectory import Trajectory


def test_project_unproject_roundtrip_and_mirror(rng):
    cam = CameraPose(2.0, -1.0, 0.9, 15.0)
    pts = rng.uniform(-10, 10, (30, 2))
    img = project(pts, cam)
    assert_allclose(unproject(img, cam), pts, atol=1e-12)
    # Ground seen from above is mirrored in OpenCV image axes: orientation flips.
    tri = np.array([[0, 0], [1, 0], [0, 1.0]])
    def cross(a):
        (x1, y1), (x2, y2) = a[1] - a[0], a[2] - a[0]
        return x1 * y2 - x2 * y1
    assert np.sign(cross(tri)) == -np.sign(cross(project(tri, cam)))


def test_heading_to_image_points_along_the_robot(rng):
    cam = CameraPose(0.5, 0.5, -2.0, 12.0)
    pose = np.column_stack([rng.uniform(-3, 3, (10, 2)), rng.uniform(-np.pi, np.pi, 10)])
    ahead = pose[:, :2] + 0.1 * np.column_stack([-np.sin(pose[:, 2]), np.cos(pose[:, 2])])
    d = project(ahead, cam) - project(pose[:, :2], cam)
    assert_allclose(np.arctan2(d[:, 1], d[:, 0]), heading_to_image(pose[:, 2], cam), atol=1e-12)


def test_unicycle_step_is_exact_for_constant_inputs():
    pose = np.array([[1.0, 2.0, 0.3], [0.0, 0.0, -1.0]])
    v, w = np.array([0.8, 0.5]), np.array([0.7, 0.0])
    exact = step_unicycle(pose, v, w, 2.0)
    fine = pose.copy()
    for _ in range(20000):  # Euler with a tiny step converges to the same arc
        fine = fine + 1e-4 * np.column_stack([-v * np.sin(fine[:, 2]), v * np.cos(fine[:, 2]), w])
    assert_allclose(exact[:, :2], fine[:, :2], atol=1e-3)
    assert_allclose(exact[1], [-0.5 * 2 * np.sin(-1.0), 0.5 * 2 * np.cos(-1.0), -1.0], atol=1e-12)


def test_min_distance_small_and_large_n(rng):
    pts = rng.uniform(0, 100, (200, 2))
    brute = min(np.hypot(*(pts[i] - pts[j])) for i in range(200) for j in range(i))
    assert pairwise_min_distance(pts) == pytest.approx(brute)
    assert pairwise_min_distance(pts[:10]) == pytest.approx(
        min(np.hypot(*(pts[i] - pts[j])) for i in range(10) for j in range(i)))


@pytest.mark.parametrize("kind", ["static", "circle", "spiral", "waypoints"])
def test_trajectories_move_at_their_speed(kind):
    tr = Trajectory(kind=kind, center=(1.0, 2.0), radius_m=3.0, radius_end_m=6.0, duration_s=20.0, speed_mps=0.5,
                    waypoints=((0, 0), (5, 0), (5, 5)), yaw_rate_dps=10.0)
    t = np.linspace(0, 19.9, 400)
    xy = np.array([tr.pose(ti)[:2] for ti in t])
    speed = np.hypot(*np.diff(xy, axis=0).T) / np.diff(t)
    if kind == "static":
        assert_allclose(speed, 0)
    else:
        assert np.median(speed) == pytest.approx(0.5, rel=0.02)
    assert tr.pose(10.0)[2] == pytest.approx(np.radians(100.0))


def test_detection_faults(rng):
    intr = Intrinsics()
    cam = CameraPose(0, 0, 0, 20.0)
    pose = np.column_stack([rng.uniform(-5, 5, (200, 2)), np.zeros(200)])
    clean, _ = detect(pose, cam, intr, DetectionNoise(), rng)
    pts, hd = detect(pose, cam, intr, DetectionNoise(pixel_std=1.0, dropout=0.2, outlier=0.05), rng)
    missing = np.isnan(pts[:, 0])
    assert 0.1 < missing.mean() < 0.3 and np.isnan(hd[missing]).all()
    err_px = np.hypot(*(pts[~missing] - clean[~missing]).T) * intr.fx
    assert np.median(err_px) < 3 and (err_px > 50).sum() >= 2  # noise plus a few outliers
    far = pose.copy()
    far[0, :2] = [100, 0]  # outside the view: not detected
    pts, _ = detect(far, cam, intr, DetectionNoise(), rng)
    assert np.isnan(pts[0]).all() and not np.isnan(pts[1:]).any()


@pytest.mark.parametrize("shape", ["uniform", "grid", "column", "cluster and strays", "tall and thin",
                                   "column and a far stray"])
def test_closest_pair_of_many_is_the_brute_force_one(shape, rng):
    """Beyond 64 points the sweep answers: the same distance, to the bit, as every pair's, on
    shapes where a sweep along one axis has many points in one stripe."""
    from skyherd.sim.kinematics import closest_pair

    n = 400
    pts = {
        "uniform": lambda: rng.uniform(0, 100, (n, 2)),
        "grid": lambda: np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2) * 2.0,
        "column": lambda: np.column_stack([np.zeros(n), rng.uniform(0, 10, n)]),
        "cluster and strays": lambda: np.r_[rng.uniform(0, 1e-3, (n - 20, 2)), rng.uniform(0, 1e3, (20, 2))],
        "tall and thin": lambda: np.column_stack([rng.uniform(0, 1e-6, n), np.arange(n, dtype=float)]),
        "column and a far stray": lambda: np.r_[[[1e3, 0.0]], np.column_stack([np.zeros(n - 1), rng.uniform(0, 10, n - 1)])],
    }[shape]()
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    d2[np.tril_indices(n)] = np.inf
    d, i, j = closest_pair(pts)
    assert d == np.sqrt(d2.min())
    assert i < j and ((pts[i] - pts[j]) ** 2).sum() == d2.min()
