"""Headless closed-loop simulation: scenario world + simulated detections + controller core.

The loop runs at the controller rate (one camera frame per step) as fast as the CPU allows. The
controller only ever sees detections (image points and marker headings) and the camera height;
the ground truth is used to move the robots and to score the run.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from skyherd.sim.camera import CameraPose, heading_to_image, project
from skyherd.sim.detection import detect, frame_dropped
from skyherd.sim.kinematics import COMPILED_FROM, compiled_sim, step_unicycle
from skyherd.sim.metrics import (Contacts, formation_error_m, omega_sign_flips_per_min, path_lengths_m,
                                 settled_path_m, time_limit_assigned_s, time_limit_s, wheel_infeasible_fraction)
from skyherd.sim.scenario import CameraRig, Scenario, World

from .core.avoidance import AvoidanceParams
from .core.control import Gains
from .core.formation import ControllerParams, DeadlockParams, FormationController, Hold
from .core.safety import KERNEL_MIN_ROBOTS, Limits, SafetyParams, compiled_kernel
from .core.gating import DetectionGate, GateParams
from .core.multicam import MultiCameraController, Responsibility
from .core.viewkeeping import KeepParams, ViewKeeper
from .core.homography import as_complex, as_real, fit_similarity_c, pairwise_homographies, rigid_placement

# Pairwise homographies are recorded (for plots) only up to this many robots: N(N-1)/2 grows fast.
PAIRWISE_RECORD_MAX: int = 20
# A lost frame leaves the robots on their last command until the bridge's watchdog stops them.
WATCHDOG_S: float = 0.2


def gate_params(sc: Scenario) -> GateParams:
    """The outlier gate's parameters: robots move at most the controller's speed limit."""
    return GateParams(enabled=sc.controller.reject_outliers, v_max=sc.controller.v_max_mps,
                      margin_m=sc.controller.gate_margin_m)


def controller_params(sc: Scenario, avoidance: bool | None = None, method: str | None = None) -> ControllerParams:
    """The controller core's parameters from a scenario's [controller], [avoidance] and
    [robots] tables (loaded scenarios have every default derived); ``avoidance`` and
    ``method`` override the scenario's."""
    c, a, r = sc.controller, sc.avoidance, sc.robots
    gains = Gains(c.k_v, c.k_omega, c.v_max_mps, c.omega_max_rps, c.goal_deadband_m)
    enabled = a.enabled if avoidance is None else avoidance
    gyro = AvoidanceParams(enabled, a.influence_m, a.eta, a.k_ca, a.safety_radius_m, a.brake_m, a.stop_margin_m)
    # weight_m = lookahead_m: a turn costs what moving the look-ahead point as far costs (the
    # programme is then the nearest look-ahead velocity).
    safety = SafetyParams(a.safety_radius_m, a.lookahead_m, a.margin_m, a.gamma, a.neighbours, weight_m=a.lookahead_m)
    limits = Limits(c.v_max_mps, c.omega_max_rps, r.wheel_base_m, r.wheel_max_mps)
    return ControllerParams(gains=gains, avoidance=gyro, heading=c.heading, method=method or a.method, safety=safety,
                            deadlock=DeadlockParams(enabled=a.deadlock, distance_priority=a.distance_priority,
                                                    anticipate_s=a.anticipate_s, pass_standing=a.pass_standing,
                                                    pass_horizon_s=a.pass_horizon_s),
                            limits=limits, noise_band=c.noise_band,
                            # the paper's 5 cm and 0.1 m/s at 0.8 m and 1 m/s: a lab robot 0.225 m
                            # from its neighbours never had the room to probe 5 cm
                            motion_min_step_m=a.safety_radius_m / 16.0, probe_speed=0.1 * c.v_max_mps,
                            assignment=sc.target.assignment, goals_in_view=c.goals_in_view, view_margin=c.view_margin)


