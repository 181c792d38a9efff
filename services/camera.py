"""``skyherd camera``: frames in, detections out.

The frame source is an interface (:class:`FrameSource`, ``capture(seq) -> Detections``):

* ``--source projection`` (default): the ground truth projected through the camera model from
  the drone's pose, with the scenario's detector faults -- no pixels, fastest;
* ``--source render``: the simulated camera's frames (:mod:`skyherd.sim.render`), ArUco markers
  found in the pixels (:mod:`.vision`) -- the controller sees only what is detected;
* ``--source video:PATH_OR_URL`` or ``--source device:N``: frames from ``cv2.VideoCapture``;
* ``--source zenoh:KEY``: frames published as :class:`~skyherd.protocol.messages.Image`.

Pixel sources publish their frames JPEG-compressed on ``skyherd/<fleet>/camera/image`` at
``--jpeg-rate``, from a thread of their own: never on the control path. The camera height comes
from the drone's pose (``--pose-from-drone``), else from ``--height-m``.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from typing import Protocol

import numpy as np

from skyherd.protocol.messages import MAX_HEIGHT_M, MIN_HEIGHT_M, Detections, DronePose, FrameHeader, Image, RobotStates
from skyherd.sim.camera import CameraPose
from skyherd.sim.detection import detect, frame_dropped
from skyherd.sim.scenario import World, camera_specs, load

from .telemetry import Telemetry, log_camera_model, log_detections, log_image
from .runtime import Runtime, add_camera_arg, add_common_args, log, one_camera, serve, setup_logging, zenoh_config
from .simulation import frame_motion


class FrameSource(Protocol):
    """Anything that turns "now" into one frame's detections (or None: no frame now; then
    ``waiting_for`` says why, or ``lost`` is set for a frame that was taken but lost)."""

    def capture(self, seq: int) -> Detections | None: ...


class SourceError(RuntimeError):
    """A frame source that cannot start (no such device or file, wrong frame size, ...)."""


class ProjectionSource:
    """The simulated camera: latest ground truth through the camera model, with faults."""

    pixels = False  # no frames to show
    frame: np.ndarray | None = None
    markers = None

    def __init__(self, world: World, seed: int | None = None, report_motion: bool = False,
                 pose_from_drone: bool = False, pose_max_age_s: float = 0.5):
        self.world = world
        if seed is None:  # each camera its own noise (the first keeps the seed it always had)
            first = world.cameras[0].name if world.cameras else "cam0"
            others = [c.name for c in camera_specs(world.scenario)]
            seed = world.scenario.seed + 2 + 7919 * (others.index(first) if first in others else 0)
        self.rng = np.random.default_rng(seed)
        self.report_motion = report_motion
        self.pose_from_drone = pose_from_drone
        self.pose_max_age_s = pose_max_age_s
        self.truth: RobotStates | None = None
        self.drone: DronePose | None = None
        self.pose: CameraPose | None = None
        self._prev_pose: CameraPose | None = None
        self.waiting_for = "ground truth"
        self.lost = False

    def on_truth(self, msg: RobotStates, _key: str = "") -> None:
        self.truth = msg

    def on_drone_pose(self, msg: DronePose, _key: str = "") -> None:
        self.drone = msg

    def _camera_pose(self, sim_time_s: float) -> CameraPose | None:
        """Where the camera is: the pose the drone reports (as a real camera would be), or the
        scenario's trajectory when the camera flies itself."""
        if not self.pose_from_drone:
            return self.world.camera_pose(sim_time_s)
        d = self.drone
        if d is None or d.phase != "mission" or time.time_ns() - d.stamp_ns > self.pose_max_age_s * 1e9:
            self.waiting_for = "the drone on station" if d is None or d.phase != "mission" else "a fresh drone pose"
            return None
        return CameraPose(d.x, d.y, d.yaw, d.height_m)

    def _scene(self) -> tuple[RobotStates, CameraPose] | None:
        """This frame's ground truth and camera pose, or None (``waiting_for`` / ``lost`` set)."""
        self.lost = False
        truth = self.truth
        if truth is None:
            self.waiting_for = "ground truth"
            return None
        cam = self._camera_pose(truth.sim_time_s)
        if cam is None:
            return None
        if frame_dropped(self.world.noise, self.rng):
            self.lost = True
            return None
        return truth, cam

    def _motion(self, cam: CameraPose):
        motion = None
        if self.report_motion and self._prev_pose is not None:
            A, t = frame_motion(self._prev_pose, cam)
            motion = (A.real, A.imag, t.real, t.imag)
        self._prev_pose, self.pose = cam, cam
        return motion

    def capture(self, seq: int) -> Detections | None:
        stamp = time.time_ns()  # "capture"
        t0 = time.perf_counter_ns()
        scene = self._scene()
        if scene is None:
            return None
        truth, cam = scene
        pose = np.column_stack([truth.x, truth.y, truth.phi])
        points, heading = detect(pose, cam, self.world.intrinsics, self.world.noise, self.rng)
        seen = np.isfinite(points[:, 0])
        ids = np.asarray(truth.ids)[seen]
        det = Detections(header=FrameHeader(seq=seq, stamp_ns=stamp, frame_time_s=truth.sim_time_s),
                         height_m=cam.height, ids=ids.tolist(), x=points[seen, 0].tolist(),
                         y=points[seen, 1].tolist(), heading=heading[seen].tolist(), frame_motion=self._motion(cam),
                         view=self.world.intrinsics.view_box())
        det.header.compute_ns = time.perf_counter_ns() - t0  # the simulated detector's work
        return det


