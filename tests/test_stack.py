"""The live stack through Zenoh: all services in one process (each on its own session, private
port), then as real processes under supervisord."""

from __future__ import annotations

import os
import signal
import time

import msgspec
import numpy as np
import pytest
import zenoh

from skyherd.protocol.messages import Codec, CommandBatch, EStop, FrameHeader
from skyherd.deploy.launcher import ThreadStack, free_port
from skyherd.deploy.monitor import observe
from skyherd.services.runtime import client_config
from skyherd.sim.scenario import World, load

SPEED = 3.0


@pytest.fixture
def fig5_stack():
    stack = ThreadStack(load("fig5"), speed=SPEED).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    yield stack, mon
    rt.close()
    stack.close()


def test_fig5_converges_through_zenoh(fig5_stack):
    stack, mon = fig5_stack
    tol = stack.scenario.metrics.tolerance_m
    assert mon.wait_for(lambda o: o.error and o.error[-1] < tol and o.sim_t[-1] > 10, timeout_s=30)
    assert mon.wait_for(lambda o: "controller" in o.health and "bridge" in o.health, timeout_s=3)
    rep = mon.report(tol)
    assert rep["formation_error_m"] < tol and rep["min_distance_m"] > stack.scenario.avoidance.safety_radius_m
    assert rep["frames_commanded"] > 50 and rep["latency_p50_ms"] < 50
    # The controller never sees the ground truth: detections, targets, and the bridge's
    # acknowledgements (the second part of its latency) are all it subscribes to.
    assert stack.running["controller"].runtime.subscribed == [stack.keys.detections, stack.keys.target_set,
                                                              stack.keys.acks]


def _moving(o) -> bool:
    return o.last_truth is not None and max(map(abs, o.last_truth.v)) > 0.05


def test_watchdog_stops_every_robot_when_the_controller_stops(fig5_stack):
    stack, mon = fig5_stack
    timeout = stack.bridge_timeout_s
    assert mon.wait_for(_moving, timeout_s=10)
    t_stop = time.monotonic()
    stack.stop("controller")
    assert mon.wait_for(lambda o: o.last_truth.stamp_ns > 0 and max(map(abs, o.last_truth.v)) == 0
                        and max(map(abs, o.last_truth.omega)) == 0, timeout_s=2 * timeout)
    assert time.monotonic() - t_stop <= 2 * timeout + 0.05
    # The robots' own firmware timeout (0.15 s) may stop them first; the bridge's watchdog
    # (0.2 s) must still engage, and hold them.
    assert mon.wait_for(lambda o: stack.running["bridge"].runtime.counters["watchdog_stops"] >= 1, timeout_s=timeout)


def test_estop_holds_every_robot_until_released(fig5_stack):
    stack, mon = fig5_stack
    assert mon.wait_for(_moving, timeout_s=10)
    with zenoh.open(client_config(stack.endpoint)) as session:
        pub = session.declare_publisher(stack.keys.estop("test"))
        release = session.declare_publisher(stack.keys.estop("test", engage=False))
        time.sleep(0.3)
        pub.put(Codec(EStop).encode(EStop(engaged=True, source="test")))
        assert mon.wait_for(lambda o: max(map(abs, o.last_truth.v)) == 0, timeout_s=0.5)
        time.sleep(0.5)  # commands keep coming; the robots must stay put
        assert max(map(abs, mon.obs.last_truth.v)) == 0
        assert stack.running["bridge"].runtime.counters["estopped"] > 0
        pub.put(Codec(EStop).encode(EStop(engaged=False, source="test")))  # a release on the engage key: refused
        time.sleep(0.5)
        assert max(map(abs, mon.obs.last_truth.v)) == 0
        release.put(Codec(EStop).encode(EStop(engaged=False, source="other")))  # its payload contradicts its key
        time.sleep(0.5)
        assert max(map(abs, mon.obs.last_truth.v)) == 0
        release.put(Codec(EStop).encode(EStop(engaged=False, source="test")))
        assert mon.wait_for(_moving, timeout_s=3)


