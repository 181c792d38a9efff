"""The real ``skyherd`` program, run as a subprocess."""

import json
import subprocess
import sys

import pytest


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "skyherd.services.cli", *args], capture_output=True, text=True,
                          timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_simulate_json_reports_the_documented_keys():
    out = json.loads(run("simulate", "fig5", "--json").stdout)
    for key in ("formation_error_m", "converged_s", "min_distance_m", "collisions", "robots", "sim_s", "wall_s"):
        assert key in out
    assert out["robots"] == 4 and out["collisions"] == 0 and out["converged_s"] is not None
    assert out["formation_error_m"] < 0.1


def test_simulate_wall_time_counts_the_process_from_its_start():
    """wall_s covers the whole command as `time` sees it: the interpreter's start and imports
    too (the issue: the JSON said 2.86 s, the command took 38 s)."""
    import time

    t0 = time.monotonic()
    probe = subprocess.run([sys.executable, "-c", "import time; time.sleep(0.6)\n"
                            "from skyherd.services.cli import process_age_s; print(process_age_s())"],
                           capture_output=True, text=True, timeout=60, check=True)
    elapsed = time.monotonic() - t0
    assert 0.6 <= float(probe.stdout) <= elapsed + 0.02  # /proc counts in 10 ms ticks
    t0 = time.monotonic()
    out = json.loads(run("simulate", "fig5", "--duration", "1", "--json").stdout)
    elapsed = time.monotonic() - t0
    assert out["loop_wall_s"] < out["wall_s"] <= elapsed + 0.02
    assert out["speedup"] == pytest.approx(out["sim_s"] / out["wall_s"])


