"""One controller tick: detections + target image -> (v, omega) for every robot (Fig. 2).

Pure and deterministic: the caller hands in the frame's detections, the camera height and the
time step; the controller keeps only what the method itself needs between frames (the last
heading estimates when headings come from image motion). No I/O, no clock, no logging.

Robots are indexed 0..N-1 in the order of the target; a robot not detected this frame has a
NaN row. Every robot the law cannot command gets v = omega = 0 and a :class:`Hold` reason.
"""

from __future__ import annotations

import cmath
import math
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from .avoidance import AvoidanceParams, ImageAvoidance, gyroscopic_steering
from .control import Gains, aligned_law, alignment, control_law, goal_offset, heading_from_motion
from .safety import (KERNEL_MIN_ROBOTS, Limits, SafetyParams, barrier_filter, compiled_kernel, frame_gamma,
                     neighbours_of, oncoming_turns, saturate, turns_around_standing)
from .frames import wrap_angle
from .homography import (as_complex, as_real, desired_similarity_c, fit_similarity_c, fit_similarity_known_steps,
                         goal_points_c, shift_into_box, similarity_matrix)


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
class DeadlockParams:
    """When the safety filter holds a robot that wants to move (its speed below ``slow`` of the
    nominal one) for ``after_s``, its aim is turned to the right of its goal, up to
    ``max_deg``, at ``rate_dps``; the detour unwinds at the same rate once it moves again. All
    robots detouring to the same side turns a jam into a roundabout (the rule of the road).
    A held robot also gains right of way (``priority_per_s``): its neighbours take a larger
    share of their common barrier constraints, so robots parked in its way make room. The right
    of way also grows with the way left to go (``distance_priority``: the power of ``(0.2 s +
    d) / s``, ``s`` the safety distance, ``d`` the ground distance to the goal): the last robot
    to arrive decides when the formation is reached, so it is the one others give way to. Robots
    held against each other (three in a triangle lock every motion the barrier allows) break the
    tie: after ``yield_after_s`` every one of them but the one with the farthest to go (lowest
    id on a tie) backs straight off for ``yield_s``, and the one left drives through.

    Before any of that, a robot turns clear of robots coming the other way that it would meet
    within ``anticipate_s`` (:func:`.safety.oncoming_turns`: apart, to the right when dead on):
    head-on encounters are symmetric, and the barrier alone stops both. And it aims past robots
    standing in its straight path (``pass_standing``; :func:`.safety.turns_around_standing`:
    on a tangent to their barrier discs, the right side by default), which the barrier alone
    only slides it along.

    Held is also a robot the filter has constrained for ``stall_s`` while letting it drive at
    half its nominal speed or more, farther than two safety distances from its goal, without
    that distance falling by a tenth of the safety distance: robots can slide along each other
    for ever, their goals (placed on the crowd) sliding with them. Four robots crossing at a
    crossroads did that for 25 s, the whole group drifting 18 m across the view."""

    enabled: bool = True
    slow: float = 0.3
    after_s: float = 0.4
    max_deg: float = 80.0
    rate_dps: float = 120.0
    priority_per_s: float = 2.0  # right of way gained per second held
    distance_priority: float = 2.0  # ...times ((0.2 s + way left) / s) to this power (0: off)
    yield_after_s: float = 1.5  # held this long beside another held robot: one of them backs off...
    yield_s: float = 1.0  # ...for this long...
    yield_speed: float = 0.5  # ...at this share of v_max
    stall_s: float = 3.0  # constrained this long without getting 10 % of s closer: held too
    anticipate_s: float = 2.0  # turn clear of robots coming the other way this far ahead (s; 0: off)
    head_on_cos: float = 0.7  # ...counted as oncoming within acos(this) of opposite (45 deg)
    pass_standing: bool = True  # aim past robots standing in the way on a tangent...
    pass_horizon_s: float = 1.0  # ...those within this many seconds at v_max (beyond the barrier radius)


@dataclass(frozen=True)
class ControllerParams:
    """Everything the tick needs besides the frame. ``heading``: ``"measured"`` uses the
    detector's heading and falls back to image motion when a frame has none; ``"motion"``
    always estimates it from image motion. ``motion_min_step_m``: ground distance a robot must
    cover before its motion gives a heading; ``probe_speed``: m/s while the heading is unknown.

    ``method``: ``"cbf"`` (the aligned law, a barrier-certificate safety filter and deadlock
    detours: :mod:`.safety`) or ``"gyroscopic"`` (the paper's law and eqs. 14-16 as before, for
    Figs. 5-6). ``limits``: what the robots can do (speed, turn rate, wheels): commands are
    scaled into them with their curvature kept. ``noise_band``: the goal dead-band is at least
    this many times the measured position noise (metres at the current height)."""

    gains: Gains = field(default_factory=Gains)
    avoidance: AvoidanceParams = field(default_factory=AvoidanceParams)
    heading: str = "measured"
    motion_min_step_m: float = 0.05
    probe_speed: float = 0.1
    method: str = "cbf"
    safety: SafetyParams = field(default_factory=SafetyParams)
    deadlock: DeadlockParams = field(default_factory=DeadlockParams)
    limits: Limits | None = None  # default: the gains' v_max and omega_max, no wheel model
    noise_band: float = 3.0
    settle_s: float = 0.3  # time constant of the goal error a parked robot is judged by
    obstacle_s: float = math.inf  # a robot not seen stays an obstacle at its last place this long
    assignment: str = "fixed"  # or "optimal": robots are interchangeable (:mod:`.assignment`)
    assign_every: int = 10  # frames between re-solving the assignment
    reverse: bool = True  # cbf: drive backwards to a goal behind (a differential drive can)
    spread: bool = True  # cbf, fixed ids: a dense target with goals inside it is approached spread out
    goals_in_view: bool = True  # translate the placement so every goal lies inside the image...
    view_margin: float = 0.03  # ...this share of its shorter side from the border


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


# A robot drives backwards once its goal is this far (rad) beyond abeam, forwards again this far
# inside it.
REVERSE_HYSTERESIS: float = math.radians(15.0)
# Turns of the target tried when it fits the view only turned (half a degree apart).
FIT_TURNS: int = 720
# Parked robots it takes to fit the image's own motion on them rather than on everyone.
MOTION_MIN_STILL: int = 3
MOTION_MIN_FIT: int = 5  # robots seen in two frames for the image's motion and the sighting noise
NOISE_SPARE_ROWS: int = 6  # the sighting noise only from image-motion fits with this many rows beyond the four unknowns
NOISE_TRACK_S: float = 1.0  # the sighting noise is averaged over about this long
HEADING_STEP_SIGMAS: float = 10.0  # a heading from motion needs a step of this many sighting sigmas (~8 deg)...
NOISE_KNOWN_FITS: int = 10  # frame pairs before the sighting noise is trusted
ROUGH_STEP_SIGMAS: float = 4.0  # ...a first, rough one this many (~20 deg): the robot drives at probe speed till then
# A spread target contracts with its outermost goal at this share of v_max: the robots follow
# their goals near full speed, and the rest leaves room to steer (at 0.5 crowd50_grid spent
# 6 s of its 33 contracting; 3.4 s at 0.9).
CONTRACT_SPEED: float = 0.9
# A target with no goal inside its hull is spread when its pitch is below this many barrier
# radii D, to this many (see FormationController._spread_plan).
HULL_SPREAD_BELOW: float = 1.15
HULL_SPREAD_TO: float = 1.25
# The image's own velocity the view's walls are given is low-passed over this long (s).
DRIFT_WINDOW_S: float = 0.3
HEADING_PAD_SIGMAS: float = 2.0  # headings from motion: the filter's radius allows this many sigmas of error
PUSH_WINDOW_S: float = 1.0  # a robot moved uncommanded (pushed) is one seen to move within this
CARRY_TURN_RPS: float = 1.0  # the image's own motion is assumed to turn by up to this (its low-pass)

_NAN_PAIR: tuple[complex, complex] = (complex("nan"), complex("nan"))


def _inside_hull(corners: np.ndarray, z: np.ndarray, depth: float) -> np.ndarray:
    """Which finite points ``z`` (complex) lie more than ``depth`` inside the convex hull of the
    finite ``corners`` (complex); none when those span no area."""
    from scipy.spatial import ConvexHull, QhullError

    c = corners[np.isfinite(corners)]
    out = np.zeros(z.shape[0], dtype=bool)
    ok = np.isfinite(z)
    try:
        hull = ConvexHull(np.column_stack([c.real, c.imag]))
    except (QhullError, ValueError):
        return out
    pts = np.column_stack([z[ok].real, z[ok].imag])
    out[ok] = (pts @ hull.equations[:, :2].T + hull.equations[:, 2] < -depth).all(axis=1)
    return out