def test_garbage_on_every_subscribed_key_is_dropped_and_counted(fig5_stack):
    stack, mon = fig5_stack
    assert mon.wait_for(lambda o: len(o.ack_seqs) > 10, timeout_s=10)
    junk = [b"", b"\xff\xfe garbage", msgspec.msgpack.encode({"type": "Detections/1", "header": 3}),
            msgspec.msgpack.encode({"type": "Nope/9"})]
    services = ["camera", "controller", "bridge", "fleet"]
    with zenoh.open(client_config(stack.endpoint)) as session:
        time.sleep(0.3)
        for svc in services:
            for key in stack.running[svc].runtime.subscribed:
                target = key.replace("*", "0")
                for data in junk:
                    session.put(target, data)
        # A valid batch naming an unknown robot, and a valid one that is far too old.
        hdr = FrameHeader(seq=10**9, stamp_ns=time.time_ns())
        session.put(stack.keys.commands, Codec(CommandBatch).encode(
            CommandBatch(header=hdr, ids=[99], v=[0.1], omega=[0.0], status=[0])))
        from skyherd.protocol.messages import Detections

        stray = Detections(header=FrameHeader(seq=10**9, stamp_ns=time.time_ns()), height_m=20.0, ids=[0, 99],
                           x=[0.0, 0.1], y=[0.0, 0.1], heading=[0.0, 0.0])
        session.put(stack.keys.detections, Codec(Detections).encode(stray))
        old = FrameHeader(seq=10**9 + 1, stamp_ns=time.time_ns() - 10**9)
        session.put(stack.keys.commands, Codec(CommandBatch).encode(
            CommandBatch(header=old, ids=[0], v=[0.1], omega=[0.0], status=[0])))
        # ...and one stamped 10 s in the future (never stale: issue 11 M5 accepted them all).
        future = FrameHeader(seq=10**9 + 2, stamp_ns=time.time_ns() + 10 * 10**9)
        session.put(stack.keys.commands, Codec(CommandBatch).encode(
            CommandBatch(header=future, ids=[0], v=[1.0], omega=[0.0], status=[0])))
        time.sleep(0.5)
    for svc in services:
        counters = stack.running[svc].runtime.counters
        assert counters["rejected"] >= len(junk) * len(stack.running[svc].runtime.subscribed), (svc, counters)
    bridge = stack.running["bridge"].runtime.counters
    assert bridge["unknown_robot"] >= 1 and bridge["stale_batch"] >= 1 and bridge["future_batch"] == 1
    assert 10**9 + 2 not in mon.obs.ack_seqs
    assert stack.running["controller"].runtime.counters["unknown_id"] == 1
    # Valid traffic went on, and the formation still converges.
    n_acks = len(mon.obs.ack_seqs)
    tol = stack.scenario.metrics.tolerance_m
    assert mon.wait_for(lambda o: len(o.ack_seqs) > n_acks + 20, timeout_s=3)
    assert mon.wait_for(lambda o: o.error[-1] < tol and o.sim_t[-1] > 10, timeout_s=30)


