"""A stand-in for robot drivers: real rclpy subscriptions on cmd_vel topics, one JSON line per
message on stdout (run under the ROS 2 interpreter by tests/test_ros2.py).

usage: listener.py TOPIC:twist|twist_stamped ...
"""

import json
import sys

import rclpy
import rclpy.executors
from geometry_msgs.msg import Twist, TwistStamped

rclpy.init()
node = rclpy.create_node("test_robot_drivers")


def on(topic, kind):
    def callback(msg):
        t = msg if kind == "twist" else msg.twist
        out = {"topic": topic, "kind": kind, "lx": t.linear.x, "ly": t.linear.y, "lz": t.linear.z,
               "ax": t.angular.x, "ay": t.angular.y, "az": t.angular.z}
        if kind == "twist_stamped":
            out["stamp_ns"] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            out["frame_id"] = msg.header.frame_id
        print(json.dumps(out), flush=True)

    return callback


for spec in sys.argv[1:]:
    topic, kind = spec.rsplit(":", 1)
    # the default profile a driver uses: reliable, volatile, depth 10
    node.create_subscription(Twist if kind == "twist" else TwistStamped, topic, on(topic, kind), 10)
try:
    # "ready" inside the try: a SIGINT the moment after it (a test stopping the node at once, on
    # a loaded machine) is a clean exit, not an uncaught KeyboardInterrupt (exit -2, seen under
    # two pytest workers)
    print(json.dumps({"ready": True}), flush=True)
    rclpy.spin(node)
except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
    pass  # SIGINT or SIGTERM: leave DDS cleanly (a killed participant leaves its segments in /dev/shm)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
