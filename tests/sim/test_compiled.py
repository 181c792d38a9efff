"""The simulated fleet's compiled step and view (large fleets) against the numpy ones: the same bits."""

from __future__ import annotations

import numpy as np
import pytest

from skyherd.sim import compiled, detection, kinematics
from skyherd.sim.camera import CameraPose, Intrinsics
from skyherd.sim.detection import DetectionNoise, detect
from skyherd.sim.kinematics import step_unicycle

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed: no compiled path")


def _numpy_only(monkeypatch):
    monkeypatch.setattr(kinematics, "COMPILED_FROM", 10 ** 9)
    monkeypatch.setattr(detection, "COMPILED_FROM", 10 ** 9)


def _fleet(rng, n):
    pose = np.column_stack([rng.uniform(-60, 60, (n, 2)), rng.uniform(-7, 7, n)])
    v, w = rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
    w[rng.random(n) < 0.2] = 0.0  # straight
    w[rng.random(n) < 0.1] = 1e-6 * rng.uniform(-2, 2)  # about the straight threshold
    return pose, v, w


def test_compiled_unicycle_step_is_the_numpy_one_to_the_bit(monkeypatch, rng):
    for _ in range(5):
        pose, v, w = _fleet(rng, 500)
        fast = step_unicycle(pose, v, w, 1.0 / 30.0)
        with monkeypatch.context() as m:
            _numpy_only(m)
            plain = step_unicycle(pose, v, w, 1.0 / 30.0)
        assert kinematics.COMPILED_FROM <= 500
        assert np.array_equal(fast, plain)
        assert (np.abs(fast[:, 2]) <= np.pi).all()


@pytest.mark.parametrize("noisy", [False, True])
def test_compiled_detections_are_the_numpy_ones_to_the_bit(noisy, monkeypatch, rng):
    intr = Intrinsics(width=3840, height=2160, fx=1750.0, fy=1750.0, cx=1920.0, cy=1080.0)
    noise = DetectionNoise(pixel_std=1.0, heading_std_deg=2.0, dropout=0.1, outlier=0.05, swap=0.5) if noisy \
        else DetectionNoise()
    for _ in range(5):
        pose, _, _ = _fleet(rng, 400)
        cam = CameraPose(rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-4, 4), rng.uniform(20, 80))
        seed = int(rng.integers(1 << 30))
        fast = detect(pose, cam, intr, noise, np.random.default_rng(seed))
        with monkeypatch.context() as m:
            _numpy_only(m)
            plain = detect(pose, cam, intr, noise, np.random.default_rng(seed))
        for a, b in zip(fast, plain):
            assert np.array_equal(a, b, equal_nan=True)
        assert np.isnan(fast[0][:, 0]).any() and np.isfinite(fast[0][:, 0]).any()  # some in view, some not


def test_warm_compiles_both_kernels_for_the_types_the_simulator_passes(rng):
    compiled.warm()
    before = {f: len(f.signatures) for f in compiled.KERNELS}
    pose, v, w = _fleet(rng, 100)
    step_unicycle(pose, v, w, 0.05)
    detect(pose, CameraPose(0.0, 0.0, 0.3, 40.0), Intrinsics(), DetectionNoise(), rng)
    assert {f: len(f.signatures) for f in compiled.KERNELS} == before


def test_compiled_formation_error_is_the_rigid_alignment_rms(rng):
    """The run's formation error, compiled from 64 robots: numpy's figure to rounding, for a
    formation turned and moved off its target, a noisy one, one exactly on it, and a point cloud."""
    from skyherd.services.core.homography import rigid_alignment_rms
    from skyherd.sim.metrics import formation_error_m

    shape = rng.uniform(-30, 30, (300, 2))
    turn = np.array([[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]])
    for xy in (shape @ turn.T + [40.0, -12.0], shape @ turn.T + rng.normal(0, 0.3, shape.shape), shape.copy(),
               rng.uniform(-5, 5, (300, 2))):
        assert formation_error_m(xy, shape) == pytest.approx(rigid_alignment_rms(xy, shape), rel=1e-12, abs=1e-9)
    assert formation_error_m(shape @ turn.T + [40.0, -12.0], shape) < 1e-9


@pytest.mark.parametrize("shape", ["cloud", "line", "duplicates", "circle"])
def test_compiled_enclosing_circle_is_the_vectorised_one(shape, rng):
    """Large sets' enclosing circle (the time limit asks it ~100 times round the rotations):
    compiled, the same circle and support as the vectorised scans, to the bit."""
    from skyherd.sim import metrics

    n = 1500
    p = {"cloud": lambda: rng.normal(size=(n, 2)) * 40.0,
         "line": lambda: np.column_stack([np.linspace(0.0, 1.0, n), np.zeros(n)]),
         "duplicates": lambda: np.round(rng.normal(size=(n, 2)), 1),
         "circle": lambda: np.exp(1j * rng.uniform(0, 2 * np.pi, n)).view(float).reshape(n, 2)}[shape]()
    p = p[rng.permutation(n)]
    p = p - 0.5 * (p.min(axis=0) + p.max(axis=0))
    tol = 1e-12 * float(np.abs(p).max())
    cx, cy, r, sup, m = compiled.welzl(p[:, 0].copy(), p[:, 1].copy(), tol, metrics._COLLINEAR_SIN, 2.0)
    assert (cx, cy, r, tuple(int(i) for i in sup[:m])) == metrics._welzl_np(p, tol)
    d = np.hypot(p[:, 0] - cx, p[:, 1] - cy)
    assert d.max() <= r + 2 * tol