@dataclass
class Trace:
    """Everything recorded per step (row k is time ``t[k]``, after the step's command)."""

    t: list[float] = field(default_factory=list)
    pose: list[np.ndarray] = field(default_factory=list)  # (N, 3) world
    camera: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, yaw
    image: list[np.ndarray] = field(default_factory=list)  # (N, 2) detections, calibrated
    goals: list[np.ndarray] = field(default_factory=list)  # (N, 2) p^d
    v: list[np.ndarray] = field(default_factory=list)
    omega: list[np.ndarray] = field(default_factory=list)
    hd: list[np.ndarray] = field(default_factory=list)  # (4,) h11 h12 h13 h23 of H^d
    pairwise: list[np.ndarray] = field(default_factory=list)  # (M, 4)
    min_distance: list[float] = field(default_factory=list)
    formation_error: list[float] = field(default_factory=list)
    held: list[int] = field(default_factory=list)  # robots held (not ACTIVE/AT_GOAL/PROBING)
    rejected: list[int] = field(default_factory=list)  # detections the outlier gate dropped
    dropped: list[bool] = field(default_factory=list)  # the frame was lost: last command kept
    # several cameras (empty with one): every camera's pose, who sees whom, who answers for whom
    cameras: list[np.ndarray] = field(default_factory=list)  # (C, 4) x, y, yaw, height
    seen_by: list[np.ndarray] = field(default_factory=list)  # (N, C) bool: detected by camera c
    responsible: list[np.ndarray] = field(default_factory=list)  # (N,) camera answering for it, -1: none


@dataclass
class SimResult:
    scenario: str
    robots: int
    avoidance: bool
    seed: int
    sim_s: float
    wall_s: float  # the whole run: world, placement, loop, metrics (from the caller's start: the CLI's is the process's)
    formation_error_m: float
    converged_s: float | None
    tolerance_m: float
    min_distance_m: float
    safety_radius_m: float
    collisions: int
    path_length_m: list[float]
    trace: Trace
    world: World
    frames_dropped: int = 0
    detections_rejected: int = 0
    limit_s: float | None = None
    method: str = "cbf"
    settled_path_m: float = 0.0  # the most any robot drove in the last 10 s
    omega_flips_per_min: float = 0.0  # the most sign changes of any robot's omega, last 10 s
    infeasible_fraction: float | None = None  # moving commands beyond the wheels (wheel model only)
    deadlocked: bool = False
    tick_ms: float = 0.0  # the controller's mean cost per frame (gate + tick)
    at_goal: int = 0  # robots within the tolerance of the target placed on the final positions
    loop_wall_s: float = 0.0  # the closed loop alone
    cameras: int = 1
    robots_ever_unseen: int = 0  # robots that were, at some frame, outside every camera's view
    handovers: int = 0  # times a robot passed from one camera's answer to another's
    held_unseen_s: float = 0.0  # robot-seconds held because no camera saw them
    heading_error_deg: float | None = None  # headings from motion: 95th percentile off the truth (moving robots)

    @property
    def limit_ratio(self) -> float | None:
        # Undefined when the start already is the formation (a limit of ~0: nothing to compare).
        if self.converged_s is None or not self.limit_s or self.limit_s < 1e-6:
            return None
        return self.converged_s / self.limit_s

    def summary(self) -> dict:
        """The JSON report (``skyherd simulate --json``)."""
        return {"method": self.method,
            "scenario": self.scenario, "robots": self.robots, "avoidance": self.avoidance, "seed": self.seed,
            "formation_error_m": self.formation_error_m, "converged_s": self.converged_s,
            "tolerance_m": self.tolerance_m, "min_distance_m": self.min_distance_m,
            "safety_radius_m": self.safety_radius_m, "collisions": self.collisions,
            "path_length_m": self.path_length_m, "frames_dropped": self.frames_dropped,
            "detections_rejected": self.detections_rejected, "sim_s": self.sim_s, "wall_s": self.wall_s,
            "speedup": self.sim_s / self.wall_s if self.wall_s > 0 else None,
            "loop_wall_s": self.loop_wall_s,
            "loop_speedup": self.sim_s / self.loop_wall_s if self.loop_wall_s > 0 else None,
            "limit_s": self.limit_s, "limit_ratio": self.limit_ratio, "settled_path_m": self.settled_path_m,
            "omega_flips_per_min": self.omega_flips_per_min, "infeasible_fraction": self.infeasible_fraction,
            "deadlocked": self.deadlocked, "tick_ms": self.tick_ms, "at_goal": self.at_goal,
            "cameras": self.cameras, "robots_ever_unseen": self.robots_ever_unseen, "handovers": self.handovers,
            "held_unseen_s": self.held_unseen_s, "heading_error_deg": self.heading_error_deg,
        }


