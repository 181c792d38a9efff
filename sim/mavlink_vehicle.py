"""A simulated MAVLink vehicle: what a companion computer sees of a simple multicopter autopilot.

``skyherd vehicle`` (or ``python -m skyherd.sim.mavlink_vehicle``) speaks MAVLink 2 over any
pymavlink connection string (default ``udpout:127.0.0.1:14550``, where a companion listens with
``udpin:0.0.0.0:14550``), as ArduCopter or PX4 (``--autopilot``):

* HEARTBEAT at 1 Hz with armed flag and the flavour's custom mode;
* COMMAND_LONG: SET_MESSAGE_INTERVAL (LOCAL_POSITION_NED, ATTITUDE), COMPONENT_ARM_DISARM,
  DO_SET_MODE, NAV_TAKEOFF (ArduPilot, in GUIDED), NAV_LAND; each answered with COMMAND_ACK;
* SET_POSITION_TARGET_LOCAL_NED: position (+ velocity feed-forward) and yaw, in GUIDED/OFFBOARD;
* point-mass dynamics with speed and acceleration limits, rate-limited yaw;
* LOCAL_POSITION_NED and ATTITUDE at the requested intervals (none until asked);
* setpoint timeout -> hold; companion heartbeat lost -> failsafe hold; PX4 refuses OFFBOARD
  unless setpoints already stream;
* messages from system ids other than its own and the GCS's (255) are ignored;
* optional MAVLink 2 signing with a key file: unsigned messages are then refused;
* a TCP server (``tcpin:127.0.0.1:5760``, as SITL) that takes the next client when one leaves;
  a vehicle started again on the same port is an autopilot restart (on the ground, disarmed);
* ``ready_after_s``: like ArduCopter before its EKF uses GPS, GUIDED and arming are refused and
  "PreArm: EKF3 waiting for GPS" repeats every second until then;
* ArduPilot's LOITER as it flies with nobody on the sticks (``rc=False``, the default): the
  throttle sits at minimum, so it sinks at 2.5 m/s and lands. BRAKE holds position.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: MAVLink 2 (signing)

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from skyherd.protocol.mavlink_modes import (  # noqa: E402
    FLAVOURS, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED, Flavour)

log = logging.getLogger("skyherd.vehicle")
GCS_SYSID = 255
STEP_HZ = 50.0


def load_signing_key(path: str) -> bytes:
    """A 32-byte MAVLink 2 signing key: a file of 64 hex digits, or 32 raw bytes."""
    data = open(path, "rb").read().strip()
    try:
        key = bytes.fromhex(data.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = data
    if len(key) != 32:
        raise ValueError(f"{path}: a MAVLink 2 signing key is 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def _serve_one_client_after_another(conn) -> None:
    """pymavlink's TCP server keeps a client that closed (reads return nothing, forever): a
    companion that reconnects would never be heard. Like SITL, take the next one."""
    read = conn.recv

    def recv(n=None):
        data = read(n)
        if conn.port is not None and data == b"":
            conn.port.close()
            conn.port = None
            conn.fd = conn.listen.fileno()
        return data

    conn.recv = recv


@dataclass
class Limits:
    v_xy: float = 5.0  # m/s
    v_z: float = 2.5
    accel: float = 3.0  # m/s^2
    yaw_rate: float = math.radians(90)  # rad/s
    kp: float = 1.2  # position gain, 1/s


class SimulatedVehicle:
    """The autopilot. :meth:`run` serves until ``stop``; :meth:`go_silent` simulates a link loss."""

    def __init__(self, connection: str, flavour: Flavour, sysid: int = 1, setpoint_timeout_s: float | None = None,
                 companion_timeout_s: float = 3.0, signing_key: bytes | None = None, limits: Limits | None = None,
                 home_ned: tuple[float, float] = (0.0, 0.0), ready_after_s: float = 0.0, rc: bool = False):
        self.flavour = flavour
        self.ready_after_s = ready_after_s
        self.rc = rc  # a pilot holds the throttle centred (LOITER then holds height)
        self._next_prearm = 0.0
        self.sysid = sysid
        self.limits = limits or Limits()
        self.setpoint_timeout_s = setpoint_timeout_s or (0.5 if flavour.name == "px4" else 1.0)
        self.companion_timeout_s = companion_timeout_s
        self.conn = mavutil.mavlink_connection(connection, source_system=sysid, source_component=1,
                                               dialect="ardupilotmega")
        if isinstance(self.conn, mavutil.mavtcpin):
            _serve_one_client_after_another(self.conn)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)  # unsigned input is refused
        self.pos = [home_ned[0], home_ned[1], 0.0]  # NED, on the ground
        self.vel = [0.0, 0.0, 0.0]
        self.yaw = 0.0
        self.armed = False
        self.mode = "LOITER" if flavour.name == "ardupilot" else "POSCTL"
        self.target_pos: list[float] | None = None
        self.target_vel = [0.0, 0.0, 0.0]
        self.target_yaw: float | None = None
        self.last_setpoint = -math.inf
        self.stream_started = False  # setpoints seen in the current offboard session
        self.last_companion = -math.inf
        self.intervals: dict[int, float] = {}  # msg id -> seconds
        self._next_send: dict[int, float] = {}
        self.silent_until = 0.0
        self.ignored = 0  # messages from unexpected system ids
        self.events: list[str] = []
        self._boot = time.monotonic()

    # ---------------------------------------------------------------- outgoing
    def _send(self, fn, *args) -> None:
        if time.monotonic() >= self.silent_until:
            fn(*args)

    def go_silent(self, seconds: float) -> None:
        """Send nothing (and read nothing) for a while, as if the link were cut."""
        self.silent_until = time.monotonic() + seconds

    def _heartbeat(self) -> None:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        state = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        self._send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_QUADROTOR, self.flavour.autopilot, base,
                   self.flavour.custom_mode(self.mode), state)

    def _ack(self, command: int, result: int) -> None:
        self._send(self.conn.mav.command_ack_send, command, result)

    def _text(self, text: str) -> None:
        self.events.append(text)
        log.info("vehicle: %s", text)
        self._send(self.conn.mav.statustext_send, mav.MAV_SEVERITY_INFO, text.encode()[:50])

    def _streams(self, now: float) -> None:
        boot_ms = int((now - self._boot) * 1000) & 0xFFFFFFFF
        for msg_id, period in self.intervals.items():
            if now < self._next_send.get(msg_id, 0.0):
                continue
            self._next_send[msg_id] = now + period
            if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                self._send(self.conn.mav.local_position_ned_send, boot_ms, *self.pos, *self.vel)
            elif msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
                self._send(self.conn.mav.attitude_send, boot_ms, 0.0, 0.0, self.yaw, 0.0, 0.0, 0.0)

    # ---------------------------------------------------------------- incoming
    def ready(self, now: float | None = None) -> bool:
        """Past the EKF-not-ready period (``ready_after_s`` since start)."""
        return (time.monotonic() if now is None else now) - self._boot >= self.ready_after_s

    def _set_mode(self, mode: str) -> int:
        if mode == self.flavour.offboard and not self.ready():
            self._text(f"Mode change to {mode} failed: requires position")
            return mav.MAV_RESULT_FAILED
        if mode == self.flavour.offboard and self.flavour.needs_stream_before_offboard and \
                time.monotonic() - self.last_setpoint > self.setpoint_timeout_s:
            return mav.MAV_RESULT_DENIED  # PX4: no setpoint stream, no offboard
        if mode != self.mode:
            self._text(f"mode {self.mode} -> {mode}")
        self.mode = mode
        self.stream_started = mode == self.flavour.offboard and self.flavour.needs_stream_before_offboard
        if mode in (self.flavour.hold, "LOITER", "BRAKE"):
            self._hold_here()
        return mav.MAV_RESULT_ACCEPTED

    def _hold_here(self) -> None:
        self.target_pos = list(self.pos)  # hold: a position target here, no velocity
        self.target_vel = [0.0, 0.0, 0.0]
        self.target_yaw = None

    def _command(self, m) -> None:
        c = m.command
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, us = int(m.param1), m.param2
            if msg_id not in (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE):
                return self._ack(c, mav.MAV_RESULT_UNSUPPORTED)
            if us < 0:
                self.intervals.pop(msg_id, None)
            else:
                self.intervals[msg_id] = max(us, 1000.0) * 1e-6 if us > 0 else 0.1
            return self._ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = m.param1 > 0.5
            if arm and not self.ready():
                self._text("PreArm: EKF3 waiting for GPS")
                return self._ack(c, mav.MAV_RESULT_FAILED)
            if arm and self.mode not in (self.flavour.offboard, self.flavour.hold, "POSCTL"):
                return self._ack(c, mav.MAV_RESULT_DENIED)
            if arm != self.armed:
                self._text("armed" if arm else "disarmed")
            self.armed = arm
            if arm and self.target_pos is None:
                self._hold_here()
            return self._ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_DO_SET_MODE:
            mode = self.flavour.mode_from_params(m.param2, m.param3)
            return self._ack(c, mav.MAV_RESULT_DENIED if mode is None else self._set_mode(mode))
        if c == mav.MAV_CMD_NAV_TAKEOFF:
            if not (self.flavour.takeoff_by_command and self.armed and self.mode == self.flavour.offboard):
                return self._ack(c, mav.MAV_RESULT_DENIED)
            self.target_pos = [self.pos[0], self.pos[1], -abs(m.param7)]
            self.target_vel = [0.0, 0.0, 0.0]
            self._text(f"takeoff to {abs(m.param7):.1f} m")
            return self._ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_NAV_LAND:
            self._set_mode(self.flavour.land)
            return self._ack(c, mav.MAV_RESULT_ACCEPTED)
        self._ack(c, mav.MAV_RESULT_UNSUPPORTED)

    def _setpoint(self, m) -> None:
        if m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            return
        now = time.monotonic()
        self.last_setpoint = now
        if self.mode != self.flavour.offboard:
            return  # PX4 counts the stream before the switch; nobody follows it outside offboard
        self.stream_started = True
        mask = m.type_mask
        # Position given: track it (velocity as feed-forward). Velocity only: fly that velocity.
        self.target_pos = None if mask & 0b111 else [m.x, m.y, m.z]
        self.target_vel = [0.0, 0.0, 0.0] if mask & 0b111000 else [m.vx, m.vy, m.vz]
        if not mask & 1024:
            self.target_yaw = m.yaw

    def _handle(self, m) -> None:
        src = m.get_srcSystem()
        if src not in (self.sysid, GCS_SYSID):
            self.ignored += 1
            return
        kind = m.get_type()
        if kind == "HEARTBEAT":
            self.last_companion = time.monotonic()
        elif kind == "COMMAND_LONG" and m.target_system in (0, self.sysid):
            self._command(m)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system in (0, self.sysid):
            self._setpoint(m)

    # ---------------------------------------------------------------- dynamics
    def _prearm(self, now: float) -> None:
        """Before the EKF is ready, say so every second, as ArduCopter does; once, when it is."""
        if self._next_prearm < 0:
            return
        if self.ready(now):
            if self.ready_after_s > 0:
                self._text("EKF3 IMU0 is using GPS")
            self._next_prearm = -1.0
        elif now >= self._next_prearm:
            self._text("PreArm: EKF3 waiting for GPS")
            self._next_prearm = now + 1.0

    def _failsafes(self, now: float) -> None:
        if not self.armed:
            return
        if self.mode == self.flavour.offboard and self.stream_started and now - self.last_setpoint > self.setpoint_timeout_s:
            self._text("setpoint timeout: hold")
            self._set_mode(self.flavour.hold)
        seen = self.last_companion > -math.inf  # like ArduPilot's GCS failsafe: only once one was heard
        if seen and now - self.last_companion > self.companion_timeout_s and self.mode == self.flavour.offboard:
            self._text("companion heartbeat lost: failsafe hold")
            self._set_mode(self.flavour.hold)

    def step(self, dt: float) -> None:
        lim = self.limits
        if not self.armed:
            self.vel = [0.0, 0.0, 0.0]
            return
        sinking = self.mode == "LOITER" and self.flavour.name == "ardupilot" and not self.rc
        if self.mode == self.flavour.land:
            want = [0.0, 0.0, min(1.0, lim.v_z)]
        elif sinking:  # ArduCopter's LOITER with the throttle stick at minimum: down at 2.5 m/s
            want = [lim.kp * (self.target_pos[k] - self.pos[k]) for k in range(2)] + [2.5] \
                if self.target_pos is not None else [0.0, 0.0, 2.5]
        elif self.target_pos is None:
            want = list(self.target_vel)  # velocity control (zero when nothing was asked)
        else:
            want = [self.target_vel[k] + lim.kp * (self.target_pos[k] - self.pos[k]) for k in range(3)]
        # speed limits, then acceleration limit
        h = math.hypot(want[0], want[1])
        if h > lim.v_xy:
            want[0], want[1] = want[0] * lim.v_xy / h, want[1] * lim.v_xy / h
        want[2] = max(-lim.v_z, min(lim.v_z, want[2]))
        dv = [want[k] - self.vel[k] for k in range(3)]
        n = math.sqrt(sum(x * x for x in dv))
        if n > lim.accel * dt:
            dv = [x * lim.accel * dt / n for x in dv]
        self.vel = [self.vel[k] + dv[k] for k in range(3)]
        self.pos = [self.pos[k] + self.vel[k] * dt for k in range(3)]
        if self.pos[2] >= 0.0:  # the ground
            self.pos[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
            if self.mode == self.flavour.land or sinking:
                self.armed = False
                self._text("landed, disarmed")
        if self.target_yaw is not None:
            err = (self.target_yaw - self.yaw + math.pi) % (2 * math.pi) - math.pi
            self.yaw += max(-lim.yaw_rate * dt, min(lim.yaw_rate * dt, err))
            self.yaw = (self.yaw + math.pi) % (2 * math.pi) - math.pi

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / STEP_HZ
        next_step = next_hb = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            while True:
                try:
                    m = self.conn.recv_match(blocking=False)
                except Exception:  # a mangled or unsigned packet: pymavlink raises; drop it
                    continue
                if m is None:
                    break
                if m.get_type() == "BAD_DATA" or now < self.silent_until:
                    continue
                self._handle(m)
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + 1.0
            if now >= next_step:
                self._prearm(now)
                self._failsafes(now)
                self.step(period)
                next_step += period
                if next_step < now - 0.5:
                    next_step = now
            self._streams(now)
            stop.wait(0.002)
        self.conn.close()


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd vehicle", description=__doc__.splitlines()[0])
    parser.add_argument("--mavlink", default="udpout:127.0.0.1:14550", help="pymavlink connection string")
    parser.add_argument("--autopilot", choices=sorted(FLAVOURS), default="ardupilot", help="which autopilot to imitate")
    parser.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    parser.add_argument("--signing-key", metavar="FILE", help="require MAVLink 2 signing with this 32-byte key")
    parser.add_argument("--setpoint-timeout", type=float, default=None, metavar="S",
                        help="hold when offboard setpoints stop for this long (default 1 s, PX4 0.5 s)")
    parser.add_argument("--companion-timeout", type=float, default=3.0, metavar="S",
                        help="failsafe hold when the companion's heartbeat stops for this long (default 3 s)")
    parser.add_argument("--home", default="0,0", metavar="X,Y",
                        help="where it stands at start, world metres (x east, y north); default 0,0")
    parser.add_argument("--scenario", default=None,
                        help="start where this scenario's trajectory starts (overrides --home)")
    parser.add_argument("--camera", default=None, metavar="NAME",
                        help="with --scenario: where that one of its [[cameras]] starts (default: the first)")
    parser.add_argument("--log-level", default="INFO")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    import signal

    args = args or build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s %(message)s")
    key = load_signing_key(args.signing_key) if args.signing_key else None
    x, y = (float(v) for v in args.home.split(","))
    if args.scenario:
        from skyherd.sim.scenario import World, load

        try:
            x, y, _ = World.from_scenario(load(args.scenario)).for_camera(args.camera).trajectory.pose(0.0)
        except ValueError as exc:  # ScenarioError: no such camera
            raise SystemExit(f"skyherd vehicle: {exc}") from None
    vehicle = SimulatedVehicle(args.mavlink, FLAVOURS[args.autopilot], args.sysid, args.setpoint_timeout,
                               args.companion_timeout, key, home_ned=(y, x))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    log.info("vehicle: %s on %s, sysid %d%s", args.autopilot, args.mavlink, args.sysid, ", signing" if key else "")
    vehicle.run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
