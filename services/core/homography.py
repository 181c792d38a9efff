"""The 4-DOF homography of a planar camera motion, and what the controller derives from it.

All points are calibrated image coordinates (see :mod:`.frames`): arrays of shape (N, 2) in the
matrix API, or complex (N,) ``z = x + i y`` in the ``*_c`` functions the controller's hot path
uses (half the array operations). A homography here is the 3x3 matrix of eqs. (3)/(6)::

    H = [[ h11,  h12, h13],
         [-h12,  h11, h23],
         [   0,    0,   1]]      p' = H p   (current image p -> target image p')

that is, a planar similarity. In complex form it is ``w = A z + t`` with ``A = h11 - i h12``
(``|A| = s``, eq. 6) and ``t = h13 + i h23``.
"""

from __future__ import annotations

import cmath
import math

import numpy as np

# Below this spread (sum of squared distances to the centroid, image units^2) the points are
# treated as coincident: the rotation and scale of the fit are then numerically meaningless.
MIN_SPREAD: float = 1e-12


def as_complex(p: np.ndarray) -> np.ndarray:
    """(N, 2) real -> (N,) complex ``x + i y`` (a view when ``p`` is C-contiguous float64)."""
    p = np.ascontiguousarray(p, dtype=np.float64)
    return p.view(np.complex128).reshape(p.shape[0])


def as_real(z: np.ndarray) -> np.ndarray:
    """(N,) complex -> (N, 2) real ``(x, y)``."""
    return np.ascontiguousarray(z, dtype=np.complex128).view(np.float64).reshape(-1, 2)


def similarity_matrix(A: complex, t: complex) -> np.ndarray:
    """The 3x3 homography of ``w = A z + t``."""
    h11, h12 = A.real, -A.imag
    return np.array([[h11, h12, t.real],
                     [-h12, h11, t.imag],
                     [0.0, 0.0, 1.0]])


def fit_similarity_c(z: np.ndarray, w: np.ndarray, z_mean: complex | None = None,
                     w_mean: complex | None = None) -> tuple[complex, complex, float]:
    """Least-squares 4-DOF homography (eqs. 3-4), complex form: ``w ~ A z + t``, h33 = 1.

    Eq. (4) stacks, per robot, ``[[px, py, 1, 0, -p'x], [py, -px, 0, 1, -p'y]] h = 0`` with
    ``h = (h11, h12, h13, h23, h33)``. As h33 never vanishes (eq. 3) it is fixed to 1, which makes
    (4) an ordinary linear least-squares problem in (h11, h12, h13, h23). Its normal equations
    about the centroids ``Z = z - mean(z)``, ``W = w - mean(w)`` decouple into

        A = sum(conj(Z) W) / sum|Z|^2      (h11 = Re A, h12 = -Im A),
        t = mean(w) - A mean(z)            (h13 = Re t, h23 = Im t).

    Returns ``(A, t, spread)`` with ``spread = sum|Z|^2``; ``A`` is NaN when fewer than two points
    are given or they coincide (``spread <= MIN_SPREAD``). Inputs must be finite. The means may
    be passed when the caller has them (the controller caches the target's).
    """
    n = z.shape[0]
    if n < 2:
        return complex("nan"), complex("nan"), 0.0
    # Python complex, not numpy scalars: what this returns ends up in messages.
    zm = complex(z.sum()) / n if z_mean is None else complex(z_mean)
    wm = complex(w.sum()) / n if w_mean is None else complex(w_mean)
    # sum|Z|^2 = sum|z|^2 - n|mean z|^2 and sum conj(Z) W = sum conj(z) w - n conj(mean z) mean w
    # save the centring pass; where the spread is small next to |z|^2 the cancellation would
    # cost digits, so centre explicitly.
    zz = float(np.vdot(z, z).real)
    spread = zz - n * (zm.real * zm.real + zm.imag * zm.imag)
    if not (spread >= 1e-6 * zz and spread > MIN_SPREAD):  # also NaN, and all points at the origin
        Z = z - zm
        spread = float(np.vdot(Z, Z).real)
        if not spread > MIN_SPREAD:  # also catches NaN
            return complex("nan"), complex("nan"), spread
        A = complex(np.vdot(Z, w)) / spread
    else:
        A = (complex(np.vdot(z, w)) - n * zm.conjugate() * wm) / spread
    t = wm - A * zm
    # Overflow (coordinates near 1e308) or a zero scale (target points that coincide): no fit,
    # rather than a homography eq. (7) cannot normalise.
    if not (cmath.isfinite(A) and cmath.isfinite(t) and A != 0 and spread < math.inf):
        return complex("nan"), complex("nan"), float(spread)
    return A, complex(t), float(spread)


