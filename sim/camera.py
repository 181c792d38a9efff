"""A calibrated pinhole camera looking straight down from height d, moving in the plane.

World: metres, z up. The camera's pose is ``(x, y, yaw)`` at height ``d``; ``yaw`` is the world
angle (counter-clockwise from +x) of the image's +x axis. The optical axis points down (-z), so
with OpenCV's camera axes (x right, y down, z forward) the image +y axis lies along
``(sin yaw, -cos yaw)`` in the world: the image is the ground seen mirrored, which the
controller undoes at its edge (``skyherd.services.core.frames``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, no distortion (the simulated lens is ideal)."""

    width: int = 1280
    height: int = 720
    fx: float = 900.0
    fy: float = 900.0
    cx: float = 640.0
    cy: float = 360.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx],
                         [0.0, self.fy, self.cy],
                         [0.0, 0.0, 1.0]])

    def to_calibrated(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> calibrated image coordinates ``K^-1 (u, v, 1)``."""
        return np.column_stack([(pixels[:, 0] - self.cx) / self.fx, (pixels[:, 1] - self.cy) / self.fy])

    def to_pixels(self, calibrated: np.ndarray) -> np.ndarray:
        """Calibrated image coordinates (N, 2) -> pixels."""
        return np.column_stack([calibrated[:, 0] * self.fx + self.cx, calibrated[:, 1] * self.fy + self.cy])

    def view_box(self) -> tuple[float, float, float, float]:
        """The image's extent in calibrated coordinates, ``(x0, x1, y0, y1)``."""
        return (-self.cx / self.fx, (self.width - self.cx) / self.fx,
                -self.cy / self.fy, (self.height - self.cy) / self.fy)

    def in_view(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Mask of pixels inside the image, at least ``margin_px`` from its border."""
        u, v = pixels[:, 0], pixels[:, 1]
        return ((u >= margin_px) & (u < self.width - margin_px) & (v >= margin_px) & (v < self.height - margin_px))


@dataclass(frozen=True)
class CameraPose:
    """Planar pose of the downward camera: position (m), yaw (rad), height above ground (m)."""

    x: float
    y: float
    yaw: float
    height: float


def project(world_xy: np.ndarray, pose: CameraPose) -> np.ndarray:
    """World points on the ground (N, 2) -> calibrated image points (N, 2).

    ``p = ([cos yaw, sin yaw], [sin yaw, -cos yaw]) (P - c) / d``.
    """
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    dx = world_xy[:, 0] - pose.x
    dy = world_xy[:, 1] - pose.y
    inv_d = 1.0 / pose.height
    return np.column_stack([(c * dx + s * dy) * inv_d, (s * dx - c * dy) * inv_d])


def unproject(image_xy: np.ndarray, pose: CameraPose) -> np.ndarray:
    """Calibrated image points (N, 2) -> world ground points; inverse of :func:`project`."""
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    a = image_xy[:, 0] * pose.height
    b = image_xy[:, 1] * pose.height
    # The projection matrix is symmetric and its own inverse (a reflection).
    return np.column_stack([pose.x + c * a + s * b, pose.y + s * a - c * b])


def heading_to_image(phi_world: np.ndarray, pose: CameraPose) -> np.ndarray:
    """World heading (paper's convention, forward ``(-sin phi, cos phi)``) -> image heading
    ``atan2(dy, dx)`` of the forward direction in image axes."""
    fx, fy = -np.sin(phi_world), np.cos(phi_world)
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    return np.arctan2(s * fx - c * fy, c * fx + s * fy)


def footprint_in_view(intr: Intrinsics, pose: CameraPose) -> np.ndarray:
    """The ground corners (4, 2) of the camera's field of view, for plots."""
    px = np.array([[0.0, 0.0], [intr.width, 0.0], [intr.width, intr.height], [0.0, intr.height]])
    return unproject(intr.to_calibrated(px), pose)