def test_supervisor_restarts_a_killed_service_and_down_leaves_nothing(tmp_path):
    from skyherd.deploy import supervisor

    run_dir = str(tmp_path / "run")
    port = free_port()
    procs = supervisor.up("fig5", run_dir=run_dir, port=port, fleet="sup", speed=SPEED)
    pids = {name: p["pid"] for name, p in procs.items()}
    try:
        world = World.from_scenario(load("fig5"))
        rt, mon = observe(f"tcp/127.0.0.1:{port}", "sup", world.target_shape_m)
        assert mon.wait_for(lambda o: len(o.ack_seqs) > 10, timeout_s=15)
        ok, rows = supervisor.status(run_dir)
        assert ok and {r["service"] for r in rows} == set(pids) >= {"vehicle", "drone", "controller"}
        assert all(r["alive"] for r in rows if r["service"] != "vehicle")  # the autopilot speaks MAVLink only

        os.kill(pids["controller"], signal.SIGKILL)  # mid-run
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            info = {p["name"]: p for p in supervisor.processes(supervisor.RunDir(tmp_path / "run"))}
            if info["controller"]["statename"] == "RUNNING" and info["controller"]["pid"] != pids["controller"]:
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"controller was not restarted: {info['controller']}")
        tol = 0.1
        assert mon.wait_for(lambda o: o.error and o.error[-1] < tol and o.sim_t[-1] > 12, timeout_s=30)
        n = len(mon.obs.ack_seqs)
        assert mon.wait_for(lambda o: len(o.ack_seqs) > n + 10, timeout_s=5)  # the new controller commands
        rt.close()
    finally:
        stopped = supervisor.down(run_dir)
    every = set(pids.values()) | set(stopped)
    for pid in every:
        assert not supervisor._alive(pid), f"pid {pid} survived `down`"
    with pytest.raises(supervisor.StackError, match="no stack is up"):
        supervisor.status(run_dir)


def test_bridge_scales_commands_into_the_limits_keeping_the_curvature():
    from skyherd.services.bridge import scale_into_limits

    v, w = scale_into_limits(0.3, 3.0, 0.2, 3.64, wheels=(0.11, 0.2))
    assert abs(v) + abs(w) * 0.055 <= 0.2 + 1e-12 and w / v == pytest.approx(10.0)
    assert scale_into_limits(-2.0, 0.5, 1.0, 3.0) == (-1.0, 0.25)  # reverse is limited the same way
    assert scale_into_limits(0.1, 0.2, 1.0, 3.0) == (0.1, 0.2)  # inside: untouched


def test_controller_telemetry_is_published_when_robots_are_missed():
    """Frames that miss a robot take the controller's partial path, whose H^d came out as numpy
    scalars: encoding ControllerTelemetry raised (``numpy.float64 is unsupported``), counted as
    an error, 202 times in 100 s with 100 robots and 150 times in a SITL run."""
    sc = load("fig5")
    sc = msgspec.structs.replace(sc, noise=msgspec.structs.replace(sc.noise, dropout=0.3))
    stack = ThreadStack(sc, speed=SPEED).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    from skyherd.protocol.messages import ControllerTelemetry

    got: list[ControllerTelemetry] = []
    rt.subscribe(stack.keys.controller_telemetry, ControllerTelemetry, lambda m, _k: got.append(m))
    try:
        assert mon.wait_for(lambda o: len(o.ack_seqs) > 40, timeout_s=20)
        counters = stack.running["controller"].runtime.counters
        assert counters["errors"] == 0, counters
        assert len(got) > 20 and all(isinstance(x, float) for x in got[-1].hd)
    finally:
        rt.close()
        stack.close()


def test_up_returns_only_once_the_router_listens(tmp_path):
    """supervisord says RUNNING as soon as the router's process has started; on a loaded
    machine a client opened right after ``up`` found nobody listening ("Unable to connect")."""
    import socket
    import threading

    from skyherd.deploy.supervisor import RunDir, StackError, wait_listening

    port = free_port()
    with pytest.raises(StackError, match=f"not listening on 127.0.0.1:{port}"):
        wait_listening(port, 0.3, RunDir(tmp_path))
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)

    def listen_late():
        time.sleep(0.5)
        server.bind(("127.0.0.1", port))
        server.listen()

    t = threading.Thread(target=listen_late)
    t.start()
    try:
        started = time.monotonic()
        wait_listening(port, 10.0, RunDir(tmp_path))
        assert time.monotonic() - started >= 0.4
    finally:
        t.join()
        server.close()


