"""The image-based control law of Sec. III-A/B (eqs. 8-13), in a sign convention that converges.

Everything here is in the **plan** frame (see :mod:`.frames`): image points with ``y`` flipped,
where angles and turning directions read as in the world. Lengths are image units; the camera
height ``d`` (known from the drone's altimeter/autopilot) turns them into metres where a
command needs them.

Why the printed signs diverge, and the convention used
------------------------------------------------------
With ``e = p - p^d``, ``rho = |e|``, ``psi = atan2(-e_x, e_y)`` (eq. 12) is the direction from the
goal to the robot, so ``alpha = phi - psi`` (eq. 10) is pi when the robot faces its goal. The
kinematics (8) give ``rho' = v cos(alpha)`` and ``alpha' = omega - (v / rho) sin(alpha)``.
Eq. (13) as printed, ``v = -kv rho``, ``omega = -kw (alpha - pi)``, steers alpha to pi (facing the
goal) and then drives *backwards*: ``rho' = -kv rho cos(pi) = +kv rho`` and rho grows
exponentially. Two conventions are consistent:

* forward (used here): ``v = +kv rho``, ``omega = -kw wrap(alpha - pi)`` -- face the goal, drive on;
* reverse: ``v = -kv rho``, ``omega = -kw wrap(alpha)`` -- back into the goal.

For the forward law, with ``beta = wrap(alpha - pi)``: ``beta' = -kw beta + kv sin(beta)``
(rho in metres, ``v = kv rho``). Since ``|sin beta| <= |beta|``, beta -> 0 from *every* initial
heading when ``kw > kv``, after which ``rho' = -kv rho cos(beta) -> -kv rho``: exponential
convergence at rate kv. Hence the requirement ``k_omega > k_v`` in scenario files.
Saturation of v keeps ``rho' <= 0`` once ``|beta| < pi/2`` and only slows the approach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frames import wrap_angle


@dataclass(frozen=True)
class Gains:
    """Gains and limits of the law (13). ``k_v`` in 1/s (per metre of ground distance),
    ``k_omega`` in 1/s, ``v_max`` in m/s, ``omega_max`` in rad/s; ``goal_deadband_m``: closer
    than this a robot stops instead of circling its goal on detection noise."""

    k_v: float = 0.5
    k_omega: float = 1.5
    v_max: float = 1.0
    omega_max: float = 3.0
    goal_deadband_m: float = 0.02


def polar_errors(q: np.ndarray, q_goal: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(rho_m, psi_m, alpha_m)`` of eqs. (11), (12), (10), plan frame, shapes (N,2),(N,2),(N,).

    ``rho_m = |q - q^d|``, ``psi_m = atan2(-(qx - qx^d), qy - qy^d)``, ``alpha_m = phi_m - psi_m``
    (wrapped to [-pi, pi)). ``phi_m`` is the robot's plan-frame heading.

    >>> rho, psi, alpha = polar_errors(np.array([[0.0, 1.0]]), np.zeros((1, 2)), np.array([np.pi]))
    >>> float(rho[0]), float(psi[0]), round(float(abs(alpha[0])), 6)   # north of goal, facing south
    (1.0, -0.0, 3.141593)
    """
    ex = q[:, 0] - q_goal[:, 0]
    ey = q[:, 1] - q_goal[:, 1]
    rho = np.hypot(ex, ey)
    psi = np.arctan2(-ex, ey)
    return rho, psi, wrap_angle(phi - psi)


def control_law(rho: np.ndarray, alpha: np.ndarray, height_m: float, gains: Gains) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (13), forward convention: ``v = kv d rho_m``, ``omega = -kw wrap(alpha_m - pi)``.

    ``rho_m`` is in image units, so ``d rho_m`` is the ground distance in metres and ``k_v``
    keeps its meaning at any flying height. Returns unsaturated ``(v, omega)`` in m/s, rad/s;
    inside the goal dead-band both are zero.
    """
    rho_metres = height_m * rho
    v = gains.k_v * rho_metres
    omega = -gains.k_omega * wrap_angle(alpha - np.pi)
    at_goal = rho_metres < gains.goal_deadband_m
    v[at_goal] = 0.0
    omega[at_goal] = 0.0
    return v, omega


def saturate(v: np.ndarray, omega: np.ndarray, gains: Gains) -> tuple[np.ndarray, np.ndarray]:
    """Clip ``v`` to [-v_max, v_max] and ``omega`` to [-omega_max, omega_max] (in place)."""
    np.clip(v, -gains.v_max, gains.v_max, out=v)
    np.clip(omega, -gains.omega_max, gains.omega_max, out=omega)
    return v, omega


def heading_from_motion(q_prev: np.ndarray, q_now: np.ndarray, min_step: float) -> np.ndarray:
    """``phi_m = atan2(-dqx, dqy)`` from the incremental image motion (Sec. III-A), plan frame.

    Returns NaN where the robot moved less than ``min_step`` (image units) or either position is
    missing: the heading is then unknown, and the controller probes (drives straight, slowly)
    until it moves enough to be seen. The image motion includes the camera's own motion; pass
    ``q_prev`` already mapped into the current image when that is known.
    """
    d = q_now - q_prev
    phi = np.arctan2(-d[:, 0], d[:, 1])
    moved = np.einsum("ij,ij->i", d, d) >= min_step * min_step  # False for NaN
    phi[~moved] = np.nan
    return phi
