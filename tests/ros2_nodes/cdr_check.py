"""The adapter's hand-laid CDR bytes against rclpy's own serialisation, padding aside (run under the ROS 2
interpreter by tests/test_ros2.py): prints one JSON line, {"checked": N, "mismatches": [...]}."""

import json
import math

from geometry_msgs.msg import Twist, TwistStamped
from rclpy.serialization import deserialize_message, serialize_message

from skyherd.services.ros2_robots import CdrTwist


def reference(kind: str, v: float, omega: float, stamp_ns: int, frame_id: str):
    t = Twist()
    t.linear.x, t.angular.z = v, omega
    if kind == "twist":
        return t
    msg = TwistStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = frame_id
    msg.twist = t
    return msg


checked, bad = 0, []
frames = ["b", "odom", "base_link", "base_footprint", "tb3_0/base_link", "x" * 256, "rob\u00f6t_\u00e9"]
values = [(0.0, 0.0), (0.2, -1.5), (-0.33, 3.64), (1e300, -1e-300), (math.inf, -math.inf)]
stamps = [0, 1, 1_765_000_000_123_456_789, 2 ** 31 * 1_000_000_000 - 1, -(2 ** 31) * 1_000_000_000, -1]
for kind in ("twist", "twist_stamped"):
    for frame_id in frames if kind == "twist_stamped" else ["base_link"]:
        cdr = CdrTwist(kind, frame_id)
        for v, w in values:
            for stamp in stamps:
                ours = cdr.pack(v, w, stamp)
                theirs = serialize_message(reference(kind, v, w, stamp, frame_id))
                checked += 1
                if kind == "twist_stamped":
                    # CDR leaves the padding before the doubles unspecified (rclpy's holds
                    # whatever the buffer held): compare around it; ours is zeros
                    end = 4 + 12 + len(frame_id.encode()) + 1
                    pad = -(end - 4) % 8
                    if ours[end:end + pad] != bytes(pad):
                        bad.append({"kind": kind, "frame_id": frame_id, "padding": ours[end:end + pad].hex()})
                    ours, theirs = ours[:end] + ours[end + pad:], theirs[:end] + theirs[end + pad:]
                if kind == "twist_stamped" and CdrTwist.stamp_ns(theirs) != stamp:  # what a raw reader takes
                    bad.append({"kind": kind, "frame_id": frame_id, "stamp": stamp, "read": CdrTwist.stamp_ns(theirs)})
                if ours != theirs:
                    bad.append({"kind": kind, "frame_id": frame_id, "v": v, "stamp": stamp,
                                "ours": ours.hex(), "theirs": theirs.hex()})
        # and what a driver decodes from our bytes is what was commanded
        back = deserialize_message(cdr.pack(0.125, -0.5, 7_000_000_003), TwistStamped if kind != "twist" else Twist)
        t = back if kind == "twist" else back.twist
        if (t.linear.x, t.angular.z, t.linear.y, t.angular.x) != (0.125, -0.5, 0.0, 0.0):
            bad.append({"kind": kind, "frame_id": frame_id, "decoded": [t.linear.x, t.angular.z]})
        if kind != "twist" and (back.header.frame_id != frame_id or back.header.stamp.nanosec != 3):
            bad.append({"kind": kind, "frame_id": frame_id, "decoded_header": back.header.frame_id})
print(json.dumps({"checked": checked, "mismatches": bad[:5], "mismatched": len(bad)}), flush=True)
