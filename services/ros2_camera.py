"""A camera on a ROS 2 image topic (``skyherd camera --source ros2:/drone/camera/image_raw``).

``sensor_msgs/Image`` (bgr8, rgb8, mono8, bgra8, rgba8) or, for a topic ending in
``/compressed`` (image_transport's name), ``sensor_msgs/CompressedImage`` (JPEG, PNG). The
intrinsics come from the ``CameraInfo`` beside it (``<namespace>/camera_info``: K, D and the
size; plumb_bob / rational_polynomial distortion in OpenCV's order) unless a camera file is
given; frames wait until one of them is known. The frame stamp is the image header's, so the
latency figures run from the camera driver's capture time. Each new image is decoded and
detected once (the newest: a reader of depth 1), into the same pixel pipeline as every source.

QoS: best effort, depth 1 -- a best-effort reader matches both the best-effort writers of most
camera drivers (SensorDataQoS) and reliable ones, and a queue of old frames is worthless.
"""

from __future__ import annotations

import threading
import time

import numpy as np

ENCODINGS = {"bgr8": (3, None), "rgb8": (3, "RGB2BGR"), "mono8": (1, "GRAY2BGR"), "bgra8": (4, "BGRA2BGR"),
             "rgba8": (4, "RGBA2BGR")}


def info_topic_of(image_topic: str) -> str:
    """``/drone/camera/image_raw[/compressed]`` -> ``/drone/camera/camera_info``."""
    base = image_topic[: -len("/compressed")] if image_topic.endswith("/compressed") else image_topic
    ns = base.rsplit("/", 1)[0]
    return f"{ns}/camera_info"


def image_to_bgr(msg) -> np.ndarray:
    """A ``sensor_msgs/Image`` as a BGR uint8 array; ValueError for what it cannot read."""
    import cv2

    if msg.encoding not in ENCODINGS:
        raise ValueError(f"image encoding {msg.encoding!r} (expected one of {', '.join(ENCODINGS)})")
    channels, conversion = ENCODINGS[msg.encoding]
    row = msg.width * channels
    if msg.step < row or len(msg.data) < msg.step * msg.height:
        raise ValueError(f"image data of {len(msg.data)} bytes does not hold {msg.height} rows of step {msg.step}")
    buf = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, :row]  # a view, not a copy
    img = buf.reshape(msg.height, msg.width, channels) if channels > 1 else buf.reshape(msg.height, msg.width)
    return np.ascontiguousarray(img) if conversion is None else cv2.cvtColor(img, getattr(cv2, f"COLOR_{conversion}"))


def camera_model_of(info):
    """A :class:`~skyherd.services.vision.CameraModel` from ``sensor_msgs/CameraInfo``."""
    from .vision import CameraModel

    if info.distortion_model not in ("", "plumb_bob", "rational_polynomial"):
        raise ValueError(f"CameraInfo distortion model {info.distortion_model!r} (expected plumb_bob or "
                         "rational_polynomial; give a --camera-file)")
    K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and info.width > 0 and info.height > 0):
        raise ValueError(f"CameraInfo without intrinsics (K {K.ravel().tolist()}, {info.width}x{info.height})")
    dist = np.asarray(info.d, dtype=np.float64) if len(info.d) else np.zeros(5)
    return CameraModel(K, dist, int(info.width), int(info.height))


class Ros2ImageSource:
    """Frames from a ROS 2 topic, detected with a detector made once the intrinsics are known."""

    pixels = True
    frame: np.ndarray | None = None
    markers = None

    def __init__(self, topic: str, make_detector, heights, camera=None):
        import rclpy
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image

        from .ros2_env import spinning_executor

        self.topic = topic
        self.compressed = topic.endswith("/compressed")
        self.info_topic = info_topic_of(topic)
        self.heights = heights
        self._make_detector = make_detector
        self.detector = make_detector(camera) if camera is not None else None
        self._fixed_camera = camera is not None
        self.waiting_for = f"images on ROS 2 {topic}"
        self.lost = False
        self.undecodable = 0
        self.mismatched = 0
        self.info_problem = ""
        self._latest = None
        self._seen = 0
        self._done = 0
        self._lock = threading.Lock()
        self._rclpy = rclpy
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node("skyherd_camera", context=self._context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.node.create_subscription(CompressedImage if self.compressed else Image, topic, self._on_image, qos)
        self.node.create_subscription(CameraInfo, self.info_topic, self._on_info, qos)
        # An executor of its own: rclpy's global one is not for two threads (the process may spin others)
        self._executor = spinning_executor(self._context)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="ros2-camera-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self._context.ok():
            self._executor.spin_once(timeout_sec=0.05)

    def _on_image(self, msg) -> None:
        with self._lock:
            self._latest = msg
            self._seen += 1

    def _on_info(self, msg) -> None:
        if self._fixed_camera:
            return
        try:
            cam = camera_model_of(msg)
        except ValueError as exc:
            self.undecodable += 1
            self.info_problem = str(exc)
            return
        current = self.detector.camera if self.detector is not None else None
        if current is None or cam.width != current.width or cam.height != current.height or \
                not np.allclose(cam.K, current.K) or not np.array_equal(cam.dist, current.dist):
            self.detector = self._make_detector(cam)

    def capture(self, seq: int):
        import cv2

        from .camera import detect_frame

        self.lost = False
        with self._lock:
            msg, count = self._latest, self._seen
        if msg is None or count == self._done:
            self.waiting_for = f"a new image on ROS 2 {self.topic}"
            return None
        self._done = count
        detector = self.detector  # once: the spin thread may replace it when the CameraInfo changes
        if detector is None:
            self.waiting_for = (f"the intrinsics: CameraInfo on {self.info_topic} (or --camera-file)"
                                + (f"; the last one: {self.info_problem}" if self.info_problem else ""))
            return None
        try:
            if self.compressed:
                frame = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                if frame is None:
                    raise ValueError(f"{msg.format!r} data that OpenCV cannot decode")
            else:
                frame = image_to_bgr(msg)
        except ValueError as exc:
            self.undecodable += 1
            self.lost = True
            self.waiting_for = f"an image it can decode ({exc})"
            return None
        cam = detector.camera
        if frame.shape[1] != cam.width or frame.shape[0] != cam.height:
            self.mismatched += 1
            self.waiting_for = (f"frames the intrinsics describe ({cam.width}x{cam.height}); {self.topic} gives "
                                f"{frame.shape[1]}x{frame.shape[0]}")
            return None
        height_m = self.heights.height()
        if height_m is None:
            self.waiting_for = "the camera height (a drone pose, or --height-m)"
            return None
        stamp_ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        if stamp_ns <= 0:
            stamp_ns = time.time_ns()  # a driver that does not stamp: the arrival is the best we know
        return detect_frame(self, frame, seq, stamp_ns, stamp_ns * 1e-9, height_m)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._executor.shutdown(timeout_sec=1.0)  # let go of the node's handles before it goes
        self.node.destroy_node()
        self._rclpy.shutdown(context=self._context)
