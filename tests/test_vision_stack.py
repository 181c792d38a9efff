"""From pixels through the running services: the camera renders frames and finds markers, the
controller sees nothing else; targets defined by images, served to late joiners, taught live."""

from __future__ import annotations

import time

import cv2
import numpy as np
import zenoh

from skyherd.protocol.messages import Codec, Image, Target
from skyherd.deploy.launcher import ThreadStack
from skyherd.deploy.monitor import observe
from skyherd.services.runtime import client_config
from skyherd.services.target import load_target, save_target, target_from_image, target_shape_m
from skyherd.services.vision import CameraModel
from skyherd.sim.camera import CameraPose
from skyherd.sim.render import Renderer
from skyherd.sim.scenario import load

SPEED = 3.0


def query_target(endpoint: str, key: str) -> Target:
    with zenoh.open(client_config(endpoint)) as session:
        replies = list(session.get(key, timeout=3.0))
    assert replies, f"no answer on {key}"
    return Codec(Target).decode(replies[0].ok.payload.to_bytes())


def test_fig5_converges_from_pixels_through_the_services():
    stack = ThreadStack(load("fig5"), speed=SPEED, source="render", jpeg_rate_hz=5.0).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    images: list[Image] = []
    rt.subscribe(stack.keys.camera_image, Image, lambda m, _k: images.append(m))
    try:
        tol = stack.scenario.metrics.tolerance_m
        assert mon.wait_for(lambda o: o.error and o.error[-1] < tol and o.sim_t[-1] > 10, timeout_s=40)
        rep = mon.report(tol)
        assert rep["min_distance_m"] > stack.scenario.avoidance.safety_radius_m
        camera = stack.running["camera"].runtime.counters
        # The live camera searches windows once robots are tracked (the first window search
        # comes before any comparison of costs). How often after that is the detector's choice
        # by measured wall time: in two of four clean-clone CI runs this session it took whole
        # frames for long stretches (2 and 52 windows against 145 and 100 whole frames; 145
        # against 5 on a quiet machine); probably the stack's other threads holding the GIL
        # through the windows' many short calls (not proven). tests/test_vision.py holds the
        # choice itself.
        assert camera["frames"] > 50 and camera["roi_searches"] >= 1, dict(camera)
        # Telemetry frames: JPEG, at about the display rate, decodable.
        assert 0 < len(images) < camera["frames"] / 3
        frame = cv2.imdecode(np.frombuffer(images[-1].data, np.uint8), cv2.IMREAD_COLOR)
        assert frame.shape == (720, 1280, 3) and images[-1].height_m == 20.0
        # The controller serves the target it drives to, to anyone who asks later.
        served = query_target(stack.endpoint, stack.keys.target)
        np.testing.assert_allclose(np.column_stack([served.x, served.y]), stack.world.target_image)
    finally:
        rt.close()
        stack.close()


def test_target_from_image_round_trip(tmp_path):
    """Photograph a formation the scenario never mentions, detect it, drive the fleet into it."""
    sc = load("fig5")
    diamond = np.array([[-7.5, -9.0], [-11.0, -5.5], [-4.0, -5.5], [-7.5, -2.0]])
    photo_cam = CameraPose(-7.0, -5.0, 0.9, 20.0)
    stack = ThreadStack(sc, speed=SPEED)  # not started: for its world (intrinsics)
    intr = stack.world.intrinsics
    img = Renderer(intr, np.arange(4)).render(np.column_stack([diamond, np.zeros(4)]), photo_cam)
    cv2.imwrite(str(tmp_path / "diamond.png"), img)
    camera_file = CameraModel.from_intrinsics(intr).save(tmp_path / "cam.yaml")
    target = target_from_image(tmp_path / "diamond.png", CameraModel.load(camera_file), 20.0, fleet_ids=range(4))
    target = load_target(save_target(target, tmp_path / "diamond.json"))

    stack = ThreadStack(sc, speed=SPEED, source="render", target=target).start()
    shape = target_shape_m(target, 4)
    rt, mon = observe(stack.endpoint, stack.fleet, shape)
    try:
        tol = sc.metrics.tolerance_m
        # Settled, not just inside the tolerance: the error is measured against the shape as
        # detected in the photo, the check below against the true diamond, and a fleet still
        # closing in (0.0999 m) failed it on a loaded machine (0.10003 m).
        assert mon.wait_for(lambda o: o.error and o.error[-1] < 0.5 * tol and o.sim_t[-1] > 10, timeout_s=60)
        # The fleet's own geometry matches the diamond (up to a rigid motion).
        from skyherd.services.core.homography import rigid_alignment_rms

        xy = np.column_stack([mon.obs.last_truth.x, mon.obs.last_truth.y])
        assert rigid_alignment_rms(xy, diamond) < tol
    finally:
        rt.close()
        stack.close()


