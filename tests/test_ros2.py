"""Real ROS 2 robots and cameras (issue 14), against real rclpy nodes over real DDS.

The ROS side runs under the ROS 2 interpreter (``make ros2``: .venv-ros2) in subprocesses; DDS
discovery stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) on a domain id of
the test's own. Without the ROS 2 wheels these tests skip, saying why; the topic map's checks
need no ROS and always run.
"""

from __future__ import annotations

import json
import os
import queue
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from skyherd.protocol.keys import Keys
from skyherd.protocol.messages import CommandBatch, EStop, FrameHeader, VelocityCommand
from skyherd.services.bridge import BridgeService
from skyherd.deploy.launcher import free_port, router_config
from skyherd.services.ros2_env import INSTALL_HINT, ros2_python, stop_ros_process
from skyherd.services.ros2_robots import TopicMap, TopicMapError, load_topic_map
from skyherd.services.runtime import Runtime, client_config

ROS_PY = ros2_python()
needs_ros = pytest.mark.skipif(ROS_PY is None, reason=f"no ROS 2 interpreter: {INSTALL_HINT}")
NODES = Path(__file__).parent / "ros2_nodes"


def ros_env() -> dict:
    """Discovery on this machine only, on a domain of this test's own."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(random.randint(101, 200))
    return env


class Lines:
    """A subprocess's stdout, one JSON object per line, read on a thread."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.q.put(json.loads(line))
            except ValueError:
                pass

    def until(self, predicate, timeout_s: float) -> list[dict]:
        """Messages up to and including the first that satisfies ``predicate``; AssertionError if none."""
        got, end = [], time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                m = self.q.get(timeout=0.05)
            except queue.Empty:
                continue
            got.append(m)
            if predicate(m):
                return got
        raise AssertionError(f"not seen within {timeout_s} s; last: {got[-3:]}")

    def drain(self) -> list[dict]:
        out = []
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                return out