def detect_frame(source, frame: np.ndarray, seq: int, stamp_ns: int, frame_time_s: float, height_m: float,
                 motion=None) -> Detections:
    """A pixel source's common last step: keep the frame (for JPEG telemetry), find the markers,
    and turn them into the frame's Detections, the detector's time as its compute."""
    source.frame = frame
    t0 = time.perf_counter_ns()
    m = source.markers = source.detector.detect(frame)
    camera = source.detector.camera
    if getattr(source, "_view_of", None) is not camera:  # the lens changes seldom (a new CameraInfo)
        source._view_of, source._view = camera, camera.view_box()
    det = Detections(header=FrameHeader(seq=seq, stamp_ns=stamp_ns, frame_time_s=frame_time_s), height_m=height_m,
                     ids=m.ids.tolist(), x=m.points[:, 0].tolist(), y=m.points[:, 1].tolist(),
                     heading=m.heading.tolist(), frame_motion=motion, view=source._view)
    det.header.compute_ns = time.perf_counter_ns() - t0
    return det


class RenderSource(ProjectionSource):
    """The simulated camera with pixels: the frame is rendered from the ground truth and the
    drone's pose, and the robots are whatever markers the detector finds in it."""

    pixels = True

    def __init__(self, world: World, detector, renderer, **kw):
        super().__init__(world, **kw)
        self.detector = detector
        self.renderer = renderer

    def capture(self, seq: int) -> Detections | None:
        scene = self._scene()
        if scene is None:
            return None
        truth, cam = scene
        pose = np.column_stack([truth.x, truth.y, truth.phi])
        frame = self.renderer.render(pose, cam, truth.sim_time_s)  # the exposure: not the detector's work
        stamp = time.time_ns()  # the frame exists now: a real camera's capture stamp
        return detect_frame(self, frame, seq, stamp, truth.sim_time_s, cam.height, self._motion(cam))


class HeightFromDrone:
    """The camera height: the drone's reported height when fresh and one a camera can fly at
    (a drone on the ground reports ~0, which no detection may carry), else a fixed one."""

    def __init__(self, fixed_m: float | None, max_age_s: float = 0.5):
        self.fixed_m = fixed_m
        self.max_age_s = max_age_s
        self.drone: DronePose | None = None

    def on_drone_pose(self, msg: DronePose, _key: str = "") -> None:
        self.drone = msg

    def height(self) -> float | None:
        d = self.drone
        if (d is not None and time.time_ns() - d.stamp_ns <= self.max_age_s * 1e9
                and MIN_HEIGHT_M <= d.height_m <= MAX_HEIGHT_M):
            return d.height_m
        return self.fixed_m


