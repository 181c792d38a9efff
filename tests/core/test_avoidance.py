import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.services.core import avoidance
from skyherd.services.core.avoidance import AvoidanceParams, ImageAvoidance, gyroscopic_steering, neighbour_pairs
from skyherd.sim.camera import CameraPose

from skyherd.sim.detection import ideal as see


def reference_eq15(world_pose: np.ndarray, p: AvoidanceParams) -> np.ndarray:
    """Eq. (15) in metres in the world frame, written from the paper, plus the keep-right
    bias: an independent check of the image-frame implementation (mirror, units, signs)."""
    n = len(world_pose)
    out = np.zeros(n)
    for i in range(n):
        fwd = np.array([-np.sin(world_pose[i, 2]), np.cos(world_pose[i, 2])])
        left = np.array([-fwd[1], fwd[0]])
        for j in range(n):
            if i == j:
                continue
            d = world_pose[i, :2] - world_pose[j, :2]
            r = np.hypot(*d)
            if r >= p.influence_m:
                continue
            grad = -p.eta * (1 / r - 1 / p.influence_m) * d / r**3  # grad_i f_ij
            ahead = max(fwd @ (-d), 0.0)
            out[i] += -p.k_ca * (left @ grad) - p.k_ca * p.eta * (1 / r - 1 / p.influence_m) / r**3 * p.keep_right * ahead
    return out


@pytest.mark.parametrize("n", [6, 80])  # all-pairs path and k-d tree path
def test_steering_equals_the_metric_world_frame_formula(n, rng):
    pose = np.column_stack([rng.uniform(-4, 4, (n, 2)) * np.sqrt(n / 6), rng.uniform(-np.pi, np.pi, n)])
    params = AvoidanceParams(influence_m=2.0, eta=1.0, k_ca=2.0)
    cam = CameraPose(0.7, -1.3, 2.1, 25.0)
    z, h = see(pose, cam)
    omega, _ = gyroscopic_steering(z.view(complex).ravel(), h, params.in_image_units(cam.height))
    assert_allclose(omega, reference_eq15(pose, params), rtol=1e-9, atol=1e-12)


def test_height_independent_and_turns_away():
    pose = np.array([[0.0, 0.0, 0.0], [0.8, 0.3, 0.0]])  # robot 1 ahead-right of robot 0, both north
    params = AvoidanceParams()
    res = []
    for height in (10.0, 40.0):
        z, h = see(pose, CameraPose(2.0, 1.0, -0.4, height))
        res.append(gyroscopic_steering(z.view(complex).ravel(), h, params.in_image_units(height))[0])
    assert_allclose(res[0], res[1], rtol=1e-9)
    assert res[0][0] > 0  # robot 0 turns left, away from its neighbour on the right
    assert res[0][1] < 0  # robot 1 turns right, away from robot 0 on its left


def test_head_on_pair_is_broken_by_keep_right():
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 1.2, np.pi]])  # facing each other, inside brake_m
    z, h = see(pose, CameraPose(0, 0, 0, 20.0))
    omega, scale = gyroscopic_steering(z.view(complex).ravel(), h, AvoidanceParams().in_image_units(20.0))
    assert omega[0] < 0 and omega[1] < 0  # both turn right: they pass left side to left side
    assert 0 < scale[0] < 1 and 0 < scale[1] < 1  # and both slow down


def test_brake_only_for_neighbours_ahead():
    params = AvoidanceParams(safety_m=0.8, stop_margin_m=0.1)
    # Robot 1 right behind robot 0, closer than the stop distance; both face north.
    pose = np.array([[0.0, 0.0, 0.0], [0.0, -0.85, 0.0]])
    z, h = see(pose, CameraPose(0, 0, 0, 20.0))
    _, scale = gyroscopic_steering(z.view(complex).ravel(), h, params.in_image_units(20.0))
    assert scale[0] == 1.0  # the neighbour is behind robot 0
    assert scale[1] == 0.0  # robot 0 is right in front of robot 1: it stands


def test_unknown_heading_gets_no_steering():
    pose = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    z, h = see(pose, CameraPose(0, 0, 0, 20.0))
    h[0] = np.nan
    omega, scale = gyroscopic_steering(z.view(complex).ravel(), h, AvoidanceParams().in_image_units(20.0))
    assert omega[0] == 0.0 and omega[1] != 0.0
    assert np.isfinite(scale).all()


def test_coincident_robots_give_finite_output():
    z = np.zeros(3, dtype=complex)
    omega, scale = gyroscopic_steering(z, np.zeros(3), ImageAvoidance(0.1, 1.0, 1.0, 0.01, 0.05))
    assert np.isfinite(omega).all() and np.isfinite(scale).all()


def test_neighbour_search_tree_and_brute_force_agree(rng, monkeypatch):
    z = (rng.uniform(0, 1, 300) + 1j * rng.uniform(0, 1, 300))
    i_tree, d_tree, _ = neighbour_pairs(z, 0.05)
    monkeypatch.setattr(avoidance, "BRUTE_FORCE_MAX", 10_000)
    i_all, d_all, _ = neighbour_pairs(z, 0.05)
    key = lambda i, d: sorted(zip(i.tolist(), np.round(d, 12).tolist()), key=lambda x: (x[0], x[1].real, x[1].imag))
    assert key(i_tree, d_tree) == key(i_all, d_all)
    # Only the pairs within r0 come back: far fewer than all N(N-1) ordered pairs.
    assert 0 < len(i_tree) < 300 * 299 / 10
