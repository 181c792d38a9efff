"""Pixels -> detections: the calibrated camera model and the ArUco marker detector.

* :class:`CameraModel` -- intrinsics and lens distortion, read from (and written to) the YAML
  file OpenCV's calibration tools produce (``camera_matrix``, ``distortion_coefficients``,
  ``image_width``, ``image_height``).
* :class:`MarkerDetector` -- ``cv2.aruco.ArucoDetector`` on a frame, then corners undistorted
  into calibrated coordinates and turned into ids, positions and headings
  (:mod:`skyherd.services.core.markers`). Ids outside the fleet are ignored and counted.
  With ``roi=True`` it searches only small windows round each robot's predicted position,
  packed into one mosaic so the detector runs once, and falls back to a full-frame search when
  a robot goes missing, for new robots, and every ``full_every`` frames.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from skyherd.sim.camera import Intrinsics
from skyherd.sim.render import aruco_dictionary

from .core.markers import marker_centres, marker_headings, marker_side


class CameraFileError(ValueError):
    """A camera file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class CameraModel:
    """``K`` (3, 3), distortion coefficients (OpenCV order k1 k2 p1 p2 [k3 ...]), image size."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    @classmethod
    def from_intrinsics(cls, intr: Intrinsics) -> "CameraModel":
        return cls(intr.K, np.zeros(5), intr.width, intr.height)

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.dist != 0))

    def to_calibrated(self, pixels: np.ndarray) -> np.ndarray:
        """Pixel points (M, 2) -> undistorted calibrated coordinates ``K^-1 p`` (M, 2)."""
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            K = self.K
            return np.column_stack([(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1]])
        return cv2.undistortPoints(pts.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)

    def view_box(self) -> tuple[float, float, float, float]:
        """The largest calibrated box ``(x0, x1, y0, y1)`` inside the image: its border sampled,
        undistorted, and the box taken inside every sample (a lens bends the edges)."""
        w, h = float(self.width), float(self.height)
        k = np.linspace(0.0, 1.0, 9)
        left = self.to_calibrated(np.column_stack([np.zeros(9), k * h]))
        right = self.to_calibrated(np.column_stack([np.full(9, w), k * h]))
        top = self.to_calibrated(np.column_stack([k * w, np.zeros(9)]))
        bottom = self.to_calibrated(np.column_stack([k * w, np.full(9, h)]))
        return (float(left[:, 0].max()), float(right[:, 0].min()), float(top[:, 1].max()), float(bottom[:, 1].min()))

    def to_pixels(self, calibrated: np.ndarray) -> np.ndarray:
        """Calibrated points (M, 2) -> pixels (with the lens distortion applied)."""
        pts = np.asarray(calibrated, dtype=np.float64).reshape(-1, 2)
        obj = np.column_stack([pts, np.ones(len(pts))])
        pix, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self.dist)
        return pix.reshape(-1, 2)

    # -- the file -----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(self.width))
        fs.write("image_height", int(self.height))
        fs.write("camera_matrix", np.asarray(self.K, dtype=np.float64))
        fs.write("distortion_coefficients", np.asarray(self.dist, dtype=np.float64).reshape(1, -1))
        fs.release()
        return path

    @classmethod
    def load(cls, path: str | Path) -> "CameraModel":
        """Read an OpenCV YAML/XML camera file; :class:`CameraFileError` names what is missing."""
        path = Path(path)
        if not path.is_file():
            raise CameraFileError(f"{path}: no such camera file")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:  # OpenCV's parser raises either on a malformed file
            why = getattr(exc, "msg", str(exc)).strip().splitlines()[-1]
            raise CameraFileError(f"{path}: not an OpenCV YAML/XML file ({why})") from None
        if not fs.isOpened():
            raise CameraFileError(f"{path}: not an OpenCV YAML/XML file")
        try:
            K = fs.getNode("camera_matrix").mat()
            dist = fs.getNode("distortion_coefficients").mat()
            w = fs.getNode("image_width").real()
            h = fs.getNode("image_height").real()
        finally:
            fs.release()
        if K is None or K.shape != (3, 3):
            raise CameraFileError(f"{path}: `camera_matrix` must be a 3x3 matrix")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise CameraFileError(f"{path}: `camera_matrix` focal lengths must be > 0, got {K[0, 0]}, {K[1, 1]}")
        dist = np.zeros(5) if dist is None else dist.reshape(-1).astype(np.float64)
        if dist.size not in (4, 5, 8, 12, 14):
            raise CameraFileError(f"{path}: `distortion_coefficients` must have 4, 5, 8, 12 or 14 entries, got {dist.size}")
        if not (w > 0 and h > 0):
            raise CameraFileError(f"{path}: `image_width` and `image_height` must be given and > 0")
        return cls(K.astype(np.float64), dist, int(w), int(h))


@dataclass(slots=True)
class Markers:
    """One frame's markers that belong to the fleet: ids (M,), calibrated centres (M, 2), image
    headings (M,), pixel corners (M, 4, 2) for drawing, and what the search did."""

    ids: np.ndarray
    points: np.ndarray
    heading: np.ndarray
    corners_px: np.ndarray
    unknown: list[int] = field(default_factory=list)  # ids seen that are not in the fleet
    duplicates: list[int] = field(default_factory=list)  # ids seen twice: both dropped
    full_frame: bool = True  # whether this frame needed the full-frame search


def detector_parameters(min_marker_px: float = 8.0, image_px: int = 1280) -> cv2.aruco.DetectorParameters:
    """ArUco parameters for small, top-down markers: sub-pixel corners (the positions feed a
    homography), and a minimum marker perimeter in pixels rather than as a fraction of
    whatever image (or mosaic) the detector is handed."""
    p = cv2.aruco.DetectorParameters()
    # Corners from lines fitted to the marker's contour: on small markers several times more
    # accurate than corner-window refinement (0.04 px against 0.15 px mean centre error).
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    p.minMarkerPerimeterRate = min(0.9, 4.0 * min_marker_px / image_px)
    return p


COST_WINDOW = 8  # searches of each kind whose least cost decides between windows and whole frames


class MarkerDetector:
    """ArUco markers in BGR or grey frames -> :class:`Markers` for the ``fleet_ids`` only.

    ``roi``: search windows round predicted positions (see the module docstring);
    ``window_sides``: a window is this many marker sides across, plus the predicted motion.
    """

    def __init__(self, camera: CameraModel, fleet_ids, dictionary: str = "DICT_4X4_250", roi: bool = False,
                 full_every: int = 30, window_sides: float = 3.0, min_marker_px: float = 8.0):
        self.camera = camera
        self.fleet_ids = np.unique(np.asarray(list(fleet_ids), dtype=np.int64))
        self.dictionary = aruco_dictionary(dictionary)
        self.params = detector_parameters(min_marker_px, max(camera.width, camera.height))
        self.min_marker_px = min_marker_px
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, self.params)
        self.roi = roi
        self.full_every = max(1, int(full_every))
        self.window_sides = window_sides
        self.counters: Counter = Counter()
        self._frames = 0
        # Track per fleet id: last pixel centre, velocity (px/frame), marker side, frames missed.
        n = self.fleet_ids.size
        self._pos = np.full((n, 2), np.nan)
        self._vel = np.zeros((n, 2))
        self._side = np.full(n, np.nan)
        self._missed = np.zeros(n, dtype=np.int64)
        self._mosaic_detectors: dict[int, cv2.aruco.ArucoDetector] = {}
        # Seconds per search of each kind, the last COST_WINDOW of them: compared by their least,
        # which a preempted search cannot raise (a smoothed mean was, once a loaded machine
        # stalled one window search, and the detector searched whole frames for 100 frames).
        self._cost = {"full": deque(maxlen=COST_WINDOW), "roi": deque(maxlen=COST_WINDOW)}

    # -- detection ----------------------------------------------------------------------------
    def detect(self, frame: np.ndarray) -> Markers:
        """All fleet markers in ``frame``."""
        self._frames += 1
        grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        tracked = np.isfinite(self._pos[:, 0])
        full = not self.roi or self._frames % self.full_every == 1 or not tracked.any()
        roi_s, full_s = self._cost["roi"], self._cost["full"]
        if not full and roi_s and full_s and min(roi_s) > min(full_s) and self._frames % 100:
            # With many markers the detector's cost is per marker, not per pixel, and the
            # windows stop paying: measured, not guessed (windows are re-tried every 100 frames).
            full = True
        t0 = time.perf_counter()
        if full:
            corners, ids = self._detect_full(grey)
        else:
            corners, ids = self._detect_windows(grey, np.flatnonzero(tracked))
            h, w = grey.shape
            margin = np.nan_to_num(self._side, nan=0.0)
            inside = ((self._pos[:, 0] > margin) & (self._pos[:, 0] < w - margin)
                      & (self._pos[:, 1] > margin) & (self._pos[:, 1] < h - margin))
            expected = self.fleet_ids[tracked & (self._missed == 0) & inside]
            if not np.isin(expected, ids).all():
                # A robot seen last frame was not where we looked: search the whole frame now.
                # (Robots already missing wait in growing windows and the periodic full search.)
                self.counters["roi_fallbacks"] += 1
                corners, ids = self._detect_full(grey)
                full = True
        mode = "full" if full else "roi"
        self._cost[mode].append(time.perf_counter() - t0)
        self.counters["full_frame" if full else "roi_frames"] += 1
        return self._finish(corners, ids, full)

    def _detect_full(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        corners, ids, _ = self.detector.detectMarkers(grey)
        if ids is None or len(corners) == 0:
            return np.zeros((0, 4, 2)), np.zeros(0, dtype=np.int64)
        return np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2), ids.reshape(-1).astype(np.int64)

    def _detect_windows(self, grey: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cut a square window round the predicted position of each robot in ``which``, tile the
        windows into one mosaic (white gaps between them), detect once, map corners back."""
        h, w = grey.shape
        pred = self._pos[which] + self._vel[which]
        speed = np.hypot(self._vel[which, 0], self._vel[which, 1])
        side = self._side[which]
        grow = np.minimum(self._missed[which], 3) * side  # a missing robot's window widens
        half = np.ceil(0.5 * self.window_sides * side + 2 * speed + grow + 2).astype(int)
        tile = int(2 * half.max() + 1)
        gap = 4  # white: no marker can straddle two windows
        cols = max(1, int(np.ceil(np.sqrt(pred.shape[0]))))
        rows = int(np.ceil(pred.shape[0] / cols))
        step = tile + gap
        mosaic = np.full((rows * step + gap, cols * step + gap), 255, np.uint8)
        offsets = np.zeros((pred.shape[0], 2))
        for k in range(pred.shape[0]):
            x0 = int(round(pred[k, 0])) - half[k]
            y0 = int(round(pred[k, 1])) - half[k]
            sx0, sy0 = max(x0, 0), max(y0, 0)
            sx1, sy1 = min(x0 + 2 * half[k] + 1, w), min(y0 + 2 * half[k] + 1, h)
            r, c = divmod(k, cols)
            mx, my = gap + c * step, gap + r * step
            if sx1 > sx0 and sy1 > sy0:
                mosaic[my:my + sy1 - sy0, mx:mx + sx1 - sx0] = grey[sy0:sy1, sx0:sx1]
            offsets[k] = (sx0 - mx, sy0 - my)
        det = self._mosaic_detector(max(mosaic.shape))
        corners, ids, _ = det.detectMarkers(mosaic)
        if ids is None or len(corners) == 0:
            return np.zeros((0, 4, 2)), np.zeros(0, dtype=np.int64)
        corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        # Which tile each marker came from -> that tile's offset back into the frame.
        centre = corners.mean(axis=1)
        tile_c = np.clip(((centre[:, 0] - gap) // step).astype(int), 0, cols - 1)
        tile_r = np.clip(((centre[:, 1] - gap) // step).astype(int), 0, rows - 1)
        k = np.minimum(tile_r * cols + tile_c, pred.shape[0] - 1)
        ids = ids.reshape(-1).astype(np.int64)
        # Windows of close robots overlap: keep each marker only from its own robot's window.
        own = ids == self.fleet_ids[which[k]]
        corners = corners[own] + offsets[k[own]][:, None, :]
        return corners, ids[own]

    def _mosaic_detector(self, size: int) -> cv2.aruco.ArucoDetector:
        det = self._mosaic_detectors.get(size)
        if det is None:
            det = cv2.aruco.ArucoDetector(self.dictionary, detector_parameters(self.min_marker_px, size))
            self._mosaic_detectors[size] = det
        return det

    def _finish(self, corners: np.ndarray, ids: np.ndarray, full: bool) -> Markers:
        known = np.isin(ids, self.fleet_ids)
        unknown = np.unique(ids[~known]).tolist()
        if unknown:
            self.counters["unknown_id"] += len(unknown)
        corners, ids = corners[known], ids[known]
        uniq, counts = np.unique(ids, return_counts=True)
        dup = uniq[counts > 1].tolist()
        if dup:  # the same id twice: no way to tell which is right, so trust neither
            self.counters["duplicate_id"] += len(dup)
            keep = ~np.isin(ids, dup)
            corners, ids = corners[keep], ids[keep]
        self._update_tracks(corners, ids)
        m = ids.size
        if m:
            calib = self.camera.to_calibrated(corners.reshape(-1, 2)).reshape(m, 4, 2)
            points, heading = marker_centres(calib), marker_headings(calib)
        else:
            points, heading = np.zeros((0, 2)), np.zeros(0)
        order = np.argsort(ids, kind="stable")
        return Markers(ids[order], points[order], heading[order], corners[order], unknown, dup, full)

    def _update_tracks(self, corners: np.ndarray, ids: np.ndarray) -> None:
        slot = np.searchsorted(self.fleet_ids, ids)
        centre = corners.mean(axis=1) if ids.size else np.zeros((0, 2))
        seen = np.zeros(self.fleet_ids.size, dtype=bool)
        seen[slot] = True
        had = np.isfinite(self._pos[slot, 0])
        vel = np.where(had[:, None], centre - self._pos[slot], 0.0)
        self._vel[slot] = 0.5 * self._vel[slot] + 0.5 * vel  # smoothed, for the next window
        self._pos[slot] = centre
        self._side[slot] = marker_side(corners) if ids.size else self._side[slot]
        self._missed[seen] = 0
        self._missed[~seen] += 1
        # A robot gone for a second is forgotten; the full-frame search finds it again.
        gone = self._missed > 30
        self._pos[gone] = np.nan
        self._vel[gone] = 0.0


def annotate(frame: np.ndarray, markers: Markers, goals_px: np.ndarray | None = None) -> np.ndarray:
    """A copy of ``frame`` with each detected marker outlined, its id, and an arrow along its
    heading; ``goals_px`` (M, 2), in ``markers`` order, adds each robot's goal and a line to it."""
    img = frame.copy() if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    for k, (c, mid) in enumerate(zip(markers.corners_px, markers.ids)):
        centre = c.mean(axis=0)
        side = float(marker_side(c[None])[0])
        tip = centre + 0.5 * ((c[0] + c[1]) - (c[2] + c[3])) * 1.2  # forward, past the top edge
        cv2.polylines(img, [np.round(c).astype(np.int32)], True, (0, 215, 255), 2, cv2.LINE_AA)
        cv2.arrowedLine(img, tuple(np.round(centre).astype(int)), tuple(np.round(tip).astype(int)), (0, 0, 255), 2,
                        cv2.LINE_AA, tipLength=0.3)
        cv2.putText(img, str(int(mid)), tuple(np.round(centre + (0.7 * side, -0.7 * side)).astype(int)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        if goals_px is not None and np.isfinite(goals_px[k]).all():
            g = tuple(np.round(goals_px[k]).astype(int))
            cv2.line(img, tuple(np.round(centre).astype(int)), g, (255, 200, 0), 1, cv2.LINE_AA)
            cv2.drawMarker(img, g, (255, 200, 0), cv2.MARKER_CROSS, 14, 2, cv2.LINE_AA)
    return img
