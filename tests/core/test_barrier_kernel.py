"""The compiled barrier filter (large fleets) against the numpy one (every size): same commands."""

from __future__ import annotations

import numpy as np
import pytest

from skyherd.services.core import barrier_kernel, safety
from skyherd.services.core.safety import Limits, SafetyParams, barrier_filter

pytestmark = pytest.mark.skipif(not barrier_kernel.AVAILABLE, reason="numba is not installed: no compiled path")


def _crowd(rng, n: int, packed: float):
    """``n`` robots at about ``packed`` safety distances apart, random headings and commands;
    a few with unknown headings and a few not commanded."""
    side = np.sqrt(n) * packed * 0.5
    p = rng.uniform(0, side, n) + 1j * rng.uniform(0, side, n)
    h = rng.uniform(-np.pi, np.pi, n)
    h[rng.random(n) < 0.05] = np.nan
    v, w = rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
    movable = rng.random(n) > 0.1
    return p, h, v, w, movable, side


def _both(monkeypatch, *args, **kwargs):
    compiled = barrier_filter(*args, **kwargs)
    with monkeypatch.context() as m:
        m.setattr(safety, "KERNEL_MIN_ROBOTS", 10 ** 9)
        plain = barrier_filter(*args, **kwargs)
    return compiled, plain


@pytest.mark.parametrize("case", ["plain", "walls", "latency", "priority", "everything"])
@pytest.mark.parametrize("packed", [1.2, 2.5])
def test_compiled_filter_gives_the_numpy_filters_commands(case, packed, monkeypatch, rng):
    params = SafetyParams(safety_m=0.5, lookahead_m=0.05, margin_m=0.03)
    lim = Limits(1.0, 3.0, wheel_base_m=0.3, wheel_max_mps=1.2)
    for trial in range(3):
        n = int(rng.integers(safety.KERNEL_MIN_ROBOTS, 300))
        p, h, v, w, movable, side = _crowd(rng, n, packed)
        kw = {}
        if case in ("walls", "everything"):
            # a view a little smaller than the crowd: some robots start outside it (b < 0)
            kw["walls"] = (0.3, side - 0.3, 0.2, side - 0.4)
            kw["drift"] = rng.normal(0, 0.2, n) + 1j * rng.normal(0, 0.2, n)
        if case in ("latency", "everything"):
            kw["inflate_m"] = rng.uniform(0, 0.08, n)
        if case in ("priority", "everything"):
            kw["priority"] = rng.uniform(0.5, 4.0, n)
            kw["gamma"] = 1.7
        compiled, plain = _both(monkeypatch, p, h, v, w, movable, params, lim, **kw)
        assert np.allclose(compiled.v, plain.v, rtol=1e-9, atol=1e-9)
        assert np.allclose(compiled.omega, plain.omega, rtol=1e-9, atol=1e-9)
        assert (compiled.active == plain.active).all()
        assert np.allclose(compiled.violation, plain.violation, rtol=1e-9, atol=1e-9)
        assert plain.active.sum() > n // 10  # the crowd is dense enough to constrain many robots


def test_compiled_neighbour_lists_are_the_numpy_ones(rng):
    q = rng.uniform(0, 20, 400) + 1j * rng.uniform(0, 20, 400)
    q[7] = q[3]  # two on one spot
    q[11] = 5e4 + 3j  # one far away: the grid's cells grow, the lists stay right
    for k, reach in ((3, 5.0), (6, 1.5), (6, 100.0)):
        a = barrier_kernel.symmetric_lists(*barrier_kernel.knn_within(q.real.copy(), q.imag.copy(), k, reach))
        b = safety.symmetric(*safety.nearest_neighbours(q, k, reach))
        assert a[0].shape == b[0].shape
        assert (a[1] == b[1]).all() and (np.where(a[1], a[0], -1) == np.where(b[1], b[0], -1)).all()