def converged_time(t: np.ndarray, error: np.ndarray, tol: float, hold_s: float = 1.0) -> float | None:
    """First time after which the formation error stays at or below ``tol`` to the end of the
    run, provided that is at least ``hold_s`` before the end; None otherwise. A team still on
    the move that happens to be inside the tolerance in the last frames has not reached the
    formation (an unseen case "converged" at 90.0 s of 90 while driving 32 cm in its last 10 s)."""
    above = np.flatnonzero(~(error <= tol))
    first = 0 if above.size == 0 else above[-1] + 1
    if first >= len(t) or t[-1] - t[first] < hold_s - 1e-9:
        return None
    return float(t[first])


def count_collisions(pose_trace: np.ndarray, radius: float) -> int:
    """Contacts between footprints (discs of ``radius``) over a run of poses (T, N, 3): each
    pair counts once per time it starts to overlap (:class:`~skyherd.sim.metrics.Contacts`)."""
    contacts = Contacts(pose_trace.shape[1], radius)
    for pose in pose_trace:
        contacts.update(pose[:, :2])
    return contacts.onsets


_PROBE = np.array([[0.0, 0.0], [1.0, 0.0]])


def frame_motion(prev: CameraPose, now: CameraPose) -> tuple[complex, complex]:
    """The image motion ``p_now = A p_prev + t`` a planar camera move causes (what a drone's
    reported pose gives the controller): exact from two ground points."""
    A, t, _ = fit_similarity_c(as_complex(project(_PROBE, prev)), as_complex(project(_PROBE, now)))
    return A, t


@contextlib.contextmanager
def _compile_notice(progress: bool, after_s: float = 1.5):
    """On a terminal, say so when loading the compiled kernels takes long: the first run on a
    machine compiles them into numba's cache (10-20 s on 2 cores) before the progress bar."""
    done = threading.Event()
    if progress:
        def notice() -> None:
            if not done.wait(after_s):
                print("simulate: compiling the filter's kernels for this machine (once: they are cached) ...",
                      file=sys.stderr, flush=True)
        threading.Thread(target=notice, daemon=True).start()
    try:
        yield
    finally:
        done.set()


