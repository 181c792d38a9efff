"""Keeping a drone's robots in its image (``trajectory.keep_in_view``): a planar correction
and a climb, from the image alone.

The drone answers for some robots (:class:`.multicam.Responsibility`). Their calibrated image
points span a box; the image, less ``margin`` of its shorter side on every border, is where they
must stay. Moving the camera by ``d`` metres along image axis ``x`` moves every point by
``-d / h`` along it, so the shift that brings the box back inside is, per axis, how far it sticks
out (in metres: ``h`` times the calibrated overhang); the drone flies that way at ``gain`` per
second, never faster than ``max_speed``. It starts already at twice the margin: a robot driving
at ``v`` runs ``v / gain`` ahead of a proportional follower, and that lag must fit in the
margin. A box larger than the margin box cannot be fixed by a shift: it is
centred and the drone climbs, to the height at which it fits (``h * extent / room``), never above
``max_height``; with room to spare it sinks back towards its planned height.

Pure: the caller turns the image-axis velocity into the world with the drone's yaw
(:func:`image_to_world`) and integrates it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class KeepParams:
    margin: float = 0.1  # share of the image's shorter side kept free on every border
    gain: float = 2.0  # 1/s: metres of overhang -> m/s
    max_speed: float = 1.5  # m/s of correction
    max_height: float = 20.0  # m
    nominal_height: float = 20.0  # m: the planned height it returns to
    climb_rate: float = 0.5  # m/s up or down at most


@dataclass(frozen=True)
class Correction:
    vx: float  # m/s along the image's +x axis
    vy: float  # m/s along the image's +y axis
    climb: float  # m/s, up positive
    fits: bool  # the robots fit inside the margin box at the present height


def correction(points: np.ndarray, box: Box, height_m: float, params: KeepParams) -> Correction:
    """The correction for responsible robots at calibrated ``points`` (M,) complex (NaN
    ignored) in an image of extent ``box``, taken from ``height_m``."""
    z = points[np.isfinite(points)]
    if z.size == 0:
        sink = _towards(params.nominal_height - height_m, params.climb_rate)
        return Correction(0.0, 0.0, sink, True)
    x0, x1, y0, y1 = box
    k = 2.0 * params.margin * min(x1 - x0, y1 - y0)
    bx0, bx1, by0, by1 = x0 + k, x1 - k, y0 + k, y1 - k
    lo_x, hi_x, lo_y, hi_y = float(z.real.min()), float(z.real.max()), float(z.imag.min()), float(z.imag.max())
    off_x = _overhang(lo_x, hi_x, bx0, bx1)
    off_y = _overhang(lo_y, hi_y, by0, by1)
    vx, vy = params.gain * off_x * height_m, params.gain * off_y * height_m
    speed = math.hypot(vx, vy)
    if speed > params.max_speed:
        vx, vy = vx * params.max_speed / speed, vy * params.max_speed / speed
    # The height at which the spread fills the room: what a climb must reach.
    fill = max((hi_x - lo_x) / (bx1 - bx0), (hi_y - lo_y) / (by1 - by0))
    fits = fill <= 1.0
    need = height_m * fill * 1.05  # a little above: the climb should not end at the edge
    goal_h = min(max(params.nominal_height, need), params.max_height)
    climb = _towards(goal_h - height_m, params.climb_rate) if (need > height_m or fill < 0.8) else 0.0
    return Correction(vx, vy, climb, fits)


def _overhang(lo: float, hi: float, b0: float, b1: float) -> float:
    if hi - lo > b1 - b0:
        return 0.5 * (lo + hi) - 0.5 * (b0 + b1)  # too wide for a shift: centre it
    if lo < b0:
        return lo - b0
    if hi > b1:
        return hi - b1
    return 0.0


def _towards(delta: float, rate: float) -> float:
    return max(-rate, min(rate, delta))


def image_to_world(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    """An image-axis velocity (m/s) in the world: image +x lies along ``(cos yaw, sin yaw)``,
    image +y along ``(sin yaw, -cos yaw)`` (the image is the ground seen mirrored)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return vx * c + vy * s, vx * s - vy * c


class ViewKeeper:
    """One drone's correction, integrated: a planar offset from its planned path (world metres)
    and its height, stepped with :meth:`follow` once per frame or setpoint."""

    def __init__(self, params: KeepParams):
        self.params = params
        self.dx = self.dy = 0.0
        self.height = params.nominal_height
        self.fits = True

    def follow(self, points: np.ndarray, box: Box, yaw: float, dt: float) -> None:
        """Step by ``dt`` for the robots it keeps, at calibrated ``points`` (M,) complex, in an
        image of extent ``box`` with its +x axis at world angle ``yaw``."""
        c = correction(points, box, self.height, self.params)
        wx, wy = image_to_world(c.vx, c.vy, yaw)
        self.dx += wx * dt
        self.dy += wy * dt
        self.height = min(max(self.height + c.climb * dt, 1.0), self.params.max_height)
        self.fits = c.fits
