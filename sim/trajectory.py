"""Planar trajectories of the camera drone: static, circle, spiral, waypoints.

Each maps time (s) to ``(x, y, yaw)`` in the world (metres, radians); the height is constant.
``yaw`` is the image +x axis direction: ``yaw0 + yaw_rate * t``, or, with ``yaw_follows_path``,
the direction of travel plus ``yaw0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """A camera path. ``kind`` in {static, circle, spiral, waypoints}.

    * static: at ``center``.
    * circle: radius ``radius_m`` about ``center`` at ``speed_mps`` along the path, starting at
      angle ``phase_deg``, counter-clockwise (``clockwise`` flips it).
    * spiral: radius grows linearly (rate k) from ``radius_m`` to ``radius_end_m`` over
      ``duration_s`` at ``speed_mps`` along the path: tangential speed ``v = sqrt(speed^2 - k^2)``,
      closed form ``theta = v/k ln(r(t)/r0)``; afterwards it keeps circling at ``radius_end_m``.
    * waypoints: straight legs through ``waypoints`` at ``speed_mps``; loops if ``loop``.
    """

    kind: str = "static"
    center: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.0
    radius_end_m: float = 0.0
    duration_s: float = 1.0
    speed_mps: float = 0.0
    phase_deg: float = 0.0
    clockwise: bool = False
    waypoints: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    loop: bool = True
    yaw0_deg: float = 0.0
    yaw_rate_dps: float = 0.0
    yaw_follows_path: bool = False

    def pose(self, t: float) -> tuple[float, float, float]:
        """``(x, y, yaw)`` at time ``t``."""
        x, y, heading = self._position(t)
        yaw0 = np.radians(self.yaw0_deg)
        if self.yaw_follows_path:
            yaw = heading + yaw0
        else:
            yaw = yaw0 + np.radians(self.yaw_rate_dps) * t
        return float(x), float(y), float((yaw + np.pi) % (2 * np.pi) - np.pi)

    def _position(self, t: float) -> tuple[float, float, float]:
        cx, cy = self.center
        sign = -1.0 if self.clockwise else 1.0
        phase = np.radians(self.phase_deg)
        if self.kind == "static":
            return cx, cy, 0.0
        if self.kind == "circle":
            theta = phase + sign * self.speed_mps * t / self.radius_m
            return cx + self.radius_m * np.cos(theta), cy + self.radius_m * np.sin(theta), theta + sign * np.pi / 2
        if self.kind == "spiral":
            k = (self.radius_end_m - self.radius_m) / self.duration_s
            r = max(self.radius_m + k * min(t, self.duration_s), 1e-9)
            v_t = np.sqrt(max(self.speed_mps**2 - k * k, 0.0))
            if abs(k) < 1e-12:
                theta = v_t * t / self.radius_m
            else:
                theta = v_t / k * np.log(r / self.radius_m)
                theta += max(t - self.duration_s, 0.0) * self.speed_mps / r  # keeps circling after
            theta = phase + sign * theta
            return cx + r * np.cos(theta), cy + r * np.sin(theta), theta + sign * np.pi / 2
        if self.kind == "waypoints":
            return self._along_waypoints(t)
        raise ValueError(f"unknown trajectory kind {self.kind!r}")

    def _along_waypoints(self, t: float) -> tuple[float, float, float]:
        pts = np.asarray(self.waypoints, dtype=float)
        if len(pts) == 1 or self.speed_mps == 0.0:
            return pts[0, 0], pts[0, 1], 0.0
        if self.loop:
            pts = np.vstack([pts, pts[:1]])
        legs = np.diff(pts, axis=0)
        lengths = np.hypot(legs[:, 0], legs[:, 1])
        total = lengths.sum()
        s = self.speed_mps * t
        s = s % total if self.loop else min(s, total)
        ends = np.cumsum(lengths)
        k = min(int(np.searchsorted(ends, s, side="right")), len(legs) - 1)
        start = ends[k] - lengths[k]
        frac = 0.0 if lengths[k] == 0 else (s - start) / lengths[k]
        x, y = pts[k] + frac * legs[k]
        return x, y, float(np.arctan2(legs[k, 1], legs[k, 0]))