def simulate(sc: Scenario, avoidance: bool | None = None, seed: int | None = None,
             progress: bool = False, record_pairwise: bool = True, method: str | None = None,
             started: float | None = None) -> SimResult:
    """Run ``sc`` closed-loop for its duration; ``avoidance`` and ``method`` override the
    scenario's avoidance switch and method. ``wall_s`` counts everything from ``started`` (a
    ``time.perf_counter()`` the caller took, e.g. before loading the scenario; default: this
    call's start) to the last metric; ``loop_wall_s`` the closed loop alone."""
    t_start = time.perf_counter() if started is None else started
    world = World.from_scenario(sc, seed)
    with _compile_notice(progress):
        if world.n >= KERNEL_MIN_ROBOTS and (kernel := compiled_kernel()) is not None:
            kernel.warm()  # compiled or loaded before the loop, so tick_ms is the tick's
        if world.n >= COMPILED_FROM and (sim_kernels := compiled_sim()) is not None:
            sim_kernels.warm()  # (the progress bar's first steps are then the loop's)
    if len(world.cameras) > 1 or world.cameras[0].spec.trajectory.keep_in_view:
        return simulate_cameras(sc, world, avoidance, seed, progress, method, t_start)
    run_seed = sc.seed if seed is None else seed
    rng = np.random.default_rng(run_seed + 1)
    params = controller_params(sc, avoidance, method)
    ctl = FormationController(world.target_image, world.target_height_m, params)
    dt = 1.0 / sc.controller.rate_hz
    steps = int(round(sc.duration_s / dt))
    pose = world.initial_pose.copy()
    n = world.n
    record_pairwise = record_pairwise and n <= PAIRWISE_RECORD_MAX
    tr = Trace()
    bar = None
    if progress:
        from skyherd.services.progress import progress_bar

        bar = progress_bar(total=steps, unit="step", desc=f"simulate {sc.name}", leave=False, mininterval=0.25)
    t0 = time.perf_counter()
    known_motion = sc.controller.camera_motion == "known"
    gate = DetectionGate(n, gate_params(sc), seed=run_seed)
    prev_cam: CameraPose | None = None
    v, omega = np.zeros(n), np.zeros(n)
    latency = sc.noise.latency_s
    lag_steps = int(round(latency / dt))
    in_flight: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (step it acts at, v, omega)
    since_tick = 0.0  # seconds since the controller last saw a frame
    res = None
    tick_s, ticks = 0.0, 0
    shape = world.target_shape_m
    contacts = Contacts(n, sc.robots.footprint_radius_m)
    view = world.intrinsics.view_box()
    heading_errors = HeadingErrors() if params.heading == "motion" else None
    for k in range(steps):
        t = k * dt
        cam: CameraPose = world.camera_pose(t)
        since_tick += dt
        dropped = frame_dropped(world.noise, rng)
        if dropped:
            if since_tick > WATCHDOG_S + 1e-9:
                v, omega = np.zeros(n), np.zeros(n)
            points = np.full((n, 2), np.nan)
            rejected = 0
        else:
            points, heading = detect(pose, cam, world.intrinsics, world.noise, rng)
            c0 = time.perf_counter()
            g = gate.filter(points, cam.height, since_tick, heading)
            motion = frame_motion(prev_cam, cam) if known_motion and prev_cam is not None else None
            res = ctl.tick(g.points, cam.height, g.heading, since_tick, motion, g.motion, latency_s=latency,
                           view=view, untracked=g.untracked)
            tick_s += time.perf_counter() - c0
            ticks += 1
            if heading_errors is not None:
                heading_errors.add(ctl.heading_estimates, heading_to_image(pose[:, 2], cam), res.v != 0.0)
            if lag_steps:
                in_flight.append((k + lag_steps, res.v, res.omega))
            else:
                v, omega = res.v, res.omega
            prev_cam = cam
            since_tick = 0.0
            rejected = int(g.rejected.sum())
        while in_flight and in_flight[0][0] <= k:
            _, v, omega = in_flight.popleft()
        tr.t.append(t)
        tr.pose.append(pose)
        tr.camera.append((cam.x, cam.y, cam.yaw))
        tr.image.append(points)
        tr.dropped.append(dropped)
        tr.rejected.append(rejected)
        goals = res.goals if res is not None else np.full((n, 2), np.nan)
        tr.goals.append(goals)
        tr.v.append(v)
        tr.omega.append(omega)
        Ad, td = res.desired if res is not None else (complex("nan"), complex("nan"))
        tr.hd.append(np.array([Ad.real, -Ad.imag, td.real, td.imag]))
        if record_pairwise:
            entries, _ = pairwise_homographies(points, as_real(ctl.target_at(cam.height)))
            tr.pairwise.append(entries)
        tr.min_distance.append(contacts.update(pose[:, :2]))
        tr.formation_error.append(formation_error_m(pose[:, :2], shape[ctl.perm]))
        tr.held.append(n if res is None else int(np.count_nonzero(res.status >= Hold.NOT_DETECTED)))
        pose = step_unicycle(pose, v, omega, dt)
        if bar is not None:
            bar.update(1)
            if k % 30 == 0:
                bar.set_postfix(error_m=f"{tr.formation_error[-1]:.3f}", refresh=False)
    loop_wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    return _scored(sc, world, params, tr, pose, ctl.perm, contacts, steps * dt, t_start, loop_wall,
                   tick_s, ticks, run_seed,
                   heading_error_deg=None if heading_errors is None else heading_errors.percentile(95.0))


