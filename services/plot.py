"""A PNG of a simulated run in the spirit of the paper's Figs. 5-6."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from skyherd.sim.camera import CameraPose, footprint_in_view

from .core.homography import rigid_placement
from .simulation import SimResult

_ENTRIES = ("h11", "h12", "h13", "h23")


def plot_run(result: SimResult, path: str | Path, compare: SimResult | None = None) -> Path:
    """Write the figure: top view, image-plane traces, v and omega, homography entries
    (desired thick, pairwise thin), minimum distance and formation error. ``compare`` (the same
    scenario with avoidance switched the other way) adds its top view and distance curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.trace
    t_cmd = np.asarray(tr.t[:-1])
    t_all = np.asarray(tr.t)
    n = result.robots
    colors = plt.cm.tab20(np.linspace(0, 1, max(n, 2))) if n > 10 else plt.cm.tab10(np.arange(n) % 10)

    fig, axes = plt.subplots(2, 4, figsize=(20, 9.5), constrained_layout=True)
    fig.suptitle(f"skyherd simulate {result.scenario}: {n} robots, avoidance {result.method if result.avoidance else 'off'}  "
                 f"| error {result.formation_error_m:.3f} m, converged "
                 f"{'never' if result.converged_s is None else f'{result.converged_s:.1f} s'}, "
                 f"min distance {result.min_distance_m:.2f} m, collisions {result.collisions}", fontsize=12)

    def top_view(ax, res: SimResult, title: str) -> None:
        p = np.asarray(res.trace.pose)
        c = np.asarray(res.trace.camera)
        if res.trace.cameras:  # several cameras (or one keeping its robots in view): each path and view
            rigs = np.asarray(res.trace.cameras)  # (T, C, 4)
            shades = plt.cm.Set2(np.arange(rigs.shape[1]) % 8)
            for j, rig in enumerate(res.world.cameras):
                path = rigs[:, j]
                ax.plot(path[:, 0], path[:, 1], color=shades[j], lw=1)
                ax.plot(path[0, 0], path[0, 1], "s", mfc="none", mec=shades[j], ms=9)
                for k, alpha, label in ((0, 0.18, "view at t=0"), (-1, 0.0, "view at the end")):
                    fov = footprint_in_view(rig.intrinsics, CameraPose(*path[k]))
                    if alpha:
                        ax.fill(fov[:, 0], fov[:, 1], color=shades[j], alpha=alpha, lw=0, label=f"{rig.name} {label}")
                    else:
                        ax.plot(*np.vstack([fov, fov[:1]]).T, color=shades[j], lw=1, ls=":",
                                label=f"{rig.name} {label}")
            c = np.vstack([rigs[:, :, :2].reshape(-1, 2)]
                          + [footprint_in_view(r.intrinsics, CameraPose(*rigs[k, j])) for j, r in enumerate(res.world.cameras)
                             for k in (0, -1)])
        else:
            ax.plot(c[:, 0], c[:, 1], color="0.5", lw=1, label="camera")
            ax.plot(c[0, 0], c[0, 1], "s", mfc="none", mec="0.3", ms=9)
            ax.plot(c[0, 0], c[0, 1], "o", mfc="none", mec="0.3", ms=5)
            fov = footprint_in_view(res.world.intrinsics, CameraPose(*c[0], res.world.scenario.camera.height_m))
            ax.fill(fov[:, 0], fov[:, 1], color="0.8", alpha=0.25, lw=0, label="camera view at t=0")
        for k in range(n):
            ax.plot(p[:, k, 0], p[:, k, 1], color=colors[k], lw=2)
            for pose, face in ((p[0, k], "none"), (p[-1, k], colors[k])):
                ax.plot(*pose[:2], "o", mec=colors[k], mfc=face, ms=7)
                ax.plot([pose[0], pose[0] - 0.5 * np.sin(pose[2])], [pose[1], pose[1] + 0.5 * np.cos(pose[2])],
                        color="k", lw=1)
        if n <= 8:  # beyond, the polygon through the ids is only clutter
            ax.plot(*np.vstack([p[0, :, :2], p[0, :1, :2]]).T, "--", color="0.4", lw=0.8, label="initial")
        goal = rigid_placement(res.trace.pose[-1][:, :2], res.world.target_shape_m)
        ax.plot(goal[:, 0], goal[:, 1], "x", color="k", ms=8, label="target (placed)")
        pts = np.vstack([p[:, :, :2].reshape(-1, 2), c[:, :2]])
        lo, hi = pts.min(axis=0) - 1.5, pts.max(axis=0) + 1.5
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7, loc="best")

    top_view(axes[0, 0], result, f"top view, avoidance {result.method if result.avoidance else 'off'}")
    if compare is not None:
        top_view(axes[1, 0], compare, f"top view, avoidance {compare.method if compare.avoidance else 'off'}")
    else:
        axes[1, 0].axis("off")

    ax = axes[0, 1]
    img = np.asarray(tr.image)
    for k in range(n):
        ax.plot(img[:, k, 0], img[:, k, 1], color=colors[k], lw=1)
    tgt = result.world.target_image
    ax.plot(tgt[:, 0], tgt[:, 1], "kx", ms=8, label="target image")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_title("image plane (calibrated; y down)" if not tr.cameras
                 else f"image plane of {result.world.cameras[0].name} (calibrated; y down)")
    ax.legend(fontsize=7)

    v, w = np.asarray(tr.v), np.asarray(tr.omega)
    for ax, data, label in ((axes[0, 2], v, "v (m/s)"), (axes[0, 3], w, "omega (rad/s)")):
        for k in range(n):
            ax.plot(t_cmd, data[:, k], color=colors[k], lw=1)
        ax.set_title(label)
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)

    ax = axes[1, 1]
    hd = np.asarray(tr.hd)
    entry_colors = ("C0", "C1", "C2", "C3")
    if tr.pairwise:
        pw = np.asarray(tr.pairwise)  # (T, M, 4)
        for e in range(4):
            ax.plot(t_cmd, pw[:, :, e], color=entry_colors[e], lw=0.4, alpha=0.35)
    for e in range(4):
        ax.plot(t_cmd, hd[:, e], color=entry_colors[e], lw=2.5, label=_ENTRIES[e])
    lo, hi = np.nanpercentile(hd, [0, 100])
    ax.set_ylim(min(lo, -1.2) - 0.2, max(hi, 1.2) + 0.2)
    ax.set_title("homography entries: desired (thick), pairwise (thin)")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=7, ncol=4)
    ax.grid(alpha=0.3)

    ax = axes[1, 2]
    ax.plot(t_all, tr.min_distance, color="C0", lw=1.5, label=f"avoidance {result.method if result.avoidance else 'off'}")
    if compare is not None:
        ax.plot(compare.trace.t, compare.trace.min_distance, color="C3", lw=1.5,
                label=f"avoidance {compare.method if compare.avoidance else 'off'}")
    ax.axhline(result.safety_radius_m, color="k", ls="--", lw=1, label="safety radius")
    ax.axhline(2 * result.world.scenario.robots.footprint_radius_m, color="r", ls=":", lw=1, label="contact")
    ax.set_title("minimum inter-robot distance (m)")
    ax.set_xlabel("t (s)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)

    ax = axes[1, 3]
    ax.semilogy(t_all, np.maximum(tr.formation_error, 1e-6), color="C2", lw=1.5)
    ax.axhline(result.tolerance_m, color="k", ls="--", lw=1, label="tolerance")
    if result.converged_s is not None:
        ax.axvline(result.converged_s, color="C2", ls=":", lw=1, label="converged")
    ax.set_title("formation error (m, after rigid alignment)")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
