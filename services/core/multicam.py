"""Several downward cameras, one formation: the views are tied together through the robots they
see in common, and the single-camera controller runs on the result.

Camera ``c`` reports calibrated image points ``z_c`` (N,) (complex, NaN: not seen) from height
``h_c``. Every image is the same ground plane seen mirrored (``skyherd.sim.camera``), so two
images are related by a proper similarity of the plane, the same 4-DOF homography the paper
fits between the current and the target image (eqs. 3-4), here fitted between two current images
over the robots ``S`` both see:

    z_a ~ A_ab z_b + t_ab,    A_ab = sum(conj(Z_b) Z_a) / sum|Z_b|^2 over S (centred),
    |A_ab| = h_b / h_a         (what the heights predict: a fit off by more than
                                ``LinkParams.scale_tolerance`` is refused, as is one whose
                                residual exceeds ``residual_m`` on the ground: a swapped id).

Two robots that do not coincide fix the four unknowns; more make the fit least squares.

Cameras linked this way form the components of the *overlap graph*. In each component the
camera fewest links from all others is the reference (the lowest-numbered among equals); the others' points are carried into its image along a
spanning tree (links sharing the most robots first), and a robot seen by several cameras gets the
mean of its mapped points and of its mapped headings (``angle + arg A``): one point per robot,
so one command, whichever cameras see it. The component is then one virtual camera at the
reference's height, and :class:`~.formation.FormationController` runs on it unchanged: one
homography fitted on every robot the component sees, its goals and the safety filter over all of
them together.

**Convergence condition.** If at every moment the overlap graph of the cameras that see robots is
connected (each such camera shares at least two distinct robots with another, and the links reach
every camera), there is one component and the system is the single-camera one with a larger
image: it converges to the one formation as the paper's does. If the graph splits, each part
converges to its own rigid placement of its part of the shape; the parts rejoin into one
formation as soon as two robots are seen in common again. A robot seen in two components is
commanded by the one that sees more robots. A robot no camera sees is held (v = omega = 0,
:attr:`~.formation.Hold.NOT_DETECTED`) and stays an obstacle at its last place in its
component's controller; it is driven again from its new detection when it reappears.

Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .formation import ControllerParams, FormationController, Hold, TickResult
from .homography import as_complex, fit_similarity_c

Box = tuple[float, float, float, float]  # x0, x1, y0, y1 in calibrated coordinates


@dataclass(frozen=True)
class LinkParams:
    """When two views count as tied: at least ``min_shared`` robots seen by both, spread at
    least ``min_spread_m`` apart on the ground, a fitted scale within ``scale_tolerance`` (a
    share) of what the two heights predict, residuals at most ``residual_m`` rms on the ground."""

    min_shared: int = 2
    min_spread_m: float = 0.5
    scale_tolerance: float = 0.25
    residual_m: float = 0.5
    # Tracking (MultiCameraController): each frame the last link is carried by both cameras' own
    # image motion, then moved ``blend`` of the way to the fresh fit; without a fresh fit it lives
    # on carried alone for ``hold_s`` (a lost frame or a dropped detection does not split the views).
    blend: float = 0.1
    hold_s: float = 1.0


@dataclass(frozen=True)
class Link:
    """``z_a ~ A z_b + t`` from ``shared`` robots seen by cameras ``a`` and ``b``."""

    a: int
    b: int
    A: complex
    t: complex
    shared: int


def fit_link(za: np.ndarray, zb: np.ndarray, ha: float, hb: float, a: int = 0, b: int = 1,
             params: LinkParams = LinkParams()) -> Link | None:
    """The similarity taking camera ``b``'s image to camera ``a``'s, fitted on the robots both
    see (``za``, ``zb`` (N,) complex, NaN: not seen), or None when they do not tie the views."""
    both = np.isfinite(za) & np.isfinite(zb)
    k = int(np.count_nonzero(both))
    if k < max(params.min_shared, 2):
        return None
    pa, pb = za[both], zb[both]
    if float(np.max(np.abs(pb - pb.mean()))) * hb < 0.5 * params.min_spread_m:
        return None
    A, t, _ = fit_similarity_c(pb, pa)
    if A != A:
        return None
    expected = hb / ha
    if abs(abs(A) - expected) > params.scale_tolerance * expected:
        return None
    if k > 2:
        rms = float(np.sqrt(np.mean(np.abs(A * pb + t - pa) ** 2))) * ha
        if rms > params.residual_m:
            return None
    return Link(a, b, complex(A), complex(t), k)


@dataclass(frozen=True)
class Component:
    """Cameras tied into one virtual camera: ``ref`` is its frame; ``maps[c] = (A, t)`` takes
    camera ``c``'s image into the reference's (identity for the reference)."""

    ref: int
    cameras: tuple[int, ...]
    maps: dict[int, tuple[complex, complex]]


@dataclass
class Mosaic:
    """The cameras' detections fused per component."""

    components: list[Component]
    points: list[np.ndarray]  # per component (N,) complex in its reference's image, NaN: unseen there
    heading: list[np.ndarray]  # per component (N,) image headings in that frame (NaN: not measured)
    owner: np.ndarray  # (N,) index into components of the one that commands the robot, -1: unseen


