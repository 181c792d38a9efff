"""One controller tick: detections + target image -> (v, omega) for every robot (Fig. 2).

Pure and deterministic: the caller hands in the frame's detections, the camera height and the
time step; the controller keeps only what the method itself needs between frames (the last
heading estimates when headings come from image motion). No I/O, no clock, no logging.

Robots are indexed 0..N-1 in the order of the target; a robot not detected this frame has a
NaN row. Every robot the law cannot command gets v = omega = 0 and a :class:`Hold` reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from .avoidance import AvoidanceParams, ImageAvoidance, gyroscopic_steering
from .control import Gains, control_law, goal_offset, heading_from_motion
from .homography import as_complex, as_real, desired_similarity_c, fit_similarity_c, goal_points_c, similarity_matrix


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
    goals_c: np.ndarray  # (N,) complex p^d in the current image (NaN where undefined)
    omega_ca: np.ndarray  # (N,) avoidance share of omega (before saturation)
    rho: np.ndarray  # (N,) image distance to the goal, rho_m of eq. (11) (NaN where undefined)
    similarity: tuple[complex, complex]  # fitted H_nonrigid as (A, t); NaN when undefined
    desired: tuple[complex, complex]  # H^d as (A_d, t_d)
    scale: float  # s of eq. (7); NaN when H is undefined
    used: int  # robots in the fit
    height_m: float  # camera height of the frame

    @property
    def rho_m(self) -> np.ndarray:
        """(N,) ground distance to the goal in metres (NaN where undefined)."""
        return self.rho * self.height_m

    @property
    def H(self) -> np.ndarray | None:
        """The fitted H_nonrigid (3x3, current -> target image), None when undefined."""
        A, t = self.similarity
        return None if A != A else similarity_matrix(A, t)

    @property
    def Hd(self) -> np.ndarray | None:
        """The desired homography H^d (3x3), None when undefined."""
        A, t = self.desired
        return None if A != A else similarity_matrix(A, t)

    @property
    def goals(self) -> np.ndarray:
        """Goals p^d as (N, 2) image points."""
        return as_real(self.goals_c)

    @property
    def reasons(self) -> list[str]:
        return [REASONS[Hold(c)] for c in self.status]


_NAN_PAIR: tuple[complex, complex] = (complex("nan"), complex("nan"))


class FormationController:
    """Holds the target image and the parameters; :meth:`tick` runs one frame.

    ``target`` (N, 2) is in calibrated image coordinates as photographed from ``target_height_m``
    (NaN rows: robot absent from the target). Each tick rescales it by
    ``target_height_m / height_m``, so a target image taken at another altitude still asks for
    the formation at its true size (pitfall 3: eq. (7)'s s would otherwise absorb the change).
    """

    def __init__(self, target: np.ndarray, target_height_m: float, params: ControllerParams | None = None):
        target = np.asarray(target, dtype=float)
        if target.ndim != 2 or target.shape[1] != 2:
            raise ValueError(f"target must have shape (N, 2), got {target.shape}")
        if not target_height_m > 0:
            raise ValueError(f"target_height_m must be > 0, got {target_height_m}")
        self.target = target
        self.target_height_m = float(target_height_m)
        self.params = params or ControllerParams()
        if self.params.heading not in ("measured", "motion"):
            raise ValueError(f"heading must be 'measured' or 'motion', got {self.params.heading!r}")
        self.n = target.shape[0]
        self.in_target = np.isfinite(target).all(axis=1)
        self._all_in_target = bool(self.in_target.all())
        self._target_c = as_complex(np.where(self.in_target[:, None], target, np.nan))
        # Last heading estimate (image angle) and where it was taken, for motion-based headings.
        self._heading = np.full(self.n, np.nan)
        self._turn: tuple | None = None
        self._parked = np.zeros(self.n, dtype=bool)  # stopped at the goal last tick
        self._anchor = np.full(self.n, np.nan, dtype=complex)
        self._scaled_for: float | None = None
        self._target_scaled = self._target_c
        self._target_mean: complex | None = None
        self._avoid_for: float | None = None
        self._avoid_image: ImageAvoidance | None = None

    def target_at(self, height_m: float) -> np.ndarray:
        """The target (complex image points) as it would look from ``height_m``."""
        if height_m != self._scaled_for:
            self._target_scaled = self._target_c * (self.target_height_m / height_m)
            self._target_mean = complex(self._target_scaled.mean()) if self._all_in_target else None
            self._scaled_for = height_m
        return self._target_scaled

    def _avoidance_at(self, height_m: float) -> ImageAvoidance:
        if height_m != self._avoid_for:
            self._avoid_image = self.params.avoidance.in_image_units(height_m)
            self._avoid_for = height_m
        return self._avoid_image

    def _held(self, status: np.ndarray, used: int, height_m: float) -> TickResult:
        n = self.n
        return TickResult(np.zeros(n), np.zeros(n), status, np.full(n, np.nan, dtype=complex), np.zeros(n),
                          np.full(n, np.nan), _NAN_PAIR, _NAN_PAIR, float("nan"), used, height_m)

    def tick(self, points: np.ndarray, height_m: float, heading_img: np.ndarray | None = None,
             dt: float = 0.0, frame_motion: tuple[complex, complex] | None = None) -> TickResult:
        """One frame. ``points`` (N, 2) calibrated image points (NaN: not detected);
        ``heading_img`` (N,) image-frame headings (NaN: not measured) or None; ``height_m`` the
        camera height above the robots' plane; ``dt`` seconds since the previous tick (used to
        dead-reckon motion-estimated headings by the commanded turn rate).

        ``frame_motion`` ``(A, t)``: where the camera's own motion since the previous frame moved
        the image, ``p_now = A p_prev + t`` (complex), when the drone's pose tells it. Headings
        estimated from image motion need it whenever the camera turns or moves about as fast as
        the robots; the law itself never does (it is invariant to the camera's planar pose)."""
        n = self.n
        if frame_motion is not None:
            A_f, t_f = frame_motion
            self._anchor = A_f * self._anchor + t_f
            self._heading = self._heading + np.angle(A_f)  # image headings turn with the image
        p = np.ascontiguousarray(points, dtype=np.float64)
        if p.shape != (n, 2):
            raise ValueError(f"points must have shape ({n}, 2), got {p.shape}")
        if not height_m > 0:
            raise ValueError(f"height_m must be > 0, got {height_m}")
        z_all = p.view(np.complex128).reshape(n)
        target = self.target_at(height_m)
        # Fast path: every robot detected and in the target (one reduction tells).
        total = z_all.sum()
        all_usable = self._all_in_target and math.isfinite(total.real) and math.isfinite(total.imag)
        if all_usable:
            idx = None
            z, w = z_all, target
        else:
            detected = np.isfinite(z_all)
            usable = detected & self.in_target
            status = np.full(n, Hold.NOT_DETECTED, dtype=np.int8)
            status[detected & ~self.in_target] = Hold.NOT_IN_TARGET
            idx = np.flatnonzero(usable)
            z, w = z_all[idx], target[idx]
        m = z.shape[0]
        z_mean = complex(total) / m if idx is None else None
        w_mean = self._target_mean if idx is None else None
        if m < 2 or (A := fit_similarity_c(z, w, z_mean, w_mean))[0] != A[0]:
            reason = Hold.TOO_FEW if m < 2 else Hold.DEGENERATE
            if idx is None:
                status = np.full(n, reason, dtype=np.int8)
            else:
                status[idx] = reason
            return self._held(status, m, height_m)
        A, t, _ = A
        Ad, td, s = desired_similarity_c(A, t, z_mean if idx is None else complex(z.sum()) / m)
        goals_all = goal_points_c(Ad, td, target)  # NaN for robots absent from the target
        goals = goals_all if idx is None else goals_all[idx]

        if heading_img is not None and np.shape(heading_img) != (n,):
            raise ValueError(f"heading_img must have shape ({n},), got {np.shape(heading_img)}")
        heading, all_known = self._headings(z, heading_img, idx, height_m)
        u_conj = np.exp(-1j * heading)
        rho, beta = goal_offset(z, goals, heading, u_conj)
        if not all_known:
            unknown = np.isnan(heading)
            rho[unknown] = np.abs(goals[unknown] - z[unknown])
            beta[unknown] = 0.0
        gains = self.params.gains
        v, omega = control_law(rho, beta, height_m, gains, self._parked if idx is None else self._parked[idx])
        parked = v <= 0.0
        code = parked.view(np.int8)  # Hold.ACTIVE = 0, Hold.AT_GOAL = 1
        if not all_known:
            # Heading unknown: drive straight and slowly so the motion reveals it.
            np.minimum(v, self.params.probe_speed, out=v, where=unknown)
            code = code.copy()  # not a view of parked any more
            code[unknown & (v > 0.0)] = Hold.PROBING

        if self.params.avoidance.enabled:
            omega_ca, v_scale = gyroscopic_steering(z, heading, self._avoidance_at(height_m), u_conj, all_known)
            omega += omega_ca
            v *= v_scale
        else:
            omega_ca = np.zeros(m)
        # v >= 0 by construction (forward law, brake scale in [0, 1]): only the upper limit binds.
        np.minimum(v, gains.v_max, out=v)
        np.minimum(omega, gains.omega_max, out=omega)
        np.maximum(omega, -gains.omega_max, out=omega)
        self._turn = (omega, dt, idx)  # dead-reckoning of stored headings, applied when needed
        if idx is None:
            self._parked = parked
        else:
            self._parked = np.zeros(n, dtype=bool)
            self._parked[idx] = parked
        if idx is None:
            return TickResult(v, omega, code, goals_all, omega_ca, rho, (A, t), (Ad, td), s, m, height_m)
        status[idx] = code
        v_full, w_full, ca_full = np.zeros(n), np.zeros(n), np.zeros(n)
        rho_full = np.full(n, np.nan)
        v_full[idx], w_full[idx], ca_full[idx], rho_full[idx] = v, omega, omega_ca, rho
        return TickResult(v_full, w_full, status, goals_all, ca_full, rho_full, (A, t), (Ad, td), s, m, height_m)

    def _headings(self, z: np.ndarray, heading_img: np.ndarray | None, idx, height_m: float) -> tuple[np.ndarray, bool]:
        """Image heading of each usable robot: measured where the detector gave one, else the
        motion estimate (NaN until the robot has moved ``motion_min_step_m``); and whether all
        are known."""
        sel = slice(None) if idx is None else idx
        if self.params.heading == "measured" and heading_img is not None:
            h = np.asarray(heading_img, dtype=np.float64)
            if idx is not None:
                h = h[idx]
            if math.isfinite(h.sum()):
                # Remember them (copies: the caller may reuse its buffers) for a later frame
                # that lacks some.
                if idx is None:
                    self._heading = h.copy()
                    self._anchor = z.copy()
                else:
                    self._apply_turn()  # robots not seen now keep their dead-reckoned heading
                    self._heading[idx] = h
                    self._anchor[idx] = z
                self._turn = None
                return h, True
            seen = np.isfinite(h)
        else:
            h = np.full(z.shape[0], np.nan)
            seen = np.zeros(z.shape[0], dtype=bool)
        self._apply_turn()
        est = self._motion_update(z, sel, height_m)
        h = np.where(seen, h, est)
        self._heading[sel] = h
        if seen.any():
            anchor = self._anchor[sel]
            anchor[seen] = z[seen]
            self._anchor[sel] = anchor
        return h, bool(np.isfinite(h).all())

    def _motion_update(self, z: np.ndarray, sel, height_m: float) -> np.ndarray:
        """Heading from the displacement since a per-robot anchor (``heading_from_motion``),
        refreshed once it exceeds the minimum step: slow robots still accumulate a measurable
        step, and between fixes the last estimate is dead-reckoned by the commanded turn rate.
        The image motion includes the camera's; it matters little while the robot drives
        faster than the image drifts, and marker headings (``heading = "measured"``) avoid it."""
        anchor = self._anchor[sel]
        fix = heading_from_motion(anchor, z, self.params.motion_min_step_m / height_m)
        moved = ~np.isnan(fix)
        h = self._heading[sel]
        h = np.where(moved, fix, h)
        renew = moved | np.isnan(anchor)
        anchor[renew] = z[renew]
        self._anchor[sel] = anchor
        return h

    def _apply_turn(self) -> None:
        """Dead-reckon the stored headings by the last commanded turn rate (lazily, only when a
        frame lacks headings). World counter-clockwise is clockwise in the mirrored image."""
        if self._turn is None:
            return
        omega, dt, idx = self._turn
        self._turn = None
        if dt > 0.0:
            if idx is None:
                self._heading = self._heading - omega * dt
            else:
                self._heading[idx] -= omega * dt
