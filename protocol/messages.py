"""Typed, versioned schemas of every message that crosses a process.

MessagePack through msgspec: decoding validates types and the message's tag (``type`` field,
``<Name>/<version>``), so a payload of the wrong kind, a wrong version or plain garbage fails to
decode and is dropped by the receiver (``skyherd bench codec`` measures the cost). Every message
derived from a camera frame carries that frame's :class:`FrameHeader` (capture stamp and
sequence), so the latency from capture to robot command is measurable at every hop.

Times: ``*_ns`` are wall-clock nanoseconds (``time.time_ns()``; hosts must be NTP-synced for
cross-host latencies); ``frame_time_s`` is the camera's own time base (simulated time in
simulation), used for time steps. Angles in radians, lengths in metres, image points in
calibrated (normalised) image coordinates, OpenCV axes.
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec

VERSION = 1


class _Msg(msgspec.Struct, tag_field="type", forbid_unknown_fields=True, array_like=False, kw_only=True):
    pass


# A camera height (m) a message may carry: from a hand-held target photo to a high drone. A
# height of 5e-324 once made every frame raise (issue 11 M2, M4).
MIN_HEIGHT_M, MAX_HEIGHT_M = 1e-3, 1e5  # a camera height: 1 mm to 100 km
Height = Annotated[float, msgspec.Meta(ge=MIN_HEIGHT_M, le=MAX_HEIGHT_M)]
MAX_CALIBRATED = 100.0  # |x|, |y| of a calibrated image point: 89.4 degrees off the axis
# Strings are bounded too: each is copied into logs, health and reasons.
Name = Annotated[str, msgspec.Meta(max_length=64)]  # a service, a source of an e-stop
Short = Annotated[str, msgspec.Meta(max_length=256)]  # a reason
Text = Annotated[str, msgspec.Meta(max_length=4096)]  # a detail, a file path
# Arrays as well: per robot, and a fleet is far smaller than this (3000 is the largest scale run).
MAX_ROBOTS = 100_000
Ints = Annotated[list[int], msgspec.Meta(max_length=MAX_ROBOTS)]
Floats = Annotated[list[float], msgspec.Meta(max_length=MAX_ROBOTS)]


def _tag(name: str) -> str:
    return f"{name}/{VERSION}"


def _same_length(msg, *fields: str) -> None:
    """Parallel arrays must line up, and ids must be unique (raised errors fail the decode)."""
    n = len(getattr(msg, fields[0]))
    for f in fields[1:]:
        if len(getattr(msg, f)) != n:
            raise ValueError(f"`{f}` has {len(getattr(msg, f))} entries, `{fields[0]}` has {n}")
    if fields[0] == "ids" and len(set(msg.ids)) != n:
        raise ValueError("duplicate robot ids")


class FrameHeader(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Identity of the camera frame a message derives from."""

    seq: Annotated[int, msgspec.Meta(ge=0)]
    stamp_ns: Annotated[int, msgspec.Meta(ge=0)]  # capture time, wall clock
    frame_time_s: float = 0.0  # camera time base (simulated time in simulation)
    compute_ns: Annotated[int, msgspec.Meta(ge=0, le=10**15)] = 0  # processing time accumulated by each hop
    # (bounded: 2^64-1 made the bridge's sum overflow on encoding, after it had moved the robots)