class VideoSource:
    """Frames from ``cv2.VideoCapture``: a device number, a file, or a stream URL. A stream
    that stops is reopened once a second (counted); a file that ends is reported and, with
    ``loop``, rewound."""

    pixels = True
    frame: np.ndarray | None = None
    markers = None

    def __init__(self, spec: str, detector, height: HeightFromDrone, loop: bool = False):
        import cv2

        self._cv2 = cv2
        kind, _, where = spec.partition(":")
        self.is_device = kind == "device"
        self.target = int(where) if self.is_device else where
        self.is_file = not self.is_device and "://" not in where
        if self.is_file and not __import__("pathlib").Path(where).is_file():
            raise SourceError(f"--source {spec}: no such video file")
        self.spec = spec
        self.detector = detector
        self.heights = height
        self.loop = loop
        self.waiting_for = "frames"
        self.lost = False
        self.reopens = 0
        self.mismatched = 0  # frames of another size than the camera file's
        self._cap = self._open()
        self._t0 = time.monotonic()
        self._next_reopen = 0.0

    def _open(self):
        cap = self._cv2.VideoCapture(self.target)
        if not cap.isOpened():
            raise SourceError(f"--source {self.spec}: OpenCV cannot open it (no such device or stream, or no codec)")
        return cap

    def capture(self, seq: int) -> Detections | None:
        self.lost = False
        ok, frame = self._cap.read()
        stamp = time.time_ns()
        if not ok:
            if self.is_file:
                if self.loop:
                    self._cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
                self.waiting_for = "more video (end of file)"
                return None
            self.waiting_for = f"the stream to come back ({self.reopens} reopens)"
            now = time.monotonic()
            if now >= self._next_reopen:  # a lost link: try again, gently
                self._next_reopen = now + 1.0
                self.reopens += 1
                self._cap.release()
                self._cap = self._cv2.VideoCapture(self.target)
            return None
        cam = self.detector.camera
        if frame.shape[1] != cam.width or frame.shape[0] != cam.height:
            # Wrong calibration for these frames: detecting anyway would give wrong geometry.
            self.waiting_for = (f"frames the camera file describes ({cam.width}x{cam.height}); {self.spec} gives "
                                f"{frame.shape[1]}x{frame.shape[0]}")
            self.mismatched += 1
            return None
        height_m = self.heights.height()
        if height_m is None:
            self.waiting_for = "the camera height (a drone pose, or --height-m)"
            return None
        return detect_frame(self, frame, seq, stamp, time.monotonic() - self._t0, height_m)


class ZenohImageSource:
    """Frames published on a Zenoh key as :class:`~skyherd.protocol.messages.Image`: each new
    one is decoded and detected once; a frame that does not decode is counted and skipped."""

    pixels = True
    frame: np.ndarray | None = None
    markers = None

    def __init__(self, key: str, detector, height: HeightFromDrone):
        import cv2

        self._cv2 = cv2
        self.key = key
        self.detector = detector
        self.heights = height
        self.latest: Image | None = None
        self._lock = threading.Lock()
        self._done_seq = -1
        self.waiting_for = f"images on {key}"
        self.lost = False
        self.undecodable = 0

    def on_image(self, msg: Image, _key: str = "") -> None:
        with self._lock:
            self.latest = msg

    def capture(self, seq: int) -> Detections | None:
        self.lost = False
        with self._lock:
            img = self.latest
        if img is None or img.header.seq == self._done_seq:
            self.waiting_for = f"a new image on {self.key}"
            return None
        self._done_seq = img.header.seq
        frame = self._cv2.imdecode(np.frombuffer(img.data, np.uint8), self._cv2.IMREAD_COLOR)
        if frame is None:
            self.undecodable += 1
            self.lost = True
            return None
        height_m = img.height_m or self.heights.height()
        if height_m is None:
            self.waiting_for = "the camera height (in the image message, a drone pose, or --height-m)"
            return None
        return detect_frame(self, frame, seq, img.header.stamp_ns, img.header.frame_time_s, height_m)


