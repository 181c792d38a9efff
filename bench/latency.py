"""``skyherd bench latency`` and ``skyherd bench codec``.

latency: for N robots at 30 Hz, the whole stack runs as processes and every frame's latency from
capture (camera stamp) to "command accepted by the bridge" is collected, with the compute the
hops report (controller tick, bridge fan-out, codec). In the same run, the floor: raw Zenoh over
the same two hops through the same kind of router -- this process publishes a stamped payload
the size of a Detections message, a relay process republishes a CommandBatch-sized payload the
moment one arrives, and this process receives it. ``ratio = (p50 - compute p50) / floor p50``:
what the stack adds beyond its own computation, in units of bare transport.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from skyherd.protocol.messages import CommandBatch, Codec, Detections, FrameHeader

from skyherd.deploy.launcher import ProcessStack
from skyherd.deploy.monitor import observe
from skyherd.services.runtime import client_config

SIZES: tuple[int, ...] = (4, 20, 100)
RATE_HZ: float = 30.0


def _scenario_file(n: int, folder: Path) -> Path:
    """A static-camera scenario with n robots: grid target, seeded random start."""
    side = int(np.ceil(np.sqrt(n)))
    spacing = 2.0
    g = (np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] - (side - 1) / 2) * spacing
    height = max(20.0, 2.2 * side * spacing)
    extent = side * spacing * 1.4
    text = f"""
name = "bench{n}"
duration_s = 600.0
seed = {n}
[camera]
height_m = {height}
[robots]
random = {{ count = {n}, size_m = [{extent}, {extent}], min_separation_m = 1.2 }}
[target]
world_points = {json.dumps(g.tolist())}
camera = {{ x = 0.0, y = 0.0, height_m = {height} }}
[controller]
rate_hz = {RATE_HZ}
"""
    path = folder / f"bench{n}.toml"
    path.write_text(text)
    return path


def _payload_sizes(n: int) -> tuple[int, int]:
    det = Detections(header=FrameHeader(seq=1, stamp_ns=time.time_ns()), height_m=20.0, ids=list(range(n)),
                     x=[0.1] * n, y=[0.2] * n, heading=[0.3] * n)
    cmd = CommandBatch(header=det.header, ids=list(range(n)), v=[0.5] * n, omega=[0.1] * n, status=[0] * n)
    return len(Codec(Detections).encode(det)), len(Codec(CommandBatch).encode(cmd))


def relay(endpoint: str, size: int) -> None:
    """The floor's middle hop: republish a ``size``-byte payload, keeping the stamp."""
    import zenoh

    with zenoh.open(client_config(endpoint)) as session:
        pub = session.declare_publisher("skyherd/bench/floor/out")
        pad = bytes(max(0, size - 16))

        def on(sample) -> None:
            pub.put(sample.payload.to_bytes()[:16] + pad)

        session.declare_subscriber("skyherd/bench/floor/in", on)
        sys.stdin.read()  # until the parent closes our stdin


def _floor(endpoint: str, n: int, frames: int) -> list[float]:
    """One-way latency (ms) of stamped payloads over source -> router -> relay -> router -> sink."""
    import zenoh

    det_size, cmd_size = _payload_sizes(n)
    proc = subprocess.Popen([sys.executable, "-m", "skyherd.bench.latency", "relay", endpoint,
                             str(cmd_size)], stdin=subprocess.PIPE)
    got: list[float] = []
    done = threading.Event()
    try:
        with zenoh.open(client_config(endpoint)) as session:
            def on(sample) -> None:
                _, stamp = struct.unpack("<qq", sample.payload.to_bytes()[:16])
                got.append((time.time_ns() - stamp) * 1e-6)
                if len(got) >= frames:
                    done.set()

            session.declare_subscriber("skyherd/bench/floor/out", on)
            pub = session.declare_publisher("skyherd/bench/floor/in")
            pad = bytes(max(0, det_size - 16))
            time.sleep(1.0)  # the relay's subscriber reaches the router
            got.clear()
            for seq in range(frames):
                pub.put(struct.pack("<qq", seq, time.time_ns()) + pad)
                time.sleep(1.0 / RATE_HZ)
            done.wait(2.0)
    finally:
        proc.stdin.close()
        proc.wait(5)
    return got


def _warm(mon, timeout_s: float) -> dict:
    """Wait for the stack's first commands, then start counting afresh; returns every service's
    counters at that moment (what later rates are taken from)."""
    mon.wait_for(lambda o: len(o.latency_ms) > 5, timeout_s)
    with mon._lock:
        mon.obs.latency_ms.clear()
        mon.obs.compute_ms.clear()
        mon.obs.ack_seqs.clear()
        return {k: dict(h.counters) for k, h in mon.obs.health.items()}