def test_the_fleet_itself_keeps_commands_inside_the_robots_limits(fig5_stack):
    """Issue 11, M1: v = omega = +-1e308 put straight on robot/<id>/cmd (past the bridge)
    scattered the simulated robots 22 m. A robot's firmware limits what it is told; so does the
    simulated fleet now, and counts it."""
    from skyherd.protocol.messages import VelocityCommand

    stack, mon = fig5_stack
    assert mon.wait_for(lambda o: o.last_truth is not None, timeout_s=10)
    start = (mon.obs.last_truth.x[0], mon.obs.last_truth.y[0], mon.obs.last_truth.sim_time_s)
    with zenoh.open(client_config(stack.endpoint)) as session:
        time.sleep(0.3)
        for k in range(20):
            sign = 1.0 if k % 2 == 0 else -1.0
            cmd = VelocityCommand(robot=0, v=sign * 1e308, omega=-sign * 1e308, issued_ns=time.time_ns())
            session.put(stack.keys.robot_cmd(0), Codec(VelocityCommand).encode(cmd))
            time.sleep(0.01)
        time.sleep(0.3)
    truth = mon.obs.last_truth
    moved = float(np.hypot(truth.x[0] - start[0], truth.y[0] - start[1]))
    v_max = stack.scenario.controller.v_max_mps
    assert moved <= v_max * (truth.sim_time_s - start[2]) + 1e-6
    assert max(map(abs, truth.v)) <= v_max + 1e-9
    assert stack.running["fleet"].runtime.counters["clamped"] >= 1
    health = stack.running["fleet"].runtime.health()
    assert health.state == "degraded" and "beyond the robots' limits" in health.detail


def test_one_frame_numbered_far_ahead_costs_a_few_frames_not_ten_seconds(fig5_stack):
    """Issue 11, M3: a Detections with seq = current + 299 made the controller drop the next
    298 real frames as late (9.97 s without commands). A steady stream behind resynchronises."""
    from skyherd.protocol.messages import Detections

    stack, mon = fig5_stack
    assert mon.wait_for(lambda o: len(o.ack_seqs) > 10, timeout_s=10)
    bogus = mon.obs.ack_seqs[-1] + 299
    with zenoh.open(client_config(stack.endpoint)) as session:
        time.sleep(0.3)
        n = len(mon.obs.ack_seqs)
        det = Detections(header=FrameHeader(seq=bogus, stamp_ns=time.time_ns()), height_m=20.0, ids=[0, 1],
                         x=[0.0, 0.1], y=[0.0, 0.1], heading=[0.0, 0.0])
        session.put(stack.keys.detections, Codec(Detections).encode(det))
        put_at = time.monotonic()
        assert mon.wait_for(lambda o: sum(1 for s in o.ack_seqs[n:] if s < bogus) >= 3, timeout_s=3)
        resumed_s = time.monotonic() - put_at
    assert resumed_s < 1.0, resumed_s
    assert stack.running["controller"].runtime.counters["seq_resyncs"] == 1


