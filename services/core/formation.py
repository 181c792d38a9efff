"""One controller tick: detections + target image -> (v, omega) for every robot (Fig. 2).

Pure and deterministic: the caller hands in the frame's detections, the camera height and the
time step; the controller keeps only what the method itself needs between frames (the last
heading estimates when headings come from image motion). No I/O, no clock, no logging.

Robots are indexed 0..N-1 in the order of the target; a robot not detected this frame has a
NaN row. Every robot the law cannot command gets v = omega = 0 and a :class:`Hold` reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from .avoidance import AvoidanceParams, gyroscopic_steering
from .control import Gains, control_law, polar_errors, saturate
from .frames import image_heading_to_plan, image_to_plan
from .homography import desired_homography, fit_similarity, goal_points


class Hold(IntEnum):
    """Why a robot got the command it got (0 and the probing/at-goal states are not faults)."""

    ACTIVE = 0
    AT_GOAL = 1
    PROBING = 2
    NOT_DETECTED = 3
    NOT_IN_TARGET = 4
    TOO_FEW = 5
    DEGENERATE = 6


REASONS: dict[Hold, str] = {
    Hold.ACTIVE: "commanded by the homography control law",
    Hold.AT_GOAL: "within the goal dead-band: stopped",
    Hold.PROBING: "heading unknown: driving straight at probe speed until its motion shows it",
    Hold.NOT_DETECTED: "no finite detection this frame: held at zero",
    Hold.NOT_IN_TARGET: "robot absent from the target: held at zero",
    Hold.TOO_FEW: "fewer than two robots visible and in the target: homography undefined, held",
    Hold.DEGENERATE: "visible robots coincide in the image: homography undefined, held",
}


@dataclass(frozen=True)
class ControllerParams:
    """Everything the tick needs besides the frame. ``heading``: ``"measured"`` uses the
    detector's heading and falls back to image motion when a frame has none; ``"motion"``
    always estimates it from image motion. ``motion_min_step_m``: ground distance a robot must
    cover before its motion gives a heading; ``probe_speed``: m/s while the heading is unknown."""

    gains: Gains = field(default_factory=Gains)
    avoidance: AvoidanceParams = field(default_factory=AvoidanceParams)
    heading: str = "measured"
    motion_min_step_m: float = 0.05
    probe_speed: float = 0.1


@dataclass(slots=True)
class TickResult:
    """Commands and everything telemetry wants from one tick; arrays have one row per robot."""

    v: np.ndarray  # (N,) m/s, saturated
    omega: np.ndarray  # (N,) rad/s, saturated, avoidance included
    status: np.ndarray  # (N,) int8 Hold codes
    goals: np.ndarray  # (N, 2) p^d in the current image (NaN where undefined)
    omega_ca: np.ndarray  # (N,) avoidance share of omega (before saturation)
    rho_m: np.ndarray  # (N,) ground distance to goal in metres (NaN where undefined)
    H: np.ndarray | None  # fitted H_nonrigid, current -> target image
    Hd: np.ndarray | None  # desired homography
    scale: float  # s of eq. (7); NaN when H is undefined
    used: int  # robots in the fit

    @property
    def reasons(self) -> list[str]:
        return [REASONS[Hold(c)] for c in self.status]


class FormationController:
    """Holds the target image and the parameters; :meth:`tick` runs one frame.

    ``target`` (N, 2) is in calibrated image coordinates as photographed from ``target_height_m``
    (NaN rows: robot absent from the target). Each tick rescales it by
    ``target_height_m / height_m``, so a target image taken at another altitude still asks for
    the formation at its true size (pitfall 3: eq. (7)'s s would otherwise absorb the change).
    """

    def __init__(self, target: np.ndarray, target_height_m: float, params: ControllerParams | None = None):
        self.target = np.asarray(target, dtype=float)
        if self.target.ndim != 2 or self.target.shape[1] != 2:
            raise ValueError(f"target must have shape (N, 2), got {self.target.shape}")
        if not target_height_m > 0:
            raise ValueError(f"target_height_m must be > 0, got {target_height_m}")
        self.target_height_m = float(target_height_m)
        self.params = params or ControllerParams()
        self.n = self.target.shape[0]
        self.in_target = np.isfinite(self.target).all(axis=1)
        # Motion-based heading state, plan frame: last estimate and where it was taken.
        self._phi = np.full(self.n, np.nan)
        self._anchor = np.full((self.n, 2), np.nan)
        self._scaled_for: float | None = None
        self._target_scaled = self.target

    def _target_at(self, height_m: float) -> np.ndarray:
        if height_m != self._scaled_for:
            self._target_scaled = self.target * (self.target_height_m / height_m)
            self._scaled_for = height_m
        return self._target_scaled

    def _held(self, status: np.ndarray, H=None, Hd=None, scale=np.nan, used=0, goals=None) -> TickResult:
        n = self.n
        return TickResult(np.zeros(n), np.zeros(n), status, goals if goals is not None else np.full((n, 2), np.nan),
                          np.zeros(n), np.full(n, np.nan), H, Hd, scale, used)

    def tick(self, points: np.ndarray, height_m: float, heading_img: np.ndarray | None = None,
             dt: float = 0.0) -> TickResult:
        """One frame. ``points`` (N, 2) calibrated image points (NaN: not detected);
        ``heading_img`` (N,) image-frame headings (NaN: not measured) or None; ``height_m`` the
        camera height above the robots' plane; ``dt`` seconds since the previous tick (used to
        propagate motion-estimated headings by the commanded turn rate)."""
        n = self.n
        p = np.asarray(points, dtype=float)
        if p.shape != (n, 2):
            raise ValueError(f"points must have shape ({n}, 2), got {p.shape}")
        if not height_m > 0:
            raise ValueError(f"height_m must be > 0, got {height_m}")
        detected = np.isfinite(p).all(axis=1)
        usable = detected & self.in_target
        status = np.full(n, Hold.NOT_DETECTED, dtype=np.int8)
        status[detected & ~self.in_target] = Hold.NOT_IN_TARGET
        all_usable = bool(usable.all())
        idx = None if all_usable else np.flatnonzero(usable)
        target = self._target_at(height_m)
        pu = p if all_usable else p[idx]
        tu = target if all_usable else target[idx]
        m = pu.shape[0]
        if m < 2:
            status[usable] = Hold.TOO_FEW
            return self._held(status, used=m)
        H, _ = fit_similarity(pu, tu)
        if H is None:
            status[usable] = Hold.DEGENERATE
            return self._held(status, used=m)
        Hd, s = desired_homography(H, center=pu.sum(axis=0) / m)
        goals = np.full((n, 2), np.nan)
        goals[self.in_target] = goal_points(Hd, target[self.in_target])

        q = image_to_plan(pu)
        q_goal = image_to_plan(goals if all_usable else goals[idx])
        phi = self._headings(q, heading_img, idx, height_m)
        rho, _, alpha = polar_errors(q, q_goal, phi)
        gains = self.params.gains
        v, omega = control_law(rho, alpha, height_m, gains)
        code = np.where(v > 0.0, Hold.ACTIVE, Hold.AT_GOAL).astype(np.int8)
        unknown = np.isnan(phi)
        if unknown.any():
            v[unknown] = np.minimum(v[unknown], self.params.probe_speed)
            omega[unknown] = 0.0
            code[unknown & (v > 0.0)] = Hold.PROBING

        omega_ca = np.zeros(m)
        av = self.params.avoidance
        if av.enabled:
            omega_ca, v_scale = gyroscopic_steering(q, phi, av.in_image_units(height_m))
            omega += omega_ca
            v *= v_scale
        saturate(v, omega, gains)
        self._propagate(omega, dt, idx)

        if all_usable:
            status = code
            rho_full, ca_full, v_full, w_full = rho * height_m, omega_ca, v, omega
        else:
            status[idx] = code
            v_full, w_full, ca_full = np.zeros(n), np.zeros(n), np.zeros(n)
            rho_full = np.full(n, np.nan)
            v_full[idx], w_full[idx], ca_full[idx], rho_full[idx] = v, omega, omega_ca, rho * height_m
        return TickResult(v_full, w_full, status, goals, ca_full, rho_full, H, Hd, s, m)

    def _headings(self, q: np.ndarray, heading_img: np.ndarray | None, idx, height_m: float) -> np.ndarray:
        """Plan-frame heading of each usable robot: measured where the detector gave one, else
        the motion estimate (NaN until the robot has moved ``motion_min_step_m``)."""
        sel = slice(None) if idx is None else idx
        if self.params.heading == "measured" and heading_img is not None:
            h = np.asarray(heading_img, dtype=float)
            phi = image_heading_to_plan(h if idx is None else h[idx])
            seen = ~np.isnan(phi)
            if seen.all():
                # Remember it: a later frame without a heading starts from here.
                self._phi[sel] = phi
                self._anchor[sel] = q
                return phi
        else:
            phi = np.full(q.shape[0], np.nan)
            seen = np.zeros(q.shape[0], dtype=bool)
        est = self._motion_update(q, sel, height_m)
        phi = np.where(seen, phi, est)
        self._phi[sel] = phi
        if seen.any():
            anchor = self._anchor[sel]
            anchor[seen] = q[seen]
            self._anchor[sel] = anchor
        return phi

    def _motion_update(self, q: np.ndarray, sel, height_m: float) -> np.ndarray:
        """Heading ``atan2(-dqx, dqy)`` (Sec. III-A) from the displacement since a per-robot
        anchor, refreshed once it exceeds the minimum step: slow robots still accumulate a
        measurable step, and between fixes the last estimate is dead-reckoned by the commanded
        turn rate. The image motion includes the camera's; it averages out as the robot drives,
        and marker headings (``heading = "measured"``) avoid the issue altogether."""
        anchor = self._anchor[sel]
        d = q - anchor
        min_step = self.params.motion_min_step_m / height_m
        moved = np.einsum("ij,ij->i", d, d) >= min_step * min_step  # False where no anchor yet
        fresh = np.isnan(anchor[:, 0])
        phi = self._phi[sel]
        phi[moved] = np.arctan2(-d[moved, 0], d[moved, 1])
        anchor[moved | fresh] = q[moved | fresh]
        self._anchor[sel] = anchor
        return phi

    def _propagate(self, omega: np.ndarray, dt: float, idx) -> None:
        """Dead-reckon the stored headings by the commanded turn rate until the next fix."""
        if dt > 0.0:
            if idx is None:
                self._phi += omega * dt
            else:
                self._phi[idx] += omega * dt