def test_snapshot_teaches_the_live_formation_and_applies_it(tmp_path):
    from skyherd.services.target import main as target_main

    stack = ThreadStack(load("fig5"), speed=SPEED, source="render", jpeg_rate_hz=10.0).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    try:
        assert mon.wait_for(lambda o: o.sim_t and o.sim_t[-1] > 2.0, timeout_s=10)
        out = tmp_path / "taught.json"
        assert target_main(["snapshot", "--connect", stack.endpoint, "--fleet", stack.fleet, "-o", str(out),
                            "--apply"]) == 0
        taught = load_target(out)
        assert taught.ids == [0, 1, 2, 3] and taught.height_m == 20.0 and "snapshot" in taught.source
        assert out.with_suffix(".jpeg").is_file()  # the frame it came from
        ctl = stack.running["controller"].runtime.counters
        assert mon.wait_for(lambda o: ctl["targets_set"] == 1, timeout_s=3)
        assert query_target(stack.endpoint, stack.keys.target) == taught
        # The robots are (nearly) where the snapshot saw them: the new goal is where they stand.
        shape = target_shape_m(taught, 4)
        mon.target_shape_m = shape
        assert mon.wait_for(lambda o: o.error and o.error[-1] < 0.1, timeout_s=10)
    finally:
        rt.close()
        stack.close()


def test_a_bad_live_target_is_refused_and_the_old_one_kept():
    stack = ThreadStack(load("fig5"), speed=SPEED).start()
    try:
        stray = Target(ids=[0, 1, 9], x=[0.0, 0.1, 0.2], y=[0.0, 0.0, 0.1], height_m=20.0)
        with zenoh.open(client_config(stack.endpoint)) as session:
            time.sleep(0.3)
            session.put(stack.keys.target_set, Codec(Target).encode(stray))
            session.put(stack.keys.target_set, b"junk")
            time.sleep(0.5)
        ctl = stack.running["controller"].runtime.counters
        assert ctl["targets_refused"] == 1 and ctl["rejected"] >= 1 and ctl["targets_set"] == 0
        assert query_target(stack.endpoint, stack.keys.target).ids == [0, 1, 2, 3]
    finally:
        stack.close()


def test_snapshot_without_a_stack_says_so(capsys):
    from skyherd.deploy.launcher import free_port
    from skyherd.services.target import main as target_main

    rc = target_main(["snapshot", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5"])
    assert rc == 2 and "router" in capsys.readouterr().err


def test_snapshot_takes_the_frame_that_shows_every_robot(tmp_path):
    """One frame can miss a marker (CI, loaded: a snapshot of robots 1-3 only). With 20 % of
    detections missed, most single frames miss one of the four; a second of frames has one that
    shows them all."""
    import msgspec

    from skyherd.services.target import main as target_main

    sc = load("fig5")
    sc = msgspec.structs.replace(sc, noise=msgspec.structs.replace(sc.noise, dropout=0.2))
    stack = ThreadStack(sc, speed=SPEED).start()
    try:
        out = tmp_path / "taught.json"
        for _ in range(3):  # three snapshots: each must find them all
            assert target_main(["snapshot", "--connect", stack.endpoint, "--fleet", stack.fleet, "-o", str(out)]) == 0
            assert load_target(out).ids == [0, 1, 2, 3]
    finally:
        stack.close()
