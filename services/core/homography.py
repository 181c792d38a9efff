"""The 4-DOF homography of a planar camera motion, and what the controller derives from it.

All points are calibrated image coordinates (see :mod:`.frames`), arrays of shape (N, 2).
A homography here is the 3x3 matrix of eq. (3)/(6)::

    H = [[ h11,  h12, h13],
         [-h12,  h11, h23],
         [   0,    0,   1]]      p' = H p   (current image p -> target image p')

that is, a planar similarity: ``h11 = s cos(phi)``, ``h12 = s sin(phi)``.
"""

from __future__ import annotations

import numpy as np

# Below this spread (sum of squared distances to the centroid, image units^2) the points are
# treated as coincident: the rotation and scale of the fit are then numerically meaningless.
MIN_SPREAD: float = 1e-12


def fit_similarity(p: np.ndarray, p_target: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Least-squares 4-DOF homography (eqs. 3-4) from N >= 2 correspondences, h33 = 1.

    Eq. (4) stacks, per robot, ``[[px, py, 1, 0, -p'x], [py, -px, 0, 1, -p'y]] h = 0`` with
    ``h = (h11, h12, h13, h23, h33)``. As h33 never vanishes (eq. 3) it is fixed to 1, which
    turns (4) into an ordinary linear least-squares problem in (h11, h12, h13, h23). Its normal
    equations, written about the centroids ``P = p - mean(p)``, ``Q = p' - mean(p')``, decouple:

        h11 = sum(P.Q) / sum|P|^2,   h12 = sum(Py Qx - Px Qy) / sum|P|^2,
        (h13, h23) = mean(p') - A mean(p),   A = [[h11, h12], [-h12, h11]].

    Returns ``(H, spread)``; ``H`` is None when fewer than two points are given or they
    coincide (``spread = sum|P|^2 <= MIN_SPREAD``). Points must be finite (filter NaN first).

    >>> p = np.array([[0.0, 0.0], [1.0, 0.0]])
    >>> H, _ = fit_similarity(p, 2 * p + 1)
    >>> np.round(H, 6).tolist()
    [[2.0, 0.0, 1.0], [-0.0, 2.0, 1.0], [0.0, 0.0, 1.0]]
    """
    n = p.shape[0]
    if n < 2:
        return None, 0.0
    inv_n = 1.0 / n
    pm = p.sum(axis=0) * inv_n
    qm = p_target.sum(axis=0) * inv_n
    P = p - pm
    Q = p_target - qm
    spread = float(np.einsum("ij,ij->", P, P))
    if not spread > MIN_SPREAD:  # also catches NaN
        return None, spread
    h11 = float(np.einsum("ij,ij->", P, Q)) / spread
    h12 = float(P[:, 1] @ Q[:, 0] - P[:, 0] @ Q[:, 1]) / spread
    h13 = qm[0] - h11 * pm[0] - h12 * pm[1]
    h23 = qm[1] + h12 * pm[0] - h11 * pm[1]
    H = np.array([[h11, h12, h13], [-h12, h11, h23], [0.0, 0.0, 1.0]])
    return H, spread


def similarity_scale(H: np.ndarray) -> float:
    """``s`` of eq. (6)-(7): the norm of the upper-left 2x2 block, ``sqrt(h11^2 + h12^2)``.

    For a similarity block ``s R`` the spectral norm is exactly ``s`` (the Frobenius norm would
    be ``s sqrt(2)``), so dividing by it leaves an orthogonal block as eq. (7) requires.
    """
    return float(np.hypot(H[0, 0], H[0, 1]))


def desired_homography(H: np.ndarray, center: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """H^d of eq. (7): H with its scale s removed; returns ``(H^d, s)``.

    ``center=None`` is eq. (7) as printed, ``H^d = H diag(1/s, 1/s, 1)``: the scale is removed
    about the image origin, so the goals' centroid becomes ``s * mean(p)``, which depends on
    where the camera happens to be whenever s != 1.

    With ``center = c`` (the controller passes the centroid of the visible robots) the scale is
    removed about ``c`` instead, ``H^d = H T(c) diag(1/s, 1/s, 1) T(-c)``. This is eq. (7) in
    image coordinates centred at ``c``; the goals are then the least-squares rigid placement of
    the target formation onto the current robots, independent of the camera's planar pose.
    Both coincide when s = 1, i.e. in formation.
    """
    s = similarity_scale(H)
    Hd = H.copy()
    Hd[:2, :2] /= s
    if center is not None:
        # H T(c) S T(-c): translation column becomes A c + t - (A/s) c.
        Hd[:2, 2] += (H[:2, :2] - Hd[:2, :2]) @ center
    return Hd, s


def goal_points(Hd: np.ndarray, p_target: np.ndarray) -> np.ndarray:
    """Goals in the current image, ``p^d = (H^d)^-1 p'`` (Sec. II-C). Shapes (N, 2) -> (N, 2).

    H^d is rigid (orthogonal block R, translation t), so the inverse is ``R^T (p' - t)``.
    """
    R = Hd[:2, :2]
    return (p_target - Hd[:2, 2]) @ R  # rows: (p' - t)^T R  ==  (R^T (p' - t))^T


def pairwise_homographies(p: np.ndarray, p_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The N(N-1)/2 homographies induced by each pair of robots (Sec. II-C).

    Two correspondences determine the 4-DOF homography exactly. For pair (i, j) with
    ``P = p_j - p_i`` and ``Q = p'_j - p'_i``: ``h11 = P.Q/|P|^2``, ``h12 = (Py Qx - Px Qy)/|P|^2``,
    ``(h13, h23) = p'_i - A p_i``. Returns ``(entries, pairs)``: entries (M, 4) as
    (h11, h12, h13, h23), NaN for coincident pairs; pairs (M, 2) the index pairs i < j.
    All equal (to H) exactly when the formation is rigid, see :func:`rigidity`.
    """
    n = p.shape[0]
    i, j = np.triu_indices(n, k=1)
    P = p[j] - p[i]
    Q = p_target[j] - p_target[i]
    norm2 = np.einsum("ij,ij->i", P, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(norm2 > MIN_SPREAD, 1.0 / norm2, np.nan)
    h11 = np.einsum("ij,ij->i", P, Q) * inv
    h12 = (P[:, 1] * Q[:, 0] - P[:, 0] * Q[:, 1]) * inv
    h13 = p_target[i, 0] - h11 * p[i, 0] - h12 * p[i, 1]
    h23 = p_target[i, 1] + h12 * p[i, 0] - h11 * p[i, 1]
    return np.stack([h11, h12, h13, h23], axis=1), np.stack([i, j], axis=1)


def rigid_alignment_rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS distance between point sets a and b (N, 2) after the best rotation + translation of b
    onto a, scale fixed (2-D Procrustes). Units are those of the inputs.

    The optimal angle is ``atan2(sum(B x A), sum(B . A))`` about the centroids. Both sets must
    have the same handedness (world and plan frame do; image and world do not).
    """
    A = a - a.mean(axis=0)
    B = b - b.mean(axis=0)
    dot = float(np.einsum("ij,ij->", A, B))
    cross = float(B[:, 0] @ A[:, 1] - B[:, 1] @ A[:, 0])
    c, s = np.cos(np.arctan2(cross, dot)), np.sin(np.arctan2(cross, dot))
    Rb = B @ np.array([[c, s], [-s, c]])
    return float(np.sqrt(np.mean(np.sum((A - Rb) ** 2, axis=1))))


def rigidity(p: np.ndarray, p_target: np.ndarray, scale: float = 1.0) -> float:
    """How far the current formation is from the target up to a planar Euclidean motion:
    the RMS residual after the best rigid alignment, multiplied by ``scale`` (pass the camera
    height to read it in metres). Zero exactly when all pairwise homographies are equal and
    rigid (s = 1). Image-frame input: a flip is the same for both sets, so handedness agrees.
    """
    return scale * rigid_alignment_rms(p, p_target)
