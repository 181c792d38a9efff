"""Pixels: the renderer, the marker detector, camera files, frame sources and image targets."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.protocol.messages import FrameHeader, Image
from skyherd.services.camera import HeightFromDrone, VideoSource, ZenohImageSource, make_source
from skyherd.services.target import TargetError, load_target, save_target, target_from_image, target_from_markers
from skyherd.services.vision import CameraFileError, CameraModel, MarkerDetector
from skyherd.sim.camera import CameraPose, Intrinsics, heading_to_image, project
from skyherd.sim.render import RenderEffects, Renderer
from skyherd.sim.scenario import World, load

INTR = Intrinsics()


def grid_fleet(n: int, spacing: float, rng) -> np.ndarray:
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * spacing
    g = g - g.mean(axis=0) + rng.uniform(-0.2, 0.2, g.shape)
    return np.column_stack([g, rng.uniform(-np.pi, np.pi, n)])


def angle_error_deg(a, b):
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


HD = Intrinsics(1920, 1080, 1350.0, 1350.0, 960.0, 540.0)  # the same lens at 1080p
# robots: camera height, grid spacing, camera yaw, intrinsics. 100 robots fill the view from 30 m,
# where a 0.5 m marker is 15 px at 720p, too small to read reliably: they get the 1080p camera.
CASES = {4: (20.0, 2.5, 0.5, INTR), 20: (20.0, 2.2, 0.4, INTR), 100: (30.0, 2.0, 0.1, HD)}


@pytest.mark.parametrize("n", [4, 20, 100])
def test_render_then_detect_recovers_positions_and_headings(n, rng):
    height, spacing, yaw, intr = CASES[n]
    pose = grid_fleet(n, spacing, rng)
    cam = CameraPose(0.3, -0.2, yaw, height)
    frame = Renderer(intr, np.arange(n)).render(pose, cam)
    assert frame.shape == (intr.height, intr.width, 3) and frame.dtype == np.uint8
    m = MarkerDetector(CameraModel.from_intrinsics(intr), range(n)).detect(frame)
    assert m.ids.tolist() == list(range(n))  # every robot, by its own id
    truth = project(pose[:, :2], cam)
    err_px = np.hypot(*((m.points - truth) * intr.fx).T)
    assert err_px.max() < 0.5 and err_px.mean() < 0.2  # sub-pixel
    assert angle_error_deg(m.heading, heading_to_image(pose[:, 2], cam)).max() < 3.0


def test_window_search_finds_what_the_full_frame_search_finds(rng):
    n = 20
    pose = grid_fleet(n, 2.2, rng)
    renderer = Renderer(INTR, np.arange(n))
    full = MarkerDetector(CameraModel.from_intrinsics(INTR), range(n), roi=False)
    roi = MarkerDetector(CameraModel.from_intrinsics(INTR), range(n), roi=True)
    for k in range(12):
        cam = CameraPose(0.05 * k, 0.0, 0.3 + 0.01 * k, 20.0)
        pose[:, 1] += 0.03  # the fleet drives north
        frame = renderer.render(pose, cam)
        a, b = full.detect(frame), roi.detect(frame)
        assert a.ids.tolist() == b.ids.tolist() == list(range(n))
        assert_allclose(b.points, a.points, atol=0.1 / INTR.fx)  # within a tenth of a pixel
    assert roi.counters["roi_frames"] >= 10  # it did search windows, not the whole frame


def test_window_search_falls_back_to_the_full_frame_when_a_robot_jumps(rng):
    n = 6
    pose = grid_fleet(n, 3.0, rng)
    renderer = Renderer(INTR, np.arange(n))
    det = MarkerDetector(CameraModel.from_intrinsics(INTR), range(n), roi=True)
    cam = CameraPose(0, 0, 0, 20.0)
    for _ in range(3):
        det.detect(renderer.render(pose, cam))
    pose[2, :2] += (4.0, 3.0)  # far outside its window
    m = det.detect(renderer.render(pose, cam))
    assert m.ids.tolist() == list(range(n)) and m.full_frame
    assert det.counters["roi_fallbacks"] == 1


def test_unknown_and_duplicate_ids_are_ignored_and_counted(rng):
    pose = grid_fleet(6, 3.0, rng)
    frame = Renderer(INTR, np.array([0, 1, 2, 2, 40, 41])).render(pose, CameraPose(0, 0, 0, 20.0))
    det = MarkerDetector(CameraModel.from_intrinsics(INTR), range(4))
    m = det.detect(frame)
    assert m.ids.tolist() == [0, 1]  # 2 is seen twice: which one is the robot? neither
    assert m.unknown == [40, 41] and m.duplicates == [2]
    assert det.counters["unknown_id"] == 2 and det.counters["duplicate_id"] == 1


def test_detection_survives_blur_noise_and_a_lighting_change(rng):
    n = 20
    pose = grid_fleet(n, 2.2, rng)
    cam = CameraPose(0, 0, 0.2, 20.0)
    effects = RenderEffects(blur_px=0.8, noise_std=6.0, lighting=0.4)
    frame = Renderer(INTR, np.arange(n), effects=effects).render(pose, cam, t=3.0)
    m = MarkerDetector(CameraModel.from_intrinsics(INTR), range(n)).detect(frame)
    assert m.ids.size >= n - 1
    err_px = np.hypot(*((m.points - project(pose[m.ids, :2], cam)) * INTR.fx).T)
    assert np.median(err_px) < 1.0


def test_occluders_hide_robots_without_inventing_any(rng):
    n = 20
    pose = grid_fleet(n, 2.2, rng)
    cam = CameraPose(0, 0, 0, 20.0)
    renderer = Renderer(INTR, np.arange(n), effects=RenderEffects(occluders=6, occluder_m=3.0), seed=3)
    det = MarkerDetector(CameraModel.from_intrinsics(INTR), range(n))
    seen = [det.detect(renderer.render(pose, cam, t=t)) for t in np.arange(0, 10, 0.5)]
    counts = [m.ids.size for m in seen]
    assert min(counts) < n  # some robots were hidden some of the time
    for m in seen:  # and what was seen is where it is
        assert np.hypot(*((m.points - project(pose[m.ids, :2], cam)) * INTR.fx).T).max() < 1.0


def test_camera_file_round_trip_and_distortion(tmp_path):
    K = np.array([[880.0, 0, 650.0], [0, 870.0, 350.0], [0, 0, 1]])
    cam = CameraModel(K, np.array([-0.2, 0.05, 0.001, -0.001, 0.0]), 1280, 720)
    back = CameraModel.load(cam.save(tmp_path / "cam.yaml"))
    assert_allclose(back.K, K) and back.width == 1280 and back.height == 720
    assert_allclose(back.dist, cam.dist)
    calib = np.array([[0.0, 0.0], [0.3, -0.2], [-0.5, 0.3]])
    assert_allclose(back.to_calibrated(back.to_pixels(calib)), calib, atol=1e-6)
    assert np.abs(back.to_pixels(calib) - (calib * [880, 870] + [650, 350])).max() > 5  # distortion matters
    # The box the controller keeps goals in lies inside the image, and barrel distortion widens it.
    x0, x1, y0, y1 = back.view_box()
    corners = back.to_pixels(np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]))
    assert (corners >= -1e-6).all() and (corners[:, 0] <= 1280 + 1e-6).all() and (corners[:, 1] <= 720 + 1e-6).all()
    pinhole = CameraModel(K, np.zeros(5), 1280, 720).view_box()
    assert_allclose(pinhole, (-650 / 880, 630 / 880, -350 / 870, 370 / 870))
    assert x1 - x0 > pinhole[1] - pinhole[0]


@pytest.mark.parametrize("content, why", [
    ("%YAML:1.0\nimage_width: 640\nimage_height: 480\n", "camera_matrix"),
    ("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
     "   data: [ 0., 0., 1., 0., 1., 1., 0., 0., 1. ]\nimage_width: 640\nimage_height: 480\n", "focal"),
    ("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
     "   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\n", "image_width"),
    ("not yaml at all: [", "OpenCV"),
])
def test_bad_camera_files_get_clear_errors(tmp_path, content, why):
    path = tmp_path / "cam.yaml"
    path.write_text(content)
    with pytest.raises(CameraFileError, match=why):
        CameraModel.load(path)
    with pytest.raises(CameraFileError, match="no such"):
        CameraModel.load(tmp_path / "missing.yaml")


def test_target_from_a_rendered_photo_matches_the_scenario(tmp_path):
    from skyherd.services.target import render_target

    sc = load("square20")
    img, camera, height, n = render_target(sc)
    cv2.imwrite(str(tmp_path / "t.png"), img)
    target = target_from_image(tmp_path / "t.png", camera, height, fleet_ids=range(n))
    world = World.from_scenario(sc)
    assert target.ids == list(range(20)) and target.height_m == height
    assert_allclose(np.column_stack([target.x, target.y]), world.target_image, atol=1.0 / INTR.fx)
    back = load_target(save_target(target, tmp_path / "t.json"))
    assert back == target


def test_photos_that_cannot_define_a_target_get_clear_errors(tmp_path, rng):
    cam = CameraModel.from_intrinsics(INTR)
    pose = grid_fleet(3, 3.0, rng)
    view = CameraPose(0, 0, 0, 20.0)

    def photo(ids, name):
        path = tmp_path / name
        cv2.imwrite(str(path), Renderer(INTR, np.array(ids)).render(pose[: len(ids)], view))
        return path

    cv2.imwrite(str(tmp_path / "empty.png"), Renderer(INTR, np.zeros(0, int)).render(np.zeros((0, 3)), view))
    with pytest.raises(TargetError, match="no fleet markers"):
        target_from_image(tmp_path / "empty.png", cam, 20.0)
    with pytest.raises(TargetError, match="found 1 marker"):
        target_from_image(photo([5], "one.png"), cam, 20.0)
    with pytest.raises(TargetError, match=r"\[4\] appear more than once"):
        target_from_image(photo([4, 4, 7], "dup.png"), cam, 20.0)
    with pytest.raises(TargetError, match="not an image"):
        (tmp_path / "junk.png").write_bytes(b"not a png")
        target_from_image(tmp_path / "junk.png", cam, 20.0)
    with pytest.raises(TargetError, match="camera file describes"):
        small = tmp_path / "small.png"
        cv2.imwrite(str(small), np.zeros((100, 100, 3), np.uint8))
        target_from_image(small, cam, 20.0)
    with pytest.raises(TargetError, match="not a valid target file"):
        (tmp_path / "bad.json").write_text('{"type": "Target/1", "ids": [1], "x": [0], "y": [0], "height_m": 3}')
        load_target(tmp_path / "bad.json")


def test_target_cli_render_then_from_image(tmp_path, capsys):
    from skyherd.services.cli import main

    out = tmp_path / "fig5.png"
    assert main(["target", "render", "fig5", "-o", str(out)]) == 0
    assert main(["target", "from-image", str(out), "--camera-file", str(out.with_suffix(".camera.yaml")),
                 "--height-m", "20", "--ids", "0-3", "-o", str(tmp_path / "mine.json")]) == 0
    assert load_target(tmp_path / "mine.json").ids == [0, 1, 2, 3]
    assert main(["target", "from-image", str(tmp_path / "nope.png"), "--camera-file",
                 str(out.with_suffix(".camera.yaml")), "--height-m", "20"]) == 2
    assert "no such image" in capsys.readouterr().err


def test_video_file_source_detects_markers(tmp_path, rng):
    n = 4
    pose = grid_fleet(n, 3.0, rng)
    renderer = Renderer(INTR, np.arange(n))
    path = tmp_path / "fleet.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (INTR.width, INTR.height))
    assert writer.isOpened()
    for k in range(5):
        writer.write(renderer.render(pose, CameraPose(0.1 * k, 0, 0, 20.0)))
    writer.release()
    src = VideoSource(f"video:{path}", MarkerDetector(CameraModel.from_intrinsics(INTR), range(n)),
                      HeightFromDrone(20.0))
    dets = [src.capture(k) for k in range(6)]
    assert all(d is not None and d.ids == list(range(n)) and d.height_m == 20.0 for d in dets[:5])
    assert dets[5] is None and "end of file" in src.waiting_for


def test_zenoh_image_source_decodes_detects_and_counts_garbage(rng):
    n = 4
    pose = grid_fleet(n, 3.0, rng)
    cam = CameraPose(0, 0, 0, 20.0)
    frame = Renderer(INTR, np.arange(n)).render(pose, cam)
    ok, jpg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
    src = ZenohImageSource("cam/raw", MarkerDetector(CameraModel.from_intrinsics(INTR), range(n)), HeightFromDrone(None))
    assert src.capture(0) is None and "a new image" in src.waiting_for
    src.on_image(Image(header=FrameHeader(seq=7, stamp_ns=1), width=1280, height=720, data=jpg.tobytes(), height_m=20.0))
    det = src.capture(0)
    assert det.ids == list(range(n))
    err_px = np.hypot(*((np.column_stack([det.x, det.y]) - project(pose[:, :2], cam)) * INTR.fx).T)
    assert err_px.max() < 1.5  # through JPEG
    assert src.capture(1) is None  # the same image is not detected twice
    src.on_image(Image(header=FrameHeader(seq=8, stamp_ns=2), width=1280, height=720, data=b"garbage"))
    assert src.capture(2) is None and src.lost and src.undecodable == 1


def test_make_source_rejects_what_it_cannot_open(tmp_path):
    from skyherd.services.camera import SourceError

    sc = load("fig5")
    world = World.from_scenario(sc)
    with pytest.raises(SourceError, match="expected projection"):
        make_source("webcam", sc, world)
    with pytest.raises(SourceError, match="no such video file"):
        make_source(f"video:{tmp_path / 'none.mp4'}", sc, world)
    with pytest.raises(SourceError, match="no such camera file"):
        make_source("render", sc, world, camera_file=str(tmp_path / "none.yaml"))
    with pytest.raises(SourceError, match="needs the key"):
        make_source("zenoh:", sc, world)


def test_target_from_markers_requires_a_height():
    from skyherd.services.vision import Markers

    m = Markers(np.array([0, 1]), np.zeros((2, 2)) + [[0, 0], [0.1, 0]], np.zeros(2), np.zeros((2, 4, 2)))
    with pytest.raises(TargetError, match="height"):
        target_from_markers(m, 0.0, "x")


def test_the_camera_drops_a_drone_pose_it_cannot_be_posed_at():
    """An attack on a live stack: a forged pose at 0 m divided by zero in every frame; at -20 m,
    NaN or 1e300 the camera published detections every controller refused, saying nothing."""
    import time

    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Codec, DronePose
    from skyherd.deploy.launcher import free_port, router_config
    from skyherd.services.camera import CameraService, ProjectionSource
    from skyherd.services.runtime import Runtime
    from skyherd.sim.scenario import World, load

    world = World.from_scenario(load("fig5"))
    source = ProjectionSource(world, pose_from_drone=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Runtime("camera", Keys("pose"), router_config(endpoint), connect_wait_s=0.0) as rt:
        CameraService(rt, source, 30.0)
        time.sleep(0.3)
        codec = Codec(DronePose)

        def put(**kw) -> None:
            pose = dict(stamp_ns=time.time_ns(), frame_time_s=1.0, x=0.0, y=0.0, yaw=0.0, height_m=20.0)
            rt.session.put(rt.keys.drone_pose, codec.encode(DronePose(**{**pose, **kw})))

        for bad in (dict(height_m=0.0), dict(height_m=-20.0), dict(height_m=float("nan")), dict(height_m=1e300),
                    dict(x=float("inf")), dict(setpoint=(0.0, float("nan")))):
            put(**bad)
        put(height_m=0.0, phase="takeoff")  # on the ground before take-off: a pose, not a fault
        put(x=3.0)
        deadline = time.monotonic() + 3
        while (source.drone is None or source.drone.x != 3.0) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rt.counters["bad_pose"] == 6 and source.drone.x == 3.0 and source.drone.height_m == 20.0
        assert "a drone pose" in rt.health().detail


def test_a_drone_on_the_ground_gives_no_camera_height():
    """A review: pixel sources took the drone's height in any phase, ~0 on the ground, which
    made detections no controller decodes."""
    import time

    from skyherd.protocol.messages import DronePose
    from skyherd.services.camera import HeightFromDrone

    heights = HeightFromDrone(None)
    for phase, h in (("configuring", 0.0), ("takeoff", -0.02), ("lost", 1e300)):
        heights.on_drone_pose(DronePose(stamp_ns=time.time_ns(), frame_time_s=0.0, x=0.0, y=0.0, yaw=0.0,
                                        height_m=h, phase=phase))
        assert heights.height() is None
    heights.on_drone_pose(DronePose(stamp_ns=time.time_ns(), frame_time_s=0.0, x=0.0, y=0.0, yaw=0.0,
                                    height_m=12.5, phase="takeoff"))
    assert heights.height() == 12.5


LAB_RING = """
name = "lab_ring"
duration_s = 20.0
[camera]
height_m = 2.5
[trajectory]
kind = "static"
[robots]
preset = "gritsbot"
poses = [[-0.6, -0.3, 0.0], [-0.3, -0.3, 90.0], [0.0, -0.3, 180.0], [0.3, -0.3, 0.0], [0.6, -0.3, 45.0],
         [-0.6, 0.3, 0.0], [-0.3, 0.3, 30.0], [0.0, 0.3, 60.0], [0.3, 0.3, 90.0], [0.6, 0.3, 120.0]]
