"""Image-based gyroscopic collision avoidance, eqs. (14)-(16), plan frame.

Potential between robots i and j at image distance r (eq. 14)::

    f_ij(r) = 1/2 eta (1/r - 1/r0)^2   for r <= r0,   0 beyond.

Its gradient at robot i is ``grad_i f_ij = -eta (1/r - 1/r0) (q_i - q_j) / r^3``. The steering
term (15) projects the negative gradient on the robot's *left* normal
``l_i = (-cos phi_i, -sin phi_i)`` (forward ``(-sin phi, cos phi)`` turned +90 degrees)::

    omega_ca_i = -k_ca <l_i, sum_j grad_i f_ij> = k_ca sum_j eta (1/r - 1/r0) <l_i, q_i - q_j> / r^3

so a robot turns left (omega > 0) when its neighbour is on its right, and vice versa; v is left
unchanged, as gyroscopic forces do no work. Eq. (16) adds this to the law's omega.

Two additions, because steering alone cannot keep a safety distance (measured: ``square20``
came to 0.37 m with the paper's term alone, see the README):

* rule of the road: the projection vanishes for a neighbour dead ahead (two robots meeting
  head-on would never turn), so a neighbour in front adds a bias ``keep_right`` times its
  frontal component towards a right turn; head-on pairs then pass each other on the left.
* brake: a robot slows linearly to a stop as a neighbour *in front of it* (the half-plane ahead)
  comes from ``brake_m`` to ``safety_m + stop_margin_m``; it can still turn, and drives on once it has turned
  away. This scales v only, never raises it, so it is a safety layer on top of the law.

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
from scipy.spatial import cKDTree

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


def neighbour_pairs(q: np.ndarray, r0: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of points closer than ``r0``: all-pairs for small N, else a k-d tree
    (O(N log N + pairs)). Points must be finite."""
    n = q.shape[0]
    if n <= BRUTE_FORCE_MAX:
        i, j = np.triu_indices(n, k=1)
        d = q[i] - q[j]
        close = np.einsum("ij,ij->i", d, d) < r0 * r0
        return i[close], j[close]
    pairs = cKDTree(q).query_pairs(r0, output_type="ndarray")
    return pairs[:, 0], pairs[:, 1]


def gyroscopic_steering(q: np.ndarray, phi: np.ndarray, av: ImageAvoidance) -> tuple[np.ndarray, np.ndarray]:
    """``(omega_ca, v_scale)`` for every robot: eq. (15) plus the two additions of the module
    doc. Shapes (N, 2), (N,) -> (N,), (N,); image units, plan frame.

    Robots with an unknown heading (NaN) still repel their neighbours but get no steering term
    and no brake (they only probe at low speed).

    >>> q = np.array([[0.0, 0.0], [0.5, 0.0]])          # robot 1 east of robot 0
    >>> w, g = gyroscopic_steering(q, np.zeros(2), ImageAvoidance(1.0, 1.0, 1.0, 0.1, 0.5))
    >>> bool(w[0] > 0), bool(w[1] < 0), g.tolist()      # both facing north: turn apart, no brake
    (True, True, [1.0, 1.0])
    """
    n = q.shape[0]
    omega = np.zeros(n)
    scale = np.ones(n)
    if n < 2:
        return omega, scale
    i, j = neighbour_pairs(q, av.r0)
    if i.size == 0:
        return omega, scale
    d = q[i] - q[j]  # q_i - q_j
    r = np.sqrt(np.einsum("ij,ij->i", d, d))
    r = np.maximum(r, 1e-9 * av.r0)  # coincident robots: huge, finite push
    coef = av.eta * (1.0 / r - 1.0 / av.r0) / (r * r * r)
    # Left normal l = (-cos phi, -sin phi), forward f = (-sin phi, cos phi). The pair term acts
    # on i with +d and on j with -d. ahead_i = <f_i, q_j - q_i> / r, > 0 when j is in front of i.
    ci, si = np.cos(phi[i]), np.sin(phi[i])
    cj, sj = np.cos(phi[j]), np.sin(phi[j])
    ahead_i = (si * d[:, 0] - ci * d[:, 1]) / r
    ahead_j = (-sj * d[:, 0] + cj * d[:, 1]) / r
    lateral_i = -ci * d[:, 0] - si * d[:, 1]
    lateral_j = cj * d[:, 0] + sj * d[:, 1]
    term_i = coef * (lateral_i - av.keep_right * r * np.maximum(ahead_i, 0.0))
    term_j = coef * (lateral_j - av.keep_right * r * np.maximum(ahead_j, 0.0))
    omega += np.bincount(i, weights=term_i, minlength=n)
    omega += np.bincount(j, weights=term_j, minlength=n)
    omega *= av.k_ca
    omega[np.isnan(omega)] = 0.0
    # Brake for neighbours in the half-plane ahead.
    g = np.clip((r - av.stop) / (av.brake - av.stop), 0.0, 1.0)
    np.minimum.at(scale, i, np.where(ahead_i > 0.0, g, 1.0))
    np.minimum.at(scale, j, np.where(ahead_j > 0.0, g, 1.0))
    return omega, scale
