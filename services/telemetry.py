"""Rerun telemetry: every service logs its stage into one recording, never on the control path.

All services share the application id ``skyherd`` and one recording id (the supervisor hands
it out, ``--recording-id`` / ``$SKYHERD_RECORDING_ID``), so their streams merge into a single
recording in a viewer or in one ``.rrd``. Each service owns a :class:`Telemetry`: a
``rerun.RecordingStream`` whose sinks come from ``--rerun-connect URL`` (a live viewer's gRPC
proxy) and ``--rerun-save FILE.rrd``, fed through a bounded queue by a worker thread. A service
only ever enqueues (non-blocking: when the queue is full the item is dropped and counted), so a
slow, missing or vanished viewer costs the control loop nothing but a ``put_nowait``.

Entity paths (the default blueprint, :func:`default_blueprint`, lays them out like the paper's
Figs. 5-6):

* ``camera/image`` (JPEG) and, in calibrated coordinates under ``camera/calibrated`` (a static
  transform to pixels), ``detections`` (ids as labels) and ``goals`` (p^d);
* ``world/ground/{robots,target,paths,drone,drone/path,drone/fov,drone/setpoint}``: the top
  view, north up. Every entity shows its latest value; the history is in the paths (each
  robot's and the drone's last ``TRAIL_S`` seconds, a point every ``TRAIL_EVERY_S``), so the
  camera's footprint is the current one, not a nest of every footprint so far;
* ``homography/hd`` (h11 h12 h13 h23 of H^d) and ``homography/pairwise`` (every pair's four
  entries, all h11 first, in the paler colour of the H^d entry they converge to);
* ``control/v``, ``control/omega`` (one series per robot), ``metrics/min_distance_m``,
  ``metrics/formation_error_m``, ``latency/{camera_detect_ms,controller,capture_to_bridge_ms}``
  (ms: each hop), ``health/<service>``.

Timelines: Rerun's ``log_time`` (the wall clock: the one every service shares, the default),
``frame`` (camera sequence number) and ``sim_time`` (the camera's / simulator's own clock) on
everything derived from a frame or the simulator, ``mission_time`` on the drone.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import threading
import time
import uuid
from collections import Counter, deque
from typing import Any, Callable, Final

import numpy as np

log = logging.getLogger("skyherd.telemetry")

APP_ID: Final = "skyherd"
RECORDING_ENV: Final = "SKYHERD_RECORDING_ID"
GRPC_PORT: Final = 9876  # Rerun's default gRPC proxy port
# In a stack these do not log themselves: the recorder logs what they publish (services/recorder.py).
CONTROL_SERVICES: Final = ("camera", "controller", "bridge")
WEB_PORT: Final = 9090  # Rerun's default web viewer port
QUEUE_SIZE: Final = 1024
FLUSH_S: Final = 2.0  # rows go out in columns this often: what a live viewer lags by
# Frames telemetry records: every 6th, 5 Hz of a 30 Hz camera -- the JPEG rate, so overlays sit
# on their own frame -- and plenty for curves that settle over tens of seconds.
SERIES_EVERY: Final = 6
OVERLAY_EVERY: Final = 6
# The world top view shows where everything has been: robot and drone paths (each entity latest-at).
TRAIL_S: Final = 120.0  # the world view's paths: this much history...
TRAIL_EVERY_S: Final = 0.5  # ...a point this often (and the paths re-logged as often)
TRAIL_MAX: Final = 300  # robots with a path drawn: beyond, the paths would outweigh the rest
ROBOT_COLOURS: Final = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                                 [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]],
                                dtype=np.uint8)


def proxy_url(port: int = GRPC_PORT, host: str = "127.0.0.1") -> str:
    """The gRPC address a Rerun viewer (or ``rerun --serve-web``) takes logs on."""
    return f"rerun+http://{host}:{port}/proxy"


def new_recording_id() -> str:
    return f"skyherd-{uuid.uuid4().hex[:12]}"


def add_telemetry_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("telemetry (Rerun)")
    g.add_argument("--rerun-connect", default=None, metavar="URL",
                   help=f"stream to a Rerun viewer's gRPC proxy, e.g. {proxy_url()}")
    g.add_argument("--rerun-save", default=None, metavar="FILE.rrd", help="record to this .rrd file")
    g.add_argument("--recording-id", default=None, metavar="ID",
                   help=f"join this recording (default ${RECORDING_ENV}, else a new one)")


class Rows:
    """Rows for the recording, gathered on the telemetry thread and sent as columns.

    ``rr.log`` costs tens of microseconds a call; a service logging ten entities thirty times a
    second would spend more on telemetry than on control. So rows of the same entity are
    buffered and go out together with ``send_columns`` every ``flush_s``: one call per entity
    per flush. Each row carries its own times (``frame``, ``sim_time``, ``log_time``), so the
    recording is the same as if every row had been logged when it happened."""

    def __init__(self, rec, flush_s: float):
        self.rec = rec
        self.flush_s = flush_s
        self._buf: dict[str, dict] = {}
        self._last_flush = time.monotonic()
        self._trails: dict[str, dict] = {}

    def _row(self, path: str, kind: str, seq: int | None, t: float | None, n: int, **fields) -> None:
        b = self._buf.get(path)
        if b is None:
            b = self._buf[path] = {"kind": kind, "frame": [], "sim_time": [], "log_time": [], "lengths": [],
                                   "fields": {k: [] for k in fields}}
        b["frame"].append(-1 if seq is None else int(seq))
        b["sim_time"].append(np.nan if t is None else float(t))
        b["log_time"].append(time.time())
        b["lengths"].append(n)
        for k, v in fields.items():
            b["fields"][k].append(v)

    def scalars(self, path: str, values, seq: int | None = None, t: float | None = None) -> None:
        v = np.atleast_1d(np.asarray(values, dtype=np.float64))
        self._row(path, "scalars", seq, t, v.size, scalars=v)

    def points(self, path: str, positions, seq: int | None = None, t: float | None = None, labels=None, colors=None,
               radii=None) -> None:
        pos = np.asarray(positions, dtype=np.float32).reshape(-1, 2)
        n = pos.shape[0]
        self._row(path, "points", seq, t, n, positions=pos, labels=list(labels) if labels is not None else [""] * n,
                  colors=np.broadcast_to(np.asarray(colors if colors is not None else [200, 200, 200], np.uint8),
                                         (n, 3)),
                  radii=np.broadcast_to(np.asarray(radii if radii is not None else 0.1, np.float32), (n,)))

    def strip(self, path: str, points, seq: int | None = None, t: float | None = None) -> None:
        self._row(path, "strip", seq, t, 1, strips=np.asarray(points, dtype=np.float32))

    def trail(self, path: str, ids, xy, colors, t: float | None = None) -> None:
        """Paths as history drawn latest-at: one strip per id through its positions of the last
        ``TRAIL_S`` (a point kept every ``TRAIL_EVERY_S``) ending where it is now, logged every
        ``TRAIL_EVERY_S``. (A view time range would show history too, but for every entity in
        the view: footprints and targets piled up with the paths.)"""
        now = time.time()
        state = self._trails.setdefault(path, {"kept_at": -np.inf, "points": {}})
        if now - state["kept_at"] < TRAIL_EVERY_S:
            return
        state["kept_at"] = now
        xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
        points = state["points"]
        strips = []
        for i, p in zip(ids, xy):
            q = points.get(i)
            if q is None:
                q = points[i] = deque(maxlen=int(TRAIL_S / TRAIL_EVERY_S))
            q.append(p)
            strips.append(np.array(q))
        self._row(path, "strips", None, t, len(strips), strips=strips,
                  colors=np.broadcast_to(np.asarray(colors, np.uint8), (len(strips), 3)))

    def due(self) -> bool:
        return time.monotonic() - self._last_flush >= self.flush_s

    def flush(self) -> None:
        import rerun as rr

        self._last_flush = time.monotonic()
        buf, self._buf = self._buf, {}
        for path, b in buf.items():
            idx = [rr.TimeColumn("log_time", timestamp=np.asarray(b["log_time"]))]
            frames = np.asarray(b["frame"])
            if (frames >= 0).all():
                idx.append(rr.TimeColumn("frame", sequence=frames))
            sim = np.asarray(b["sim_time"])
            if np.isfinite(sim).all():
                idx.append(rr.TimeColumn("sim_time", duration=sim))
            f, lengths = b["fields"], b["lengths"]
            if b["kind"] == "scalars":
                cols = rr.Scalars.columns(scalars=np.concatenate(f["scalars"])).partition(lengths)
            elif b["kind"] == "points":
                cols = rr.Points2D.columns(positions=np.concatenate(f["positions"]),
                                           labels=[x for row in f["labels"] for x in row],
                                           colors=np.concatenate(f["colors"]),
                                           radii=np.concatenate(f["radii"])).partition(lengths)
            elif b["kind"] == "strips":
                cols = rr.LineStrips2D.columns(strips=[x for row in f["strips"] for x in row],
                                               colors=np.concatenate(f["colors"])).partition(lengths)
            else:
                cols = rr.LineStrips2D.columns(strips=f["strips"])
            self.rec.send_columns(path, indexes=idx, columns=cols)


class Telemetry:
    """One service's Rerun stream; disabled (and free) without a sink."""

    def __init__(self, service: str, connect: str | None = None, save: str | None = None,
                 recording_id: str | None = None, queue_size: int = QUEUE_SIZE, flush_s: float = FLUSH_S,
                 cameras: list[str] | None = None):
        self.service = service
        self.enabled = bool(connect or save)
        self.counters: Counter = Counter()
        self.rec = None
        if not self.enabled:
            return
        import rerun as rr

        os.environ.setdefault("RERUN_ANALYTICS", "0")  # no phoning home from robots
        self.recording_id = recording_id or os.environ.get(RECORDING_ENV) or new_recording_id()
        # Rows already arrive in columns once per flush_s: the SDK need not wake more often.
        self.rec = rr.RecordingStream(APP_ID, recording_id=self.recording_id,
                                      batcher_config=rr.ChunkBatcherConfig(flush_tick=flush_s))
        sinks = []
        if connect:
            sinks.append(rr.GrpcSink(connect))
        if save:
            os.makedirs(os.path.dirname(os.path.abspath(save)), exist_ok=True)
            sinks.append(rr.FileSink(save))
        self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(default_blueprint(cameras), make_active=True, make_default=True)
        self.rows = Rows(self.rec, flush_s)
        log_ground_static(self.rows)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._thread = threading.Thread(target=self._worker, name=f"{service}-telemetry", daemon=True)
        self._thread.start()

    @classmethod
    def from_args(cls, service: str, args: argparse.Namespace) -> "Telemetry":
        connect, save = getattr(args, "rerun_connect", None), getattr(args, "rerun_save", None)
        cameras = None
        if (connect or save) and getattr(args, "scenario", None):
            cameras = scenario_cameras(args.scenario)
        return cls(service, connect, save, getattr(args, "recording_id", None), cameras=cameras)

    def wants(self, seq: int) -> bool:
        """Whether frame ``seq`` is one telemetry records (every SERIES_EVERY-th): checking
        before building anything keeps the other frames free, not even a thread wake-up."""
        return self.enabled and seq % SERIES_EVERY == 0

    def submit(self, fn: Callable[..., None], *args: Any) -> None:
        """Have ``fn(rows, *args)`` run on the telemetry thread; never blocks."""
        if not self.enabled:
            return
        try:
            self._queue.put_nowait((fn, args))
        except queue.Full:
            self.counters["telemetry_dropped"] += 1

    def _worker(self) -> None:
        rows = self.rows
        while True:
            try:
                item = self._queue.get(timeout=rows.flush_s)
            except queue.Empty:
                item = ()
            t0 = time.thread_time_ns()
            self._work(rows, item)
            self.counters["telemetry_cpu_us"] += (time.thread_time_ns() - t0) // 1000
            if item is None:
                return

    def _work(self, rows: "Rows", item) -> None:
        if item is None:
            self._flush()
            return
        if item:
            fn, args = item
            try:
                fn(rows, *args)
                self.counters["telemetry_logged"] += 1
            except Exception:  # a logging bug must not take the service with it
                self.counters["telemetry_errors"] += 1
                if self.counters["telemetry_errors"] == 1:
                    log.exception("%s: telemetry: could not log", self.service)
        if rows.due():
            self._flush()

    def _flush(self) -> None:
        try:
            self.rows.flush()
        except Exception:
            self.counters["telemetry_errors"] += 1
            log.exception("%s: telemetry: could not send", self.service)

    def close(self, timeout_s: float = 3.0) -> None:
        """Log what is queued, flush the sinks (the .rrd keeps everything), stop the thread."""
        if not self.enabled:
            return
        self.enabled = False
        self._queue.put(None)
        self._thread.join(timeout_s)
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception:
            log.warning("%s: telemetry: flush failed", self.service)