[target]
world_points = [[0.55, 0.0], [0.445, 0.323], [0.17, 0.523], [-0.17, 0.523], [-0.445, 0.323], [-0.55, 0.0],
                [-0.445, -0.323], [-0.17, -0.523], [0.17, -0.523], [0.445, -0.323]]
camera = { x = 0.0, y = 0.0, yaw_deg = 0.0, height_m = 2.5 }
[avoidance]
safety_radius_m = 0.15
"""


def test_markers_are_sized_to_lab_robots_and_every_one_is_found():
    """Lab robots (a GRITSBot's 0.055 m radius) 0.3 m apart: the markers are sized to the robots
    unless the file says otherwise. At the paper's 0.5 m default they ran into each other and
    1 of 10 was found (the rest held, or driven blind into a breach)."""
    from skyherd.sim.scenario import parse

    sc = parse(LAB_RING.encode(), "lab_ring.toml")
    assert sc.vision.marker_size_m == pytest.approx(0.055 / 0.6)
    assert load("fig5").vision.marker_size_m == 0.5  # the paper's robots keep theirs
    world = World.from_scenario(sc)
    v = sc.vision
    frame = Renderer(world.intrinsics, np.arange(world.n), v.dictionary, v.marker_size_m,
                     sc.robots.footprint_radius_m).render(world.initial_pose, world.camera_pose(0.0), 0.0)
    found = MarkerDetector(CameraModel.from_intrinsics(world.intrinsics), range(world.n), v.dictionary).detect(frame)
    assert sorted(found.ids.tolist()) == list(range(world.n))


def test_markers_too_wide_for_the_safety_radius_are_a_load_error():
    from skyherd.sim.scenario import ScenarioError, parse

    with pytest.raises(ScenarioError, match=r"vision.marker_size_m.*overlap.*at most 0.106"):
        parse((LAB_RING + "[vision]\nmarker_size_m = 0.5\n").encode(), "lab_ring.toml")


def test_one_stalled_window_search_does_not_switch_to_whole_frames(rng, monkeypatch):
    """The detector chooses windows or whole frames by what each search costs. On a loaded
    machine one window search stalled (the process preempted), its smoothed cost passed the
    whole frame's, and the detector searched whole frames for the next 100 frames (a CI run:
    2 window searches against 145). The least of the recent costs is what a search costs."""
    n = 6
    pose = grid_fleet(n, 3.0, rng)
    renderer = Renderer(INTR, np.arange(n))
    det = MarkerDetector(CameraModel.from_intrinsics(INTR), range(n), roi=True)
    cam = CameraPose(0, 0, 0, 20.0)
    frame = renderer.render(pose, cam)
    for _ in range(5):
        det.detect(frame)
    windows = det._detect_windows
    stalled = {"done": False}

    def stall_once(*args):
        out = windows(*args)
        if not stalled["done"]:
            stalled["done"] = True
            import time

            time.sleep(0.2)  # a preemption: 100x what the search costs
        return out

    monkeypatch.setattr(det, "_detect_windows", stall_once)
    before = det.counters["roi_frames"]
    for _ in range(20):
        det.detect(frame)
    assert stalled["done"] and det.counters["roi_frames"] - before >= 19  # the periodic full search aside
