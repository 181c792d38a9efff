"""The formation suite: crowded and crossing scenes at lab and paper scale (``skyherd bench formation``).

Every case is built at *lab* scale -- the Robotarium's arena (3.2 x 2 m), its GRITSBot
(0.2 m/s, footprint 0.055 m) and a 0.15 m safety radius -- and at *paper* scale, five times
larger (1 m/s, safety 0.75 m), each under three cameras (static; circling with the image
turning; a spiral with a 4 deg/s yaw) and, optionally, the detector faults of issue 10 (pixel
noise 1 px, 10 % dropouts, 5 % outliers, 1 % swaps, 10 % lost frames).

The cases (robots, start -> target):

* ``fig5``, ``fig6``: the paper's experiments (their start poses and target shapes), shrunk so
  the paper's 0.8 m safety radius becomes this scale's

* ``crowd20_circle``, ``crowd30_circle``: random starts packed at 1.5 safety radii -> a ring
* ``crowd50_grid``: 50 random starts -> a 10 x 5 grid
* ``crowd16_line``: 16 random starts -> a line 0.24 m apart (3.6 m: wider than the arena; its camera
  flies at 6 m so the line fits the view's short side, 4.8 m, however the image turns)
* ``swap8``: two rows of four facing each other, every robot to the other side (head-on)
* ``square20``: the paper's square of 20, its goals 1.6 safety radii apart (0.24 m in the lab)
* ``cluster12_ring``: a tight hexagonal cluster (1.5 safety radii) spreading to a ring
* ``away10``: ten robots in a row, each starting faced directly away from its goal
* ``pass12``: four rows of three round a centre (a cross), each row to the far side; the placement
  turns that shape half round, so in every row the two end robots swap places round the middle
  one, which stands at its goal from the start (robots standing in the way)
* ``ring40``: 40 random starts -> a ring whose goals are 1.05 safety radii apart (0.157 m in the lab):
  the robots starting inside it leave through slots with no room to spare

Several cameras (``MULTI_CASES``, built-in scenarios at their own scale, camera ``multi``):

* ``wide40``: 40 robots over twice one camera's footprint, two drones keeping their robots in view
* ``relay``: three static cameras in a row, robots handed from the middle view to the outer ones

Pure: returns :class:`~skyherd.sim.scenario.Scenario` objects, validated like files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scenario import Scenario, World, from_dict, load

LAB = {"safety": 0.15, "v_max": 0.2, "arena": (3.2, 2.0), "camera_m": 5.0}  # sees the arena turned any way
SCALES: dict[str, float] = {"lab": 1.0, "paper": 5.0}
CAMERAS: tuple[str, ...] = ("static", "circle", "spiral")
CASES: tuple[str, ...] = ("fig5", "fig6", "crowd20_circle", "crowd30_circle", "crowd50_grid", "crowd16_line", "swap8",
                          "square20", "cluster12_ring", "away10", "pass12", "ring40")
MULTI_CASES: tuple[str, ...] = ("wide40", "relay")  # several cameras: the built-in scenarios of that name
CAMERA_M: dict[str, float] = {"crowd16_line": 6.0}  # cases whose shape needs a wider view than 5 m gives
FAULTS: dict = {"pixel_std": 1.0, "dropout": 0.1, "outlier": 0.05, "swap": 0.01, "frame_drop": 0.1}


@dataclass(frozen=True)
class Case:
    name: str
    scale: str
    camera: str
    faults: bool
    seed: int

    @property
    def label(self) -> str:
        return f"{self.name}/{self.scale}/{self.camera}{'/faults' if self.faults else ''}/s{self.seed}"


def _ring(n: int, radius: float) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


def _grid(cols: int, rows: int, pitch: float) -> np.ndarray:
    g = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2).astype(float) * pitch
    return g - g.mean(axis=0)


def _square(per_side: int, pitch: float) -> np.ndarray:
    side = (per_side - 1) * pitch
    pts = []
    for k in range(per_side - 1):
        pts.append((-side / 2 + k * pitch, -side / 2))
    for k in range(per_side - 1):
        pts.append((side / 2, -side / 2 + k * pitch))
    for k in range(per_side - 1):
        pts.append((side / 2 - k * pitch, side / 2))
    for k in range(per_side - 1):
        pts.append((-side / 2, side / 2 - k * pitch))
    return np.array(pts)


def _hex_cluster(n: int, pitch: float) -> np.ndarray:
    pts = [(0.0, 0.0)]
    ring = 1
    while len(pts) < n:
        for k in range(6 * ring):
            side, j = divmod(k, ring)
            a0, a1 = np.pi / 3 * side, np.pi / 3 * (side + 1)
            p0 = ring * pitch * np.array([np.cos(a0), np.sin(a0)])
            p1 = ring * pitch * np.array([np.cos(a1), np.sin(a1)])
            pts.append(tuple(p0 + (p1 - p0) * j / ring))
        ring += 1
    return np.array(pts[:n])


def _geometry(name: str, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """Robots table and target points (metres, lab scale) of a case."""
    s = LAB["safety"]
    w, h = LAB["arena"]
    def rand(count: int, size=(w - 0.3, h - 0.3)) -> dict:
        return {"random": {"count": count, "center": [0.0, 0.0], "size_m": list(size), "min_separation_m": 1.5 * s}}
    if name in ("fig5", "fig6"):
        paper = World.from_scenario(load(name))
        k = s / paper.scenario.avoidance.safety_radius_m
        xy = paper.initial_pose[:, :2] - paper.initial_pose[:, :2].mean(axis=0)
        poses = [[float(x) * k, float(y) * k, float(np.degrees(a))] for (x, y), a in zip(xy, paper.initial_pose[:, 2])]
        shape = paper.target_shape_m - paper.target_shape_m.mean(axis=0)
        return {"poses": poses}, shape * k
    if name == "crowd20_circle":
        return rand(20), _ring(20, 0.75)
    if name == "crowd30_circle":
        return rand(30), _ring(30, 1.1)
    if name == "crowd50_grid":
        return rand(50), _grid(10, 5, 0.27)
    if name == "crowd16_line":
        return rand(16), _grid(16, 1, 0.24)  # 3.6 m across
    if name == "swap8":
        left = [[-1.2, y, -90.0] for y in (-0.6, -0.2, 0.2, 0.6)]  # facing +x (heading from +y, ccw)
        right = [[1.2, y, 90.0] for y in (-0.6, -0.2, 0.2, 0.6)]
        target = [[1.2, y] for y in (-0.6, -0.2, 0.2, 0.6)] + [[-1.2, y] for y in (-0.6, -0.2, 0.2, 0.6)]
        return {"poses": left + right}, np.array(target)
    if name == "square20":
        return rand(20, (1.8, 1.6)), _square(6, 0.24)
    if name == "cluster12_ring":
        c = _hex_cluster(12, 1.5 * s)
        heading = rng.uniform(-180, 180, len(c))
        return {"poses": [[x, y, a] for (x, y), a in zip(c, heading)]}, _ring(12, 0.7)
    if name == "away10":
        xs = np.linspace(-1.35, 1.35, 10)
        start = [[x, -0.7 if i % 2 else 0.7, 180.0 if i % 2 else 0.0] for i, x in enumerate(xs)]
        # each goes to the mirrored row, facing the other way: a half turn first
        target = [[x, 0.7 if i % 2 else -0.7] for i, x in enumerate(xs)]
        return {"poses": start}, np.array(target)
    if name == "pass12":
        start, goal = [], []
        for k in range(4):
            u = 1j ** k  # the row's way out from the centre...
            for side in (-0.25, 0.0, 0.25):  # ...and its robots across it, facing along it
                at, to = -0.9 * u + side * 1j * u, 0.9 * u + side * 1j * u
                start.append([at.real, at.imag, 90.0 * k - 90.0])  # heading from +y, ccw
                goal.append([to.real, to.imag])
        return {"poses": start}, np.array(goal)
    if name == "ring40":
        return rand(40), _ring(40, 1.0)
    raise KeyError(f"no suite case {name!r}: expected one of {', '.join(CASES)}")


def build(case: Case, method: str = "cbf", assignment: str = "fixed", duration_s: float | None = None,
          camera_m: float | None = None, heading: str = "measured") -> Scenario:
    """The scenario of one case, validated like a file; ``camera_m`` overrides its camera's height
    (lab scale); ``heading`` the robots' headings: from their markers or from image motion."""
    if case.name in MULTI_CASES:
        return _multi(case, method, assignment, duration_s, heading)
    k = SCALES[case.scale]
    rng = np.random.default_rng(1000 + case.seed)
    robots, target = _geometry(case.name, rng)
    robots = _scaled_robots(robots, k)
    if case.scale == "lab":
        robots["preset"] = "gritsbot"
    else:
        robots["footprint_radius_m"] = 0.055 * k
        robots["wheel_base_m"] = 0.11 * k
        robots["wheel_max_mps"] = LAB["v_max"] * k
    height = (camera_m or CAMERA_M.get(case.name, LAB["camera_m"])) * k
    cam = {"static": {"kind": "static"},
           "circle": {"kind": "circle", "radius_m": 0.1 * k, "speed_mps": 0.05 * k, "yaw_follows_path": True},
           "spiral": {"kind": "spiral", "radius_m": 0.05 * k, "radius_end_m": 0.2 * k, "speed_mps": 0.06 * k,
                      "yaw_rate_dps": 4.0}}[case.camera]
    # Long enough to tell slow from stuck: straight-line times are 1-10 s at either scale, and
    # 50 robots crossing to fixed slots of a packed grid take ~80 s.
    dur = duration_s or (120.0 if case.name.startswith("crowd5") else 45.0)
    d = {
        "name": case.label, "description": f"formation suite: {case.label}", "duration_s": dur, "seed": case.seed,
        "camera": {"height_m": height},
        "trajectory": cam,
        "robots": robots,
        "target": {"world_points": (target * k).tolist(), "camera": {"x": 0.0, "y": 0.0, "yaw_deg": 0.0,
                                                                       "height_m": height},
                   "assignment": assignment},
        # the paper's robots turn at 3 rad/s (fig5.toml), below what these wheels allow (3.64): a
        # second robot, not the GRITSBot scaled
        "controller": {"v_max_mps": LAB["v_max"] * k, **({} if case.scale == "lab" else {"omega_max_rps": 3.0}),
                       **({} if heading == "measured" else {"heading": heading})},
        "avoidance": {"method": method, "safety_radius_m": LAB["safety"] * k},
        "vision": {"dictionary": "DICT_4X4_100"},
    }
    if case.faults:
        d["noise"] = dict(FAULTS)
    return from_dict(d, f"suite case {case.label}")


