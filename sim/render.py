"""The flying camera's frames: a textured ground plane seen straight down through the calibrated
pinhole, each robot drawn as its footprint with an ArUco marker on top that turns with it.

A downward camera over a plane sees the ground through a similarity, so the whole ground is one
``cv2.warpAffine`` of a tiling texture (``BORDER_WRAP`` repeats it forever), and each robot is
a small warp of its marker image into its own region of interest. Optional faults: blur,
sensor noise, a lighting change, and drifting occluders (shadows, a bird, a hand).

Geometry is exactly :func:`skyherd.sim.camera.project`: a marker's centre lands on the
projection of the robot's position and its "up" edge points along the robot's forward
direction (:func:`skyherd.sim.camera.heading_to_image`). Pixel centres sit at integer
coordinates (OpenCV's convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CameraPose, Intrinsics, heading_to_image, project

MARKER_CELLS_BORDER: int = 1  # ArUco's black border, in cells
QUIET_CELLS: float = 1.0  # white margin round the marker, in cells: the detector needs contrast
TEXTURE_PX: int = 512  # side of the ground tile
TEXTURE_M: float = 8.0  # ground covered by one tile


@dataclass(frozen=True)
class RenderEffects:
    """Image faults. ``blur_px``: Gaussian sigma; ``noise_std``: sensor noise (grey levels);
    ``lighting``: brightness swing (0.3 = +-30 %) of a slow gradient that drifts over time;
    ``occluders``: count of dark blobs of ``occluder_m`` diameter drifting over the ground at
    ``occluder_speed_mps``."""

    blur_px: float = 0.0
    noise_std: float = 0.0
    lighting: float = 0.0
    occluders: int = 0
    occluder_m: float = 1.0
    occluder_speed_mps: float = 0.3


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """``"DICT_4X4_250"`` -> the predefined dictionary; a clear error for an unknown name."""
    if name == "none":
        raise ValueError("this scenario has no marker dictionary (vision.dictionary = \"none\"): it can be "
                         "simulated from projected detections, not rendered or detected in pixels")
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        known = sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_"))
        raise ValueError(f"unknown ArUco dictionary {name!r}; one of {', '.join(known)}")
    return cv2.aruco.getPredefinedDictionary(code)


def dictionary_size(d: cv2.aruco.Dictionary) -> int:
    """How many distinct ids the dictionary holds."""
    return int(d.bytesList.shape[0])


def ground_texture(seed: int = 0, size: int = TEXTURE_PX) -> np.ndarray:
    """A seamless (tileable) BGR texture: grass-like noise at a few scales plus faint 1 m lines,
    so the ground visibly moves with the camera without looking like a marker."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size))
    f = np.fft.fftfreq(size)
    f2 = f[:, None] ** 2 + f[None, :] ** 2
    for sigma, weight in ((24.0, 0.55), (6.0, 0.3), (1.5, 0.15)):
        n = rng.standard_normal((size, size))
        # A Gaussian blur done in the Fourier domain is periodic: the tile stays seamless.
        blurred = np.fft.ifft2(np.fft.fft2(n) * np.exp(-2.0 * (np.pi * sigma) ** 2 * f2)).real
        acc += weight * blurred / (blurred.std() + 1e-12)
    acc = (acc - acc.mean()) / (acc.std() + 1e-9)
    base = np.array([70.0, 120.0, 95.0], np.float32)  # BGR: muted green-grey
    img = base + acc[..., None].astype(np.float32) * np.array([10.0, 16.0, 12.0], np.float32)
    px_per_m = size / TEXTURE_M
    for k in range(int(TEXTURE_M)):
        i = int(round(k * px_per_m))
        img[i, :, :] *= 0.85
        img[:, i, :] *= 0.85
    return np.clip(img, 0, 255).astype(np.uint8)


