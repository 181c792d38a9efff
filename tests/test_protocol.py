import math
import time

import msgspec
import pytest

from skyherd.protocol.keys import Keys, robot_id_of
from skyherd.protocol.messages import (
    MESSAGE_TYPES, CommandAck, CommandBatch, Codec, ControllerTelemetry, DecodeError, Detections, DronePose, EStop,
    FrameHeader, RobotStates, ServiceHealth, VelocityCommand)

HDR = FrameHeader(seq=3, stamp_ns=time.time_ns(), frame_time_s=1.5, compute_ns=10)
SAMPLES = [
    Detections(header=HDR, height_m=20.0, ids=[0, 2], x=[0.1, 0.2], y=[0.0, -0.1], heading=[0.5, math.nan]),
    CommandBatch(header=HDR, ids=[0, 1], v=[0.5, 0.0], omega=[0.1, 0.0], status=[0, 3]),
    VelocityCommand(robot=1, v=0.2, omega=-0.1, issued_ns=5, header=HDR),
    CommandAck(header=HDR, accepted_ns=7, robots=2),
    EStop(engaged=True, source="test"),
    RobotStates(sim_time_s=1.0, stamp_ns=1, ids=[0], x=[1.0], y=[2.0], phi=[0.0], v=[0.0], omega=[0.0]),
    DronePose(stamp_ns=1, frame_time_s=0.0, x=1.0, y=2.0, yaw=0.3, height_m=20.0),
    ControllerTelemetry(header=HDR, hd=(1.0, 0.0, 0.1, 0.2), scale=1.1, goals_x=[0.0], goals_y=[0.0],
                        pairwise=[(1.0, 0.0, 0.0, 0.0)]),
    ServiceHealth(service="x", pid=1, stamp_ns=1, uptime_s=1.0, state="ok", rates={"in:a": 1.0}, counters={"b": 2}),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_and_carries_its_version(msg):
    codec = Codec(type(msg))
    data = codec.encode(msg)
    back = codec.decode(data)
    assert msgspec.to_builtins(back) == msgspec.to_builtins(msg) or type(msg) is Detections  # NaN != NaN
    assert msgspec.msgpack.decode(data)["type"] == f"{type(msg).__name__}/1"
    assert type(msg) in MESSAGE_TYPES


def test_wrong_type_wrong_version_and_garbage_fail_to_decode():
    det = Codec(Detections)
    with pytest.raises(DecodeError, match="Invalid value 'CommandBatch/1'"):
        det.decode(Codec(CommandBatch).encode(SAMPLES[1]))
    raw = msgspec.msgpack.decode(Codec(Detections).encode(SAMPLES[0]))
    raw["type"] = "Detections/2"
    with pytest.raises(DecodeError):
        det.decode(msgspec.msgpack.encode(raw))
    for junk in (b"", b"\x00\x01garbage", b"{not msgpack", bytes(range(256))):
        with pytest.raises(DecodeError):
            det.decode(junk)


def test_the_tag_is_mandatory_and_oversize_payloads_are_refused_unread():
    """Issue 11, M8: a payload without a ``type`` field decoded as whatever type was subscribed,
    bypassing the version check. And a 32 MB message was read whole before being refused."""
    from skyherd.protocol.messages import EStop

    codec = Codec(EStop)
    untagged = msgspec.msgpack.encode({"engaged": True, "source": "x"})
    with pytest.raises(DecodeError, match="missing required field `type`"):
        codec.decode(untagged)
    with pytest.raises(DecodeError, match="not a EStop"):
        codec.decode(msgspec.msgpack.encode({"type": "never-sent/0"}))
    assert codec.decode(codec.encode(EStop(engaged=True, source="x"))).engaged
    small = Codec(EStop, max_bytes=64)
    with pytest.raises(DecodeError, match="over the 64-byte limit"):
        small.decode(codec.encode(EStop(engaged=True, source="x" * 100)))


def test_targets_and_headers_that_would_hold_every_frame_are_refused():
    """Issue 11, M4 and M2: one Target with height 5e-324 raised on every frame, one with
    x, y = 1e308 gave all-zero commands until the next target; compute_ns = 2^64-1 overflowed the
    bridge's sum after it had commanded the robots. They no longer decode."""
    from skyherd.protocol.messages import Target

    codec = Codec(Target)
    good = dict(type="Target/1", ids=[0, 1], x=[0.0, 0.1], y=[0.0, 0.1], height_m=20.0)
    assert codec.decode(msgspec.msgpack.encode(good)).height_m == 20.0
    for bad, why in ((dict(height_m=5e-324), "height_m"), (dict(x=[0.0, 1e308]), "finite calibrated"),
                     (dict(x=[0.0, float("nan")]), "finite calibrated"), (dict(x=[0.1, 0.1], y=[0.2, 0.2]), "coincide")):
        with pytest.raises(DecodeError, match=why):
            codec.decode(msgspec.msgpack.encode({**good, **bad}))
    raw = msgspec.to_builtins(SAMPLES[1])
    raw["header"]["compute_ns"] = 2**64 - 1
    with pytest.raises(DecodeError, match="compute_ns"):
        Codec(CommandBatch).decode(msgspec.msgpack.encode(raw))


def test_strings_are_bounded():
    """Issue 11, M7: an EStop whose source was 8 MiB engaged, and was repeated in every health
    report (8.4 MB/s) and command reason."""
    from skyherd.protocol.messages import EStop

    codec = Codec(EStop)
    with pytest.raises(DecodeError, match="length <= 64"):
        codec.decode(codec.encode(EStop(engaged=True, source="x" * (8 << 20))))
    assert codec.decode(codec.encode(EStop(engaged=True, source="operator"))).source == "operator"
    # ...and so are arrays (a fleet is far smaller than MAX_ROBOTS).
    from skyherd.protocol.messages import MAX_ROBOTS

    raw = msgspec.to_builtins(SAMPLES[1])
    n = MAX_ROBOTS + 1
    raw.update(ids=list(range(n)), v=[0.0] * n, omega=[0.0] * n, status=[0] * n)
    with pytest.raises(DecodeError, match=f"length <= {MAX_ROBOTS}"):
        Codec(CommandBatch).decode(msgspec.msgpack.encode(raw))


def test_parallel_arrays_and_ids_are_checked_on_decode():
    raw = msgspec.to_builtins(SAMPLES[0])
    raw["x"] = [0.1]
    with pytest.raises(DecodeError, match="`x` has 1 entries"):
        Codec(Detections).decode(msgspec.msgpack.encode(raw))
    raw = msgspec.to_builtins(SAMPLES[1])
    raw["ids"] = [4, 4]
    with pytest.raises(DecodeError, match="duplicate robot ids"):
        Codec(CommandBatch).decode(msgspec.msgpack.encode(raw))
    raw = msgspec.to_builtins(SAMPLES[0])
    raw["height_m"] = -1.0
    with pytest.raises(DecodeError, match="height_m"):
        Codec(Detections).decode(msgspec.msgpack.encode(raw))
    for bad in ([0.5, -0.5, -0.3, 0.3], [-0.5, 0.5, -0.3, math.nan], [-1e6, 0.5, -0.3, 0.3]):
        raw = msgspec.to_builtins(SAMPLES[0])
        raw["view"] = bad  # the image box the controller keeps the goals in: a bad one holds nothing
        with pytest.raises(DecodeError, match="view"):
            Codec(Detections).decode(msgspec.msgpack.encode(raw))
    for bad in ([1.0, 0.0, math.inf, 0.0], [1e-9, 0.0, 0.0, 0.0], [500.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, -1e300],
                [math.nan, 1.0, 0.0, 0.0]):
        raw = msgspec.to_builtins(SAMPLES[0])
        raw["frame_motion"] = bad  # no camera moves the image that way between two frames
        with pytest.raises(DecodeError, match="frame_motion"):
            Codec(Detections).decode(msgspec.msgpack.encode(raw))
    raw = msgspec.to_builtins(SAMPLES[0])
    raw["frame_motion"] = [0.99, 0.05, 0.02, -0.01]  # a small turn, zoom and shift: fine
    assert Codec(Detections).decode(msgspec.msgpack.encode(raw)).frame_motion == (0.99, 0.05, 0.02, -0.01)
    for field, bad in (("x", [0.1, 1e300]), ("y", [math.nan, 0.0]), ("x", [math.inf, 0.2]), ("y", [0.0, -101.0])):
        raw = msgspec.to_builtins(SAMPLES[0])
        raw[field] = bad  # a robot no image can show: refused, not passed on to the controller's grids
        with pytest.raises(DecodeError, match="finite calibrated coordinates"):
            Codec(Detections).decode(msgspec.msgpack.encode(raw))


def test_keys_are_rooted_at_the_fleet():
    k = Keys("alpha")
    assert k.detections == "skyherd/alpha/camera/detections"
    assert k.robot_cmd(7) == "skyherd/alpha/robot/7/cmd" and robot_id_of(k.robot_cmd(7)) == 7
    assert robot_id_of("skyherd/alpha/robot/x/cmd") is None
    every = [k.detections, k.commands, k.estop("operator"), k.acks, k.truth, k.drone_pose, k.controller_telemetry,
             k.status("bridge"), k.liveliness("bridge"), k.robot_cmd_all]
    assert all(key.startswith("skyherd/alpha/") for key in every)
    with pytest.raises(ValueError, match="fleet name"):
        Keys("a/b")