def build_mosaic(points: list[np.ndarray], heights: list[float], headings: list[np.ndarray | None] | None = None,
                 params: LinkParams = LinkParams(), links: list[Link] | None = None) -> Mosaic:
    """Fuse ``points[c]`` (N,) complex per camera (NaN: not seen) taken at ``heights[c]``, over
    ``links`` (default: fitted on this frame alone, :func:`fit_link`)."""
    C = len(points)
    n = points[0].shape[0]
    if links is None:
        links = [lk for a in range(C) for b in range(a + 1, C)
                 if (lk := fit_link(points[a], points[b], heights[a], heights[b], a, b, params)) is not None]
    # Components first (union of linked cameras), then per component a spanning tree grown from
    # its centre (the camera fewest links away from all others: every map chains as few fits as
    # possible) along the links that share the most robots (Prim's, maximum weight).
    adj: dict[int, set[int]] = {c: set() for c in range(C)}
    for lk in links:
        adj[lk.a].add(lk.b)
        adj[lk.b].add(lk.a)
    placed: dict[int, tuple[complex, complex]] = {}
    components: list[Component] = []
    for start in range(C):
        if start in placed:
            continue
        members, frontier = {start}, [start]
        while frontier:
            frontier = [b for a in frontier for b in adj[a] if b not in members]
            members.update(frontier)
        ref = min(sorted(members), key=lambda c: _eccentricity(c, adj))
        maps = {ref: (1 + 0j, 0j)}
        placed[ref] = maps[ref]
        while True:
            best = None
            for lk in links:
                for inside, outside, forward in ((lk.a, lk.b, True), (lk.b, lk.a, False)):
                    if inside in maps and outside not in placed and (best is None or lk.shared > best[0].shared):
                        best = (lk, inside, outside, forward)
            if best is None:
                break
            lk, inside, outside, forward = best
            A, t = (lk.A, lk.t) if forward else (1 / lk.A, -lk.t / lk.A)  # outside -> inside
            Ai, ti = maps[inside]
            maps[outside] = (Ai * A, Ai * t + ti)
            placed[outside] = maps[outside]
        components.append(Component(ref, tuple(sorted(maps)), maps))
    fused, fused_heading = [], []
    for comp in components:
        acc = np.zeros(n, dtype=complex)
        cnt = np.zeros(n)
        hacc = np.zeros(n, dtype=complex)
        for c in comp.cameras:
            A, t = comp.maps[c]
            z = points[c]
            ok = np.isfinite(z)
            acc[ok] += A * z[ok] + t
            cnt[ok] += 1
            if headings is not None and headings[c] is not None:
                h = np.asarray(headings[c], dtype=float)
                hk = ok & np.isfinite(h)
                hacc[hk] += np.exp(1j * (h[hk] + math.atan2(A.imag, A.real)))
        with np.errstate(invalid="ignore", divide="ignore"):
            fused.append(np.where(cnt > 0, acc / np.maximum(cnt, 1), complex("nan")))
        fused_heading.append(np.where(np.abs(hacc) > 1e-9, np.angle(hacc), np.nan))
    counts = np.array([int(np.count_nonzero(np.isfinite(z))) for z in fused]) if fused else np.zeros(0)
    owner = np.full(n, -1)
    order = sorted(range(len(components)), key=lambda i: (-counts[i], components[i].ref))
    for i in reversed(order):  # the component seeing the most robots writes last, so it wins
        owner[np.isfinite(fused[i])] = i
    return Mosaic(components, fused, fused_heading, owner)


