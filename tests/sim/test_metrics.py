import itertools

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial import ConvexHull

from skyherd.sim.metrics import (
    min_enclosing_circle,
    omega_sign_flips_per_min,
    settled_path_m,
    time_limit_assigned_s,
    time_limit_s,
    wheel_infeasible_fraction,
)


# --- independent brute force ------------------------------------------------------------------


def rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def triple_radius(a, b, c):
    """MEC radius of triangles given as (..., 2) vertex arrays (closed form, collinear-safe)."""
    (ax, ay), (bx, by), (cx, cy) = (np.moveaxis(v, -1, 0) for v in (a, b, c))
    la, lb, lc = (bx - cx) ** 2 + (by - cy) ** 2, (ax - cx) ** 2 + (ay - cy) ** 2, (ax - bx) ** 2 + (ay - by) ** 2
    longest = np.maximum(np.maximum(la, lb), lc)
    obtuse = 2.0 * longest >= la + lb + lc                     # includes right and degenerate
    cross = np.abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = np.sqrt(la * lb * lc) / (2.0 * cross)
    return np.where(obtuse, 0.5 * np.sqrt(longest), circum)


def brute_radius(p):
    """MEC radius of (..., n, 2) point sets: max over all triples (and pairs) of their MEC."""
    n = p.shape[-2]
    if n == 1:
        return np.zeros(p.shape[:-2])
    pairs = np.array(list(itertools.combinations(range(n), 2)))
    r = 0.5 * np.linalg.norm(p[..., pairs[:, 0], :] - p[..., pairs[:, 1], :], axis=-1).max(-1)
    if n >= 3:
        tri = np.array(list(itertools.combinations(range(n), 3)))
        r = np.maximum(r, triple_radius(*(p[..., tri[:, k], :] for k in range(3))).max(-1))
    return r


