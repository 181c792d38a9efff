"""Image-based gyroscopic collision avoidance, eqs. (14)-(16).

Potential between robots i and j at image distance r (eq. 14)::

    f_ij(r) = 1/2 eta (1/r - 1/r0)^2   for r <= r0,   0 beyond.

Its gradient at robot i is ``grad_i f_ij = -eta (1/r - 1/r0) (p_i - p_j) / r^3``. The steering
term (15) projects the negative gradient on the robot's *left* normal ``l_i`` (its forward axis
turned +90 degrees in the world)::

    omega_ca_i = -k_ca <l_i, sum_j grad_i f_ij> = k_ca sum_j eta (1/r - 1/r0) <l_i, p_i - p_j> / r^3

so a robot turns left (omega > 0) when its neighbour is on its right, and vice versa; v is left
unchanged, as gyroscopic forces do no work. Eq. (16) adds this to the law's omega.

Frames: inputs are image-frame complex points and image headings h (forward ``u = e^{ih}``).
Dot products are the same in image and plan frame (the mirror flips both vectors), but the
world's left normal, seen in the mirrored image, is ``l = -i u`` (forward turned -90 degrees in
image angles). With ``c = conj(u_i) (p_i - p_j)``: ``<l_i, p_i - p_j> = -Im c`` and the component
of the neighbour ahead of i is ``<u_i, p_j - p_i> = -Re c``.

Two additions, because steering alone cannot keep a safety distance (measured: ``square20``
came to 0.37 m with the paper's term alone, see the README):

* rule of the road: the projection vanishes for a neighbour dead ahead (two robots meeting
  head-on would never turn), so a neighbour in front adds a bias of ``keep_right`` times its
  frontal component towards a right turn; head-on pairs then pass each other on the left.
* brake: a robot slows linearly to a stop as a neighbour *in front of it* (the half-plane ahead)
  comes from ``brake_m`` to ``safety_m + stop_margin_m``; it can still turn, and drives on once
  it has turned away. This only ever lowers v: a safety layer on top of the law.

Image units and metres
----------------------
For a camera at height d, ground distance is ``d r``. Choosing ``r0 = r0_m / d``,
``eta = eta_m / d^2`` and ``k_ca = k_ca_m / d`` makes the image-space term equal the metric one
(``f`` is unchanged and ``grad_metric = grad_image / d``), so a metric safety design keeps its
meaning at any flying height: :meth:`AvoidanceParams.in_image_units`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .homography import as_real

# Up to this many robots the all-pairs distance matrix is cheaper than building a k-d tree.
BRUTE_FORCE_MAX: int = 48


@dataclass(frozen=True)
class AvoidanceParams:
    """Metric design of the avoidance term. ``influence_m`` is r0 (where repulsion starts),
    ``eta`` the potential gain (m^2), ``k_ca`` the steering gain."""

    enabled: bool = True
    influence_m: float = 2.0
    eta: float = 1.0
    k_ca: float = 4.0
    safety_m: float = 0.8
    brake_m: float | None = None  # default: halfway between safety_m and influence_m
    stop_margin_m: float = 0.1  # stop this far outside safety_m: one step of travel, plus noise
    keep_right: float = 0.3

    def in_image_units(self, height_m: float) -> "ImageAvoidance":
        """The same design in image units for a camera at ``height_m`` (see module doc)."""
        d = height_m
        brake = self.brake_m if self.brake_m is not None else 0.5 * (self.safety_m + self.influence_m)
        return ImageAvoidance(self.influence_m / d, self.eta / (d * d), self.k_ca / d,
                              (self.safety_m + self.stop_margin_m) / d, min(brake, self.influence_m) / d,
                              self.keep_right)


@dataclass(frozen=True)
class ImageAvoidance:
    """Avoidance parameters in image units (distances divided by the camera height)."""

    r0: float
    eta: float
    k_ca: float
    stop: float  # a robot with a neighbour ahead this close stands (it may still turn)
    brake: float  # ... and starts slowing at this distance
    keep_right: float = 0.3


def neighbour_pairs(z: np.ndarray, r0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed neighbour pairs of complex points closer than ``r0``: ``(i, d, r)`` with one
    entry per ordered pair (i, j), i != j: the robot ``i``, ``d = p_i - p_j`` and ``r = |d|``.

    Up to ``BRUTE_FORCE_MAX`` points from the N x N difference array (a few large numpy calls
    beat a tree there), beyond from a k-d tree, O(N log N + pairs). Points must be finite.
    """
    i, _, d, r = neighbour_pairs_ij(z, r0)
    return i, d, r