def test_simulate_leaves_quietly_when_its_reader_has_gone():
    """A finished simulate exits without the interpreter's teardown; its last flush may meet a
    closed pipe (``| head -c 0``): still exit 0, no traceback."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # buffered: the last flush writes
    proc = subprocess.Popen([sys.executable, "-m", "skyherd.services.cli", "simulate", "suite:crowd20_circle/lab/static",
                             "--duration", "2", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    proc.stdout.close()  # gone before the JSON is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0 and "Traceback" not in err, err


def test_simulate_table_and_no_avoidance_flag():
    text = run("simulate", "square20", "--no-avoidance").stdout
    assert "avoidance off" in text and "collisions" in text


def test_simulate_plot_writes_a_png(tmp_path):
    path = tmp_path / "fig.png"
    run("simulate", "fig5", "--plot", str(path), "--json")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 50_000


def test_bad_scenario_gets_a_clear_error_and_exit_2(tmp_path):
    proc = run("simulate", "nope", check=False)
    assert proc.returncode == 2 and "built-in ones are fig5, fig6, relay, square20, wide40" in proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[robots]\nposes = [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]]\nfooprint = 1\n')
    proc = run("simulate", str(bad), check=False)
    assert proc.returncode == 2 and "bad.toml" in proc.stderr and "robots.fooprint" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("flags, words", [
    (["--seed", "-1"], "argument --seed: expected an integer >= 0"),  # a numpy traceback
    (["--duration", "inf"], "argument --duration: expected a finite number of seconds > 0"),  # a traceback
    (["--duration", "nan"], "argument --duration: expected a finite number of seconds > 0"),
    (["--pixel-std", "nan"], "key `noise.pixel_std`: expected a finite number, got nan"),  # "got `null`"
])
def test_bad_numbers_on_the_command_line_get_one_clear_line(flags, words):
    proc = run("simulate", "fig5", "--json", *flags, check=False)
    assert proc.returncode == 2 and words in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_bench_controller_json_rows():
    rows = json.loads(run("bench", "controller", "--json").stdout)
    assert [r["robots"] for r in rows] == [4, 20, 100, 1000]
    for r in rows:
        # ratio is the median of per-round ratios (tests/test_bench_timing.py pins it on a fake
        # clock), not tick_us / cv2_us: on a loaded machine the two differ by more than half.
        assert r["tick_us"] > 0 and r["cv2_us"] > 0 and 0 < r["ratio"] < 1e4
        assert r["paper_tick_us"] > 0 and r["filter_us"] > 0 and r["gate_us"] > 0


def test_scenarios_lists_builtins():
    assert run("scenarios").stdout.split()[::1].count("fig5") == 1


def test_run_reports_the_stack_figures():
    proc = run("run", "fig5", "--duration", "4", "--speed", "4", "--no-drone", "--json")
    out = json.loads(proc.stdout)
    # Not a terminal: plain progress lines on stderr, the first one right away, the last at the end.
    lines = [line for line in proc.stderr.splitlines() if line.startswith("run fig5:")]
    assert len(lines) >= 2, proc.stderr[-2000:]
    elapsed = [float(line.split()[2]) for line in lines]
    assert elapsed == sorted(elapsed) and elapsed[0] <= 2 and elapsed[-1] == 4
    assert "formation error" in lines[-1] and ("converging" in lines[-1] or "in formation" in lines[-1])
    for key in ("formation_error_m", "converged_s", "min_distance_m", "latency_p50_ms", "latency_p99_ms", "rejected"):
        assert key in out
    # How many frames a one-second run gets through depends on the machine's load (11 on a busy
    # one, ~100 on a quiet one): that some were commanded, and timed, is what holds everywhere.
    assert out["frames_commanded"] >= 1 and out["frames_missing"] >= 0 and out["latency_p50_ms"] > 0
    assert set(out["rejected"]) == {"router", "fleet", "camera", "controller", "bridge"}
    assert all(v == 0 for v in out["rejected"].values())


def test_status_and_down_without_a_stack(tmp_path):
    proc = run("status", "--run-dir", str(tmp_path), check=False)
    assert proc.returncode == 2 and "no stack is up" in proc.stderr
    proc = run("down", "--run-dir", str(tmp_path))
    assert "nothing was running" in proc.stderr
    from skyherd.deploy.launcher import free_port

    proc = run("watch", "--run-dir", str(tmp_path), "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1",
               check=False)
    assert proc.returncode == 1 and "no router answers" in proc.stderr and ".rs:" not in proc.stderr
    # A run dir named but empty is said, not silently replaced by the default router.
    proc = run("watch", "--run-dir", str(tmp_path), "--duration", "1", check=False)
    assert proc.returncode == 1 and "no stack is up in" in proc.stderr


def test_up_status_down_through_the_cli(tmp_path):
    from skyherd.deploy.launcher import free_port

    import threading

    from skyherd.protocol.mavlink_modes import ARDUPILOT_FLAVOUR
    from skyherd.sim.mavlink_vehicle import SimulatedVehicle

    rd = str(tmp_path / "rd")
    port = str(free_port())
    # A vehicle of its own, as SITL would be (a TCP server, away from the scenario's origin):
    # `up --mavlink` flies it in place of the simulated one (issue 13).
    mav_port = free_port()
    vehicle = SimulatedVehicle(f"tcpin:127.0.0.1:{mav_port}", ARDUPILOT_FLAVOUR, home_ned=(4.0, -3.0))
    flying = threading.Event()
    threading.Thread(target=vehicle.run, args=(flying,), daemon=True).start()
    up = run("up", "fig5", "--run-dir", rd, "--port", port, "--fleet", "cli", "--mavlink", f"tcp:127.0.0.1:{mav_port}",
             check=False)
    try:
        assert up.returncode == 0, up.stderr
        assert "controller" in up.stdout and "RUNNING" in up.stdout
        # How the start-up went, as it went: services coming up, then the router, then health.
        said = up.stderr
        assert "services running" in said and f"router listening on 127.0.0.1:{port}" in said
        assert said.index("services running") < said.index("router listening") < said.index("health report")
        assert run("up", "fig5", "--run-dir", rd, "--port", port, check=False).returncode == 2  # already up
        busy = run("up", "fig5", "--run-dir", str(tmp_path / "other"), "--port", port, check=False)
        assert busy.returncode == 2 and f"port {port}" in busy.stderr and "in use" in busy.stderr
        status = json.loads(run("status", "--run-dir", rd, "--json").stdout)
        names = {s["service"] for s in status["services"]}
        assert status["ok"] and names >= {"controller", "bridge", "drone"} and "vehicle" not in names
        # `watch` reports on the running stack through its router, with run's figures.
        watched = run("watch", "--run-dir", rd, "--duration", "3", "--json", check=False)
        report = json.loads(watched.stdout)
        for key in ("formation_error_m", "converged_s", "min_distance_m", "latency_p50_ms", "frames_commanded",
                    "drone_tracking_error_m", "drone_phase", "rejected", "services"):
            assert key in report, key
        assert report["drone"] == f"tcp:127.0.0.1:{mav_port}" and report["fleet"] == "cli"
        assert report["drone_phase"] in ("takeoff", "mission", "configuring") and report["frames_commanded"] > 0 \
            or report["drone_phase"] in ("takeoff", "configuring")
        assert vehicle.armed  # the vehicle at the URL is the one flying
        assert {"camera", "controller", "bridge", "drone", "fleet"} <= set(report["services"])
        engaged = run("estop", "--fleet", "cli", "--connect", f"tcp/127.0.0.1:{port}")
        assert "confirmed by the bridge" in engaged.stderr  # the bridge's own report, not hope
        import time

        time.sleep(1.5)
        bridge = next(s for s in json.loads(run("status", "--run-dir", rd, "--json").stdout)["services"]
                      if s["service"] == "bridge")
        assert bridge["detail"] == "e-stop engaged (operator)"
        # Latched in the run dir: a restarted bridge (or the next `up`) starts engaged.
        with open(f"{rd}/estop.json") as f:
            assert json.load(f)["holding"] == ["operator"]
        # A source name the bridge would refuse is refused here, loudly, not sent to be lost.
        long = run("estop", "--fleet", "cli", "--connect", f"tcp/127.0.0.1:{port}", "--source", "x" * 65,
                   check=False)
        assert long.returncode != 0 and "--source must be 1 to 64 characters" in long.stderr
        # No bridge on that fleet: said, and a failure, not a silent success.
        nobody = run("estop", "--fleet", "nosuchfleet", "--connect", f"tcp/127.0.0.1:{port}", check=False)
        assert nobody.returncode == 1 and "no bridge is listening" in nobody.stderr
        # A source that holds nothing releases nothing, and says who does hold it.
        typo = run("estop", "--release", "--source", "operater", "--run-dir", rd, check=False)
        assert typo.returncode == 1 and "held by operator" in typo.stderr
        # The stack in the run dir, its router and its fleet: not whatever listens on 7447.
        released = run("estop", "--release", "--run-dir", rd)
        assert "confirmed by the bridge" in released.stderr and "/cli/" in released.stderr
        with open(f"{rd}/estop.json") as f:
            assert json.load(f)["holding"] == []
        elsewhere = run("estop", "--run-dir", str(tmp_path / "nothing-up-here"), check=False)
        assert elsewhere.returncode == 1 and "no stack is up" in elsewhere.stderr
        unrouted = run("estop", "--connect", f"tcp/127.0.0.1:{free_port()}", check=False)
        assert unrouted.returncode == 1 and "no router answers" in unrouted.stderr
        assert "Traceback" not in unrouted.stderr and "NOT sent" in unrouted.stderr
    finally:
        run("down", "--run-dir", rd)
        flying.set()


def test_jpeg_rate_reaches_the_camera_and_is_checked():
    """``--jpeg-rate`` on up/run is the viewer-lag lever: it must arrive as the camera's own flag."""
    from skyherd.services import camera
    from skyherd.services.cli import _stack_extra, build_parser

    for cmd in ("up", "run"):
        args = build_parser().parse_args([cmd, "fig5", "--vision", "--jpeg-rate", "1"])
        flags = _stack_extra(args)["camera"]
        assert flags == ["--source", "render", "--jpeg-rate", "1"]
        assert camera.build_parser().parse_args(flags).jpeg_rate == 1.0
    proc = run("run", "fig5", "--jpeg-rate", "-1", check=False)
    assert proc.returncode != 0 and "--jpeg-rate must be >= 0" in proc.stderr