class HeadingErrors:
    """How far a controller's heading estimates (headings from motion) are off the true image
    headings, over the moving robots of every frame: a histogram in whole degrees (each error
    rounded, so a figure reads up to half a degree low), so a long or large run costs no memory."""

    def __init__(self):
        self.counts = np.zeros(181, dtype=np.int64)

    def add(self, estimate: np.ndarray, truth: np.ndarray, moving: np.ndarray) -> None:
        err = np.abs(np.angle(np.exp(1j * (estimate - truth))))[moving & np.isfinite(estimate) & np.isfinite(truth)]
        self.counts += np.bincount(np.rint(np.degrees(err)).astype(np.int64), minlength=181)[:181]

    def percentile(self, q: float) -> float | None:
        """The smallest whole degree at or under which ``q`` % of the errors lie; None: none seen."""
        total = int(self.counts.sum())
        if total == 0:
            return None
        return float(np.searchsorted(np.cumsum(self.counts), q / 100.0 * total))


def _scored(sc: Scenario, world: World, params: ControllerParams, tr: Trace, pose: np.ndarray, perm: np.ndarray,
            contacts: Contacts, sim_s: float, t_start: float, loop_wall: float, tick_s: float, ticks: int,
            run_seed: int, **extra) -> SimResult:
    """The run's figures from its trace (``pose``: the state after the last step)."""
    shape = world.target_shape_m
    # Final state after the last step.
    tr.t.append(sim_s)
    tr.pose.append(pose)
    tr.min_distance.append(contacts.update(pose[:, :2]))
    tr.formation_error.append(formation_error_m(pose[:, :2], shape[perm]))

    path = path_lengths_m(tr.pose)
    err = np.asarray(tr.formation_error)
    t_arr = np.asarray(tr.t)
    start = world.initial_pose[:, :2]
    v_lim = sc.controller.v_max_mps
    limit = (time_limit_assigned_s(start, shape, v_lim) if params.assignment == "optimal"
             else time_limit_s(start, shape, v_lim))
    conv = converged_time(t_arr, err, sc.metrics.tolerance_m)
    late = t_arr >= t_arr[-1] - 10.0
    deadlocked = conv is None and bool(err[late][0] - err[-1] < 0.1 * sc.metrics.tolerance_m)
    vs, ws = np.asarray(tr.v), np.asarray(tr.omega)
    r = sc.robots
    infeasible = (wheel_infeasible_fraction(vs, ws, r.wheel_base_m, r.wheel_max_mps)
                  if r.wheel_base_m is not None else None)
    at_goal = int(np.count_nonzero(np.hypot(*(rigid_placement(pose[:, :2], shape[perm]) - pose[:, :2]).T)
                                   <= sc.metrics.tolerance_m))
    settled = float(settled_path_m(t_arr, tr.pose).max())
    flips = float(omega_sign_flips_per_min(t_arr[:-1], ws).max())
    return SimResult(
        scenario=sc.name, robots=world.n, avoidance=params.avoidance.enabled, seed=run_seed,
        sim_s=sim_s, wall_s=time.perf_counter() - t_start, loop_wall_s=loop_wall,
        formation_error_m=float(err[-1]),
        converged_s=conv,
        tolerance_m=sc.metrics.tolerance_m, min_distance_m=float(np.min(tr.min_distance)),
        safety_radius_m=sc.avoidance.safety_radius_m,
        collisions=contacts.onsets,
        path_length_m=[round(float(x), 3) for x in path], trace=tr, world=world,
        frames_dropped=int(np.sum(tr.dropped)), detections_rejected=int(np.sum(tr.rejected)),
        limit_s=limit, method=params.method if params.avoidance.enabled else "none",
        settled_path_m=settled, omega_flips_per_min=flips, infeasible_fraction=infeasible,
        deadlocked=deadlocked, tick_ms=1e3 * tick_s / max(ticks, 1), at_goal=at_goal, **extra)


