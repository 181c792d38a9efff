"""Several flying cameras in the live stack: every service a thread with its own Zenoh session, one
simulated MAVLink vehicle + drone adapter + camera per camera, a real embedded router."""

import numpy as np

from skyherd.deploy.launcher import ThreadStack
from skyherd.deploy.monitor import observe
from skyherd.sim.scenario import load

def test_losing_one_drone_holds_only_the_robots_no_other_camera_sees():
    stack = ThreadStack(load("relay"), speed=2.0, drone=True).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    ctl = stack.running["controller"]
    try:
        services = set(stack.running)
        assert {"camera-left", "camera-middle", "camera-right", "drone-left", "drone-middle", "drone-right",
                "vehicle-left", "vehicle-middle", "vehicle-right"} <= services
        # The team spreads from the middle view into the outer ones: wait until some robots are
        # out where only the left camera sees them, still driving.
        def left_only(o):
            x = np.asarray(o.last_truth.x) if o.last_truth is not None else np.zeros(0)
            return np.flatnonzero(x < -14.2 - 0.5)

        assert mon.wait_for(lambda o: len(left_only(o)) >= 2 and o.error and o.error[-1] > 1.0, 60), \
            f"the robots never spread into the left view: {ctl.runtime.detail}"
        with mon._lock:
            held = left_only(mon.obs)
        stack.vehicles["left"].go_silent(60.0)  # its link goes dead: the adapter loses it
        assert mon.wait_for(lambda o: "silent left" in ctl.runtime.detail, 8), ctl.runtime.detail
        with mon._lock:
            t_lost = mon.obs.last_truth
        x0, y0 = np.asarray(t_lost.x), np.asarray(t_lost.y)
        assert mon.wait_for(lambda o: o.last_truth.sim_time_s > t_lost.sim_time_s + 6.0, 15)
        with mon._lock:
            t_after = mon.obs.last_truth
        report = mon.report(0.1)
        moved = np.hypot(np.asarray(t_after.x) - x0, np.asarray(t_after.y) - y0)
        # Robots only the lost camera saw stand still; the right half, seen by the others, drives on.
        assert moved[held].max() < 0.05, (held, moved)
        right = np.arange(10, 15)
        assert moved[right].max() > 1.0, moved
        assert ctl.runtime.counters["robots_unseen"] >= len(held)
        assert report["min_distance_m"] > stack.scenario.avoidance.safety_radius_m
        assert ctl.runtime.degraded
    finally:
        rt.close()
        stack.close()


def test_rerun_shows_every_camera(tmp_path):
    import os

    from skyherd.services.telemetry import default_blueprint
    from test_telemetry import blueprint_views, read_recording, record_run

    plan, _ = record_run(load("wide40"), tmp_path, 150, 40, speed=2.0)
    # Per-camera services, and the control ones still logged by the recorder only.
    assert "recorder.rrd" in os.listdir(tmp_path / "parts") and "camera-west.rrd" not in os.listdir(tmp_path / "parts")
    _, rows = read_recording(plan.finish())
    for cam in ("west", "east"):
        for what in ("detections", "goals"):
            assert rows.get(f"/camera/{cam}/calibrated/{what}"), f"nothing logged on /camera/{cam}/calibrated/{what}"
        assert rows.get(f"/camera/{cam}/calibrated")  # each its own lens: overlays sit on its own image

    origins = [str(getattr(v, "origin", "")) for v in blueprint_views(default_blueprint(["west", "east"]).root_container)]
    assert {"camera/west", "camera/east", "world"} <= {o.strip("/") for o in origins}


def test_several_cameras_over_mutual_tls_each_on_its_own_keys(tmp_path):
    """Per-camera identities through a real mTLS router under the default-deny ACL: the relay
    converges, and one camera's certificate cannot speak for another camera."""
    import time

    import zenoh

    from skyherd.deploy import certs
    from skyherd.protocol.keys import Keys

    d = tmp_path / "certs"
    certs.init(d, fleet="tlscams", services=certs.identities_for(["left", "middle", "right"]))
    stack = ThreadStack(load("relay"), fleet="tlscams", speed=4.0, tls_dir=str(d)).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m,
                      conf=stack.session_config("monitor", identity="operator"))
    seen: list[str] = []
    try:
        assert mon.wait_for(lambda o: o.error and o.error[-1] < 0.1, timeout_s=40), stack.running["controller"].runtime.detail
        keys = Keys("tlscams")
        rt.session.declare_subscriber(f"{keys.base}/camera/*/detections",
                                      lambda s: seen.append(bytes(s.payload.to_bytes())))
        with zenoh.open(stack.session_config("camera-left")) as left:
            time.sleep(0.5)
            left.put(keys.for_camera("right").detections, b"spoofed by camera-left")
            left.put(keys.for_camera("left").detections, b"camera-left on its own key")
            time.sleep(1.0)
        assert b"camera-left on its own key" in seen and b"spoofed by camera-left" not in seen
        for name in ("controller", "camera-left", "camera-middle", "camera-right", "bridge"):
            counters = stack.running[name].runtime.counters
            assert counters["errors"] == 0, (name, dict(counters))
    finally:
        rt.close()
        stack.close()
