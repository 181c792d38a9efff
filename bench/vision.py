"""``skyherd bench vision``: what the marker pipeline costs per frame, against the bare detector.

On the same rendered frames, in the same run, on one core (``cv2.setNumThreads(1)``):

* ``ms`` -- :class:`~skyherd.services.vision.MarkerDetector` searching every full frame: grey
  conversion, ``detectMarkers``, undistortion into calibrated coordinates, centres, headings, the
  fleet-id filter and the window tracker's bookkeeping;
* ``bare_ms`` -- ``cv2.aruco.ArucoDetector.detectMarkers`` alone, same parameters, same frames;
* ``roi_ms`` -- the same pipeline with window search round predicted positions (full-frame
  search as fallback, and every 30th frame), replayed over the moving sequence as it would run.

Batches of the three alternate over several rounds; each figure is the median per frame.
"""

from __future__ import annotations

import time

import numpy as np

from skyherd.sim.camera import CameraPose, Intrinsics, project

from skyherd.services.vision import CameraModel, MarkerDetector

RESOLUTIONS: dict[str, Intrinsics] = {
    "720p": Intrinsics(1280, 720, 900.0, 900.0, 640.0, 360.0),
    "1080p": Intrinsics(1920, 1080, 1350.0, 1350.0, 960.0, 540.0),  # the same lens, more pixels
}
# robots -> (camera height m, grid spacing m): the fleet fills a good part of the view
LAYOUTS: dict[int, tuple[float, float]] = {4: (20.0, 2.5), 20: (20.0, 2.2), 100: (30.0, 2.0)}


def sequence(intr: Intrinsics, n: int, frames: int, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A moving scene: the fleet drives, the camera circles and turns. Frames and true pixels."""
    from skyherd.sim.render import Renderer

    rng = np.random.default_rng(seed)
    height, spacing = LAYOUTS[n]
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * spacing
    pose = np.column_stack([g - g.mean(axis=0) + rng.uniform(-0.2, 0.2, g.shape), rng.uniform(-np.pi, np.pi, n)])
    renderer = Renderer(intr, np.arange(n), seed=seed)
    out, truth = [], []
    for k in range(frames):
        t = k / 30.0
        cam = CameraPose(0.5 * np.cos(0.25 * t), 0.5 * np.sin(0.25 * t), 0.1 + 0.25 * t, height)
        pose[:, 0] -= 0.5 / 30 * np.sin(pose[:, 2])  # every robot drives forward at 0.5 m/s
        pose[:, 1] += 0.5 / 30 * np.cos(pose[:, 2])
        out.append(renderer.render(pose, cam, t))
        truth.append(intr.to_pixels(project(pose[:, :2], cam)))
    return out, truth


def bench_vision(resolutions: tuple[str, ...] = ("720p", "1080p"), sizes: tuple[int, ...] = (4, 20, 100),
                 frames: int = 40, rounds: int = 5, progress: bool = False) -> list[dict]:
    """Rows ``{resolution, robots, ms, bare_ms, ratio, roi_ms, roi_fps, full_fps, found}``."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    bar = None
    if progress:
        from skyherd.services.progress import progress_bar

        bar = progress_bar(total=len(resolutions) * len(sizes), unit="case", desc="bench vision", leave=False)
    rows = []
    try:
        for res in resolutions:
            intr = RESOLUTIONS[res]
            camera = CameraModel.from_intrinsics(intr)
            for n in sizes:
                seq, truth = sequence(intr, n, frames)
                ours = MarkerDetector(camera, range(n), roi=False)
                bare = cv2.aruco.ArucoDetector(ours.dictionary, ours.params)
                found = np.mean([ours.detect(f).ids.size / max(1, int(intr.in_view(p, 10).sum()))
                                 for f, p in zip(seq, truth)])
                t_ours, t_bare, t_roi, ratios = [], [], [], []
                roi_full = 0.0
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    for f in seq:
                        ours.detect(f)
                    t1 = time.perf_counter()
                    for f in seq:
                        bare.detectMarkers(f)
                    t2 = time.perf_counter()
                    roi = MarkerDetector(camera, range(n), roi=True)  # tracking starts cold, as on start-up
                    for f in seq:
                        roi.detect(f)
                    t3 = time.perf_counter()
                    t_ours.append((t1 - t0) / len(seq))
                    t_bare.append((t2 - t1) / len(seq))
                    t_roi.append((t3 - t2) / len(seq))
                    ratios.append((t1 - t0) / (t2 - t1))
                    roi_full = roi.counters["full_frame"] / len(seq)
                ms, bare_ms, roi_ms = (float(np.median(x)) * 1e3 for x in (t_ours, t_bare, t_roi))
                rows.append({"resolution": res, "robots": n, "ms": round(ms, 3), "bare_ms": round(bare_ms, 3),
                             "ratio": round(float(np.median(ratios)), 3), "roi_ms": round(roi_ms, 3),
                             "roi_fps": round(1e3 / roi_ms, 1), "full_fps": round(1e3 / ms, 1),
                             "roi_full_frames": round(roi_full, 3), "found": round(float(found), 4)})
                if bar is not None:
                    bar.update(1)
    finally:
        cv2.setNumThreads(threads)
        if bar is not None:
            bar.close()
    return rows
