"""``skyherd camera``: frames in, detections out.

The frame source is an interface (:class:`FrameSource`): until the pixel pipeline lands, the
simulated camera is a :class:`ProjectionSource` -- the ground truth projected through the camera
model from the drone's pose, with the scenario's detector faults. The controller sees only the
:class:`~skyherd.protocol.messages.Detections` either produces.

Until the MAVLink drone exists the camera also flies the scenario's trajectory itself and
publishes the drone pose.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Protocol

import numpy as np

from skyherd.protocol.keys import Keys
from skyherd.protocol.messages import Detections, DronePose, FrameHeader, RobotStates
from skyherd.sim.camera import CameraPose
from skyherd.sim.detection import detect
from skyherd.sim.scenario import World, load

from .runtime import Runtime, add_common_args, log, serve, setup_logging, zenoh_config
from .simulation import frame_motion


class FrameSource(Protocol):
    """Anything that turns "now" into one frame's detections (or None: no frame yet)."""

    def capture(self, seq: int) -> Detections | None: ...


class ProjectionSource:
    """The simulated camera: latest ground truth through the camera model, with faults."""

    def __init__(self, world: World, seed: int | None = None, report_motion: bool = False,
                 pose_from_drone: bool = False, pose_max_age_s: float = 0.5):
        self.world = world
        self.rng = np.random.default_rng(world.scenario.seed + 2 if seed is None else seed)
        self.report_motion = report_motion
        self.pose_from_drone = pose_from_drone
        self.pose_max_age_s = pose_max_age_s
        self.truth: RobotStates | None = None
        self.drone: DronePose | None = None
        self.pose: CameraPose | None = None
        self._prev_pose: CameraPose | None = None
        self.waiting_for = "ground truth"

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

    def capture(self, seq: int) -> Detections | None:
        truth = self.truth
        if truth is None:
            self.waiting_for = "ground truth"
            return None
        stamp = time.time_ns()  # "capture"
        t0 = time.perf_counter_ns()
        cam = self._camera_pose(truth.sim_time_s)
        if cam is None:
            return None
        pose = np.column_stack([truth.x, truth.y, truth.phi])
        points, heading = detect(pose, cam, self.world.intrinsics, self.world.noise, self.rng)
        seen = np.isfinite(points[:, 0])
        motion = None
        if self.report_motion and self._prev_pose is not None:
            A, t = frame_motion(self._prev_pose, cam)
            motion = (A.real, A.imag, t.real, t.imag)
        self._prev_pose, self.pose = cam, cam
        ids = np.asarray(truth.ids)[seen]
        det = Detections(header=FrameHeader(seq=seq, stamp_ns=stamp, frame_time_s=truth.sim_time_s),
                         height_m=cam.height, ids=ids.tolist(), x=points[seen, 0].tolist(),
                         y=points[seen, 1].tolist(), heading=heading[seen].tolist(), frame_motion=motion)
        det.header.compute_ns = time.perf_counter_ns() - t0  # the simulated detector's work
        return det


class CameraService:
    name = "camera"

    def __init__(self, rt: Runtime, source: FrameSource, rate_hz: float):
        self.rt = rt
        self.source = source
        self.rate_hz = rate_hz
        self._det = rt.publisher(rt.keys.detections, Detections)
        self._pose = None
        if isinstance(source, ProjectionSource):
            rt.subscribe(rt.keys.truth, RobotStates, source.on_truth)
            if source.pose_from_drone:
                rt.subscribe(rt.keys.drone_pose, DronePose, source.on_drone_pose)
            else:  # the camera flies the trajectory itself and says where it is
                self._pose = rt.publisher(rt.keys.drone_pose, DronePose)

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        seq = 0
        waiting_logged = False
        while not stop.is_set():
            next_t += period
            det = self.source.capture(seq)
            if det is None:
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


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd camera", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="frames per second (default: the scenario's controller.rate_hz)")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    parser.add_argument("--pose-from-drone", action="store_true",
                        help="take the camera pose from the drone adapter (MAVLink) instead of flying the trajectory")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    sc = load(args.scenario)
    world = World.from_scenario(sc, args.seed)
    source = ProjectionSource(world, report_motion=sc.controller.camera_motion == "known",
                              pose_from_drone=args.pose_from_drone)

    def run(stop: threading.Event) -> None:
        with Runtime("camera", Keys(args.fleet), zenoh_config(args)) as rt:
            CameraService(rt, source, args.rate or sc.controller.rate_hz).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
