"""Misdetections out before the homography fit: a robust frame-to-frame check of every detection.

A wrong position or a swapped id cannot be told apart in the current-to-*target* fit: early on
every robot is far from its target slot, so a big residual there is normal. Between two
*consecutive frames* it is not: the whole image moves by one similarity (the camera's motion)
and each robot at most ``v_max dt`` on top. So each frame this gate fits that frame-to-frame
similarity robustly (RANSAC over two-point hypotheses, scored by how many detections agree
within the motion bound, then least squares on the agreeing set) and drops detections that
disagree. The control homography is then fitted, by least squares, to the survivors only.

* A robot seen for the first time (or again after ``track_timeout_s``) must show up twice in
  agreement before it is used: one random misdetection cannot start a track.
* A robot tracked but missing or rejected this frame is *coasted* for up to ``coast_s``: its
  last position carried along by the image motion, its last heading turned with it. Longer
  than that it is reported missing and the controller holds that robot alone.
* Fewer than three robots to compare: no frame-to-frame fit (two points fit a similarity
  exactly, whatever was detected); each tracked robot is checked against its own track alone,
  with room for the fastest the camera can move the image.

Pure: complex image points in, filtered points out; no clock, no I/O.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

import numpy as np

from .homography import fit_similarity_c

_NAN_C: complex = complex(float("nan"), float("nan"))  # a missing point: both parts NaN
_NO_POINTS: np.ndarray = np.zeros((0, 2))
_NO_POINTS.flags.writeable = False
_NO_IDS: np.ndarray = np.zeros(0, dtype=np.int64)
_NO_IDS.flags.writeable = False


@dataclass(frozen=True)
class GateParams:
    """``margin_m``: ground distance allowed on top of ``v_max dt`` (noise, the camera's own
    motion not fitting a similarity exactly); ``v_max``: fastest a robot drives (m/s)."""

    enabled: bool = True
    v_max: float = 1.0
    margin_m: float = 0.25
    coast_s: float = 0.2
    track_timeout_s: float = 1.0
    hypotheses: int = 64  # random two-point hypotheses when there are more pairs than this
    # How fast the image itself may turn and zoom (the camera's yaw rate, its climb rate over
    # its height): two points always fit *some* similarity, so a two-point hypothesis must also
    # be a motion the drone can make in dt. Without this, one outlier among three ties the vote.
    # (A least-squares fit that every robot agrees with needs no such bound.)
    max_turn_rps: float = 4.0
    max_zoom_per_s: float = 1.0
    camera_speed_mps: float = 5.0  # the drone's horizontal speed limit


@dataclass(slots=True)
class GateResult:
    points: np.ndarray  # (N, 2) what the controller should use (NaN: missing)
    heading: np.ndarray | None  # (N,) headings, coasted where the points are
    rejected: np.ndarray  # (N,) bool: detected but disagreeing with the image motion
    coasted: np.ndarray  # (N,) bool: not usable this frame, carried from the last one
    pending: np.ndarray  # (N,) bool: new, waiting for a second agreeing detection
    motion: tuple[complex, complex] | None  # the fitted frame-to-frame motion p_now = A p_prev + t
    # (M, 2) calibrated points: where robots the gate has no track for were detected, this frame
    # and (carried by the motion) the last -- not usable yet, but maybe robots all the same
    untracked: np.ndarray = field(default_factory=lambda: _NO_POINTS)
    untracked_ids: np.ndarray = field(default_factory=lambda: _NO_IDS)  # (M,) the robot each sighting is of


class DetectionGate:
    """Per-robot tracks in image coordinates; :meth:`filter` runs one frame."""

    def __init__(self, n: int, params: GateParams | None = None, seed: int = 0):
        self.n = n
        self.params = params or GateParams()
        self.rng = np.random.default_rng(seed)
        self._last = np.full(n, np.nan, dtype=complex)  # last accepted (or coasted) position
        self._age = np.full(n, np.inf)  # seconds since the last accepted detection
        self._heading = np.full(n, np.nan)
        self._candidate = np.full(n, np.nan, dtype=complex)  # last frame's unused detection
        self._all_fresh = False  # every robot accepted last frame (the steady-state fast path)
        self._last_sum = 0j

    def reset(self) -> None:
        self.__init__(self.n, self.params)

    def filter(self, points: np.ndarray, height_m: float, dt: float, heading: np.ndarray | None = None,
               view: tuple[float, float, float, float] | None = None) -> GateResult:
        """``points`` (N, 2) calibrated image points of this frame (NaN rows: not detected),
        ``height_m`` the camera height, ``dt`` seconds since the previous frame. ``view``
        ``(x0, x1, y0, y1)``: where the detector can see (calibrated); a robot whose coasted
        place falls outside it has left the image, not been missed, and is not coasted."""
        p = self.params
        n = self.n
        z = np.ascontiguousarray(points, dtype=np.float64).view(np.complex128).reshape(n)
        h = None if heading is None else np.asarray(heading, dtype=np.float64)
        if not p.enabled:
            none = np.zeros(n, dtype=bool)
            return GateResult(np.asarray(points, dtype=float), h, none, none, none, None)
        self._age += dt
        fast = self._steady(z, h, height_m, dt)
        if fast is not None:
            return fast
        tracked = np.isfinite(self._last) & (self._age <= p.track_timeout_s)
        self._last[~tracked] = np.nan
        ref = np.where(tracked, self._last, self._candidate)  # where each robot was last frame
        age = np.where(tracked, self._age, dt)
        detected = np.isfinite(z)
        both = detected & np.isfinite(ref)
        tol = (p.v_max * age + p.margin_m) / height_m  # per robot, image units
        motion = None
        idx = np.flatnonzero(both)
        if idx.size >= 3:
            use = np.zeros(n, dtype=bool)
            A, t, agree_idx = self._robust_motion(ref[idx], z[idx], tol[idx], max(float(age[idx].max()), dt))
            if A == A:
                motion = (A, t)
                use[idx[agree_idx]] = True
            # else no majority agrees on any plausible motion: trust nobody this frame (tracks
            # coast; if it lasts, they time out and start again from two agreeing sightings).
        else:
            # Too few to compare with each other: each tracked robot is checked against its own
            # track alone, with room for the fastest the camera can move the image.
            reach = tol + (p.camera_speed_mps * age / height_m
                           + (p.max_turn_rps + p.max_zoom_per_s) * age * np.abs(np.nan_to_num(ref)))
            # ref is the track, or last frame's candidate (a new track needs two sightings that
            # agree, as in the fit: one misdetection cannot start one); NaN on either side: unused
            use = np.abs(z - ref) <= reach
        # A tracked robot rejected twice in a row at two places that agree with each other is
        # where it really is (its track went wrong): start the track again from there.
        cand = self._candidate if motion is None else motion[0] * self._candidate + motion[1]
        reseed = detected & tracked & ~use & np.isfinite(cand) & (np.abs(z - cand) <= tol)
        use |= reseed
        rejected = detected & tracked & ~use
        pending = detected & ~tracked & ~use
        # A robot with no track yet is still somewhere: at one of its last two sightings, unless
        # both were misdetections. They go to the safety filter as obstacles (a robot whose
        # sightings alternated with outliers never got a track, and one driven at it did not
        # slow: 0.996 safety radii at 10 Hz).
        before = ~tracked & ~use & np.isfinite(cand)
        seen = np.concatenate([z[pending], cand[before]])
        untracked = np.column_stack([seen.real, seen.imag]) if seen.size else _NO_POINTS
        untracked_ids = np.concatenate([np.flatnonzero(pending), np.flatnonzero(before)]) if seen.size else _NO_IDS
        # Tracks: accept, coast, or start a candidate.
        self._last[use] = z[use]
        self._age[use] = 0.0
        # Every detection not used is remembered for one frame: a second sighting that agrees
        # starts (or restarts) that robot's track.
        self._candidate = np.where(detected & ~use, z, _NAN_C)
        if h is not None:
            seen_h = use & np.isfinite(h)
            self._heading[seen_h] = h[seen_h]
        out = np.where(use, z, _NAN_C)
        coast = tracked & ~use & (self._age <= p.coast_s)
        if motion is not None:
            A, t = motion
            moved = tracked & ~use
            self._last[moved] = A * self._last[moved] + t
            self._heading[moved] += np.angle(A)
        if view is not None and coast.any():
            c = self._last
            coast &= (c.real >= view[0]) & (c.real <= view[1]) & (c.imag >= view[2]) & (c.imag <= view[3])
        out[coast] = self._last[coast]
        h_out = None
        if h is not None:
            h_out = np.where(use, h, np.nan)
            h_out[coast] = self._heading[coast]
        pts = np.column_stack([out.real, out.imag])
        self._all_fresh = bool(use.all())
        if self._all_fresh:
            self._last_sum = complex(self._last.sum())
        return GateResult(pts, h_out, rejected, coast, pending, motion, untracked, untracked_ids)

    def _steady(self, z: np.ndarray, h: np.ndarray | None, height_m: float, dt: float) -> GateResult | None:
        """Almost every frame: every robot tracked and seen last frame, all seen now, all moved
        with one plausible motion. Checked with a handful of whole-array operations; None when
        anything is off (the general path then sorts it out). Not for one or two robots: two
        points fit a similarity exactly, whatever was detected (a swap, an outlier), so each is
        checked against its own track there."""
        if not self._all_fresh or self.n < 3:
            return None
        total = z.sum()
        if not (math.isfinite(total.real) and math.isfinite(total.imag)):
            return None
        last = self._last
        A, t, _ = fit_similarity_c(last, z, complex(self._last_sum) / self.n, complex(total) / self.n)
        if A != A:
            return None
        tol = (self.params.v_max * dt + self.params.margin_m) / height_m
        if np.abs(A * last + t - z).max() > tol:
            return None
        self._last = z.copy()
        self._last_sum = total
        self._age[:] = 0.0
        if h is not None:
            self._heading = h.copy()
        none = np.zeros(self.n, dtype=bool)
        return GateResult(np.column_stack([z.real, z.imag]), h, none, none, none, (A, t))

    def _plausible(self, A, span_s: float):
        """Whether image motion(s) ``A`` are a turn and zoom the camera can make in ``span_s``."""
        p = self.params
        if isinstance(A, complex):  # one motion: plain floats, no array overhead
            r = abs(A)
            return (r > 0 and abs(math.log(r)) <= 0.02 + p.max_zoom_per_s * span_s
                    and abs(cmath.phase(A)) <= 0.02 + p.max_turn_rps * span_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            zoom = np.abs(np.log(np.abs(A)))
        return (zoom <= 0.02 + p.max_zoom_per_s * span_s) & (np.abs(np.angle(A)) <= 0.02 + p.max_turn_rps * span_s)

    def _robust_motion(self, a: np.ndarray, b: np.ndarray, tol: np.ndarray,
                       span_s: float) -> tuple[complex, complex, np.ndarray]:
        """Similarity ``b ~ A a + t`` agreed by the most points (each within its ``tol``) among
        the plausible ones; returns ``(A, t, indices that agree)``. Least squares first: when
        everything agrees, as on almost every frame, that is the answer and nothing is drawn."""
        A, t, _ = fit_similarity_c(a, b)
        if A == A:  # everyone agreeing on one motion is evidence enough, however fast it is
            r = np.abs(A * a + t - b)
            if (r <= tol).all():
                return A, t, np.arange(a.size)
        m = a.size
        i, j = np.triu_indices(m, k=1)
        if i.size > self.params.hypotheses:
            pick = self.rng.choice(i.size, self.params.hypotheses, replace=False)
            i, j = i[pick], j[pick]
        da = a[j] - a[i]
        ok = np.abs(da) > 0
        i, j, da = i[ok], j[ok], da[ok]
        if i.size == 0:
            return complex("nan"), complex("nan"), np.zeros(0, dtype=int)
        A_h = (b[j] - b[i]) / da  # (H,) two-point similarities
        keep = self._plausible(A_h, span_s)
        if not keep.any():
            return complex("nan"), complex("nan"), np.zeros(0, dtype=int)
        A_h, i = A_h[keep], i[keep]
        t_h = b[i] - A_h * a[i]
        res = np.abs(A_h[:, None] * a[None, :] + t_h[:, None] - b[None, :])  # (H, M)
        votes = (res <= tol[None, :]).sum(axis=1)
        best = int(np.argmax(votes - 1e-9 * res.sum(axis=1) / (res.sum() + 1e-300)))
        inl = np.flatnonzero(res[best] <= tol)
        if inl.size < max(2, m // 2 + 1):
            return complex("nan"), complex("nan"), np.zeros(0, dtype=int)  # no majority: no verdict
        A, t, _ = fit_similarity_c(a[inl], b[inl])
        r = np.abs(A * a + t - b)
        return A, t, np.flatnonzero(r <= tol)
