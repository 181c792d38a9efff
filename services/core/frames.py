"""Frame conventions of the controller core, and the conversions at its edges.

Three frames appear, and each function in the core says which one it works in:

* **image** — calibrated (normalised) image coordinates in OpenCV's convention: ``x`` to the
  right, ``y`` down, origin at the principal point, ``p = K^-1 (u, v, 1)``. Detections, the target,
  the homographies and the goals p^d live here, exactly as in the paper's eqs. (3)-(7).
  A heading in this frame is the image angle of the robot's forward direction,
  ``atan2(dy, dx)`` with the image axes (what a marker detector reports).
* **plan** — the image with its ``y`` axis flipped: ``q = (x, -y)``. A camera looking straight
  down sees the ground mirrored in image coordinates (pitfall 2 of the design card); in the plan
  frame it is a rotated, scaled copy of the world with the same handedness, so angles, turning
  directions and the unicycle model (8) read as in the world. The paper's ``rho_m, psi_m,
  alpha_m`` (10)-(12) are defined here; the controller evaluates the law (13) and the avoidance
  term (14)-(16) from image-frame inputs through the identities derived in :mod:`.control` and
  :mod:`.avoidance` (a plan angle is ``-h - pi/2`` for image angle ``h``), which saves the
  conversions on the hot path.
* **world** — metres, ``x``/``y`` in the ground plane, ``z`` up (seen only by the simulator).
  A robot's heading ``phi`` is the paper's: the angle from the world ``+y`` axis to the robot's
  forward axis, counter-clockwise, so forward is ``(-sin phi, cos phi)`` (eq. 8).

The plan frame uses the paper's angle convention too: ``angle(v) = atan2(-v_x, v_y)``.
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi).

    >>> float(wrap_angle(3 * np.pi / 2))
    -1.5707963267948966
    """
    return (a + np.pi) % TWO_PI - np.pi


def image_to_plan(p: np.ndarray) -> np.ndarray:
    """Image (x right, y down) -> plan (x right, y up): ``q = (x, -y)``. Shape (..., 2)."""
    q = np.array(p, dtype=float, copy=True)
    q[..., 1] *= -1.0
    return q


def image_heading_to_plan(heading_img: np.ndarray) -> np.ndarray:
    """Image heading ``atan2(dy, dx)`` -> plan heading ``phi_m`` in the paper's convention.

    Forward in the image is ``(cos h, sin h)``; in the plan frame ``(cos h, -sin h)``;
    ``phi_m = atan2(-fx, fy) = atan2(-cos h, -sin h)``.

    >>> abs(round(float(image_heading_to_plan(np.float64(-np.pi / 2))), 6))  # image "up" is plan +y
    0.0
    """
    return np.arctan2(-np.cos(heading_img), -np.sin(heading_img))


def plan_heading_to_image(phi_m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`image_heading_to_plan`: forward ``(-sin phi, cos phi)`` in plan
    is ``(-sin phi, -cos phi)`` in the image."""
    return np.arctan2(-np.cos(phi_m), -np.sin(phi_m))