def _multi(case: Case, method: str, assignment: str, duration_s: float | None, heading: str = "measured") -> Scenario:
    """A several-camera case: the built-in scenario, with the suite's faults, method, assignment."""
    import msgspec

    from .scenario import revalidate

    sc = load(case.name)
    rep = msgspec.structs.replace
    sc = rep(sc, name=case.label, seed=case.seed, duration_s=duration_s or sc.duration_s,
             target=rep(sc.target, assignment=assignment), avoidance=rep(sc.avoidance, method=method),
             noise=rep(sc.noise, **FAULTS) if case.faults else sc.noise,
             controller=rep(sc.controller, heading=heading))
    return revalidate(sc, f"suite case {case.label}")


def multi_cases(names=MULTI_CASES, faults=(False, True), seeds=(0,)) -> list[Case]:
    """The several-camera cases asked for (scale ``paper``: they are; camera ``multi``)."""
    return [Case(n, "paper", "multi", f, seed) for n in names for f in faults for seed in seeds]


def _scaled_robots(robots: dict, k: float) -> dict:
    out = dict(robots)
    if "random" in out:
        r = dict(out["random"])
        r["size_m"] = [x * k for x in r["size_m"]]
        r["min_separation_m"] *= k
        out["random"] = r
    if "poses" in out:
        out["poses"] = [[float(x) * k, float(y) * k, float(a)] for x, y, a in out["poses"]]
    return out