def brute_r_theta(s, q, thetas):
    """MEC radius of s - R(theta) q for each theta (chunked, vectorised over angles)."""
    out = []
    for chunk in np.array_split(thetas, max(1, len(thetas) // 10000)):
        c, si = np.cos(chunk)[:, None], np.sin(chunk)[:, None]
        rq = np.stack([c * q[:, 0] - si * q[:, 1], si * q[:, 0] + c * q[:, 1]], -1)
        out.append(brute_radius(s[None] - rq))
    return np.concatenate(out)


def brute_time(s, q, v_max, n=100_000):
    """(plain 100k-angle grid minimum, the same zoomed twice 2000x around its best minima)."""
    grid = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = brute_r_theta(s, q, grid)
    plain = r.min()
    minima = np.flatnonzero((r <= np.roll(r, 1)) & (r <= np.roll(r, -1)))
    best = plain
    for i in minima[np.argsort(r[minima])][:6]:
        centre, half = grid[i], grid[1]
        for _ in range(2):
            local = centre + np.linspace(-half, half, 2001)
            rl = brute_r_theta(s, q, local)
            centre, half = local[rl.argmin()], 2 * half / 2000
            best = min(best, rl.min())
    return plain / v_max, best / v_max


# --- minimum enclosing circle -----------------------------------------------------------------


def check_mec(p, seed=0):
    cx, cy, r = min_enclosing_circle(p, seed=seed)
    scale = np.abs(p).max() + 1.0
    assert np.hypot(p[:, 0] - cx, p[:, 1] - cy).max() <= r + 1e-9 * scale
    return r


def test_mec_matches_brute_force_random_duplicates_collinear(rng):
    cases = [rng.normal(size=(n, 2)) * rng.uniform(0.1, 100) for n in (1, 2, 3, 4, 7, 15, 25)]
    base = rng.uniform(-5, 5, (6, 2))
    cases.append(base[rng.integers(0, 6, 20)])                        # heavy duplicates
    cases.append(np.repeat(base[:1], 9, axis=0))                      # one point, nine times
    s = rng.uniform(-3, 3, 12)
    cases.append(np.column_stack([2 + s, -1 + 0.5 * s]))              # collinear
    cases.append(np.column_stack([s, 3 * s])[rng.integers(0, 12, 18)])  # collinear with repeats
    k = np.arange(8) * 2 * np.pi / 8
    cases.append(np.column_stack([np.cos(k), np.sin(k)]) * 4.0 + 7.0)   # cocircular
    cases.append(np.array([[0.0, 0], [1, 0], [2, 0], [1, 1e-13]]))      # nearly collinear
    cases.append(rng.integers(-2, 3, (30, 2)).astype(float))            # lattice: many ties
    for p in cases:
        want = brute_radius(p)
        for seed in (0, 1, 2):
            assert_allclose(check_mec(p, seed), want, rtol=1e-9, atol=1e-12)


def test_mec_known_values_and_large_input(rng):
    assert min_enclosing_circle(np.array([[3.0, 4.0]])) == (3.0, 4.0, 0.0)
    assert_allclose(min_enclosing_circle(np.array([[0, 0], [4, 0], [2, 1.0]])), (2, 0, 2))
    # Equilateral triangle of side sqrt(3): circumradius 1 around the centroid.
    tri = np.array([[0, 1.0], [-np.sqrt(3) / 2, -0.5], [np.sqrt(3) / 2, -0.5]]) + [5, -2]
    assert_allclose(min_enclosing_circle(tri), (5, -2, 1), atol=1e-12)
    # Above the scalar-loop size the vectorised scans run; the MEC is that of the hull vertices.
    p = rng.normal(size=(20_000, 2)) * [3.0, 1.0] + [100.0, -50.0]
    r = check_mec(p)
    assert_allclose(r, brute_radius(p[ConvexHull(p).vertices]), rtol=1e-9)
    with pytest.raises(ValueError):
        min_enclosing_circle(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError):
        min_enclosing_circle(np.zeros((0, 2)))
    with pytest.raises(ValueError):
        time_limit_s(p[:3], p[:3], 0.0)


# --- time_limit_s -----------------------------------------------------------------------------


def test_time_limit_zero_for_rigid_copies(rng):
    q = rng.uniform(-4, 4, (9, 2))
    for theta in (0.0, 1.234, -2.9, np.pi):
        s = q @ rot(theta).T + rng.uniform(-20, 20, 2)
        assert time_limit_s(s, q, 0.7) < 1e-9
    seg = np.array([[0.0, 0.0], [3.0, 0.0]])
    assert time_limit_s(seg @ rot(2.0).T + [1, 1], seg, 1.0) < 1e-9
    # One robot: the translation alone puts it on its target.
    assert time_limit_s(np.array([[5.0, 5.0]]), np.array([[-3.0, 0.0]]), 1.0) == 0.0


def test_time_limit_known_values():
    # Two robots 4 m apart, target segment 10 m: each must move 3 m, at 1.5 m/s -> 2 s.
    s = np.array([[0.0, 0.0], [4.0, 0.0]])
    q = np.array([[0.0, 0.0], [0.0, 10.0]])
    assert_allclose(time_limit_s(s, q, 1.5), 2.0, rtol=1e-12)
    # Square plus centre, centre robot displaced 3 m: the image of the centre is the mean of the
    # diagonal corners' images, so r >= 3/2; translating by 1.5 m attains it -> 1.5/1.5 = 1 s.
    sq = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1.0]])
    s = sq.copy()
    s[4] += [3.0, 0.0]
    assert_allclose(time_limit_s(s, sq, 1.5), 1.0, rtol=1e-9)
    # All robots on one spot, target an equilateral triangle of circumradius 1 (r(theta) is
    # constant): each must move 1 m.
    tri = np.array([[0, 1.0], [-np.sqrt(3) / 2, -0.5], [np.sqrt(3) / 2, -0.5]])
    assert_allclose(time_limit_s(np.zeros((3, 2)), tri, 2.0), 0.5, rtol=1e-9)
    # No reflection and no scale: a mirror image / a scaled copy of an asymmetric shape cost time.
    shape = np.array([[0, 0], [3, 0], [0, 1.0], [2, 2]])
    assert time_limit_s(shape * [-1, 1], shape, 1.0) > 0.1
    assert time_limit_s(2.0 * shape, shape, 1.0) > 0.1