class JpegStream:
    """Frames for people, not for the controller: every ``every``-th frame is JPEG-encoded and
    published from this thread; a frame still waiting when the next arrives is replaced."""

    def __init__(self, rt: Runtime, every: int, quality: int = 80):
        import cv2

        self._cv2 = cv2
        self.rt = rt
        self.every = max(1, int(every))  # every n-th frame: the same frames telemetry draws overlays on
        self.quality = int(quality)
        self._pub = rt.publisher(rt.keys.camera_image, Image)
        self._slot: tuple | None = None
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name="camera-jpeg", daemon=True)
        self._thread.start()

    def offer(self, frame: np.ndarray, header: FrameHeader, height_m: float) -> None:
        if header.seq % self.every:
            return
        with self._cond:
            self._slot = (frame, header, height_m)
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                frame, header, height_m = self._slot
                self._slot = None
            try:
                ok, buf = self._cv2.imencode(".jpg", frame, [self._cv2.IMWRITE_JPEG_QUALITY, self.quality])
                if ok:
                    img = Image(header=header, width=frame.shape[1], height=frame.shape[0], data=buf.tobytes(),
                                height_m=height_m)
                    self._pub.put(img)
                    self.rt.counters["jpeg_frames"] += 1
                    self.rt.telemetry.submit(log_image, img, self.rt.keys.camera)
            except Exception:  # telemetry must never take the camera down
                self.rt.counters["jpeg_errors"] += 1
                log.exception("camera: could not publish a JPEG frame")

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(2.0)