class Renderer:
    """Draws frames for a fleet. ``marker_ids[k]`` is the ArUco id on robot ``k``;
    ``marker_m`` the marker's side (black border included); ``footprint_m`` the robot's radius."""

    def __init__(self, intr: Intrinsics, marker_ids: np.ndarray, dictionary: str = "DICT_4X4_250",
                 marker_m: float = 0.5, footprint_m: float = 0.3, effects: RenderEffects | None = None,
                 seed: int = 0):
        if abs(intr.fx - intr.fy) > 1e-9 * intr.fx:
            raise ValueError(f"the renderer draws square pixels: fx ({intr.fx}) must equal fy ({intr.fy})")
        self.intr = intr
        self.marker_ids = np.asarray(marker_ids, dtype=int)
        self.dictionary_name = dictionary
        self.dictionary = aruco_dictionary(dictionary)
        size = dictionary_size(self.dictionary)
        if self.marker_ids.size and (self.marker_ids.min() < 0 or self.marker_ids.max() >= size):
            raise ValueError(f"marker ids must be in 0..{size - 1} for {dictionary}, got "
                             f"{self.marker_ids.min()}..{self.marker_ids.max()}; pick a larger dictionary")
        self.cells = self.dictionary.markerSize + 2 * MARKER_CELLS_BORDER
        self.marker_m = float(marker_m)
        self.footprint_m = float(footprint_m)
        self.effects = effects or RenderEffects()
        self.rng = np.random.default_rng(seed)
        self.texture = ground_texture(seed)
        self._sprites: dict[tuple[int, int], np.ndarray] = {}
        self._occ = self.rng.random((self.effects.occluders, 4))  # start (u, v in 0..1) and direction
        self._noise = np.empty((intr.height, intr.width, 3), np.int16)

    # -- pieces -------------------------------------------------------------------------------
    def _sprite(self, marker_id: int, cell_px: int) -> np.ndarray:
        """The marker with its white quiet zone, ``cell_px`` pixels per cell (cached)."""
        key = (marker_id, cell_px)
        s = self._sprites.get(key)
        if s is None:
            core = cv2.aruco.generateImageMarker(self.dictionary, int(marker_id), self.cells * cell_px)
            q = int(round(QUIET_CELLS * cell_px))
            s = cv2.copyMakeBorder(core, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
            self._sprites[key] = s
        return s

    def _ground(self, cam: CameraPose) -> np.ndarray:
        """Image pixel -> texture pixel is affine: calibrated point -> world (unproject) -> tile."""
        intr = self.intr
        k = TEXTURE_PX / TEXTURE_M
        c, s, d = np.cos(cam.yaw), np.sin(cam.yaw), cam.height
        # world = cam + [[c, s], [s, -c]] (d (u - cx) / fx, d (v - cy) / fy); texture row axis
        # runs along -y (north up), so tex = k (x, -y).
        ax, ay = d / intr.fx, d / intr.fy
        m = np.array([[c * ax, s * ay, 0.0], [-(s * ax), c * ay, 0.0]])
        m[0, 2] = cam.x - c * ax * intr.cx - s * ay * intr.cy
        m[1, 2] = -(cam.y - s * ax * intr.cx + c * ay * intr.cy)
        m *= k
        return cv2.warpAffine(self.texture, m, (intr.width, intr.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_WRAP)

    def _draw_robot(self, img: np.ndarray, centre: np.ndarray, heading: float, marker_id: int, px_per_m: float) -> None:
        h, w = img.shape[:2]
        r_px = self.footprint_m * px_per_m
        side_px = self.marker_m * px_per_m
        cell_px = max(2, int(np.ceil(2 * side_px / self.cells)))  # sprite at ~2x: little aliasing
        sprite = self._sprite(marker_id, cell_px)
        sprite_side = sprite.shape[0]
        plate = side_px * sprite_side / (self.cells * cell_px)  # on-screen side of the white plate
        half = 0.5 * max(plate * np.sqrt(2.0), 2 * r_px) + 2
        x0, y0 = int(np.floor(centre[0] - half)), int(np.floor(centre[1] - half))
        x1, y1 = int(np.ceil(centre[0] + half)) + 1, int(np.ceil(centre[1] + half)) + 1
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if cx0 >= cx1 or cy0 >= cy1:
            return  # out of the image
        roi = img[cy0:cy1, cx0:cx1]
        sh = 4  # fixed-point bits for sub-pixel circles
        cv2.circle(roi, (int(round((centre[0] - cx0) * (1 << sh))), int(round((centre[1] - cy0) * (1 << sh)))),
                   int(round(r_px * (1 << sh))), (45, 45, 50), -1, cv2.LINE_AA, sh)
        # Marker axes in the image: "up" along the forward direction, "right" 90 deg clockwise
        # on screen (y down), so the marker reads unmirrored from above.
        fx, fy = np.cos(heading), np.sin(heading)
        scale = plate / sprite_side
        right = np.array([-fy, fx]) * scale
        down = np.array([-fx, -fy]) * scale
        mid = (sprite_side - 1) / 2.0  # sprite centre in pixel-centre coordinates
        origin = centre - np.array([cx0, cy0]) - mid * right - mid * down
        m = np.array([[right[0], down[0], origin[0]], [right[1], down[1], origin[1]]])
        size = (cx1 - cx0, cy1 - cy0)
        warped = cv2.warpAffine(sprite, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        alpha = cv2.warpAffine(np.full_like(sprite, 255), m, size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        a = alpha.astype(np.float32)[..., None] * (1.0 / 255.0)
        roi[:] = (roi * (1.0 - a) + warped[..., None].astype(np.float32) * a).astype(np.uint8)

    def _effects(self, img: np.ndarray, t: float, cam: CameraPose) -> np.ndarray:
        e = self.effects
        intr = self.intr
        if e.occluders:
            px_per_m = intr.fx / cam.height
            for k, (u, v, a, _) in enumerate(self._occ):
                ang = 2 * np.pi * a
                drift = e.occluder_speed_mps * t * px_per_m
                cu = (u * intr.width + drift * np.cos(ang)) % (intr.width + 200) - 100
                cv = (v * intr.height + drift * np.sin(ang)) % (intr.height + 200) - 100
                axes = (int(0.5 * e.occluder_m * px_per_m), int(0.35 * e.occluder_m * px_per_m))
                cv2.ellipse(img, (int(cu), int(cv)), axes, np.degrees(ang), 0, 360, (25, 30, 28), -1, cv2.LINE_AA)
        if e.lighting:
            # A brightness gradient across the image whose direction and strength drift slowly.
            ang = 0.3 * t
            u = np.linspace(-1.0, 1.0, intr.width, dtype=np.float32)
            v = np.linspace(-1.0, 1.0, intr.height, dtype=np.float32)
            g = 1.0 + e.lighting * (np.cos(ang) * u[None, :] + np.sin(ang) * v[:, None]) * 0.5 \
                + e.lighting * 0.5 * np.sin(0.7 * t)
            img = cv2.multiply(img, np.repeat(g[..., None], 3, axis=2), dtype=cv2.CV_8U, scale=1.0)
        if e.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), e.blur_px)
        if e.noise_std > 0:
            cv2.randn(self._noise, 0, e.noise_std)
            img = cv2.add(img, self._noise, dtype=cv2.CV_8U)
        return img

    # -- the frame ----------------------------------------------------------------------------
    def render(self, world_pose: np.ndarray, cam: CameraPose, t: float = 0.0) -> np.ndarray:
        """One BGR frame (H, W, 3) uint8 of robots at ``world_pose`` (N, 3) seen from ``cam``."""
        img = self._ground(cam)
        if world_pose.shape[0]:
            pix = self.intr.to_pixels(project(world_pose[:, :2], cam))
            heading = heading_to_image(world_pose[:, 2], cam)
            px_per_m = self.intr.fx / cam.height
            for k in range(world_pose.shape[0]):
                self._draw_robot(img, pix[k], float(heading[k]), int(self.marker_ids[k]), px_per_m)
        if self.effects != RenderEffects():
            img = self._effects(img, t, cam)
        return img