def test_the_estop_holds_across_a_bridge_restart(tmp_path):
    """Issue 11, E3 (and the safety rule: an e-stop holds until an authorised release, across
    restarts): SIGKILL the bridge while engaged and the robots moved again 1.3-2.3 s after its
    restart. The sources holding it are latched in a file the next bridge reads first."""
    from skyherd.protocol.keys import Keys
    from skyherd.services.bridge import BridgeService
    from skyherd.deploy.launcher import router_config
    from skyherd.services.runtime import Runtime

    latch = str(tmp_path / "state" / "estop.json")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sent = []

    class Robots:
        def send(self, cmd):
            sent.append(cmd)

    def batch(seq):
        return CommandBatch(header=FrameHeader(seq=seq, stamp_ns=time.time_ns()), ids=[0, 1], v=[0.5, 0.5],
                            omega=[0.0, 0.0], status=[0, 0])

    with Runtime("bridge", Keys("latch"), router_config(endpoint), connect_wait_s=0.0) as rt:
        first = BridgeService(rt, [0, 1], 1.0, 3.0, transport=Robots(), latch=latch)
        first.on_estop(EStop(engaged=True, source="operator"), rt.keys.estop("operator"))
        first.on_estop(EStop(engaged=True, source="drone"), rt.keys.estop("drone"))
        first.on_estop(EStop(engaged=False, source="drone"), rt.keys.estop("drone", engage=False))
        # ...killed here. The next bridge, same latch:
        second = BridgeService(rt, [0, 1], 1.0, 3.0, transport=Robots(), latch=latch)
        assert second.estop_engaged and second.estops == {"operator"}
        sent.clear()
        second.on_batch(batch(1), "k")
        assert not any(c.v for c in sent) and rt.counters["estopped"] == 1
        second.on_estop(EStop(engaged=False, source="operator"), rt.keys.estop("operator", engage=False))
        third = BridgeService(rt, [0, 1], 1.0, 3.0, transport=Robots(), latch=latch)
        assert not third.estop_engaged
        third.on_batch(batch(2), "k")
        assert [c.v for c in sent[-2:]] == [0.5, 0.5]
        # A latch that cannot be read holds the stop rather than forget it.
        with open(latch, "w") as f:
            f.write("{not json")
        assert BridgeService(rt, [0, 1], 1.0, 3.0, transport=Robots(), latch=latch).estops == {"operator"}


def test_a_target_set_at_run_time_outlives_a_controller_restart(tmp_path):
    """Issue 11: a target set through target/set was forgotten when the controller restarted:
    the robots then drove back to the start-up formation."""
    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Target
    from skyherd.services.controller import ControllerService, kept_target
    from skyherd.deploy.launcher import router_config
    from skyherd.services.runtime import Runtime

    world = World.from_scenario(load("fig5"))
    keep = str(tmp_path / "run" / "target.json")
    taught = Target(ids=[0, 1, 2, 3], x=[0.0, 0.1, 0.0, 0.1], y=[0.0, 0.0, 0.1, 0.1], height_m=20.0, source="taught")
    assert kept_target(keep, world.n) is None  # nothing kept yet: the start-up target
    with Runtime("controller", Keys("keep"), router_config(f"tcp/127.0.0.1:{free_port()}"), connect_wait_s=0.0) as rt:
        svc = ControllerService.from_world(rt, world)
        svc.keep_target = keep
        svc.on_target(taught, "k")
        svc._queryable.undeclare()
    assert kept_target(keep, world.n) == taught  # what the restarted controller drives to
    assert kept_target(keep, 3) is None  # ...unless it names robots the fleet does not have


def test_health_watch_picks_the_silent_service_only():
    from skyherd.services.health_watch import HealthWatch

    hw = HealthWatch(silent_s=5.0, grace_s=15.0)
    now = 1000.0
    hw.heard = {"camera": now - 1.0, "controller": now - 6.0, "bridge": now - 0.5}
    procs = [dict(name="camera", statename="RUNNING", now=now, start=now - 100, pid=1),
             dict(name="controller", statename="RUNNING", now=now, start=now - 100, pid=2),
             dict(name="fleet", statename="RUNNING", now=now, start=now - 5, pid=3),  # just started: grace
             dict(name="vehicle", statename="RUNNING", now=now, start=now - 100, pid=4),  # no Zenoh health
             dict(name="bridge", statename="STARTING", now=now, start=now - 100, pid=5)]
    assert [p["name"] for p in hw.frozen(procs, now)] == ["controller"]
    hw.heard = {k: now - 60.0 for k in hw.heard}  # nobody heard: the network, not a service
    assert hw.frozen(procs, now) == []