class CameraService:
    name = "camera"

    def __init__(self, rt: Runtime, source: FrameSource, rate_hz: float, jpeg_rate_hz: float = 0.0):
        self.rt = rt
        self.source = source
        self.rate_hz = rate_hz
        self._det = rt.publisher(rt.keys.detections, Detections)
        self._pose = None
        every = max(1, round(rate_hz / jpeg_rate_hz)) if jpeg_rate_hz > 0 else 0
        self._jpeg = JpegStream(rt, every) if every and getattr(source, "pixels", False) else None
        camera = self._camera_model()
        if camera is not None:
            rt.telemetry.submit(log_camera_model, camera.K, camera.width, camera.height, rt.keys.camera)
        if isinstance(source, ProjectionSource):
            rt.subscribe(rt.keys.truth, RobotStates, source.on_truth)
            if source.pose_from_drone:
                rt.subscribe(rt.keys.drone_pose, DronePose, self._checked(source.on_drone_pose))
            else:  # the camera flies the trajectory itself and says where it is
                self._pose = rt.publisher(rt.keys.drone_pose, DronePose)
        else:
            heights = getattr(source, "heights", None)
            if heights is not None:
                rt.subscribe(rt.keys.drone_pose, DronePose, self._checked(heights.on_drone_pose))
            if isinstance(source, ZenohImageSource):
                rt.subscribe(source.key, Image, source.on_image)

    def _checked(self, on_pose):
        """``on_pose`` for drone poses a camera can be posed at: one with a value not finite, or
        on mission at a height outside (0.001, 1e5) m, is dropped and counted (``bad_pose``). A
        forged height of 0 divided by zero in every frame; -20 m, NaN or 1e300 made detections
        every controller refused, while the camera said nothing was wrong."""
        def on_checked(msg: DronePose, key: str) -> None:
            values = (msg.frame_time_s, msg.x, msg.y, msg.yaw, msg.height_m, *(msg.setpoint or ()))
            if not all(map(math.isfinite, values)):
                self.rt.reject(key, "a drone pose with a value that is not finite", "bad_pose")
            elif msg.phase == "mission" and not MIN_HEIGHT_M <= msg.height_m <= MAX_HEIGHT_M:
                self.rt.reject(key, f"a drone pose on mission at {msg.height_m:g} m (a camera flies "
                                    f"{MIN_HEIGHT_M:g} to {MAX_HEIGHT_M:g} m up)", "bad_pose")
            else:
                on_pose(msg, key)
        return on_checked

    def _camera_model(self):
        """The intrinsics overlays are drawn with: the detector's, or the simulated camera's."""
        from .vision import CameraModel

        detector = getattr(self.source, "detector", None)
        if detector is not None:
            return detector.camera
        world = getattr(self.source, "world", None)
        return CameraModel.from_intrinsics(world.intrinsics) if world is not None else None

    def _count_markers(self) -> None:
        m = getattr(self.source, "markers", None)
        if m is None:
            return
        if m.unknown:
            self.rt.reject(self.rt.keys.detections, f"marker id(s) {m.unknown} seen but not in the fleet: ignored",
                           "unknown_id")
            self.rt.counters["unknown_id"] += len(m.unknown) - 1
        if m.duplicates:
            self.rt.reject(self.rt.keys.detections, f"marker id(s) {m.duplicates} seen twice in one frame: both "
                           "dropped", "duplicate_id")
        self.rt.counters["full_frame_searches" if m.full_frame else "roi_searches"] += 1

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        seq = 0
        waiting_logged = False
        try:
            while not stop.is_set():
                next_t += period
                try:
                    det = self.source.capture(seq)
                except Exception:  # one bad frame must not stop the camera
                    self.rt.counters["errors"] += 1
                    log.exception("camera: error capturing frame %d", seq)
                    det = None
                if det is None and getattr(self.source, "lost", False):
                    self.rt.counters["frames_lost"] += 1
                    seq += 1  # the frame was taken: the controller sees the gap
                elif det is None:
                    waiting = getattr(self.source, "waiting_for", "frames")
                    self.rt.detail = f"waiting for {waiting}"
                    if waiting_logged != waiting:
                        log.info("camera: no frame: waiting for %s", waiting)
                        waiting_logged = waiting
                else:
                    waiting_logged = False
                    self.rt.detail = ""
                    self._det.put(det)
                    seq += 1
                    self.rt.counters["frames"] += 1
                    self._count_markers()
                    if self.rt.telemetry.wants(det.header.seq):
                        self.rt.telemetry.submit(log_detections, det, self.rt.keys.camera)
                    if self._jpeg is not None and self.source.frame is not None:
                        self._jpeg.offer(self.source.frame, det.header, det.height_m)
                    pose = getattr(self.source, "pose", None)
                    if pose is not None and self._pose is not None:
                        self._pose.put(DronePose(stamp_ns=det.header.stamp_ns, frame_time_s=det.header.frame_time_s,
                                                 x=pose.x, y=pose.y, yaw=pose.yaw, height_m=pose.height))
                delay = next_t - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    self.rt.counters["late_frames"] += 1
                    if delay < -0.25:
                        next_t = time.monotonic()
        finally:
            if self._jpeg is not None:
                self._jpeg.close()
            close = getattr(self.source, "close", None)  # a source with a session of its own (ROS 2)
            if close is not None:
                close()