def fit_similarity_known_steps(z: np.ndarray, w: np.ndarray, step: np.ndarray, A0: complex, t0: complex,
                               direction: np.ndarray | None = None,
                               iterations: int = 3) -> tuple[complex, complex, np.ndarray]:
    """``w ~ A z + t + step_i e^(i theta_i)``: the similarity that moved points ``z`` to ``w``
    while each point also made a step of known length ``step_i >= 0`` (a robot's commanded
    speed is known, its heading maybe not), by Gauss-Newton from ``(A0, t0)``. Where
    ``direction`` (unit complex) is given and finite, the step is taken along it (both
    components of the residual ``w - A z - t - step direction``, as for a standing point);
    elsewhere its direction is not assumed (the residual ``|w - A z - t| - step``), so a wrong
    heading cannot bias the fit. Unassumed directions need steps in varied directions or some
    points standing (otherwise the update is the least-norm one, and the start is kept along
    what the data does not tell), and steps well above the noise (the length of a noisy
    displacement is biased up). Returns ``(A, t, e)``, ``e`` the final residuals, one real
    value per row: both rows of every directed or standing point, then one per other point.
    Starts within a step of the answer converge in two or three iterations (0: the residuals
    of the start)."""
    c = complex(z.sum()) / z.shape[0] if z.shape[0] else 0j
    zc = z - c
    A, tc = complex(A0), complex(t0) + complex(A0) * c  # about the centroid: better conditioned
    directed = step <= 0.0
    if direction is not None:
        directed = directed | np.isfinite(direction)
    off = step * (0.0 if direction is None else np.where(np.isfinite(direction), direction, 0.0))
    free = ~directed
    x, y = zc.real, zc.imag
    one, zero = np.ones_like(x), np.zeros_like(x)
    re_rows = np.stack([x, -y, one, zero], axis=1)  # d(Re m)/d(Re A, Im A, Re t, Im t)
    im_rows = np.stack([y, x, zero, one], axis=1)

    def residuals(r: np.ndarray) -> np.ndarray:
        rd = r[directed] - off[directed]
        return np.concatenate([rd.real, rd.imag, np.abs(r[free]) - step[free]])

    for _ in range(iterations):
        r = w - (A * zc + tc)
        mag = np.abs(r[free])
        u = np.where(mag > 0.0, r[free] / np.where(mag > 0.0, mag, 1.0), 0.0)
        radial = u.real[:, None] * re_rows[free] + u.imag[:, None] * im_rows[free]
        rows = np.concatenate([re_rows[directed], im_rows[directed], radial])
        if rows.shape[0] == 0:
            break
        d = np.linalg.lstsq(rows, residuals(r), rcond=None)[0]
        A, tc = A + complex(d[0], d[1]), tc + complex(d[2], d[3])
    return A, tc - A * c, residuals(w - (A * zc + tc))


def fit_similarity(p: np.ndarray, p_target: np.ndarray) -> np.ndarray | None:
    """Least-squares 4-DOF homography H (eqs. 3-4, h33 = 1) with ``p_target ~ H p``, from
    N >= 2 correspondences (N, 2); None when undefined (fewer than two, or coincident points).
    See :func:`fit_similarity_c` for the derivation.

    >>> p = np.array([[0.0, 0.0], [1.0, 0.0]])
    >>> (fit_similarity(p, 2 * p + 1).round(6) + 0.0).tolist()
    [[2.0, 0.0, 1.0], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]]
    """
    A, t, _ = fit_similarity_c(as_complex(p), as_complex(p_target))
    return None if A != A else similarity_matrix(A, t)


def desired_similarity_c(A: complex, t: complex, center: complex | None = None) -> tuple[complex, complex, float]:
    """H^d of eq. (7) in complex form: ``(A_d, t_d, s)`` with ``s = |A|``, ``A_d = A / s``.

    ``center=None`` is eq. (7) as printed, ``H^d = H diag(1/s, 1/s, 1)``: the scale is removed
    about the image origin, so the goals' centroid becomes ``s * mean(p)`` and depends on where
    the camera happens to be whenever s != 1.

    With ``center = c`` (the controller passes the centroid of the visible robots) the scale is
    removed about ``c``: ``H^d = H T(c) diag(1/s, 1/s, 1) T(-c)``, i.e. ``t_d = t + (A - A_d) c``.
    This is eq. (7) in image coordinates centred at ``c``; the goals are then the least-squares
    rigid placement of the target onto the current robots, the same from any camera pose.
    Both agree when s = 1, i.e. in formation.
    """
    s = abs(A)
    Ad = A / s
    td = t if center is None else t + (A - Ad) * center
    return Ad, td, s


