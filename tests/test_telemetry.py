"""Rerun telemetry: one recording from every service, read back with Rerun's own reader; the web
viewer in headless Chromium; a viewer that vanishes costs the control loop nothing."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict

import cv2
import numpy as np
import pytest

from skyherd.deploy.launcher import ThreadStack, free_port
from skyherd.deploy.monitor import observe
from skyherd.services.telemetry import (TelemetryError, TelemetryPlan, Telemetry, merge_recordings, proxy_url,
                                        rerun_command, viewer_command)
from skyherd.sim.scenario import load

os.environ.setdefault("RERUN_ANALYTICS", "0")
SPEED = 3.0
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def read_recording(path) -> tuple[list, dict[str, list[dict]]]:
    """The recordings in an .rrd and, per entity path, its rows (column name -> value), read with
    Rerun's own reader."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in reader.stream().to_chunks():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]  # components; timelines and row ids left out
        cols = {n: batch.column(n).to_pylist() for n in names}
        for k in range(batch.num_rows):
            rows[str(chunk.entity_path)].append({n: cols[n][k] for n in names})
    return reader.recordings(), rows


def record_run(sc, tmp, acks: int, timeout_s: float, inline: bool = False, **stack_kw):
    """Run ``sc`` live with every service recording into ``tmp`` until the bridge has acked
    ``acks`` batches, then stop it: ``(plan, stack)``; ``plan.finish()`` merges the parts."""
    plan = TelemetryPlan(save_dir=str(tmp / "parts"), save_to=str(tmp / "run.rrd"), inline=inline)
    stack = ThreadStack(sc, telemetry=plan, **stack_kw).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    try:
        assert mon.wait_for(lambda o: len(o.ack_seqs) > acks, timeout_s=timeout_s)
    finally:
        rt.close()
        stack.close()
    return plan, stack


def blueprint_views(node):
    """Every container and view of a blueprint, depth first."""
    yield node
    if isinstance(node.contents, (list, tuple)):  # a container (a view's contents is its query)
        for child in node.contents:
            yield from blueprint_views(child)


def values(rows: list[dict], column: str) -> list:
    return [r[column] for r in rows if r.get(column) is not None]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """fig5 from pixels with the MAVLink drone, every service recording; merged like `down` does."""
    tmp = tmp_path_factory.mktemp("rrd")
    # takeoff, then 3 s of frames
    plan, _ = record_run(load("fig5"), tmp, 90, 40, speed=SPEED, source="render", jpeg_rate_hz=5.0, drone=True)
    path = plan.finish()
    # The control processes do not touch Rerun: the recorder logs what they publish.
    assert sorted(os.listdir(tmp / "parts")) == [f"{s}.rrd" for s in ("drone", "fleet", "recorder", "router")]
    return path, plan


