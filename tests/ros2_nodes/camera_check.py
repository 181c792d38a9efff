"""The ROS 2 camera source against a real rclpy publisher of Image, CompressedImage and
CameraInfo (run under the ROS 2 interpreter by tests/test_ros2.py); one JSON object on stdout.

The frame is fig5's robots rendered with their ArUco markers from the mission height; the source must get the
intrinsics from CameraInfo, decode both kinds and find every marker, stamped with the header.
"""

import json
import time

import cv2
import numpy as np
import rclpy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from skyherd.services.camera import HeightFromDrone
from skyherd.services.ros2_camera import Ros2ImageSource
from skyherd.services.vision import MarkerDetector
from skyherd.sim.camera import CameraPose
from skyherd.sim.render import Renderer
from skyherd.sim.scenario import World, load

world = World.from_scenario(load("fig5"))
intr = world.intrinsics
height = world.scenario.camera.height_m
x, y, _ = world.trajectory.pose(0.0)
renderer = Renderer(intr, np.arange(world.n), world.scenario.vision.dictionary, world.scenario.vision.marker_size_m,
                    world.scenario.robots.footprint_radius_m)
frame = renderer.render(world.initial_pose, CameraPose(x, y, 0.0, height))

rclpy.init()
pub_node = rclpy.create_node("test_camera_driver")
raw = pub_node.create_publisher(Image, "/drone/camera/image_raw", 10)
comp = pub_node.create_publisher(CompressedImage, "/drone/camera/image_raw/compressed", 10)
info_pub = pub_node.create_publisher(CameraInfo, "/drone/camera/camera_info", 10)

info = CameraInfo()
info.width, info.height = intr.width, intr.height
info.k = [float(v) for v in np.asarray(intr.K).ravel()]
info.d = [0.0] * 5
info.distortion_model = "plumb_bob"


def make_detector(cam):
    return MarkerDetector(cam, range(world.n), world.scenario.vision.dictionary)


results = {}
for name, topic in (("image", "/drone/camera/image_raw"), ("compressed", "/drone/camera/image_raw/compressed")):
    source = Ros2ImageSource(topic, make_detector, HeightFromDrone(height))
    det, waited, stamps = None, [], set()
    end = time.monotonic() + 10.0
    seq = 0
    while det is None and time.monotonic() < end:
        stamp = time.time_ns()
        stamps.add(stamp)
        sec, nsec = divmod(stamp, 1_000_000_000)
        info.header.stamp.sec, info.header.stamp.nanosec = sec, nsec
        info_pub.publish(info)
        if name == "image":
            msg = Image()
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            msg.height, msg.width = frame.shape[:2]
            msg.encoding, msg.step = "bgr8", frame.shape[1] * 3
            msg.data = frame.tobytes()
            raw.publish(msg)
        else:
            msg = CompressedImage()
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            msg.format = "jpeg"
            msg.data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
            comp.publish(msg)
        rclpy.spin_once(pub_node, timeout_sec=0.0)
        time.sleep(0.1)
        seq += 1
        det = source.capture(seq)
        if det is None:
            waited.append(source.waiting_for)
    results[name] = {"ids": sorted(det.ids) if det else None,
                     "stamp_is_a_header_stamp": bool(det and det.header.stamp_ns in stamps),
                     "height_m": det.height_m if det else None,
                     "K": np.asarray(source.detector.camera.K).ravel().tolist() if source.detector else None,
                     "waited_for": sorted(set(waited))}
    source.close()
results["expected_ids"] = list(range(world.n))
results["K"] = [float(v) for v in np.asarray(intr.K).ravel()]
pub_node.destroy_node()
rclpy.shutdown()
print(json.dumps(results), flush=True)