# -- the layout ---------------------------------------------------------------------------------
def scenario_cameras(scenario: str) -> list[str] | None:
    """The camera names of a scenario with several (None with one, or when it does not load)."""
    try:
        from skyherd.sim.scenario import camera_specs, load

        names = [c.name for c in camera_specs(load(scenario))]
    except Exception:  # telemetry never stops a service: the plain layout will do
        return None
    return names if len(names) > 1 else None


def camera_root(camera: str | None) -> str:
    """Where a camera's image, detections and goals live: ``camera``, or ``camera/<name>`` for one of several."""
    return "camera" if camera is None else f"camera/{camera}"


def default_blueprint(cameras: list[str] | None = None):
    """Camera view(s) and world top view on the left; the homography entries, v and omega in the
    middle (Figs. 5-6: H^d thick against the pairwise homographies); distance, latency, health.
    ``cameras``: several cameras, one image view each, side by side; the world view shows every
    drone and its footprint."""
    import rerun.blueprint as rrb

    if cameras:
        views = rrb.Horizontal(*(rrb.Spatial2DView(name=f"{c}: detections and goals p^d", origin=camera_root(c))
                                 for c in cameras))
        world_name = "world: paths, the drones and their views, target"
    else:
        views = rrb.Spatial2DView(name="camera: detections and goals p^d", origin="camera")
        world_name = "world: paths, drone and its view, target"
    # Every view of space shows the latest of each entity: the paths carry the history.
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                views,
                rrb.Spatial2DView(name=world_name, origin="world"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="H^d: h11 h12 h13 h23", origin="homography/hd"),
                rrb.TimeSeriesView(name="pairwise homographies", origin="homography/pairwise"),
                rrb.TimeSeriesView(name="v (m/s)", origin="control/v"),
                rrb.TimeSeriesView(name="omega (rad/s)", origin="control/omega"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="minimum distance, formation error (m)", origin="metrics"),
                rrb.TimeSeriesView(name="latency per hop (ms)", origin="latency"),
                rrb.TextLogView(name="service health", origin="health"),
            ),
            column_shares=[2, 2, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="log_time", state="collapsed"),
    )