def test_every_stage_is_in_one_recording(recording):
    path, plan = recording
    recs, rows = read_recording(path)
    assert len(recs) == 1 and recs[0].application_id == "skyherd" and recs[0].recording_id == plan.recording_id
    expected = {
        "/camera/image", "/camera/calibrated", "/camera/calibrated/detections", "/camera/calibrated/goals",
        "/world/ground", "/world/ground/robots", "/world/ground/target", "/world/ground/drone",
        "/world/ground/drone/fov", "/world/ground/drone/setpoint", "/world/ground/paths", "/world/ground/drone/path",
        "/homography/hd", "/homography/pairwise", "/control/v", "/control/omega",
        "/metrics/min_distance_m", "/metrics/formation_error_m",
        "/latency/camera_detect_ms", "/latency/controller", "/latency/capture_to_bridge_ms",
        *(f"/health/{s}" for s in ("router", "fleet", "drone", "camera", "controller", "bridge")),
    }
    assert expected <= set(rows), sorted(expected - set(rows))
    # Rerun's own CLI agrees that the file is sound.
    proc = subprocess.run(rerun_command("rrd", "verify", str(path)), capture_output=True, text=True,
                          env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_recorded_values_make_sense(recording):
    path, _ = recording
    _, rows = read_recording(path)
    sc = load("fig5")
    hd = np.array(values(rows["/homography/hd"], "Scalars:scalars"))
    assert hd.shape[1] == 4
    hd = hd[np.isfinite(hd).all(axis=1)]  # the very first frame: nothing trusted on one sighting yet
    assert len(hd) >= 5  # 3 s of frames, one row in six recorded
    np.testing.assert_allclose(np.hypot(hd[:, 0], hd[:, 1]), 1.0, atol=1e-6)  # H^d is rigid: s normalised away
    pairwise = np.array(values(rows["/homography/pairwise"], "Scalars:scalars"))
    assert pairwise.shape[1] == 4 * 6  # 4 robots: 6 pairs, four entries each
    v = np.array(values(rows["/control/v"], "Scalars:scalars"))
    w = np.array(values(rows["/control/omega"], "Scalars:scalars"))
    assert v.shape[1] == 4 and (np.abs(v) <= sc.controller.v_max_mps + 1e-9).all() and np.abs(v).max() > 0
    assert (np.abs(w) <= sc.controller.omega_max_rps + 1e-9).all()
    for det in values(rows["/camera/calibrated/detections"], "Points2D:positions"):
        p = np.array(det)
        assert len(p) == 4 and (np.abs(p[:, 0]) < 640 / 900).all() and (np.abs(p[:, 1]) < 360 / 900).all()
    labels = values(rows["/camera/calibrated/detections"], "Points2D:labels")
    assert all(sorted(x) == ["0", "1", "2", "3"] for x in labels)
    jpeg = values(rows["/camera/image"], "EncodedImage:blob")[-1]
    frame = cv2.imdecode(np.asarray(jpeg[0] if isinstance(jpeg[0], list) else jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (720, 1280, 3)
    dmin = np.array(values(rows["/metrics/min_distance_m"], "Scalars:scalars")).ravel()
    assert dmin.min() > sc.avoidance.safety_radius_m
    for key in ("/latency/camera_detect_ms", "/latency/controller", "/latency/capture_to_bridge_ms"):
        lat = np.array(values(rows[key], "Scalars:scalars")).ravel()
        assert len(lat) and (lat > 0).all() and np.median(lat) < 100, key
    fov = np.array(values(rows["/world/ground/drone/fov"], "LineStrips2D:strips")[-1][0])
    edges = np.linalg.norm(np.diff(fov, axis=0), axis=1)  # the camera's footprint from 20 m: 28.4 x 16 m
    np.testing.assert_allclose(sorted(edges), [16.0, 16.0, 28.44, 28.44], atol=0.6)
    health = [t[0] for t in values(rows["/health/controller"], "TextLog:text")]
    assert health and all(t.startswith("controller: ok") for t in health)


def test_the_world_view_shows_the_current_footprint_and_paths_as_history(recording):
    """During takeoff the world view drew every footprint logged so far (a nest of dozens of
    rectangles): the view's time range, meant for the paths, applied to everything. Now the
    view shows each entity's latest value; the history is in the paths."""
    path, _ = recording
    _, rows = read_recording(path)
    fovs = values(rows["/world/ground/drone/fov"], "LineStrips2D:strips")
    assert len(fovs) > 5 and all(len(row) == 1 and len(row[0]) == 5 for row in fovs)  # one closed box per time
    paths = values(rows["/world/ground/paths"], "LineStrips2D:strips")
    assert all(len(row) == 4 for row in paths)  # one strip per robot
    lengths = [len(row[0]) for row in paths]
    assert lengths == sorted(lengths) and lengths[-1] >= 5  # growing: the robots' history
    first, last = np.array(paths[0][0][0]), np.array(paths[-1][0][-1])
    assert np.linalg.norm(last - first) > 0.5  # robot 0 moved, and its path shows it
    drone = values(rows["/world/ground/drone/path"], "LineStrips2D:strips")
    assert len(drone[-1][0]) > len(drone[0][0])
    from skyherd.services.telemetry import default_blueprint

    world = [v for v in blueprint_views(default_blueprint().root_container) if getattr(v, "origin", None) == "world"]
    assert len(world) == 1 and world[0].properties.get("VisibleTimeRanges") is None


def test_a_full_queue_drops_and_counts_and_never_blocks(tmp_path):
    tel = Telemetry("test", save=str(tmp_path / "t.rrd"), queue_size=2)
    started = time.perf_counter()
    for _ in range(200):
        tel.submit(lambda rows: time.sleep(0.05))
    assert time.perf_counter() - started < 0.05  # 200 submissions, none waited
    assert tel.counters["telemetry_dropped"] >= 190
    tel.close(timeout_s=1.0)


def test_a_vanished_viewer_never_stops_the_control_loop():
    port = free_port()
    # `python -m rerun` runs the real binary as a child: a session of its own, killed as a group.
    hub = subprocess.Popen(rerun_command("--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)),
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                           env=dict(os.environ, RERUN_ANALYTICS="0"))

    def kill_hub() -> None:
        try:
            os.killpg(hub.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        hub.wait()

    time.sleep(1.0)
    # inline: every service logs itself straight to the proxy, the harder case for the loop.
    plan = TelemetryPlan(connect=proxy_url(port), inline=True)
    stack = ThreadStack(load("fig5"), speed=SPEED, telemetry=plan).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m)
    try:
        assert mon.wait_for(lambda o: len(o.ack_seqs) > 30, timeout_s=15)
        kill_hub()  # the viewer goes away mid-run
        killed_at = len(mon.obs.ack_seqs)
        tol = stack.scenario.metrics.tolerance_m
        assert mon.wait_for(lambda o: o.error and o.error[-1] < tol and o.sim_t[-1] > 10, timeout_s=30)
        rep = mon.report(tol)
        assert len(mon.obs.ack_seqs) > killed_at + 100 and rep["frames_missing"] == 0
        assert rep["latency_p99_ms"] < 50
    finally:
        rt.close()
        stack.close()
        kill_hub()


def test_inline_logging_records_the_same_stages(tmp_path):
    """``inline``: the control processes log themselves (as a service run by hand does)."""
    plan, stack = record_run(load("fig5"), tmp_path, 60, 20, inline=True, speed=SPEED, source="render",
                             jpeg_rate_hz=5.0)
    assert "recorder" not in stack.running and {"camera.rrd", "controller.rrd", "bridge.rrd"} <= set(
        os.listdir(tmp_path / "parts"))
    _, rows = read_recording(plan.finish())
    assert {"/camera/image", "/camera/calibrated/detections", "/homography/hd", "/control/v",
            "/latency/capture_to_bridge_ms", "/health/controller"} <= set(rows)


def test_native_viewer_needs_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(TelemetryError, match="--web"):
        viewer_command("native")


def test_merging_nothing_is_an_error(tmp_path):
    (tmp_path / "empty.rrd").write_bytes(b"")
    with pytest.raises(TelemetryError, match="nothing was recorded"):
        merge_recordings([str(tmp_path / "empty.rrd")], str(tmp_path / "out.rrd"))


def _skyherd(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "skyherd.services.cli", *args], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, RERUN_ANALYTICS="0"))
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _screenshot(url: str, path, ready=None, wait_s: float = 10.0, timeout_s: float = 150.0) -> list[str]:
    """The page in headless Chromium (Playwright drives Debian's chromium): a screenshot after
    ``wait_s``, then every 5 s until ``ready(image)`` holds or ``timeout_s`` has passed. A
    software-rendered viewer on a busy 2-core machine lags the stream by tens of seconds (the
    recording's JPEG frames are the heavy part), so a fixed wait would only pass on a quiet one."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-quic"])
        try:
            # 880 x 550: every view of the blueprint still has room (titles, legends, the robots'
            # paths), and a software-rendered frame costs 0.3 of 1600 x 1000's pixels (the test
            # took 85 s there, 77 at 1120 x 700, 69 here)
            page = browser.new_page(viewport={"width": 880, "height": 550})
            console: list[str] = []  # "type: text", and requests that failed
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.on("requestfailed", lambda r: console.append(f"requestfailed: {r.url} ({r.failure})"))
            page.goto(url)
            time.sleep(wait_s)
            deadline = time.monotonic() + timeout_s
            taken = False
            while True:
                try:
                    # A screenshot waits for the page's next frame: on a loaded machine a
                    # software-rendered viewer took over 30 s for one; try again until the deadline.
                    page.screenshot(path=str(path), timeout=60_000)
                    taken = True
                except PlaywrightTimeout:
                    if time.monotonic() > deadline:
                        raise
                    continue
                if ready is None or time.monotonic() > deadline or ready(cv2.imread(str(path))):
                    break
                time.sleep(5.0)
            assert taken
        finally:
            browser.close()
    return console


def _fraction_near(img: np.ndarray, bgr, tol: int = 40) -> float:
    return float((np.abs(img.astype(int) - np.array(bgr)).max(axis=2) < tol).mean())


def test_up_web_serves_the_viewer_and_down_writes_the_recording(tmp_path):
    rd, port, grpc, web = str(tmp_path / "rd"), free_port(), free_port(), free_port()
    out = tmp_path / "run.rrd"
    up = _skyherd("up", "fig5", "--no-drone", "--vision", "--run-dir", rd, "--port", str(port), "--web",
                  "--rerun-port", str(grpc), "--web-port", str(web), "--save", str(out), check=False)
    try:
        assert up.returncode == 0, up.stderr[-3000:]
        assert "viewer" in up.stdout and f"127.0.0.1:{web}" in up.stderr
        url = up.stderr.split("web viewer: open ", 1)[1].split()[0]
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5) as page:
            assert page.status == 200
        if CHROMIUM is None:
            shot_reason = "Chromium is not installed (Debian package `chromium`): screenshot not taken"
        else:
            shot_reason = ""
            shot = tmp_path / "viewer.png"
            # The blueprint's views are where it puts them, with data in them: the robots' colours
            # in the world view's paths, h11's red in the H^d plot, something drawn in the
            # camera view (the frame, or overlays on it: a software-rendered viewer on a busy
            # machine may not have decoded a JPEG yet).
            red = (75, 25, 230)
            robots = [(75, 25, 230), (75, 180, 60), (25, 225, 255), (200, 130, 0)]  # BGR of robots 0-3

            def views(img):
                h, w = img.shape[:2]
                return img[h // 10: h // 2, : w * 2 // 5], img[h // 2:, : w * 2 // 5], img[: h // 4, w * 2 // 5: w * 4 // 5]

            def drawn(img) -> bool:
                _, world_view, hd_view = views(img)
                return (sum(_fraction_near(world_view, c, 50) for c in robots) > 0.001
                        and _fraction_near(hd_view, red, 50) > 0.001)

            console = _screenshot(url, shot, ready=drawn)
            if os.environ.get("SKYHERD_SCREENSHOT"):  # somewhere to look at it, when it fails
                shutil.copy(shot, os.environ["SKYHERD_SCREENSHOT"])
            img = cv2.imread(str(shot))
            assert img is not None and img.shape[:2] == (550, 880)
            camera_view, world_view, hd_view = views(img)
            assert sum(_fraction_near(world_view, c, 50) for c in robots) > 0.001, console[-5:]
            assert _fraction_near(hd_view, red, 50) > 0.001, console[-5:]
            background = np.median(camera_view.reshape(-1, 3), axis=0)
            assert (np.abs(camera_view.astype(int) - background).max(axis=2) > 60).mean() > 0.002, console[-5:]
            # The page came up clean: nothing fetched off the machine, no error in the console
            # (Rerun's own page asks Google Fonts, GitHub, its analytics and its examples; offline
            # each was an error and one a "Data source failed" toast in the README picture).
            bad = [line for line in console if line.startswith(("error:", "requestfailed:"))]
            assert not bad, bad[:5]
    finally:
        down = _skyherd("down", "--run-dir", rd, check=False)
    assert down.returncode == 0, down.stderr
    assert "recording written to" in down.stderr and out.is_file()
    recs, rows = read_recording(out)
    assert len(recs) == 1 and {"/camera/image", "/homography/hd", "/world/ground/robots"} <= set(rows)
    if shot_reason:
        pytest.skip(shot_reason)  # everything else above was checked


def test_run_save_records_the_whole_stack(tmp_path):
    out = tmp_path / "run.rrd"
    proc = _skyherd("run", "fig5", "--duration", "6", "--no-drone", "--speed", "3", "--save", str(out), "--json")
    import json

    report = json.loads(proc.stdout)
    assert report["recording"] == str(out)
    _, rows = read_recording(out)
    assert {"/control/v", "/latency/capture_to_bridge_ms", "/health/bridge"} <= set(rows)