# ------------------------------------------------------------------ the topic map (no ROS needed)
def test_topic_map_template_explicit_entries_and_clear_errors(tmp_path):
    good = tmp_path / "robots.toml"
    good.write_text('topic = "/bot_{id}/cmd_vel"\ntype = "twist"\nframe_id = "odom"\n'
                    '[robots.2]\ntopic = "/tb3_0/cmd_vel"\ntype = "twist_stamped"\n')
    m = load_topic_map(str(good)).check(range(4))
    assert m.topic(0) == ("/bot_0/cmd_vel", "twist") and m.topic(2) == ("/tb3_0/cmd_vel", "twist_stamped")
    assert m.frame_id == "odom"
    bad = {
        'topic = "/r/cmd_vel"\n': "has no {id}",  # every robot on one topic
        'topic = "/r{id}/cmd_vel"\n[robots.0]\ntopic = "/r1/cmd_vel"\n': "share the topic",
        # relative to the root namespace: the same name (and the same Zenoh-bridge key)
        'topic = "/r{id}/cmd_vel"\n[robots.0]\ntopic = "r1/cmd_vel"\n': "share the topic /r1/cmd_vel",
        '[robots.1]\ntopic = "/a/cmd_vel"\n[robots.01]\ntopic = "/b/cmd_vel"\n': "listed twice",
        'topic = "/r{id}/cmd vel"\n': "not a valid ROS 2 topic name",
        'type = "twist_covariance"\n': "type must be one of",
        '[robots.9]\ntopic = "/x/cmd_vel"\n': "not in the fleet",
        '[robots.one]\ntopic = "/x/cmd_vel"\n': "robot ids are non-negative integers",
        'speed = 3\n': "unknown field",
        'topic = "/r{id}{nope}/cmd_vel"\n': "cannot be filled",
        'topic = [1, 2\n': "not TOML",
    }
    for text, why in bad.items():
        p = tmp_path / "bad.toml"
        p.write_text(text)
        with pytest.raises(TopicMapError, match=why) as err:
            load_topic_map(str(p)).check(range(4))
        assert str(p) in str(err.value)  # says which file
    assert TopicMap().check(range(3)).topic(1) == ("/robot1/cmd_vel", "twist")
    # The command line refuses it before anything starts (no ROS needed to say so).
    p = tmp_path / "bad.toml"
    p.write_text('[robots.9]\ntopic = "/x/cmd_vel"\n')
    proc = subprocess.run([sys.executable, "-m", "skyherd.services.ros2_robots", "--scenario", "fig5", "--map", str(p)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "robots [9] are not in the fleet" in proc.stderr


def test_without_ros2_nothing_imports_rclpy():
    """The main environment never loads ROS 2 unless asked: the CLI, every parser, the launcher."""
    code = ("import sys; from skyherd.services import cli, ros2_robots, ros2_fleet; from skyherd.deploy import launcher; "
            "cli.build_parser(); "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_a_camera_topic_that_cannot_be_is_a_clear_error():
    from skyherd.services.camera import SourceError, make_source
    from skyherd.sim.scenario import World, load

    sc = load("fig5")
    world = World.from_scenario(sc)
    for bad in ("ros2:relative/topic", "ros2:/bad topic", "ros2:/9lives/image", "ros2:"):
        with pytest.raises(SourceError, match="valid ROS 2 image topic"):
            make_source(bad, sc, world)


# ------------------------------------------------------------------ the adapter
@needs_ros
def test_adapter_bytes_are_rclpys_serialisation():
    """The adapter publishes CDR it lays out itself: byte for byte what rclpy's serialize_message
    gives, for Twist and TwistStamped, frame ids of every padding, extreme values and stamps."""
    out = subprocess.run([ROS_PY, str(NODES / "cdr_check.py")], capture_output=True, text=True, timeout=120,
                         env=ros_env())
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["checked"] == 5 * 6 * (1 + 7) and report["mismatched"] == 0, report


@needs_ros
def test_adapter_drives_ros2_robots_after_the_bridge(tmp_path):
    """v -> linear.x, omega -> angular.z, the rest 0; TwistStamped stamped with the frame and the
    map's frame_id; zeros on the bridge's watchdog, on an e-stop, on losing the bridge (its own
    watchdog) and when the adapter exits."""
    env = ros_env()
    fleet = "ros2test"
    keys = Keys(fleet)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    topics = ["/tb3_0/cmd_vel:twist_stamped", "/robot1/cmd_vel:twist", "/robot2/cmd_vel:twist", "/robot3/cmd_vel:twist"]
    mapfile = tmp_path / "robots.toml"
    mapfile.write_text('frame_id = "odom"\n[robots.0]\ntopic = "/tb3_0/cmd_vel"\ntype = "twist_stamped"\n')
    router = Runtime("router", keys, router_config(endpoint), connect_wait_s=0.0)
    bridge_rt = Runtime("bridge", keys, client_config(endpoint))
    bridge = BridgeService(bridge_rt, [0, 1, 2, 3], 1.0, 3.0)
    bridge_stop = threading.Event()
    bridge_thread = threading.Thread(target=bridge.run, args=(bridge_stop,), daemon=True)
    bridge_thread.start()
    test_rt = Runtime("controller", keys, client_config(endpoint))
    batches = test_rt.publisher(keys.commands, CommandBatch)
    estop = test_rt.publisher(keys.estop("operator"), EStop)
    release = test_rt.publisher(keys.estop("operator", engage=False), EStop)
    listener = subprocess.Popen([ROS_PY, str(NODES / "listener.py"), *topics], stdout=subprocess.PIPE, text=True,
                                env=env)
    # Started from the main environment, as a user's `skyherd ros2 robots` is: it re-executes
    # itself under the ROS 2 interpreter (both venvs share one real python binary).
    adapter = subprocess.Popen([sys.executable, "-m", "skyherd.services.ros2_robots", "--connect", endpoint, "--fleet", fleet,
                                "--scenario", "fig5", "--map", str(mapfile), "--discovery", "localhost",
                                "--domain-id", env["ROS_DOMAIN_ID"]], env=env)
    heard = Lines(listener)
    sending = threading.Event()
    stamps: set[int] = set()
    v, w = [0.3, 0.2, 0.1, 0.05], [0.5, -0.4, 0.3, 0.0]

    def controller() -> None:
        seq = 0
        while not done.is_set():
            if sending.is_set():
                seq += 1
                stamp = time.time_ns()
                stamps.add(stamp)
                batches.put(CommandBatch(header=FrameHeader(seq=seq, stamp_ns=stamp), ids=[0, 1, 2, 3], v=v, omega=w,
                                         status=[0, 0, 0, 0]))
            time.sleep(1 / 30)

    done = threading.Event()
    threading.Thread(target=controller, daemon=True).start()
    try:
        heard.until(lambda m: m.get("ready"), 20)
        sending.set()
        got = heard.until(lambda m: m.get("topic") == "/robot1/cmd_vel" and m["lx"] > 0, 20)
        got += heard.until(lambda m: m.get("topic") == "/tb3_0/cmd_vel" and m["lx"] > 0, 5)
        stamped = [m for m in got if m.get("topic") == "/tb3_0/cmd_vel" and m["lx"] > 0][-1]
        assert stamped["lx"] == pytest.approx(0.3) and stamped["az"] == pytest.approx(0.5)
        assert stamped["stamp_ns"] in stamps and stamped["frame_id"] == "odom"  # the frame's own stamp
        r1 = [m for m in got if m.get("topic") == "/robot1/cmd_vel" and m["lx"] > 0][-1]
        assert (r1["lx"], r1["az"]) == (pytest.approx(0.2), pytest.approx(-0.4))
        assert r1["ly"] == r1["lz"] == r1["ax"] == r1["ay"] == 0.0
        # The controller stops: the bridge's watchdog zeroes every robot, and the adapter passes it on.
        sending.clear()
        heard.drain()
        heard.until(lambda m: m.get("topic") == "/robot3/cmd_vel" and m["lx"] == 0 and m["az"] == 0, 3)
        # An e-stop while commands flow: zeros.
        sending.set()
        heard.until(lambda m: m.get("topic") == "/robot2/cmd_vel" and m["lx"] > 0, 5)
        estop.put(EStop(engaged=True, source="operator", stamp_ns=time.time_ns()))
        heard.until(lambda m: m.get("topic") == "/robot2/cmd_vel" and m["lx"] == 0, 3)
        time.sleep(0.3)
        heard.drain()
        time.sleep(0.5)
        assert all(m["lx"] == 0 and m["az"] == 0 for m in heard.drain() if "topic" in m)  # held while engaged
        release.put(EStop(engaged=False, source="operator", stamp_ns=time.time_ns()))
        heard.until(lambda m: m.get("topic") == "/robot2/cmd_vel" and m["lx"] > 0, 5)
        # The bridge goes away: the adapter's own watchdog zeroes robots whose commands stopped.
        sending.clear()
        bridge_stop.set()
        bridge_thread.join(5)
        bridge_rt.close()
        direct = test_rt.publisher(keys.robot_cmd(1), VelocityCommand)
        # A stamp no ROS 2 time can hold (int32 seconds) is dropped and counted, not sent garbled
        direct.put(VelocityCommand(robot=1, v=0.9, omega=0.0, issued_ns=time.time_ns(),
                                   header=FrameHeader(seq=1, stamp_ns=2 ** 62)))
        for _ in range(10):  # as a bridge would, then silence
            direct.put(VelocityCommand(robot=1, v=0.25, omega=0.0, issued_ns=time.time_ns()))
            time.sleep(0.03)
        got = heard.until(lambda m: m.get("topic") == "/robot1/cmd_vel" and m["lx"] == pytest.approx(0.25), 3)
        assert not any(m.get("lx") == pytest.approx(0.9) for m in got)
        t0 = time.monotonic()
        heard.until(lambda m: m.get("topic") == "/robot1/cmd_vel" and m["lx"] == 0, 3)
        assert time.monotonic() - t0 < 1.5  # its timeout is 0.3 s
        # Commands still flowing while the adapter stops: the last word to every robot is zero
        # (a command that arrived between its exit zeros went out after them, once).
        streaming = threading.Event()

        def stream() -> None:
            while not streaming.is_set():
                direct.put(VelocityCommand(robot=1, v=0.25, omega=0.0, issued_ns=time.time_ns()))
                time.sleep(0.01)

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        heard.until(lambda m: m.get("topic") == "/robot1/cmd_vel" and m["lx"] > 0, 3)
        adapter.send_signal(signal.SIGTERM)
        assert adapter.wait(10) == 0
        streaming.set()
        streamer.join(2)
        time.sleep(0.5)
        last = {}
        for m in heard.drain():
            if "topic" in m:
                last[m["topic"]] = m
        assert set(last) == {t.rsplit(":", 1)[0] for t in topics}
        assert all(m["lx"] == 0 and m["az"] == 0 for m in last.values())
    finally:
        done.set()
        for p in (adapter, listener):
            stop_ros_process(p, signal.SIGINT)
        bridge_stop.set()
        test_rt.close()
        router.close()


@needs_ros
def test_a_stopped_ros_process_leaves_no_dds_segments_behind():
    """The bench and these tests killed their ROS 2 processes with SIGKILL, and each left its Fast
    DDS shared-memory segments in /dev/shm (636 files after a day; with them the bench's floor
    heard nothing in 2 of 6 runs). stop_ros_process lets the node leave DDS first."""
    shm = Path("/dev/shm")
    if not shm.is_dir():
        pytest.skip("no /dev/shm on this machine")

    def segments() -> set[str]:
        return {p.name for p in shm.iterdir() if p.name.startswith("fastdds_") or "fastdds" in p.name}

    before = segments()
    listener = subprocess.Popen([ROS_PY, str(NODES / "listener.py"), "/leak_check/cmd_vel:twist"],
                                stdout=subprocess.PIPE, text=True, env=ros_env())
    try:
        Lines(listener).until(lambda m: m.get("ready"), 20)
        assert segments() - before, "the node made no shared-memory segment: nothing to check"
    finally:
        stop_ros_process(listener, signal.SIGINT)
    assert listener.returncode == 0
    assert not (segments() - before), sorted(segments() - before)


@needs_ros
def test_camera_source_reads_image_compressed_image_and_camera_info():
    env = ros_env()
    proc = subprocess.run([ROS_PY, str(NODES / "camera_check.py")], capture_output=True, text=True, env=env, timeout=90)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    for kind in ("image", "compressed"):
        assert r[kind]["ids"] == r["expected_ids"], r[kind]  # every marker found in the decoded frame
        assert r[kind]["stamp_is_a_header_stamp"]  # the header's stamp, carried to the latency figures
        assert r[kind]["K"] == r["K"]  # intrinsics from CameraInfo


@needs_ros
def test_closed_loop_through_ros2_converges(monkeypatch):
    """``skyherd run fig5 --robots ros2``: the simulated robots are rclpy nodes on their cmd_vel,
    driven by the adapter after the bridge; the stack converges as it does on Zenoh alone."""
    from skyherd.services.cli import _ros2_plan, build_parser
    from skyherd.deploy.launcher import ProcessStack
    from skyherd.deploy.monitor import observe
    from skyherd.sim.scenario import World, load

    env = ros_env()
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID"):
        monkeypatch.setenv(k, env[k])
    plan = _ros2_plan(build_parser().parse_args(["run", "fig5", "--robots", "ros2"]))  # what `run` would use
    assert plan.domain_id == int(env["ROS_DOMAIN_ID"]) and plan.discovery == "localhost"
    shape = World.from_scenario(load("fig5")).target_shape_m
    with ProcessStack("fig5", fleet="ros2loop", speed=3.0, ros2=plan) as stack:
        assert stack.services[-1] == "ros2"
        rt, mon = observe(stack.endpoint, "ros2loop", shape)
        try:
            # until converged (it starts slowly: two interpreters re-executed under ROS 2, DDS discovery)
            ok = mon.wait_for(lambda o: len(o.error) > 10 and o.error[-1] < 0.1, 90)
            report = mon.report(0.1)
        finally:
            rt.close()
    assert ok, report
    assert report["min_distance_m"] > 0.8  # fig5's safety radius
    assert report["frames_commanded"] > 30 and report["frames_missing"] <= 2
    assert "ros2" in report["rejected"] and all(v == 0 for v in report["rejected"].values())


def test_supervised_stack_runs_the_ros2_services_under_the_ros2_interpreter(tmp_path):
    """`up --robots ros2`: the fleet and the adapter are programs of their own, under rclpy's
    interpreter, on the stack's domain with discovery on localhost."""
    from skyherd.deploy.launcher import Ros2Plan
    from skyherd.deploy.supervisor import RunDir, write_config

    run = RunDir(tmp_path)
    plan = Ros2Plan("/opt/ros-python", 42)
    info = write_config(run, "fig5", free_port(), "f", 1.0, drone=False, ros2=plan)
    assert info["services"][-2:] == ["ros2", "health-watch"] and info["ros2"]["domain_id"] == 42
    conf = run.conf.read_text()
    fleet = next(line for line in conf.splitlines() if "skyherd.services.ros2_fleet" in line)
    adapter = next(line for line in conf.splitlines() if "skyherd.services.ros2_robots" in line)
    for line in (fleet, adapter):
        assert "/opt/ros-python -m" in line and "--domain-id 42 --discovery localhost" in line


@needs_ros
def test_bench_ros2_hears_every_command_on_both_sides():
    """``skyherd bench ros2`` on a small fleet: every command the bridge fanned out on Zenoh comes
    out of ROS 2 (raw subscriptions, the stamp read from the bytes), and the floor runs."""
    from skyherd.bench.ros2 import RATE_HZ, bench_ros2

    (row,) = bench_ros2(sizes=(3,), seconds=1.0)
    assert row["robots"] == 3
    assert row["commands"] >= 3 * int(RATE_HZ) * 0.9  # a frame or two may fall in the start-up
    assert row["lost"] == 0 and row["ros_heard"] >= row["commands"]
    assert 0.0 < row["zenoh_p50_ms"] < row["ros_p50_ms"] < 1000.0  # the ROS hop comes after the Zenoh one
    assert row["floor_p50_ms"] is not None and 0.0 < row["floor_p50_ms"] < 1000.0
    # ...and through --via zenoh-bridge, every command reaches the bridge's key
    assert row["bridge_lost"] == 0 and row["bridge_heard"] >= 3 * int(RATE_HZ) * 0.9
    assert 0.0 < row["bridge_added_p50_ms"] <= row["bridge_added_p99_ms"] < 1000.0


# ------------------------------------------------- the Zenoh-bridge path (no ROS needed on this side)
def test_bridge_key_is_the_topic_without_its_slash_and_bad_ones_are_errors():
    from skyherd.services.ros2_robots import bridge_key

    assert bridge_key("/tb3_0/cmd_vel") == "tb3_0/cmd_vel"
    assert bridge_key("robot1/cmd_vel") == "robot1/cmd_vel"  # relative to the root namespace
    assert bridge_key("/robot1/cmd_vel", "lab/") == "lab/robot1/cmd_vel"
    with pytest.raises(TopicMapError, match="node-relative"):
        bridge_key("~/cmd_vel")
    # From the command line: a clear error before anything starts.
    out = subprocess.run([sys.executable, "-m", "skyherd.services.ros2_robots", "--scenario", "fig5", "--via",
                          "zenoh-bridge", "--topic", "~/robot{id}/cmd_vel"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "node-relative" in out.stderr, out.stderr
    out = subprocess.run([sys.executable, "-m", "skyherd.services.ros2_robots", "--scenario", "fig5", "--key-prefix",
                          "lab"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "--key-prefix is for --via zenoh-bridge" in out.stderr, out.stderr
    for flags, why in ((["--key-prefix", "lab/*"], "--key-prefix 'lab/\\*': \\* cannot be in a key"),
                       (["--key-prefix", "a//b"], "--key-prefix 'a//b': an empty chunk"),
                       (["--domain-id", "7"], "DDS settings")):
        out = subprocess.run([sys.executable, "-m", "skyherd.services.ros2_robots", "--scenario", "fig5", "--via",
                              "zenoh-bridge", *flags], capture_output=True, text=True, timeout=60)
        assert out.returncode != 0 and re.search(why, out.stderr), out.stderr


def test_zenoh_bridge_path_puts_the_cdr_on_the_bridges_keys_after_the_bridge(tmp_path):
    """``--via zenoh-bridge``: each robot's command as the CDR bytes rclpy would publish (pinned by
    test_adapter_bytes_are_rclpys_serialisation), on the key zenoh-bridge-ros2dds routes its topic
    on; zeros on the adapter's own watchdog and on exit; health says which keys no bridge hears.
    No ROS 2 installed on this side: a plain Zenoh subscriber stands where the bridge would."""
    import struct

    from skyherd.protocol.messages import ServiceHealth
    from skyherd.services.ros2_robots import CdrTwist
    from skyherd.services.runtime import Codec

    fleet, keys = "zbridge", Keys("zbridge")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mapfile = tmp_path / "robots.toml"
    mapfile.write_text('frame_id = "odom"\n[robots.0]\ntopic = "/tb3_0/cmd_vel"\ntype = "twist_stamped"\n')
    router = Runtime("router", keys, router_config(endpoint), connect_wait_s=0.0)
    test_rt = Runtime("controller", keys, client_config(endpoint))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    adapter = subprocess.Popen([sys.executable, "-m", "skyherd.services.ros2_robots", "--connect", endpoint,
                                "--fleet", fleet, "--scenario", "fig5", "--map", str(mapfile), "--via", "zenoh-bridge",
                                "--key-prefix", "lab"], env=env)
    health: queue.Queue = queue.Queue()
    codec = Codec(ServiceHealth)
    test_rt.session.declare_subscriber(keys.status("ros2"), lambda s: health.put(codec.decode(s.payload.to_bytes())))
    got: queue.Queue = queue.Queue()
    subs = []
    try:
        def state(pred, timeout_s: float) -> ServiceHealth:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                try:
                    h = health.get(timeout=0.2)
                except queue.Empty:
                    continue
                if pred(h):
                    return h
            raise AssertionError(f"no such health report within {timeout_s} s")

        # Nobody routes the keys yet: health names them.
        h = state(lambda h: "no subscriber" in h.detail, 20)
        assert h.state == "degraded" and "Zenoh key" in h.detail and "lab/" in h.detail, h.detail
        for key in ("lab/tb3_0/cmd_vel", "lab/robot1/cmd_vel", "lab/robot2/cmd_vel", "lab/robot3/cmd_vel"):
            subs.append(test_rt.session.declare_subscriber(key, lambda s: got.put((str(s.key_expr), s.payload.to_bytes()))))
        state(lambda h: "no subscriber" not in h.detail, 10)
        direct = {rid: test_rt.publisher(keys.robot_cmd(rid), VelocityCommand) for rid in (0, 1)}
        stamp = 1_765_000_000_123_456_789
        deadline = time.monotonic() + 10
        seen: dict[str, bytes] = {}
        while time.monotonic() < deadline and not ({"lab/tb3_0/cmd_vel", "lab/robot1/cmd_vel"} <= set(seen)):
            direct[0].put(VelocityCommand(robot=0, v=0.3, omega=0.5, issued_ns=time.time_ns(),
                                          header=FrameHeader(seq=1, stamp_ns=stamp)))
            direct[1].put(VelocityCommand(robot=1, v=0.2, omega=-0.4, issued_ns=time.time_ns()))
            time.sleep(0.03)
            while not got.empty():
                key, data = got.get()
                if data[-48:] != bytes(48):  # not a zero
                    seen[key] = data
        assert seen.get("lab/tb3_0/cmd_vel") == CdrTwist("twist_stamped", "odom").pack(0.3, 0.5, stamp)
        assert struct.unpack("<4s6d", seen["lab/robot1/cmd_vel"]) == (b"\x00\x01\x00\x00", 0.2, 0, 0, 0, 0, -0.4)
        # The commands stop: the adapter's watchdog (0.3 s) sends zeros.
        t0 = time.monotonic()
        while True:
            key, data = got.get(timeout=3)
            if key == "lab/robot1/cmd_vel" and struct.unpack("<4s6d", data)[1] == 0.0:
                break
        assert time.monotonic() - t0 < 1.5
        # On exit: the last word on every key is a zero.
        for _ in range(5):
            direct[1].put(VelocityCommand(robot=1, v=0.25, omega=0.0, issued_ns=time.time_ns()))
            time.sleep(0.02)
        adapter.send_signal(signal.SIGTERM)
        assert adapter.wait(10) == 0
        time.sleep(0.3)
        last = {}
        while not got.empty():
            key, data = got.get()
            last[key] = data
        assert set(last) == {"lab/tb3_0/cmd_vel", "lab/robot1/cmd_vel", "lab/robot2/cmd_vel", "lab/robot3/cmd_vel"}
        assert all(data[-48:] == bytes(48) for data in last.values())  # the six doubles are zero
    finally:
        if adapter.poll() is None:
            adapter.kill()
        adapter.wait(5)
        test_rt.close()
        router.close()