# -- what each stage logs: (rows, message...) -> None, run on the telemetry thread -------------
def _colours(ids) -> np.ndarray:
    return ROBOT_COLOURS[np.asarray(ids, dtype=int) % len(ROBOT_COLOURS)]


def log_ground_static(out: Rows) -> None:
    """Static: the world top view with north up (Rerun's 2D y axis points down)."""
    import rerun as rr

    out.rec.log("world/ground", rr.Transform3D(mat3x3=np.diag([1.0, -1.0, 1.0])), static=True)


def log_camera_model(out: Rows, K: np.ndarray, width: int, height: int, camera: str | None = None) -> None:
    """Static: calibrated coordinates -> pixels, so overlays sit on the image (lens distortion is
    not drawn: overlays drift by it towards the corners)."""
    import rerun as rr

    root = camera_root(camera)
    out.rec.log(f"{root}/calibrated", rr.Transform3D(translation=[K[0, 2], K[1, 2], 0.0],
                                                     mat3x3=np.diag([K[0, 0], K[1, 1], 1.0])), static=True)
    out.rec.log(f"{root}/frame", rr.LineStrips2D([[[0, 0], [width, 0], [width, height], [0, height], [0, 0]]],
                                                colors=[[90, 90, 90]]), static=True)


def log_detections(out: Rows, det, camera: str | None = None) -> None:
    """Every SERIES_EVERY-th frame: the detector's time; every OVERLAY_EVERY-th: what it found."""
    seq, t = det.header.seq, det.header.frame_time_s
    if seq % SERIES_EVERY == 0:
        out.scalars("latency/camera_detect_ms" if camera is None else f"latency/camera_detect_ms/{camera}",
                    det.header.compute_ns * 1e-6, seq, t)
    if seq % OVERLAY_EVERY == 0:
        pts = np.column_stack([det.x, det.y]) if det.ids else np.zeros((0, 2))
        out.points(f"{camera_root(camera)}/calibrated/detections", pts, seq, t, labels=[str(i) for i in det.ids],
                   colors=_colours(det.ids), radii=0.006)


