"""The drone adapter against the simulated vehicle over real UDP MAVLink 2."""

from __future__ import annotations

import math
import os
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from skyherd.protocol.mavlink_modes import ARDUPILOT_FLAVOUR, FLAVOURS, PX4_FLAVOUR  # noqa: E402
from skyherd.services.drone import DroneAdapter  # noqa: E402
from skyherd.deploy.launcher import ThreadStack, free_udp_port  # noqa: E402
from skyherd.deploy.monitor import observe  # noqa: E402
from skyherd.sim.mavlink_vehicle import SimulatedVehicle, load_signing_key  # noqa: E402
from skyherd.sim.scenario import World, load  # noqa: E402

KEY = bytes(range(32))
HEIGHT = 6.0  # metres: a short climb keeps the tests quick


class Flight:
    """A vehicle and an adapter, each on its own thread, over UDP on the loopback."""

    def __init__(self, autopilot="ardupilot", vehicle_key=None, adapter_key=None, scenario="fig5", height=HEIGHT):
        world = World.from_scenario(load(scenario))
        x, y, _ = world.trajectory.pose(0.0)
        port = free_udp_port()
        self.vehicle = SimulatedVehicle(f"udpout:127.0.0.1:{port}", FLAVOURS[autopilot], home_ned=(y, x),
                                        signing_key=vehicle_key)
        self.adapter = DroneAdapter(None, f"udpin:127.0.0.1:{port}", world.trajectory, height, signing_key=adapter_key)
        self._stops = [threading.Event(), threading.Event()]
        self._threads = [threading.Thread(target=self.vehicle.run, args=(self._stops[0],), daemon=True),
                         threading.Thread(target=self.adapter.run, args=(self._stops[1],), daemon=True)]
        for t in self._threads:
            t.start()

    def wait(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(0.02)
        return predicate()

    def close(self) -> None:
        self._stops[1].set()
        self._threads[1].join(5)
        time.sleep(0.2)
        self._stops[0].set()
        self._threads[0].join(5)


@pytest.fixture
def flight(request):
    f = Flight(*getattr(request, "param", ("ardupilot",)))
    yield f
    f.close()


@pytest.mark.parametrize("flight", [("ardupilot",), ("px4",)], indirect=True, ids=["ardupilot", "px4"])
def test_takeoff_then_circle_tracking(flight):
    v, a = flight.vehicle, flight.adapter
    assert flight.wait(lambda: a.phase == "mission", 25), a.phase
    assert abs(-v.pos[2] - HEIGHT) < 0.5  # at the mission height
    assert v.mode == v.flavour.offboard and v.armed
    assert v.intervals == {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.02, mav.MAVLINK_MSG_ID_ATTITUDE: 0.02}
    a.tracking_errors.clear()
    time.sleep(5.0)
    assert len(a.tracking_errors) > 150  # ~50 Hz pose
    assert a.tracking_rms() < 0.1  # metres, on fig5's 2 m circle at 0.5 m/s
    assert abs(-v.pos[2] - HEIGHT) < 0.2  # height held constant


def test_shutdown_holds_the_vehicle(flight):
    v, a = flight.vehicle, flight.adapter
    assert flight.wait(lambda: a.phase == "mission", 25)
    flight._stops[1].set()
    flight._threads[1].join(5)
    assert flight.wait(lambda: v.mode == v.flavour.hold, 2)
    assert v.armed  # holding in the air, not falling
    # Issue 13: ArduCopter's LOITER with nobody on the sticks sinks at 2.5 m/s and lands; the
    # hold (BRAKE; PX4 Hold) keeps the height by itself.
    time.sleep(1.5)
    assert abs(-v.pos[2] - HEIGHT) < 0.3 and v.armed


def test_on_exit_loiter_without_a_pilot_sinks_as_arducopter_does():
    """What the old hold did (the simulated vehicle now flies LOITER as ArduCopter does with
    the throttle at minimum): why ``--on-exit loiter`` is only for a pilot on the sticks."""
    f = Flight()
    try:
        f.adapter.on_exit = "loiter"
        assert f.wait(lambda: f.adapter.phase == "mission", 25)
        f._stops[1].set()
        f._threads[1].join(5)
        assert f.wait(lambda: f.vehicle.mode == "LOITER", 2)
        top = -f.vehicle.pos[2]
        time.sleep(1.5)
        assert top - (-f.vehicle.pos[2]) > 1.5  # sinking at 2.5 m/s (after the acceleration limit)
    finally:
        f.close()


def test_heartbeat_loss_detected_within_3_s_and_flight_resumes(flight):
    v, a = flight.vehicle, flight.adapter
    assert flight.wait(lambda: a.phase == "mission", 25)
    time.sleep(1.0)
    t_lost = a.mission_t
    v.go_silent(5.0)
    t0 = time.monotonic()
    assert flight.wait(lambda: a.phase == "lost", 3.2)
    assert time.monotonic() - t0 <= 3.2
    assert a.lost_count == 1
    assert abs(a.mission_t - t_lost) < 1.0  # the trajectory clock stops while the vehicle is gone
    assert flight.wait(lambda: v.mode == v.flavour.hold, 3)  # the vehicle's own failsafe: hold
    assert flight.wait(lambda: a.phase == "mission" and v.mode == v.flavour.offboard, 8)
    time.sleep(1.0)  # back on the path (the vehicle drifted while it held): then it tracks as before
    a.tracking_errors.clear()
    time.sleep(2.0)
    assert a.tracking_rms() < 0.3


def test_signing_on_both_ends():
    f = Flight("ardupilot", vehicle_key=KEY, adapter_key=KEY)
    try:
        assert f.wait(lambda: f.adapter.phase == "mission", 25)
    finally:
        f.close()


def test_unsigned_peer_is_refused():
    f = Flight("ardupilot", vehicle_key=KEY, adapter_key=None)
    try:
        time.sleep(2.5)  # an unsigned companion gets no answer: never GUIDED, never armed
        assert f.adapter.phase in ("connecting", "configuring")
        assert not f.vehicle.armed and f.vehicle.mode != "GUIDED"
    finally:
        f.close()


def test_signing_key_file(tmp_path):
    path = tmp_path / "key"
    path.write_text(KEY.hex())
    assert load_signing_key(str(path)) == KEY
    path.write_text("abcd")
    with pytest.raises(ValueError, match="32 bytes"):
        load_signing_key(str(path))


class RawLink:
    """A bare pymavlink peer talking to a vehicle, to test messages one by one."""

    def __init__(self, flavour_name: str, sysid: int = 1):
        port = free_udp_port()
        self.vehicle = SimulatedVehicle(f"udpout:127.0.0.1:{port}", FLAVOURS[flavour_name])
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.vehicle.run, args=(self.stop,), daemon=True)
        self.thread.start()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=191)
        assert self.conn.wait_heartbeat(timeout=5)

    def command(self, cmd: int, *params: float) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        m = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
        return None if m is None else m.result

    def heartbeat_mode(self) -> tuple[int, int]:
        self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=2)  # one may predate the change
        m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        return m.custom_mode, m.base_mode

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.conn.close()


