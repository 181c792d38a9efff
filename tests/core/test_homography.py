import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.services.core.homography import (
    desired_homography, fit_similarity, goal_points, pairwise_homographies, rigid_alignment_rms, rigidity,
    similarity_scale)


def similarity(s: float, phi: float, t: tuple[float, float]) -> np.ndarray:
    """H of eq. (6) built independently of the code under test."""
    c, sn = np.cos(phi), np.sin(phi)
    return np.array([[s * c, s * sn, t[0]], [-s * sn, s * c, t[1]], [0, 0, 1.0]])


def apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    ph = np.column_stack([p, np.ones(len(p))]) @ H.T
    return ph[:, :2] / ph[:, 2:]


@pytest.mark.parametrize("n", [2, 4, 20, 100])
def test_fit_matches_opencv_on_noise_free_data(n, rng):
    p = rng.uniform(-0.5, 0.5, (n, 2))
    H_true = similarity(1.3, 0.7, (0.1, -0.2))
    q = apply(H_true, p)
    H = fit_similarity(p, q)
    M, _ = cv2.estimateAffinePartial2D(p, q, method=cv2.LMEDS)
    assert_allclose(H[:2], M, atol=1e-6)
    assert_allclose(H, H_true, atol=1e-9)


def test_fit_is_least_squares_of_eq4(rng):
    """Noisy data: the fit equals the least-squares solution of eq. (4)'s stacked rows with
    h33 = 1, solved by numpy's generic lstsq."""
    p = rng.uniform(-0.5, 0.5, (30, 2))
    q = apply(similarity(0.8, -2.0, (0.3, 0.05)), p) + rng.normal(0, 0.01, (30, 2))
    rows = []
    rhs = []
    for (px, py), (qx, qy) in zip(p, q):
        rows += [[px, py, 1, 0], [py, -px, 0, 1]]
        rhs += [qx, qy]
    h11, h12, h13, h23 = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    H = fit_similarity(p, q)
    assert_allclose(H, [[h11, h12, h13], [-h12, h11, h23], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("p", [np.zeros((0, 2)), np.array([[0.1, 0.2]]), np.array([[0.1, 0.2]] * 5)])
def test_fit_undefined_for_too_few_or_coincident_points(p):
    assert fit_similarity(p, p) is None


def test_desired_homography_removes_scale_and_places_target_rigidly(rng):
    target = rng.uniform(-0.3, 0.3, (6, 2))
    current = rng.uniform(-0.4, 0.4, (6, 2)) + 0.2
    H = fit_similarity(current, target)
    s = similarity_scale(H)
    Hd, s2 = desired_homography(H, center=current.mean(axis=0))
    assert s == pytest.approx(s2)
    R = Hd[:2, :2]
    assert_allclose(R @ R.T, np.eye(2), atol=1e-12)  # orthogonal block, eq. (7)
    goals = goal_points(Hd, target)
    assert_allclose(apply(Hd, goals), target, atol=1e-12)  # p' = H^d p^d
    # Goals are the target, rigidly moved onto the robots: same shape, same centroid.
    assert rigid_alignment_rms(goals, target) == pytest.approx(0.0, abs=1e-12)
    assert_allclose(goals.mean(axis=0), current.mean(axis=0), atol=1e-12)
    # No rigid placement of the target is closer to the robots in the least-squares sense.
    best = np.sum((goals - current) ** 2)
    for ang in np.linspace(-0.2, 0.2, 9):
        for shift in ([0.01, 0], [0, -0.01]):
            c, sn = np.cos(ang), np.sin(ang)
            other = (goals - goals.mean(0)) @ np.array([[c, -sn], [sn, c]]).T + goals.mean(0) + shift
            assert np.sum((other - current) ** 2) >= best - 1e-12


def test_printed_eq7_scales_about_the_image_origin(rng):
    """Eq. (7) literally puts the goals' centroid at s * mean(p): why the controller centres it."""
    target = rng.uniform(-0.3, 0.3, (5, 2))
    current = 1.5 * rng.uniform(-0.3, 0.3, (5, 2)) + [0.3, 0.1]
    H = fit_similarity(current, target)
    Hd, s = desired_homography(H)
    goals = goal_points(Hd, target)
    assert_allclose(goals.mean(axis=0), s * current.mean(axis=0), atol=1e-12)
    assert abs(s - 1) > 0.05


def test_pairwise_homographies_equal_exactly_when_rigid(rng):
    target = rng.uniform(-0.3, 0.3, (7, 2))
    H_rigid = similarity(1.0, 0.4, (0.2, -0.1))
    current = apply(np.linalg.inv(H_rigid), target)  # p' = H p
    entries, pairs = pairwise_homographies(current, target)
    assert entries.shape == (21, 4) and pairs.shape == (21, 2)
    assert_allclose(entries, np.tile([H_rigid[0, 0], H_rigid[0, 1], H_rigid[0, 2], H_rigid[1, 2]], (21, 1)),
                    atol=1e-10)
    assert rigidity(current, target) == pytest.approx(0.0, abs=1e-12)
    moved = current.copy()
    moved[0] += 0.05
    entries, _ = pairwise_homographies(moved, target)
    assert np.ptp(entries[:, 0]) > 1e-3
    assert rigidity(moved, target, scale=20.0) > 0.1


def test_rigid_alignment_ignores_rotation_and_translation_not_scale(rng):
    a = rng.uniform(-5, 5, (10, 2))
    c, s = np.cos(1.1), np.sin(1.1)
    b = a @ np.array([[c, -s], [s, c]]).T + [3, -4]
    assert rigid_alignment_rms(a, b) == pytest.approx(0.0, abs=1e-9)
    assert rigid_alignment_rms(a, 1.1 * b) > 0.1
    # A mirrored copy is not a rigid motion.
    assert rigid_alignment_rms(a, a * [1, -1]) > 0.1


def test_known_steps_fit_recovers_the_motion_whatever_the_directions(rng):
    # 40 robots, a quarter standing, the rest stepping 0.5-2 % of the view in random directions:
    # the image's similarity comes back exactly from the step lengths alone, where a fit along
    # headings that are wrong for a third of them is off.
    from skyherd.services.core.homography import fit_similarity_c, fit_similarity_known_steps

    z = rng.uniform(-0.4, 0.4, 40) + 1j * rng.uniform(-0.25, 0.25, 40)
    step = rng.uniform(0.005, 0.02, 40)
    step[:10] = 0.0
    theta = rng.uniform(-np.pi, np.pi, 40)
    A, t = 0.999 * np.exp(0.004j), 0.003 - 0.002j  # the camera turned, moved and climbed a little
    w = A * z + t + step * np.exp(1j * theta)
    A_fit, t_fit, e = fit_similarity_known_steps(z, w, step, 1.0, 0.0)  # started from "no motion"
    assert abs(A_fit - A) < 1e-9 and abs(t_fit - t) < 1e-9
    assert e.shape == (2 * 10 + 30,) and np.abs(e).max() < 1e-9
    known = np.where(np.arange(40) < 25, np.exp(1j * theta), np.nan)  # some directions known
    A_k, t_k, e_k = fit_similarity_known_steps(z, w, step, 1.0, 0.0, known)
    assert abs(A_k - A) < 1e-9 and abs(t_k - t) < 1e-9 and e_k.shape == (2 * 25 + 15,)
    wrong = theta.copy()
    wrong[10:20] += np.pi / 2  # what a fit along estimated headings assumes
    A_h, t_h, _ = fit_similarity_c(z + step * np.exp(1j * wrong), w)
    assert abs(t_h - t) > 1e-3
    # residuals of a given motion, not fitted (0 iterations)
    _, _, e0 = fit_similarity_known_steps(z, w, step, 1.0, 0.0, iterations=0)
    assert np.abs(e0).max() > 1e-3
