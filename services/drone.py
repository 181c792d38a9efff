"""``skyherd drone``: the MAVLink adapter a companion computer runs next to ArduPilot or PX4.

It speaks MAVLink 2 through pymavlink (``--mavlink udpin:0.0.0.0:14550``, ``tcp:HOST:5760``, a
serial device ``/dev/ttyAMA0,921600``): heartbeat at 1 Hz; SET_MESSAGE_INTERVAL for
LOCAL_POSITION_NED and ATTITUDE; GUIDED (ArduPilot) or OFFBOARD (PX4, setpoints streaming before
the switch); arm; take off to the mission height; then the scenario's planar trajectory (circle,
spiral, waypoints, hold; yaw as configured) as SET_POSITION_TARGET_LOCAL_NED at 20 Hz, height
constant. It publishes the drone pose over Zenoh. If the vehicle's heartbeat stops for 3 s the
vehicle is reported lost and the robots are held (an e-stop with source ``drone``); when it comes
back the flight resumes where it stopped. On shutdown it holds (or lands, ``--on-exit land``).

Frames: the world is x east, y north (metres); MAVLink's local frame is NED. A camera whose image
top is the drone's nose has image yaw ``-yaw_ned`` in skyherd's convention (``sim.camera``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from collections import deque

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: MAVLink 2 (signing)

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from skyherd.protocol.mavlink_modes import FLAVOURS, MAV_MODE_FLAG_SAFETY_ARMED, Flavour, flavour_of  # noqa: E402
from skyherd.protocol.messages import Detections, DronePose, EStop  # noqa: E402
from skyherd.sim.mavlink_vehicle import load_signing_key  # noqa: E402
from skyherd.sim.scenario import World, camera_specs, load  # noqa: E402
from skyherd.sim.trajectory import Trajectory  # noqa: E402

from .telemetry import Telemetry, log_drone

TELEMETRY_EVERY: int = 5  # poses go out at 50 Hz; the world view needs 10
from .runtime import Runtime, add_camera_arg, add_common_args, log, one_camera, serve, setup_logging, zenoh_config  # noqa: E402

COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1: the only component whose mode counts
RESUME_AFTER_S = 1.0  # paused, the vehicle back in the offboard mode this long: resume
PAUSE_AFTER_S = 0.5  # on mission, the vehicle out of it over heartbeats this far apart: pause
LOST_AFTER_S = 3.0
TRACKING_KEEP = 30_000  # tracking errors kept: the last 10 min at 50 Hz
READY_TIMEOUT_S = 180.0  # configuring this long: a clear error (SITL's EKF alone takes ~40 s)
TRANSIT_MIN_M = 0.5  # farther than this from the trajectory once on station: fly there first
RECONNECT_MIN_S = 0.5  # a TCP or serial link that went away is reopened after this, doubling...
RECONNECT_MAX_S = 5.0  # ...up to this
SETPOINT_HZ = 20.0
STREAM_INTERVAL_US = 20_000  # 50 Hz pose
# Position + velocity feed-forward + yaw; ignore acceleration and yaw rate.
TYPE_MASK_POS_VEL_YAW = 64 | 128 | 256 | 2048


def world_to_ned(x: float, y: float, height: float) -> tuple[float, float, float]:
    return y, x, -height


def ned_to_world(n: float, e: float, d: float) -> tuple[float, float, float]:
    return e, n, -d


class LinkDown(ConnectionError):
    """The link to the vehicle went away: the TCP peer closed it or the serial device vanished."""


def open_link(connection: str, source_system: int, signing_key: bytes | None = None):
    """A pymavlink connection that *says* when it breaks. pymavlink's TCP link prints "EOF on
    TCP socket" and returns nothing, forever, once the autopilot restarts (404 MB of log in
    90 s, issue 13); here its EOF and reset raise :class:`LinkDown` and the caller reopens it.
    TCP connects once (no pymavlink retry loop sleeping inside our link thread)."""
    kw = {"retries": 0} if connection.startswith("tcp:") else {}
    conn = mavutil.mavlink_connection(connection, source_system=source_system, source_component=COMPANION_COMPONENT,
                                      dialect="ardupilotmega", **kw)
    if hasattr(conn, "handle_eof"):
        def broken(*_args):
            raise LinkDown(f"{connection}: the vehicle closed the connection")

        conn.handle_eof = conn.handle_disconnect = broken
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True)
    return conn


class KeepInView:
    """``trajectory.keep_in_view`` on a real flight: every camera's latest detections (this
    drone's own and the others', to know which robots it answers for and which tie its view to
    theirs, :class:`~.core.multicam.Responsibility`), stepped at the setpoint rate into an offset
    and a height (:class:`~.core.viewkeeping.ViewKeeper`)."""

    MAX_AGE_S = 0.5  # older detections count as not seen

    def __init__(self, rt: Runtime, me: str | None, cameras: list[str | None], robots: int, params):
        from .core.multicam import Responsibility
        from .core.viewkeeping import ViewKeeper

        self.me = cameras.index(me)
        self.n = robots
        self.keeper = ViewKeeper(params)
        self._points = [np.full(robots, complex("nan")) for _ in cameras]
        self._at = [-math.inf] * len(cameras)
        self._boxes: list = [None] * len(cameras)
        self._duty = None
        self._make_duty = Responsibility
        self._lock = threading.Lock()
        for c, name in enumerate(cameras):
            rt.subscribe(rt.keys.for_camera(name).detections, Detections, lambda det, _k, c=c: self._on(c, det))

    def _on(self, c: int, det: Detections) -> None:
        z = np.full(self.n, complex("nan"))
        ids = np.asarray(det.ids, dtype=np.int64)
        ok = (ids >= 0) & (ids < self.n)
        z[ids[ok]] = np.asarray(det.x)[ok] + 1j * np.asarray(det.y)[ok]
        with self._lock:
            self._points[c], self._at[c] = z, time.monotonic()
            if det.view is not None:
                self._boxes[c] = tuple(det.view)

    def step(self, yaw: float, dt: float) -> None:
        with self._lock:
            now = time.monotonic()
            pts = [p if now - at <= self.MAX_AGE_S else np.full(self.n, complex("nan"))
                   for p, at in zip(self._points, self._at)]
            mine = self._boxes[self.me]
            if mine is None:
                return  # no frame of ours yet: nothing to keep
            boxes = [b or mine for b in self._boxes]  # (a camera not heard from sees nothing anyway)
            if self._duty is None:
                self._duty = self._make_duty(self.n, boxes)
            self._duty.boxes = boxes
            self._duty.update(pts, dt)
            kept = self._duty.kept(pts, self.me)
            self.keeper.follow(np.where(kept, pts[self.me], complex("nan")), boxes[self.me], yaw, dt)


class DroneAdapter:
    name = "drone"

    def __init__(self, rt: Runtime | None, connection: str, trajectory: Trajectory, height_m: float,
                 autopilot: str = "auto", target_system: int = 1, signing_key: bytes | None = None,
                 on_exit: str = "hold", lost_after_s: float = LOST_AFTER_S, source_system: int | None = None,
                 intrinsics=None, origin="takeoff", transit_speed_mps: float = 2.0,
                 ready_timeout_s: float = READY_TIMEOUT_S, hold_fleet: bool = True,
                 keep: KeepInView | None = None):
        self.rt = rt
        self.keep = keep  # keep_in_view: its offset and height go on top of the trajectory
        # One camera: a lost vehicle holds every robot (no frames come). One of several: only
        # its camera goes silent, and the controller holds just the robots no other camera sees.
        self.hold_fleet = hold_fleet
        self.intrinsics = intrinsics  # only to draw the camera's field of view in telemetry
        self._poses = 0
        self.trajectory = trajectory
        self.height_m = height_m
        self.forced_flavour: Flavour | None = None if autopilot == "auto" else FLAVOURS[autopilot]
        self.flavour: Flavour | None = self.forced_flavour
        self.target_system = target_system
        self.on_exit = on_exit
        self.lost_after_s = lost_after_s
        self.ready_timeout_s = ready_timeout_s
        self.transit_speed_mps = transit_speed_mps
        # world = local - offset (x east, y north): where the trajectory sits in the vehicle's frame
        if origin == "home":
            self.offset: tuple[float, float] | None = (0.0, 0.0)
        elif origin == "takeoff":
            self.offset = None  # fixed when the vehicle's position is first known
        else:
            self.offset = (float(origin[0]), float(origin[1]))
        self.transit_s = 0.0  # time spent flying to the trajectory (not the mission's tracking)
        self.vehicle_says = ""  # the vehicle's last STATUSTEXT
        self._says_at = -math.inf
        self._why = ""  # why the vehicle is not on station yet
        self._configuring_since = time.monotonic()
        # A companion computer usually shares the vehicle's system id (component 191, onboard computer).
        self.source_system = target_system if source_system is None else source_system
        self.connection = connection
        self._signing_key = signing_key
        self.conn = None  # the open link, None while it is down (TCP peer gone, serial unplugged)
        self.link_drops = 0
        self._link_error = ""
        self._retry_in = RECONNECT_MIN_S
        self._retry_at = 0.0
        self._attempts = 0
        try:
            self.conn = self._open()  # udpin binds at once: the vehicle's first datagrams are not lost
        except OSError as exc:
            self._link_down(exc)
        self.phase = "connecting"
        self._why_logged = ""
        self._said: set[str] = set()  # STATUSTEXTs logged since the last mission start
        self.last_heartbeat = -math.inf
        self.vehicle_mode = ""
        self.armed = False
        self.ours_since: float | None = None  # heartbeats armed in the offboard mode since
        self.other_since: float | None = None  # heartbeats in another mode (or disarmed) since
        self._peer = None  # the vehicle's address, once heard (udpin links)
        self.ned = (0.0, 0.0, 0.0)
        self.speed = 0.0  # horizontal, m/s
        self.yaw_ned = 0.0
        self.have_position = False
        self.mission_t = 0.0  # trajectory time, frozen while the vehicle is lost
        self.setpoint: tuple[float, float, float, float, float, float, float] | None = None  # n e d vn ve vd yaw
        self.tracking_errors: deque[float] = deque(maxlen=TRACKING_KEEP)
        self.ignored = 0
        self.input_errors = 0
        self.lost_count = 0
        self._acks: dict[int, int] = {}
        self._ack_event = threading.Condition()
        self._link_stop = threading.Event()
        self._send_lock = threading.Lock()  # pymavlink's sequence counter is not thread-safe
        self._pose_pub = rt.publisher(rt.keys.drone_pose, DronePose) if rt else None
        self._estop_pubs = {e: rt.publisher(rt.keys.estop("drone", e), EStop) for e in (True, False)} if rt else None

    def _open(self):
        return open_link(self.connection, self.source_system, self._signing_key)

    def _link_down(self, exc: BaseException) -> None:
        """The link broke (or would not open): drop it and reopen it later, backing off."""
        with self._send_lock:
            conn, self.conn = self.conn, None
        if conn is not None:
            self.link_drops += 1
            try:
                conn.close()
            except OSError:
                pass
            log.warning("drone: link to the vehicle down (%s): reopening it", exc)
            self._retry_in = RECONNECT_MIN_S
            self._attempts = 0
        self._link_error = str(exc) or type(exc).__name__
        self._retry_at = time.monotonic() + self._retry_in
        self._retry_in = min(2.0 * self._retry_in, RECONNECT_MAX_S)

    def _reopen(self) -> None:
        self._attempts += 1
        try:
            conn = self._open()
        except OSError as exc:
            if self._attempts in (1, 10) or self._attempts % 60 == 0:
                log.warning("drone: cannot open %s (%s); attempt %d, retrying every %.0f s at most", self.connection,
                            exc, self._attempts, RECONNECT_MAX_S)
            self._link_down(exc)
            return
        with self._send_lock:
            self.conn = conn
        self._peer = None
        self._retry_in = RECONNECT_MIN_S
        self._link_error = ""
        log.info("drone: link to %s open%s", self.connection, f" after {self._attempts} attempts" if self._attempts > 1 else "")

    def _send(self, method: str, *args) -> bool:
        """One message out; False (and the link marked down) when it cannot go."""
        with self._send_lock:
            conn = self.conn
            if conn is None:
                return False
            try:
                getattr(conn.mav, method)(*args)
                return True
            except OSError as exc:
                error = exc
        self._link_down(error)
        return False

    @property
    def link_state(self) -> str:
        if self.conn is not None:
            return "up"
        return f"down ({self._link_error}), reopening in {max(self._retry_at - time.monotonic(), 0.0):.1f} s"

    # ------------------------------------------------------------------ link thread
    def _link(self) -> None:
        """Heartbeat out at 1 Hz, setpoints out at 20 Hz while streaming, everything in; a link
        that breaks is reopened with backoff (TCP, serial; UDP never breaks)."""
        next_hb = next_sp = time.monotonic()
        while not self._link_stop.is_set():
            now = time.monotonic()
            if self.conn is None:
                if now >= self._retry_at:
                    self._reopen()
                if self.conn is None:
                    self._link_stop.wait(0.05)
                    continue
            if now >= next_hb:
                self.heartbeat()
                next_hb = now + 1.0
            if now >= next_sp:
                sp = self.setpoint
                if sp is not None:
                    self._send("set_position_target_local_ned_send",
                               int((now * 1000)) & 0xFFFFFFFF, self.target_system, 1, mav.MAV_FRAME_LOCAL_NED,
                               TYPE_MASK_POS_VEL_YAW, sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], 0, 0, 0, sp[6], 0)
                next_sp = now + 1.0 / SETPOINT_HZ
            conn = self.conn
            if conn is None:
                continue
            vehicle = False
            try:
                m = conn.recv_match(blocking=True, timeout=0.01)
                if m is not None and m.get_type() != "BAD_DATA":
                    vehicle = self._on_message(m)
            except OSError as exc:  # LinkDown, a reset, a serial device gone
                self._link_down(exc)
                continue
            except Exception as exc:  # unsigned or mangled input (pymavlink refuses it), or a bug: counted, said
                self.input_errors += 1
                log.warning("drone: dropped a message from the link (%s: %s)", type(exc).__name__, exc)
            # pymavlink's udpin replies to whoever sent the last datagram: one packet from anyone
            # would redirect our setpoints away from the vehicle (its guided timeout then put
            # it in LOITER). Only the vehicle's autopilot sets where we send.
            if hasattr(conn, "last_address"):
                if vehicle:
                    self._peer = conn.last_address
                elif self._peer is not None and conn.last_address != self._peer:
                    conn.last_address = self._peer

    def heartbeat(self) -> None:
        self._send("heartbeat_send", mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                   mav.MAV_STATE_ACTIVE)

    def _on_message(self, m) -> bool:
        """Take in one message; True when it came from the vehicle's autopilot."""
        if m.get_srcSystem() != self.target_system or m.get_srcComponent() != AUTOPILOT_COMPONENT:
            # Another vehicle, a GCS, a camera or gimbal of the same vehicle, our own echo: only
            # the vehicle's autopilot says what mode it is in (issue 11 M11: a HEARTBEAT from
            # any component of system 1 could pause the adapter).
            self.ignored += 1
            return False
        kind = m.get_type()
        if kind == "HEARTBEAT":
            if m.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER):
                return False
            self.last_heartbeat = time.monotonic()
            if self.forced_flavour is None:
                self.flavour = flavour_of(m.autopilot)
            self.armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            if self.flavour is not None:
                self.vehicle_mode = self.flavour.mode_name(m.custom_mode)
                ours = self.armed and self.vehicle_mode == self.flavour.offboard
                if not ours:
                    self.ours_since = None
                    if self.other_since is None:
                        self.other_since = self.last_heartbeat
                else:
                    self.other_since = None
                    if self.ours_since is None:
                        self.ours_since = self.last_heartbeat
        elif kind == "COMMAND_ACK":
            with self._ack_event:
                self._acks[m.command] = m.result
                self._ack_event.notify_all()
        elif kind == "LOCAL_POSITION_NED":
            self.ned = (m.x, m.y, m.z)
            self.speed = math.hypot(m.vx, m.vy)
            self.have_position = True
            self._publish_pose()
        elif kind == "ATTITUDE":
            self.yaw_ned = m.yaw
        elif kind == "STATUSTEXT":
            text = str(m.text).strip()
            if text not in self._said:  # ArduPilot repeats its pre-arm failures every few seconds: once
                if len(self._said) < 256:
                    self._said.add(text)
                log.info("drone: vehicle says: %s", text)
            self.vehicle_says, self._says_at = text, time.monotonic()
        return True

    def _publish_pose(self) -> None:
        x, y, h = self._to_world(*self.ned)
        sp = self.setpoint if self.phase == "mission" else None
        target = None
        if sp is not None:
            tx, ty, _ = self._to_world(sp[0], sp[1], sp[2])
            target = (tx, ty)
            self.tracking_errors.append(math.hypot(x - tx, y - ty))
        if self._pose_pub is not None:
            pose = DronePose(stamp_ns=time.time_ns(), frame_time_s=self.mission_t, x=x, y=y, yaw=-self.yaw_ned,
                             height_m=h, source="mavlink", phase=self.phase, setpoint=target)
            self._pose_pub.put(pose)
            self._poses += 1
            if self.rt is not None and self._poses % TELEMETRY_EVERY == 0:
                self.rt.telemetry.submit(log_drone, pose, self.intrinsics, self.rt.keys.camera)

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout_s: float = 1.0, tries: int = 3) -> int | None:
        """COMMAND_LONG with retries; returns the MAV_RESULT, or None without an answer."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(tries):
            with self._ack_event:
                self._acks.pop(command, None)
            if not self._send("command_long_send", self.target_system, 1, command, attempt, *p):
                return None
            end = time.monotonic() + timeout_s
            with self._ack_event:
                while command not in self._acks and time.monotonic() < end:
                    self._ack_event.wait(end - time.monotonic())
                if command in self._acks:
                    return self._acks[command]
        return None

    def set_mode(self, mode: str) -> bool:
        return self.command(mav.MAV_CMD_DO_SET_MODE, *self.flavour.set_mode_params(mode)) == mav.MAV_RESULT_ACCEPTED

    def _alive(self) -> bool:
        return time.monotonic() - self.last_heartbeat < self.lost_after_s

    def _to_world(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        x, y, h = ned_to_world(n, e, d)
        ox, oy = self.offset or (0.0, 0.0)
        return x - ox, y - oy, h

    def _anchor(self) -> None:
        """``origin = "takeoff"``: the trajectory starts where the vehicle is (fixed once)."""
        if self.offset is None:
            x, y, _ = ned_to_world(*self.ned)
            x0, y0, _ = self.trajectory.pose(0.0)
            self.offset = (x - x0, y - y0)
            log.info("drone: trajectory anchored at the take-off point (local %.1f m east, %.1f m north)", x, y)

    def _trajectory_setpoint(self, t: float, dt: float = 0.0):
        x, y, yaw = self.trajectory.pose(t)
        x2, y2, _ = self.trajectory.pose(t + 0.05)
        ox, oy = self.offset or (0.0, 0.0)
        height = self.height_m
        if self.keep is not None and dt > 0:
            self.keep.step(yaw, dt)
        if self.keep is not None:
            ox, oy, height = ox + self.keep.keeper.dx, oy + self.keep.keeper.dy, self.keep.keeper.height
        n, e, d = world_to_ned(x + ox, y + oy, height)
        vn, ve = (y2 - y) / 0.05, (x2 - x) / 0.05
        return (n, e, d, vn, ve, 0.0, -yaw)

    def _set_phase(self, phase: str, detail: str = "", why: str | None = None) -> None:
        """``why``: what makes the detail news (default the detail): logged once per change."""
        why = detail if why is None else why
        if phase != self.phase:
            log.info("drone: %s -> %s%s", self.phase, phase, f" ({detail})" if detail else "")
        elif why and why != self._why_logged:
            log.info("drone: %s: %s", phase, detail)  # why it still waits: once per change
        self.phase, self._why_logged = phase, why
        if self.rt is not None:
            self.rt.detail = f"{phase}{': ' + detail if detail else ''}"
            # paused: somebody else flies it and no frames come, so the robots stand (issue 11)
            self.rt.degraded = phase in ("lost", "connecting", "failed", "paused")

    def _estop(self, engaged: bool, why: str) -> None:
        if not self.hold_fleet:
            log.warning("drone: %s: %s (the other cameras' robots drive on)",
                        "camera offline" if engaged else "camera back", why)
            return
        if self._estop_pubs is not None:
            for _ in range(3):
                self._estop_pubs[engaged].put(EStop(engaged=engaged, source="drone", stamp_ns=time.time_ns()))
        log.warning("drone: robots %s: %s", "held" if engaged else "released", why)

    # ------------------------------------------------------------------ the flight
    def _get_on_station(self, stop: threading.Event) -> bool:
        """From a live link to the mission: intervals, mode, arm, takeoff. False to retry."""
        f = self.flavour
        self.heartbeat()  # the vehicle hears us before we ask it for anything (its failsafe counts heartbeats)
        for msg_id in (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE):
            if self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, STREAM_INTERVAL_US) != mav.MAV_RESULT_ACCEPTED:
                return self._refused("SET_MESSAGE_INTERVAL not accepted")
        end = time.monotonic() + 3.0
        while not self.have_position and time.monotonic() < end and not stop.is_set():
            time.sleep(0.05)
        if not self.have_position:
            return self._refused("no LOCAL_POSITION_NED from the vehicle (no position estimate yet)")
        self._anchor()
        n, e, d = self.ned
        airborne = -d > 0.5 * self.height_m
        if airborne:  # hold here; the transit then flies back to where the mission left off
            self.setpoint = (n, e, d, 0, 0, 0, self.yaw_ned)
        else:
            self.setpoint = (n, e, -self.height_m if f.needs_stream_before_offboard else d, 0, 0, 0, self.yaw_ned)
        if not f.needs_stream_before_offboard and not airborne:
            self.setpoint = None  # ArduPilot: the takeoff command flies the climb
        if f.needs_stream_before_offboard:
            time.sleep(1.0)  # PX4 takes OFFBOARD only with setpoints already streaming
        if self.vehicle_mode != f.offboard and not self.set_mode(f.offboard):
            return self._refused(f"{f.offboard} refused")
        if not self.armed:
            if self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mav.MAV_RESULT_ACCEPTED:
                return self._refused("arming refused")
        if not airborne:
            self._set_phase("takeoff")
            if f.takeoff_by_command and self.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                                                     self.height_m) != mav.MAV_RESULT_ACCEPTED:
                return self._refused("takeoff refused")
            while -self.ned[2] < 0.95 * self.height_m and not stop.is_set():
                if not self._alive():
                    return False
                time.sleep(0.05)
        return True

    def _refused(self, reason: str) -> bool:
        """The vehicle is not ready: say why (with what it last said), once per change."""
        short = reason
        if self.vehicle_says and time.monotonic() - self._says_at < 10.0:
            reason = f"{reason}; vehicle says: {self.vehicle_says}"
        self._why = reason
        waited = time.monotonic() - self._configuring_since
        if self.phase == "failed" or waited > self.ready_timeout_s:
            if self.phase != "failed":
                log.error("drone: the vehicle is not ready after %.0f s (%s); still trying", waited, reason)
            self._set_phase("failed", f"not ready after {self.ready_timeout_s:.0f} s: {reason}", why=short)
        else:
            self._set_phase("configuring", reason, why=short)
        return False

    def _transit(self, stop: threading.Event) -> None:
        """From where the vehicle is to the trajectory at ``mission_t``, in a straight line at
        ``transit_speed_mps``: a phase of its own (a 7.8 m jump to the first setpoint was the
        issue), not counted in the mission's tracking error."""
        goal = self._trajectory_setpoint(self.mission_t)
        n0, e0, _ = self.ned
        dn, de = goal[0] - n0, goal[1] - e0
        dist = math.hypot(dn, de)
        if dist < TRANSIT_MIN_M:
            return
        self._set_phase("transit", f"{dist:.1f} m to the trajectory at {self.transit_speed_mps:g} m/s")
        speed = self.transit_speed_mps
        duration = dist / speed
        vn, ve = dn / duration, de / duration
        start = time.monotonic()
        while not stop.is_set() and self._alive() and self.phase == "transit":
            tau = time.monotonic() - start
            k = min(tau / duration, 1.0)
            ff = k < 1.0
            self.setpoint = (n0 + k * dn, e0 + k * de, goal[2], vn if ff else 0.0, ve if ff else 0.0, 0.0, goal[6])
            near = math.hypot(self.ned[0] - goal[0], self.ned[1] - goal[1]) < TRANSIT_MIN_M and \
                abs(self.ned[2] - goal[2]) < 1.0 and self.speed < 0.3  # arrived, at height, at rest
            if (k >= 1.0 and near) or tau > duration + 30.0:
                break
            if self.last_heartbeat > start + 0.1 and self._taken_over():
                break
            stop.wait(1.0 / SETPOINT_HZ)
        self.transit_s += time.monotonic() - start

    def run(self, stop: threading.Event) -> None:
        link = threading.Thread(target=self._link, name="drone-link", daemon=True)
        link.start()
        held = False
        try:
            while not stop.is_set():
                if not self._alive():
                    if self.phase not in ("connecting", "lost"):
                        self.lost_count += 1
                        # resume from where the link was last known good, not from the detection
                        self.mission_t = max(0.0, self.mission_t - (time.monotonic() - self.last_heartbeat))
                        self._set_phase("lost", f"no heartbeat for {self.lost_after_s:.0f} s")
                        # What we knew of it is stale: an autopilot that restarted is on the ground, and
                        # its old position (20 m up) must not pass for "airborne" (it skipped the takeoff)
                        self.have_position = False
                        self._estop(True, "vehicle lost")
                        held = True
                    if self.rt is not None:
                        waiting = "no heartbeat yet" if self.phase == "connecting" else \
                            f"no heartbeat for {time.monotonic() - self.last_heartbeat:.0f} s"
                        self.rt.detail = f"{self.phase}: {waiting}; link {self.link_state}"
                    stop.wait(0.1)
                    continue
                if self.phase in ("connecting", "lost", "configuring", "failed"):
                    if self.phase in ("connecting", "lost"):
                        self._configuring_since = time.monotonic()
                        self._set_phase("configuring", f"{self.flavour.name} vehicle {self.target_system}")
                    if not self._get_on_station(stop):
                        stop.wait(0.5)
                        continue
                    self._transit(stop)
                    if self.phase == "paused":
                        continue
                    self._set_phase("mission")
                    self._said.clear()
                    if held:
                        self._estop(False, "vehicle back, flight resumed")
                        held = False
                    last = mission_since = time.monotonic()
                if self.phase == "paused":
                    # Back in the companion's mode, armed, for RESUME_AFTER_S of heartbeats (a
                    # pilot handing control back, or one stray heartbeat that paused us): fly on.
                    if self.ours_since is not None and time.monotonic() - self.ours_since >= RESUME_AFTER_S:
                        self._set_phase("mission", f"vehicle back in {self.vehicle_mode}, armed: mission resumed")
                        last = mission_since = time.monotonic()
                        continue
                    stop.wait(0.1)
                    continue
                if self.last_heartbeat > mission_since + 0.1 and self._taken_over():
                    continue
                now = time.monotonic()
                self.mission_t += now - last
                self.setpoint = self._trajectory_setpoint(self.mission_t, now - last)
                last = now
                stop.wait(1.0 / SETPOINT_HZ)
        finally:
            self._finish()
            self._link_stop.set()
            link.join(2.0)
            if self.conn is not None:
                self.conn.close()

    def _taken_over(self) -> bool:
        """On mission, a heartbeat shows the vehicle disarmed or in another mode: a pilot or the
        autopilot's own failsafe has taken control. Never fight it: pause (no frames, so the
        robots stop) until the vehicle is back in the offboard mode, armed, for RESUME_AFTER_S (the
        pilot handing control back), or the adapter is restarted."""
        # Two heartbeats agreeing, not one: a single stray (or spoofed) heartbeat would pause the
        # adapter, the setpoints would stop, and the vehicle's own timeout would then really
        # leave GUIDED. Setpoints streamed meanwhile are ignored outside the offboard mode.
        if self.other_since is None or self.last_heartbeat - self.other_since < PAUSE_AFTER_S:
            return False
        if not self.armed:
            self._set_phase("paused", "vehicle disarmed")
        elif self.vehicle_mode != self.flavour.offboard:
            self._set_phase("paused", f"vehicle switched to {self.vehicle_mode}: pilot or failsafe in control")
        else:
            return False
        self.setpoint = None
        return True

    def _finish(self) -> None:
        if self.flavour is None or not self._alive():
            return
        if self.phase == "paused":
            return  # somebody else flies it now
        self.setpoint = None
        mode = {"land": self.flavour.land, "loiter": "LOITER"}.get(self.on_exit, self.flavour.hold)
        ok = self.set_mode(mode)
        log.info("drone: leaving, vehicle to %s (%s)", mode, "accepted" if ok else "no answer")

    def tracking_rms(self) -> float | None:
        e = self.tracking_errors
        return math.sqrt(sum(x * x for x in e) / len(e)) if e else None


