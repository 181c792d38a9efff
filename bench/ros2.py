"""``skyherd bench ros2``: what the ROS 2 hop adds to a command, at 4, 20 and 100 robots, 30 Hz.

A real bridge (in this process) takes a CommandBatch per frame and fans it out on Zenoh; the
``ros2`` adapter (a process under the ROS 2 interpreter) turns each command into a TwistStamped
on the robot's topic. One probe process hears both: each robot's command on Zenoh (what the
simulated fleet would hear) and the same command as an rclpy callback on its topic (what a
robot's driver would hear), both on the probe's clock. ``added`` = ROS arrival - Zenoh arrival
of the same command (robot, frame stamp): exactly the ROS hop, the rest of the path in common.
``lost`` = commands heard on Zenoh that never came out of ROS. The floor, in the same run: bare
rclpy, one process publishing TwistStamped on N topics at the same rate to another (no skyherd
at all) -- what any ROS 2 node in Python pays for one DDS hop on this machine. DDS discovery on
localhost, a domain of the benchmark's own. ``bridge_*``: the same round with the adapter
``--via zenoh-bridge``, the probe hearing each command on the key zenoh-bridge-ros2dds would
take it from (``robot<i>/cmd_vel``): the adapter's hop to a robot's bridge, the bridge's own DDS
hop not counted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

from skyherd.protocol.keys import Keys
from skyherd.protocol.messages import CommandBatch, FrameHeader

from skyherd.services.ros2_env import INSTALL_HINT, private_domain_id, ros2_python, stop_ros_process
from skyherd.services.runtime import Runtime, client_config

SIZES: tuple[int, ...] = (4, 20, 100)
RATE_HZ: float = 30.0
SECONDS: float = 6.0


def _scenario(n: int, folder: str) -> str:
    from skyherd.bench.latency import _scenario_file
    from pathlib import Path

    return str(_scenario_file(n, Path(folder)))


def bench_ros2(sizes=SIZES, seconds: float = SECONDS, progress: bool = False) -> list[dict]:
    python = ros2_python()
    if python is None:
        raise SystemExit(f"skyherd bench ros2: {INSTALL_HINT}")
    rows = []
    for n in sizes:
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(private_domain_id()))
        r = _round(n, seconds, "dds", python, env)
        zb = _round(n, seconds, "zenoh-bridge", sys.executable, env)
        floor = np.asarray(_floor(python, n, seconds, env))
        zen, ros, added = (np.asarray(r[k]) for k in ("zenoh_ms", "ros_ms", "added_ms"))
        rows.append({"robots": n, "commands": int(r["zenoh_heard"]), "ros_heard": int(r["ros_heard"]),
                     "lost": int(r["lost"]),
                     "zenoh_p50_ms": float(np.percentile(zen, 50)), "ros_p50_ms": float(np.percentile(ros, 50)),
                     "added_p50_ms": float(np.percentile(added, 50)), "added_p99_ms": float(np.percentile(added, 99)),
                     "floor_p50_ms": float(np.percentile(floor, 50)) if floor.size else None,
                     "over_floor_p50_ms": float(np.percentile(added, 50) - np.percentile(floor, 50)) if floor.size
                     else None,
                     # the same commands through --via zenoh-bridge: adapter -> the bridge's Zenoh key
                     "bridge_heard": int(zb["ros_heard"]), "bridge_lost": int(zb["lost"]),
                     "bridge_added_p50_ms": float(np.percentile(zb["added_ms"], 50)),
                     "bridge_added_p99_ms": float(np.percentile(zb["added_ms"], 99))})
        if progress:
            print(f"bench ros2: {n} robots done", file=sys.stderr)
    return rows


def _round(n: int, seconds: float, via: str, python: str, env: dict) -> dict:
    """One round at n robots: a bridge in this process, the adapter (``via``) and a probe hearing
    each command on Zenoh and where the adapter puts it; the probe's figures."""
    import tempfile

    from skyherd.services.bridge import BridgeService
    from skyherd.deploy.launcher import free_port, router_config

    with tempfile.TemporaryDirectory(prefix="skyherd-bench-ros2-") as tmp:
        scenario = _scenario(n, tmp)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        fleet = f"benchros{n}"
        keys = Keys(fleet)
        router = Runtime("router", keys, router_config(endpoint), connect_wait_s=0.0)
        bridge_rt = Runtime("bridge", keys, client_config(endpoint))
        bridge = BridgeService(bridge_rt, list(range(n)), 1.0, 3.0, timeout_s=1.0)
        stop = threading.Event()
        bridge_thread = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
        bridge_thread.start()
        out = os.path.join(tmp, "probe.json")
        common = ["--connect", endpoint, "--fleet", fleet, "--scenario", scenario]
        ros = ["--discovery", "localhost", "--domain-id", env["ROS_DOMAIN_ID"]] if via == "dds" else []
        adapter = subprocess.Popen([python, "-m", "skyherd.services.ros2_robots", *common, *ros, "--via", via,
                                    "--type", "twist_stamped", "--timeout", "5"], env=env,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        probe = subprocess.Popen([python, "-m", "skyherd.bench.ros2", "--probe", out, "--robots", str(n), "--via", via,
                                  *common, *ros], env=env, stdout=subprocess.PIPE, text=True)
        try:
            probe.stdout.readline()  # "ready": subscribed on both sides
            ctl = Runtime("controller", keys, client_config(endpoint))
            _wait_serving(ctl, keys, adapter)  # commands sent before it listens would count as lost
            time.sleep(2.0 if via == "dds" else 0.5)  # discovery: DDS between the writers and readers; Zenoh is quick
            pub = ctl.publisher(keys.commands, CommandBatch)
            ids = list(range(n))
            frames = int(seconds * RATE_HZ)
            next_t = time.monotonic()
            for seq in range(1, frames + 1):
                pub.put(CommandBatch(header=FrameHeader(seq=seq, stamp_ns=time.time_ns()), ids=ids, v=[0.1] * n,
                                     omega=[0.0] * n, status=[0] * n))
                next_t += 1.0 / RATE_HZ
                time.sleep(max(0.0, next_t - time.monotonic()))
            time.sleep(1.0)
            ctl.close()
            probe.terminate()
            probe.wait(20)
            with open(out) as f:
                return json.load(f)
        finally:
            for p in (adapter, probe):
                stop_ros_process(p)
            stop.set()
            bridge_thread.join(5)  # its last zeros go out before its session closes
            bridge_rt.close()
            router.close()


def _wait_serving(rt: Runtime, keys: Keys, adapter: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until the adapter reports from its loop (a health detail is set there, after it has
    subscribed to the bridge's commands); RuntimeError if it exits or stays silent."""
    import queue

    from skyherd.protocol.messages import ServiceHealth
    from skyherd.services.runtime import Codec

    codec, reports = Codec(ServiceHealth), queue.Queue()
    sub = rt.session.declare_subscriber(keys.status("ros2"), lambda s: reports.put(codec.decode(s.payload.to_bytes())))
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if adapter.poll() is not None:
                raise RuntimeError(f"bench ros2: the adapter exited ({adapter.returncode}) before serving")
            try:
                if reports.get(timeout=0.2).detail:
                    return
            except queue.Empty:
                pass
        raise RuntimeError(f"bench ros2: the adapter sent no health report in {timeout_s:.0f} s")
    finally:
        sub.undeclare()


def _floor(python: str, n: int, seconds: float, env: dict) -> list[float]:
    """Bare rclpy -> rclpy latencies (ms) for n topics at RATE_HZ: the DDS hop's floor."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="skyherd-bench-ros2-floor-") as tmp:
        out = os.path.join(tmp, "floor.json")
        sub = subprocess.Popen([python, "-m", "skyherd.bench.ros2", "--floor-sub", out, "--robots", str(n)],
                               env=env, stdout=subprocess.PIPE, text=True)
        try:
            sub.stdout.readline()
            pub = subprocess.run([python, "-m", "skyherd.bench.ros2", "--floor-pub", str(seconds),
                                  "--robots", str(n)], env=env, timeout=seconds + 60)
            time.sleep(0.5)
            sub.terminate()
            sub.wait(20)
            if pub.returncode != 0:
                return []
            with open(out) as f:
                return json.load(f)
        finally:
            stop_ros_process(sub)


def _spin_until_sigterm(node) -> None:
    """Say "ready" (subscribed) on stdout, then take callbacks until SIGTERM."""
    import signal

    from skyherd.services.ros2_env import spinning_executor

    executor = spinning_executor()  # the one skyherd's own ROS 2 processes spin with
    executor.add_node(node)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    print("ready", flush=True)
    while not done.is_set():
        executor.spin_once(timeout_sec=0.05)


def _floor_process(argv: list[str]) -> int:
    """``--floor-pub SECONDS`` / ``--floor-sub OUT``, ``--robots N``: the bare rclpy hop."""
    import argparse

    import rclpy
    from geometry_msgs.msg import TwistStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from skyherd.services.ros2_robots import CdrTwist

    p = argparse.ArgumentParser(prog="bench_ros2 floor")
    p.add_argument("--floor-pub", type=float)
    p.add_argument("--floor-sub")
    p.add_argument("--robots", type=int, required=True)
    args = p.parse_args(argv)
    rclpy.init()
    node = rclpy.create_node("bench_floor")
    topics = [f"/skyherd_floor{i}" for i in range(args.robots)]
    if args.floor_pub is not None:
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)  # as the adapter's
        pubs = [node.create_publisher(TwistStamped, t, qos) for t in topics]
        time.sleep(2.0)  # discovery, as the adapter's round waits
        cdr = CdrTwist("twist_stamped")  # serialised bytes, as the adapter publishes
        next_t = time.monotonic()
        for _ in range(int(args.floor_pub * RATE_HZ)):
            for pub in pubs:
                pub.publish(cdr.pack(0.1, 0.0, time.time_ns()))
            next_t += 1.0 / RATE_HZ
            time.sleep(max(0.0, next_t - time.monotonic()))
        return 0
    lat: list[float] = []
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)  # as the probe's
    for t in topics:  # raw, as the probe's
        node.create_subscription(TwistStamped, t, lambda b: lat.append((time.time_ns() - CdrTwist.stamp_ns(b)) * 1e-6),
                                 qos, raw=True)
    _spin_until_sigterm(node)
    with open(args.floor_sub, "w") as f:
        json.dump(lat, f)
    return 0


def _probe(argv: list[str]) -> int:
    """The probe process (under the ROS 2 interpreter): hears every command on Zenoh and on ROS 2."""
    import argparse

    from skyherd.services.ros2_env import add_ros_args, apply_discovery, require_ros2
    from skyherd.services.runtime import add_common_args, zenoh_config

    p = argparse.ArgumentParser(prog="bench_ros2 probe")
    p.add_argument("--probe", required=True)
    p.add_argument("--robots", type=int, required=True)
    p.add_argument("--via", choices=("dds", "zenoh-bridge"), default="dds")
    add_common_args(p)
    add_ros_args(p)
    args = p.parse_args(argv)
    if args.via == "dds":
        require_ros2("skyherd.bench.ros2", argv)
        apply_discovery(args.domain_id, args.discovery)

    from skyherd.protocol.keys import robot_id_of
    from skyherd.protocol.messages import VelocityCommand
    from skyherd.services.ros2_robots import CdrTwist

    zen_at: dict[tuple[int, int], int] = {}
    ros_at: dict[tuple[int, int], int] = {}
    lock = threading.Lock()
    rt = Runtime("probe", Keys(args.fleet), zenoh_config(args))

    def on_zenoh(cmd: VelocityCommand, key: str) -> None:
        now = time.time_ns()
        if cmd.header is not None:
            with lock:
                zen_at[(robot_id_of(key), cmd.header.stamp_ns)] = now

    rt.subscribe(rt.keys.robot_cmd_all, VelocityCommand, on_zenoh)
    if args.via == "dds":
        node = _ros_side(args.robots, ros_at, lock)
    else:  # where a robot's zenoh-bridge-ros2dds would take it: robot<i>/cmd_vel, the same CDR bytes
        def on_bridge_key(sample) -> None:
            now = time.time_ns()
            rid = int(str(sample.key_expr).split("/", 1)[0][len("robot"):])
            with lock:
                ros_at[(rid, CdrTwist.stamp_ns(sample.payload.to_bytes()))] = now

        sub = rt.session.declare_subscriber("*/cmd_vel", on_bridge_key)
        import signal

        done = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: done.set())
        print("ready", flush=True)
        done.wait()
        sub.undeclare()
    with lock:
        both = [k for k in zen_at if k in ros_at]
        lost = [k for k in zen_at if k not in ros_at and k[1] > 0]
        result = {"zenoh_heard": len(zen_at), "ros_heard": len(ros_at), "lost": len(lost),
                  "zenoh_ms": [(zen_at[k] - k[1]) * 1e-6 for k in both],
                  "ros_ms": [(ros_at[k] - k[1]) * 1e-6 for k in both],
                  "added_ms": [(ros_at[k] - zen_at[k]) * 1e-6 for k in both]}
    with open(args.probe, "w") as f:
        json.dump(result, f)
    rt.close()
    if args.via == "dds":
        import rclpy

        node.destroy_node()
        rclpy.shutdown()
    return 0


def _ros_side(robots: int, ros_at: dict, lock: threading.Lock):
    """The probe's rclpy subscriptions, one per robot topic; spins until SIGTERM, returns the node."""
    import rclpy
    from geometry_msgs.msg import TwistStamped

    from skyherd.services.ros2_robots import CdrTwist

    rclpy.init()
    node = rclpy.create_node("bench_probe")

    def on_ros(rid: int):
        def cb(data: bytes) -> None:
            now = time.time_ns()
            stamp = CdrTwist.stamp_ns(data)
            with lock:
                ros_at[(rid, stamp)] = now
        return cb

    from rclpy.qos import QoSProfile, ReliabilityPolicy

    # Reliable like a driver, and deep enough that the probe's own pace loses nothing: what is
    # lost is lost between the bridge and DDS, not in the measuring.
    # Raw: a robot's driver (C++ mostly, one per robot) reads its own command in microseconds;
    # this one Python process hears all of them, and deserialising each (~20 us) would measure
    # the probe's queue, not the hop (floor at 100 robots 3.6 -> 1.6 ms when both went raw).
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    for rid in range(robots):
        node.create_subscription(TwistStamped, f"/robot{rid}/cmd_vel", on_ros(rid), qos, raw=True)
    _spin_until_sigterm(node)
    return node


if __name__ == "__main__":
    sys.exit(_floor_process(sys.argv[1:]) if any(a.startswith("--floor") for a in sys.argv[1:])
             else _probe(sys.argv[1:]))
