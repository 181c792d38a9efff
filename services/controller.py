"""``skyherd controller``: detections + target -> one command batch per frame.

Wraps the pure core (:class:`~skyherd.services.core.formation.FormationController`). Matches
detections to the target by robot id (unknown ids are ignored and counted), drops frames that
arrive out of order, drops detections that disagree with the frame-to-frame image motion
(:mod:`.core.gating`), and publishes the commands, then H^d, the goals and (for small fleets)
the pairwise homographies for telemetry.

With several cameras (a scenario's ``[[cameras]]``) it listens to each camera's own detections
key, gates each camera on its own, and at every frame any camera delivers commands every robot
from all cameras' latest frames, fused into one view (:mod:`.core.multicam`); the batches are
then numbered here, and health names the cameras gone silent.

The target is the scenario's, or a target file (``--target FILE``, made by ``skyherd target``).
The controller serves the target in use on a Zenoh queryable for late joiners, and takes a new
one on ``.../controller/target/set`` (``skyherd target snapshot --apply``).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import numpy as np

from skyherd.protocol.keys import Keys
from skyherd.protocol.messages import (Codec, CommandAck, CommandBatch, ControllerTelemetry, Detections, FrameHeader,
                                       Target)
from skyherd.sim.scenario import World, load

from .core import safety
from .core.formation import FormationController
from .core.multicam import MultiCameraController
from .core.gating import DetectionGate, GateParams
from .core.homography import as_real, pairwise_homographies
from .core.latency import LatencyEstimate
from .telemetry import SERIES_EVERY, Telemetry, log_controller, log_series_names
from .runtime import Runtime, add_common_args, log, serve, setup_logging, write_atomically, zenoh_config
from .simulation import PAIRWISE_RECORD_MAX, controller_params, gate_params
from .target import TargetError, load_target, target_json


SEQ_RESTART_GAP: int = 300  # frames; a larger step back in sequence means the camera restarted
RESYNC_FRAMES: int = 5  # this many frames in order behind the last one: the last one was bogus


class FrameOrder:
    """One camera's frame sequence: late frames are dropped; a camera that restarted, or a
    steady stream from behind one bogus frame numbered ahead, starts the count again."""

    def __init__(self) -> None:
        self.last_seq = -1
        self._behind, self._behind_seq = 0, None  # frames in order behind last_seq, the last of them
        self.restarted = False  # the last admitted frame started the count again

    def admit(self, seq: int, key: str, rt: Runtime) -> bool:
        """Whether frame ``seq`` is to be used (a refusal is counted and logged on ``rt``)."""
        self.restarted = False
        if seq <= self.last_seq:
            # Behind the last frame: late (drop it), unless frame after frame keeps coming
            # in order from behind -- then that is the real stream, and the last frame was a
            # bogus one numbered ahead of it (issue 11 M3: one frame at +299 locked out the
            # next 298 real ones, 10 s without commands). RESYNC_FRAMES of them resynchronise.
            self._behind = self._behind + 1 if self._behind_seq is not None and seq > self._behind_seq else 1
            self._behind_seq = seq
            if self.last_seq - seq <= SEQ_RESTART_GAP and self._behind < RESYNC_FRAMES:
                rt.reject(key, f"frame {seq} arrived after frame {self.last_seq}", "stale")
                return False
            # A big step back is a restarted camera; a steady stream behind, a resync: start
            # counting again from here.
            reason = "seq_restarts" if self.last_seq - seq > SEQ_RESTART_GAP else "seq_resyncs"
            rt.reject(key, f"frame sequence {'restarted' if reason == 'seq_restarts' else 'resynchronised'} "
                           f"at {seq} (was {self.last_seq})", reason)
            self.restarted = True
        self._behind, self._behind_seq = 0, None
        self.last_seq = seq
        return True


# A camera whose last frame is older than this, or than FEED_MAX_PERIODS of its own frame
# interval (a slow camera: pixels on a busy machine), sees nothing: the robots only it saw are held.
FEED_MAX_AGE_S: float = 0.25
FEED_MAX_PERIODS: float = 3.0


class CameraFeed:
    """One of several cameras: its frame order, its own outlier gate, its latest gated frame."""

    def __init__(self, name: str, n: int, gate: GateParams):
        self.name = name
        self.order = FrameOrder()
        self.gate = DetectionGate(n, gate)
        self.last_time: float | None = None  # the camera's frame_time_s of its last frame
        self.arrived: float | None = None  # monotonic arrival of its last frame
        self.points = np.full((n, 2), np.nan)
        self.heading: np.ndarray | None = None
        self.untracked: np.ndarray | None = None  # its gate's sightings of robots with no track...
        self.untracked_ids: np.ndarray | None = None  # ...and whose each is
        self.height_m = 1.0
        self.lost_logged = False
        self.period_s = 0.0  # its frame interval, smoothed
        self.clock = LatencyEstimate()  # its frame clock against the wall (its frames' latency)

    def arrive(self, now: float) -> None:
        if self.arrived is not None:
            gap = min(now - self.arrived, 1.0)  # a long silence is not its frame rate
            self.period_s = gap if self.period_s == 0.0 else 0.9 * self.period_s + 0.1 * gap
        self.arrived = now

    def young(self, now: float, max_age_s: float) -> bool:
        limit = max(max_age_s, FEED_MAX_PERIODS * self.period_s)
        return self.arrived is not None and now - self.arrived <= limit


class ControllerService:
    name = "controller"

    def __init__(self, rt: Runtime, target: Target, params, telemetry_every: int = 1, gate: GateParams | None = None,
                 fleet_ids=None, cameras: list[str] | None = None):
        self.rt = rt
        # Several cameras: each has its own detections key and feed; the views are fused
        # (services/core/multicam.py) at every frame any of them delivers.
        self.cameras = list(cameras) if cameras and len(cameras) > 1 else None
        self.params = params
        self.gate_params = gate or GateParams(v_max=params.gains.v_max)
        self.fleet_ids = None if fleet_ids is None else frozenset(int(i) for i in fleet_ids)
        self.telemetry_every = telemetry_every
        self.keep_target: str | None = None  # where a target set at run time is kept across restarts
        self._batch_seq = 0  # several cameras: batches numbered here, across target changes too
        self._fits_view = True  # last said: the placed target fits the camera's view
        self._lock = threading.Lock()
        self.latency = LatencyEstimate()  # exposure to action, for the safety filter
        self._use(target)
        self._cmd = rt.publisher(rt.keys.commands, CommandBatch)
        self._tel = rt.publisher(rt.keys.controller_telemetry, ControllerTelemetry)
        self._target_codec = Codec(Target)
        if self.cameras is None:
            rt.subscribe(rt.keys.detections, Detections, self.on_detections)
        else:
            for c, name in enumerate(self.cameras):
                rt.subscribe(rt.keys.for_camera(name).detections, Detections,
                             lambda det, key, c=c: self.on_camera_detections(c, det, key))
        rt.subscribe(rt.keys.target_set, Target, self.on_target)
        rt.subscribe(rt.keys.acks, CommandAck, self._on_ack)
        self._queryable = rt.session.declare_queryable(rt.keys.target, self._on_target_query)

    def _use(self, target: Target) -> None:
        """Switch to ``target`` (under the lock or before any frame): fresh controller state."""
        self.target = target
        self.ids = list(target.ids)
        self._ids_array = np.asarray(self.ids)
        order = np.argsort(self.ids)
        self._sorted_ids = np.asarray(self.ids, dtype=np.int64)[order]  # for id -> target index
        self._sorted_order = order
        points = np.column_stack([target.x, target.y])
        self.ctl = FormationController(points, target.height_m, self.params)
        self.feed = CameraFeed("camera", len(self.ids), self.gate_params)  # the one camera (or unused)
        if self.cameras is not None:
            self.multi = MultiCameraController(points, target.height_m, self.params, len(self.cameras))
            self.feeds = [CameraFeed(name, len(self.ids), self.gate_params) for name in self.cameras]
            self._last_tick: float | None = None
        self.rt.telemetry.submit(log_series_names, self.ids)

    def check_target(self, target: Target) -> None:
        """ValueError unless every robot of ``target`` is in the fleet."""
        if self.fleet_ids is not None:
            stray = sorted(set(target.ids) - self.fleet_ids)
            if stray:
                raise ValueError(f"target robot id(s) {stray} are not in the fleet ({len(self.fleet_ids)} robots)")

    def on_target(self, target: Target, key: str) -> None:
        try:
            self.check_target(target)
        except ValueError as exc:
            self.rt.reject(key, f"new target refused: {exc}", "targets_refused")
            return
        with self._lock:
            self._use(target)
            if self.keep_target is not None:
                self._keep(target)
        self.rt.counters["targets_set"] += 1
        log.info("controller: new target from %s: %d robots", target.source or key, len(target.ids))

    def _keep(self, target: Target) -> None:
        """Write the target set at run time where the next controller finds it."""
        write_atomically(self.keep_target, target_json(target))

    def _on_ack(self, ack: CommandAck, _key: str) -> None:
        with self._lock:
            self.latency.acked(ack.header.seq, ack.accepted_ns)

    def _on_target_query(self, query) -> None:
        try:
            query.reply(self.rt.keys.target, self._target_codec.encode(self.target))
        except Exception:
            self.rt.counters["errors"] += 1
            log.exception("controller: could not answer a target query")

    @staticmethod
    def scenario_target(world: World) -> Target:
        return Target(ids=list(range(world.n)), x=world.target_image[:, 0].tolist(),
                      y=world.target_image[:, 1].tolist(), height_m=world.target_height_m,
                      source=f"scenario {world.scenario.name}")

    @classmethod
    def from_world(cls, rt: Runtime, world: World, avoidance: bool | None = None,
                   target: Target | None = None) -> "ControllerService":
        svc = cls(rt, target or cls.scenario_target(world), controller_params(world.scenario, avoidance),
                  gate=gate_params(world.scenario), fleet_ids=range(world.n), cameras=world.camera_names)
        svc.check_target(svc.target)
        return svc

    def on_detections(self, det: Detections, key: str) -> None:
        t0 = self.rt.arrived_ns()
        arrival_wall_ns = time.time_ns() if self.rt.telemetry.enabled else 0  # for inline telemetry only
        with self._lock:  # one frame at a time, in order
            frame = self._admit(self.feed, det, key)
            if frame is None:
                return
            points, heading, dt = frame
            motion = None
            if det.frame_motion is not None:
                a, b, c, d = det.frame_motion
                motion = (complex(a, b), complex(c, d))
            g = self.feed.gate.filter(points, det.height_m, dt, heading)
            if g.rejected.any():
                self.rt.counters["outliers_rejected"] += int(g.rejected.sum())
            if g.coasted.any():
                self.rt.counters["coasted"] += int(g.coasted.sum())
            hdr = det.header
            t_read = time.perf_counter()  # from here to publishing: the compute time the next frames allow for
            latency = self.latency.frame(hdr.stamp_ns, hdr.frame_time_s, time.time_ns())
            res = self.ctl.tick(g.points, det.height_m, g.heading, dt, motion, g.motion, latency_s=latency,
                                view=det.view, untracked=g.untracked)
            if self.ctl.fits_view != self._fits_view:
                self._fits_view = self.ctl.fits_view
                if self._fits_view:
                    log.info("the placed target fits inside the camera's view again")
                else:
                    log.warning("the target formation is larger than the camera's view at %.1f m: its goals "
                                "are centred on the image and the outer ones lie outside it", det.height_m)
            header = FrameHeader(seq=hdr.seq, stamp_ns=hdr.stamp_ns, frame_time_s=hdr.frame_time_s,
                                 compute_ns=hdr.compute_ns)
            batch = CommandBatch(header=header, ids=self.ids, v=res.v.tolist(), omega=res.omega.tolist(),
                                 status=res.status.tolist())
            header.compute_ns += time.perf_counter_ns() - t0
            self._cmd.put(batch)
            self.latency.computed(time.perf_counter() - t_read)
            self.latency.sent(hdr.seq, time.time_ns())
            self.rt.counters["batches"] += 1
            if hdr.seq % self.telemetry_every == 0:
                tel, entries = self._telemetry(header, res, det.height_m, points)
                if self.rt.telemetry.wants(hdr.seq):  # arrays the tick made fresh: safe to hand over
                    self.rt.telemetry.submit(log_controller, hdr.seq, hdr.frame_time_s, tel.hd, entries,
                                             self._ids_array, res.v, res.omega, res.goals,
                                             (arrival_wall_ns - hdr.stamp_ns) * 1e-6,
                                             (header.compute_ns - hdr.compute_ns) * 1e-6)

    def on_camera_detections(self, c: int, det: Detections, key: str) -> None:
        """A frame from camera ``c`` of several: gate it on its own, then command every robot
        from every camera's latest frame (those older than FEED_MAX_AGE_S see nothing: a lost
        drone's robots are held, the others drive on)."""
        t0 = self.rt.arrived_ns()
        with self._lock:
            feed = self.feeds[c]
            frame = self._admit(feed, det, key)
            if frame is None:
                return
            points, heading, dt_c = frame
            hdr = det.header
            g = feed.gate.filter(points, det.height_m, dt_c, heading, view=det.view)
            if g.rejected.any():
                self.rt.counters["outliers_rejected"] += int(g.rejected.sum())
            if g.coasted.any():
                self.rt.counters["coasted"] += int(g.coasted.sum())
            now = time.monotonic()
            feed.points, feed.heading, feed.height_m = g.points, g.heading, det.height_m
            feed.untracked, feed.untracked_ids = g.untracked, g.untracked_ids
            feed.arrive(now)
            young = [f.young(now, FEED_MAX_AGE_S) for f in self.feeds]
            n = len(self.ids)
            pts = [f.points if ok else np.full((n, 2), np.nan) for f, ok in zip(self.feeds, young)]
            heads = [f.heading if ok else None for f, ok in zip(self.feeds, young)]
            motions = [g.motion if k == c else None for k in range(len(self.feeds))]
            dt = 0.0 if self._last_tick is None else now - self._last_tick
            self._last_tick = now
            # Each camera's own clock (frame time vs wall) gives its frames' latency; the transit
            # to the bridge is the batches', one for all. The other cameras' latest frames are
            # older than this one: their robots have moved since. The safety filter allows for
            # that as for latency (every pair's radius grows by what the robots can drive
            # meanwhile): a slow camera costs speed, never a contact.
            clock = feed.clock
            stale_s = max([now - f.arrived for f, ok in zip(self.feeds, young) if ok] or [0.0])
            t_read = time.perf_counter()
            latency = (clock.frame(hdr.stamp_ns, hdr.frame_time_s, time.time_ns())
                       + clock.rate * min(self.latency.compute_s + self.latency.transit_s + stale_s, clock.max_wall_s))
            res = self.multi.tick(pts, [f.height_m for f in self.feeds], heads, dt, motions, latency_s=latency,
                                  fresh=[k == c for k in range(len(self.feeds))],
                                  untracked=[f.untracked if ok else None for f, ok in zip(self.feeds, young)],
                                  untracked_ids=[f.untracked_ids if ok else None for f, ok in zip(self.feeds, young)])
            self._feed_health(young, res)
            # Batches are numbered here: the cameras' frame numbers are theirs and overlap.
            self._batch_seq += 1
            seq = self._batch_seq
            header = FrameHeader(seq=seq, stamp_ns=hdr.stamp_ns, frame_time_s=hdr.frame_time_s,
                                 compute_ns=hdr.compute_ns)
            batch = CommandBatch(header=header, ids=self.ids, v=res.v.tolist(), omega=res.omega.tolist(),
                                 status=res.status.tolist())
            header.compute_ns += time.perf_counter_ns() - t0
            self._cmd.put(batch)
            self.latency.computed(time.perf_counter() - t_read)
            self.latency.sent(seq, time.time_ns())
            self.rt.counters["batches"] += 1
            main = res.results.get(self.multi.main) if self.multi.main is not None else None
            if main is not None and seq % self.telemetry_every == 0:
                Ad, td = main.desired
                # The goals of one camera per batch, in turn (telemetry samples every
                # SERIES_EVERY-th batch: taking the camera that just delivered would always show
                # the same one).
                c = (seq // SERIES_EVERY) % len(self.cameras)
                goals = as_real(res.goals[c])
                tel = ControllerTelemetry(header=header, hd=(float(Ad.real), float(-Ad.imag), float(td.real),
                                                             float(td.imag)), scale=float(main.scale),
                                          goals_x=goals[:, 0].tolist(), goals_y=goals[:, 1].tolist(),
                                          camera=self.cameras[c])
                self._tel.put(tel)

    def _admit(self, feed: CameraFeed, det: Detections, key: str):
        """``(points, heading, dt)`` of a frame in order (a restarted stream resets the feed's
        gate and clock), None for one to drop."""
        if not feed.order.admit(det.header.seq, key, self.rt):
            return None
        if feed.order.restarted:
            feed.last_time = None
            feed.gate.reset()
        points, heading = self._by_target_index(det, key)
        t = det.header.frame_time_s
        dt = 0.0 if feed.last_time is None else max(t - feed.last_time, 0.0)
        feed.last_time = t
        return points, heading, dt

    def _feed_health(self, young: list[bool], res) -> None:
        """Health says which cameras deliver and how many robots none sees; a camera going
        silent or coming back is logged once."""
        for f, ok in zip(self.feeds, young):
            if not ok and f.arrived is not None and not f.lost_logged:
                log.warning("controller: camera %s has sent no frame for %.0f ms: the robots only it saw are held",
                            f.name, 1e3 * max(FEED_MAX_AGE_S, FEED_MAX_PERIODS * f.period_s))
                f.lost_logged = True
            elif ok and f.lost_logged:
                log.info("controller: camera %s delivers again", f.name)
                f.lost_logged = False
        unseen = int(np.count_nonzero(res.unseen))
        parts = len([r for r in res.results])
        self.rt.counters["robots_unseen"] = unseen
        silent = [f.name for f, ok in zip(self.feeds, young) if not ok]
        self.rt.detail = (f"cameras {', '.join(self.cameras)}: " + (f"silent {', '.join(silent)}; " if silent else "")
                          + f"{unseen} robots seen by none, views in {parts} part(s)")
        self.rt.degraded = bool(silent)

    def _by_target_index(self, det: Detections, key: str) -> tuple[np.ndarray, np.ndarray]:
        """Detections scattered into target order (NaN rows for robots not seen); ids that are not
        in the target are ignored and counted."""
        n = len(self.ids)
        points = np.full((n, 2), np.nan)
        heading = np.full(n, np.nan)
        ids = np.asarray(det.ids, dtype=np.int64)
        pos = np.searchsorted(self._sorted_ids, ids)
        pos = np.minimum(pos, n - 1)
        known = self._sorted_ids[pos] == ids
        if not known.all():
            unknown = ids[~known].tolist()
            self.rt.reject(key, f"unknown robot id(s) {unknown}: not in the target", "unknown_id")
            self.rt.counters["unknown_id"] += len(unknown) - 1  # one count per id
        k = self._sorted_order[pos[known]]
        points[k, 0] = np.asarray(det.x)[known]
        points[k, 1] = np.asarray(det.y)[known]
        heading[k] = np.asarray(det.heading)[known]
        return points, heading

    def _telemetry(self, header: FrameHeader, res, height_m: float,
                   points: np.ndarray) -> tuple[ControllerTelemetry, np.ndarray | None]:
        """Off the command path: published after the batch. Also returns the pairwise entries
        (M, 4) as an array, for Rerun."""
        Ad, td = res.desired
        goals = res.goals
        pairwise = []
        entries = None
        if len(self.ids) <= PAIRWISE_RECORD_MAX:
            entries, _ = pairwise_homographies(points, as_real(self.ctl.target_at(height_m)))
            pairwise = [tuple(map(float, e)) for e in entries]
        tel = ControllerTelemetry(header=header, hd=(float(Ad.real), float(-Ad.imag), float(td.real), float(td.imag)),
                                  scale=float(res.scale),
                                  goals_x=goals[:, 0].tolist(), goals_y=goals[:, 1].tolist(), pairwise=pairwise)
        self._tel.put(tel)
        return tel, entries

    def run(self, stop: threading.Event) -> None:
        try:
            stop.wait()  # all work happens in the subscriber callback, as frames arrive
        finally:
            self._queryable.undeclare()


def kept_target(path: str, n: int) -> Target | None:
    """The target set at run time before a restart, if ``path`` holds a usable one: a restart must
    not silently go back to the start-up target."""
    if not os.path.exists(path):
        return None
    try:
        kept = load_target(path)
        stray = sorted(set(kept.ids) - set(range(n)))
        if stray:
            raise TargetError(f"robot id(s) {stray} are not in the fleet of {n}")
    except TargetError as exc:
        log.error("controller: kept target %s unusable (%s): using the start-up target", path, exc)
        return None
    log.warning("controller: driving to the target set at run time, kept in %s (%s)", path, kept.source or "no source")
    return kept


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd controller", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--no-avoidance", action="store_true", help="switch the collision-avoidance term off")
    parser.add_argument("--target", default=None, metavar="FILE.json",
                        help="drive to this target file (from `skyherd target ...`) instead of the scenario's target")
    parser.add_argument("--keep-target", default=None, metavar="FILE.json",
                        help="keep a target set at run time (target/set) here, and drive to it after a restart "
                             "instead of --target or the scenario's")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    world = World.from_scenario(load(args.scenario))
    target = None
    if args.target:
        try:
            target = load_target(args.target)
            stray = sorted(set(target.ids) - set(range(world.n)))
            if stray:
                raise TargetError(f"{args.target}: robot id(s) {stray} are not in the fleet of {world.n}")
        except TargetError as exc:
            print(f"skyherd controller: {exc}", file=sys.stderr)
            return 2
    if args.keep_target:
        target = kept_target(args.keep_target, world.n) or target
    if world.n >= safety.KERNEL_MIN_ROBOTS and (kernel := safety.compiled_kernel()) is not None:
        # Compiled before the first frame (from the disk cache, or once per machine: 10-20 s).
        started = time.monotonic()
        kernel.warm()
        log.info("controller: barrier filter for %d robots ready in %.1f s (compiled once per machine, then cached)",
                 world.n, time.monotonic() - started)

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args("controller", args)
        with Runtime("controller", Keys(args.fleet), zenoh_config(args), telemetry=telemetry) as rt:
            svc = ControllerService.from_world(rt, world, False if args.no_avoidance else None, target)
            svc.keep_target = args.keep_target
            svc.run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