def _eccentricity(c: int, adj: dict[int, set[int]]) -> int:
    """Hops from camera ``c`` to the farthest camera linked to it (breadth first)."""
    seen, frontier, hops = {c}, [c], 0
    while True:
        frontier = [b for a in frontier for b in adj[a] if b not in seen]
        if not frontier:
            return hops
        seen.update(frontier)
        hops += 1


def depth_in_view(z: np.ndarray, box: Box) -> np.ndarray:
    """How deep inside ``box`` each point lies: 1 at its centre, 0 on its border, < 0 outside
    (the nearer border's distance over the half-size, per axis, the smaller of the two)."""
    x0, x1, y0, y1 = box
    hx, hy = 0.5 * (x1 - x0), 0.5 * (y1 - y0)
    dx = 1.0 - np.abs(z.real - 0.5 * (x0 + x1)) / hx
    dy = 1.0 - np.abs(z.imag - 0.5 * (y0 + y1)) / hy
    return np.minimum(dx, dy)


class Responsibility:
    """Which camera answers for each robot (``answer``, -1: none): the one it lies deepest inside
    (:func:`depth_in_view`). A robot stays with its camera while that one still sees it (or saw
    it within ``hold_s``: a lost frame or detection is no handover) and no other is
    ``hysteresis`` deeper, so a robot on a seam is not handed back and forth. ``handovers``
    counts the robots passed from one camera to another."""

    def __init__(self, n: int, boxes: list[Box], hysteresis: float = 0.15, hold_s: float = 0.5):
        self.boxes = boxes
        self.hysteresis = hysteresis
        self.hold_s = hold_s
        self.answer = np.full(n, -1)
        self.handovers = 0
        self._depth = np.full((n, len(boxes)), -np.inf)
        self._age = np.full((n, len(boxes)), np.inf)

    def update(self, points: list[np.ndarray], dt: float) -> np.ndarray:
        """``points[c]`` (N,) complex calibrated (NaN: not seen now) -> the answer per robot."""
        n = self.answer.shape[0]
        self._age += dt
        for c, (z, box) in enumerate(zip(points, self.boxes)):
            ok = np.isfinite(z)
            self._depth[ok, c] = depth_in_view(z[ok], box)
            self._age[ok, c] = 0.0
        depth = np.where(self._age <= self.hold_s, self._depth, -np.inf)
        best = np.argmax(depth, axis=1)
        out = np.where(np.isfinite(depth[np.arange(n), best]), best, -1)
        prev = self.answer
        rows = np.flatnonzero((prev >= 0) & (out >= 0))
        d_prev = depth[rows, prev[rows]]
        stay = np.isfinite(d_prev) & (depth[rows, out[rows]] < d_prev + self.hysteresis)
        out[rows[stay]] = prev[rows[stay]]
        self.handovers += int(np.count_nonzero((prev >= 0) & (out >= 0) & (prev != out)))
        self.answer = out
        return out

    def kept(self, points: list[np.ndarray], c: int, ties: int = 4) -> np.ndarray:
        """(N,) mask of the robots camera ``c`` keeps in view (``keep_in_view``): those it answers
        for, and the ``ties`` it sees together with another camera deepest inside its own image.
        The shared ones tie the views (the convergence condition): a drone following only its own
        robots drifts until its view no longer overlaps its neighbour's. Only the deepest few:
        keeping every shared robot would pull it towards the other camera, which shares more
        robots the nearer it gets, until both sit over the middle."""
        z = points[c]
        mine = np.isfinite(z)
        others = np.zeros_like(mine)
        for k, zk in enumerate(points):
            if k != c:
                others |= np.isfinite(zk)
        shared = np.flatnonzero(mine & others)
        tie = np.zeros_like(mine)
        if shared.size:
            depth = depth_in_view(z[shared], self.boxes[c])
            tie[shared[np.argsort(-depth)[:ties]]] = True
        return mine & ((self.answer == c) | tie)