def test_ardupilot_modes_at_message_level():
    link = RawLink("ardupilot")
    try:
        assert link.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == mav.MAV_RESULT_DENIED  # disarmed
        assert link.command(mav.MAV_CMD_DO_SET_MODE, *ARDUPILOT_FLAVOUR.set_mode_params("GUIDED")) == \
            mav.MAV_RESULT_ACCEPTED
        custom, _ = link.heartbeat_mode()
        assert custom == 4 and ARDUPILOT_FLAVOUR.mode_name(custom) == "GUIDED"
        assert link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        _, base = link.heartbeat_mode()
        assert base & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert link.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == mav.MAV_RESULT_ACCEPTED
        assert link.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mav.MAV_RESULT_UNSUPPORTED
    finally:
        link.close()


def test_px4_offboard_needs_a_setpoint_stream_first():
    link = RawLink("px4")
    try:
        params = PX4_FLAVOUR.set_mode_params("OFFBOARD")
        assert params[1:] == (6.0, 0.0)  # PX4 main mode OFFBOARD in param2
        assert link.command(mav.MAV_CMD_DO_SET_MODE, *params) == mav.MAV_RESULT_DENIED
        for _ in range(10):
            link.conn.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 3576,
                                                              0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.05)
        assert link.command(mav.MAV_CMD_DO_SET_MODE, *params) == mav.MAV_RESULT_ACCEPTED
        custom, _ = link.heartbeat_mode()
        assert custom == 6 << 16 and PX4_FLAVOUR.mode_name(custom) == "OFFBOARD"
        assert PX4_FLAVOUR.mode_name(PX4_FLAVOUR.custom_mode("LOITER")) == "LOITER"
    finally:
        link.close()