def make_source(kind: str, sc, world: World, pose_from_drone: bool = False, camera_file: str | None = None,
                roi: bool | None = None, height_m: float | None = None, loop: bool = False) -> FrameSource:
    """The frame source ``--source`` names, with its detector; SourceError when it cannot be."""
    from skyherd.sim.render import RenderEffects, Renderer

    from .vision import CameraFileError, CameraModel, MarkerDetector

    name = kind.partition(":")[0]
    if name not in ("projection", "render", "video", "device", "zenoh", "ros2"):
        raise SourceError(f"--source {kind}: expected projection, render, video:PATH_OR_URL, device:N, zenoh:KEY "
                          "or ros2:/IMAGE_TOPIC")
    motion = sc.controller.camera_motion == "known"
    if name == "projection":
        return ProjectionSource(world, report_motion=motion, pose_from_drone=pose_from_drone)
    v = sc.vision
    if name == "ros2":  # intrinsics from the topic's CameraInfo unless a camera file is given
        from .ros2_camera import Ros2ImageSource

        from .ros2_robots import _TOPIC

        topic = kind.partition(":")[2]
        if not topic.startswith("/") or not _TOPIC.match(topic):
            raise SourceError(f"--source {kind}: needs an absolute, valid ROS 2 image topic, e.g. "
                              "ros2:/drone/camera/image_raw")
        try:
            camera = CameraModel.load(camera_file) if camera_file else None
        except CameraFileError as exc:
            raise SourceError(str(exc)) from None
        def make_detector(cam):
            return MarkerDetector(cam, range(world.n), v.dictionary, roi=v.roi if roi is None else roi)

        return Ros2ImageSource(topic, make_detector, HeightFromDrone(height_m), camera)
    try:
        camera = CameraModel.load(camera_file) if camera_file else CameraModel.from_intrinsics(world.intrinsics)
    except CameraFileError as exc:
        raise SourceError(str(exc)) from None
    detector = MarkerDetector(camera, range(world.n), v.dictionary, roi=v.roi if roi is None else roi)
    if name == "render":
        effects = RenderEffects(v.blur_px, v.noise_std, v.lighting, v.occluders, v.occluder_m)
        renderer = Renderer(world.intrinsics, np.arange(world.n), v.dictionary, v.marker_size_m,
                            sc.robots.footprint_radius_m, effects, seed=sc.seed)
        return RenderSource(world, detector, renderer, report_motion=motion, pose_from_drone=pose_from_drone)
    heights = HeightFromDrone(height_m)
    if name == "zenoh":
        key = kind.partition(":")[2]
        if not key:
            raise SourceError("--source zenoh:KEY needs the key the images are published on")
        return ZenohImageSource(key, detector, heights)
    return VideoSource(kind, detector, heights, loop=loop)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd camera", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--source", default="projection", metavar="SOURCE",
                        help="projection (default: no pixels), render (simulated frames + marker detection), "
                             "video:PATH_OR_URL, device:N, zenoh:KEY, ros2:/IMAGE_TOPIC (Image, or CompressedImage "
                             "for .../compressed; intrinsics from its camera_info)")
    parser.add_argument("--camera-file", default=None, metavar="CAMERA.yaml",
                        help="intrinsics and distortion, OpenCV YAML (default: the scenario's ideal camera)")
    parser.add_argument("--height-m", type=float, default=None,
                        help="camera height above the robots when no drone pose tells it (video/zenoh sources)")
    roi = parser.add_mutually_exclusive_group()
    roi.add_argument("--roi", dest="roi", action="store_true", default=None,
                     help="search windows round predicted positions (default: the scenario's vision.roi)")
    roi.add_argument("--no-roi", dest="roi", action="store_false", help="search every full frame")
    parser.add_argument("--jpeg-rate", type=float, default=None, metavar="HZ",
                        help="telemetry JPEG frames per second, 0 for none (default: the scenario's vision.jpeg_rate_hz)")
    parser.add_argument("--loop", action="store_true", help="rewind a video file at its end")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="frames per second (default: the scenario's controller.rate_hz)")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    parser.add_argument("--pose-from-drone", action="store_true",
                        help="take the camera pose from the drone adapter (MAVLink) instead of flying the trajectory")
    add_camera_arg(parser)
    from .ros2_env import add_ros_args

    add_ros_args(parser)
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    sc = load(args.scenario)
    world, keys, name = one_camera(World.from_scenario(sc, args.seed), args.camera, "camera", args.fleet,
                                   "skyherd camera")
    if args.source.startswith("ros2:"):
        from .ros2_env import apply_discovery, require_ros2

        raw = getattr(args, "raw_argv", None)  # from `skyherd camera ...`: the flags after "camera"
        require_ros2("skyherd.services.camera", argv if argv is not None else raw[1:] if raw else None)
        apply_discovery(args.domain_id, args.discovery)
    try:
        source = make_source(args.source, sc, world, args.pose_from_drone, args.camera_file, args.roi, args.height_m,
                             args.loop)
    except SourceError as exc:
        print(f"skyherd camera: {exc}", file=sys.stderr)
        return 2
    jpeg = sc.vision.jpeg_rate_hz if args.jpeg_rate is None else args.jpeg_rate

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args(name, args)
        with Runtime(name, keys, zenoh_config(args), telemetry=telemetry) as rt:
            CameraService(rt, source, args.rate or sc.controller.rate_hz, jpeg).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