def keep_in_view(rt: Runtime, world, rig) -> KeepInView | None:
    """The drone's KeepInView when its camera's trajectory asks for it (``world`` as this camera
    sees it: :meth:`~skyherd.sim.scenario.World.for_camera`)."""
    if not rig.spec.trajectory.keep_in_view:
        return None
    from .simulation import keep_params

    names = [c.name for c in camera_specs(world.scenario)] if len(world.cameras) > 1 else [None]
    me = rig.name if len(world.cameras) > 1 else None
    return KeepInView(rt, me, names, world.n, keep_params(rig))


def parse_origin(text: str):
    """``takeoff``, ``home`` or ``X,Y`` (local metres, x east, y north)."""
    if text in ("takeoff", "home"):
        return text
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"skyherd drone: --origin must be takeoff, home or X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise SystemExit(f"skyherd drone: --origin X,Y must be finite, got {text!r}")
    return (x, y)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd drone", description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--mavlink", default="udpin:0.0.0.0:14550", help="pymavlink connection string")
    parser.add_argument("--autopilot", choices=["auto", *sorted(FLAVOURS)], default="auto",
                        help="autopilot flavour (default: from the vehicle's heartbeat)")
    parser.add_argument("--target-system", type=int, default=1, help="the vehicle's MAVLink system id")
    parser.add_argument("--source-system", type=int, default=None,
                        help="our MAVLink system id (default: the vehicle's, as a companion computer)")
    parser.add_argument("--signing-key", metavar="FILE", help="sign with this 32-byte key (64 hex digits)")
    parser.add_argument("--origin", default=None, metavar="takeoff|home|X,Y",
                        help="where the trajectory is flown (default: the scenario's trajectory.origin, takeoff): "
                             "starting at the take-off point, in the autopilot's local frame (home = EKF origin), or "
                             "with the world's origin at local X east, Y north (metres)")
    parser.add_argument("--ready-timeout", type=float, default=READY_TIMEOUT_S, metavar="S",
                        help=f"a vehicle not ready to fly after this long is an error (default {READY_TIMEOUT_S:.0f} s)")
    parser.add_argument("--on-exit", choices=["hold", "loiter", "land"], default="hold",
                        help="what the vehicle does when the adapter stops: hold where it is with no pilot (ArduPilot "
                             "BRAKE, PX4 Hold; the default), loiter (ArduPilot LOITER: needs a pilot on the throttle, "
                             "without one it sinks and lands) or land")
    add_camera_arg(parser)
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    sc = load(args.scenario)
    world, keys, name = one_camera(World.from_scenario(sc), args.camera, "drone", args.fleet, "skyherd drone")
    rig = world.cameras[0]
    key = load_signing_key(args.signing_key) if args.signing_key else None
    origin = parse_origin(args.origin) if args.origin else rig.spec.trajectory.origin

    def run(stop: threading.Event) -> None:
        telemetry = Telemetry.from_args(name, args)
        with Runtime(name, keys, zenoh_config(args), telemetry=telemetry) as rt:
            keep = keep_in_view(rt, world, rig)
            DroneAdapter(rt, args.mavlink, world.trajectory, rig.height_m, args.autopilot,
                         args.target_system, key, args.on_exit, source_system=args.source_system,
                         intrinsics=world.intrinsics, origin=origin,
                         transit_speed_mps=rig.spec.trajectory.transit_speed_mps, ready_timeout_s=args.ready_timeout,
                         hold_fleet=len(world.cameras) == 1, keep=keep).run(stop)

    return serve(run)


if __name__ == "__main__":
    sys.exit(main())
