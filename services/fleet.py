"""``skyherd fleet``: the simulated robots. Per-robot velocity commands in, unicycle poses out.

Integrates eq. (8) at a fixed rate in real time (or ``--speed`` times faster) and publishes the
ground truth, which only the simulated camera and telemetry read, never the controller. Like
real robot firmware, a robot whose last command is older than ``--firmware-timeout`` stops on its
own; the bridge's watchdog is the first line, this is the second, and the only one when the
bridge itself (or the router) is lost: 0.15 s, so that every robot is at zero within 200 ms of
any control loss (the bridge sends at least every 0.1 s while it lives: commands at the frame
rate, zeros every 0.1 s while they are stale).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from skyherd.protocol.keys import Keys, robot_id_of
from skyherd.protocol.messages import RobotStates, VelocityCommand
from skyherd.sim.kinematics import step_unicycle
from skyherd.sim.scenario import World, load

from .core.safety import scale_into_limits
from .telemetry import Telemetry, log_truth

TELEMETRY_EVERY: int = 5  # truth goes out at 50 Hz; the world view needs 10
from .runtime import Runtime, add_common_args, log, serve, setup_logging, zenoh_config

STEP_HZ: float = 100.0
FIRMWARE_TIMEOUT_S: float = 0.15  # was 0.5: a lost bridge left the robots moving 480 ms
TRUTH_HZ: float = 50.0


class FleetService:
    name = "fleet"

    def __init__(self, rt: Runtime, world: World, speed: float = 1.0, firmware_timeout_s: float = FIRMWARE_TIMEOUT_S,
                 step_hz: float = STEP_HZ, truth_hz: float = TRUTH_HZ, zenoh_commands: bool = True):
        self.rt = rt
        self.world = world
        self.speed = speed
        self.firmware_timeout_s = firmware_timeout_s
        self.step_hz = step_hz
        self.truth_every = max(1, int(round(step_hz / truth_hz)))
        self.ids = list(range(world.n))
        # What the robots can do, applied here as a robot's firmware would: whatever arrives on
        # robot/<id>/cmd (a bridge, or anyone else) moves no robot beyond it.
        c, r = world.scenario.controller, world.scenario.robots
        self.limits = (c.v_max_mps, c.omega_max_rps,
                       (r.wheel_base_m, r.wheel_max_mps) if r.wheel_base_m and r.wheel_max_mps else None)
        self.pose = world.initial_pose.copy()
        self.v = np.zeros(world.n)
        self.omega = np.zeros(world.n)
        self._cmd_v = np.zeros(world.n)
        self._cmd_w = np.zeros(world.n)
        self._cmd_at = np.full(world.n, -np.inf)  # monotonic time of the last command
        self._clamped_at = -np.inf  # the last command beyond the robots' limits
        self._lock = threading.Lock()
        self.sim_time = 0.0
        self._truth = rt.publisher(rt.keys.truth, RobotStates)
        if zenoh_commands:  # else the commands come another way (ROS 2 topics: services/ros2_fleet.py)
            rt.subscribe(rt.keys.robot_cmd_all, VelocityCommand, self._on_command)

    def _on_command(self, cmd: VelocityCommand, key: str) -> None:
        rid = robot_id_of(key)
        if rid != cmd.robot:
            self.rt.reject(key, f"command for robot {cmd.robot} arrived on the key of robot {rid}")
            return
        if not 0 <= rid < len(self.ids):
            self.rt.reject(key, f"unknown robot id {rid} (fleet has 0..{len(self.ids) - 1})", "unknown_robot")
            return
        self.accept(rid, cmd.v, cmd.omega, key)

    def accept(self, rid: int, v_cmd: float, w_cmd: float, key: str) -> None:
        """One robot's velocity, as its firmware takes it: finite, within the limits."""
        if not (np.isfinite(v_cmd) and np.isfinite(w_cmd)):
            self.rt.reject(key, f"non-finite velocity for robot {rid}")
            return
        v, w = scale_into_limits(v_cmd, w_cmd, *self.limits)
        if (v, w) != (v_cmd, w_cmd):
            self.rt.counters["clamped"] += 1  # the bridge limits too: this counts what got past it
            self._clamped_at = time.monotonic()
        with self._lock:
            self._cmd_v[rid] = v
            self._cmd_w[rid] = w
            self._cmd_at[rid] = time.monotonic()

    def state(self) -> RobotStates:
        p = self.pose
        return RobotStates(sim_time_s=self.sim_time, stamp_ns=time.time_ns(), ids=self.ids, x=p[:, 0].tolist(),
                           y=p[:, 1].tolist(), phi=p[:, 2].tolist(), v=self.v.tolist(), omega=self.omega.tolist())

    def step(self, dt_wall: float) -> None:
        now = time.monotonic()
        with self._lock:
            fresh = now - self._cmd_at <= self.firmware_timeout_s
            lapsed = int(np.count_nonzero(~fresh & ((self.v != 0.0) | (self.omega != 0.0))))
            if lapsed:  # moving robots whose commands stopped coming: their own timeout stops them
                self.rt.counters["firmware_stops"] += lapsed
            self.v = np.where(fresh, self._cmd_v, 0.0)
            self.omega = np.where(fresh, self._cmd_w, 0.0)
        dt = dt_wall * self.speed
        self.pose = step_unicycle(self.pose, self.v, self.omega, dt)
        self.sim_time += dt

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.step_hz
        next_t = time.monotonic()
        k = 0
        self._truth.put(self.state())
        while not stop.is_set():
            next_t += period
            self.step(period)
            k += 1
            if k % self.truth_every == 0:
                # Health: commands beyond what the robots can do mean a bridge set up with other
                # limits, or someone else on robot/<id>/cmd (issue 11 M1 looked "ok").
                recent = time.monotonic() - self._clamped_at < 10.0
                self.rt.degraded = recent
                self.rt.detail = (f"commands beyond the robots' limits arrived ({self.rt.counters['clamped']} "
                                  "clamped): another publisher on robot/<id>/cmd, or a bridge with other limits?"
                                  if recent else "")
                state = self.state()
                self._truth.put(state)
                if k % (self.truth_every * TELEMETRY_EVERY) == 0:
                    self.rt.telemetry.submit(log_truth, state, self.world.target_shape_m,
                                             self.world.scenario.robots.footprint_radius_m)
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            elif delay < -0.25:  # fell far behind (machine suspended?): do not try to catch up
                self.rt.counters["overruns"] += 1
                next_t = time.monotonic()


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd fleet", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    parser.add_argument("--firmware-timeout", type=float, default=FIRMWARE_TIMEOUT_S, metavar="S",
                        help=f"a robot stops by itself when its last command is older (default {FIRMWARE_TIMEOUT_S} s)")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    world = World.from_scenario(load(args.scenario), args.seed)

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args("fleet", args)
        with Runtime("fleet", Keys(args.fleet), zenoh_config(args), telemetry=telemetry) as rt:
            log.info("fleet: %d robots, speed x%g", world.n, args.speed)
            FleetService(rt, world, args.speed, args.firmware_timeout).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