def neighbour_pairs_ij(z: np.ndarray, r0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`neighbour_pairs` with the neighbour's index too: ``(i, j, d, r)``."""
    n = z.shape[0]
    if n <= BRUTE_FORCE_MAX:
        diff = np.subtract.outer(z, z).ravel()
        dist = np.abs(diff)
        dist[:: n + 1] = np.inf  # the diagonal: a robot is not its own neighbour
        k = (dist < r0).nonzero()[0]
        return k // n, k % n, diff[k], dist[k]
    from scipy.spatial import cKDTree  # here: scipy.spatial takes ~0.3 s to import, and most runs never get here

    pairs = cKDTree(as_real(z)).query_pairs(r0, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    d = z[i] - z[j]
    r = np.abs(d)
    return np.concatenate([i, j]), np.concatenate([j, i]), np.concatenate([d, -d]), np.concatenate([r, r])


def gyroscopic_steering(z: np.ndarray, heading: np.ndarray, av: ImageAvoidance,
                        u_conj: np.ndarray | None = None, headings_finite: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(omega_ca, v_scale)`` for every robot: eq. (15) plus the two additions of the module
    doc. Complex image points (N,), image headings (N,) -> (N,), (N,); image units.
    ``u_conj = exp(-i heading)`` may be passed when the caller has it already, and
    ``headings_finite`` when it knows no heading is NaN (skips a check).

    Only the pairs within r0 are evaluated (:func:`neighbour_pairs`). Robots with an unknown
    heading (NaN) still repel their neighbours but get no steering term and no brake (they only
    probe at low speed).

    >>> z = np.array([0.0, 0.5 + 0j])                       # robot 1 to the image right of 0
    >>> h = np.full(2, -np.pi / 2)                          # both facing image-up
    >>> w, g = gyroscopic_steering(z, h, ImageAvoidance(1.0, 1.0, 1.0, 0.1, 0.5))
    >>> bool(w[0] > 0), bool(w[1] < 0), g.tolist()          # turn apart (world sense), no brake
    (True, True, [1.0, 1.0])
    """
    n = z.shape[0]
    if n < 2:
        return np.zeros(n), np.ones(n)
    i, d, r = neighbour_pairs(z, av.r0)  # d = p_i - p_j, seen from i
    if i.size == 0:
        return np.zeros(n), np.ones(n)
    if u_conj is None:
        u_conj = np.exp(-1j * heading)
    r_min = r.min()
    if r_min < 1e-9 * av.r0:
        np.maximum(r, 1e-9 * av.r0, out=r)  # coincident robots: huge, finite push
    inv_r = 1.0 / r
    coef = inv_r - 1.0 / av.r0
    coef *= inv_r
    coef *= inv_r
    coef *= inv_r
    c = u_conj[i] * d
    behind = np.minimum(c.real, 0.0)  # minus how far the neighbour is ahead of i (0 if behind)
    # -k_ca eta sum coef (<l, d> - keep_right ahead), with <l, d> = -Im c and ahead = -behind
    push = behind * (-av.keep_right)
    push += c.imag
    push *= coef
    omega = np.bincount(i, weights=push, minlength=n)
    omega *= -(av.eta * av.k_ca)
    if not headings_finite:
        omega[~np.isfinite(omega)] = 0.0
    scale = np.ones(n)
    if r_min < av.brake:
        g = r - av.stop
        g *= 1.0 / (av.brake - av.stop)  # > 1 beyond brake_m: the 1 in scale wins
        g[~(behind < 0.0)] = 1.0  # only neighbours ahead brake (NaN heading: none)
        np.minimum.at(scale, i, g)
        np.maximum(scale, 0.0, out=scale)  # closer than the stop distance: stand
    return omega, scale