def test_estop_sources_are_bounded_in_name_and_number_and_the_operator_still_sees_its_own(tmp_path):
    """An attack: 80 sources of 64 characters and one of 3000 engaged the stop; the health
    detail was cut before "operator", so `skyherd estop` said the bridge never confirmed, and
    after a restart the bridge could not read its own latch."""
    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import EStop
    from skyherd.deploy.launcher import free_port, router_config
    from skyherd.services.bridge import MAX_ESTOP_SOURCES, BridgeService, estop_holders, read_latch
    from skyherd.services.runtime import Runtime

    latch = str(tmp_path / "estop.json")
    with Runtime("bridge", Keys("es"), router_config(f"tcp/127.0.0.1:{free_port()}"), connect_wait_s=0.0) as rt:
        bridge = BridgeService(rt, [0, 1], 1.0, 3.0, latch=latch)
        keys = rt.keys

        def engage(source: str) -> None:
            bridge.on_estop(EStop(engaged=True, source=""), f"{keys.base}/bridge/estop/{source}/engage")

        engage("x" * 3000)  # longer than any name: not an e-stop key at all
        assert rt.counters["rejected"] == 1 and not bridge.estop_engaged
        engage("operator")
        names = [f"s{i:02d}" + "y" * 60 for i in range(80)]
        for name in names:
            engage(name)
        assert len(bridge.estops) == MAX_ESTOP_SOURCES and rt.counters["estop_sources_full"] == 80 - 31
        bridge.watchdog()
        assert "operator" in estop_holders(rt.health().detail)  # what `skyherd estop` looks for
        assert estop_holders(rt.health().detail) == bridge.estops
        assert read_latch(latch) == bridge.estops  # a restart reads back what was held
        bridge.on_estop(EStop(engaged=False, source=""), f"{keys.base}/bridge/estop/operator/release")
        assert "operator" not in bridge.estops and bridge.estop_engaged


def test_a_health_report_counts_only_for_the_service_its_key_names():
    """An attack: a frozen controller was kept from being restarted for as long as anyone put
    ServiceHealth(service="controller", state="ok") on status/intruder."""
    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import ServiceHealth
    from skyherd.services.health_watch import HealthWatch

    keys = Keys("f")
    hw = HealthWatch(silent_s=5.0, grace_s=15.0)
    forged = ServiceHealth(service="controller", pid=1, stamp_ns=1, uptime_s=1.0, state="ok", detail="all fine")
    hw.on_health(forged, keys.status("intruder"))
    assert "controller" not in hw.heard
    hw.on_health(forged, keys.status("controller"))
    assert "controller" in hw.heard


def test_a_frozen_service_is_replaced(tmp_path):
    """Issue 11: a SIGSTOPped controller was never restarted (status said alive for ~10 s, then
    NO, forever). The stack's health watcher kills it after 5 s of silence; supervisord restarts
    it; the new one commands again."""
    from skyherd.deploy import supervisor

    run_dir = str(tmp_path / "run")
    port = free_port()
    procs = supervisor.up("fig5", run_dir=run_dir, port=port, fleet="frz", speed=SPEED, drone=False)
    pid = procs["controller"]["pid"]
    assert "health-watch" in procs
    try:
        world = World.from_scenario(load("fig5"))
        rt, mon = observe(f"tcp/127.0.0.1:{port}", "frz", world.target_shape_m)
        assert mon.wait_for(lambda o: len(o.ack_seqs) > 10, timeout_s=20)
        time.sleep(max(0.0, 16.0 - procs["controller"].get("now", 0) + procs["controller"].get("start", 0)))
        os.kill(pid, signal.SIGSTOP)
        frozen_at = time.monotonic()
        time.sleep(0.3)
        _, rows = supervisor.status(run_dir)  # meanwhile, status says so
        assert next(r for r in rows if r["service"] == "controller")["health"] == "silent"
        deadline = frozen_at + 30
        while time.monotonic() < deadline:
            info = {p["name"]: p for p in supervisor.processes(supervisor.RunDir(tmp_path / "run"))}
            if info["controller"]["statename"] == "RUNNING" and info["controller"]["pid"] != pid:
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"frozen controller was not replaced: {info['controller']}")
        replaced_s = time.monotonic() - frozen_at
        print(f"frozen controller replaced in {replaced_s:.1f} s")
        n = len(mon.obs.ack_seqs)
        assert mon.wait_for(lambda o: len(o.ack_seqs) > n + 10, timeout_s=15)  # the new controller commands
        assert replaced_s < 15, replaced_s
        rt.close()
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        supervisor.down(run_dir)