def test_neighbour_lists_kept_across_ticks_are_the_fresh_ones(rng):
    """The cached candidate lists give exactly knn_within's lists, tick after tick, while the
    crowd moves, the reach changes, points appear, vanish and jump -- and list rarely."""
    n = 300
    q = rng.uniform(0, 20, n) + 1j * rng.uniform(0, 20, n)
    vel = rng.normal(0, 0.3, n) + 1j * rng.normal(0, 0.3, n)  # the fastest near 1 m/s
    cache = barrier_kernel.NeighbourCache()
    ticks = 200
    for t in range(ticks):
        q = q + vel / 30.0
        reach = 3.0 + 0.3 * np.sin(t / 7.0)  # inflation grows and shrinks the reach
        now = q.copy()
        if t % 50 == 17:
            now[5] = np.nan  # a robot not seen this tick
        if t == 120:
            q[9] += 4.0  # a robot jumps (an id swap): the lists must follow at once
            now = q.copy()
        if t >= 150:
            now = np.concatenate([now, [10 + 10j]])  # an obstacle joins: one more row
        x, y = now.real.copy(), now.imag.copy()
        got = cache.lists(x, y, 6, reach)
        want = barrier_kernel.symmetric_lists(*barrier_kernel.knn_within(x, y, 6, reach))
        assert got[0].shape == want[0].shape
        assert (got[1] == want[1]).all() and (np.where(got[1], got[0], -1) == np.where(want[1], want[0], -1)).all()
    assert cache.listings < ticks / 3  # the point of the cache
    # An infinite reach (an unbounded speed limit) lists every time: inf <= inf kept old lists
    # of another size, and the compiled search then read out of bounds.
    inf_cache = barrier_kernel.NeighbourCache()
    for pts in ([0.0, 1.0, np.nan], [0.0, 1.0, 2.0], [0.0, 1.0, 2.0, 3.0]):
        x = np.array(pts)
        y = np.zeros_like(x)
        got = inf_cache.lists(x, y, 2, np.inf)
        want = barrier_kernel.symmetric_lists(*barrier_kernel.knn_within(x, y, 2, np.inf))
        assert (np.where(got[1], got[0], -1) == np.where(want[1], want[0], -1)).all()
    # Robots standing on an exact grid: every list ends in a tie of equal distances, which both
    # searches break by index whatever order they visit the points in.
    g = np.stack(np.meshgrid(np.arange(12.0), np.arange(10.0)), -1).reshape(-1, 2)
    x, y = g[:, 0].copy(), g[:, 1].copy()
    for k in (3, 5, 6):
        got = barrier_kernel.NeighbourCache().lists(x, y, k, 2.5)
        want = barrier_kernel.symmetric_lists(*barrier_kernel.knn_within(x, y, k, 2.5))
        assert (np.where(got[1], got[0], -1) == np.where(want[1], want[0], -1)).all()


