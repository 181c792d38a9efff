"""A square fiducial's four corners -> the robot's image position and heading.

Corners come in ArUco's order -- top-left, top-right, bottom-right, bottom-left of the marker as
printed -- already in calibrated image coordinates (OpenCV image axes: x right, y down). The
robot's forward direction is the marker's "up" (from its bottom edge towards its top edge), the
heading ``atan2(dy, dx)`` of that direction in the image: the same image-heading convention as
:func:`skyherd.sim.camera.heading_to_image`, the paper's phi_m "computed directly from the image".
"""

from __future__ import annotations

import numpy as np


def marker_centres(corners: np.ndarray) -> np.ndarray:
    """Centres (M, 2) of markers with ``corners`` (M, 4, 2): the mean of the four corners.

    Exact under an affine view -- a camera looking down at a marker a few pixels across sees no
    perspective within it worth the name -- and it weighs the four corners' errors equally
    (the diagonals' intersection, exact under any homography, amplifies them: 0.10 px mean
    error against 0.04 px on rendered frames).

    >>> sq = np.array([[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]])
    >>> marker_centres(sq).tolist()
    [[1.0, 1.0]]
    """
    return np.asarray(corners, dtype=float).mean(axis=1)


def marker_headings(corners: np.ndarray) -> np.ndarray:
    """Image headings (M,) of markers with ``corners`` (M, 4, 2): the angle of the vector from
    the bottom edge's midpoint to the top edge's midpoint.

    >>> up = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]])  # printed upright
    >>> float(np.degrees(marker_headings(up))[0])  # image "up" is -y
    -90.0
    """
    c = np.asarray(corners, dtype=float)
    fwd = (c[:, 0] + c[:, 1]) - (c[:, 2] + c[:, 3])
    return np.arctan2(fwd[:, 1], fwd[:, 0])


def marker_side(corners: np.ndarray) -> np.ndarray:
    """Mean side length (M,) of each marker, in the corners' units."""
    c = np.asarray(corners, dtype=float)
    return np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).mean(axis=1)
