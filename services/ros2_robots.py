"""skyherd ros2 robots: drive ROS 2 robots, the bridge's commands as Twist on each cmd_vel.

The bridge's per-robot commands in (Zenoh), ``geometry_msgs/Twist`` or ``TwistStamped`` on each
robot's ``cmd_vel`` out (DDS).

It listens *after* the bridge (``robot/<id>/cmd``): the bridge's limits, watchdog and e-stop
have already acted, so every safety property of the stack holds unchanged, and this process
adds its own last line: a robot whose commands stop for ``--timeout`` (0.3 s; the bridge sends
at least every 0.1 s while it lives) gets a zero Twist, and every robot gets zeros when the
adapter stops. v goes to ``linear.x``, omega to ``angular.z``, everything else is 0.

Topics: ``--topic /robot{id}/cmd_vel`` (the template; ``{id}`` is the skyherd robot id), or a
map (``--map robots.toml`` or the scenario's ``[ros2]`` table)::

    topic = "/robot{id}/cmd_vel"     # the template for robots not listed
    type = "twist"                   # or "twist_stamped" (newer drivers' default)
    frame_id = "base_link"           # TwistStamped header.frame_id
    [robots.0]
    topic = "/tb3_0/cmd_vel"
    type = "twist_stamped"

Two ways out (``--via``): ``dds`` (default) publishes with rclpy, as any ROS 2 node; ``zenoh-bridge``
puts the same CDR bytes on the Zenoh key zenoh-bridge-ros2dds routes each topic on (the topic's
name without its leading slash: ``/tb3_0/cmd_vel`` -> ``tb3_0/cmd_vel``), for robots that run that
bridge -- no ROS 2 on skyherd's side, and the commands stay on Zenoh (and its TLS) up to the robot.
Only the bytes and keys are checked here (no bridge binary can run on this machine): see the
README's "Real robots over ROS 2".

QoS: reliable, volatile, keep-last 1. Reliable because a reliable writer matches both
reliable and best-effort readers (TurtleBot, Nav2 and ros2_control subscribe reliable with the
default profile; a best-effort writer would match none of them); depth 1 because only the newest
command means anything -- a queue of stale ones replayed after a hiccup is what a robot must
never get.
"""

from __future__ import annotations

import argparse
import re
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from skyherd.protocol.keys import Keys, robot_id_of
from skyherd.protocol.messages import VelocityCommand

from .ros2_env import add_ros_args, apply_discovery, require_ros2
from .runtime import Runtime, add_common_args, log, serve, setup_logging, zenoh_config