def log_image(out: Rows, img, camera: str | None = None) -> None:
    import rerun as rr

    out.rec.reset_time()
    out.rec.set_time("frame", sequence=int(img.header.seq))
    out.rec.set_time("sim_time", duration=float(img.header.frame_time_s))
    out.rec.log(f"{camera_root(camera)}/image", rr.EncodedImage(contents=img.data, media_type=f"image/{img.encoding}",
                                                draw_order=-10.0))


def log_controller(out: Rows, seq: int, t: float, hd, pairwise: np.ndarray | None, ids: np.ndarray, v: np.ndarray,
                   omega: np.ndarray, goals: np.ndarray, arrival_ms: float, compute_ms: float,
                   camera: str | None = None) -> None:
    """H^d, the pairwise homographies (M, 4), v and omega per robot, the goals p^d (N, 2)
    (calibrated image points), the controller's two latencies."""
    if seq % SERIES_EVERY == 0:
        out.scalars("homography/hd", hd, seq, t)
        if pairwise is not None and len(pairwise):
            # One series per pair and entry, entry-major: all the h11s, then the h12s, ...
            out.scalars("homography/pairwise", pairwise.T.ravel(), seq, t)
        out.scalars("control/v", v, seq, t)
        out.scalars("control/omega", omega, seq, t)
        out.scalars("latency/controller", (arrival_ms, compute_ms), seq, t)
    if seq % OVERLAY_EVERY == 0:
        ok = np.isfinite(goals).all(axis=1)
        out.points(f"{camera_root(camera)}/calibrated/goals", goals[ok], seq, t, labels=[f"p^d {i}" for i in ids[ok]],
                   colors=_colours(ids[ok]), radii=0.004)


