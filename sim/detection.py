"""What a marker detector would report for a frame: the projection of every robot, with the
faults of a real one -- pixel noise, dropouts, wrong positions (outliers) and swapped ids.

Output is indexed by robot id: calibrated image points (N, 2) with NaN rows for robots not
detected, and image headings (N,) (NaN where not measured).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import CameraPose, Intrinsics, heading_to_image, project
from .kinematics import COMPILED_FROM, compiled_sim


@dataclass(frozen=True)
class DetectionNoise:
    """``pixel_std``: Gaussian position noise (px); ``heading_std_deg``: heading noise;
    ``dropout``: per-robot probability of a missed detection; ``outlier``: probability that a
    detection lands at a uniformly random place in the image; ``swap``: per-frame probability
    that two random robots' ids are exchanged; ``margin_px``: robots nearer the border than this
    (their marker cut off) are not detected; ``frame_drop``: probability that a whole frame is
    lost (the caller asks :func:`frame_dropped`)."""

    pixel_std: float = 0.0
    heading_std_deg: float = 0.0
    dropout: float = 0.0
    outlier: float = 0.0
    swap: float = 0.0
    margin_px: float = 10.0
    frame_drop: float = 0.0


def frame_dropped(noise: DetectionNoise, rng: np.random.Generator) -> bool:
    """Whether this frame never reaches the controller (a lost or corrupt frame)."""
    return noise.frame_drop > 0 and rng.random() < noise.frame_drop


def detect(world_pose: np.ndarray, cam: CameraPose, intr: Intrinsics, noise: DetectionNoise,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Simulated detections of robots at ``world_pose`` (N, 3) from camera ``cam``.

    Returns ``(points, headings)`` in calibrated image coordinates / image angles.
    """
    n = world_pose.shape[0]
    m = noise.margin_px
    kernel = compiled_sim() if n >= COMPILED_FROM else None
    if kernel is not None:
        pix, heading, visible = kernel.seen_from(
            np.ascontiguousarray(world_pose, dtype=float), float(cam.x), float(cam.y), float(np.cos(cam.yaw)),
            float(np.sin(cam.yaw)), 1.0 / cam.height, float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy),
            float(m), float(intr.width - m), float(intr.height - m))
    else:
        pix = intr.to_pixels(project(world_pose[:, :2], cam))
        heading = heading_to_image(world_pose[:, 2], cam)
        visible = intr.in_view(pix, m)
    if noise.pixel_std > 0:
        pix = pix + rng.normal(0.0, noise.pixel_std, size=pix.shape)
    if noise.heading_std_deg > 0:
        heading = heading + rng.normal(0.0, np.radians(noise.heading_std_deg), size=n)
    if noise.outlier > 0:
        wrong = rng.random(n) < noise.outlier
        pix[wrong] = rng.random((int(wrong.sum()), 2)) * (intr.width, intr.height)
    if noise.swap > 0 and n >= 2 and rng.random() < noise.swap:
        a, b = rng.choice(n, size=2, replace=False)
        pix[[a, b]] = pix[[b, a]]
        heading[[a, b]] = heading[[b, a]]
    if noise.dropout > 0:
        visible &= rng.random(n) >= noise.dropout
    if kernel is not None:
        return kernel.calibrated(pix, heading, visible, float(intr.fx), float(intr.fy), float(intr.cx),
                                 float(intr.cy)), heading
    points = intr.to_calibrated(pix)
    points[~visible] = np.nan
    heading[~visible] = np.nan
    return points, heading


def ideal(world_pose: np.ndarray, cam: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """A perfect detector: every robot's calibrated image point and image heading, no view
    limits. ``world_pose`` (N, 3) -> ((N, 2), (N,))."""
    return project(world_pose[:, :2], cam), heading_to_image(world_pose[:, 2], cam)