TIMEOUT_S: float = 0.3
DEFAULT_TOPIC = "/robot{id}/cmd_vel"
KINDS = ("twist", "twist_stamped")
STAMP_MIN_NS, STAMP_END_NS = -(2 ** 31) * 1_000_000_000, 2 ** 31 * 1_000_000_000  # builtin_interfaces/Time
# ROS 2 topic names: tokens of letters, digits and underscores, not starting with a digit, joined by "/"
_TOPIC = re.compile(r"^~?/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


class TopicMapError(ValueError):
    """A topic map that cannot be used, with where and why."""


class _RobotEntry(msgspec.Struct, forbid_unknown_fields=True):
    topic: str
    type: str = ""  # default: the map's


class _MapFile(msgspec.Struct, forbid_unknown_fields=True):
    topic: str = DEFAULT_TOPIC
    type: str = "twist"
    frame_id: str = "base_link"
    robots: dict[str, _RobotEntry] = {}


@dataclass(frozen=True)
class TopicMap:
    """Robot id -> (topic, message kind)."""

    template: str = DEFAULT_TOPIC
    kind: str = "twist"
    frame_id: str = "base_link"
    explicit: dict[int, tuple[str, str]] = field(default_factory=dict)
    source: str = "topic map"  # where it came from, for its errors

    def topic(self, robot: int) -> tuple[str, str]:
        return self.explicit.get(robot) or (self.template.format(id=robot), self.kind)

    def check(self, ids, where: str | None = None) -> "TopicMap":
        """Every robot gets a valid, distinct topic; raises TopicMapError."""
        where = where or self.source
        if self.kind not in KINDS:
            raise TopicMapError(f"{where}: type must be one of {', '.join(KINDS)}, got {self.kind!r}")
        ids = list(ids)
        if "{id}" not in self.template and len(set(ids) - set(self.explicit)) > 1:
            raise TopicMapError(f"{where}: the topic template {self.template!r} has no {{id}}: every robot not listed "
                                "would get the same topic")
        unknown = sorted(set(self.explicit) - set(ids))
        if unknown:
            raise TopicMapError(f"{where}: robots {unknown} are not in the fleet (ids {ids[0]}..{ids[-1]})")
        seen: dict[str, tuple[int, str]] = {}
        for rid in ids:
            try:
                name, kind = self.topic(rid)
            except (KeyError, IndexError, ValueError) as exc:
                raise TopicMapError(f"{where}: topic template {self.template!r} cannot be filled ({exc}); "
                                    "use {id} for the robot id") from None
            if not _TOPIC.match(name):
                raise TopicMapError(f"{where}: robot {rid}: {name!r} is not a valid ROS 2 topic name")
            if kind not in KINDS:
                raise TopicMapError(f"{where}: robot {rid}: type must be one of {', '.join(KINDS)}, got {kind!r}")
            # "robot1/cmd_vel" is "/robot1/cmd_vel" (relative to the root namespace, and the same
            # Zenoh-bridge key): compared without the leading slash
            same = name[1:] if name.startswith("/") else name
            if same in seen:
                other, spelt = seen[same]
                raise TopicMapError(f"{where}: robots {other} and {rid} would share the topic {name}"
                                    + (f" (robot {other}'s {spelt} is the same name)" if spelt != name else ""))
            seen[same] = (rid, name)
        return self


def topic_map_from(data: dict | None, where: str) -> TopicMap:
    """A TopicMap from a parsed TOML table (the map file, or a scenario's ``[ros2]``)."""
    try:
        spec = msgspec.convert(data or {}, _MapFile)
    except msgspec.ValidationError as exc:
        raise TopicMapError(f"{where}: {exc}") from None
    explicit = {}
    for key, entry in spec.robots.items():
        if not key.isdigit():
            raise TopicMapError(f"{where}: robots.{key}: robot ids are non-negative integers")
        if int(key) in explicit:
            raise TopicMapError(f"{where}: robots.{key}: robot {int(key)} is listed twice")
        explicit[int(key)] = (entry.topic, entry.type or spec.type)
    if not spec.frame_id or len(spec.frame_id) > 256:
        raise TopicMapError(f"{where}: frame_id must be 1 to 256 characters")
    return TopicMap(spec.topic, spec.type, spec.frame_id, explicit, where)


def load_topic_map(path: str) -> TopicMap:
    import tomllib

    p = Path(path)
    if not p.is_file():
        raise TopicMapError(f"{path}: no such topic map file")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise TopicMapError(f"{path}: not TOML ({exc})") from None
    return topic_map_from(data, path)


def command_qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class CdrTwist:
    """A ``Twist`` or ``TwistStamped`` serialised as rclpy would (CDR, little endian), for
    ``Publisher.publish(bytes)``: the adapter fills three numbers into a fixed layout instead of
    having rclpy convert a Python message and serialise it (the per-command cost, which a
    fleet's later commands of a frame wait behind: 10-13 -> ~5 us a command here). The bytes are
    pinned against ``rclpy.serialization.serialize_message`` by the tests.

    Layout: the 4-byte encapsulation header (CDR_LE), then for TwistStamped ``int32 sec,
    uint32 nanosec, uint32 len, frame_id + NUL`` padded to 8 (alignment counts from after the
    header), then the six doubles linear.xyz, angular.xyz."""

    _HEADER = b"\x00\x01\x00\x00"

    def __init__(self, kind: str, frame_id: str = "base_link"):
        self.kind = kind
        if kind == "twist":
            self._struct = struct.Struct("<4s6d")
        else:
            name = frame_id.encode() + b"\x00"
            pad = -(12 + len(name)) % 8
            self._struct = struct.Struct(f"<4siII{len(name)}s{pad}x6d")
            self._name = name

    def pack(self, v: float, omega: float, stamp_ns: int) -> bytes:
        if self.kind == "twist":
            return self._struct.pack(self._HEADER, v, 0.0, 0.0, 0.0, 0.0, omega)
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return self._struct.pack(self._HEADER, sec, nanosec, len(self._name), self._name, v, 0.0, 0.0, 0.0, 0.0, omega)

    _STAMP = struct.Struct("<iI")

    @classmethod
    def stamp_ns(cls, data: bytes) -> int:
        """The header stamp of a serialised TwistStamped, read where :meth:`pack` wrote it: what a
        raw (``raw=True``) subscription needs, without deserialising the message."""
        sec, nanosec = cls._STAMP.unpack_from(data, 4)
        return sec * 1_000_000_000 + nanosec


def message_type(kind: str):
    from geometry_msgs.msg import Twist, TwistStamped

    return Twist if kind == "twist" else TwistStamped


class _DdsSink:
    """One rclpy publisher per robot: the commands go out over DDS, as a ROS 2 node's would.
    ``where``: each robot's topic; ``what``/``deaf``/``how``: the words health uses."""

    what, deaf, how = "topic", "driver not running", "on ROS 2"

    def __init__(self, ids: list[int], topics: TopicMap):
        import rclpy

        self._rclpy = rclpy
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node("skyherd_robots", context=self._context)
        qos = command_qos()
        self.where = {rid: topics.topic(rid)[0] for rid in ids}
        self._pubs = {rid: self.node.create_publisher(message_type(topics.topic(rid)[1]), self.where[rid], qos)
                      for rid in ids}

    def put(self, rid: int, data: bytes, last: bool = False) -> None:
        self._pubs[rid].publish(data)  # serialised bytes: rclpy publishes them as they are (reliable)

    def unheard(self) -> list[int]:
        return [rid for rid, pub in self._pubs.items() if pub.get_subscription_count() == 0]

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.shutdown(context=self._context)


def bridge_key(topic: str, prefix: str = "") -> str:
    """The Zenoh key zenoh-bridge-ros2dds routes a ROS 2 topic on: the topic's name without its
    leading slash (``/tb3_0/cmd_vel`` -> ``tb3_0/cmd_vel``), after ``prefix/`` if one is given.
    A node-relative name (``~/...``) has no node to be relative to here: an error."""
    if topic.startswith("~"):
        raise TopicMapError(f"{topic!r}: a node-relative topic cannot be reached through the Zenoh bridge; "
                            "give the absolute name")
    key = topic.lstrip("/")
    return f"{prefix.strip('/')}/{key}" if prefix.strip("/") else key


class _ZenohBridgeSink:
    """One Zenoh publisher per robot on zenoh-bridge-ros2dds's key for its topic: the same CDR
    bytes, no ROS 2 on this side (the bridge on the robot writes them to its DDS reader).
    ``where``: each robot's key."""

    what, deaf, how = "Zenoh key", "no bridge routing it", "on ROS 2 through the Zenoh bridge"

    def __init__(self, session, ids: list[int], topics: TopicMap, prefix: str = ""):
        import zenoh

        # Reliable, as the DDS writer is; dropped, not blocking, when the link is congested (a
        # command 33 ms old is worth nothing, and the next is on its way). Not express: batched
        # with the frame's other commands. Measured at 100 robots, 30 Hz (skyherd bench ros2):
        # express lost 13 % of the commands (2360 of 18000) at 4.1 ms; batched lost none at 2.1.
        self._pubs = {rid: session.declare_publisher(bridge_key(topics.topic(rid)[0], prefix),
                                                     reliability=zenoh.Reliability.RELIABLE,
                                                     congestion_control=zenoh.CongestionControl.DROP)
                      for rid in ids}
        self.where = {rid: str(pub.key_expr) for rid, pub in self._pubs.items()}
        self._session = session
        self._block = zenoh.CongestionControl.BLOCK

    def put(self, rid: int, data: bytes, last: bool = False) -> None:
        if last:  # the exit's zeros: these must not be dropped, whatever the congestion
            self._session.put(self.where[rid], data, congestion_control=self._block)
        else:
            self._pubs[rid].put(data)

    def unheard(self) -> list[int]:
        """Robots whose key no subscriber matches (no bridge routing that topic)."""
        return [rid for rid, pub in self._pubs.items() if not pub.matching_status.matching]

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


VIAS = ("dds", "zenoh-bridge")


def _check_key(key: str, what: str) -> None:
    """A key Zenoh accepts for a publisher; TopicMapError naming ``what`` and the rule if not."""
    import zenoh

    if not key:
        raise TopicMapError(f"{what} is empty")
    if bad := sorted(set(key) & set("*$?#")):
        raise TopicMapError(f"{what} {key!r}: {' '.join(bad)} cannot be in a key one publishes on (wildcards)")
    if "//" in key or key.endswith("/"):
        raise TopicMapError(f"{what} {key!r}: an empty chunk (two slashes, or one at the end)")
    try:
        zenoh.KeyExpr(key)
    except Exception as exc:  # zenoh raises its own error type for a malformed key
        raise TopicMapError(f"{what} {key!r} is not a valid Zenoh key ({exc})") from None


class Ros2RobotsService:
    """Zenoh ``robot/<id>/cmd`` -> each robot's cmd_vel: over DDS (``via="dds"``, rclpy) or as the
    same CDR bytes on zenoh-bridge-ros2dds's Zenoh keys (``via="zenoh-bridge"``, no ROS here)."""

    name = "ros2"

    def __init__(self, rt: Runtime, ids: list[int], topics: TopicMap, timeout_s: float = TIMEOUT_S,
                 via: str = "dds", key_prefix: str = ""):
        if via not in VIAS:
            raise ValueError(f"via must be one of {', '.join(VIAS)}, got {via!r}")
        self.rt = rt
        self.ids = ids
        self.topics = topics
        self.timeout_s = timeout_s
        self.sink = _DdsSink(ids, topics) if via == "dds" else _ZenohBridgeSink(rt.session, ids, topics, key_prefix)
        cdr = {kind: CdrTwist(kind, topics.frame_id) for kind in KINDS}
        self._cdr = {rid: cdr[topics.topic(rid)[1]] for rid in ids}
        self._lock = threading.Lock()
        self._last_at = {rid: -float("inf") for rid in ids}  # monotonic time of the last command
        self._zeroed = {rid: True for rid in ids}  # the last thing sent was a zero
        self.zeros_sent = 0
        self._stopping = False
        rt.subscribe(rt.keys.robot_cmd_all, VelocityCommand, self._on_command)
        log.info("ros2 (%s): %d robots, %s", via, len(ids),
                 ", ".join(f"{rid}->{self.sink.where[rid]}" for rid in ids[:4]) + (" ..." if len(ids) > 4 else ""))

    def _publish(self, rid: int, v: float, omega: float, stamp_ns: int, last: bool = False) -> None:
        self.sink.put(rid, self._cdr[rid].pack(v, omega, stamp_ns), last)
        self.rt.counters["published"] += 1

    def _on_command(self, cmd: VelocityCommand, key: str) -> None:
        rid = robot_id_of(key)
        if rid != cmd.robot or rid not in self._cdr:
            self.rt.reject(key, f"command for robot {cmd.robot} on the key of robot {rid}, or a robot with no topic",
                           "unknown_robot")
            return
        stamp = cmd.header.stamp_ns if cmd.header is not None else cmd.issued_ns
        if not STAMP_MIN_NS <= stamp < STAMP_END_NS:
            self.rt.reject(key, f"stamp {stamp} ns does not fit a ROS 2 time (int32 seconds)", "bad_stamp")
            return
        with self._lock:
            if self._stopping:  # the zeros of the exit are the last word
                return
            self._last_at[rid] = time.monotonic()
            self._zeroed[rid] = cmd.v == 0.0 and cmd.omega == 0.0
            self._publish(rid, cmd.v, cmd.omega, stamp)

    def zero_all(self, last: bool = False) -> None:
        with self._lock:
            for rid in self.ids:
                self._publish(rid, 0.0, 0.0, time.time_ns(), last)
                self._zeroed[rid] = True
            self.zeros_sent += len(self.ids)

    def watchdog(self) -> int:
        """Zero every robot whose commands stopped; how many there are now."""
        now = time.monotonic()
        stale = 0
        with self._lock:
            for rid in self.ids:
                if now - self._last_at[rid] > self.timeout_s:
                    stale += 1
                    if not self._zeroed[rid]:
                        self._publish(rid, 0.0, 0.0, time.time_ns())
                        self._zeroed[rid] = True
                        self.zeros_sent += 1
                        self.rt.counters["watchdog_zeros"] += 1
        return stale

    def unheard(self) -> list[int]:
        """Robots whose topic has no subscriber: a driver not running, or a wrong namespace (under
        the Zenoh bridge: no bridge routing their key)."""
        return self.sink.unheard()

    def run(self, stop: threading.Event) -> None:
        started = time.monotonic()
        deaf: list[int] = []
        checked = started
        try:
            while not stop.is_set():
                stale = self.watchdog()
                now = time.monotonic()
                if now - started > 2.0 and now - checked >= 1.0:  # after DDS discovery; once a second
                    deaf, checked = self.unheard(), now
                self.rt.degraded = bool(deaf) or (stale > 0 and self.rt.counters["published"] > 0)
                parts = []
                if deaf:
                    sink = self.sink
                    parts.append(f"no subscriber on the {sink.what} of robots {deaf[:8]}{' ...' if len(deaf) > 8 else ''} "
                                 f"(e.g. {sink.where[deaf[0]]}): {sink.deaf}, or another name?")
                if stale:
                    parts.append(f"no commands from the bridge for {stale} of {len(self.ids)} robots: held at zero")
                self.rt.detail = "; ".join(parts) or f"{len(self.ids)} robots {self.sink.how}"
                stop.wait(0.05)
        finally:
            with self._lock:
                self._stopping = True
            log.info("ros2: stopping: zero Twist to every robot")
            try:
                for _ in range(3):  # reliable, but a driver that just joined may miss the first
                    self.zero_all(last=True)
                    time.sleep(0.05)
            finally:
                self.sink.close()


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd ros2 robots", description=__doc__.split("\n\n")[0])
    add_common_args(parser)
    add_topic_args(parser)
    parser.add_argument("--timeout", type=float, default=TIMEOUT_S, metavar="S",
                        help=f"zero a robot whose commands stop for this long (default {TIMEOUT_S} s)")
    parser.add_argument("--via", choices=VIAS, default="dds",
                        help="dds (default): rclpy publishers on each topic; zenoh-bridge: the same CDR bytes on "
                             "the Zenoh key zenoh-bridge-ros2dds routes each topic on (the topic without its "
                             "leading slash), for robots that run the bridge: no ROS 2 installed here")
    parser.add_argument("--key-prefix", default="", metavar="P",
                        help="with --via zenoh-bridge: put P/ before every key (a bridge whose keys are prefixed)")
    add_ros_args(parser)
    return parser


def add_topic_args(parser: argparse.ArgumentParser) -> None:
    """The topic map's flags, shared by the adapter and the ROS 2 simulated fleet."""
    g = parser.add_argument_group("topics")
    g.add_argument("--topic", default=None, help=f"topic template, {{id}} = robot id (default {DEFAULT_TOPIC}); "
                   "with --map it replaces the map's template, not its listed robots")
    g.add_argument("--type", choices=KINDS, default=None, help="message type (default twist); with --map, for the "
                   "robots the template covers")
    g.add_argument("--frame-id", default=None, help="TwistStamped header.frame_id (default base_link)")
    g.add_argument("--map", default=None, metavar="FILE.toml",
                   help="robot id -> topic/type map (default: the scenario's [ros2] table, else the template)")


def resolve_topics(args, sc, n: int | None = None) -> TopicMap:
    """--map, else the scenario's [ros2], then --topic/--type/--frame-id on top; checked for the
    fleet's ``n`` robots (default: the scenario's)."""
    if args.map:
        topics = load_topic_map(args.map)
    else:
        topics = topic_map_from(sc.ros2, f"scenario {sc.name} [ros2]") if getattr(sc, "ros2", None) else TopicMap()
    overrides = {k: v for k, v in (("template", args.topic), ("kind", args.type), ("frame_id", args.frame_id)) if v}
    if overrides:
        topics = TopicMap(**{**topics.__dict__, **overrides})
    return topics.check(range(_fleet_size(sc) if n is None else n))


def _fleet_size(sc) -> int:
    from skyherd.sim.scenario import World

    return World.from_scenario(sc).n


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    from skyherd.sim.scenario import load

    sc = load(args.scenario)
    n = _fleet_size(sc)
    try:
        topics = resolve_topics(args, sc, n)  # a bad map fails here, before anything starts
        if args.via == "zenoh-bridge":
            if args.key_prefix:
                _check_key(args.key_prefix.strip("/"), "--key-prefix")
            for rid in range(n):
                _check_key(bridge_key(topics.topic(rid)[0], args.key_prefix), f"robot {rid}'s key")
            if args.domain_id is not None or args.discovery is not None:
                raise TopicMapError("--domain-id and --discovery are DDS settings: --via zenoh-bridge uses none "
                                    "(the robot's bridge has its own)")
        elif args.key_prefix:
            raise TopicMapError("--key-prefix is for --via zenoh-bridge")
    except TopicMapError as exc:
        raise SystemExit(f"skyherd ros2 robots: {exc}") from None
    if args.via == "dds":  # the Zenoh bridge needs no ROS 2 on this side
        require_ros2("skyherd.services.ros2_robots", argv)
        apply_discovery(args.domain_id, args.discovery)

    def run(stop: threading.Event) -> None:
        with Runtime("ros2", Keys(args.fleet), zenoh_config(args)) as rt:
            Ros2RobotsService(rt, list(range(n)), topics, args.timeout, args.via, args.key_prefix).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