def _summed(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
    """``a + b`` where either may be None (absent)."""
    return b if a is None else (a if b is None else a + b)


def _low_passed_rate(motion: tuple[complex, complex], dt: float, last: tuple[complex, complex] | None,
                     age_s: float, window_s: float = DRIFT_WINDOW_S) -> tuple[complex, complex] | None:
    """A frame's image motion ``(A, t)`` over ``dt`` as a rate ``((A - 1) / dt, t / dt)`` (image
    units a second, at unit lever), low-passed over ``window_s`` into ``last`` (``age_s`` old;
    started again after a gap of DRIFT_WINDOW_S or the window); None when the rate is not finite."""
    A, t = motion
    rate = ((A - 1.0) / dt, t / dt)
    if not (cmath.isfinite(rate[0]) and cmath.isfinite(rate[1])):
        return None
    k = min(1.0, dt / window_s) if window_s > 0 else 1.0
    A_r, t_r = rate if last is None or age_s > max(window_s, DRIFT_WINDOW_S) else last
    return A_r + k * (rate[0] - A_r), t_r + k * (rate[1] - t_r)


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
        # The motion commanded since each anchor, turned to the robot's present heading: the
        # displacement since the anchor is exp(i heading) times this (image units).
        self._arc = np.zeros(self.n, dtype=complex)
        self._anchored_at = np.zeros(self.n)  # frame clock when each anchor was set
        self._from_motion = False  # this frame's headings come from image motion
        self._rough = np.zeros(self.n, dtype=bool)  # heading from a short (rough) step: drive at probe speed
        self._arc_dt = 0.0  # this frame's dt, for _motion_update...
        self._arc_scale = 1.0  # ...and the image's zoom since the last frame...
        self._carried = False  # ...and whether the image's own motion was known (taken out of the anchors)
        self._scaled_for: float | None = None
        self._target_scaled = self._target_c
        self._target_mean: complex | None = None
        self._avoid_for: float | None = None
        self._avoid_image: ImageAvoidance | None = None
        # The cbf method's memory: goal error a parked robot is judged by, the noise it shows,
        # how long each robot has been held by the filter and its detour, last places seen.
        self._err_filt = np.full(self.n, np.nan, dtype=complex)
        self._noise_var = 0.0  # per-axis position noise, image units^2
        self._z_prev = np.full(self.n, np.nan, dtype=complex)
        self._z_last = np.full(self.n, np.nan, dtype=complex)  # every robot's point last frame (NaN: not seen)
        self._carry_rate: tuple[complex, complex] | None = None  # the image's motion per second, low-passed...
        self._carry_at = 0.0  # ...as of this frame clock
        self._sighting_fits = 0
        self._sighting_var = 0.0  # per-axis variance of one sighting, from frame-to-frame residuals (image units^2)
        self._still = np.zeros(self.n, dtype=bool)  # commanded exactly zero last frame
        self._untracked: np.ndarray | None = None  # this frame's sightings of robots with no track (complex)
        self._cmd = None  # last frame's (v, omega, heading, height, idx, period): _commanded_motion
        self._frame_motion = None
        self._cmd_heading, self._cmd_height = np.zeros(self.n), 1.0
        self._fit_extent = None  # (angles, x extent, y extent) of the target turned, unit height
        self._drift_rate: tuple[complex, complex] | None = None  # the image's own motion per second, low-passed...
        self._drift_at = 0.0  # ...as of this frame clock
        self._stuck_s = np.zeros(self.n)
        self._detour = np.zeros(self.n)
        self._neighbours = None  # the compiled filter's candidate lists, kept across ticks
        self._seen_at = np.full(self.n, np.nan, dtype=complex)
        self._seen_age = np.full(self.n, np.inf)
        self.filtered = 0  # robots whose command the safety filter changed last tick
        self.fits_view = True  # the placed target fitted inside the view (goals_in_view) last tick
        self._view: tuple[float, float, float, float] | None = None  # this frame's, when respected
        self.goal_band_m = self.params.gains.goal_deadband_m  # the dead-band in use (cbf method)
        self._dir = np.ones(self.n)  # +1 forwards, -1 backwards (cbf method)
        self._yield_s = np.zeros(self.n)  # seconds left backing off to break a lock
        self._room_s = np.zeros(self.n)  # seconds left stepping out of a held robot's path
        self._room_dir = np.zeros(self.n, dtype=complex)  # ...in this image direction
        self._best_m = np.full(self.n, np.inf)  # the closest each robot has come to its goal (m)...
        self._stall_s = np.zeros(self.n)  # ...and how long it has been constrained since
        # Commands sent, as look-ahead point speeds (m/s) stamped on the frame clock: while a
        # frame travels to the robots they keep moving under these (see ``latency_s``).
        self._clock = 0.0
        self._sent: deque[tuple[float, np.ndarray]] = deque(maxlen=32)
        self._latency_s = 0.0
        self._period_s = 0.0  # frame period, smoothed upwards: how long a command is held
        if self.params.assignment not in ("fixed", "optimal"):
            raise ValueError(f"assignment must be 'fixed' or 'optimal', got {self.params.assignment!r}")
        self._assign = self.params.assignment == "optimal" and self._all_in_target
        self._target_named = self._target_c  # the target in its own order
        self._spread_if_inside = False  # a hull-only target: spread only round robots inside it (first frame)
        self._spread, self._spread_pitch_m, self._spread_rate = self._spread_plan()
        self.perm = np.arange(self.n)  # robot i takes target point perm[i]
        self._frames = 0

    def _spread_plan(self) -> tuple[float, float, float]:
        """How far a dense target is spread at first: ``(scale, pitch_m, contraction per s)``.

        A goal inside the shape (not on its convex hull) can only be reached between the goals
        around it, and once those are taken a robot fits between two parked ones only if they
        stand at least ``2 D`` apart (``D`` the barrier radius of look-ahead points): at a grid
        pitch of 1.8 safety radii no robot can. So a target with interior goals packed closer
        than that is first placed scaled about its centroid until its pitch is ``2.1 D``; once
        every robot is within one pitch of its goal it contracts to its true size at a rate that
        moves the outermost goal at ``CONTRACT_SPEED`` of the speed limit.

        A target with every goal on its hull (a ring, a square's sides) closes round the robots
        that start inside it: each leaves through its own slot, between the goals either side,
        about ``2 pitch`` apart, where it needs ``2 D``. At a pitch below ``HULL_SPREAD_BELOW D``
        that gap has no room to steer (a ring of 40 at 1.02 D: half the runs never formed, robots
        circling inside it on their detours), so such a target is spread to ``HULL_SPREAD_TO D``
        -- when the first frame finds a robot inside it (more than half a pitch in from its hull):
        robots already standing in two columns one radius apart were driven out and back. The
        suite's rings and squares (1.23-1.28 D) cross without."""
        p = self.params
        if not (p.spread and p.method == "cbf" and p.avoidance.enabled and self._all_in_target and self.n >= 4):
            return 1.0, 0.0, 0.0
        from scipy.spatial import cKDTree  # scipy is a dependency already

        w = self._target_c * self.target_height_m  # metres
        pts = np.column_stack([w.real, w.imag])
        size = float(np.ptp(pts, axis=0).max())
        inside = _inside_hull(w, w, 1e-6 * size)  # none for a line (no hull): not wide below either
        pitch = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1]))
        D = p.safety.radius_m
        if pitch <= 0:
            return 1.0, 0.0, 0.0
        if inside.any():
            # interchangeable robots take the nearest goals: those inside are left to the last
            scale = min(2.0, 2.1 * D / pitch) if p.assignment == "fixed" else 1.0
        else:
            # only a shape wide enough to hold a robot closes round one: a line off straight by
            # rounding has a hull too, all of it on the hull, and nobody inside it
            c = pts - pts.mean(axis=0)
            minor = np.linalg.svd(c, full_matrices=False)[2][-1]
            wide = float(np.ptp(c @ minor)) > 2.0 * D
            scale = min(2.0, HULL_SPREAD_TO * D / pitch) if wide and pitch < HULL_SPREAD_BELOW * D else 1.0
            self._spread_if_inside = scale > 1.0
        if scale <= 1.0:
            return 1.0, 0.0, 0.0
        r_max = float(np.abs(w - w.mean()).max())
        return scale, pitch, CONTRACT_SPEED * p.gains.v_max / r_max

    def target_at(self, height_m: float) -> np.ndarray:
        """The target (complex image points) as it would look from ``height_m``."""
        if height_m != self._scaled_for:
            self._target_scaled = self._target_c * (self.target_height_m / height_m)
            self._target_mean = complex(self._target_scaled.mean()) if self._all_in_target else None
            self._scaled_for = height_m
        return self._target_scaled

    def _reassign(self, z: np.ndarray, height_m: float) -> None:
        """The first frame with every robot seen: an assignment from scratch; then every
        ``assign_every`` frames: a better one, if any (with hysteresis)."""
        if not np.isfinite(z).all():
            return
        from .assignment import improve_assignment, initial_assignment  # scipy.optimize: only when asked for

        self._frames += 1
        named = self._target_named * (self.target_height_m / height_m)  # as seen from this height
        if self._frames == 1:
            perm, changed = initial_assignment(z, named), True
        elif (self._frames - 1) % self.params.assign_every:
            return
        else:
            perm, changed = improve_assignment(z, named, self.perm, rounds=2)
        if changed:
            moved = perm != self.perm  # robots with a new slot: their goal-bound memory starts again
            self._err_filt[moved] = np.nan
            self._parked[moved] = False
            for state in (self._stuck_s, self._detour, self._yield_s, self._room_s, self._stall_s):
                state[moved] = 0.0
            self._best_m[moved] = np.inf
            self.perm = perm
            self._target_c = self._target_named[perm]
            self._scaled_for = None

    def _avoidance_at(self, height_m: float) -> ImageAvoidance:
        if height_m != self._avoid_for:
            self._avoid_image = self.params.avoidance.in_image_units(height_m)
            self._avoid_for = height_m
        return self._avoid_image

    def _held(self, status: np.ndarray, used: int, height_m: float) -> TickResult:
        n = self.n
        self._sent.append((self._clock, np.zeros(n)))
        return TickResult(np.zeros(n), np.zeros(n), status, np.full(n, np.nan, dtype=complex), np.zeros(n),
                          np.full(n, np.nan), _NAN_PAIR, _NAN_PAIR, float("nan"), used, height_m)

    @property
    def heading_estimates(self) -> np.ndarray:
        """(N,) the image headings the last tick used or kept (rad; NaN: not known yet): the
        markers' with ``heading = "measured"``, else the estimates from image motion."""
        return self._heading.copy()

    def tick(self, points: np.ndarray, height_m: float, heading_img: np.ndarray | None = None,
             dt: float = 0.0, frame_motion: tuple[complex, complex] | None = None,
             image_motion: tuple[complex, complex] | None = None, latency_s: float = 0.0,
             view: tuple[float, float, float, float] | None = None,
             untracked: np.ndarray | None = None) -> TickResult:
        """One frame. ``points`` (N, 2) calibrated image points (NaN: not detected);
        ``heading_img`` (N,) image-frame headings (NaN: not measured) or None; ``height_m`` the
        camera height above the robots' plane; ``dt`` seconds since the previous tick (used to
        dead-reckon motion-estimated headings by the commanded turn rate).

        ``frame_motion`` ``(A, t)``: where the camera's own motion since the previous frame moved
        the image, ``p_now = A p_prev + t`` (complex), when the drone's pose tells it. Headings
        estimated from image motion need it whenever the camera turns or moves about as fast as
        the robots; the law itself never does (it is invariant to the camera's planar pose).
        ``image_motion`` ``(A, t)``: the same motion as estimated from the detections (the
        outlier gate fits it); it carries robots not seen this frame along as obstacles.
        ``latency_s``: from this frame's exposure until its commands act on the robots (the
        service measures it): the safety filter widens each pair's radius by how far the robots
        can move meanwhile under the commands already sent. ``view`` ``(x0, x1, y0, y1)``: the
        image's extent in calibrated coordinates; with ``goals_in_view`` the placement of eq. (7)
        is translated (:func:`.homography.shift_into_box`) so that no goal lies outside it or
        nearer its border than ``view_margin`` (``fits_view`` says whether the shape fits at all).
        ``untracked`` (M, 2): calibrated points where robots not yet usable were detected (the
        gate's :attr:`~.gating.GateResult.untracked`): the safety filter keeps clear of them as of
        robots standing there."""
        n = self.n
        self._clock += max(dt, 0.0)
        if dt > 0:
            self._period_s = max(dt, 0.8 * self._period_s + 0.2 * dt) if self._period_s else dt
        self._latency_s = latency_s if latency_s > 0 and math.isfinite(latency_s) else 0.0
        self._frame_motion = frame_motion
        self._untracked = None
        if untracked is not None and len(untracked):
            u = np.asarray(untracked, dtype=np.float64).reshape(-1, 2)
            u = u[np.isfinite(u).all(axis=1)]
            self._untracked = np.ascontiguousarray(u).view(np.complex128).reshape(-1) if u.size else None
        p = np.ascontiguousarray(points, dtype=np.float64)
        if p.shape != (n, 2):
            raise ValueError(f"points must have shape ({n}, 2), got {p.shape}")
        if not height_m > 0:
            raise ValueError(f"height_m must be > 0, got {height_m}")
        z_all = p.view(np.complex128).reshape(n)
        # Headings from motion need the image's own motion taken out: the drone's when it
        # reports it, else what the robots' sightings show less what they were commanded. A
        # camera turning the image at 0.5 rad/s read as robots' motion gave headings that
        # drove two robots into each other. (Marker headings need neither: not computed.)
        from_motion = self._from_motion = self.params.heading == "motion" or heading_img is None
        seen_motion = self._seen_motion(z_all, dt) if from_motion else None
        self._z_last = z_all.copy()
        carry = frame_motion if frame_motion is not None else seen_motion
        self._arc_dt, self._arc_scale, self._carried = max(dt, 0.0), 1.0, carry is not None
        if carry is not None:
            A_f, t_f = carry
            self._arc_scale = abs(A_f)
            self._anchor = A_f * self._anchor + t_f
            self._heading = self._heading + np.angle(A_f)  # image headings turn with the image
        if self._assign:
            self._reassign(z_all, height_m)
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
        if self._spread_if_inside:
            self._spread_if_inside = False
            if not _inside_hull(goals_all, z_all, 0.5 * self._spread_pitch_m / height_m).any():
                self._spread = 1.0
        self._view = view if self.params.goals_in_view else None
        box = None
        if self._view is not None:
            k = self.params.view_margin * min(view[1] - view[0], view[3] - view[2])
            box = (view[0] + k, view[1] - k, view[2] + k, view[3] - k)
        d = None  # each goal from the goals' centroid (image units), where the view needs it
        if box is not None and self._all_in_target:
            d = (target - self._target_mean) * Ad.conjugate()
            turned = self._turned_to_fit(Ad, d, height_m, box)
            if turned is not None:
                # The placement turned about the goals' centroid: H^d still maps these goals.
                c = complex(np.mean(goals_all))
                Ad = turned
                td = self._target_mean - c * Ad
                goals_all = goal_points_c(Ad, td, target)
                d = (target - self._target_mean) * Ad.conjugate()
        spread = self._spread
        if spread > 1.0 and box is not None:
            # Spread no wider than the view holds at this turn of the placement: a spread star or
            # grid larger than the image had its goals centred, off the robots, turning with the
            # image, and the crowd chased them to the borders for good. Kept lowered, so the
            # spread never grows back and the contraction starts from what is used.
            # The bound is where the filter's walls stand (half the goals' margin in): goals past
            # them cannot be reached; short of that, goals_in_view's centring copes (crowd50_grid
            # exceeds the goals' box while spread, and converges faster for it).
            # (a spread target has every robot in it: d is set)
            wall_w, wall_h = view[1] - view[0] - k, view[3] - view[2] - k
            wide = max(float(np.ptp(d.real)) / wall_w, float(np.ptp(d.imag)) / wall_h)
            if wide > 0 and spread * wide > 1.0:
                spread = self._spread = max(1.0, 1.0 / wide)
        if spread > 1.0:  # the placement, scaled about the target's centroid (see _spread_plan)
            goals_all = goals_all + (spread - 1.0) * (d if d is not None else
                                                      (target - self._target_mean) * Ad.conjugate())
        self.fits_view = True
        if box is not None:
            shift = shift_into_box(goals_all, box)
            if shift:
                td -= shift * Ad  # goals = (w - t_d) conj(A_d): H^d still maps these goals
                goals_all = goals_all + shift
                g = goals_all[np.isfinite(goals_all)] / spread  # the target's true size (spread scales it)
                self.fits_view = bool(np.ptp(g.real) <= box[1] - box[0] and np.ptp(g.imag) <= box[3] - box[2])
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
        if self.params.method == "cbf":
            v, omega, code, omega_ca = self._cbf_commands(z, goals, heading, rho, beta, idx, height_m, dt,
                                                          all_known, image_motion, z_all, u_conj)
        else:
            v, omega, code, omega_ca = self._paper_commands(z, heading, u_conj, rho, beta, idx, height_m,
                                                            all_known)
        self._turn = (omega, dt, idx)  # dead-reckoning of stored headings, applied when needed
        if self._spread > 1.0 and dt > 0 and float(np.max(np.abs(goals - z))) * height_m < self._spread_pitch_m:
            self._spread = max(1.0, self._spread - self._spread_rate * dt)
        if idx is None:
            return TickResult(v, omega, code, goals_all, omega_ca, rho, (A, t), (Ad, td), s, m, height_m)
        status[idx] = code
        v_full, w_full, ca_full = np.zeros(n), np.zeros(n), np.zeros(n)
        rho_full = np.full(n, np.nan)
        v_full[idx], w_full[idx], ca_full[idx], rho_full[idx] = v, omega, omega_ca, rho
        return TickResult(v_full, w_full, status, goals_all, ca_full, rho_full, (A, t), (Ad, td), s, m, height_m)

    def _paper_commands(self, z, heading, u_conj, rho, beta, idx, height_m, all_known):
        """The paper's law (13) and its gyroscopic avoidance (14)-(16) with the brake, as before."""
        unknown = None if all_known else np.isnan(heading)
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
            omega_ca = np.zeros(z.shape[0])
        # v >= 0 by construction (forward law, brake scale in [0, 1]): only the upper limit binds.
        lim = self.params.limits
        if lim is not None and lim.wheel_base_m is not None:
            v, omega = saturate(v, omega, lim)
        else:
            np.minimum(v, gains.v_max, out=v)
            np.minimum(omega, gains.omega_max, out=omega)
            np.maximum(omega, -gains.omega_max, out=omega)
        self._store_parked(parked, idx)
        return v, omega, code, omega_ca

    def _cbf_commands(self, z, goals, heading, rho, beta, idx, height_m, dt, all_known, image_motion, z_all,
                      u_conj):
        """The aligned law (both ways), a noise-aware dead-band, deadlock detours, the barrier filter.

        Each robot drives towards its goal forwards or, when the goal lies behind it, backwards
        (``reverse``): a unicycle with heading ``h + pi`` and speed ``-v`` is the same motion, so
        the law, the detours and the filter all work on the *direction of travel* and only the
        sign of v is flipped at the end. A robot then never turns more than ~90 degrees before
        it drives (the physical limit counts straight-line time only)."""
        p = self.params
        gains = p.gains
        sel = slice(None) if idx is None else idx
        m = z.shape[0]
        # Dead-band: parked robots are judged by a low-passed goal error, and the band grows
        # with the position noise (metres at this height) seen on robots standing still: their
        # frame-to-frame image motion, less the image's own, is noise alone.
        err = goals - z
        ef = self._err_filt[sel]
        a = 1.0 if dt <= 0 else min(1.0, dt / p.settle_s)
        ef = np.where(np.isfinite(ef), ef + a * (err - ef), err)
        was_parked = self._parked if idx is None else self._parked[idx]
        still = self._still[sel] & was_parked
        # The image's own motion, for robots not seen and the view's walls (before _z_prev moves on).
        camera_motion = (self._camera_motion(z, sel, still, image_motion, dt)
                         if idx is not None or self._view is not None else None)
        self._cmd_heading, self._cmd_height = heading, height_m  # what _finish keeps for the next frame
        if image_motion is not None and still.any():
            A_m, t_m = image_motion
            r = z[still] - (A_m * self._z_prev[sel][still] + t_m)
            r = r[np.isfinite(r)]
            if r.size:
                self._noise_var += min(1.0, 0.5 * a) * (0.25 * float(np.mean(np.abs(r) ** 2)) - self._noise_var)
        self._z_prev[sel] = z
        self._err_filt[sel] = ef
        band_m = max(gains.goal_deadband_m, p.noise_band * math.sqrt(self._noise_var) * height_m)
        self.goal_band_m = band_m
        # Direction of travel, with hysteresis so a goal abeam does not flip it every frame.
        sign = self._dir[sel] if p.reverse else np.ones(m)
        if p.reverse:
            sign = np.where(np.abs(beta) > 0.5 * np.pi + REVERSE_HYSTERESIS, -1.0,
                            np.where(np.abs(beta) < 0.5 * np.pi - REVERSE_HYSTERESIS, 1.0, sign))
        back = sign < 0
        travel = beta.copy()  # goal angle off the travel direction (wrapped only where it differs)
        travel[back] = wrap_angle(beta[back] + np.pi)
        heading_t = np.where(back, heading + np.pi, heading)
        # Once noise sets the band, a moving robot parks on its low-passed error, against that
        # error's own noise (the band scaled by sqrt(a / (2 - a)), 0.24 at 30 Hz). On the raw
        # error it stopped the first frame noise showed it inside the band, anywhere up to 3
        # sigma out: 22 mm against an 18.75 mm tolerance (1 px at 6.5 m), 17 cm against 9.4 cm
        # (1 px at 50 m), and neither formation converged. The low-passed error lags an
        # approach, so the robot drives on until it is close on average, and parks there.
        # Without noise the band is the constant goal_deadband_m and the raw error is exact.
        noisy = band_m > gains.goal_deadband_m
        judged = np.where(was_parked, np.abs(ef), np.abs(ef) if noisy else rho)
        if noisy:
            band_lp_m = max(gains.goal_deadband_m, band_m * math.sqrt(a / (2.0 - a)))
            bands = np.where(was_parked, band_m, band_lp_m)  # parked: twice the raw band to leave
        else:
            bands = band_m
        v, omega, parked = aligned_law(rho, travel, height_m, gains, was_parked, bands, judged)
        moving = ~parked
        speed = np.minimum((gains.k_v * height_m) * rho, gains.v_max)
        rough = self._rough[sel]
        if rough.any():  # a heading from motion still rough: probe speed until a fine one
            speed = np.where(rough, np.minimum(speed, p.probe_speed), speed)
            v = np.clip(v, -speed, speed)
        code = parked.astype(np.int8)  # Hold.ACTIVE = 0, Hold.AT_GOAL = 1
        unknown = None if all_known else np.isnan(heading)
        if unknown is not None:
            # Heading unknown: drive straight ahead, slowly, so the motion reveals it.
            v = np.where(unknown, np.minimum(np.where(parked, 0.0, speed), p.probe_speed), v)
            omega = np.where(unknown, 0.0, omega)
            sign = np.where(unknown, 1.0, sign)
            heading_t = np.where(unknown, heading, heading_t)
            probing = np.flatnonzero(unknown & (v > 0.0))
            short = MOTION_MIN_FIT - (m - probing.size)
            waves = self._frame_motion is None or self._sighting_fits < NOISE_KNOWN_FITS
            if short > 0 and m > MOTION_MIN_FIT and waves and probing.size > 1:
                # Probes in waves: the image's own motion (taken out of every heading from
                # motion) is fitted on robots whose motion is known -- standing or of known
                # heading -- and a probe's is not. All probing at once under a turning camera,
                # they read its turn as their own motion, and two drove into each other. With
                # the drone's motion given, still until the sighting noise is known: a heading
                # step is ten of its sigmas, and nine robots probing at once under 1 px took
                # theirs from 5 cm steps (0.87 safety radii). (A team too small for the fit
                # probes at once, as before.)
                v[probing[:min(short, probing.size - 1)]] = 0.0
            code[unknown & (v > 0.0)] = Hold.PROBING
        lim = p.limits or Limits(gains.v_max, gains.omega_max)
        if not p.avoidance.enabled:
            v, omega = saturate(v, omega, lim)
            self._dir[sel] = sign
            return self._finish(v * sign, omega, v, omega, parked, idx, code, 0)
        q = z * height_m  # positions in metres (image frame): the filter's, and the oncoming rule's
        obstacles = None  # metres, robots not usable now (they stand in the way all the same)...
        rows = None  # ...the robot each is (-1: not one of ours)...
        stood = None  # ...and whether it stood still when last seen (parked; ours not in the target)
        if idx is not None:
            self._carry_unseen(camera_motion, dt)
            # Where they were last seen, or where they are seen now when they are not in the
            # target (detected, held at zero, still in the way).
            stray = np.flatnonzero(np.isfinite(z_all) & ~self.in_target)
            others = np.setdiff1d(np.flatnonzero(np.isfinite(self._seen_at) & (self._seen_age <= p.obstacle_s)),
                                  np.concatenate([idx, stray]))
            # ...and where robots with no track yet were sighted (none of them was ever commanded),
            # but not on top of a robot in use: two robots cannot stand within half a safety
            # radius of each other, and a misdetection there pushed that robot off at v_max
            new = self._untracked if self._untracked is not None else np.zeros(0, dtype=complex)
            if new.size:
                both = np.concatenate([z, new]) * height_m
                b_i, _ = neighbours_of(both, np.arange(m, m + new.size), 0.5 * p.safety.safety_m,
                                       np.arange(both.size) < m)
                new = np.delete(new, np.unique(b_i))
            at = np.concatenate([self._seen_at[others], z_all[stray], new])
            if at.size:
                rows = np.concatenate([others, np.full(stray.size + new.size, -1)])
                obstacles = at * height_m
                stood = np.concatenate([self._parked[others], np.ones(stray.size + new.size, dtype=bool)])
            self._seen_at[idx] = z
            self._seen_age[idx] = 0.0
        else:
            self._seen_at = z.copy()
            self._seen_age[:] = 0.0
        # Deadlock detours: aim right of the goal while the filter has held the robot.
        dl = p.deadlock
        unit = None  # exp(i heading_t), once something has needed it
        detour = self._detour[sel]
        if dl.enabled:
            # Without a detour the nominal command is the law's (the same products, bit for bit).
            v_nom, omega_nom = v.copy(), omega.copy()
            turned = np.flatnonzero(moving & (detour != 0.0))
            if turned.size:
                beta_d = travel[turned] + np.radians(detour[turned])  # image angles: + is a world right turn
                v_nom[turned] = speed[turned] * alignment(beta_d)
                omega_nom[turned] = -gains.k_omega * beta_d
            backing = self._yield_s[sel] > 0.0
            if backing.any():
                v_nom[backing] = -dl.yield_speed * gains.v_max
                omega_nom[backing] = 0.0
            room = (self._room_s[sel] > 0.0) & ~backing
            if room.any():
                # In a held robot's way: step aside along the given direction (forwards or
                # backwards, whichever is nearer); afterwards the law brings it back to its goal.
                off = np.angle(self._room_dir[sel][room] * u_conj[room])
                back = np.abs(off) > 0.5 * np.pi
                off = np.where(back, wrap_angle(off + np.pi), off)
                sign[room] = np.where(back, -1.0, 1.0)
                heading_t = np.where(room & (sign < 0), heading + np.pi, np.where(room, heading, heading_t))
                v_nom[room] = dl.yield_speed * gains.v_max * alignment(off)
                omega_nom[room] = -gains.k_omega * off
                moving = moving | room
            # Robots driving their own way (not near the goal, where the goals of a formation
            # stand closer than the barrier radius on purpose): they turn clear of others early.
            free = moving & ~backing & ~room & (rho * height_m > 0.5 * p.safety.safety_m)
            if unknown is not None:
                free &= ~unknown
            turn = None
            if dl.anticipate_s > 0.0:
                # Oncoming robots: both turn apart.
                if free.any():
                    # exp(i heading_t), the filter's too (heading_t does not change again): the
                    # conjugate of the tick's exp(-i heading) where heading_t is the heading (the
                    # same bits), a fresh one only where the robot travels backwards or steps aside
                    unit = u_conj.conjugate()
                    k = np.flatnonzero(heading_t != heading)  # (and NaN: unknown)
                    unit[k] = np.exp(1j * heading_t[k])
                    vel = v_nom * unit
                    # where the robots will be when these commands act (the frame's latency)
                    at = q + vel * self._latency_s if self._latency_s > 0 else q
                    turn = oncoming_turns(at, vel, free, p.safety.radius_m, dl.anticipate_s, dl.head_on_cos)
                    k = np.flatnonzero(turn != 0.0)
                    if k.size:
                        beta_a = wrap_angle(travel[k] + np.radians(detour[k]) + turn[k])  # image angles: + is right
                        v_nom[k] = speed[k] * alignment(beta_a)
                        omega_nom[k] = -gains.k_omega * beta_a
            if dl.pass_standing and free.any():
                # Robots standing in the way: past them on a tangent (the right side by default).
                reach = p.safety.radius_m + dl.pass_horizon_s * gains.v_max
                at, goal_m, who, standing = q, goals * height_m, free, ~moving
                if obstacles is not None:  # robots not seen now, where last seen, if they stood still then
                    at, goal_m = np.r_[at, obstacles], np.r_[goal_m, np.full(obstacles.size, np.nan)]
                    who, standing = np.r_[who, np.zeros(obstacles.size, dtype=bool)], np.r_[standing, stood]
                past = turns_around_standing(at, goal_m, who, standing, p.safety.radius_m, reach)[:m]
                k = np.flatnonzero(past != 0.0)
                if k.size:
                    side = past[k]
                    if turn is not None:
                        # both turns measured off the goal line: one to the same side is the larger of
                        # the two (their sum over-turned, up to 170 deg off the goal), else their sum
                        t = turn[k]
                        same = t * side > 0.0
                        side = np.where(same, np.where(np.abs(t) > np.abs(side), t, side), side + t)
                    beta_s = wrap_angle(travel[k] + np.radians(detour[k]) + side)
                    v_nom[k] = speed[k] * alignment(beta_s)
                    omega_nom[k] = -gains.k_omega * beta_s
            if unknown is not None:
                v_nom = np.where(unknown, v, v_nom)
                omega_nom = np.where(unknown, omega, omega_nom)
        else:
            v_nom, omega_nom = v, omega
        # Obstacles (in the filter after ours): robots not usable this frame, where they were seen.
        movable = np.isfinite(heading)
        heading_all = heading_t
        if obstacles is not None:
            q = np.concatenate([q, obstacles])
            heading_all = np.concatenate([heading_t, np.full(obstacles.size, np.nan)])
            if unit is not None:
                unit = np.concatenate([unit, np.ones(obstacles.size, dtype=complex)])
            movable = np.concatenate([movable, np.zeros(obstacles.size, dtype=bool)])
            v_nom = np.concatenate([v_nom, np.zeros(obstacles.size)])
            omega_nom = np.concatenate([omega_nom, np.zeros(obstacles.size)])
        # The right of way grows with the time a robot has been held: its neighbours (parked ones
        # included) then take more of each shared constraint and make room.
        prio = np.ones(q.shape[0])
        if dl.enabled:
            prio[:m] += dl.priority_per_s * self._stuck_s[sel]
            if dl.distance_priority:
                # The critical path first: the formation is reached when the robot with the
                # farthest to go arrives, so a pair's budget leans towards the one with more way
                # left (a parked robot, with none, makes room for one passing).
                s = p.safety.safety_m
                prio[:m] *= ((0.2 * s + rho * height_m) / s) ** dl.distance_priority
        walls = drift = None
        if self._view is not None:
            if camera_motion is not None and dt > 0:
                # The image's own velocity, low-passed over DRIFT_WINDOW_S: one frame pair's fit
                # is noise divided by dt. Under a static camera with 1 px of noise and faults,
                # a 3.6 m line's end robot (its lever the fit's rotation noise) read 1.1-1.9 m/s
                # of drift, and its wall drove it, parked, at up to v_max for a frame at a time
                # (24 cm in the last 10 s). A drone's motion changes slowly by comparison.
                rate = _low_passed_rate(camera_motion, dt, self._drift_rate, self._clock - self._drift_at)
                if rate is not None:
                    self._drift_rate, self._drift_at = rate, self._clock
                A_r, t_r = self._drift_rate if self._drift_rate is not None else (0j, 0j)
                drift = (A_r * q / height_m + t_r) * height_m  # a still point's image velocity (m/s)
                if not np.isfinite(drift).all():
                    drift = None
            # The view's sides, half the goals' margin in: robots are never driven out of sight.
            x0, x1, y0, y1 = self._view
            k = 0.5 * p.view_margin * min(x1 - x0, y1 - y0)
            walls = ((x0 + k) * height_m, (x1 - k) * height_m, (y0 + k) * height_m, (y1 - k) * height_m)
        # Robots at rest (parked, commanded zero): two of them are not pushed apart by noise.
        resting = np.zeros(q.shape[0], dtype=bool)
        resting[:m] = parked & (v_nom[:m] == 0.0) & (omega_nom[:m] == 0.0)
        if noisy:
            # ...nor a robot within the noise band of its goal (on its low-passed error) that has
            # not parked, and a resting neighbour: neither may close, neither is pushed off when
            # noise reads them inside the radius. In ring40 at paper scale under faults one such
            # robot, 5 cm from its goal between parked neighbours read inside the radius every
            # other frame, was pushed to and fro at up to 0.3 m/s: 5 cm in the last 10 s.
            resting[:m] |= ~parked & (np.abs(ef) * height_m < band_m)
        gamma = frame_gamma(p.safety, self._period_s)
        res = barrier_filter(q, heading_all, v_nom, omega_nom, movable, p.safety, lim, priority=prio,
                             inflate_m=_summed(self._unseen_travel(sel, dt, rows), self._heading_pad(sel, rows, gamma,
                                                                                                  height_m)),
                             gamma=gamma, walls=walls, drift=drift,
                             neighbours=self._neighbour_cache(q.shape[0]), resting=resting, unit=unit)
        v_f, w_f = res.v[:m], res.omega[:m]
        v_nom = v_nom[:m]
        if unknown is not None and unknown.any():
            # A probing robot has no look-ahead point to steer (the filter left it at zero): it
            # drives its slow straight probe (it needs only motion_min_step_m to show its heading)
            # unless a neighbour is closer than that step beyond the safety distance and margin.
            k = np.flatnonzero(unknown)
            clear = np.ones(k.size, dtype=bool)
            gap = p.safety.safety_m + p.safety.margin_m + 2.0 * self._heading_step(height_m, ROUGH_STEP_SIGMAS)
            clear[neighbours_of(q, k, float(np.nextafter(gap, np.inf)))[0]] = False  # a neighbour at <= gap blocks
            v_f[k], w_f[k] = np.where(clear, v[k], 0.0), 0.0
        if dl.enabled and dt > 0:
            # Progress: constrained, and no closer to the goal by a tenth of s for stall_s.
            way = rho * height_m
            # Held: slowed by the filter, and not within a quarter safety radius of its goal --
            # there the robot is where its neighbours let it be, and its detour (up to 80 degrees
            # off and back) was chatter: 13 cm driven in the last 10 s, 1 cm from its goal, in a
            # line of robots 0.2 m apart.
            held = moving & (v_nom > 1e-3) & (v_f < dl.slow * v_nom) & (way > 0.25 * p.safety.safety_m)
            best = self._best_m[sel]
            gained = way < best - 0.1 * p.safety.safety_m
            # Only a robot the filter lets drive at half its speed or more (a slower one is held
            # above), and not near its goal (there a contracting placement moves goals on purpose).
            constrained = moving & res.active[:m] & (v_f >= 0.5 * v_nom) & (way > 2.0 * p.safety.safety_m)
            fresh = gained | ~constrained
            self._best_m[sel] = np.where(fresh, way, best)
            stall = np.where(fresh, 0.0, self._stall_s[sel] + dt)
            self._stall_s[sel] = stall
            held |= constrained & (stall > dl.stall_s)
            stuck = self._stuck_s[sel]
            stuck = np.where(held, stuck + dt, np.maximum(stuck - dt, 0.0))
            grow = stuck > dl.after_s
            detour = np.where(grow, np.minimum(detour + dl.rate_dps * dt, dl.max_deg),
                              np.maximum(detour - dl.rate_dps * dt, 0.0))
            detour[~moving] = 0.0
            y = np.maximum(self._yield_s[sel] - dt, 0.0)
            long_held = np.flatnonzero((stuck > dl.yield_after_s) & (y == 0.0))
            if long_held.size >= 2:
                # Held robots near each other: all but the one with the farthest to go back off.
                among = np.zeros(q.shape[0], dtype=bool)
                among[long_held] = True
                b_i, j = neighbours_of(q, long_held, 2.0 * p.safety.radius_m + 2.0 * p.safety.lookahead_m, among)
                order = np.lexsort((long_held, -rho[long_held]))  # farthest first, then lowest id
                rank = np.empty(q.shape[0], dtype=int)
                rank[long_held[order]] = np.arange(long_held.size)
                outranked = np.zeros(long_held.size, dtype=bool)
                outranked[b_i[rank[j] < rank[long_held[b_i]]]] = True  # a near one ranks higher
                backs = long_held[outranked]
                y[backs] = dl.yield_s
                stuck[backs] = 0.0
                detour[backs] = 0.0
            held_on = long_held[y[long_held] == 0.0]
            if held_on.size:
                # Robots in the way of one held that long, with less of their way to go, step
                # out of its path (sideways to its line to the goal) and let it through.
                b_i, j = neighbours_of(q, held_on, p.safety.radius_m + 2.0 * p.safety.lookahead_m + p.safety.margin_m,
                                       np.arange(q.shape[0]) < m)  # ours, not obstacles
                keep = rho[j] < rho[held_on[b_i]]
                b_i, j = b_i[keep], j[keep]
                if j.size:
                    i = held_on[b_i]
                    d = q[j] - q[i]
                    e = goals[i] - z[i]
                    e = e / np.maximum(np.abs(e), 1e-12)
                    side = d - (d.real * e.real + d.imag * e.imag) * e  # d less its part along i's path
                    side = np.where(np.abs(side) > 0.2 * np.abs(d), side, d)
                    room = self._room_s[sel]
                    room_dir = self._room_dir[sel]
                    room[j] = dl.yield_s
                    room_dir[j] = side / np.maximum(np.abs(side), 1e-12)
                    self._room_s[sel] = room
                    self._room_dir[sel] = room_dir
            self._room_s[sel] = np.maximum(self._room_s[sel] - dt, 0.0)
            self._yield_s[sel] = y
            self._stuck_s[sel] = stuck
            self._detour[sel] = detour
        self._dir[sel] = sign
        return self._finish(v_f * sign, w_f, v_f, w_f, parked, idx, code, int(np.count_nonzero(res.active[:m])),
                            omega)

    def _neighbour_cache(self, rows: int):
        """The filter's candidate lists, once the filter runs compiled (numba is imported then)."""
        if self._neighbours is None and rows >= KERNEL_MIN_ROBOTS and (kernel := compiled_kernel()) is not None:
            self._neighbours = kernel.NeighbourCache()
        return self._neighbours

    def _heading_pad(self, sel, rows: np.ndarray | None, gamma: float, height_m: float) -> np.ndarray | None:
        """Metres each row's radius grows by for its heading's uncertainty, headings from motion
        only: the filter steers by ``u``, and a robot whose heading is ``delta`` off closes at up
        to ``|q'| delta`` more than it knows (``q' = v u + omega l n``, all of it turned), which the
        barrier lets sink the pair's distance by that over ``gamma`` (under 1 px, headings 13-15
        degrees off drove two robots to 0.98 safety radii). ``delta`` is HEADING_PAD_SIGMAS
        sighting sigmas across the heading's step (fine or rough); ``|q'|`` last frame's, as sent.
        None: no headings from motion, or no noise."""
        if not self._from_motion or self._sighting_var <= 0.0 or not self._sent or not gamma > 0:
            return None
        speed = self._sent[-1][1]  # every robot's look-ahead point speed, last frame
        sigma = math.sqrt(self._sighting_var) * height_m
        step = np.where(self._rough, self._heading_step(height_m, ROUGH_STEP_SIGMAS), self._heading_step(height_m))
        delta = np.minimum(HEADING_PAD_SIGMAS * math.sqrt(2.0) * sigma / step, math.pi / 2)
        pad = speed * delta / gamma
        pad[np.isnan(self._heading)] = 0.0  # no heading: no look-ahead point steered by it
        if rows is None:
            return pad[sel]
        return np.concatenate([pad[sel], np.zeros(len(rows))])

    def _unseen_travel(self, sel, dt: float, rows: np.ndarray | None) -> np.ndarray | None:
        """Metres each row's look-ahead point may travel between this frame's exposure and its
        command's arrival, under the commands sent over that time: the robots ``sel``, then the
        robots ``rows`` (obstacles: ours not seen now, or -1, a robot we never command: 0)."""
        if self._latency_s <= 0.0 or not self._sent:
            return None
        since = self._clock - self._latency_s - max(dt, 0.0) - 1e-9  # in force during the latency
        recent = [speed for t, speed in self._sent if t >= since] or [self._sent[-1][1]]
        travel = self._latency_s * np.max(recent, axis=0)
        if rows is None:
            return travel[sel]
        return np.concatenate([travel[sel], np.where(rows >= 0, travel[rows], 0.0)])

    def _finish(self, v, omega, v_travel, w_travel, parked, idx, code, filtered, omega_law=None):
        """Book-keeping common to every cbf tick; returns ``(v, omega, code, omega_ca)``."""
        self.filtered = filtered
        speed = np.hypot(v, self.params.safety.lookahead_m * omega)
        if idx is None:
            self._sent.append((self._clock, speed))
        else:
            full = np.zeros(self.n)
            full[idx] = speed
            self._sent.append((self._clock, full))
        still = (v_travel == 0.0) & (w_travel == 0.0)
        # What was commanded, for _commanded_motion (only computed when the next frame needs it).
        self._cmd = (v.copy(), omega.copy(), self._cmd_heading, self._cmd_height, idx, self._period_s)
        if idx is None:
            self._still = still
        else:
            self._still[:] = False
            self._still[idx] = still
        self._store_parked(parked, idx)
        return v, omega, code, (omega - omega_law) if omega_law is not None else np.zeros(v.shape[0])

    def _turned_to_fit(self, Ad: complex, d: np.ndarray, height_m: float, box) -> complex | None:
        """The rotation nearest eq. (7)'s ``Ad`` at which the placed target fits ``box``, when it
        does not fit at ``Ad`` (``d``: the goals about their centroid there, image units) but
        would turned; None otherwise. Eq. (7) turns the placement to the robots' least-squares
        fit, however that lies in the image: a line 31 m long was placed across a 20 m short
        side under a camera whose long side holds 35 m, its ends held at the walls for good
        while the crowd pressed against them."""
        if np.ptp(d.real) <= box[1] - box[0] and np.ptp(d.imag) <= box[3] - box[2]:
            return None
        if self._fit_extent is None:
            # Extent of the target at unit height, turned by each of FIT_TURNS angles: the box
            # check is then two comparisons per angle, at any height.
            u = (self._target_c - self._target_c.mean()) * self.target_height_m
            psi = np.arange(FIT_TURNS) * (2.0 * np.pi / FIT_TURNS)
            r = u[None, :] * np.exp(1j * psi)[:, None]
            self._fit_extent = (psi, np.ptp(r.real, axis=1), np.ptp(r.imag, axis=1))
        psi, wx, wy = self._fit_extent
        bw, bh = (box[1] - box[0]) * height_m, (box[3] - box[2]) * height_m  # metres
        fits = (wx <= bw) & (wy <= bh)
        if not fits.any():
            return None  # too large at every turn: shift_into_box centres it
        now = float(np.angle(Ad.conjugate()))  # the turn that eq. (7) gives
        gap = np.abs(np.angle(np.exp(1j * (psi[fits] - now))))
        return complex(np.exp(-1j * psi[fits][int(np.argmin(gap))]))

    def _camera_motion(self, z: np.ndarray, sel, still: np.ndarray, image_motion, dt: float):
        """The image's own motion since the last frame, for what stays put in the world (robots
        not seen, the view's walls). The gate's ``image_motion`` is fitted on every robot, and
        their own driving biases it: a static camera over a contracting crowd "zoomed", and a
        robot lost at the border was carried 3 m from where it stood while its neighbours drove
        into it (a 40-robot line, 17 collisions). So, best first: a fit on robots parked and
        commanded zero last frame (their image motion is the camera's alone), the drone's
        reported motion, a fit on every robot seen last frame less the motion it was commanded,
        and only then the gate's."""
        prev = self._z_prev[sel]
        ok = still & np.isfinite(prev)
        if np.count_nonzero(ok) >= MOTION_MIN_STILL:
            A, t, _ = fit_similarity_c(prev[ok], z[ok])
            if A == A:
                return A, t
        if self._frame_motion is not None:
            return self._frame_motion
        if dt > 0 and self._cmd is not None:
            moved = prev + self._commanded_motion()[sel] * dt  # where each would be had the image not moved
            ok = (self._seen_age[sel] == 0.0) & np.isfinite(moved)
            if np.count_nonzero(ok) >= MOTION_MIN_STILL:
                A, t, _ = fit_similarity_c(moved[ok], z[ok])
                if A == A:
                    return A, t
        return image_motion

    def _seen_motion(self, z_all: np.ndarray, dt: float) -> tuple[complex, complex] | None:
        """The image's own motion since the last frame as the robots seen in both show it, less
        the motion each was commanded (:func:`.homography.fit_similarity_known_steps`), or None;
        and, from the same fit's residuals, the noise of one sighting (robust: a median, the
        fit's four degrees of freedom counted).

        A step long next to the noise is taken at its commanded length in no assumed direction:
        fitted along the estimated headings (``z = A (z_last + v dt) + t``) as short steps still
        are, wrong headings biased the motion, which carried the anchors off, which made more
        headings wrong (a spiralling camera, no noise: 20 % of a crowd's headings reversed;
        exact with the drone's motion given). Five standing robots or more are fitted alone."""
        last = self._z_last
        if not dt > 0 or self._cmd is None:
            return None
        step = self._commanded_step(dt)
        # A step short next to the noise (or while the noise is not known yet) is taken along the
        # estimated heading, and not at all without one: its length alone is biased up by the noise.
        short = (step < 3.0 * math.sqrt(2.0 * self._sighting_var)) | (self._sighting_fits < NOISE_KNOWN_FITS)
        direction = np.where(short, self._commanded_motion() / np.where(step > 0.0, step / dt, 1.0), np.nan)
        ok = np.isfinite(step) & np.isfinite(last) & np.isfinite(z_all) & ~(short & np.isnan(direction))
        standing = ok & (step == 0.0)
        if np.count_nonzero(standing) >= MOTION_MIN_FIT:
            ok = standing  # their motion is the image's alone, exactly
        m = int(np.count_nonzero(ok))
        if m < MOTION_MIN_FIT:
            return None
        z0, z1, s, d = last[ok], z_all[ok], step[ok], direction[ok]
        fresh = self._carry_rate is not None and self._clock - self._carry_at <= DRIFT_WINDOW_S
        if fresh:
            A0, t0 = 1.0 + self._carry_rate[0] * dt, self._carry_rate[1] * dt
        else:  # the plain fit is within a step of it
            A0, t0, _ = fit_similarity_c(z0, z1)
            if A0 != A0:
                return None
        A, t, e = fit_similarity_known_steps(z0, z1, s, A0, t0, d)
        if not (cmath.isfinite(A) and cmath.isfinite(t)):
            return None
        # Each residual row is one component of two sightings' noise: 2 sigma^2 (median 0.6745 sd).
        # Not from a fit with few rows to spare: five moving robots give five rows for four
        # unknowns, and their median, scaled by 5, read the noise up to 8 times too high.
        rows = e.size
        if rows >= 4 + NOISE_SPARE_ROWS:
            var = (float(np.median(np.abs(e))) / 0.6745) ** 2 / 2.0 * rows / (rows - 4)
            self._sighting_fits += 1  # a plain mean at first: the first headings need the noise already
            self._sighting_var += max(min(1.0, dt / NOISE_TRACK_S), 1.0 / self._sighting_fits) * (var - self._sighting_var)
        # One frame pair's fit is noise over dt; the drone's motion changes slowly by comparison
        # (as for the walls' drift below): carried by it raw, a static camera's anchors and
        # stored headings random-walked. But a fixed low-pass lags a turning motion (a
        # spiralling camera, no noise: 0.007 m/s off, which reversed 16 % of a crowd's
        # headings): the gain is a Kalman filter's, in steady state, for the fit's noise against
        # a motion turning by up to CARRY_TURN_RPS, and never below the fixed one.
        # Both per component, over the robots fitted: the image velocity the motion gives them
        # (the rate's two parts together: a yaw about the image centre moves no origin) against
        # the fit's own error there (the trace of its hat matrix: 4 of the rows' variance).
        window = DRIFT_WINDOW_S
        if self._carry_rate is not None:
            noise = 2.0 * self._sighting_var * 4.0 / rows / (dt * dt)
            field = self._carry_rate[0] * z0 + self._carry_rate[1]
            change = float(np.mean(np.abs(field) ** 2)) / 2.0 * (CARRY_TURN_RPS * dt) ** 2
            # K = (sqrt(l^2 + 4 l) - l) / 2 for l = change / noise, written without cancellation
            gain = 2.0 / (1.0 + math.sqrt(1.0 + 4.0 * noise / change)) if change > 0.0 else 0.0
            window = min(DRIFT_WINDOW_S, dt / gain) if gain > 0.0 else DRIFT_WINDOW_S
        rate = _low_passed_rate((A, t), dt, self._carry_rate, self._clock - self._carry_at, window)
        if rate is None:
            return None
        self._carry_rate, self._carry_at = rate, self._clock
        return 1.0 + rate[0] * dt, rate[1] * dt

    def _commanded_step(self, dt: float) -> np.ndarray:
        """(n,) image distance each robot was commanded to cover in ``dt`` (0 standing), NaN
        where it was not commanded last frame."""
        v, _, _, height_m, idx, _ = self._cmd
        step = np.abs(v) * (dt / height_m)
        if idx is None:
            return step
        full = np.full(self.n, np.nan)
        full[idx] = step
        return full

    def _commanded_motion(self) -> np.ndarray:
        """(n,) image velocity (image units a second) each robot was commanded last frame, along
        the chord of the frame's arc (the image turns the other way to the world: its heading
        changes by -omega dt); NaN: heading unknown or not commanded."""
        v, omega, heading, height_m, idx, period_s = self._cmd
        vel = v * np.exp(1j * (heading - 0.5 * omega * period_s)) / height_m
        vel[v == 0.0] = 0.0  # standing: known to stay put, heading or not
        if idx is None:
            return vel
        full = np.full(self.n, np.nan, dtype=complex)
        full[idx] = vel
        return full

    def _carry_unseen(self, image_motion, dt: float) -> None:
        """Robots not seen keep their last place, carried along by the image's own motion."""
        self._seen_age += dt
        if image_motion is not None:
            A, t = image_motion
            self._seen_at = A * self._seen_at + t

    def _store_parked(self, parked: np.ndarray, idx) -> None:
        if idx is None:
            self._parked = parked
        else:
            # Robots not usable this frame keep their state: a parked robot missed by one frame
            # (a dropout) came back unparked and, judged then by the rule for moving robots,
            # drove off after its noisy error (6-8 cm in the suite's last 10 s).
            self._parked = self._parked.copy()  # a copy: the last TickResult may share it
            self._parked[idx] = parked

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
                    self._arc[:] = 0.0  # the commanded motion since the anchor: none yet
                    self._anchored_at[:] = self._clock
                else:
                    self._apply_turn()  # robots not seen now keep their dead-reckoned heading
                    self._heading[idx] = h
                    self._anchor[idx] = z
                    self._arc[idx] = 0.0
                    self._anchored_at[idx] = self._clock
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
            anchor, arc, at = self._anchor[sel], self._arc[sel], self._anchored_at[sel]
            anchor[seen] = z[seen]
            arc[seen] = 0.0
            at[seen] = self._clock
            self._anchor[sel], self._arc[sel], self._anchored_at[sel] = anchor, arc, at
        return h, bool(np.isfinite(h).all())

    def _heading_step(self, height_m: float, sigmas: float = HEADING_STEP_SIGMAS) -> float:
        """Ground distance (m) a robot must cover for its motion to give a heading: the
        configured step, or ``HEADING_STEP_SIGMAS`` sighting sigmas where noise needs more -- 1 px
        is 2.8 cm at 25 m, and a 5 cm step read through it gave headings off by up to 90 degrees
        (the filter then steered the wrong way: 0.91-0.98 safety radii)."""
        return max(self.params.motion_min_step_m, sigmas * math.sqrt(self._sighting_var) * height_m)

    def _motion_update(self, z: np.ndarray, sel, height_m: float) -> np.ndarray:
        """Heading from the displacement since a per-robot anchor, against the motion it was
        commanded since (:meth:`_advance_arc`), refreshed once a step of ``_heading_step`` has been
        both commanded and seen: slow robots still accumulate a measurable step, and between
        fixes the last estimate is dead-reckoned by the commanded turn rate. Anchors move with
        the image's own motion (the drone's, else :meth:`_seen_motion`'s). Marker headings
        (``heading = "measured"``) need none of it, and are the safer choice: under pixel noise
        headings from motion are still off by tens of degrees at times (see the README)."""
        self._advance_arc()
        anchor = self._anchor[sel]
        arc = self._arc[sel]
        fine = self._heading_step(height_m) / height_m
        rough_step = self._heading_step(height_m, ROUGH_STEP_SIGMAS) / height_m
        # No heading yet: a rough one from a short step, and probe speed until a step long enough
        # for a fine one (a probe needs room for its whole step, and noise makes that long).
        was_rough = self._rough[sel]
        unknown = np.isnan(self._heading[sel])
        step = np.where(unknown, rough_step, fine)
        # The chord of a turning robot's path points between its old heading and its new one (up
        # to 1.5 rad off at 3 rad/s over a step): the commanded motion since the anchor, turned
        # as the robot turned, says by how much, and which way it drove (backwards too).
        # A step is one commanded as long (noise alone moves a sighting 4 sigma now and then: a
        # probe 2 cm along took a heading 129 degrees off from it) and seen about as long (a
        # swapped or misplaced sighting is not); a robot moved uncommanded (pushed) is one seen
        # the step and 6 sigma off.
        chord = heading_from_motion(anchor, z, 0.0)
        seen = np.abs(z - anchor)
        sigma = math.sqrt(self._sighting_var)
        # (Without the image's own motion -- a team too small to fit it, a drone that does not
        # report it -- the sighting moves with the camera too: then the commanded step alone.)
        driven = (np.abs(arc) >= step) & (~self._carried | (np.abs(seen - np.abs(arc)) <= 0.5 * np.abs(arc) + 6.0 * sigma))
        pushed = (np.abs(arc) < 0.5 * step) & (seen >= step + 6.0 * sigma) & (self._sighting_fits >= NOISE_KNOWN_FITS)
        # A push says where a robot went, not which way it faces (taking its chord for the
        # heading, half of those headings were reversed under 1 px: fit error, swapped ids): it
        # is only anchored afresh, for the next commanded step.
        fix = np.where(driven, wrap_angle(chord - np.angle(arc)), np.nan)
        moved = ~np.isnan(fix)
        stuck = (np.abs(arc) >= 3.0 * step) & ~moved  # commanded far and not seen to go: start again
        anchor[stuck] = z[stuck]
        arc[stuck] = 0.0
        h = self._heading[sel]
        h = np.where(moved, fix, h)
        # A standing robot's anchor drifts off its sighting by the image-motion fit's error,
        # which adds up (under 1 px and a spiralling camera half the headings taken as pushes
        # were reversed): a push is one seen within PUSH_WINDOW_S, and a robot commanded nothing
        # for longer since its anchor (its arc exactly zero) is anchored afresh; a slow one keeps
        # its anchor until its step is made.
        anchored_at = self._anchored_at[sel]
        stale = (arc == 0.0) & (self._clock - anchored_at > PUSH_WINDOW_S)
        renew = moved | pushed | np.isnan(anchor) | stale
        anchor[renew] = z[renew]
        arc[renew] = 0.0
        anchored_at[renew | stuck] = self._clock
        self._anchor[sel] = anchor
        self._arc[sel] = arc
        self._anchored_at[sel] = anchored_at
        self._rough[sel] = np.where(moved, unknown & (fine > rough_step), was_rough & ~unknown)
        return h

    def _advance_arc(self) -> None:
        """Add last frame's command to every robot's commanded motion since its anchor (once a
        frame): ``S <- |A| (S exp(i w dt) + v dt / H exp(i w dt / 2))``, the image heading turning
        by ``-w dt`` (mirrored) and the image zooming by ``|A|``."""
        dt, self._arc_dt = self._arc_dt, 0.0
        if not dt > 0 or self._cmd is None:
            return
        v, omega, _, height_m, idx, _ = self._cmd
        turn = np.exp(1j * omega * dt)
        step = (v * dt / height_m) * np.exp(0.5j * omega * dt)
        if idx is None:
            self._arc = self._arc_scale * (self._arc * turn + step)
        else:
            self._arc[idx] = self._arc_scale * (self._arc[idx] * turn + step)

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
