"""``skyherd recorder``: logs the control stages into the stack's Rerun recording, from Zenoh.

The camera, the controller and the bridge already publish everything telemetry wants --
``Detections``, JPEG ``Image`` frames, ``ControllerTelemetry`` with the ``CommandBatch`` it
belongs to, ``CommandAck``, ``ServiceHealth`` -- so this process subscribes to those and logs
them for them, with the same loggers (:mod:`.telemetry`) and into the same recording. Rerun then
costs the control processes nothing; the fleet, the drone adapter and the router log their own
stages directly. (``skyherd <service> --rerun-connect/--rerun-save`` still logs inline, for a
service run by hand.)
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from skyherd.protocol.keys import Keys, service_role
from skyherd.protocol.messages import CommandAck, CommandBatch, ControllerTelemetry, Detections, Image, ServiceHealth
from skyherd.sim.scenario import World, load

from .runtime import Runtime, add_common_args, serve, setup_logging, zenoh_config
from .telemetry import (CONTROL_SERVICES, Telemetry, log_ack, log_camera_model, log_controller, log_detections,
                        log_health, log_image, log_series_names)

PENDING_MAX: int = 64  # half-frames (a batch or its telemetry) kept waiting for the other half


class RecorderService:
    name = "recorder"

    def __init__(self, rt: Runtime, world: World, camera=None):
        """``camera``: the camera's CameraModel, to draw overlays with (default: the scenario's)."""
        self.rt = rt
        tel = rt.telemetry
        names = world.camera_names if len(world.cameras) > 1 else [None]
        for rig, name in zip(world.cameras, names):
            if camera is None:
                intr = rig.intrinsics
                tel.submit(log_camera_model, intr.K, intr.width, intr.height, name)
            else:
                tel.submit(log_camera_model, camera.K, camera.width, camera.height, name)
        self._named: tuple | None = None
        self._batches: dict[int, CommandBatch] = {}  # halves of a frame waiting for the other
        self._tels: dict[int, ControllerTelemetry] = {}
        self._lock = threading.Lock()
        for name in names:  # each camera its own keys and image view
            k = rt.keys.for_camera(name)
            rt.subscribe(k.detections, Detections, lambda det, _k, c=name: self.on_detections(det, c))
            rt.subscribe(k.camera_image, Image, lambda m, _k, c=name: tel.submit(log_image, m, c))
        rt.subscribe(rt.keys.commands, CommandBatch, self.on_batch)
        rt.subscribe(rt.keys.controller_telemetry, ControllerTelemetry, self.on_controller)
        rt.subscribe(rt.keys.acks, CommandAck, self.on_ack)
        rt.subscribe(rt.keys.status_all, ServiceHealth, self.on_health)

    def on_detections(self, det: Detections, camera: str | None = None) -> None:
        if self.rt.telemetry.wants(det.header.seq):
            self.rt.telemetry.submit(log_detections, det, camera)

    def on_batch(self, batch: CommandBatch, _key: str) -> None:
        if self.rt.telemetry.wants(batch.header.seq):
            self._pair(batch.header.seq, batch=batch)

    def on_controller(self, tel: ControllerTelemetry, _key: str) -> None:
        if self.rt.telemetry.wants(tel.header.seq):
            self._pair(tel.header.seq, tel=tel)

    def _pair(self, seq: int, batch: CommandBatch | None = None, tel: ControllerTelemetry | None = None) -> None:
        """The controller publishes a frame's batch, then its telemetry, on two keys whose
        callbacks may run in either order here: log once both halves are in."""
        with self._lock:
            if batch is not None:
                tel = self._tels.pop(seq, None)
                if tel is None:
                    self._keep(self._batches, seq, batch)
                    return
            else:
                batch = self._batches.pop(seq, None)
                if batch is None:
                    self._keep(self._tels, seq, tel)
                    return
        self._log_controller(tel, batch)

    def _keep(self, pending: dict, seq: int, msg) -> None:
        pending[seq] = msg
        while len(pending) > PENDING_MAX:
            pending.pop(min(pending))
            self.rt.counters["unpaired_telemetry"] += 1

    def _log_controller(self, tel: ControllerTelemetry, batch: CommandBatch) -> None:
        seq = tel.header.seq
        ids = tuple(batch.ids)
        if ids != self._named:  # a new fleet or target: name the series once
            self._named = ids
            self.rt.telemetry.submit(log_series_names, list(ids), ("capture -> recorder", "compute: camera + controller"))
        pairwise = np.asarray(tel.pairwise, dtype=float).reshape(-1, 4) if tel.pairwise else None
        goals = np.column_stack([tel.goals_x, tel.goals_y])
        # Seen from here: capture -> this process (the controller's arrival plus one hop), and
        # the compute the frame has accumulated (detection + controller).
        arrival_ms = (time.time_ns() - tel.header.stamp_ns) * 1e-6
        self.rt.telemetry.submit(log_controller, seq, tel.header.frame_time_s, tel.hd, pairwise, np.asarray(batch.ids),
                                 np.asarray(batch.v), np.asarray(batch.omega), goals, arrival_ms,
                                 tel.header.compute_ns * 1e-6, tel.camera)

    def on_ack(self, ack: CommandAck, _key: str) -> None:
        if self.rt.telemetry.wants(ack.header.seq):
            self.rt.telemetry.submit(log_ack, ack)

    def on_health(self, health: ServiceHealth, _key: str) -> None:
        if service_role(health.service)[0] in CONTROL_SERVICES:  # the others log their own
            self.rt.telemetry.submit(log_health, health)

    def run(self, stop: threading.Event) -> None:
        stop.wait()


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd recorder", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--camera-file", default=None, metavar="CAMERA.yaml",
                        help="the camera's intrinsics, to draw overlays on its frames (default: the scenario's camera)")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    world = World.from_scenario(load(args.scenario))
    camera = None
    if args.camera_file:
        from .vision import CameraFileError, CameraModel

        try:
            camera = CameraModel.load(args.camera_file)
        except CameraFileError as exc:
            print(f"skyherd recorder: {exc}", file=sys.stderr)
            return 2
    if not (args.rerun_connect or args.rerun_save):
        print("skyherd recorder: nothing to record to: give --rerun-connect URL and/or --rerun-save FILE.rrd",
              file=sys.stderr)
        return 2

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args("recorder", args)
        with Runtime("recorder", Keys(args.fleet), zenoh_config(args), telemetry=telemetry) as rt:
            RecorderService(rt, world, camera).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