def shift_into_box(points: np.ndarray, box: tuple[float, float, float, float]) -> complex:
    """The smallest translation that brings every finite point of ``points`` (complex) inside
    ``box = (x0, x1, y0, y1)``; along an axis where the points spread wider than the box, the
    one that centres them on it. ``0`` when they are inside already (or none is finite).

    Why: eq. (7) places the goals on the robots' centroid, which is wherever the crowd happens
    to be in the image; a formation nearly as large as the view then has goals outside it, and
    a robot that drives there is lost to the camera. Translating the placement changes no
    robot's place in the shape.

    >>> shift_into_box(np.array([0.5 + 0j, 1.5 + 0j]), (-1.0, 1.0, -1.0, 1.0))
    (-0.5+0j)
    >>> shift_into_box(np.array([-3 + 0j, 1 + 0j]), (-1.0, 1.0, -1.0, 1.0))
    (1+0j)
    """
    finite = points[np.isfinite(points)]
    if not finite.size:
        return 0j

    def axis(lo: float, hi: float, b0: float, b1: float) -> float:
        if hi - lo > b1 - b0:
            return 0.5 * (b0 + b1) - 0.5 * (lo + hi)
        return b0 - lo if lo < b0 else (b1 - hi if hi > b1 else 0.0)

    x, y = finite.real, finite.imag
    return complex(axis(float(x.min()), float(x.max()), box[0], box[1]),
                   axis(float(y.min()), float(y.max()), box[2], box[3]))


def similarity_scale(H: np.ndarray) -> float:
    """``s`` of eqs. (6)-(7): the norm of the upper-left 2x2 block, ``sqrt(h11^2 + h12^2)``.

    For a block ``s R`` the spectral norm is exactly ``s`` (the Frobenius norm would be
    ``s sqrt 2``), so dividing by it leaves the orthogonal block eq. (7) asks for.
    """
    return float(np.hypot(H[0, 0], H[0, 1]))


def desired_homography(H: np.ndarray, center: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Matrix form of :func:`desired_similarity_c`: ``(H^d, s)``; ``center`` an image point (2,)."""
    A, t = complex(H[0, 0], -H[0, 1]), complex(H[0, 2], H[1, 2])
    c = None if center is None else complex(center[0], center[1])
    Ad, td, s = desired_similarity_c(A, t, c)
    return similarity_matrix(Ad, td), s


def goal_points_c(Ad: complex, td: complex, w: np.ndarray) -> np.ndarray:
    """Goals ``p^d = (H^d)^-1 p'`` (Sec. II-C), complex: ``(w - t_d) conj(A_d)`` as |A_d| = 1."""
    return (w - td) * Ad.conjugate()


def goal_points(Hd: np.ndarray, p_target: np.ndarray) -> np.ndarray:
    """Goals in the current image, ``p^d = (H^d)^-1 p'`` for a rigid H^d; (N, 2) -> (N, 2)."""
    Ad, td = complex(Hd[0, 0], -Hd[0, 1]), complex(Hd[0, 2], Hd[1, 2])
    return as_real(goal_points_c(Ad, td, as_complex(p_target)))


def pairwise_homographies(p: np.ndarray, p_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The N(N-1)/2 homographies induced by each pair of robots (Sec. II-C).

    Two correspondences determine the 4-DOF homography exactly: for pair (i, j),
    ``A = (w_j - w_i) / (z_j - z_i)`` and ``t = w_i - A z_i``. Returns ``(entries, pairs)``:
    entries (M, 4) as (h11, h12, h13, h23), NaN for coincident or undetected pairs; pairs (M, 2)
    the index pairs i < j. All are equal (to H, with s = 1) exactly when the formation is rigid.
    """
    z, w = as_complex(p), as_complex(p_target)
    i, j = np.triu_indices(z.shape[0], k=1)
    dz = z[j] - z[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        A = np.where(np.abs(dz) ** 2 > MIN_SPREAD, (w[j] - w[i]) / dz, np.nan)
    t = w[i] - A * z[i]
    return np.column_stack([A.real, -A.imag, t.real, t.imag]), np.column_stack([i, j])


def rigid_placement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Point set b (N, 2) moved by the rotation + translation (scale fixed) that brings it
    closest to a in the least-squares sense (2-D Procrustes): about the centroids the rotation is
    ``e^{i theta}`` with ``theta = arg(sum conj(B) A)``. Both sets must have the same handedness
    (world and plan frame do; image and world do not)."""
    za, zb = as_complex(a), as_complex(b)
    ca, cb = za.mean(), zb.mean()
    rot = np.vdot(zb - cb, za - ca)
    rot = rot / abs(rot) if abs(rot) > 0 else 1.0
    return as_real(rot * (zb - cb) + ca)


def rigid_alignment_rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS distance between a and b (N, 2) after :func:`rigid_placement` of b onto a, in the
    units of the inputs: the formation error when b is the target shape."""
    return float(np.sqrt(np.mean(np.sum((np.asarray(a, dtype=float) - rigid_placement(a, b)) ** 2, axis=1))))


def rigidity(p: np.ndarray, p_target: np.ndarray, scale: float = 1.0) -> float:
    """How far the current formation is from the target up to a planar Euclidean motion: the
    RMS residual of the best rigid alignment, times ``scale`` (pass the camera height to read
    it in metres). Zero exactly when every pairwise homography equals one rigid H (s = 1).
    Image-frame input: the mirror is the same for both sets, so their handedness agrees.
    """
    return scale * rigid_alignment_rms(p, p_target)
