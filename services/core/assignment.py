"""Which robot takes which target point, when the robots are interchangeable (optional).

The paper's target names every robot: robot i must reach point i of the target image. When the
robots are identical only the *shape* matters, and letting each robot take the nearest free
slot removes most crossings (the hardest part of a crowded formation). The shape-only goal and
the assignment depend on each other -- the goals are the target rigidly placed on the robots
(eq. 7 about the centroid), the best assignment depends on where that places it -- so they are
alternated: place the target with the current assignment, re-solve the assignment on that
placement (``scipy.optimize.linear_sum_assignment`` on squared distances, the same cost the
least-squares placement minimises), and keep the new one only if it lowers the total cost by a
clear margin (hysteresis: noise must not make robots swap slots back and forth).

Image-frame complex points, pure, no state.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from .homography import desired_similarity_c, fit_similarity_c, goal_points_c


def placed_target(z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The target ``w`` (N,) rigidly placed on the robots ``z`` (N,) in least squares, with the
    correspondence z[i] <-> w[i]: ``(H^d)^-1 w`` of eqs. (4)-(7) (scale removed about the
    robots' centroid). NaN when the fit is undefined."""
    A, t, _ = fit_similarity_c(z, w)
    if A != A:
        return np.full(w.shape, np.nan, dtype=complex)
    Ad, td, _ = desired_similarity_c(A, t, complex(z.mean()))
    return goal_points_c(Ad, td, w)


def assignment_cost(z: np.ndarray, w: np.ndarray, perm: np.ndarray) -> float:
    """Sum of squared distances from each robot to its slot of the placed target, robot i
    taking target point ``perm[i]``."""
    g = placed_target(z, w[perm])
    return float(np.sum(np.abs(g - z) ** 2))


def initial_assignment(z: np.ndarray, w: np.ndarray, turns: int = 12) -> np.ndarray:
    """A first assignment without a prior: the target's centroid put on the robots', turned
    through ``turns`` angles, each solved by ``linear_sum_assignment`` and improved; the
    cheapest wins. (Starting from the named order alone falls into whatever local optimum that
    order is near.)"""
    zc, wc = z - z.mean(), w - w.mean()
    # the target may be photographed from another height: compare shapes at the same size
    wc = wc * (np.sqrt(np.mean(np.abs(zc) ** 2)) / max(np.sqrt(np.mean(np.abs(wc) ** 2)), 1e-300))
    best, best_cost = np.arange(z.size), np.inf
    for k in range(turns):
        slots = wc * np.exp(2j * np.pi * k / turns)
        _, cols = linear_sum_assignment(np.abs(zc[:, None] - slots[None, :]) ** 2)
        cols, _ = improve_assignment(z, w, cols, hysteresis=0.0)
        c = assignment_cost(z, w, cols)
        if c < best_cost:
            best, best_cost = cols, c
    return best


def improve_assignment(z: np.ndarray, w: np.ndarray, perm: np.ndarray, hysteresis: float = 0.05,
                       rounds: int = 4) -> tuple[np.ndarray, bool]:
    """A better assignment than ``perm`` (robot i -> target point perm[i]) if one lowers
    :func:`assignment_cost` by more than ``hysteresis`` of it; returns ``(perm, changed)``.

    ``z`` (N,) current robot points, ``w`` (N,) target points, all finite.

    >>> z = np.array([0, 1, 1 + 1j, 1j])
    >>> w = np.array([0, 1 + 1j, 1, 1j]) * 1j  # the same square turned, two corners named crosswise
    >>> p, changed = improve_assignment(z, w, np.arange(4))
    >>> changed, assignment_cost(z, w, p) < 1e-20
    (True, True)
    """
    best = perm.copy()
    best_cost = assignment_cost(z, w, best)
    cur = best
    for _ in range(rounds):
        g = placed_target(z, w[cur])  # slot of every target point, in the current order
        if not np.isfinite(g).all():
            break
        slots = np.empty_like(g)
        slots[cur] = g  # slots[k]: where target point k sits
        cost = np.abs(z[:, None] - slots[None, :]) ** 2
        _, cols = linear_sum_assignment(cost)
        if np.array_equal(cols, cur):
            break
        cur = cols
        c = assignment_cost(z, w, cur)
        if c < best_cost:
            best, best_cost = cur, c
    base = assignment_cost(z, w, perm)
    if best_cost < (1.0 - hysteresis) * base - 1e-15:
        return best, True
    return perm, False