class Flight:
    """A simulated camera drone: its planned path plus what keeping its robots in view added
    (a planar offset and a height), integrated frame by frame."""

    def __init__(self, rig: CameraRig):
        self.rig = rig
        tr = rig.spec.trajectory
        self.keep = ViewKeeper(keep_params(rig)) if tr.keep_in_view else None
        self.box = rig.intrinsics.view_box()

    def pose(self, t: float) -> CameraPose:
        x, y, yaw = self.rig.trajectory.pose(t)
        if self.keep is None:
            return CameraPose(x, y, yaw, self.rig.height_m)
        return CameraPose(x + self.keep.dx, y + self.keep.dy, yaw, self.keep.height)

    def follow(self, points: np.ndarray, yaw: float, dt: float) -> None:
        """Shift and climb for the robots it keeps in view, at calibrated ``points`` (M,) complex."""
        if self.keep is not None:
            self.keep.follow(points, self.box, yaw, dt)


def keep_params(rig: CameraRig) -> KeepParams:
    """A camera's ``keep_in_view`` settings (its trajectory table) as the law's parameters."""
    tr = rig.spec.trajectory
    return KeepParams(margin=tr.view_margin, max_speed=tr.keep_speed_mps,
                      max_height=max(tr.max_height_m or rig.height_m, rig.height_m), nominal_height=rig.height_m)


def in_some_view(pose: np.ndarray, flights: list[Flight], cams: list[CameraPose], margin_px: float) -> np.ndarray:
    """(N, C) mask: robot inside camera c's image (geometry only: no dropout)."""
    cols = []
    for f, cam in zip(flights, cams):
        pix = f.rig.intrinsics.to_pixels(project(pose[:, :2], cam))
        cols.append(f.rig.intrinsics.in_view(pix, margin_px))
    return np.column_stack(cols)


