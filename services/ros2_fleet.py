"""``skyherd ros2 fleet``: the simulated robots as ROS 2 nodes, each listening on its cmd_vel.

The same simulated fleet as ``skyherd fleet`` (unicycles integrated at 100 Hz, firmware timeout,
the robots' limits, ground truth on Zenoh for the simulated camera), except that its commands
arrive over DDS: one rclpy node per robot (``skyherd_sim_robot_<id>``) subscribed to the topic
the topic map gives it (Twist or TwistStamped), as a TurtleBot's driver would be. With
``skyherd ros2 robots`` in front of it, the whole loop runs through real ROS 2
(``skyherd run fig5 --robots ros2``).
"""

from __future__ import annotations

import argparse
import sys
import threading

from skyherd.protocol.keys import Keys

from .fleet import FIRMWARE_TIMEOUT_S, FleetService
from .ros2_env import add_ros_args, apply_discovery, require_ros2
from .ros2_robots import TopicMap, TopicMapError, add_topic_args, command_qos, message_type, resolve_topics
from .runtime import Runtime, log, serve, setup_logging, zenoh_config
from .telemetry import Telemetry


class Ros2FleetService(FleetService):
    """:class:`FleetService` with its commands from one rclpy node per robot."""

    name = "fleet"

    def __init__(self, rt: Runtime, world, topics: TopicMap, speed: float = 1.0,
                 firmware_timeout_s: float = FIRMWARE_TIMEOUT_S):
        import rclpy

        from .ros2_env import spinning_executor

        super().__init__(rt, world, speed, firmware_timeout_s, zenoh_commands=False)
        self._rclpy = rclpy
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        self._executor = spinning_executor(self._context)
        self.nodes = []
        qos = command_qos()
        for rid in self.ids:
            topic, kind = topics.topic(rid)
            node = rclpy.create_node(f"skyherd_sim_robot_{rid}", context=self._context)
            node.create_subscription(message_type(kind), topic, self._callback(rid, kind, topic), qos)
            self._executor.add_node(node)
            self.nodes.append(node)

    def _callback(self, rid: int, kind: str, topic: str):
        def on_twist(msg) -> None:
            t = msg if kind == "twist" else msg.twist
            self.rt.counters["received"] += 1
            self.accept(rid, t.linear.x, t.angular.z, topic)

        return on_twist

    def run(self, stop: threading.Event) -> None:
        spin = threading.Thread(target=self._spin, args=(stop,), name="ros2-fleet-spin", daemon=True)
        spin.start()
        try:
            super().run(stop)
        finally:
            stop.set()
            spin.join(2.0)
            self._executor.shutdown(timeout_sec=1.0)  # let go of the nodes' handles before they go
            for node in self.nodes:
                node.destroy_node()
            self._rclpy.shutdown(context=self._context)

    def _spin(self, stop: threading.Event) -> None:
        while not stop.is_set() and self._context.ok():
            self._executor.spin_once(timeout_sec=0.05)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """``skyherd fleet``'s flags, the topic map's and ROS 2's."""
    from . import fleet

    parser = fleet.build_parser(parser or argparse.ArgumentParser(prog="skyherd ros2 fleet",
                                                                  description=__doc__.splitlines()[0]))
    add_topic_args(parser)
    add_ros_args(parser)
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    from skyherd.sim.scenario import World, load

    sc = load(args.scenario)
    try:
        topics = resolve_topics(args, sc)
    except TopicMapError as exc:
        raise SystemExit(f"skyherd ros2 fleet: {exc}") from None
    require_ros2("skyherd.services.ros2_fleet", argv)
    apply_discovery(args.domain_id, args.discovery)
    world = World.from_scenario(sc, args.seed)

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args("fleet", args)
        with Runtime("fleet", Keys(args.fleet), zenoh_config(args), telemetry=telemetry) as rt:
            log.info("fleet: %d robots as ROS 2 nodes, speed x%g", world.n, args.speed)
            Ros2FleetService(rt, world, topics, args.speed, args.firmware_timeout).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