def test_help_texts_show_no_rest_markup():
    """Descriptions come from module docstrings: ``--help`` showed their ````literals```` raw."""
    import argparse

    from skyherd.services.cli import build_parser

    def texts(parser):
        yield parser.format_help()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in set(action.choices.values()):
                    yield from texts(sub)

    helps = list(texts(build_parser()))
    assert len(helps) > 15
    assert not [h.splitlines()[0] for h in helps if "``" in h or ":func:" in h or ":class:" in h]


def test_simulate_frame_is_written_and_a_bad_one_refused_before_the_run(tmp_path):
    out = tmp_path / "frames" / "f.png"
    proc = run("simulate", "fig5", "--duration", "2", "--json", "--frame", f"1:{out}")
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape[:2] == (720, 1280)
    # Refused before the run: 3000 s of fig5 would take minutes, the test's 60 s would time out.
    for spec, why in [(str(out), "expected T:FILE.png"), (f"4:{tmp_path}/noext", "cannot write"),
                      (f"4000:{out}", "within the run"), (f"-1:{out}", "within the run")]:
        proc = subprocess.run([sys.executable, "-m", "skyherd.services.cli", "simulate", "fig5", "--duration", "3000",
                               f"--frame={spec}"], capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0 and why in proc.stderr and "Traceback" not in proc.stderr, (spec, proc.stderr)


def test_simulate_text_summary_flags_a_breach_and_keeps_large_fleets_short():
    from skyherd.services.cli import _format_summary

    row = json.loads(run("simulate", "fig5", "--duration", "20", "--no-avoidance", "--json").stdout)
    assert row["min_distance_m"] < row["safety_radius_m"]  # without avoidance fig5 breaches
    text = _format_summary(row)
    assert "BREACH" in text
    assert "BREACH" not in _format_summary({**row, "min_distance_m": row["safety_radius_m"]})
    many = _format_summary({**row, "path_length_m": [1.0] * 29 + [2.5]})
    assert "1.0 to 2.5 m (30 robots" in many


def test_progress_bars_show_on_a_terminal_that_reports_no_size():
    """A pseudo-terminal of 0 x 0 (``script``, some CI runners, a fresh pty): tqdm hid every bar
    (the position is below the screen's last row); the project's bars fall back to 80 x 24."""
    import os
    import pty

    master, slave = pty.openpty()  # a new pty reports 0 rows, 0 columns
    code = ("from skyherd.services.progress import progress_bar\n"
            "b = progress_bar(total=3, desc='probe-bar')\nb.update(3)\nb.close()\n")
    proc = subprocess.run([sys.executable, "-c", code], stdout=slave, stderr=slave, timeout=60)
    os.close(slave)
    out = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the other end closed
            break
        if not chunk:
            break
        out += chunk
    os.close(master)
    assert proc.returncode == 0 and b"probe-bar" in out, out
