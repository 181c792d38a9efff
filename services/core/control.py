"""The image-based control law of Sec. III-A/B (eqs. 8-13), in a sign convention that converges.

Inputs are image-frame (see :mod:`.frames`): points as complex ``x + i y``, headings as image
angles ``h`` (forward ``e^{ih}``). The paper's quantities (10)-(12) are defined in the plan
frame, where angles read as in the world; :func:`polar_errors` returns them exactly so, and the
law itself only needs two frame-free quantities derived below. Lengths are image units; the
camera height ``d`` (known from the autopilot) turns them into metres where a command needs it.

Why the printed signs diverge, and the convention used
------------------------------------------------------
With ``e = p - p^d``, ``rho = |e|``, ``psi = atan2(-e_x, e_y)`` (eq. 12) is the direction from the
goal to the robot, so ``alpha = phi - psi`` (eq. 10) is pi when the robot faces its goal. The
kinematics (8) give ``rho' = v cos(alpha)`` and ``alpha' = omega - (v / rho) sin(alpha)``.
Eq. (13) as printed, ``v = -kv rho``, ``omega = -kw (alpha - pi)``, steers alpha to pi (facing the
goal) and then drives *backwards*: ``rho' = -kv rho cos(pi) = +kv rho``, and rho grows
exponentially. Two conventions are consistent:

* forward (used here): ``v = +kv rho``, ``omega = -kw wrap(alpha - pi)``: face the goal, drive on;
* reverse: ``v = -kv rho``, ``omega = -kw wrap(alpha)``: back into the goal.

For the forward law put ``beta = wrap(alpha - pi)``, the angle from the robot's forward axis to
its goal (counter-clockwise in the world). With rho in metres and ``v = kv rho``:
``beta' = -kw beta + kv sin(beta)``. As ``|sin beta| <= |beta|``, beta -> 0 from *every* initial
heading when ``kw > kv``, after which ``rho' = -kv rho cos(beta) -> -kv rho``: exponential
convergence at rate kv. Hence scenario files require ``k_omega > k_v``. Saturating v keeps
``rho' <= 0`` once ``|beta| < pi/2`` and only slows the approach.

The mirror, once
----------------
Image angles turn the other way from plan/world angles: a plan angle is ``-h - pi/2`` for image
angle h. So ``alpha_m = phi_m - psi_m = arg(e) - h`` and ``beta = arg(g conj(u))`` with
``g = p^d - p`` and ``u = e^{ih}``, both image-frame: the image-frame difference already carries
the mirror's sign flip.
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


def polar_errors(p: np.ndarray, p_goal: np.ndarray, heading_img: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(rho_m, psi_m, alpha_m)`` of eqs. (11), (12), (10) in the plan frame (the paper's),
    from image-frame complex points and image headings, shapes (N,) each.

    ``rho_m = |p - p^d|``, ``psi_m = atan2(-(qx - qx^d), qy - qy^d)`` with ``q`` the plan point,
    ``alpha_m = phi_m - psi_m`` wrapped to [-pi, pi). Since a plan angle is ``-h - pi/2`` for
    image angle ``h``: ``psi_m = -arg(e) - pi/2`` and ``alpha_m = arg(e) - h``.

    >>> rho, psi, alpha = polar_errors(np.array([-1j]), np.zeros(1), np.array([np.pi / 2]))
    >>> float(rho[0]), round(float(psi[0]), 6), round(float(abs(alpha[0])), 6)  # north of goal, facing it
    (1.0, 0.0, 3.141593)
    """
    e = p - p_goal
    arg_e = np.angle(e)
    return np.abs(e), wrap_angle(-arg_e - np.pi / 2), wrap_angle(arg_e - heading_img)