@dataclass
class MultiTick:
    """One frame's commands for every robot, and how each camera's view took part."""

    v: np.ndarray
    omega: np.ndarray
    status: np.ndarray  # Hold per robot
    owner_ref: np.ndarray  # (N,) reference camera of the component commanding it, -1: seen by none
    mosaic: Mosaic
    results: dict[int, TickResult]  # by reference camera
    goals: list[np.ndarray] = field(default_factory=list)  # per camera (N,) complex goals in its image

    @property
    def unseen(self) -> np.ndarray:
        return self.owner_ref < 0


class MultiCameraController:
    """One :class:`FormationController` per component of the overlap graph, keyed by its
    reference camera (see the module's docstring). A controller not used for ``stale_s`` starts
    afresh when its component forms again (what it remembered belongs to another geometry)."""

    def __init__(self, target: np.ndarray, target_height_m: float, params: ControllerParams, cameras: int,
                 views: list[Box] | None = None, link: LinkParams = LinkParams(), stale_s: float = 1.0):
        self.target = np.asarray(target, dtype=float)
        self.target_height_m = float(target_height_m)
        self.params = params
        self.cameras = int(cameras)
        self.views = views
        self.link = link
        self.stale_s = stale_s
        self.n = self.target.shape[0]
        self._ctl: dict[int, FormationController] = {}
        self._idle: dict[int, float] = {}  # seconds since each controller last ticked
        self._main: int | None = None  # the reference of the component commanding the most robots
        self._links: dict[tuple[int, int], tuple[complex, complex, float, int]] = {}  # A, t, age s, shared

    @property
    def main(self) -> int | None:
        """The reference camera of the part commanding the most robots (None before any)."""
        return self._main

    def perm(self) -> np.ndarray:
        """Robot -> target point, as the main component's controller assigns them."""
        if self._main is None or self._main not in self._ctl:
            return np.arange(self.n)
        return self._ctl[self._main].perm

    def controller(self, ref: int, dt: float) -> tuple[FormationController, float]:
        """The controller of the component whose reference camera is ``ref``, and the time since
        its last tick (``dt`` for a new one): a new one after ``stale_s`` unused."""
        idle = self._idle.get(ref)
        if ref not in self._ctl or idle is None or idle > self.stale_s:
            self._ctl[ref] = FormationController(self.target, self.target_height_m, self.params)
            idle = dt
        self._idle[ref] = 0.0
        return self._ctl[ref], idle

    def track_links(self, z: list[np.ndarray], heights: list[float], image_motion: list | None, dt: float,
                    fresh: list[bool] | None = None) -> list[Link]:
        """This frame's links: last frame's carried by each camera's image motion
        (``L' = M_a L M_b^-1``; a camera without a frame now has not moved in its own terms),
        blended towards the fresh fit; held up to ``hold_s`` without one. ``fresh[c]``: camera
        ``c`` delivered this frame (its motion is then the one its gate fitted, or unknown)."""
        C = len(z)
        lp = self.link
        out = []
        for a in range(C):
            for b in range(a + 1, C):
                key = (a, b)
                now = fit_link(z[a], z[b], heights[a], heights[b], a, b, lp)
                prev = self._links.get(key)
                pred = None
                if prev is not None:
                    A, t, age, shared = prev
                    ok = True
                    Ma = Mb = (1 + 0j, 0j)
                    for c, slot in ((a, 0), (b, 1)):
                        if fresh is None or fresh[c]:
                            m = image_motion[c] if image_motion is not None else None
                            if m is None or m[0] != m[0]:
                                ok = False
                            elif slot == 0:
                                Ma = m
                            else:
                                Mb = m
                    if ok:
                        # z_a' = Aa z_a + ta, z_b' = Ab z_b + tb, z_a = A z_b + t
                        # => z_a' = Aa A / Ab z_b' + Aa (t - A tb / Ab) + ta
                        (Aa, ta), (Ab, tb) = Ma, Mb
                        pred = (Aa * A / Ab, Aa * (t - A * tb / Ab) + ta, age, shared)
                if now is not None:
                    if pred is not None:
                        k = lp.blend
                        A = pred[0] + k * (now.A - pred[0])
                        t = pred[1] + k * (now.t - pred[1])
                    else:
                        A, t = now.A, now.t
                    self._links[key] = (A, t, 0.0, now.shared)
                elif pred is not None and pred[2] + dt <= lp.hold_s:
                    self._links[key] = (pred[0], pred[1], pred[2] + dt, pred[3])
                else:
                    self._links.pop(key, None)
                    continue
                A, t, _, shared = self._links[key]
                out.append(Link(a, b, complex(A), complex(t), shared))
        return out

    def tick(self, points: list[np.ndarray], heights: list[float], headings: list[np.ndarray | None] | None = None,
             dt: float = 0.0, image_motion: list | None = None, latency_s: float = 0.0,
             fresh: list[bool] | None = None, untracked: list[np.ndarray | None] | None = None,
             untracked_ids: list[np.ndarray | None] | None = None) -> MultiTick:
        """One frame from every camera: ``points[c]`` (N, 2) calibrated (NaN: not seen),
        ``heights[c]``, ``headings[c]`` (N,) image headings or None; ``image_motion[c]`` the
        frame motion camera ``c``'s gate estimated (or None); ``fresh[c]``: camera ``c``
        delivered a frame now (default: all did); ``untracked[c]`` (M, 2): where camera ``c``
        sighted robots its gate has no track for (obstacles to the safety filter), and
        ``untracked_ids[c]`` (M,) which robot each sighting is of: one that another camera of
        the component sees is no obstacle (it would be a robot standing in its own way)."""
        n = self.n
        z = [np.ascontiguousarray(p, dtype=np.float64).view(np.complex128).reshape(n) for p in points]
        for ref in self._idle:
            self._idle[ref] += max(dt, 0.0)
        links = self.track_links(z, heights, image_motion, dt, fresh)
        mosaic = build_mosaic(z, heights, headings, self.link, links)
        v, omega = np.zeros(n), np.zeros(n)
        status = np.full(n, Hold.NOT_DETECTED, dtype=np.int8)
        owner_ref = np.full(n, -1)
        results: dict[int, TickResult] = {}
        goals = [np.full(n, complex("nan")) for _ in range(self.cameras)]
        for i, comp in enumerate(mosaic.components):
            zc = mosaic.points[i]
            if not np.isfinite(zc).any():
                continue
            # A controller idle for some frames (under stale_s) is told how long: its timers, its
            # filters and its fit of the image's motion on the last frame all count from its own
            # last tick, not this frame's.
            ctl, elapsed = self.controller(comp.ref, dt)
            # Goals are kept inside the image only when there is one: with several, the whole
            # placement never fits one view, and a robot sent beyond every view is held there.
            view = self.views[comp.ref] if (self.cameras == 1 and self.views is not None) else None
            motion = image_motion[comp.ref] if image_motion is not None else None
            hd = mosaic.heading[i] if headings is not None else None
            seen = None
            if untracked is not None:
                # each camera's sightings in the reference camera's image, as its points are
                parts = []
                for c in comp.cameras:
                    if untracked[c] is None or not len(untracked[c]):
                        continue
                    u = as_complex(untracked[c])
                    if untracked_ids is not None and untracked_ids[c] is not None:
                        u = u[~np.isfinite(zc[untracked_ids[c]])]  # not a robot in view elsewhere
                    if u.size:
                        parts.append(comp.maps[c][0] * u + comp.maps[c][1])
                if parts:
                    u = np.concatenate(parts)
                    seen = np.column_stack([u.real, u.imag])
            res = ctl.tick(np.column_stack([zc.real, zc.imag]), heights[comp.ref], hd, elapsed, None, motion,
                           latency_s=latency_s, view=view, untracked=seen)
            results[comp.ref] = res
            mine = mosaic.owner == i
            v[mine], omega[mine], status[mine] = res.v[mine], res.omega[mine], res.status[mine]
            owner_ref[mine] = comp.ref
            for c in comp.cameras:
                A, t = comp.maps[c]
                goals[c] = np.where(np.isfinite(res.goals_c), (res.goals_c - t) / A, goals[c])
        if results:
            refs, counts = np.unique(owner_ref[owner_ref >= 0], return_counts=True)
            if refs.size:
                self._main = int(refs[np.argmax(counts)])
        return MultiTick(v, omega, status, owner_ref, mosaic, results, goals)
