"""``skyherd run``: the whole multi-process stack for a while, then a report."""

from __future__ import annotations

import time

from skyherd.sim.scenario import World, load

from skyherd.deploy.launcher import ProcessStack
from skyherd.deploy.monitor import observe


class Progress:
    """What a running stack is doing, while it does it: the phase (waiting for the stack,
    the drone's takeoff, converging, in formation), the elapsed time and the formation error.
    On a terminal one updating line; otherwise a plain line every ``every_s`` seconds (a log
    or a CI console must show a working stack from a hung one too)."""

    def __init__(self, name: str, duration_s: float, tolerance_m: float, mon, tty: bool, every_s: float = 5.0,
                 out=None):
        import sys

        self.name, self.duration_s, self.tolerance_m, self.mon = name, duration_s, tolerance_m, mon
        self.out = out or sys.stderr
        self.every_s = every_s
        self._last_line = -float("inf")
        self.bar = None
        if tty:
            from skyherd.services.progress import progress_bar

            self.bar = progress_bar(total=round(duration_s), unit="s", desc=f"run {name}", leave=False, file=self.out,
                                    bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} s [{elapsed}<{remaining}]{postfix}")

    def phase(self) -> tuple[str, float | None]:
        o = self.mon.obs
        err = o.error[-1] if o.error else None
        drone = o.last_drone
        said = o.health["drone"].detail if "drone" in o.health else ""
        if said and not said.startswith("mission"):  # why a real vehicle is not flying yet, in its words
            return f"drone {said[:100]}", err
        if drone is not None and drone.phase != "mission":
            return f"drone {drone.phase}", err
        away = [f"{c} {d.phase}" for c, d in sorted(o.drones.items()) if d.phase != "mission"]
        if away and not o.ack_seqs:  # several drones: the ones not on station yet
            return f"drones {', '.join(away)}", err
        if not o.sim_t and not o.ack_seqs:
            return "starting the services", err
        if not o.ack_seqs:
            return "waiting for the first command", err
        if err is None:
            return "waiting for the fleet", err
        return ("in formation" if err < self.tolerance_m else "converging"), err

    def update(self, elapsed_s: float) -> None:
        phase, err = self.phase()
        err_s = "-" if err is None else f"{err:.3f} m"
        if self.bar is not None:
            self.bar.set_postfix_str(f"{phase}, error {err_s}", refresh=False)
            self.bar.n = min(round(elapsed_s), self.bar.total)
            self.bar.refresh()
        elif elapsed_s - self._last_line >= self.every_s or elapsed_s >= self.duration_s:
            self._last_line = elapsed_s
            print(f"run {self.name}: {elapsed_s:4.0f} / {self.duration_s:.0f} s  {phase}, formation error {err_s}",
                  file=self.out, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_stack(scenario: str, duration_s: float, speed: float = 1.0, fleet: str = "run", tty: bool = False,
              extra: dict[str, list[str]] | None = None, drone: bool = True, autopilot: str = "ardupilot",
              telemetry=None, mavlink_url: str | None = None, ros2=None) -> dict:
    """Start every service as a process on a private port, observe for ``duration_s`` wall
    seconds, stop them, and report (see :meth:`Monitor.report`); progress on stderr meanwhile
    (an updating line when ``tty``, else a line every 5 s). ``telemetry``: a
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
        from skyherd.services.target import load_target, target_shape_m

        shape = target_shape_m(load_target(ctl_flags[ctl_flags.index("--target") + 1]), world.n)
    stack = ProcessStack(scenario, fleet=fleet, speed=speed, extra=extra, drone=drone, autopilot=autopilot,
                         telemetry=telemetry, mavlink_url=mavlink_url, ros2=ros2).start()
    try:
        rt, mon = observe(stack.endpoint, fleet, shape)
    except BaseException:
        stack.close()
        raise
    try:
        report_progress = Progress(sc.name, duration_s, sc.metrics.tolerance_m, mon, tty=tty)
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            time.sleep(min(1.0, left))
            report_progress.update(duration_s - max(left - 1.0, 0.0))
        report_progress.close()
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
                   "drone": (f"mavlink {mavlink_url}" if mavlink_url else f"mavlink ({autopilot}, simulated)" if drone
                             else "trajectory"),
                   "camera": "pixels (rendered, ArUco)" if "render" in camera_flags else "projection (no pixels)",
                   "robots": "simulated" if ros2 is None else f"ROS 2 (domain {ros2.domain_id}, {ros2.discovery})"})
    return report
