"""Scenario files: TOML, validated on load, with errors that name the file, the key and what
was expected. The format is documented in the README ("Scenario files"); the built-in ones
live in ``skyherd/sim/scenarios/*.toml``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from .camera import CameraPose, Intrinsics, project
from .detection import DetectionNoise
from .kinematics import closest_pair
from .trajectory import Trajectory

Pos = Annotated[float, msgspec.Meta(gt=0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0)]
Prob = Annotated[float, msgspec.Meta(ge=0, lt=1)]
XY = tuple[float, float]


class _Spec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class CameraSpec(_Spec):
    height_m: Pos = 20.0
    width_px: Annotated[int, msgspec.Meta(ge=16)] = 1280
    height_px: Annotated[int, msgspec.Meta(ge=16)] = 720
    fx: Pos = 900.0
    fy: Pos = 900.0
    cx: float | None = None
    cy: float | None = None


class TrajectorySpec(_Spec):
    kind: Literal["static", "circle", "spiral", "waypoints"] = "static"
    center: XY = (0.0, 0.0)
    radius_m: NonNeg = 0.0
    radius_end_m: NonNeg = 0.0
    speed_mps: NonNeg = 0.0
    phase_deg: float = 0.0
    clockwise: bool = False
    waypoints: list[XY] = []
    loop: bool = True
    yaw_deg: float = 0.0
    yaw_rate_dps: float = 0.0
    yaw_follows_path: bool = False
    # Where a real vehicle flies it (the MAVLink adapter; see the README's "Flying a real
    # autopilot"): "takeoff" puts the trajectory's start where the drone took off, "home" uses
    # the autopilot's local frame (EKF origin) as the world, [x, y] puts the world's origin at
    # those local metres (x east, y north). The simulated stack always flies "home".
    origin: Literal["takeoff", "home"] | XY = "takeoff"
    transit_speed_mps: Pos = 2.0  # from wherever the drone is to the trajectory's start
    # The drone shifts its path (and climbs, up to max_height_m) so that the robots it is
    # responsible for stay inside its image, view_margin of the shorter side in (see
    # services/core/viewkeeping.py); without it robots leaving every view are held.
    keep_in_view: bool = False
    view_margin: Annotated[float, msgspec.Meta(ge=0.0, le=0.4)] = 0.1
    max_height_m: Pos | None = None  # None: the camera's height (no climbing)
    keep_speed_mps: Pos = 1.5  # the fastest the correction moves the drone


class CameraRigSpec(CameraSpec):
    """One of several flying cameras (``[[cameras]]``): its lens, height, path and vehicle."""

    name: str | None = None  # default cam0, cam1, ... (a key chunk: letters, digits, _ and -)
    trajectory: TrajectorySpec = msgspec.field(default_factory=TrajectorySpec)
    mavlink: str | None = None  # a real vehicle's pymavlink URL (default: a simulated one)


class RandomPlacement(_Spec):
    count: Annotated[int, msgspec.Meta(ge=1)]
    center: XY = (0.0, 0.0)
    size_m: tuple[Pos, Pos] = (10.0, 10.0)
    min_separation_m: Pos = 1.0


# Robot models a scenario can name (``robots.preset``): their simulator's constants.
# GRITSBot (Robotarium): wheel radius 0.016 m, base 0.11 m, 0.2 m/s, 2 (r/D)(v_max/r) rad/s.
PRESETS: dict[str, dict[str, float]] = {
    "gritsbot": {"footprint_radius_m": 0.055, "wheel_base_m": 0.11, "wheel_max_mps": 0.2,
                 "v_max_mps": 0.2, "omega_max_rps": 2 * 0.2 / 0.11},
}


class RobotsSpec(_Spec):
    poses: list[tuple[float, float, float]] | None = None  # x, y (m), heading (deg)
    random: RandomPlacement | None = None
    preset: Literal["gritsbot"] | None = None
    footprint_radius_m: Pos | None = None  # default 0.25, or the preset's
    wheel_base_m: Pos | None = None  # a differential drive: |v| + |omega| base/2 <= wheel_max
    wheel_max_mps: Pos | None = None


class TargetCameraSpec(_Spec):
    x: float = 0.0
    y: float = 0.0
    yaw_deg: float = 0.0
    height_m: Pos = 20.0


class TargetSpec(_Spec):
    world_points: list[XY] | None = None
    camera: TargetCameraSpec | None = None
    image_points_px: list[XY] | None = None
    height_m: Pos | None = None
    assignment: Literal["fixed", "optimal"] = "fixed"


# Every ``None`` below is derived on load from what the user states (safety radius, speed
# limits, footprint, rate): see :func:`derive_defaults` and the README's "Scenario files".
class ControllerSpec(_Spec):
    k_v: Pos | None = None
    k_omega: Pos | None = None
    v_max_mps: Pos | None = None
    omega_max_rps: Pos | None = None
    goal_deadband_m: NonNeg | None = None
    heading: Literal["measured", "motion"] = "measured"
    camera_motion: Literal["unknown", "known"] = "unknown"
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 30.0
    reject_outliers: bool = True
    gate_margin_m: Pos | None = None  # the outlier gate's allowance on top of v_max dt
    noise_band: NonNeg = 3.0  # goal dead-band >= this many times the measured position noise
    goals_in_view: bool = True  # translate the formation's placement so every goal is inside the image...
    view_margin: Annotated[float, msgspec.Meta(ge=0.0, le=0.25)] = 0.03  # ...this share of its shorter side in


class AvoidanceSpec(_Spec):
    enabled: bool = True
    method: Literal["cbf", "gyroscopic"] = "cbf"
    safety_radius_m: Pos = 0.8
    # cbf: barrier-certificate filter (see services/core/safety.py)
    lookahead_m: Pos | None = None
    margin_m: NonNeg | None = None
    gamma: Pos = 3.0
    neighbours: Annotated[int, msgspec.Meta(ge=1, le=16)] = 6
    deadlock: bool = True  # detour right when the filter holds a robot
    distance_priority: NonNeg = 2.0  # cbf: right of way grows with the way left, to this power (0: off)
    anticipate_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 2.0  # cbf: turn clear of oncoming robots this far ahead (0: off; needs deadlock)
    pass_standing: bool = True  # cbf: aim past robots standing in the way on a tangent (needs deadlock)...
    pass_horizon_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 1.0  # ...those within this many s at v_max, beyond the barrier radius
    # gyroscopic: eqs. (14)-(16) with the brake
    influence_m: Pos | None = None
    eta: Pos | None = None
    k_ca: Pos | None = None
    brake_m: Pos | None = None
    stop_margin_m: NonNeg | None = None


class NoiseSpec(_Spec):
    pixel_std: NonNeg = 0.0
    heading_std_deg: NonNeg = 0.0
    dropout: Prob = 0.0
    outlier: Prob = 0.0
    swap: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.0
    margin_px: NonNeg = 10.0
    frame_drop: Prob = 0.0
    latency_s: NonNeg = 0.0  # from a frame's exposure until its commands act on the robots



class VisionSpec(_Spec):
    """The pixel pipeline (``skyherd camera --source render``): markers, image faults, search."""

    dictionary: str = "DICT_4X4_250"
    # Side of the black square (a white margin of one cell goes round it); default
    # min(0.5, footprint / 0.6, safety radius / 1.5): 0.5 m on the paper's robots, sized to the
    # robot on smaller ones (a GRITSBot's 0.092 m), never so wide that two robots at the safety
    # radius have overlapping markers.
    marker_size_m: Pos | None = None
    blur_px: NonNeg = 0.0
    noise_std: NonNeg = 0.0
    lighting: Annotated[float, msgspec.Meta(ge=0, le=0.9)] = 0.0
    occluders: Annotated[int, msgspec.Meta(ge=0)] = 0
    occluder_m: Pos = 1.0
    roi: bool = True  # search windows round predicted positions, full frame as fallback
    jpeg_rate_hz: NonNeg = 5.0  # telemetry frames per second (0: none)


class MetricsSpec(_Spec):
    tolerance_m: Pos | None = None  # default safety_radius_m / 8 (0.1 m at 0.8 m)


class Scenario(_Spec, kw_only=True):
    name: str
    description: str = ""
    duration_s: Pos = 40.0
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    camera: CameraSpec = msgspec.field(default_factory=CameraSpec)
    trajectory: TrajectorySpec = msgspec.field(default_factory=TrajectorySpec)
    # Several cameras: a [[cameras]] array instead of [camera] + [trajectory]; [camera] +
    # [trajectory] then mirror its first entry, so single-camera code reads them unchanged.
    # camera_specs() gives the list either way.
    cameras: list[CameraRigSpec] | None = None
    robots: RobotsSpec
    target: TargetSpec
    controller: ControllerSpec = msgspec.field(default_factory=ControllerSpec)
    avoidance: AvoidanceSpec = msgspec.field(default_factory=AvoidanceSpec)
    noise: NoiseSpec = msgspec.field(default_factory=NoiseSpec)
    vision: VisionSpec = msgspec.field(default_factory=VisionSpec)
    metrics: MetricsSpec = msgspec.field(default_factory=MetricsSpec)
    # Real robots over ROS 2: the topic map of ``skyherd ros2 robots`` (checked there, see
    # services/ros2_robots.py): topic template, type, frame_id, [ros2.robots.<id>] entries.
    ros2: dict | None = None


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the key."""


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with the package."""
    root = resources.files("skyherd.sim.scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, a case of the formation suite (``suite:swap8/paper``,
    see :func:`skyherd.sim.suite.from_label`), or a TOML file by path; raise :class:`ScenarioError`."""
    if isinstance(name_or_path, str) and name_or_path.startswith("scale:"):
        from .scale import scale_scenario

        count = name_or_path[len("scale:"):]
        if not count.isdigit():
            raise ScenarioError(f"{name_or_path}: expected scale:N, N a whole number of robots (e.g. scale:1000)")
        try:
            return scale_scenario(int(count))
        except ValueError as exc:
            raise ScenarioError(f"{name_or_path}: {exc} (scale:N, N robots)") from None
    if isinstance(name_or_path, str) and name_or_path.startswith("suite:"):
        from .suite import from_label

        try:
            return from_label(name_or_path[len("suite:"):])
        except KeyError as exc:
            raise ScenarioError(exc.args[0]) from None
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        root = resources.files("skyherd.sim.scenarios")
        candidate = root / f"{name_or_path}.toml"
        if not candidate.is_file():
            raise ScenarioError(f"no scenario {str(name_or_path)!r}: not a file, and the built-in ones are "
                                f"{', '.join(builtin_names())}")
        return parse(candidate.read_bytes(), f"{name_or_path}.toml (built-in)")
    if path.is_dir():
        raise ScenarioError(f"{path}: a directory, not a scenario file (give the .toml inside it)")
    if not path.is_file():
        raise ScenarioError(f"{path}: no such scenario file")
    return parse(path.read_bytes(), str(path))