def goal_offset(p: np.ndarray, p_goal: np.ndarray, heading_img: np.ndarray,
                u_conj: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(rho_m, beta)``: distance to the goal (image units, eq. 11) and
    ``beta = wrap(alpha_m - pi) = arg((p^d - p) e^{-ih})``, the world-sense angle from the
    robot's forward axis to its goal; image-frame complex inputs. One complex product and one
    arctan2 instead of eqs. (10)-(12)'s three angles. ``u_conj = exp(-i h)`` may be passed when
    the caller has it already."""
    g = p_goal - p
    g *= np.exp(-1j * heading_img) if u_conj is None else u_conj  # |u| = 1: rho is unchanged
    return np.abs(g), np.arctan2(g.imag, g.real)


def control_law(rho: np.ndarray, beta: np.ndarray, height_m: float, gains: Gains,
                parked: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (13), forward convention: ``v = kv d rho_m``, ``omega = -kw beta`` with
    ``beta = wrap(alpha_m - pi)`` (:func:`goal_offset`).

    ``rho_m`` is in image units, so ``d rho_m`` is the ground distance in metres and ``k_v``
    keeps its meaning at any flying height. Returns unsaturated ``(v, omega)`` in m/s and
    rad/s. Inside the goal dead-band both are zero; robots flagged ``parked`` (stopped there last
    tick) stay stopped until twice the dead-band. The hysteresis keeps a nonholonomic robot from
    chattering when its goal twitches behind it (beta near pi demands a full turn).
    """
    v = (gains.k_v * height_m) * rho
    omega = (-gains.k_omega) * beta
    band = gains.goal_deadband_m / height_m
    if rho.min() < 2.0 * band:
        at_goal = rho < (band if parked is None else np.where(parked, 2.0 * band, band))
        v[at_goal] = 0.0
        omega[at_goal] = 0.0
    return v, omega


def alignment(beta: np.ndarray) -> np.ndarray:
    """The share of the speed a robot ``beta`` off its goal direction drives: ``(1 + cos b) / 2``,
    1 facing the goal, 1/2 with the goal abeam (it arcs), 0 facing away (it turns on the spot)."""
    return 0.5 + 0.5 * np.cos(beta)


def aligned_law(rho: np.ndarray, beta: np.ndarray, height_m: float, gains: Gains,
                parked: np.ndarray | None = None, band_m: float | None = None,
                judged: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The forward law with the speed aligned to the goal:
    ``v = min(v_max, kv d rho) (1 + cos beta) / 2``, ``omega = -kw beta`` (unsaturated omega; v
    already within ``v_max``); returns ``(v, omega, at_goal)``.

    A robot facing away from its goal turns on the spot instead of driving away at full speed
    while it turns (the plain law's ``v = kv d rho`` does, which costs time and sweeps through
    its neighbours); with the goal abeam it still drives on at half speed, so a robot beside a
    neighbour arcs past it instead of standing there trying to turn through it (measured: the
    ``cos+`` profile stalled crowds that way). With ``c(b) = (1 + cos b) / 2`` the heading
    error obeys ``beta' = -kw beta + kv c(beta) sin(beta)``, still -> 0 from every heading when
    ``kw > kv`` (``|c(b) sin b| <= |b|``), after which ``rho' = -kv rho`` as before.

    ``at_goal``: inside the dead-band (``band_m``, default ``goal_deadband_m``; twice it for
    robots ``parked`` last tick), judged on ``judged`` (default ``rho``: the controller passes a
    low-passed error for parked robots); there v = omega = 0.
    """
    band = (gains.goal_deadband_m if band_m is None else band_m) / height_m
    d = rho if judged is None else judged
    at_goal = d < (band if parked is None else np.where(parked, 2.0 * band, band))
    v = np.minimum((gains.k_v * height_m) * rho, gains.v_max)
    v *= alignment(beta)
    omega = (-gains.k_omega) * beta
    v[at_goal] = 0.0
    omega[at_goal] = 0.0
    return v, omega, at_goal


def heading_from_motion(p_prev: np.ndarray, p_now: np.ndarray, min_step: float) -> np.ndarray:
    """Image heading ``arg(p_now - p_prev)`` from the incremental image motion (Sec. III-A's
    ``phi_m = atan2(-dx, dy)``, which is the same direction in the plan frame).

    NaN where the robot moved less than ``min_step`` (image units) or a position is missing:
    the heading is then unknown and the controller probes (drives straight, slowly) until the
    robot has moved enough to show it. The image motion includes the camera's own; pass
    ``p_prev`` already mapped into the current image when that motion is known.
    """
    d = p_now - p_prev
    h = np.angle(d)
    h[~(np.abs(d) >= min_step)] = np.nan
    return h