def cases(names=CASES, scales=tuple(SCALES), cameras=CAMERAS, faults=(False, True), seeds=(0,)) -> list[Case]:
    """Every combination asked for, in a stable order."""
    return [Case(n, s, c, f, seed) for n in names for s in scales for c in cameras for f in faults for seed in seeds]


def from_label(label: str) -> Scenario:
    """A suite case by its label, ``NAME[/lab|paper][/static|circle|spiral][/faults][/sSEED][/assign]``
    (defaults: lab, static, no faults, seed 0, fixed ids) -- what ``skyherd simulate suite:...``
    and the live stack's ``--scenario suite:...`` load."""
    parts = [x for x in label.split("/") if x]
    if parts and parts[0] in MULTI_CASES:
        return build(Case(parts[0], "paper", "multi", "faults" in parts,
                          next((int(x[1:]) for x in parts if x.startswith("s") and x[1:].isdigit()), 0)),
                     assignment="optimal" if "assign" in parts else "fixed")
    if not parts or parts[0] not in CASES:
        raise KeyError(f"no suite case {label!r}: expected NAME[/lab|paper][/static|circle|spiral][/faults]"
                       f"[/sSEED][/assign] with NAME one of {', '.join(CASES)}")
    scale, camera, faults, seed, assignment = "lab", "static", False, 0, "fixed"
    for x in parts[1:]:
        if x in SCALES:
            scale = x
        elif x in CAMERAS:
            camera = x
        elif x == "faults":
            faults = True
        elif x == "assign":
            assignment = "optimal"
        elif x.startswith("s") and x[1:].isdigit():
            seed = int(x[1:])
        else:
            raise KeyError(f"suite case {label!r}: unknown part {x!r}")
    return build(Case(parts[0], scale, camera, faults, seed), assignment=assignment)