def test_time_limit_is_not_the_least_squares_rotation():
    # Square plus centre, one corner displaced 1 m: minimax keeps theta = 0 (r = 0.5), the
    # least-squares (Kabsch) rotation tilts toward the outlier and is worse.
    q = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1.0]])
    s = q.copy()
    s[1] += [0.0, 1.0]
    sc, qc = s - s.mean(0), q - q.mean(0)
    kabsch = np.arctan2((qc[:, 0] * sc[:, 1] - qc[:, 1] * sc[:, 0]).sum(), (qc * sc).sum())
    r_ls = brute_r_theta(s, q, np.array([kabsch]))[0]
    got = time_limit_s(s, q, 1.0)
    _, brute = brute_time(s, q, 1.0)
    assert_allclose(got, 0.5, rtol=1e-9)
    assert_allclose(got, brute, rtol=1e-9)
    assert abs(kabsch) > 0.1 and r_ls > 1.01 * got


def test_time_limit_matches_brute_force_angle_grid():
    rng = np.random.default_rng(7)
    for n in (3, 5, 6, 6, 4, 5):    # the last has a kinked minimum: the plain grid is 3e-6 off
        s = rng.uniform(-5, 5, (n, 2))
        q = rng.uniform(-3, 3, (n, 2))
        got = time_limit_s(s, q, 0.8)
        plain, zoomed = brute_time(s, q, 0.8)
        assert got <= plain * (1 + 1e-9)             # never worse than 100k angles
        assert_allclose(got, zoomed, rtol=1e-9)      # and agrees with the refined brute force


def test_time_limit_ignores_nan_rows(rng):
    s = rng.uniform(-5, 5, (7, 2))
    q = rng.uniform(-3, 3, (7, 2))
    want = time_limit_s(s, q, 1.0)
    s_nan = np.insert(s, [2, 5], [[np.nan, 0.0], [1.0, 1.0]], axis=0)
    q_nan = np.insert(q, [2, 5], [[4.0, 4.0], [np.nan, np.nan]], axis=0)
    assert_allclose(time_limit_s(s_nan, q_nan, 1.0), want, rtol=1e-12)
    assert time_limit_s(np.full((3, 2), np.nan), q[:3], 1.0) == 0.0
    assert time_limit_assigned_s(np.full((3, 2), np.nan), q[:3], 1.0) == 0.0


# --- time_limit_assigned_s --------------------------------------------------------------------


def test_assigned_zero_for_permuted_copy_and_below_fixed(rng):
    q = rng.uniform(-4, 4, (12, 2))
    perm = rng.permutation(12)
    s = (q @ rot(1.1).T + [3.0, -2.0])[perm]
    assert time_limit_s(s, q, 1.0) > 0.5                 # in the given order it is far off
    assert time_limit_assigned_s(s, q, 1.0) < 1e-9
    # An unseen robot removes no target point: the rest still fit exactly; so do fewer robots.
    assert time_limit_assigned_s(s[:7], q, 1.0) < 1e-9
    s[4] = np.nan
    assert time_limit_assigned_s(s, q, 1.0) < 1e-9
    assert perm[4] != 4           # move the unseen robot's point, not row 4: still exact
    assert time_limit_assigned_s(s, q + [[0.0, 0.5]] * (np.arange(12) == perm[4])[:, None], 1.0) < 1e-9
    for n in (5, 10, 20):
        s, q = rng.uniform(-5, 5, (n, 2)), rng.uniform(-3, 3, (n, 2))
        assert time_limit_assigned_s(s, q, 1.3) <= time_limit_s(s, q, 1.3) * (1 + 1e-12)


def test_assigned_against_all_permutations():
    rng = np.random.default_rng(11)
    for _ in range(2):
        s, q = rng.uniform(-3, 3, (4, 2)), rng.uniform(-3, 3, (4, 2))
        exact = min(time_limit_s(s, q[list(p)], 1.0) for p in itertools.permutations(range(4)))
        got = time_limit_assigned_s(s, q, 1.0)
        assert got >= exact * (1 - 1e-9)        # achieved by a real placement: never below
        assert_allclose(got, exact, rtol=1e-6)  # and the local search finds it here


def test_assigned_bound_for_fifty_robots_is_positive_and_below_the_fixed_one():
    rng = np.random.default_rng(3)
    s, q = rng.uniform(-10, 10, (50, 2)), rng.uniform(-5, 5, (50, 2))
    got = time_limit_assigned_s(s, q, 1.0)
    assert 0.0 < got <= time_limit_s(s, q, 1.0)


# --- settling and actuation -------------------------------------------------------------------