def bench_latency(sizes: tuple[int, ...] = SIZES, seconds: float = 8.0, progress: bool = False) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            if progress:
                print(f"bench latency: {n} robots ...", file=sys.stderr)
            path = _scenario_file(n, Path(tmp))
            from skyherd.sim.scenario import World, load

            world = World.from_scenario(load(path))
            with ProcessStack(str(path), fleet=f"bench{n}") as stack:
                rt, mon = observe(stack.endpoint, stack.fleet, world.target_shape_m)
                _warm(mon, 15.0)
                time.sleep(seconds)
                rep = mon.report(0.1)
                floor = _floor(stack.endpoint, n, int(seconds * RATE_HZ))
                camera_frames = rep["counters"].get("camera", {}).get("frames", 0)
                rt.close()
            p50, comp = rep["latency_p50_ms"], rep["compute_p50_ms"]
            floor_p50 = float(np.percentile(floor, 50))
            rows.append({"robots": n, "p50_ms": round(p50, 3), "p99_ms": round(rep["latency_p99_ms"], 3),
                         "compute_p50_ms": round(comp, 3), "floor_p50_ms": round(floor_p50, 3),
                         "floor_p99_ms": round(float(np.percentile(floor, 99)), 3),
                         "ratio": round((p50 - comp) / floor_p50, 3), "frames": rep["frames_commanded"],
                         "dropped": rep["frames_missing"], "camera_frames": camera_frames})
    return rows


CAMERA_CASES: tuple[tuple[str, str], ...] = (("relay as one camera", "relay-one"), ("wide40", "wide40"),
                                             ("relay", "relay"))


def _one_camera_relay(folder: Path) -> Path:
    """The relay's robots and target under one camera at 60 m that sees them all: the
    single-camera baseline of the several-camera rows, measured in the same run."""
    from skyherd.sim.scenario import World, load

    sc = load("relay")
    w = World.from_scenario(sc)
    poses = [[float(x), float(y), float(np.degrees(a))] for x, y, a in w.initial_pose]
    text = f"""
name = "relay-one"
duration_s = 600.0
seed = {sc.seed}
[camera]
height_m = 60.0
[robots]
poses = {json.dumps(poses)}
footprint_radius_m = {sc.robots.footprint_radius_m}
[target]
world_points = {json.dumps([list(p) for p in sc.target.world_points])}
camera = {{ x = 0.0, y = 0.0, height_m = 60.0 }}
[avoidance]
safety_radius_m = {sc.avoidance.safety_radius_m}
[vision]
dictionary = "none"
"""
    path = folder / "relay-one.toml"
    path.write_text(text)
    return path


def bench_cameras(seconds: float = 8.0, progress: bool = False) -> list[dict]:
    """End-to-end latency (capture -> bridge) and frames with 1, 2 and 3 cameras at 30 Hz, every
    service a process, the cameras flying their paths themselves (no MAVLink vehicles: what is
    measured is the control path). ``camera_hz``: frames each camera delivered per second (the
    lowest of them); ``dropped``: batches the bridge never saw (controller -> bridge)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, name in CAMERA_CASES:
            if progress:
                print(f"bench cameras: {label} ...", file=sys.stderr)
            path = str(_one_camera_relay(Path(tmp))) if name == "relay-one" else name
            from skyherd.sim.scenario import World, load

            world = World.from_scenario(load(path))
            with ProcessStack(path, fleet=f"cams{len(rows)}", extra={"camera": ["--rate", f"{RATE_HZ:g}"]}) as stack:
                rt, mon = observe(stack.endpoint, stack.fleet, world.target_shape_m)
                before = _warm(mon, 20.0)
                t0 = time.monotonic()
                time.sleep(seconds)
                rep = mon.report(0.1)
                elapsed = time.monotonic() - t0
                rt.close()
            cams = [k for k in rep["counters"] if k == "camera" or k.startswith("camera-")]
            hz = [(rep["counters"][k].get("frames", 0) - before.get(k, {}).get("frames", 0)) / elapsed for k in cams]
            rows.append({"case": label, "cameras": len(world.cameras), "robots": world.n,
                         "p50_ms": round(rep["latency_p50_ms"], 3), "p99_ms": round(rep["latency_p99_ms"], 3),
                         "compute_p50_ms": round(rep["compute_p50_ms"], 3),
                         "camera_hz": round(min(hz), 1) if hz else None,
                         "batches_per_s": round(rep["frames_commanded"] / elapsed, 1),
                         "dropped": rep["frames_missing"]})
    return rows


def bench_codec(sizes: tuple[int, ...] = SIZES, reps: int = 2000) -> list[dict]:
    """Encode + decode per message: msgspec MessagePack with validation vs stdlib json without."""
    rows = []
    for n in sizes:
        det = Detections(header=FrameHeader(seq=7, stamp_ns=time.time_ns()), height_m=20.0, ids=list(range(n)),
                         x=np.random.rand(n).tolist(), y=np.random.rand(n).tolist(),
                         heading=np.random.rand(n).tolist())
        codec = Codec(Detections)
        as_dict = {"type": "Detections/1", "header": {"seq": 7, "stamp_ns": det.header.stamp_ns}, "height_m": 20.0,
                   "ids": det.ids, "x": det.x, "y": det.y, "heading": det.heading}

        def ours() -> None:
            codec.decode(codec.encode(det))

        def stdlib() -> None:
            json.loads(json.dumps(as_dict))

        times = []
        for fn in (ours, stdlib):
            fn()
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            times.append((time.perf_counter() - t0) / reps * 1e6)
        rows.append({"message": "Detections", "robots": n, "bytes": len(codec.encode(det)),
                     "msgspec_us": round(times[0], 2), "json_us": round(times[1], 2),
                     "ratio": round(times[0] / times[1], 3)})
    return rows


if __name__ == "__main__":  # the floor's relay process
    if len(sys.argv) == 4 and sys.argv[1] == "relay":
        relay(sys.argv[2], int(sys.argv[3]))