def test_coincident_robots_in_a_large_fleet_get_finite_commands(monkeypatch):
    n = 100
    p = np.repeat(np.arange(n // 2) * 3.0, 2) + 0j  # pairs of robots on the same spot
    res, plain = _both(monkeypatch, p, np.zeros(n), np.ones(n), np.zeros(n), np.ones(n, bool), SafetyParams(), Limits())
    assert np.isfinite(res.v).all() and np.isfinite(res.omega).all()
    assert np.allclose(res.v, plain.v) and np.allclose(res.omega, plain.omega)


def test_grid_pairs_are_every_pair_within_the_radius(rng):
    from scipy.spatial import cKDTree

    xy = rng.uniform(0, 30, (500, 2))
    for r in (0.5, 2.0, 40.0):
        i, j, d = barrier_kernel.pairs_within(xy[:, 0].copy(), xy[:, 1].copy(), r)
        ref = cKDTree(xy).query_pairs(r, output_type="ndarray")
        assert set(zip(i.tolist(), j.tolist())) == set(map(tuple, ref.tolist())) and (i < j).all()
        assert np.allclose(d, np.hypot(*(xy[i] - xy[j]).T))
    x = xy[:, 0].copy()
    x[4] = np.nan  # not a place: in no pair
    i, j, _ = barrier_kernel.pairs_within(x, xy[:, 1].copy(), 5.0)
    assert 4 not in set(i.tolist()) | set(j.tolist())


def test_compiled_neighbours_of_the_held_are_the_dense_ones(monkeypatch, rng):
    """The deadlock rules' query, compiled (large fleets) and dense (small ones): same pairs, same order."""
    q = rng.uniform(0, 15, 300) + 1j * rng.uniform(0, 15, 300)
    q[7] = q[3]  # two on one spot
    q[11] = 4e4 - 2j  # one far away
    corner = (q.real < 4) & (q.imag < 3)  # a few in one corner: queries beyond their grid on every side
    for r in (0.4, 1.3, 6.0):
        who = rng.choice(300, 40, replace=False)
        for among in (None, rng.random(300) < 0.6, corner, corner & (rng.random(300) < 0.3)):
            b, j = safety.neighbours_of(q, who, r, among)
            with monkeypatch.context() as m:
                m.setattr(safety, "KERNEL_MIN_ROBOTS", 10 ** 9)
                b0, j0 = safety.neighbours_of(q, who, r, among)
            assert b.size == b0.size > 0
            assert (b == b0).all() and (j == j0).all()
            assert (j != who[b]).all()


def test_warm_compiles_every_kernel_for_the_types_the_filter_uses(monkeypatch, rng):
    """After warm() a large fleet's first tick compiles nothing (one signature per kernel)."""
    barrier_kernel.warm()
    before = {f: len(f.signatures) for f in barrier_kernel.KERNELS}
    n = 120
    p, h, v, w, movable, side = _crowd(rng, n, 1.5)
    barrier_filter(p, h, v, w, movable, SafetyParams(), Limits(), walls=(0.0, side, 0.0, side),
                   inflate_m=np.full(n, 0.01), priority=np.ones(n), drift=np.zeros(n, complex), gamma=2.0)
    barrier_filter(p, h, v, w, movable, SafetyParams(), Limits())
    safety.neighbours_of(p, np.arange(5), 2.0, movable)
    safety.neighbours_of(p, np.arange(5), 2.0)
    assert {f: len(f.signatures) for f in barrier_kernel.KERNELS} == before


_HUGE_PROBE = r"""
import numpy as np
from skyherd.services.core import barrier_kernel as bk, safety
rng = np.random.default_rng(0)
n = 40
for big in (2.0 ** 32 - 1, 4e9, 1e20, 1e300, 1.7e308):
    for both in (False, True):
        x, y = rng.uniform(0, 5, n), rng.uniform(0, 5, n)
        x[0] = big
        if both:
            y[0], x[1] = big, -big  # a box as wide as floats hold, or wider
        among = rng.random(n) < 0.7
        b, j = bk.neighbours_of(x, y, np.arange(n), among, 1.0)
        with np.errstate(over="ignore", invalid="ignore"):
            d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
        near = (d2 < 1.0) & among[None, :]
        np.fill_diagonal(near, False)
        want = np.nonzero(near)
        assert (b == want[0]).all() and (j == want[1]).all(), big
        i, jj, _ = bk.pairs_within(x, y, 1.0)
        assert {(int(a), int(c)) for a, c in zip(i, jj)} == {(a, c) for a, c in zip(*np.nonzero(np.triu(d2 < 1.0, 1)))}
        bk.knn_within(x, y, 4, 2.0)
        q = x + 1j * y
        safety.oncoming_turns(q, np.exp(1j * rng.uniform(-3, 3, n)), np.ones(n, dtype=bool), 0.5, 2.0)
print("ok")
"""


def test_coordinates_far_out_neither_crash_the_grid_nor_lose_pairs():
    """A detection 1e300 away (or at 2^32 m on both axes) sized the cell grid in integers that
    overflowed, and the kernels wrote past the end of the cell array: the controller process
    died (SIGSEGV). Now the grid is sized in floats; the pairs are the brute-force ones. Run in
    a child process, so a crash is a failure here, not the end of the test session."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _HUGE_PROBE], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", (out.returncode, out.stderr[-2000:])