def simulate_cameras(sc: Scenario, world: World, avoidance: bool | None, seed: int | None, progress: bool,
                     method: str | None, t_start: float) -> SimResult:
    """The closed loop with several cameras (or one that keeps its robots in view): every camera
    detects, its own gate filters, :class:`~.core.multicam.MultiCameraController` fuses the
    views and commands every robot some camera sees; robots none sees are held. A camera's lost
    frame only removes its detections from that frame."""
    run_seed = sc.seed if seed is None else seed
    rng = np.random.default_rng(run_seed + 1)
    params = controller_params(sc, avoidance, method)
    flights = [Flight(rig) for rig in world.cameras]
    C, n = len(flights), world.n
    mctl = MultiCameraController(world.target_image, world.target_height_m, params, C,
                                 [f.box for f in flights])
    gates = [DetectionGate(n, gate_params(sc), seed=run_seed + c) for c in range(C)]
    dt = 1.0 / sc.controller.rate_hz
    steps = int(round(sc.duration_s / dt))
    pose = world.initial_pose.copy()
    tr = Trace()
    bar = None
    if progress:
        from skyherd.services.progress import progress_bar

        bar = progress_bar(total=steps, unit="step", desc=f"simulate {sc.name}", leave=False, mininterval=0.25)
    t0 = time.perf_counter()
    v, omega = np.zeros(n), np.zeros(n)
    latency = sc.noise.latency_s
    lag_steps = int(round(latency / dt))
    in_flight: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
    since = np.zeros(C)  # seconds since each camera's last frame
    since_tick = 0.0
    res = None
    tick_s, ticks = 0.0, 0
    contacts = Contacts(n, sc.robots.footprint_radius_m)
    duty = Responsibility(n, [f.box for f in flights])
    m_px = world.noise.margin_px  # where the detector stops seeing
    sensed = [(f.box[0] + m_px / f.rig.intrinsics.fx, f.box[1] - m_px / f.rig.intrinsics.fx,
               f.box[2] + m_px / f.rig.intrinsics.fy, f.box[3] - m_px / f.rig.intrinsics.fy) for f in flights]
    answer, since_drop = None, 0
    ever_unseen = np.zeros(n, dtype=bool)
    held_unseen = 0.0
    for k in range(steps):
        t = k * dt
        cams = [f.pose(t) for f in flights]
        since += dt
        since_tick += dt
        points, heads, motions, untracked, untracked_ids = [], [], [], [], []
        lost = []
        rejected = 0
        for c, (f, cam) in enumerate(zip(flights, cams)):
            if frame_dropped(world.noise, rng):
                lost.append(True)
                points.append(np.full((n, 2), np.nan))
                heads.append(None)
                motions.append(None)
                untracked.append(None)
                untracked_ids.append(None)
                continue
            lost.append(False)
            p, h = detect(pose, cam, f.rig.intrinsics, world.noise, rng)
            g = gates[c].filter(p, cam.height, float(since[c]), h, sensed[c])
            since[c] = 0.0
            rejected += int(g.rejected.sum())
            points.append(g.points)
            heads.append(g.heading)
            motions.append(g.motion)
            untracked.append(g.untracked)
            untracked_ids.append(g.untracked_ids)
        dropped = all(lost)
        if dropped:
            since_drop += 1
            if since_tick > WATCHDOG_S + 1e-9:
                v, omega = np.zeros(n), np.zeros(n)
        else:
            c0 = time.perf_counter()
            res = mctl.tick(points, [cam.height for cam in cams], heads, since_tick, motions, latency_s=latency,
                            fresh=[not x for x in lost], untracked=untracked, untracked_ids=untracked_ids)
            tick_s += time.perf_counter() - c0
            ticks += 1
            since_tick = 0.0
            if lag_steps:
                in_flight.append((k + lag_steps, res.v, res.omega))
            else:
                v, omega = res.v, res.omega
            zs = [p.view(np.complex128).reshape(n) for p in points]
            answer = duty.update(zs, dt * (1 + since_drop))
            since_drop = 0
            for c, (f, cam) in enumerate(zip(flights, cams)):
                f.follow(np.where(duty.kept(zs, c), zs[c], np.nan), cam.yaw, dt)
        while in_flight and in_flight[0][0] <= k:
            _, v, omega = in_flight.popleft()
        visible = in_some_view(pose, flights, cams, world.noise.margin_px)
        out = ~visible.any(axis=1)
        ever_unseen |= out
        held_unseen += float(np.count_nonzero(out)) * dt
        tr.t.append(t)
        tr.pose.append(pose)
        tr.camera.append((cams[0].x, cams[0].y, cams[0].yaw))
        tr.cameras.append(np.array([[cm.x, cm.y, cm.yaw, cm.height] for cm in cams]))
        tr.image.append(points[0])
        tr.dropped.append(dropped)
        tr.rejected.append(rejected)
        tr.goals.append(as_real(res.goals[0]) if res is not None else np.full((n, 2), np.nan))
        tr.v.append(v)
        tr.omega.append(omega)
        main = res.results.get(mctl.main) if res is not None else None
        Ad, td = main.desired if main is not None else (complex("nan"), complex("nan"))
        tr.hd.append(np.array([Ad.real, -Ad.imag, td.real, td.imag]))
        tr.seen_by.append(visible)
        tr.responsible.append(answer.copy() if answer is not None else np.full(n, -1))
        tr.min_distance.append(contacts.update(pose[:, :2]))
        perm = mctl.perm()
        tr.formation_error.append(formation_error_m(pose[:, :2], world.target_shape_m[perm]))
        tr.held.append(n if res is None else int(np.count_nonzero(res.status >= Hold.NOT_DETECTED)))
        pose = step_unicycle(pose, v, omega, dt)
        if bar is not None:
            bar.update(1)
            if k % 30 == 0:
                bar.set_postfix(error_m=f"{tr.formation_error[-1]:.3f}", unseen=int(np.count_nonzero(out)),
                                refresh=False)
    loop_wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    return _scored(sc, world, params, tr, pose, mctl.perm(), contacts, steps * dt, t_start, loop_wall, tick_s,
                   ticks, run_seed, cameras=C, robots_ever_unseen=int(np.count_nonzero(ever_unseen)),
                   handovers=duty.handovers, held_unseen_s=held_unseen)
