"""Unicycle kinematics (eq. 8) of the ground robots, integrated exactly over a fixed step.

World frame, metres and radians; heading ``phi`` in the paper's convention (counter-clockwise
from +y, forward ``(-sin phi, cos phi)``)::

    x' = -v sin(phi),   y' = v cos(phi),   phi' = omega
"""

from __future__ import annotations

import numpy as np

# Below this |omega dt| the arc is replaced by its second-order expansion (no 0/0).
_STRAIGHT: float = 1e-6
# From this many robots the step runs compiled (the same bits, see compiled.py).
COMPILED_FROM: int = 64


def compiled_sim():
    """:mod:`.compiled` if numba is installed, else None (imported on first use)."""
    from . import compiled

    return compiled if compiled.AVAILABLE else None


def step_unicycle(pose: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    """Advance poses (N, 3) ``(x, y, phi)`` by constant ``(v, omega)`` for ``dt`` seconds.

    Exact for constant inputs: the robot moves on a circular arc,
    ``x1 = x + v/omega (cos phi1 - cos phi)``, ``y1 = y + v/omega (sin phi1 - sin phi)``.

    >>> step_unicycle(np.array([[0.0, 0.0, 0.0]]), np.array([1.0]), np.array([0.0]), 2.0).round(6).tolist()
    [[0.0, 2.0, 0.0]]
    """
    if pose.shape[0] >= COMPILED_FROM and (kernel := compiled_sim()) is not None:
        return kernel.step_unicycle(pose, v, omega, float(dt), _STRAIGHT)
    x, y, phi = pose[:, 0], pose[:, 1], pose[:, 2]
    dphi = omega * dt
    phi1 = phi + dphi
    straight = np.abs(dphi) < _STRAIGHT
    safe = np.where(straight, 1.0, omega)
    dx = v / safe * (np.cos(phi1) - np.cos(phi))
    dy = v / safe * (np.sin(phi1) - np.sin(phi))
    s = np.flatnonzero(straight)
    if s.size:  # the expansion only where it is needed (its sines cost as much as the arc's)
        mid = phi[s] + 0.5 * dphi[s]
        dx[s] = -v[s] * dt * np.sin(mid)
        dy[s] = v[s] * dt * np.cos(mid)
    out = np.empty_like(pose)
    out[:, 0] = x + dx
    out[:, 1] = y + dy
    out[:, 2] = (phi1 + np.pi) % (2.0 * np.pi) - np.pi
    return out


def closest_pair(xy: np.ndarray) -> tuple[float, int, int]:
    """``(distance, i, j)`` of the two closest of N >= 2 points ``xy`` (N, 2), ``i < j``.

    Many points: a sweep along the wider axis -- sorted along it, each point is compared with
    its k-th successor for k = 1, 2, ... until every k-th successor lies at least the best
    distance so far along that axis (none farther on can be closer). Vectorised over the
    points, so a round costs one pass; the rounds are the most points any stripe of the best
    distance's width holds (a 32 x 32 grid: one column's 32). Without scipy.spatial, whose
    import (~0.25 s) every large scenario's load paid for this one query."""
    n = xy.shape[0]
    if n <= 64:
        d = xy[:, None, :] - xy[None, :, :]
        dist2 = np.einsum("ijk,ijk->ij", d, d)
        dist2[np.tril_indices(n)] = np.inf
        i, j = np.unravel_index(int(np.argmin(dist2)), dist2.shape)
        return float(np.sqrt(dist2[i, j])), int(i), int(j)
    # along the axis the bulk spreads wider (interquartile range: one far robot must not turn a
    # long column into a single stripe, n rounds)
    (x_lo, y_lo), (x_hi, y_hi) = np.percentile(xy, [25.0, 75.0], axis=0)
    axis = 0 if x_hi - x_lo >= y_hi - y_lo else 1
    order = np.argsort(xy[:, axis], kind="stable")
    p = xy[order]
    along = p[:, axis]
    best2, bi, bj = np.inf, 0, 1
    for k in range(1, n):
        dx, dy = p[k:, 0] - p[:-k, 0], p[k:, 1] - p[:-k, 1]
        d2 = dx * dx + dy * dy
        t = int(np.argmin(d2))
        if d2[t] < best2:
            best2, bi, bj = float(d2[t]), int(order[t]), int(order[t + k])
        gap = float((along[k:] - along[:-k]).min())
        if not gap * gap < best2:  # (squared as d2 is: rounding cannot stop the sweep a round early)
            break
    return float(np.sqrt(best2)), min(bi, bj), max(bi, bj)


def pairwise_min_distance(xy: np.ndarray) -> float:
    """Smallest centre-to-centre distance among N >= 2 robots (metres); inf for fewer."""
    return closest_pair(xy)[0] if xy.shape[0] >= 2 else float("inf")