def test_messages_from_unexpected_system_ids_are_ignored():
    link = RawLink("ardupilot", sysid=42)
    try:
        link.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        link.conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert link.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0) is None
        assert not link.vehicle.armed and link.vehicle.ignored >= 2
    finally:
        link.close()
    # And the adapter ignores a "vehicle" with the wrong system id.
    port = free_udp_port()
    impostor = SimulatedVehicle(f"udpout:127.0.0.1:{port}", ARDUPILOT_FLAVOUR, sysid=42)
    adapter = DroneAdapter(None, f"udpin:127.0.0.1:{port}", World.from_scenario(load("fig5")).trajectory, 20.0)
    stops = [threading.Event(), threading.Event()]
    threads = [threading.Thread(target=impostor.run, args=(stops[0],), daemon=True),
               threading.Thread(target=adapter.run, args=(stops[1],), daemon=True)]
    for t in threads:
        t.start()
    time.sleep(2.5)
    try:
        assert adapter.phase == "connecting" and adapter.ignored >= 2
    finally:
        for s in stops:
            s.set()
        for t in threads:
            t.join(5)


def test_lost_vehicle_holds_the_robots_in_the_stack():
    stack = ThreadStack(load("fig5"), speed=3.0, drone=True).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    bridge = stack.running["bridge"].service
    try:
        assert mon.wait_for(lambda o: o.last_truth is not None and max(map(abs, o.last_truth.v)) > 0.05, 30)
        assert mon.obs.last_drone is not None and mon.obs.last_drone.source == "mavlink"
        stack.vehicle.go_silent(6.0)
        assert mon.wait_for(lambda o: "drone" in bridge.estops and max(map(abs, o.last_truth.v)) == 0, 3.5)
        assert mon.wait_for(lambda o: "drone" not in bridge.estops, 8)
        assert mon.wait_for(lambda o: max(map(abs, o.last_truth.v)) > 0.05, 5)  # the formation goes on
        assert mon.report(0.1)["drone_tracking_error_m"] < 0.5
    finally:
        rt.close()
        stack.close()


def test_velocity_targets_respect_the_speed_and_acceleration_limits():
    link = RawLink("ardupilot")
    v = link.vehicle
    try:
        assert link.command(mav.MAV_CMD_DO_SET_MODE, *ARDUPILOT_FLAVOUR.set_mode_params("GUIDED")) == \
            mav.MAV_RESULT_ACCEPTED
        assert link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        v.pos[2] = -10.0  # already airborne: skip the climb
        velocity_only = 0b110111000111  # ignore position, acceleration, yaw, yaw rate
        speeds = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            link.conn.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, velocity_only,
                                                              0, 0, 0, 20.0, 0, 0, 0, 0, 0, 0, 0)
            speeds.append((time.monotonic() - t0, v.vel[0]))
            time.sleep(0.05)
        assert max(s for _, s in speeds) <= v.limits.v_xy + 1e-9  # asked 20 m/s, capped at 5
        early = [s for t, s in speeds if t < 0.5]
        assert max(early) <= v.limits.accel * 0.6  # ramps at the acceleration limit
        assert speeds[-1][1] == pytest.approx(v.limits.v_xy, rel=0.05)
        time.sleep(v.setpoint_timeout_s + 0.3)  # stream stops: the vehicle holds
        assert v.mode == v.flavour.hold == "BRAKE"  # holds with nobody on the sticks
    finally:
        link.close()


def test_adapter_never_fights_a_pilot_taking_over(flight):
    v, a = flight.vehicle, flight.adapter
    assert flight.wait(lambda: a.phase == "mission", 25)
    v._set_mode(v.flavour.hold)  # as a pilot's mode switch on the RC would
    assert flight.wait(lambda: a.phase == "paused", 3)
    time.sleep(1.5)
    assert v.mode == v.flavour.hold  # not switched back
    assert a.setpoint is None