def test_settled_path_counts_only_the_last_window():
    t = np.arange(0.0, 6.0)                                     # 0..5 s, window from 2 s on
    xy = np.zeros((6, 2, 2))
    xy[:, 0, 0] = [0, 10, 20, 23, 23, 27]                        # steps in window: 3, 0, 4
    xy[:, 1] = [[0, 0], [0, 0], [0, 0], [3, 4], [3, 4], [3, 4]]  # one 5 m step in window
    assert_allclose(settled_path_m(t, xy, window_s=3.0), [7.0, 5.0])
    assert_allclose(settled_path_m(t, xy, window_s=100.0), [27.0, 5.0])
    xy[4, 1] = np.nan                                           # steps touching NaN count 0
    assert_allclose(settled_path_m(t, xy, window_s=3.0), [7.0, 5.0])
    pose = np.concatenate([xy, np.ones((6, 2, 1))], axis=-1)    # (x, y, phi): phi ignored
    assert_allclose(settled_path_m(t, pose, window_s=1.0), [4.0, 0.0])


def test_omega_sign_flips():
    t = np.arange(0.0, 31.0)                                   # 30 s run
    w = np.zeros((31, 3))
    w[:, 0] = np.where(np.arange(31) % 2, 1.0, -1.0)            # flips every sample: 30
    w[:, 1] = 1e-4 * np.where(np.arange(31) % 2, 1.0, -1.0)    # below eps: no sign at all
    w[:20, 2] = 0.5
    w[25:, 2] = -0.5                                            # + ... 0 ... -: one flip
    w[27, 2] = np.nan                                          # NaN carries no sign
    got = omega_sign_flips_per_min(t, w, window_s=100.0)        # window clipped to 30 s
    assert_allclose(got, [60.0, 0.0, 2.0])
    got = omega_sign_flips_per_min(t, w, window_s=10.0)         # samples 20..30: flip before
    assert_allclose(got, [60.0, 0.0, 0.0])
    w[29, 2] = 0.7                                              # -, +, -: two flips in 10 s
    got = omega_sign_flips_per_min(t, w, window_s=10.0)
    assert_allclose(got, [60.0, 0.0, 12.0])
    got = omega_sign_flips_per_min(t, w, window_s=4.0)          # samples 26..30
    assert_allclose(got, [60.0, 0.0, 30.0])
    assert_allclose(omega_sign_flips_per_min(t[:1], w[:1]), [0.0, 0.0, 0.0])


def test_wheel_infeasible_fraction():
    v = np.array([[0.0, 1.0, 0.5, 0.0], [0.9, -0.2, 0.0, 0.0]])
    w = np.array([[0.0, 0.0, 2.0, -5.0], [0.4, 3.5, 0.0, 0.0]])
    # Wheel base 0.5 -> needs |v| + 0.25 |omega|; the five moving samples need 1.0, 1.0, 1.25
    # (row 0) and 1.0, 1.075 (row 1): the two above 1.0 m/s are infeasible (1.0 is on the limit).
    assert_allclose(wheel_infeasible_fraction(v, w, 0.5, 1.0), 2 / 5)
    assert wheel_infeasible_fraction(v, w, 0.5, 2.0) == 0.0
    assert wheel_infeasible_fraction(np.zeros((3, 2)), np.full((3, 2), 1e-12), 0.5, 1.0) == 0.0


@pytest.mark.parametrize("n", [10, 150])
def test_contacts_match_all_pairs_over_a_run(n):
    """The per-step contact counter (all pairs up to 64 robots, a k-d tree or a cell grid
    beyond) against the plain all-pairs count of overlap onsets and the closest pair; halfway
    the crowd spreads out at once, past the grid's bound from the last closest pair."""
    from skyherd.sim.metrics import Contacts

    rng = np.random.default_rng(n)
    xy = rng.uniform(0, np.sqrt(n) * 1.2, (n, 2))
    contacts, onsets, prev = Contacts(n, 0.3), 0, np.zeros((n, n), dtype=bool)
    for step in range(40):
        xy = xy + rng.normal(0, 0.15, xy.shape)
        if step in (20, 30):
            xy *= 3.0 if step == 20 else 1 / 3.0
        d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        d[np.diag_indices(n)] = np.inf
        touching = np.triu(d < 0.6, k=1)
        onsets += int((touching & ~prev).sum())
        prev = touching
        assert contacts.update(xy) == pytest.approx(d.min())
    assert contacts.onsets == onsets and onsets > 0
