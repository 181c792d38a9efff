"""The simulated fleet's per-step arithmetic compiled for large fleets (numba, optional).

:func:`.kinematics.step_unicycle` and the geometry of :func:`.detection.detect` are a dozen
whole-array numpy passes each, a few microseconds apiece, which at 1000 robots come to a third
of a millisecond a step, as much as the controller's neighbour search. Here each robot is one
pass of the same operations in the same order, so the results are the same to the bit (libm's
sine and cosine are numpy's on this platform; ``tests/sim/test_compiled.py`` holds the two
equal). The numpy functions remain the definition and serve small fleets and machines without
numba (:data:`AVAILABLE`).
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:  # optional: the numpy path is complete on its own
    numba = None

AVAILABLE = numba is not None


def _njit(f):
    # numpy's error model: a division by zero gives inf or NaN, as the numpy definitions do
    return numba.njit(cache=True, nogil=True, error_model="numpy")(f) if numba is not None else f


@_njit
def step_unicycle(pose, v, omega, dt, straight_below):
    """:func:`.kinematics.step_unicycle`, robot by robot."""
    n = pose.shape[0]
    out = np.empty_like(pose)
    for i in range(n):
        x, y, phi = pose[i, 0], pose[i, 1], pose[i, 2]
        dphi = omega[i] * dt
        phi1 = phi + dphi
        if abs(dphi) < straight_below:
            mid = phi + 0.5 * dphi
            dx = -v[i] * dt * math.sin(mid)
            dy = v[i] * dt * math.cos(mid)
        else:
            k = v[i] / omega[i]
            dx = k * (math.cos(phi1) - math.cos(phi))
            dy = k * (math.sin(phi1) - math.sin(phi))
        out[i, 0] = x + dx
        out[i, 1] = y + dy
        out[i, 2] = np.remainder(phi1 + np.pi, 2.0 * np.pi) - np.pi
    return out


@_njit
def seen_from(pose, cx, cy, c, s, inv_d, fx, fy, ppx, ppy, lo, hi_u, hi_v):
    """Each robot's pixel ``(N, 2)``, image heading ``(N,)`` and whether it is in view ``(N,)``
    from a camera at ``(cx, cy)`` with ``c, s`` the cosine and sine of its yaw, ``inv_d`` its
    inverse height: :func:`.camera.project` then ``Intrinsics.to_pixels``,
    :func:`.camera.heading_to_image`, and ``Intrinsics.in_view`` (``lo <= u < hi_u``,
    ``lo <= v < hi_v``)."""
    n = pose.shape[0]
    pix = np.empty((n, 2))
    heading = np.empty(n)
    visible = np.empty(n, dtype=np.bool_)
    for i in range(n):
        dx = pose[i, 0] - cx
        dy = pose[i, 1] - cy
        u = (c * dx + s * dy) * inv_d * fx + ppx
        v = (s * dx - c * dy) * inv_d * fy + ppy
        pix[i, 0], pix[i, 1] = u, v
        hx, hy = -math.sin(pose[i, 2]), math.cos(pose[i, 2])
        heading[i] = math.atan2(s * hx - c * hy, c * hx + s * hy)
        visible[i] = u >= lo and u < hi_u and v >= lo and v < hi_v
    return pix, heading, visible


@_njit
def calibrated(pix, heading, visible, fx, fy, ppx, ppy):
    """``Intrinsics.to_calibrated`` of the pixels, NaN (and the heading NaN, in place) where
    not ``visible``."""
    n = pix.shape[0]
    points = np.empty((n, 2))
    for i in range(n):
        if visible[i]:
            points[i, 0], points[i, 1] = (pix[i, 0] - ppx) / fx, (pix[i, 1] - ppy) / fy
        else:
            points[i, 0] = points[i, 1] = np.nan
            heading[i] = np.nan
    return points


@_njit
def alignment_rms(x, y, sx, sy):
    """:func:`.homography.rigid_alignment_rms` of the points ``(x, y)`` against the shape
    ``(sx, sy)`` (the shape turned and moved onto them, scale fixed), in three passes instead of
    a dozen array operations; it sums in order where numpy sums pairwise, so the two agree to
    rounding (1e-15 relative), not to the bit: the formation error is a figure of the run, never
    fed back."""
    n = x.shape[0]
    ax = ay = bx = by = 0.0
    for i in range(n):
        ax += x[i]
        ay += y[i]
        bx += sx[i]
        by += sy[i]
    ax, ay, bx, by = ax / n, ay / n, bx / n, by / n
    re = im = 0.0  # sum conj(b - cb) (a - ca): the rotation's direction
    for i in range(n):
        px, py, qx, qy = x[i] - ax, y[i] - ay, sx[i] - bx, sy[i] - by
        re += qx * px + qy * py
        im += qx * py - qy * px
    mag = math.hypot(re, im)
    cr, ci = (re / mag, im / mag) if mag > 0.0 else (1.0, 0.0)
    total = 0.0
    for i in range(n):
        qx, qy = sx[i] - bx, sy[i] - by
        ex = x[i] - ax - (cr * qx - ci * qy)
        ey = y[i] - ay - (ci * qx + cr * qy)
        total += ex * ex + ey * ey
    return math.sqrt(total / n)


@_njit
def _d2(x, y, cx, cy):
    """Squared distance as the vectorised scans compute it (products; Python's ``** 2`` is libm's
    pow, which rounds differently in a few cases in a thousand, and LLVM turns a pow by the
    constant 2 into a product: hence ``two``, a run-time exponent, where pow is wanted)."""
    dx, dy = x - cx, y - cy
    return dx * dx + dy * dy


@_njit
def _circle2(ax, ay, bx, by):
    cx, cy = 0.5 * (ax + bx), 0.5 * (ay + by)
    return cx, cy, math.hypot(ax - cx, ay - cy)


@_njit
def _circle3(ax, ay, bx, by, cx, cy, collinear_sin, two):
    abx, aby, acx, acy = bx - ax, by - ay, cx - ax, cy - ay
    cross = abx * acy - aby * acx
    nab, nac = abx * abx + aby * aby, acx * acx + acy * acy
    if abs(cross) <= collinear_sin * math.sqrt(nab * nac):
        nbc = math.pow(cx - bx, two) + math.pow(cy - by, two)  # Python's ** 2
        if nab >= nac and nab >= nbc:
            return _circle2(ax, ay, bx, by)
        if nac >= nbc:
            return _circle2(ax, ay, cx, cy)
        return _circle2(bx, by, cx, cy)
    ux = (acy * nab - aby * nac) / (2.0 * cross)
    uy = (abx * nac - acx * nab) / (2.0 * cross)
    return ax + ux, ay + uy, math.hypot(ux, uy)


@_njit
def welzl(xs, ys, tol, collinear_sin, two):
    """:func:`.metrics._welzl_np` (the enclosing circle of the points in the given order), in
    its arithmetic to the bit:
    ``(cx, cy, r, support (3,), support size)``. A time limit over a large fleet restarts it
    some hundred times round the circle of rotations, each a pass over every robot."""
    n = xs.shape[0]
    sup = np.zeros(3, dtype=np.int64)
    cx, cy, r, m = xs[0], ys[0], 0.0, 1
    for i in range(1, n):
        if _d2(xs[i], ys[i], cx, cy) <= math.pow(r + tol, two):
            continue
        cx, cy, r, m = xs[i], ys[i], 0.0, 1
        sup[0] = i
        for j in range(i):
            if _d2(xs[j], ys[j], cx, cy) <= math.pow(r + tol, two):
                continue
            cx, cy, r = _circle2(xs[i], ys[i], xs[j], ys[j])
            sup[0], sup[1], m = i, j, 2
            for k in range(j):
                if _d2(xs[k], ys[k], cx, cy) > math.pow(r + tol, two):
                    cx, cy, r = _circle3(xs[i], ys[i], xs[j], ys[j], xs[k], ys[k], collinear_sin, two)
                    sup[0], sup[1], sup[2], m = i, j, k, 3
    return cx, cy, r, sup, m


KERNELS = (step_unicycle, seen_from, calibrated, alignment_rms, welzl) if AVAILABLE else ()


def warm() -> None:
    """Compile (or load from the disk cache) both kernels for the types the simulator passes."""
    if not AVAILABLE:
        return
    pose = np.zeros((2, 3))
    z = np.zeros(2)
    step_unicycle(pose, z, z + 1.0, 0.1, 1e-6)
    pix, heading, visible = seen_from(pose, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0)
    calibrated(pix, heading, visible, 1.0, 1.0, 0.0, 0.0)
    alignment_rms(z, z, z, z)
    welzl(z, z, 0.0, 1e-12, 2.0)