def parse(data: bytes, source: str) -> Scenario:
    """Decode and validate TOML bytes; ``source`` names the file in errors."""
    try:
        sc = msgspec.toml.decode(data, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{source}: {_explain(str(exc))}") from None
    except msgspec.DecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    _check_finite(sc, source)
    sc = derive_defaults(sc)
    _check(sc, source)
    return sc


def derive_defaults(sc: Scenario) -> Scenario:
    """Fill every unset knob from what the scenario states: the safety radius ``s``, the speed
    limits, the frame rate. At ``s = 0.8 m``, 1 m/s these are the paper-scale values the
    built-in scenarios always had (influence 2 m, dead-band 2 cm, tolerance 0.1 m)."""
    rep = msgspec.structs.replace
    sc_in = sc
    r, c, a, m = sc.robots, sc.controller, sc.avoidance, sc.metrics
    pre = PRESETS.get(r.preset or "", {})
    r = rep(r, footprint_radius_m=r.footprint_radius_m or pre.get("footprint_radius_m", 0.25),
            wheel_base_m=r.wheel_base_m or pre.get("wheel_base_m"),
            wheel_max_mps=r.wheel_max_mps or pre.get("wheel_max_mps"))
    s = a.safety_radius_m
    v_max = c.v_max_mps or pre.get("v_max_mps", 1.0)
    if r.wheel_max_mps is not None:
        v_max = min(v_max, r.wheel_max_mps)
    # The turn rate: as given, else what the wheels allow (a differential drive turns on the spot
    # at 2 wheel_max / base), else 3 rad/s. The wheels bound a given rate too. (Left at 3 rad/s
    # with wheels stated, a GRITSBot scaled x5 turned slower than the wheels allow and took
    # 1.55x its limit where the GRITSBot took 1.38x.)
    wheel_turn = (2.0 * r.wheel_max_mps / r.wheel_base_m
                  if r.wheel_max_mps is not None and r.wheel_base_m is not None else None)
    omega_max = c.omega_max_rps or pre.get("omega_max_rps") or wheel_turn or 3.0
    if wheel_turn is not None:
        omega_max = min(omega_max, wheel_turn)
    # Gains: turn at full rate from ~1 rad off; k_v = 0.8 k_omega keeps k_omega > k_v (see
    # services/core/control.py) with the fastest approach that allows.
    k_omega = c.k_omega or min(omega_max, 4.0)
    k_v = c.k_v or 0.8 * k_omega
    c = rep(c, k_v=k_v, k_omega=k_omega, v_max_mps=v_max, omega_max_rps=omega_max,
            goal_deadband_m=c.goal_deadband_m if c.goal_deadband_m is not None else s / 40.0,
            gate_margin_m=c.gate_margin_m or 0.3125 * s)
    k = s / 0.8  # the paper's design, scaled to this safety radius
    a = rep(a, lookahead_m=a.lookahead_m or 0.1 * s,
            margin_m=a.margin_m if a.margin_m is not None else max(v_max / c.rate_hz, 0.05 * s),
            influence_m=a.influence_m or 2.5 * s, eta=a.eta or k * k, k_ca=a.k_ca or 4.0,
            stop_margin_m=a.stop_margin_m if a.stop_margin_m is not None else 0.125 * s)
    m = rep(m, tolerance_m=m.tolerance_m or s / 8.0)
    vis = rep(sc.vision, marker_size_m=sc.vision.marker_size_m or min(MARKER_MAX_M, r.footprint_radius_m / 0.6, s / 1.5))
    sc = rep(sc, robots=r, controller=c, avoidance=a, metrics=m, vision=vis, **_cameras_filled(sc))
    return _barrier_fitted(sc, sc_given=sc_in)


# The marker side a scenario gets when it gives none and its robots are large enough (the paper's).
MARKER_MAX_M = 0.5

# The share of the target's closest goal distance the barrier radius may take when it is fitted.
FIT_SHARE = 0.98


def _barrier_fitted(sc: Scenario, sc_given: Scenario) -> Scenario:
    """cbf: the barrier keeps look-ahead points ``D = s + 2 l + margin`` apart, so two goals
    closer than D cannot both be held -- a formation at 1.1 safety radii was never reached, and
    robots placed in it were driven out of it. Where the file leaves ``lookahead_m`` or
    ``margin_m`` to be derived, they shrink (margin to at most half the slack) until D is 98 %
    of the closest goal distance; set ones are kept (``_check`` then says what cannot work).

    Two robots arriving face to face have their look-ahead points ``2 l`` nearer than their
    centres, so their goals must also hold ``D + 2 l``: two columns of ten 0.189 m apart at
    s = 0.15 (D fitted to 0.185, l 14 mm) stopped 8 mm short of their goals and swung forwards
    and backwards there for good. Where ``D + 2 l`` exceeds the closest goal distance the
    derived look-ahead shrinks until it is 98 % of it."""
    a, given = sc.avoidance, sc_given.avoidance
    if given.lookahead_m is not None and given.margin_m is not None:
        return sc  # (any method: `simulate --method cbf` runs a gyroscopic file with the filter)
    try:
        d_min = closest_pair(target_shape_m(sc))[0]
    except Exception:  # an incomplete target: _check names what is wrong with it
        return sc
    s = a.safety_radius_m
    slack = FIT_SHARE * d_min - s
    l, m = a.lookahead_m, a.margin_m
    d_fits = s + 2.0 * l + m <= FIT_SHARE * d_min  # D between the goals...
    if (d_fits and s + 4.0 * l + m <= d_min) or slack <= 0.0:  # ...and D + 2 l
        return sc
    margin = m if given.margin_m is not None or d_fits else min(m, 0.5 * slack)
    lookahead = l if given.lookahead_m is not None else min(l, 0.5 * (slack - margin))
    if given.lookahead_m is None and s + 4.0 * lookahead + margin > d_min:  # face to face at their goals
        lookahead = min(lookahead, 0.25 * (slack - margin))
    if not lookahead > 0.0:
        return sc
    return msgspec.structs.replace(sc, avoidance=msgspec.structs.replace(a, lookahead_m=lookahead, margin_m=margin))


_LENS = tuple(CameraSpec.__struct_fields__)


def _cameras_filled(sc: Scenario) -> dict:
    """A [[cameras]] array named (cam0, cam1, ... where unnamed), ``camera`` + ``trajectory``
    its first entry. Without one, ``cameras`` stays None: [camera] + [trajectory] are the one
    camera (and code may change them after load), see :func:`camera_specs`. Both forms given
    and different: _check names the clash."""
    if not sc.cameras:
        return {}
    rep = msgspec.structs.replace
    rigs = [rep(r, name=r.name or f"cam{i}") for i, r in enumerate(sc.cameras)]
    first = rigs[0]
    camera = CameraSpec(**{f: getattr(first, f) for f in _LENS})
    if (sc.camera != CameraSpec() and sc.camera != camera) or (sc.trajectory != TrajectorySpec()
                                                               and sc.trajectory != first.trajectory):
        return {"cameras": rigs}
    return {"cameras": rigs, "camera": camera, "trajectory": first.trajectory}


def camera_specs(sc: Scenario) -> list[CameraRigSpec]:
    """Every camera of a scenario, each with its lens, its path and its name; one from
    [camera] + [trajectory] when there is no [[cameras]] array."""
    if sc.cameras:
        return list(sc.cameras)
    return [CameraRigSpec(**{f: getattr(sc.camera, f) for f in _LENS}, name="cam0", trajectory=sc.trajectory)]


def from_dict(data: dict, source: str) -> Scenario:
    """A scenario from the same tables a TOML file holds, validated exactly as a file is."""
    try:
        sc = msgspec.convert(data, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{source}: {_explain(str(exc))}") from None
    _check_finite(sc, source)
    sc = derive_defaults(sc)
    _check(sc, source)
    return sc


def revalidate(sc: Scenario, source: str) -> Scenario:
    """Validate a scenario changed in code (command-line overrides) exactly as a file would be."""
    _check_finite(sc, source)  # before JSON, which would turn a NaN into null
    try:
        sc = msgspec.json.decode(msgspec.json.encode(sc), type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{source}: {_explain(str(exc))}") from None
    sc = derive_defaults(sc)
    _check(sc, source)
    return sc


def _check_finite(value, source: str, path: str = "") -> None:
    """Every number a scenario gives is finite: TOML spells ``nan`` and ``inf``, and a NaN
    start heading ran with NaN distances in its report (no breach could show), an infinite
    duration crashed the run, infinite pixel noise ran for ever without converging."""
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ScenarioError(f"{source}: key `{path}`: expected a finite number, got {value}")
    elif isinstance(value, msgspec.Struct):
        for f in value.__struct_fields__:
            _check_finite(getattr(value, f), source, f"{path}.{f}" if path else f)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_finite(v, source, f"{path}[{i}]")
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, source, f"{path}.{k}" if path else str(k))


def _explain(msg: str) -> str:
    """msgspec's 'Expected `float` > 0.0 - at `$.camera.height_m`' -> 'key camera.height_m: ...'."""
    m = re.match(r"(?P<what>.*) - at `\$\.?(?P<path>[^`]*)`$", msg)
    what, path = (m["what"], m["path"]) if m else (msg, "")
    unknown = re.match(r"Object contains unknown field `(?P<key>[^`]+)`", what)
    if unknown:
        key = f"{path}.{unknown['key']}" if path else unknown["key"]
        allowed = _fields_at(path)
        return f"unknown key `{key}`" + (f" (expected one of: {', '.join(allowed)})" if allowed else "")
    missing = re.match(r"Object missing required field `(?P<key>[^`]+)`", what)
    if missing:
        key = f"{path}.{missing['key']}" if path else missing["key"]
        return f"missing required key `{key}`"
    if not path:
        return what
    if what.startswith("Invalid enum value"):
        allowed = _choices_at(path)
        if allowed:
            what += f" (expected one of: {', '.join(map(repr, allowed))})"
    return f"key `{path}`: {what.replace('Expected', 'expected')}"


def _table_at(parts) -> type | None:
    """The :class:`Scenario` table (a Struct type) at the dotted key ``parts``; None if none."""
    t: type = Scenario
    for part in parts:
        field = {f.name: f for f in msgspec.structs.fields(t)}.get(part)
        tables = [c for c in getattr(field.type, "__args__", (field.type,)) if isinstance(c, type)
                  and issubclass(c, msgspec.Struct)] if field else []
        if not tables:
            return None
        t = tables[0]
    return t


def _choices_at(path: str) -> list:
    """The values a Literal key at a dotted path of :class:`Scenario` allows (for error messages)."""
    import typing

    parent, _, name = re.sub(r"\[\d+\]", "", path).rpartition(".")
    t = _table_at(filter(None, parent.split(".")))
    field = {f.name: f for f in msgspec.structs.fields(t)}.get(name) if t is not None else None
    if field is None:
        return []
    return [v for c in (field.type, *getattr(field.type, "__args__", ())) if typing.get_origin(c) is typing.Literal
            for v in typing.get_args(c)]


def _fields_at(path: str) -> list[str]:
    """Field names of the table at a dotted path of :class:`Scenario` (for error messages)."""
    t = _table_at(filter(None, re.sub(r"\[\d+\]", "", path).split(".")))
    return list(t.__struct_fields__) if t is not None else []


def _check(sc: Scenario, src: str) -> None:
    """Cross-field rules a type cannot express."""

    def fail(key: str, why: str) -> None:
        raise ScenarioError(f"{src}: key `{key}`: {why}")

    if sc.cameras is not None and not sc.cameras:
        fail("cameras", "give at least one camera")
    cams = camera_specs(sc)
    first = cams[0]
    if sc.camera != CameraSpec(**{f: getattr(first, f) for f in _LENS}) or sc.trajectory != first.trajectory:
        fail("cameras", "give either [camera] + [trajectory] (one camera) or [[cameras]] (each with its own "
                        "[cameras.trajectory]), not both")
    names = [r.name for r in cams]
    for i, name in enumerate(names):
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", name or ""):
            fail(f"cameras[{i}].name", f"must be letters, digits, '_' or '-' (it becomes a key chunk), got {name!r}")
        if names.index(name) != i:
            fail(f"cameras[{i}].name", f"{name!r} is used twice; every camera needs its own name")
    c = sc.controller
    if not c.k_omega > c.k_v:
        fail("controller.k_omega", f"must exceed controller.k_v ({c.k_v}) for convergence from every heading, got {c.k_omega}")
    r = sc.robots
    if (r.poses is None) == (r.random is None):
        fail("robots", "give exactly one of `poses` (list of [x, y, heading_deg]) or `random` (a table)")
    if r.poses is not None and len(r.poses) < 2:
        fail("robots.poses", f"a formation needs at least 2 robots, got {len(r.poses)}")
    n = len(r.poses) if r.poses is not None else r.random.count
    t = sc.target
    if t.world_points is not None:
        if t.image_points_px is not None:
            fail("target", "give either `world_points` (+ `camera`) or `image_points_px` (+ `height_m`), not both")
        if t.camera is None:
            fail("target.camera", "`world_points` need the pose they were photographed from: a [target.camera] table")
        pts = t.world_points
        key = "target.world_points"
    elif t.image_points_px is not None:
        if t.height_m is None:
            fail("target.height_m", "`image_points_px` need the camera height the image was taken at")
        pts = t.image_points_px
        key = "target.image_points_px"
    else:
        fail("target", "give `world_points` (+ a [target.camera] table) or `image_points_px` (+ `height_m`)")
    if len(pts) != n:
        fail(key, f"has {len(pts)} points but there are {n} robots (one target point per robot, in id order)")
    a = sc.avoidance
    if not a.influence_m > a.safety_radius_m:
        fail("avoidance.influence_m", f"must exceed avoidance.safety_radius_m ({a.safety_radius_m}), got {a.influence_m}")
    if a.brake_m is not None and not a.safety_radius_m + a.stop_margin_m < a.brake_m <= a.influence_m:
        fail("avoidance.brake_m", f"must lie between safety_radius_m + stop_margin_m "
                                  f"({a.safety_radius_m + a.stop_margin_m}) and influence_m ({a.influence_m}), got {a.brake_m}")
    if (r.wheel_base_m is None) != (r.wheel_max_mps is None):
        fail("robots.wheel_base_m", "a differential-drive model needs both wheel_base_m and wheel_max_mps")
    if a.gamma / c.rate_hz >= 0.5:
        fail("avoidance.gamma", f"gamma / controller.rate_hz must stay below 0.5 for the barrier to hold between "
                                f"frames, got {a.gamma} at {c.rate_hz} Hz")
    v = sc.vision
    size = aruco_dictionary_size(v.dictionary)
    if v.dictionary == "none":
        pass  # no markers: detections are projected (simulate, --source projection) -- no pixels
    elif size is None:
        fail("vision.dictionary", f"unknown ArUco dictionary {v.dictionary!r}; e.g. DICT_4X4_50, DICT_4X4_250, "
                                  f"DICT_5X5_1000, DICT_APRILTAG_36h11")
    elif size < n:
        fail("vision.dictionary", f"{v.dictionary} has {size} ids but there are {n} robots; pick a larger one "
                                  f"(or \"none\" for a fleet only ever simulated without pixels)")
    if v.dictionary != "none" and v.marker_size_m * math.sqrt(2.0) > a.safety_radius_m:
        # Turned 45 degrees a marker spans its diagonal: two robots at the safety radius would
        # have their markers run into each other, and the detector finds neither (a 0.5 m
        # marker on lab robots 0.15 m apart: 1 of 12 found, the rest held or driven blind).
        fail("vision.marker_size_m", f"a {v.marker_size_m:g} m marker spans {v.marker_size_m * math.sqrt(2.0):.3g} m "
                                     f"turned 45 degrees, more than the safety radius {a.safety_radius_m:g} m: "
                                     f"neighbours' markers would overlap; at most "
                                     f"{a.safety_radius_m / math.sqrt(2.0):.3g} m (unset, it is sized to the robots)")
    for i, rig in enumerate(cams):
        at = "trajectory" if len(cams) == 1 else f"cameras[{i}].trajectory"
        tr = rig.trajectory
        if tr.kind in ("circle", "spiral") and not tr.radius_m > 0:
            fail(f"{at}.radius_m", f"a {tr.kind} needs radius_m > 0")
        if tr.kind == "spiral" and not tr.radius_end_m > 0:
            fail(f"{at}.radius_end_m", "a spiral needs radius_end_m > 0")
        if tr.kind == "waypoints" and not tr.waypoints:
            fail(f"{at}.waypoints", "a waypoints trajectory needs at least one waypoint")
        if tr.max_height_m is not None and tr.max_height_m < rig.height_m:
            fail(f"{at}.max_height_m", f"must be at least the camera's height_m ({rig.height_m}), got {tr.max_height_m}")
    # Everything must start in view (of some camera), or the formation cannot be seen at all.
    try:
        world = World.from_scenario(sc)
    except ScenarioError as exc:
        raise ScenarioError(f"{src}: {exc}") from None
    seen = np.zeros(world.n, dtype=bool)
    for rig in world.cameras:
        pix = rig.intrinsics.to_pixels(project(world.initial_pose[:, :2], rig.pose(0.0)))
        seen |= rig.intrinsics.in_view(pix)
    if not seen.all():
        one = len(world.cameras) == 1
        where = (f"camera at {world.camera_pose(0.0)}" if one
                 else "cameras at " + ", ".join(f"{r.name} {r.pose(0.0)}" for r in world.cameras))
        fail("robots", f"robot(s) {np.flatnonzero(~seen).tolist()} start outside "
                       f"{'the camera' if one else 'every camera'}'s view at t = 0 ({where}); move them or raise "
                       f"camera.height_m")
    tgt_pix = world.intrinsics.to_pixels(world.target_image)
    if not world.intrinsics.in_view(tgt_pix).all():
        fail(key, "some target points fall outside the target image")
    # Geometry that no controller can satisfy: say so now, not after a run that never converges.
    # (Avoidance off keeps no safety radius: then these rules do not apply.)
    s_m, fp = a.safety_radius_m, r.footprint_radius_m
    if a.enabled and s_m < 2.0 * fp:
        fail("avoidance.safety_radius_m", f"must be at least twice robots.footprint_radius_m ({fp}; 0.25 unless set "
                                          f"or given by a preset): robots kept {s_m} m apart, centre to centre, would "
                                          "still overlap; set a smaller robots.footprint_radius_m")
    d, i, j = closest_pair(world.target_shape_m)
    if a.enabled and d < s_m:
        fail(key, f"robots {i} and {j} are {d:.3g} m apart in the target, closer than avoidance.safety_radius_m "
                  f"({s_m}): no formation keeps both at their goals")
    radius = s_m + 2.0 * a.lookahead_m + a.margin_m
    if a.method == "cbf" and a.enabled and d < radius and d * FIT_SHARE <= s_m:
        # No look-ahead fits at all: the fit (see _barrier_fitted) needs the goals more than s / 0.98 apart.
        fail(key, f"robots {i} and {j} are {d:.3g} m apart in the target: the barrier filter needs goals more than "
                  f"avoidance.safety_radius_m / {FIT_SHARE} = {s_m / FIT_SHARE:.4g} m apart, room for its look-ahead "
                  f"points and margin; spread the target or lower the safety radius")
    if a.method == "cbf" and a.enabled and d < radius:
        fail(key, f"robots {i} and {j} are {d:.3g} m apart in the target, closer than the barrier filter keeps their "
                  f"look-ahead points (safety_radius_m + 2 lookahead_m + margin_m = {radius:.3g} m): lower "
                  f"avoidance.lookahead_m or margin_m (left unset, they are fitted), or spread the target")
    if a.enabled and r.random is not None and r.random.min_separation_m < s_m:
        fail("robots.random.min_separation_m", f"must be at least avoidance.safety_radius_m ({s_m}), got "
                                               f"{r.random.min_separation_m}: a run could begin in breach")
    d, i, j = closest_pair(world.initial_pose[:, :2])
    if a.enabled and d < s_m:
        fail("robots", f"robots {i} and {j} start {d:.3g} m apart, closer than avoidance.safety_radius_m ({s_m}): "
                       "the run would begin in breach; move them apart")


_ARUCO_FIXED: dict[str, int] = {"DICT_ARUCO_ORIGINAL": 1024, "DICT_APRILTAG_16h5": 30, "DICT_APRILTAG_25h9": 35,
                                "DICT_APRILTAG_36h10": 2320, "DICT_APRILTAG_36h11": 587, "DICT_ARUCO_MIP_36h12": 250}


def aruco_dictionary_size(name: str) -> int | None:
    """Ids in OpenCV's predefined dictionary ``name`` (None: no such dictionary), without
    importing OpenCV: every service loads a scenario, and most never look at a pixel."""
    m = re.fullmatch(r"DICT_([4-7])X\1_(50|100|250|1000)", name)
    return int(m[2]) if m else _ARUCO_FIXED.get(name)


def _lens(cam) -> Intrinsics:
    return Intrinsics(cam.width_px, cam.height_px, cam.fx, cam.fy,
                      cam.width_px / 2 if cam.cx is None else cam.cx, cam.height_px / 2 if cam.cy is None else cam.cy)


def _target_image(sc: Scenario, intr: Intrinsics) -> tuple[np.ndarray, float]:
    """The target's calibrated image points and the height the image was taken at."""
    t = sc.target
    if t.world_points is not None:
        tc = t.camera
        return project(np.array(t.world_points, dtype=float), CameraPose(tc.x, tc.y, np.radians(tc.yaw_deg),
                                                                         tc.height_m)), tc.height_m
    return intr.to_calibrated(np.array(t.image_points_px, dtype=float)), float(t.height_m)


def _plan_m(target: np.ndarray, height: float) -> np.ndarray:
    """Calibrated image points taken from ``height`` as metres in the plan frame."""
    return np.column_stack([target[:, 0], -target[:, 1]]) * height


def target_shape_m(sc: Scenario) -> np.ndarray:
    """(N, 2) the target formation in metres, plan frame (as :attr:`World.target_shape_m`)."""
    return _plan_m(*_target_image(sc, _lens(camera_specs(sc)[0])))


@dataclass(frozen=True)
class CameraRig:
    """One flying camera made concrete: its lens, its planned path at its height, and how it
    keeps its robots in view (``spec``: the scenario's entry, trajectory included)."""

    name: str
    intrinsics: Intrinsics
    trajectory: Trajectory
    height_m: float
    spec: CameraRigSpec

    def pose(self, t: float) -> CameraPose:
        x, y, yaw = self.trajectory.pose(t)
        return CameraPose(x, y, yaw, self.height_m)

    @classmethod
    def from_spec(cls, cam: CameraRigSpec, duration_s: float) -> "CameraRig":
        intr = _lens(cam)
        tr = cam.trajectory
        traj = Trajectory(kind=tr.kind, center=tuple(tr.center), radius_m=tr.radius_m, radius_end_m=tr.radius_end_m,
                          duration_s=duration_s, speed_mps=tr.speed_mps, phase_deg=tr.phase_deg,
                          clockwise=tr.clockwise, waypoints=tuple(map(tuple, tr.waypoints)), loop=tr.loop,
                          yaw0_deg=tr.yaw_deg, yaw_rate_dps=tr.yaw_rate_dps, yaw_follows_path=tr.yaw_follows_path)
        return cls(cam.name or "cam0", intr, traj, cam.height_m, cam)


@dataclass(frozen=True)
class World:
    """A scenario made concrete: arrays the simulator and the controller use. ``intrinsics``
    and ``trajectory`` are the first camera's (the only one, in most scenarios)."""

    scenario: Scenario
    intrinsics: Intrinsics
    trajectory: Trajectory
    initial_pose: np.ndarray  # (N, 3) x, y, phi (rad)
    target_image: np.ndarray  # (N, 2) calibrated image points of the target
    target_height_m: float
    target_shape_m: np.ndarray  # (N, 2) the target formation in metres, plan frame (for errors)
    noise: DetectionNoise
    cameras: tuple[CameraRig, ...] = ()

    @property
    def n(self) -> int:
        return self.initial_pose.shape[0]

    def camera_pose(self, t: float) -> CameraPose:
        x, y, yaw = self.trajectory.pose(t)
        return CameraPose(x, y, yaw, self.cameras[0].height_m if self.cameras else self.scenario.camera.height_m)

    @property
    def camera_names(self) -> list[str]:
        return [r.name for r in self.cameras]

    def for_camera(self, name: str | None) -> "World":
        """This world as camera ``name`` sees it: its lens, path and height first (``intrinsics``,
        ``trajectory``, ``camera_pose``). None: the world as it is (its first camera)."""
        if name is None:
            return self
        rig = next((r for r in self.cameras if r.name == name), None)
        if rig is None:
            raise ScenarioError(f"scenario {self.scenario.name}: no camera {name!r}; its cameras: "
                                f"{', '.join(self.camera_names)}")
        import dataclasses

        others = tuple(r for r in self.cameras if r is not rig)
        return dataclasses.replace(self, intrinsics=rig.intrinsics, trajectory=rig.trajectory, cameras=(rig, *others))

    @classmethod
    def from_scenario(cls, sc: Scenario, seed: int | None = None) -> "World":
        rigs = tuple(CameraRig.from_spec(c, sc.duration_s) for c in camera_specs(sc))
        intr, traj = rigs[0].intrinsics, rigs[0].trajectory
        if sc.robots.poses is not None:
            pose = np.array(sc.robots.poses, dtype=float)
            pose[:, 2] = np.radians(pose[:, 2])
        else:
            pose = _placed(sc.robots.random, sc.seed if seed is None else seed)
        target, height = _target_image(sc, intr)
        shape = _plan_m(target, height)
        nz = sc.noise
        noise = DetectionNoise(nz.pixel_std, nz.heading_std_deg, nz.dropout, nz.outlier, nz.swap, nz.margin_px,
                               nz.frame_drop)
        return cls(sc, intr, traj, pose, target, height, shape, noise, rigs)


_PLACEMENTS: dict[tuple[bytes, int], np.ndarray] = {}


def _placed(spec: RandomPlacement, seed: int) -> np.ndarray:
    """:func:`random_placement` with this seed, placed once per process (loading a scenario
    checks it, and the simulator or a service then builds its world from the same one)."""
    key = (msgspec.json.encode(spec), seed)
    if key not in _PLACEMENTS:
        if len(_PLACEMENTS) > 16:
            _PLACEMENTS.clear()
        _PLACEMENTS[key] = random_placement(spec, np.random.default_rng(seed))
    return _PLACEMENTS[key].copy()


def random_placement(spec: RandomPlacement, rng: np.random.Generator, tries: int = 200) -> np.ndarray:
    """``count`` poses uniformly in a ``size_m`` box about ``center``, pairwise at least
    ``min_separation_m`` apart (dart throwing), headings uniform. Raises ScenarioError when the
    box cannot hold them.

    Each dart is checked against the points already placed in its neighbourhood only (a grid
    of cells ``min_separation_m / sqrt 2`` wide holds at most one point each), so placing N
    robots costs O(N), not O(N^2); the darts and their order are those of the plain all-pairs
    check, so a seed gives the same placement as it always did."""
    cx, cy = spec.center
    w, h = spec.size_m
    sep = spec.min_separation_m
    sep2 = sep * sep
    cell = sep / math.sqrt(2.0)
    grid: dict[tuple[int, int], tuple[float, float]] = {}
    pts: list[tuple[float, float]] = []
    for _ in range(spec.count * tries):
        x = cx + (rng.random() - 0.5) * w
        y = cy + (rng.random() - 0.5) * h
        ix, iy = int(math.floor(x / cell)), int(math.floor(y / cell))
        ok = True
        for jx in range(ix - 2, ix + 3):
            for jy in range(iy - 2, iy + 3):
                q = grid.get((jx, jy))
                if q is not None and (x - q[0]) ** 2 + (y - q[1]) ** 2 < sep2:
                    ok = False
                    break
            if not ok:
                break
        if ok:
            grid[(ix, iy)] = (x, y)
            pts.append((x, y))
            if len(pts) == spec.count:
                heading = rng.uniform(-np.pi, np.pi, spec.count)
                return np.column_stack([np.array(pts), heading])
    raise ScenarioError(f"key `robots.random`: could not place {spec.count} robots {spec.min_separation_m} m apart "
                        f"in a {w} x {h} m box; enlarge size_m or lower min_separation_m")