def test_soak_a_flood_of_bad_input_leaves_memory_logs_and_the_formation_alone(tmp_path):
    """Issue 11, bounded resources: every kind of bad payload on every key, and garbage on many
    distinct robot keys, for a bounded time against the stack as processes (RSS per process):
    no handler exception, RSS and logs flat, the formation kept."""
    import zenoh as z

    from skyherd.deploy import supervisor
    from skyherd.bench.robustness import Watcher, _dir_bytes, _rss_mb, malformed
    from skyherd.services.runtime import client_config

    run_dir = str(tmp_path / "run")
    port = free_port()
    supervisor.up("fig5", run_dir=run_dir, port=port, fleet="soak", speed=SPEED, drone=False)
    try:
        world = World.from_scenario(load("fig5"))
        tol = world.scenario.metrics.tolerance_m
        with z.open(client_config(f"tcp/127.0.0.1:{port}")) as session:
            from skyherd.protocol.keys import Keys

            keys = Keys("soak")
            w = Watcher(session, keys, world.target_shape_m)
            assert w.wait(lambda o: o.truth and o.truth[-1][2] < tol, 40)
            pids = {p["name"]: p["pid"] for p in supervisor.processes(supervisor.RunDir(tmp_path / "run"))}
            # Warm-up: the first floods size the buffers and arenas to the largest payloads (a 20 MB
            # one, an 8 MiB string); RSS then stays where it is (measured: flat over 8 floods).
            for _ in range(2):
                malformed(session, keys, seconds=3.0, distinct=2000)
            time.sleep(1.0)
            logs0 = _dir_bytes(tmp_path / "run" / "logs")
            # Two measured rounds. On a loaded machine a round's backlog can raise the allocator's
            # high-water mark past the warm-up's (34 MB once, in the bridge; 17 MB once in the
            # second round, after a first that added nothing): that is a step, paid once; a leak
            # grows every round. So one of the two rounds must add nothing.
            rss, sent = [], 0
            for _ in range(2):
                rss.append({n: _rss_mb(p) for n, p in pids.items()})
                sent += sum(malformed(session, keys, seconds=3.0, distinct=2000) for _ in range(2))
                time.sleep(2.0)
            rss.append({n: _rss_mb(p) for n, p in pids.items()})
            grown = {n: min(rss[1][n] - rss[0][n], rss[2][n] - rss[1][n]) for n in pids}
            step = {n: rss[2][n] - rss[0][n] for n in pids}
            logs = _dir_bytes(tmp_path / "run" / "logs") - logs0
            assert w.wait(lambda o: o.truth and o.truth[-1][2] < tol, 20)
        _, rows = supervisor.status(run_dir)
        assert sent > 10_000
        assert all(r["counters"].get("errors", 0) == 0 for r in rows), [(r["service"], r["counters"]) for r in rows]
        # MB: skyherd's services flat (before: 22 MB per 100k distinct keys, linearly). The router's
        # RSS is whatever payload zenoh still holds in flight when it is sampled (12 MB once, on a
        # loaded machine, with 20 MB payloads in the flood): bounded, not flat.
        ours = {n: g for n, g in grown.items() if n != "router"}
        assert max(ours.values()) < 10.0, (grown, step)
        assert max(step.values()) < 64.0, step  # and everything bounded
        assert logs < 96 * 1024, logs  # a line per kind and burst, not per payload
        assert all(pids[n] == p["pid"] for n, p in
                   {p["name"]: p for p in supervisor.processes(supervisor.RunDir(tmp_path / "run"))}.items())
    finally:
        supervisor.down(run_dir)