def log_series_names(out: Rows, ids: list[int],
                     latency_names: tuple[str, str] = ("capture -> controller", "controller compute")) -> None:
    """Static: one named series per robot, and the four H^d entries named."""
    import rerun as rr

    names = [f"robot {i}" for i in ids]
    colours = _colours(ids)
    for path in ("control/v", "control/omega"):
        out.rec.log(path, rr.SeriesLines(names=names, colors=colours), static=True)
    out.rec.log("homography/hd", rr.SeriesLines(names=["h11", "h12", "h13", "h23"], widths=[3.0] * 4,
                                                colors=[[230, 25, 75], [60, 180, 75], [0, 130, 200],
                                                        [245, 130, 48]]), static=True)
    pairs = len(ids) * (len(ids) - 1) // 2
    entry_colours = np.repeat(np.array([[230, 25, 75], [60, 180, 75], [0, 130, 200], [245, 130, 48]], np.uint8) // 2 + 64,
                              pairs, axis=0)
    out.rec.log("homography/pairwise", rr.SeriesLines(widths=[0.5] * (4 * pairs), colors=entry_colours,
                                                      names=[f"{e} pair {k}" for e in ("h11", "h12", "h13", "h23")
                                                             for k in range(pairs)]), static=True)
    out.rec.log("latency/controller", rr.SeriesLines(names=list(latency_names)), static=True)


