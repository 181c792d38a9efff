"""The ``skyherd`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time


def process_age_s() -> float:
    """Seconds since this process started (Linux: from /proc, to 10 ms), 0 where unknown: the
    interpreter's start and the imports before any timer of ours could run."""
    import os

    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime: after "(comm)"
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def _number(convert, ok, expected: str):
    """An argparse type: ``convert(text)`` that ``ok`` accepts, else "expected EXPECTED" (an
    infinite duration crashed a run, a NaN one slipped by, a seed of -1 was a numpy traceback)."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value
    return parse


_seconds = _number(float, lambda x: 0 < x < float("inf"), "a finite number of seconds > 0")
_positive = _number(float, lambda x: 0 < x < float("inf"), "a finite number > 0")


def _count(least: int):
    return _number(int, lambda n: n >= least, f"an integer >= {least}")


def _cmd_simulate(args: argparse.Namespace) -> int:
    # wall_s and speedup count the whole command, from the process's start (as `time` would)
    started = time.perf_counter() - process_age_s()
    import msgspec

    from skyherd.sim.scenario import load

    from .simulation import simulate

    sc = with_faults(load(args.scenario), args)
    if args.duration is not None:
        if not args.duration > 0:
            raise SystemExit(f"skyherd simulate: --duration must be > 0, got {args.duration}")
        sc = msgspec.structs.replace(sc, duration_s=args.duration)
    frame_at = _frame_spec(args.frame, sc) if args.frame else None  # before a run that may be long
    avoidance = False if args.no_avoidance else None
    progress = not args.json and sys.stderr.isatty()
    result = simulate(sc, avoidance=avoidance, seed=args.seed, progress=progress, started=started,
                      method=args.method)
    if args.plot:
        from .plot import plot_run

        # The paper's figures compare avoidance on and off; plot the other case alongside.
        other = simulate(sc, avoidance=not result.avoidance, seed=args.seed, progress=progress, method=args.method)
        path = plot_run(result, args.plot, compare=other)
        if not args.json:
            print(f"plot written to {path}", file=sys.stderr)
    if args.frame:
        path = _camera_frame(result, *frame_at)
        if not args.json:
            print(f"camera frame written to {path}", file=sys.stderr)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(_format_summary(summary))
    return 0


def _frame_spec(spec: str, sc) -> tuple[float, str]:
    """``--frame T:FILE.png`` checked before the run: ``(T, FILE)``, or a clear error."""
    import cv2

    t_text, colon, path = spec.partition(":")
    try:
        t = float(t_text)
    except ValueError:
        t = float("nan")
    if not colon or not path or not t == t:
        raise SystemExit(f"skyherd: --frame {spec!r}: expected T:FILE.png, e.g. 6:out/frame.png")
    if not 0.0 <= t <= sc.duration_s:
        raise SystemExit(f"skyherd: --frame {spec!r}: T must be within the run, 0 to {sc.duration_s:g} s")
    if not cv2.haveImageWriter(path):
        raise SystemExit(f"skyherd: --frame {spec!r}: OpenCV cannot write {path!r} (give .png or .jpg)")
    if sc.vision.dictionary == "none":
        raise SystemExit(f"skyherd: --frame: {sc.name} has no markers (vision.dictionary = \"none\"): "
                         "there is no camera image to render")
    return t, path


def _camera_frame(result, t: float, path: str) -> str:
    """The camera's view at simulated time ``t``, rendered, with the markers found in it and
    each robot's goal p^d drawn over them, written to ``path``."""
    import cv2
    import numpy as np

    from skyherd.sim.render import RenderEffects, Renderer

    from .vision import CameraModel, MarkerDetector, annotate

    tr, world = result.trace, result.world
    k = int(np.clip(np.searchsorted(tr.t, t), 0, len(tr.goals) - 1))
    sc = world.scenario
    v = sc.vision
    cam = world.camera_pose(tr.t[k])
    effects = RenderEffects(v.blur_px, v.noise_std, v.lighting, v.occluders, v.occluder_m)
    frame = Renderer(world.intrinsics, np.arange(world.n), v.dictionary, v.marker_size_m,
                     sc.robots.footprint_radius_m, effects, seed=sc.seed).render(tr.pose[k], cam, tr.t[k])
    markers = MarkerDetector(CameraModel.from_intrinsics(world.intrinsics), range(world.n), v.dictionary).detect(frame)
    goals_px = world.intrinsics.to_pixels(tr.goals[k])[markers.ids]
    img = annotate(frame, markers, goals_px)
    cv2.putText(img, f"{sc.name}  t = {tr.t[k]:.1f} s  ({markers.ids.size}/{world.n} markers)", (16, 32),
                cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(path, img):
        raise SystemExit(f"skyherd: --frame: could not write {path}")
    return path


FAULTS: tuple[tuple[str, str], ...] = (
    ("dropout", "per robot and frame: probability that its marker is missed"),
    ("frame_drop", "probability that a whole frame is lost"),
    ("outlier", "per robot and frame: probability of a detection at a random place"),
    ("swap", "per frame: probability that two robots' ids are exchanged"),
    ("pixel_std", "detection noise, pixels"),
)


def add_fault_args(p: argparse.ArgumentParser) -> None:
    """``--dropout P`` etc.: override the scenario's [noise] table from the command line."""
    g = p.add_argument_group("detector faults (override the scenario's [noise] table)")
    for name, text in FAULTS:
        g.add_argument(f"--{name.replace('_', '-')}", type=float, default=None, metavar="P", help=text)
    g.add_argument("--keep-outliers", action="store_true",
                   help="switch the frame-to-frame outlier gate off (to see what it does)")


def with_faults(sc, args: argparse.Namespace):
    """The scenario with the fault flags applied (validated like the file would be)."""
    import msgspec

    from skyherd.sim.scenario import revalidate

    changes = {k: getattr(args, k) for k, _ in FAULTS if getattr(args, k, None) is not None}
    if not changes and not getattr(args, "keep_outliers", False):
        return sc
    noise = msgspec.structs.replace(sc.noise, **changes)
    ctl = msgspec.structs.replace(sc.controller, reject_outliers=not args.keep_outliers)
    sc = msgspec.structs.replace(sc, noise=noise, controller=ctl)
    # re-validate: a probability of 1.5 gets the message (and exit status 2) a file would
    return revalidate(sc, "command line")


def _format_summary(s: dict) -> str:
    conv = "never" if s["converged_s"] is None else f"{s['converged_s']:.2f} s"
    lines = [
        f"scenario          {s['scenario']} ({s['robots']} robots, avoidance {s['method'] if s['avoidance'] else 'off'}, "
        f"seed {s['seed']})",
        f"formation error   {s['formation_error_m']:.4f} m (RMS after best rigid alignment)",
        f"converged         {conv} (error <= {s['tolerance_m']} m from then on)"
        + ("" if s["limit_ratio"] is None else f", {s['limit_ratio']:.2f}x the physical limit {s['limit_s']:.2f} s"),
        f"at goal           {s['at_goal']} of {s['robots']} robots" + (" (deadlocked)" if s["deadlocked"] else ""),
        f"settled           {100 * s['settled_path_m']:.1f} cm driven by the busiest robot in the last 10 s",
        f"min distance      {s['min_distance_m']:.3f} m (safety radius {s['safety_radius_m']} m)"
        + ("  BREACH: closer than the safety radius" if s['min_distance_m'] < s['safety_radius_m'] else ""),
        f"collisions        {s['collisions']}",
        f"faults            {s['frames_dropped']} frames lost, {s['detections_rejected']} detections rejected "
        f"by the outlier gate",
        "path length       " + (f"{', '.join(f'{x:.1f}' for x in s['path_length_m'])} m" if len(s['path_length_m']) <= 20
                                  else f"{min(s['path_length_m']):.1f} to {max(s['path_length_m']):.1f} m "
                                       f"({len(s['path_length_m'])} robots; --json lists each)"),
    ]
    if s.get("cameras", 1) > 1 or s.get("robots_ever_unseen"):
        lines.append(f"cameras           {s['cameras']}: {s['handovers']} handovers between views, "
                     f"{s['robots_ever_unseen']} robots ever outside every view "
                     f"(held {s['held_unseen_s']:.1f} robot-seconds)")
    if s.get("heading_error_deg") is not None:
        lines.append(f"headings          95 % of the moving robots' headings from motion within "
                     f"{s['heading_error_deg']:.0f} degrees of the truth")
    lines += [
        f"time              {s['sim_s']:.1f} s simulated in {s['wall_s']:.2f} s wall "
        f"({s['speedup']:.0f}x real time)",
    ]
    return "\n".join(lines)


def _cmd_bench_formation(args: argparse.Namespace) -> int:
    from skyherd.sim import suite

    from skyherd.bench.formation import bench_formation, format_rows, format_summary, summarise

    def pick(value, allowed, what):
        chosen = tuple(allowed) if value is None else tuple(x.strip() for x in value.split(","))
        bad = [x for x in chosen if x not in allowed]
        if bad:
            raise SystemExit(f"skyherd bench formation: unknown {what} {', '.join(bad)}; expected {', '.join(allowed)}")
        return chosen

    if args.seeds < 1:
        raise SystemExit(f"skyherd bench formation: --seeds must be >= 1, got {args.seeds}")
    names = pick(args.cases, suite.CASES + suite.MULTI_CASES, "case")
    faults = {"both": (False, True), "on": (True,), "off": (False,)}[args.faults]
    seeds = tuple(range(args.seeds))
    cases = suite.cases(names=[x for x in names if x in suite.CASES], scales=pick(args.scales, suite.SCALES, "scale"),
                        cameras=pick(args.cameras, suite.CAMERAS, "camera"), faults=faults, seeds=seeds)
    cases += suite.multi_cases([x for x in names if x in suite.MULTI_CASES], faults=faults, seeds=seeds)
    methods = pick(args.methods, ("cbf", "gyroscopic"), "method")
    rows = bench_formation(cases, methods, assignment=args.assignment, progress=not args.json and sys.stderr.isatty(),
                           heading=args.heading)
    summary = summarise(rows)
    if args.json:
        print(json.dumps({"rows": rows, "summary": summary}))
        return 0
    print("formation suite: converged_s / limit_s (straight-line time of the farthest robot under the best rigid "
          "placement, at v_max); min/safe = closest centres over the safety radius")
    print(format_rows(rows))
    print()
    print(format_summary(summary))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "formation":
        return _cmd_bench_formation(args)
    if args.what == "scale":
        from skyherd.bench.scale import bench_scale

        methods = [m.strip() for m in (args.methods or "cbf").split(",")]
        bad = [m for m in methods if m not in ("cbf", "gyroscopic")]
        if bad:
            raise SystemExit(f"skyherd bench scale: unknown method {', '.join(bad)}; expected cbf, gyroscopic")
        rows = [r for m in methods for r in bench_scale(method=m, progress=not args.json and sys.stderr.isatty())]
        title = ("headless simulation end to end, one core: the whole `skyherd simulate scale:N` process per "
                 "simulated second, its speed-up, the controller's share; growth = exponent p of cost ~ N^p")
        cols = [("robots", "d"), ("method", "s"), ("s_per_sim_s", ".4f"), ("speedup", ".1f"), ("process_s", ".2f"),
                ("loop_s", ".2f"), ("controller_share", ".2f"), ("tick_ms", ".2f"), ("growth", ".2f")]
        for r in rows:
            r.setdefault("growth", None)
    elif args.what == "robustness":
        from skyherd.bench.robustness import bench_robustness

        rows = bench_robustness(progress=not args.json)
        title = ("a live stack (fig5, 3x, under the supervisor) under every kind of bad input, then a kill and a freeze "
                 "of each control service and the router: targets 0 exceptions, zero within 200 ms, formation "
                 "again within 15 s")
        cols = [("case", "s"), ("payloads", "d"), ("exceptions", "d"), ("refused", "d"), ("rss_growth_mb", ".1f"),
                ("log_growth_kb", ".1f"), ("formation_after", "s"), ("to_zero_ms", "d"), ("to_commands_s", ".1f"),
                ("to_formation_s", ".1f")]
        for r in rows:
            for c, _ in cols:
                r.setdefault(c, None)
    elif args.what == "ros2":
        from skyherd.bench.ros2 import bench_ros2

        rows = bench_ros2(progress=not args.json and sys.stderr.isatty())
        title = ("the ROS 2 hop: bridge -> Zenoh -> ros2 adapter -> DDS -> rclpy callback, against the same commands "
                 "heard on Zenoh by the same process; added = ROS arrival - Zenoh arrival; floor = bare rclpy -> rclpy, same "
                 "topics and rate (30 Hz, localhost DDS); bridge_: the same through --via zenoh-bridge, the adapter "
                 "putting the CDR on zenoh-bridge-ros2dds's keys (up to the bridge: its DDS hop on the robot not counted)")
        cols = [("robots", "d"), ("commands", "d"), ("lost", "d"), ("zenoh_p50_ms", ".3f"), ("ros_p50_ms", ".3f"),
                ("added_p50_ms", ".3f"), ("added_p99_ms", ".3f"), ("floor_p50_ms", ".3f"), ("over_floor_p50_ms", ".3f"),
                ("bridge_lost", "d"), ("bridge_added_p50_ms", ".3f"), ("bridge_added_p99_ms", ".3f")]
    elif args.what == "controller":
        from skyherd.bench.controller import bench_controller

        rows = bench_controller()
        title = ("one controller tick (fit + goals + control + safety filter; paper_: the gyroscopic term instead) "
                 "vs cv2.estimateAffinePartial2D(LMEDS)")
        cols = [("robots", "d"), ("tick_us", ".1f"), ("cv2_us", ".1f"), ("ratio", ".2f"), ("filter_us", ".1f"),
                ("paper_tick_us", ".1f"), ("paper_ratio", ".2f"), ("pairs_in_range", "d"), ("gate_us", ".1f")]
    elif args.what == "hosts":
        from skyherd.bench.hosts import bench_hosts, format_table

        result = bench_hosts(progress=not args.json)
        print(json.dumps(result) if args.json else
              "frame -> command accepted by the bridge, fig5, three network-namespace hosts over mutual TLS vs one "
              "host on loopback TCP (same run)\n" + format_table(result))
        return 0
    elif args.what == "latency":
        from skyherd.bench.latency import bench_latency

        rows = bench_latency(progress=not args.json and sys.stderr.isatty())
        title = ("frame capture -> command accepted by the bridge, through the processes, vs raw Zenoh over the "
                 "same hops; ratio = (p50 - compute) / floor p50")
        cols = [("robots", "d"), ("p50_ms", ".3f"), ("p99_ms", ".3f"), ("compute_p50_ms", ".3f"),
                ("floor_p50_ms", ".3f"), ("ratio", ".2f"), ("frames", "d"), ("dropped", "d")]
    elif args.what == "cameras":
        from skyherd.bench.latency import bench_cameras

        rows = bench_cameras(progress=not args.json and sys.stderr.isatty())
        title = ("several cameras at 30 Hz, every service a process: frame capture -> command accepted by the bridge; "
                 "camera_hz the slowest camera's delivered rate; dropped = batches the bridge never saw")
        cols = [("case", "s"), ("cameras", "d"), ("robots", "d"), ("p50_ms", ".3f"), ("p99_ms", ".3f"),
                ("compute_p50_ms", ".3f"), ("camera_hz", ".1f"), ("batches_per_s", ".1f"), ("dropped", "d")]
    elif args.what == "telemetry":
        from skyherd.bench.telemetry import bench_telemetry

        rows = bench_telemetry(progress=not args.json and sys.stderr.isatty())
        title = ("CPU per commanded frame of the control processes (all threads): Rerun telemetry off, on (the "
                 "recorder logs the control stages), inline (they log themselves); recording to .rrd; same run")
        cols = [("robots", "d"), ("process", "s"), ("off_us", ".0f"), ("on_us", ".0f"), ("ratio", ".3f"),
                ("inline_us", ".0f"), ("inline_ratio", ".3f"), ("frames", "d")]
    elif args.what == "vision":
        from skyherd.bench.vision import bench_vision

        rows = bench_vision(progress=not args.json and sys.stderr.isatty())
        title = ("marker detection per frame on one core: the pipeline (full frame) vs bare "
                 "cv2.aruco.ArucoDetector.detectMarkers on the same frames; roi = window search with fallback")
        cols = [("resolution", "s"), ("robots", "d"), ("ms", ".2f"), ("bare_ms", ".2f"), ("ratio", ".3f"),
                ("roi_ms", ".2f"), ("roi_fps", ".0f"), ("full_fps", ".0f"), ("roi_full_frames", ".2f"), ("found", ".3f")]
    else:
        from skyherd.bench.latency import bench_codec

        rows = bench_codec()
        title = "encode + decode of one message, msgspec MessagePack (validating) vs json (stdlib, no validation)"
        cols = [("message", "s"), ("robots", "d"), ("bytes", "d"), ("msgspec_us", ".2f"), ("json_us", ".2f"),
                ("ratio", ".2f")]
    if args.json:
        print(json.dumps(rows))
        return 0
    width = max(14, *(len(name) for name, _ in cols))
    print(title)
    print(" ".join(f"{name:>{width}}" for name, _ in cols))
    for r in rows:
        print(" ".join(f"{r[name]:>{width}{fmt}}" if r[name] is not None else f"{'-':>{width}}" for name, fmt in cols))
    return 0


def _cmd_service(args: argparse.Namespace) -> int:
    import importlib

    return importlib.import_module(f"skyherd.services.{args.command}").main(args=args)


def _stack_extra(args: argparse.Namespace) -> dict[str, list[str]]:
    """Per-service flags from ``up``/``run``: the camera's source, the controller's target."""
    from pathlib import Path

    extra: dict[str, list[str]] = {}
    if args.vision:
        extra["camera"] = ["--source", "render"]
    if getattr(args, "jpeg_rate", None) is not None:
        if not args.jpeg_rate >= 0:
            raise SystemExit(f"skyherd: --jpeg-rate must be >= 0, got {args.jpeg_rate}")
        extra.setdefault("camera", []).extend(["--jpeg-rate", f"{args.jpeg_rate:g}"])
    if args.target:
        path = Path(args.target)
        if not path.is_file():
            raise SystemExit(f"skyherd: --target {args.target}: no such target file")
        extra["controller"] = ["--target", str(path.resolve())]
    return extra


def _ros2_plan(args: argparse.Namespace):
    if args.robots != "ros2":
        return None
    from skyherd.deploy.launcher import Ros2Plan

    try:
        return Ros2Plan.make()
    except RuntimeError as exc:
        raise SystemExit(f"skyherd: {exc}") from None


def _telemetry_plan(args: argparse.Namespace, save_dir: str | None):
    """``--viewer/--web/--save/--rerun-connect`` -> (TelemetryPlan or None, viewer command, viewer URL)."""
    from pathlib import Path

    from .telemetry import TelemetryPlan, proxy_url, viewer_command, web_viewer_url

    viewer = url = None
    connect = args.rerun_connect
    if args.web or args.viewer:
        viewer = viewer_command("web" if args.web else "native", args.rerun_port, args.web_port)
        connect = proxy_url(args.rerun_port)
        url = web_viewer_url(args.rerun_port, args.web_port) if args.web else connect
    save_to = str(Path(args.save).resolve()) if args.save else None
    if not (connect or save_to):
        return None, None, None
    return TelemetryPlan(connect=connect, save_to=save_to, save_dir=save_dir if save_to else None), viewer, url


def _cmd_up(args: argparse.Namespace) -> int:
    from pathlib import Path

    from skyherd.deploy import supervisor

    site = None
    if args.site or args.host:
        from skyherd.deploy.site import SiteError, load as load_site

        if not (args.site and args.host):
            raise SystemExit("skyherd: --site and --host go together: which site, and which of its hosts this is")
        try:
            site = load_site(args.site)
            site.host(args.host)
        except SiteError as exc:
            raise SystemExit(f"skyherd: {exc}") from None
    plan, viewer, url = _telemetry_plan(args, str(Path(args.run_dir).resolve() / "rrd"))
    if viewer and not supervisor._port_free(args.rerun_port):
        raise SystemExit(f"skyherd: tcp port {args.rerun_port} is in use (a Rerun viewer already running?): pass "
                         f"--rerun-connect {plan.connect} instead of --viewer/--web, or another --rerun-port")
    from skyherd.deploy.launcher import PlanError

    try:
        supervisor.up(args.scenario, args.run_dir, args.port, args.fleet, args.speed, args.foreground,
                      drone=not args.no_drone, autopilot=args.autopilot or ("auto" if args.mavlink else "ardupilot"),
                      extra=_stack_extra(args), telemetry=plan, viewer=viewer, viewer_url=url, mavlink_url=args.mavlink,
                      ros2=_ros2_plan(args), say=lambda line: print(f"skyherd: {line}", file=sys.stderr, flush=True),
                      site=site, host=args.host)
    except PlanError as exc:
        print(f"skyherd: {exc}", file=sys.stderr)
        return 2
    from skyherd.deploy.supervisor import DEFAULT_RUN_DIR

    rd = "" if args.run_dir == DEFAULT_RUN_DIR else f" --run-dir {args.run_dir}"
    print(f"skyherd: {args.scenario} is up (run dir {args.run_dir}); `skyherd status{rd}` watches it, "
          f"`skyherd estop{rd}` stops the robots, `skyherd down{rd}` stops it", file=sys.stderr)
    from .bridge import read_latch

    holding = read_latch(str(Path(args.run_dir).resolve() / "estop.json"))
    if holding:
        print(f"skyherd: the e-stop is LATCHED (held by {', '.join(sorted(holding))}): the robots stay at zero "
              f"until `skyherd estop --release --source NAME{rd}` for each", file=sys.stderr)
    if url:
        print(f"skyherd: Rerun {'web viewer: open ' if args.web else 'viewer on '}{url}", file=sys.stderr)
    if plan is not None and plan.save_to:
        print(f"skyherd: recording {plan.recording_id}; `skyherd down` writes it to {plan.save_to}", file=sys.stderr)
    import time

    end = time.monotonic() + 10.0  # processes are RUNNING; give them a moment to join Zenoh
    print("skyherd: waiting for every service's first health report", file=sys.stderr, flush=True)
    while not (ok_rows := supervisor.status(args.run_dir))[0] and time.monotonic() < end:
        time.sleep(0.5)
    ok, rows = ok_rows
    print(_format_status(rows))
    return 0 if ok else 1


def _format_rates(rates: dict[str, float]) -> str:
    """``in:skyherd/f/camera/detections`` -> grouped ``in camera/detections 30/s``; the
    per-robot keys are summed into ``robot/*/cmd``."""
    import re
    from collections import defaultdict

    grouped: dict[tuple[str, str], float] = defaultdict(float)
    for label, rate in rates.items():
        direction, _, key = label.partition(":")
        short = re.sub(r"/robot/\d+/", "/robot/*/", key).split("/", 2)[-1]
        if not short.startswith("status/"):
            grouped[(direction, short)] += rate
    parts = []
    for direction in ("in", "out"):
        items = [f"{k} {v:g}/s" for (d, k), v in sorted(grouped.items()) if d == direction and v > 0]
        if items:
            parts.append(f"{direction}: " + ", ".join(items))
    return " | ".join(parts)


def _format_status(rows: list[dict]) -> str:
    w = max([11] + [len(r["service"]) for r in rows])  # camera-<name> and the like can be longer
    lines = [f"{'service':<{w}} {'state':<9} {'pid':>7} {'uptime':>8} {'alive':<6} {'health':<9} rates, drops, detail"]
    for r in rows:
        up = "" if r["uptime_s"] is None else f"{r['uptime_s']}s"
        drops = {k: v for k, v in r["counters"].items() if k not in ("received", "published", "frames", "batches") and v}
        extra = "; ".join(x for x in (r["detail"], _format_rates(r["rates"]),
                                      ", ".join(f"{k}={v}" for k, v in drops.items())) if x)
        alive = "n/a" if r["alive"] is None else "yes" if r["alive"] else "NO"
        lines.append(f"{r['service']:<{w}} {r['state']:<9} {r['pid'] or '-':>7} {up:>8} {alive:<6} "
                     f"{r['health'] or '-':<9} {extra}")
    return "\n".join(lines)


def _cmd_status(args: argparse.Namespace) -> int:
    from skyherd.deploy import supervisor

    if args.site:
        from skyherd.deploy.site import SiteError, load as load_site

        try:
            ok, rows = supervisor.site_status(load_site(args.site), args.identity)
        except SiteError as exc:
            print(f"skyherd: {exc}", file=sys.stderr)
            return 2
        print(json.dumps({"ok": ok, "services": rows}) if args.json else _format_status(rows))
        return 0 if ok else 1
    ok, rows = supervisor.status(args.run_dir)
    print(json.dumps({"ok": ok, "services": rows}) if args.json else _format_status(rows))
    return 0 if ok else 1


def _cmd_down(args: argparse.Namespace) -> int:
    from skyherd.deploy import supervisor

    pids = supervisor.down(args.run_dir)
    print(f"skyherd: stopped {len(pids)} service(s)" if pids else "skyherd: nothing was running", file=sys.stderr)
    if pids:
        from .telemetry import TelemetryError

        try:
            path = supervisor.recording_of(args.run_dir)
        except TelemetryError as exc:
            print(f"skyherd: {exc}", file=sys.stderr)
            return 1
        if path:
            print(f"skyherd: recording written to {path} (`rerun {path}` replays it)", file=sys.stderr)
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from skyherd.deploy.stack_run import run_stack

    from .telemetry import TelemetryPlan

    plan = None
    if args.save or args.rerun_connect:
        from pathlib import Path

        plan = TelemetryPlan(connect=args.rerun_connect, save_to=str(Path(args.save).resolve()) if args.save else None)
    from skyherd.deploy.launcher import PlanError

    try:
        report = run_stack(args.scenario, args.duration, speed=args.speed, fleet=args.fleet,
                           tty=sys.stderr.isatty(), drone=not args.no_drone,
                           autopilot=args.autopilot or ("auto" if args.mavlink else "ardupilot"),
                           extra=_stack_extra(args), telemetry=plan, mavlink_url=args.mavlink, ros2=_ros2_plan(args))
    except PlanError as exc:
        print(f"skyherd: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report))
    else:
        print(_format_run(report))
    return 0


def _zenoh_why(exc: Exception) -> str:
    """A zenoh error's message without the source path zenoh appends to it."""
    return str(exc).split(" at /", 1)[0].rstrip(". ")


def _stack_link(args: argparse.Namespace, verb: str) -> tuple[dict, str, object]:
    """``(stack info, endpoint, zenoh config or None)`` of the stack a command talks to:
    ``--connect`` if given; else the stack up in ``--run-dir`` (through its site's router over
    mutual TLS, with an operator's certificate, when it is a site's host); else the default
    router. A ``--run-dir`` named but empty is an error, not a quiet fall back to another stack
    (said, then SystemExit 1; a bad site file: 2)."""
    from pathlib import Path

    from skyherd.deploy.supervisor import DEFAULT_RUN_DIR, RunDir

    from .runtime import DEFAULT_ROUTER

    run = RunDir(Path(args.run_dir).resolve())
    info = json.loads(run.stack.read_text()) if run.stack.is_file() and run.supervisord_pid() else {}
    conf = None
    site_file = args.site or info.get("site")
    if site_file:
        from skyherd.deploy.site import SiteError, load as load_site

        from skyherd.deploy.supervisor import _site_conf

        try:
            site = load_site(site_file)
            conf = _site_conf(site, args.identity)
        except SiteError as exc:
            print(f"skyherd: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        info = {**info, "endpoint": site.endpoint, "fleet": site.fleet, "scenario": site.scenario}
    if not info and args.run_dir != DEFAULT_RUN_DIR and not args.connect:
        print(f"skyherd: no stack is up in {run.path} (--connect ENDPOINT {verb} one started elsewhere)",
              file=sys.stderr)
        raise SystemExit(1)
    return info, (args.connect or [info.get("endpoint") or DEFAULT_ROUTER])[0], conf


def _cmd_watch(args: argparse.Namespace) -> int:
    """Observe any running stack through its router for a while and report like ``run``."""
    import time

    from skyherd.sim.scenario import World, load

    from skyherd.deploy.monitor import observe
    from skyherd.deploy.stack_run import Progress

    info, endpoint, conf = _stack_link(args, "watches")
    fleet = args.fleet or info.get("fleet") or "default"
    scenario = args.scenario or info.get("scenario") or "fig5"
    sc = load(scenario)
    shape = World.from_scenario(sc).target_shape_m
    target = args.target or next((x[i + 1] for x in [info.get("extra", {}).get("controller", [])]
                                  for i, v in enumerate(x) if v == "--target"), None)
    if target:
        from .target import load_target, target_shape_m

        shape = target_shape_m(load_target(target), len(shape))
    import zenoh

    try:
        rt, mon = observe(endpoint, fleet, shape, connect_wait_s=3.0, conf=conf)
    except zenoh.ZError as exc:
        print(f"skyherd: no router answers at {endpoint} ({_zenoh_why(exc)}); is a stack up? (--connect ENDPOINT)",
              file=sys.stderr)
        return 1
    try:
        if not mon.wait_for(lambda o: o.health, min(5.0, args.duration)):
            print(f"skyherd: no service of fleet {fleet!r} reports through {endpoint} (is a stack up there? "
                  "--connect ENDPOINT, --fleet F)", file=sys.stderr)
            return 1
        progress = Progress(f"watch {sc.name}", args.duration, sc.metrics.tolerance_m, mon,
                            tty=sys.stderr.isatty() and not args.json)
        end = time.monotonic() + args.duration
        while (left := end - time.monotonic()) > 0:
            time.sleep(min(1.0, left))
            progress.update(args.duration - max(left - 1.0, 0.0))
        progress.close()
        # from the watch's start, not the fleet's clock: a stack up for an hour is not converging for an hour
        report = mon.report(sc.metrics.tolerance_m, from_first_seen=True)
        services = mon.services()
    finally:
        rt.close()
    report.update({"scenario": sc.name, "duration_s": args.duration, "speed": info.get("speed"),
                   "endpoint": endpoint, "fleet": fleet, "services": services,
                   "drone": info.get("mavlink") or ("mavlink" if "drone" in services else "trajectory"),
                   "camera": "-"})
    if args.json:
        print(json.dumps(report))
    else:
        print(_format_run(report))
        width = max((len(n) for n in services), default=0)
        for name, h in services.items():
            print(f"  {name:<{width}} {h['state']:<9} {h['detail']}")
    return 0 if all(h["state"] == "ok" for h in services.values()) else 1


def _format_run(r: dict) -> str:
    def f(x, fmt):
        return "-" if x is None else format(x, fmt)

    conv = ("never" if r["converged_s"] is None else "in formation from the first frame seen"
            if r["converged_s"] == 0.0 else f"{r['converged_s']:.2f} s (simulated)")
    return "\n".join([
        f"scenario          {r['scenario']} for {r['duration_s']:.0f} s wall, {r['sim_s']:.1f} s simulated",
        *([f"drone phase       {r['drone_phase']}: {r.get('drone_detail') or ''}"]
          if r.get("drone_phase") not in (None, "mission") else []),
        f"formation error   {f(r['formation_error_m'], '.4f')} m",
        f"converged         {conv}",
        f"min distance      {f(r['min_distance_m'], '.3f')} m",
        f"latency           p50 {f(r['latency_p50_ms'], '.2f')} ms, p99 {f(r['latency_p99_ms'], '.2f')} ms "
        f"(frame capture -> accepted by the bridge; compute p50 {f(r['compute_p50_ms'], '.2f')} ms)",
        f"frames            {r['frames_commanded']} commanded, {r['frames_missing']} missing",
        f"drone             {r['drone']}"
        + (f", tracking error {r['drone_tracking_error_m']:.3f} m RMS on mission"
           if r.get("drone_tracking_error_m") is not None else "")
        + (f" (transit {r['drone_transit_s']:.1f} s apart)" if r.get("drone_transit_s") else ""),
        *([f"camera            {r['camera']}"] if r.get("camera") not in (None, "-") else []),
        *([f"recording         {r['recording']} (`rerun {r['recording']}` replays it)"] if r.get("recording") else []),
        f"rejected          {', '.join(f'{k}={v}' for k, v in r['rejected'].items())}",
    ])


def _cmd_estop(args: argparse.Namespace) -> int:
    import time

    import zenoh

    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Codec, EStop

    from .runtime import HEALTH_PERIOD_S, zenoh_config

    info, endpoint, conf = _stack_link(args, "stops")
    # --connect names another router: its fleet is --fleet's (default), not the run dir stack's
    fleet = args.fleet or (None if args.connect else info.get("fleet")) or "default"
    keys = Keys(fleet)
    if not 0 < len(args.source) <= 64:  # the schema's bound: a longer name would be refused unseen
        raise SystemExit(f"skyherd: --source must be 1 to 64 characters, got {len(args.source)}")
    if not Keys.valid_name(args.source):
        raise SystemExit(f"skyherd: --source {args.source!r}: letters, digits, '_' or '-' only (it is part of the key)")
    key = keys.estop(args.source, engage=not args.release)
    msg = EStop(engaged=not args.release, source=args.source, stamp_ns=time.time_ns())
    if conf is None:
        args.connect = [endpoint]
        conf = zenoh_config(args)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"skyherd: no router answers at {endpoint} ({_zenoh_why(exc)}): the e-stop was NOT sent; is the stack up? "
              "(--run-dir D, or --connect ENDPOINT)", file=sys.stderr)
        return 1
    with session:
        # Blocking congestion control and the highest priority: a release sent with the default
        # (drop) was once lost silently.
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME, express=True)
        # Put as soon as a subscriber (the bridge) is matched, not after a fixed pause (0.3 s was
        # most of the 0.8-0.9 s from the call to the wire).
        from skyherd.protocol.messages import ServiceHealth

        reports: list = []
        health = Codec(ServiceHealth)
        sub = session.declare_subscriber(keys.status("bridge"), lambda s: reports.append(health.decode(
            s.payload.to_bytes())))
        end = time.monotonic() + 2.0
        while not pub.matching_status.matching and time.monotonic() < end:
            time.sleep(0.005)
        matched = pub.matching_status.matching
        from .bridge import estop_holders

        if args.release and matched:
            # A release is no race: first the bridge's word on who holds the stop (its health
            # report, once a second: three periods' grace on a busy machine), so that a mistyped
            # source is not "released" while the stop it meant stays on.
            end = time.monotonic() + 3.0 * HEALTH_PERIOD_S
            while not reports and time.monotonic() < end:
                time.sleep(0.01)
            if reports and args.source not in (holders := estop_holders(reports[-1].detail)):
                sub.undeclare()
                if holders:
                    print(f"skyherd: {args.source!r} does not hold the e-stop of fleet {fleet!r}: it is held by "
                          f"{', '.join(sorted(holders))}, and stays on (--source NAME releases NAME's)", file=sys.stderr)
                    return 1
                print(f"skyherd: the e-stop of fleet {fleet!r} is not engaged: nothing to release", file=sys.stderr)
                return 0
        sent_at = time.time_ns()
        for _ in range(3):  # a stop must not hinge on one datagram
            pub.put(Codec(EStop).encode(msg))
            time.sleep(0.02)

        def confirms(h) -> bool:  # the bridge's own word on the state it now holds
            return h.stamp_ns >= sent_at and (args.source in estop_holders(h.detail)) != args.release

        end = time.monotonic() + 2.0
        while matched and not any(confirms(h) for h in list(reports)) and time.monotonic() < end:
            time.sleep(0.01)
        confirmed = any(confirms(h) for h in list(reports))
        sub.undeclare()
    what = "released" if args.release else "ENGAGED"
    if matched and not confirmed:
        print(f"skyherd: e-stop {what.lower()} sent on {key}, but the bridge did not confirm it within 2 s: "
              f"check `skyherd status`", file=sys.stderr)
        return 1
    if not matched:
        print(f"skyherd: e-stop {what} on {key} through {endpoint}, but no bridge is listening there (is the "
              f"stack up, and --fleet right?): not delivered, and a bridge that starts later will not know of it",
              file=sys.stderr)
        return 1
    print(f"skyherd: e-stop {what} on {key} (confirmed by the bridge)", file=sys.stderr)
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from skyherd.sim.scenario import builtin_names, load

    for name in builtin_names():
        print(f"{name:10s} {load(name).description}")
    from skyherd.sim.suite import CASES, MULTI_CASES

    print(f"\nAlso: suite:CASE[/lab|paper][/static|circle|spiral][/faults][/sN][/assign] -- the formation "
          f"suite's cases ({', '.join(c for c in CASES if c not in MULTI_CASES)}), and scale:N -- N robots headless "
          "(see README, \"Scale\"); or any scenario .toml path.")
    return 0


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="run a scenario headless, faster than real time, and report")
    p.add_argument("scenario", help="a built-in scenario name (see `skyherd scenarios`), suite:LABEL, scale:N, "
                                    "or a .toml path")
    p.add_argument("--no-avoidance", action="store_true", help="switch the collision-avoidance term off")
    p.add_argument("--seed", type=_count(0), default=None, help="override the scenario's seed")
    p.add_argument("--duration", type=_seconds, default=None, metavar="S", help="simulate S seconds instead of the scenario's")
    p.add_argument("--method", choices=["cbf", "gyroscopic"], default=None,
                   help="the avoidance method instead of the scenario's")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="FILE.png", help="write a figure like the paper's Figs. 5-6")
    p.add_argument("--frame", metavar="T:FILE.png",
                   help="also write the camera's view at simulated time T: rendered, markers found, goals drawn")
    add_fault_args(p)
    p.set_defaults(func=_cmd_simulate)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or with ``only = "simulate"`` just that command (it is run as a
    process per size by the scale benchmark, and every service module it would not use costs
    start-up time)."""
    parser = argparse.ArgumentParser(prog="skyherd", description="Drive ground robots into a formation given by "
                                     "one image, seen by a flying camera.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate(sub)
    if only == "simulate":
        _plain_text(parser)
        return parser

    p = sub.add_parser("bench", help="benchmarks")
    p.add_argument("what", choices=["controller", "latency", "cameras", "codec", "vision", "telemetry", "formation",
                                    "scale", "ros2", "robustness", "hosts"],
                   help="controller: one tick vs OpenCV's estimator; latency: end to end through the processes vs "
                        "raw Zenoh; cameras: latency and frames with 1, 2 and 3 cameras; codec: the wire encoding; vision: marker detection vs the bare ArUco detector; "
                        "telemetry: the control processes' CPU with Rerun telemetry on vs off; formation: the "
                        "crowded/crossing suite, one row per case x method; scale: 100-3000 robots headless, end "
                        "to end; ros2: what the ROS 2 hop adds to a command at 4, 20, 100 robots vs the bare rclpy "
                        "hop; robustness: a live stack under bad input, kills and freezes; hosts: frame -> "
                        "bridge across three network-namespace hosts over mutual TLS vs loopback TCP (root)")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    g = p.add_argument_group("formation suite")
    g.add_argument("--cases", help="comma-separated cases (default: all, the several-camera ones wide40 and relay "
                                   "included)")
    g.add_argument("--scales", help="lab,paper (default: both)")
    g.add_argument("--cameras", help="static,circle,spiral (default: all)")
    g.add_argument("--faults", choices=["both", "on", "off"], default="both", help="detector faults (default: both)")
    g.add_argument("--seeds", type=_count(1), default=1, help="seeds 0..N-1 per case (default 1)")
    g.add_argument("--methods", help="cbf,gyroscopic (formation default: both; scale default: cbf)")
    g.add_argument("--assignment", action="store_true", help="also run cbf with [target] assignment = optimal")
    g.add_argument("--heading", choices=["measured", "motion"], default="measured",
                   help="robots' headings from their markers (default) or from image motion")
    p.set_defaults(func=_cmd_bench)

    from . import target

    p = sub.add_parser("target", help="the target formation from an image: from-image, render, snapshot",
                       description=target.__doc__.splitlines()[0])
    target.build_parser(p)
    p.set_defaults(func=lambda a: target.main(args=a))

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_scenarios)

    from skyherd.deploy import certs

    p = sub.add_parser("certs", help="a deployment's CA and one TLS certificate per service and operator: init, add",
                       description=certs.__doc__.split("\n\n")[0])
    certs.build_parser(p)
    p.set_defaults(func=lambda a: certs.main(args=a))

    from . import bridge, camera, controller, fleet, recorder, router

    from skyherd.sim import mavlink_vehicle

    from . import drone

    for mod, text in ((router, "the embedded Zenoh router"), (fleet, "the simulated robots"),
                      (drone, "the MAVLink adapter flying the camera drone"),
                      (camera, "frames in, detections out"), (controller, "detections in, command batches out"),
                      (bridge, "command batches in, per-robot velocities out: limits, watchdog, e-stop"),
                      (recorder, "logs the control stages into the Rerun recording, from Zenoh")):
        name = mod.__name__.rsplit(".", 1)[-1]
        p = sub.add_parser(name, help=f"run one service: {text}", description=mod.__doc__.splitlines()[0])
        mod.build_parser(p)
        p.set_defaults(func=_cmd_service)
    p = sub.add_parser("vehicle", help="a simulated MAVLink autopilot (ArduCopter or PX4) for the drone adapter",
                       description=mavlink_vehicle.__doc__.splitlines()[0])
    mavlink_vehicle.build_parser(p)
    p.set_defaults(func=lambda a: mavlink_vehicle.main(args=a))
    from . import viewer_page

    p = sub.add_parser("viewer-page", help="Rerun's web viewer and its gRPC proxy, the page kept off the internet",
                       description=viewer_page.__doc__.splitlines()[0])
    viewer_page.build_parser(p)
    p.set_defaults(func=lambda a: viewer_page.main(args=a))

    from skyherd.deploy.supervisor import DEFAULT_PORT, DEFAULT_RUN_DIR

    def stack_args(p, scenario: bool = True) -> None:
        if scenario:
            p.add_argument("scenario", nargs="?", default="fig5", help="built-in name or .toml path (default fig5)")
        p.add_argument("--run-dir", default=DEFAULT_RUN_DIR, help=f"where config, socket, pid and logs live "
                       f"(default {DEFAULT_RUN_DIR})")

    def link_args(p, verb: str) -> None:
        """Which running stack a command talks to (see _stack_link)."""
        p.add_argument("--site", metavar="SITE.toml", help="a site's stack, through its router over mutual TLS")
        p.add_argument("--as", dest="identity", default=None, metavar="NAME",
                       help=f"with --site: the certificate to {verb} with (default: the site's first operator)")
        stack_args(p, scenario=False)

    def vision_args(p) -> None:
        p.add_argument("--jpeg-rate", type=float, default=None, metavar="HZ",
                       help="camera frames per second sent to telemetry as JPEG, 0 for none (default: the "
                            "scenario's vision.jpeg_rate_hz, 5): the heaviest thing a viewer draws, the lever "
                            "when it lags")
        p.add_argument("--vision", action="store_true",
                       help="the camera renders frames and detects the ArUco markers in them (default: the simulated "
                            "detector, no pixels)")
        p.add_argument("--target", default=None, metavar="FILE.json",
                       help="drive to this target file (`skyherd target ...`) instead of the scenario's")

    def viewer_args(p, live: bool = True) -> None:
        from .telemetry import GRPC_PORT, WEB_PORT

        g = p.add_argument_group("telemetry (Rerun)")
        if live:
            g.add_argument("--viewer", action="store_true", help="start the native Rerun viewer (needs a display)")
            g.add_argument("--web", action="store_true",
                           help="serve the Rerun web viewer on localhost (headless machines): open the URL it prints")
            g.add_argument("--rerun-port", type=int, default=GRPC_PORT, help=f"viewer's gRPC port (default {GRPC_PORT})")
            g.add_argument("--web-port", type=int, default=WEB_PORT, help=f"web viewer's HTTP port (default {WEB_PORT})")
        g.add_argument("--rerun-connect", default=None, metavar="URL",
                       help="stream to a Rerun viewer already running, e.g. rerun+http://127.0.0.1:9876/proxy")
        g.add_argument("--save", default=None, metavar="RUN.rrd", help="record every service into this one file")

    def drone_args(p) -> None:
        g = p.add_mutually_exclusive_group()
        g.add_argument("--no-drone", action="store_true",
                       help="no MAVLink vehicle and adapter: the simulated camera flies the trajectory itself")
        g.add_argument("--mavlink", default=None, metavar="URL",
                       help="fly the real vehicle (or SITL) at this pymavlink URL instead of the simulated one: "
                            "tcp:HOST:PORT, udpin:0.0.0.0:14550, /dev/ttyACM0,921600 (see the README's "
                            "\"Flying a real autopilot\")")
        p.add_argument("--robots", choices=["sim", "ros2"], default="sim",
                       help="sim: the simulated fleet on Zenoh; ros2: the simulated robots as ROS 2 nodes on their "
                            "cmd_vel topics, driven by the ros2 adapter (`make ros2` first; discovery on localhost, "
                            "ROS_DOMAIN_ID from the environment or a private one)")
        p.add_argument("--autopilot", choices=["ardupilot", "px4"], default=None,
                       help="the simulated vehicle imitates this autopilot (default ardupilot); with --mavlink, "
                            "the adapter assumes it instead of reading it from the heartbeat")

    p = sub.add_parser("up", help="start the whole stack under supervisord")
    stack_args(p)
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"router port on 127.0.0.1 (default {DEFAULT_PORT})")
    p.add_argument("--fleet", default="default", help="fleet name (key prefix)")
    p.add_argument("--speed", type=_positive, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--foreground", action="store_true", help="keep supervisord in the foreground (Ctrl-C stops all)")
    drone_args(p)
    vision_args(p)
    viewer_args(p)
    g = p.add_argument_group("several hosts")
    g.add_argument("--site", metavar="SITE.toml", help="a site file (deploy/site.py): start this host's services of it, "
                   "over mutual TLS with their own certificates; the scenario, fleet and port come from the file")
    g.add_argument("--host", metavar="NAME", help="which of the site's hosts this is (with --site)")
    p.set_defaults(func=_cmd_up)
    p = sub.add_parser("status", help="each service's state, health and message rates; exit 0 only if all run")
    stack_args(p, scenario=False)
    p.add_argument("--json", action="store_true")
    p.add_argument("--site", metavar="SITE.toml", help="every host's services of a site, through its router")
    p.add_argument("--as", dest="identity", default=None, metavar="NAME",
                   help="with --site: the certificate to look with (default: the site's first operator)")
    p.set_defaults(func=_cmd_status)
    p = sub.add_parser("down", help="stop the stack; leaves no process behind")
    stack_args(p, scenario=False)
    p.set_defaults(func=_cmd_down)

    p = sub.add_parser("run", help="run the multi-process stack for a while and report")
    p.add_argument("scenario", help="built-in name or .toml path")
    p.add_argument("--duration", type=_seconds, default=30.0, metavar="S", help="wall seconds (default 30)")
    p.add_argument("--speed", type=_positive, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--fleet", default="run", help="fleet name (key prefix)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    drone_args(p)
    vision_args(p)
    viewer_args(p, live=False)
    p.set_defaults(func=_cmd_run)

    from . import ros2_fleet, ros2_robots

    ros = sub.add_parser("ros2", help="real ROS 2 robots (see the README's \"Real robots over ROS 2\")")
    ros_sub = ros.add_subparsers(dest="ros2_command", required=True)
    p = ros_sub.add_parser("robots", help="drive ROS 2 robots: the bridge's commands as Twist on each cmd_vel",
                           description=ros2_robots.__doc__.split("\n\n")[0])
    ros2_robots.build_parser(p)
    p.set_defaults(func=lambda a: ros2_robots.main(argv=a.raw_argv[2:], args=a))
    p = ros_sub.add_parser("fleet", help="the simulated fleet as ROS 2 nodes, one per robot, on their cmd_vel topics",
                           description=ros2_fleet.__doc__.splitlines()[0])
    ros2_fleet.build_parser(p)
    p.set_defaults(func=lambda a: ros2_fleet.main(argv=a.raw_argv[2:], args=a))

    p = sub.add_parser("watch", help="report on any running stack (supervised, hand-started, several hosts) "
                                     "with the figures of `run`")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="the stack's router (default: the run dir's stack, else tcp/127.0.0.1:7447)")
    p.add_argument("--fleet", default=None, help="fleet name (default: the run dir's, else default)")
    p.add_argument("--scenario", default=None, help="what the formation error is measured against "
                   "(default: the run dir's scenario, else fig5)")
    p.add_argument("--target", default=None, metavar="FILE.json", help="...or this target file")
    p.add_argument("--duration", type=_seconds, default=10.0, metavar="S", help="seconds to watch (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    link_args(p, "watch")
    p.set_defaults(func=_cmd_watch)

    p = sub.add_parser("estop", help="engage (or --release) the emergency stop of a fleet")
    from .runtime import add_common_args

    add_common_args(p, scenario=False, telemetry=False)
    p.set_defaults(fleet=None)  # the run dir's stack's, else default
    link_args(p, "stop")
    p.add_argument("--release", action="store_true", help="release instead of engage")
    p.add_argument("--source", default="operator",
                   help="who holds the stop (default operator); a release only lifts that source's stop")
    p.set_defaults(func=_cmd_estop)
    _plain_text(parser)
    return parser


def _plain_text(parser: argparse.ArgumentParser) -> None:
    """Descriptions come from the modules' docstrings: their reST literals (````skyherd x````)
    and roles (``:func:`f```) read as noise in a terminal, so ``--help`` shows them plain."""
    import re

    def plain(text):
        if not text:
            return text
        return re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", re.sub(r"``([^`]+)``", r"\1", text))

    parser.description = plain(parser.description)
    for action in parser._actions:
        action.help = plain(action.help) if isinstance(action.help, str) else action.help
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                choice.help = plain(choice.help)
            for sub in set(action.choices.values()):
                _plain_text(sub)


def main(argv: list[str] | None = None) -> int:
    from skyherd.sim.scenario import ScenarioError

    raw = list(sys.argv[1:] if argv is None else argv)
    headless = raw[:1] == ["simulate"]
    if headless:
        errors: tuple[type[Exception], ...] = (ScenarioError,)
    else:
        from skyherd.deploy.supervisor import StackError

        errors = (ScenarioError, StackError)
    args = build_parser("simulate" if headless else None).parse_args(raw)
    args.raw_argv = raw  # what a service re-executed under another interpreter is given again
    try:
        return args.func(args)
    except errors as exc:
        print(f"skyherd: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:  # Ctrl-C before a service's own handler is installed (waiting for a router)
        print("skyherd: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``skyherd`` console command: :func:`main`, then the process's exit. A finished
    ``simulate`` leaves without the interpreter's teardown: unloading numba's compiled modules
    and scipy took 0.25-0.3 s after a 1000-robot run had printed its figures (4 % of the
    command), and nothing is left to do but free memory the system frees anyway."""
    import os

    code = main()
    if sys.argv[1:2] == ["simulate"] and code == 0:
        import logging

        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except BrokenPipeError:  # the reader left: as main() treats it
                pass
        os._exit(0)
    sys.exit(code)


if __name__ == "__main__":
    entry()
