"""``skyherd run``: the whole multi-process stack for a while, then a report."""

from __future__ import annotations

import time

from skyherd.sim.scenario import World, load

from .launcher import ProcessStack
from .monitor import observe


def run_stack(scenario: str, duration_s: float, speed: float = 1.0, fleet: str = "run", progress: bool = False,
              extra: dict[str, list[str]] | None = None, drone: bool = True, autopilot: str = "ardupilot",
              telemetry=None) -> dict:
    """Start every service as a process on a private port, observe for ``duration_s`` wall
    seconds, stop them, and report (see :meth:`Monitor.report`). ``telemetry``: a
    TelemetryPlan; with ``save_to`` the services' recordings end up merged there."""
    import tempfile

    tmp = None
    if telemetry is not None and telemetry.save_to and not telemetry.save_dir:
        tmp = tempfile.TemporaryDirectory(prefix="skyherd-rrd-")
        telemetry.save_dir = tmp.name
    sc = load(scenario)
    world = World.from_scenario(sc)
    shape = world.target_shape_m
    ctl_flags = (extra or {}).get("controller", [])
    if "--target" in ctl_flags:  # the formation error is measured against what the controller drives to
        from .target import load_target, target_shape_m

        shape = target_shape_m(load_target(ctl_flags[ctl_flags.index("--target") + 1]), world.n)
    stack = ProcessStack(scenario, fleet=fleet, speed=speed, extra=extra, drone=drone, autopilot=autopilot,
                         telemetry=telemetry).start()
    try:
        rt, mon = observe(stack.endpoint, fleet, shape)
    except BaseException:
        stack.close()
        raise
    try:
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=round(duration_s), unit="s", desc=f"run {sc.name}", leave=False)
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            time.sleep(min(1.0, left))
            if bar is not None:
                err = mon.obs.error[-1] if mon.obs.error else float("nan")
                bar.set_postfix(error_m=f"{err:.3f}", refresh=False)
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        stack.close()  # services send a last health report as they stop
        time.sleep(0.3)
        report = mon.report(sc.metrics.tolerance_m)
        rt.close()
    if telemetry is not None and telemetry.save_to:
        try:
            report["recording"] = telemetry.finish()
        finally:
            if tmp is not None:
                tmp.cleanup()
    camera_flags = (extra or {}).get("camera", [])
    report.update({"scenario": sc.name, "duration_s": duration_s, "speed": speed,
                   "drone": f"mavlink ({autopilot})" if drone else "trajectory",
                   "camera": "pixels (rendered, ArUco)" if "render" in camera_flags else "projection (no pixels)"})
    return report