def test_a_spoofed_heartbeat_cannot_pause_the_adapter(flight):
    """Issue 11, M11: one HEARTBEAT (system 1, LOITER) sent to the adapter's UDP port put it in
    `paused` for good (and redirected its setpoints to the sender: the vehicle's guided timeout
    then really left GUIDED). A heartbeat from another component of the vehicle does not count,
    one from the autopilot's own ids is outvoted by the next real one, and the setpoints keep
    going to the vehicle."""
    from pymavlink import mavutil

    v, a = flight.vehicle, flight.adapter
    assert flight.wait(lambda: a.phase == "mission", 25)
    port = int(a.conn.port.getsockname()[1])
    loiter = v.flavour.custom_mode(v.flavour.hold)
    phases = set()
    for component in (154, 1):  # a gimbal of system 1, then the autopilot's own ids
        spoof = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=component)
        try:
            spoof.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                     loiter, mav.MAV_STATE_ACTIVE)
        finally:
            spoof.close()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            phases.add(a.phase)
            time.sleep(0.02)
    assert phases == {"mission"} and v.mode == v.flavour.offboard and a.setpoint is not None


def test_a_pilot_handing_back_control_resumes_the_mission(flight):
    v, a = flight.vehicle, flight.adapter
    assert flight.wait(lambda: a.phase == "mission", 25)
    v._set_mode(v.flavour.hold)
    assert flight.wait(lambda: a.phase == "paused", 4)
    v._set_mode(v.flavour.offboard)  # the pilot hands control back
    assert flight.wait(lambda: a.phase == "mission", 5) and flight.wait(lambda: a.setpoint is not None, 1)


def test_a_paused_adapter_says_so_in_its_health():
    """Issue 11: a drone stuck in `paused` (no frames, the robots standing) reported health "ok"."""
    from types import SimpleNamespace

    from skyherd.deploy.launcher import free_udp_port

    rt = SimpleNamespace(detail="", degraded=False)
    adapter = DroneAdapter(None, f"udpin:127.0.0.1:{free_udp_port()}", World.from_scenario(load("fig5")).trajectory,
                           20.0)
    try:
        adapter.rt = rt
        adapter._set_phase("mission")
        assert not rt.degraded
        adapter._set_phase("paused", "vehicle switched to LOITER: pilot or failsafe in control")
        assert rt.degraded and rt.detail.startswith("paused: vehicle switched to LOITER")
    finally:
        adapter.conn.close()


class TcpFlight(Flight):
    """The vehicle as a TCP server (as SITL on 5760), the adapter its client."""

    def __init__(self, home_ned=None, origin="takeoff", ready_after_s=0.0, **adapter_kw):
        world = World.from_scenario(load("fig5"))
        x, y, _ = world.trajectory.pose(0.0)
        self.port = free_port()
        self.home = home_ned or (y, x)
        self.ready_after_s = ready_after_s
        self._stops, self._threads = [], []
        self._start_vehicle()
        self.adapter = DroneAdapter(None, f"tcp:127.0.0.1:{self.port}", world.trajectory, HEIGHT, origin=origin,
                                    **adapter_kw)
        self._stops.append(threading.Event())
        self._threads.append(threading.Thread(target=self.adapter.run, args=(self._stops[1],), daemon=True))
        self._threads[1].start()

    def _start_vehicle(self) -> None:
        self.vehicle = SimulatedVehicle(f"tcpin:127.0.0.1:{self.port}", ARDUPILOT_FLAVOUR, home_ned=self.home,
                                        ready_after_s=self.ready_after_s)
        stop = threading.Event()
        thread = threading.Thread(target=self.vehicle.run, args=(stop,), daemon=True)
        if self._stops:
            self._stops[0], self._threads[0] = stop, thread
        else:
            self._stops.append(stop)
            self._threads.append(thread)
        thread.start()

    def restart_vehicle(self, down_s: float) -> None:
        """The autopilot goes away (its TCP server with it) and boots again, on the ground."""
        self._stops[0].set()
        self._threads[0].join(5)
        time.sleep(down_s)
        self._start_vehicle()


def free_port() -> int:
    from skyherd.deploy.launcher import free_port as tcp_port

    return tcp_port()