def log_ack(out: Rows, ack) -> None:
    if ack.header.seq % SERIES_EVERY == 0:
        out.scalars("latency/capture_to_bridge_ms", (ack.accepted_ns - ack.header.stamp_ns) * 1e-6, ack.header.seq,
                    ack.header.frame_time_s)


def log_truth(out: Rows, states, target_shape_m: np.ndarray, radius_m: float) -> None:
    """Ground truth (simulation only): robots, the target placed where it best fits them, the
    minimum inter-robot distance and the formation error. Computed here, off the fleet's loop."""
    from skyherd.sim.kinematics import pairwise_min_distance

    from .core.homography import rigid_alignment_rms, rigid_placement

    t = states.sim_time_s
    xy = np.column_stack([states.x, states.y])
    out.points("world/ground/robots", xy, t=t, labels=[str(i) for i in states.ids], colors=_colours(states.ids),
               radii=radius_m)
    if len(states.ids) <= TRAIL_MAX:
        out.trail("world/ground/paths", states.ids, xy, _colours(states.ids), t=t)
    finite = np.isfinite(target_shape_m).all(axis=1)
    if finite.sum() >= 2:
        placed = rigid_placement(xy[finite], target_shape_m[finite])
        out.points("world/ground/target", placed, t=t, labels=[f"target {i}" for i in np.asarray(states.ids)[finite]],
                   colors=[255, 255, 255], radii=0.12)
        out.scalars("metrics/formation_error_m", rigid_alignment_rms(xy[finite], target_shape_m[finite]), t=t)
    if len(states.ids) >= 2:
        out.scalars("metrics/min_distance_m", pairwise_min_distance(xy), t=t)


def log_drone(out: Rows, pose, intr, camera: str | None = None) -> None:
    """The camera drone: where it is, its setpoint, and the ground its camera sees. Its mission
    clock is its own, so it is on log_time only. ``camera``: one of several drones (``world/ground/drone-<name>``)."""
    from skyherd.sim.camera import CameraPose, footprint_in_view

    root = "world/ground/drone" if camera is None else f"world/ground/drone-{camera}"
    label = "drone" if camera is None else f"drone {camera}"
    out.points(root, [[pose.x, pose.y]], labels=[f"{label} ({pose.phase}, {pose.height_m:.1f} m)"],
               colors=[255, 255, 255], radii=0.3)
    out.trail(f"{root}/path", [0], [[pose.x, pose.y]], [255, 255, 255])
    if intr is not None and pose.height_m > 0:
        fov = footprint_in_view(intr, CameraPose(pose.x, pose.y, pose.yaw, pose.height_m))
        out.strip(f"{root}/fov", np.vstack([fov, fov[:1]]))
    if pose.setpoint is not None:
        out.points(f"{root}/setpoint", [pose.setpoint[:2]], colors=[255, 165, 0], radii=0.15)


def log_health(out: Rows, health) -> None:
    import rerun as rr

    out.rec.reset_time()  # wall clock only
    level = rr.TextLogLevel.INFO if health.state == "ok" else rr.TextLogLevel.WARN
    counters = ", ".join(f"{k}={v}" for k, v in sorted(health.counters.items()) if v)
    text = f"{health.service}: {health.state}" + (f" ({health.detail})" if health.detail else "") + f"; {counters}"
    out.rec.log(f"health/{health.service}", rr.TextLog(text, level=level))


# -- a stack's telemetry: one recording id, one sink plan, handed to every service ---------------
class TelemetryError(RuntimeError):
    """Telemetry set-up the user must act on (no display for a native viewer, nothing recorded)."""