class Detections(_Msg, tag=_tag("Detections")):
    """camera/vision -> controller: the robots found in one frame."""

    header: FrameHeader
    height_m: Height  # camera height above the robots' plane
    ids: Ints
    x: Floats  # calibrated image coordinates
    y: Floats
    heading: Floats  # image angle atan2(dy, dx) of the robot's forward axis; NaN: unknown
    frame_motion: tuple[float, float, float, float] | None = None  # (Re A, Im A, Re t, Im t) prev->this
    view: tuple[float, float, float, float] | None = None  # the image's calibrated extent (x0, x1, y0, y1)

    def __post_init__(self) -> None:
        _same_length(self, "ids", "x", "y", "heading")
        # A robot found in an image is a finite point within the image's cone: one 1e300 away
        # reached the controller's cell grids, whose integer sizes it overflowed.
        # (built-in sums and extremes, C loops: a Python loop cost 0.15 ms a frame at 1000 robots;
        # a finite sum rules out NaN and infinities, and these cannot overflow one)
        if self.x and not (math.isfinite(sum(self.x) + sum(self.y)) and -MAX_CALIBRATED <= min(self.x)
                           and max(self.x) <= MAX_CALIBRATED and -MAX_CALIBRATED <= min(self.y)
                           and max(self.y) <= MAX_CALIBRATED):
            raise ValueError(f"`x` and `y` must be finite calibrated coordinates within +-{MAX_CALIBRATED:g}")
        if self.view is not None:
            x0, x1, y0, y1 = self.view
            if not (all(math.isfinite(v) and abs(v) <= MAX_CALIBRATED for v in self.view) and x0 < x1 and y0 < y1):
                raise ValueError(f"`view` must be a calibrated box x0 < x1, y0 < y1 within +-{MAX_CALIBRATED:g}")
        if self.frame_motion is not None:
            # p_now = A p_prev + t from one frame to the next: a turn and at most a hundredfold zoom,
            # a shift within ten image widths. The controller moves its heading anchors and the
            # headings it keeps by it: no camera moves the image further between two frames.
            a, b, c, d = self.frame_motion
            if not (all(math.isfinite(v) for v in self.frame_motion) and 0.01 <= math.hypot(a, b) <= 100.0
                    and math.hypot(c, d) <= 10.0 * MAX_CALIBRATED):
                raise ValueError("`frame_motion` must be finite, |A| in [0.01, 100] and |t| within "
                                 f"{10.0 * MAX_CALIBRATED:g}")


class CommandBatch(_Msg, tag=_tag("CommandBatch")):
    """controller -> bridge: one velocity command per robot for one frame."""

    header: FrameHeader
    ids: Ints
    v: Floats  # m/s
    omega: Floats  # rad/s
    status: Ints  # skyherd.services.core.formation.Hold codes

    def __post_init__(self) -> None:
        _same_length(self, "ids", "v", "omega", "status")


class VelocityCommand(_Msg, tag=_tag("VelocityCommand")):
    """bridge -> one robot: the velocity to apply now (zero when held, stale or e-stopped)."""

    robot: int
    v: float
    omega: float
    issued_ns: int  # when the bridge sent it
    header: FrameHeader | None = None  # the frame it derives from; None for watchdog / e-stop zeros
    reason: Short = ""  # why it is zero, when it is


class CommandAck(_Msg, tag=_tag("CommandAck")):
    """bridge -> observers: a batch accepted (for end-to-end latency)."""

    header: FrameHeader
    accepted_ns: int
    robots: int


class EStop(_Msg, tag=_tag("EStop")):
    """Engage (stop every robot until released) or release the emergency stop."""

    engaged: bool
    source: Name = ""  # who: it is repeated in health and command reasons (8 MiB once was)
    stamp_ns: int = 0


class RobotStates(_Msg, tag=_tag("RobotStates")):
    """Simulated ground truth: only the simulated camera and telemetry read it."""

    sim_time_s: float
    stamp_ns: int
    ids: Ints
    x: Floats
    y: Floats
    phi: Floats  # paper's heading: counter-clockwise from +y
    v: Floats  # applied velocities
    omega: Floats

    def __post_init__(self) -> None:
        _same_length(self, "ids", "x", "y", "phi", "v", "omega")


class DronePose(_Msg, tag=_tag("DronePose")):
    """The camera drone's planar pose (world frame, metres, yaw of the image +x axis)."""

    stamp_ns: int
    frame_time_s: float
    x: float
    y: float
    yaw: float
    height_m: float
    source: Name = "trajectory"  # "trajectory" (simulated camera flying itself) | "mavlink" (reported)
    phase: str = "mission"  # the adapter's flight phase: connecting, configuring, takeoff, mission, lost
    setpoint: tuple[float, float] | None = None  # where the trajectory wants the drone now (world x, y)


class ControllerTelemetry(_Msg, tag=_tag("ControllerTelemetry")):
    """controller -> telemetry: H^d, s, goals, pairwise homography entries."""

    header: FrameHeader
    hd: tuple[float, float, float, float]  # h11, h12, h13, h23 of H^d
    scale: float
    goals_x: Floats
    goals_y: Floats
    pairwise: Annotated[list[tuple[float, float, float, float]],
                        msgspec.Meta(max_length=MAX_ROBOTS)] = []  # only for small fleets
    camera: Name | None = None  # several cameras: the one whose image the goals are in