def test_tcp_link_comes_back_after_the_autopilot_restarts_and_the_log_stays_small(capfd, caplog):
    """Issue 13: after the autopilot restarted, pymavlink's TCP link never came back and
    printed "EOF on TCP socket" in a tight loop (404 MB of log in 90 s). The adapter now
    reopens the link with backoff, flies again from the ground and resumes the mission."""
    import logging

    world = World.from_scenario(load("fig5"))
    x, y, _ = world.trajectory.pose(0.0)
    f = TcpFlight(home_ned=(y + 6.0, x - 5.0))  # 7.8 m from the trajectory's start; origin "takeoff"
    try:
        a = f.adapter
        assert f.wait(lambda: a.phase == "mission", 25), a.phase
        # origin = "takeoff": the trajectory starts where it took off, no transit, and the pose is
        # published in the scenario's world (at the trajectory's start)
        assert a.transit_s == 0.0
        wx, wy, _ = a._to_world(*a.ned)
        assert math.hypot(wx - x, wy - y) < 1.0
        capfd.readouterr()
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="skyherd"):
            f.restart_vehicle(down_s=4.0)  # lost within 3 s, then a dead link until it is back
            assert a.lost_count == 1 and a.link_drops >= 1
            phases = []
            assert f.wait(lambda: phases.append(a.phase) or a.phase == "mission", 30), a.phase
            out = capfd.readouterr()
        # The restarted autopilot is on the ground: the adapter takes off again (its old
        # position, 6 m up, once passed for "airborne" and the takeoff was skipped).
        assert "takeoff" in phases, phases
        assert len(out.out) + len(out.err) < 2000, out.out[:500]  # no print flood from pymavlink
        lines = [r.getMessage() for r in caplog.records if r.name == "skyherd"]  # the adapter's
        assert len(lines) < 20, lines
        assert f.vehicle.armed and abs(-f.vehicle.pos[2] - HEIGHT) < 1.0  # took off again
        a.tracking_errors.clear()
        time.sleep(2.0)
        assert a.tracking_rms() < 0.3
    finally:
        f.close()


def test_an_unready_vehicle_says_why_once_and_a_never_ready_one_is_an_error(caplog):
    """Issue 13: ~40 s of "configuring" with no line saying why (GUIDED refused until the EKF
    uses GPS), then the vehicle's STATUSTEXTs repeated in the log."""
    import logging

    with caplog.at_level(logging.INFO, logger="skyherd"):
        f = TcpFlight(ready_after_s=2.5)
        try:
            assert f.wait(lambda: "GUIDED refused" in f.adapter._why, 5)
            assert "PreArm: EKF3 waiting for GPS" in f.adapter._why or "requires position" in f.adapter._why
            assert f.wait(lambda: f.adapter.phase == "mission", 25)
        finally:
            f.close()
    lines = [r.getMessage() for r in caplog.records if r.name == "skyherd"]  # the adapter's, not the vehicle's
    assert sum("waiting for GPS" in x for x in lines) == 1, lines  # the vehicle said it 3+ times
    assert sum("configuring: GUIDED refused" in x for x in lines) == 1, lines
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="skyherd"):
        f = TcpFlight(ready_after_s=60.0, ready_timeout_s=1.5)
        try:
            assert f.wait(lambda: f.adapter.phase == "failed", 6), f.adapter.phase
            assert "not ready after 2 s: GUIDED refused" in f.adapter._why_logged or "GUIDED refused" in f.adapter._why
        finally:
            f.close()
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR and r.name == "skyherd"]
    assert len(errors) == 1 and "not ready after" in errors[0]


def test_origin_home_flies_a_transit_of_its_own():
    """Issue 13: the world frame was the EKF origin, so a circle starting 7.8 m from home began
    with a 7.8 m jump and the tracking figure was the transit's. ``origin = "home"`` now flies
    the transit as its own phase at the transit speed; ``"takeoff"`` anchors the trajectory at
    the take-off point (no transit at all)."""
    world = World.from_scenario(load("fig5"))
    x, y, _ = world.trajectory.pose(0.0)
    away = (y + 6.0, x - 5.0)  # NED: 7.8 m from the trajectory's start
    f = TcpFlight(home_ned=away, origin="home", transit_speed_mps=3.0)
    try:
        a = f.adapter
        assert f.wait(lambda: a.phase == "transit", 25), a.phase
        speeds, last = [], None
        while a.phase == "transit":
            sp, now = a.setpoint, time.monotonic()
            if sp is not None and last is not None and now > last[1]:
                speeds.append(math.hypot(sp[0] - last[0][0], sp[1] - last[0][1]) / (now - last[1]))
            last = (sp, now) if sp is not None else last
            time.sleep(0.4)  # long beside the 20 Hz setpoint steps: the speed is not their jitter
        assert a.phase == "mission" and 2.0 < a.transit_s < 8.0  # 7.8 m at 3 m/s, then slowing to rest
        assert len(speeds) >= 3 and max(speeds) < 3.0 * 1.3  # no jump: the setpoint moves at the transit speed
        a.tracking_errors.clear()
        time.sleep(3.0)
        assert a.tracking_rms() < 0.1  # the mission's, the transit not in it
    finally:
        f.close()
    # origin = "takeoff" (no transit) is checked by the TCP restart test above