class TelemetryPlan:
    """Where a whole stack's telemetry goes, decided once by ``skyherd up`` / ``run``.

    ``connect``: a viewer's gRPC proxy every service streams to; ``save_dir``: each service
    records ``<service>.rrd`` there (merged into ``save_to`` when the stack stops: one file per
    process means a crashed process still leaves everything it logged)."""

    def __init__(self, recording_id: str | None = None, connect: str | None = None, save_to: str | None = None,
                 save_dir: str | None = None, inline: bool = False):
        self.recording_id = recording_id or new_recording_id()
        self.connect = connect
        self.save_to = save_to
        self.save_dir = save_dir
        self.inline = inline  # the control processes log themselves instead of the recorder
        self.cameras: list[str] | None = None  # several cameras: one image view each (threads; processes read the scenario)

    @property
    def recorder(self) -> bool:
        """Whether the stack runs the recorder for the control processes."""
        return self.enabled and not self.inline

    def logs_itself(self, service: str) -> bool:
        from skyherd.protocol.keys import service_role

        return self.enabled and (self.inline or service_role(service)[0] not in CONTROL_SERVICES)

    @property
    def enabled(self) -> bool:
        return bool(self.connect or self.save_dir)

    def service_flags(self, service: str) -> list[str]:
        if not self.logs_itself(service):
            return []
        flags = ["--recording-id", self.recording_id]
        if self.connect:
            flags += ["--rerun-connect", self.connect]
        if self.save_dir:
            flags += ["--rerun-save", os.path.join(self.save_dir, f"{service}.rrd")]
        return flags

    def telemetry(self, service: str) -> Telemetry:
        """The same, for a service running as a thread of this process."""
        if not self.logs_itself(service):
            return Telemetry(service)  # disabled
        save = os.path.join(self.save_dir, f"{service}.rrd") if self.save_dir else None
        return Telemetry(service, self.connect, save, self.recording_id, cameras=self.cameras)

    def to_dict(self) -> dict:
        return {"recording_id": self.recording_id, "connect": self.connect, "save_to": self.save_to,
                "save_dir": self.save_dir, "inline": self.inline}

    @classmethod
    def from_dict(cls, d: dict | None) -> "TelemetryPlan":
        return cls(**d) if d else cls()

    def finish(self) -> str | None:
        """Merge the services' files into ``save_to``; returns its path (None: nothing to save)."""
        if not (self.save_dir and self.save_to):
            return None
        import glob

        return merge_recordings(sorted(glob.glob(os.path.join(self.save_dir, "*.rrd"))), self.save_to)


def rerun_command(*args: str) -> list[str]:
    """The Rerun CLI of this environment (rerun-sdk ships it)."""
    import sys

    return [sys.executable, "-m", "rerun", *args]


def viewer_command(kind: str, grpc_port: int = GRPC_PORT, web_port: int = WEB_PORT) -> list[str]:
    """``web``: the web viewer on localhost plus the gRPC proxy, its page served offline;
    ``native``: the desktop viewer, which hosts the proxy itself."""
    if kind == "web":
        # Rerun's own page server behind skyherd's, which keeps the page off the internet
        # (services/viewer_page.py).
        import sys

        return [sys.executable, "-m", "skyherd.services.viewer_page", "--port", str(web_port),
                "--grpc-port", str(grpc_port)]
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise TelemetryError("no display for the native viewer here (DISPLAY is not set): use --web and open the "
                             "page it prints, or run `rerun` on a machine with a screen and pass --rerun-connect")
    return rerun_command("--port", str(grpc_port))


def web_viewer_url(grpc_port: int = GRPC_PORT, web_port: int = WEB_PORT) -> str:
    from urllib.parse import quote

    return f"http://127.0.0.1:{web_port}/?url={quote(proxy_url(grpc_port), safe='')}"


def merge_recordings(parts: list[str], out: str) -> str:
    """One .rrd from the services' files (``rerun rrd merge``); TelemetryError if none has data."""
    import subprocess

    parts = [p for p in parts if os.path.getsize(p) > 0]
    if not parts:
        raise TelemetryError("nothing was recorded: no service wrote telemetry")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.run(rerun_command("rrd", "merge", "--continue-on-error", *parts, "-o", out),
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0 or not os.path.isfile(out):
        raise TelemetryError(f"`rerun rrd merge` failed: {proc.stderr.strip().splitlines()[-1:] or proc.returncode}")
    return out