class ServiceHealth(_Msg, tag=_tag("ServiceHealth")):
    """A service's periodic self-report."""

    service: Name
    pid: int
    stamp_ns: int
    uptime_s: float
    state: str  # "ok" | "degraded"
    detail: Text = ""
    rates: dict[str, float] = {}  # messages per second, by "in:<key>" / "out:<key>"
    counters: dict[str, int] = {}  # received, published, rejected, errors, dropped, ...


class Image(_Msg, tag=_tag("Image")):
    """A camera frame, compressed: telemetry (never on the control path), or frames a camera
    process publishes for a vision process elsewhere (``skyherd camera --source zenoh:KEY``)."""

    header: FrameHeader
    width: Annotated[int, msgspec.Meta(gt=0)]
    height: Annotated[int, msgspec.Meta(gt=0)]
    data: bytes
    encoding: str = "jpeg"  # "jpeg" | "png" (anything cv2.imdecode reads)
    height_m: Height | None = None  # camera height when known


class Target(_Msg, tag=_tag("Target")):
    """The desired formation as one image shows it: robot ids and their calibrated image points,
    and the camera height the image was taken from. Also the target file's content (JSON)."""

    ids: Ints
    x: Floats  # calibrated image coordinates
    y: Floats
    height_m: Height
    source: Text = ""  # where it came from: a photo's path, a scenario, "snapshot of frame N"
    image_width: int | None = None  # the image it was detected in, for drawing
    image_height: int | None = None
    pixels: Annotated[list[tuple[float, float]],
                      msgspec.Meta(max_length=MAX_ROBOTS)] = []  # the detected marker centres, pixels

    def __post_init__(self) -> None:
        _same_length(self, "ids", "x", "y")
        if len(self.ids) < 2:
            raise ValueError(f"a formation needs at least 2 robots, got {len(self.ids)}")
        # One bad target holds every robot until the next: refuse it here (issue 11 M4).
        if not all(math.isfinite(v) and abs(v) <= MAX_CALIBRATED for v in (*self.x, *self.y)):
            raise ValueError(f"target points must be finite calibrated coordinates within +-{MAX_CALIBRATED:g}")
        if max(self.x) - min(self.x) + max(self.y) - min(self.y) <= 1e-9:
            raise ValueError("target points coincide: no formation")
        if not all(math.isfinite(v) for v in (*self.x, *self.y)):
            raise ValueError("target points must be finite")


MESSAGE_TYPES = (Detections, CommandBatch, VelocityCommand, CommandAck, EStop, RobotStates, DronePose,
                 ControllerTelemetry, ServiceHealth, Image, Target)


MAX_PAYLOAD: int = 16 * 1024 * 1024  # bytes; a 4K JPEG frame is ~2 MB, the largest real message


class _TagRequired(_Msg, tag="never-sent/0"):
    """Decoded alongside every type so that msgspec requires the tag: decoding a lone tagged
    type accepts a payload with no ``type`` field at all (issue 11 M8: the version check was
    bypassed by leaving the field out)."""


class Codec:
    """Encoder and a validating decoder for one message type."""

    __slots__ = ("type", "_enc", "_dec", "max_bytes")

    def __init__(self, msg_type: type, max_bytes: int = MAX_PAYLOAD):
        self.type = msg_type
        self.max_bytes = max_bytes
        self._enc = msgspec.msgpack.Encoder()
        self._dec = msgspec.msgpack.Decoder(msg_type | _TagRequired)

    def encode(self, msg) -> bytes:
        return self._enc.encode(msg)

    def decode(self, data: bytes):
        """Raise ``msgspec.DecodeError`` (a ``ValueError``) on anything but a valid message of
        this type, tag included; payloads over ``max_bytes`` are refused unread."""
        if len(data) > self.max_bytes:
            raise msgspec.DecodeError(f"payload of {len(data)} bytes is over the {self.max_bytes}-byte limit")
        msg = self._dec.decode(data)
        if not isinstance(msg, self.type):
            raise msgspec.DecodeError(f"a {type(msg).__name__}, not a {self.type.__name__}")
        return msg


DecodeError = msgspec.DecodeError