class NullModem:
    """Two serial devices wired to each other, as a telemetry cable is: a pty pair per end and a
    thread copying between their masters; each end's device is a fixed path (a symlink to its
    pty), as /dev/serial/by-id is. ``unplug`` pulls the adapter's end (its device vanishes and
    reads fail), ``plug`` puts a new one in at the same path."""

    def __init__(self, folder):
        import pty

        self.folder = folder
        self.vehicle_path = str(folder / "ttyVEHICLE")
        self.adapter_path = str(folder / "ttyADAPTER")
        self._pty = pty
        self.v_master = self._end(self.vehicle_path)
        self.a_master = self._end(self.adapter_path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._copy, daemon=True)
        self._thread.start()

    def _end(self, link: str) -> int:
        import tty

        master, slave = self._pty.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)  # the device stays while the master is open; the user opens it by path
        if os.path.lexists(link):
            os.unlink(link)
        os.symlink(name, link)
        return master

    def _copy(self) -> None:
        import select

        while not self._stop.is_set():
            a = self.a_master
            ends = [fd for fd in (self.v_master, a) if fd is not None]
            try:
                ready, _, _ = select.select(ends, [], [], 0.02)
                for fd in ready:
                    data = os.read(fd, 4096)
                    other = a if fd == self.v_master else self.v_master
                    if other is not None and data:
                        os.write(other, data)
            except OSError:
                time.sleep(0.01)  # an end unplugged or not opened yet

    def unplug(self) -> None:
        a, self.a_master = self.a_master, None
        os.close(a)
        os.unlink(self.adapter_path)

    def plug(self) -> None:
        self.a_master = self._end(self.adapter_path)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self.v_master, self.a_master):
            if fd is not None:
                os.close(fd)


def test_a_serial_link_is_reopened_when_its_device_comes_back(tmp_path):
    """Issue 13: a serial device that vanishes (a USB radio pulled out) takes the link down; the
    adapter reopens the same path with backoff and the flight resumes. (pyserial was not even a
    dependency: `--mavlink /dev/ttyUSB0,57600` failed with "No module named 'serial'".)"""
    world = World.from_scenario(load("fig5"))
    x, y, _ = world.trajectory.pose(0.0)
    cable = NullModem(tmp_path)
    vehicle = SimulatedVehicle(f"{cable.vehicle_path},115200", ARDUPILOT_FLAVOUR, home_ned=(y, x))
    adapter = DroneAdapter(None, f"{cable.adapter_path},115200", world.trajectory, HEIGHT)
    stops = [threading.Event(), threading.Event()]
    threads = [threading.Thread(target=vehicle.run, args=(stops[0],), daemon=True),
               threading.Thread(target=adapter.run, args=(stops[1],), daemon=True)]
    for t in threads:
        t.start()
    f = Flight.__new__(Flight)  # for its wait()
    try:
        assert f.wait(lambda: adapter.phase == "mission", 25), adapter.phase
        cable.unplug()
        assert f.wait(lambda: adapter.link_drops == 1 and adapter.conn is None, 5), adapter.link_state
        assert f.wait(lambda: adapter.phase == "lost", 5)
        assert "down" in adapter.link_state
        time.sleep(1.0)  # reopening fails meanwhile: no such device
        cable.plug()
        assert f.wait(lambda: adapter.phase == "mission", 20), (adapter.phase, adapter.link_state)
        assert adapter.conn is not None and vehicle.mode == "GUIDED" and vehicle.armed
    finally:
        stops[1].set()
        threads[1].join(5)
        stops[0].set()
        threads[0].join(5)
        cable.close()
