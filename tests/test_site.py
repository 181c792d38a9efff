"""Issue 12: a site over several hosts -- three network namespaces made here (veth pairs on a
bridge in a fourth), only addresses inside them, real mutual TLS with certificates minted here,
each host's services started by `skyherd up --site SITE --host NAME` under its own supervisord.
The fleet converges through the router; a partitioned robots host stops its robots and
reconverges when healed; a partitioned drone host leaves the robots held until it is back; a
killed router comes back and every service reconnects by itself."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import pytest

from skyherd.deploy.netns import HOSTS, Net, can_make_namespaces

PLACE = {"ground": ["router", "controller"], "companion": ["vehicle", "drone", "camera"], "robots": ["bridge", "fleet"]}


class Watch:
    """tests/site_nodes/watch.py inside the ground namespace: the latest line it printed."""

    def __init__(self, net: Net, site: Path):
        self.proc = net.popen("ground", sys.executable, str(Path(__file__).parent / "site_nodes" / "watch.py"),
                              str(site), "--seconds", "600")
        self.last: dict = {}
        self.lines: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.last = json.loads(line)
                self.lines.append(self.last)
            except ValueError:
                pass

    def until(self, pred, timeout: float, what: str) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.last and pred(self.last):
                return self.last
            time.sleep(0.2)
        raise AssertionError(f"{what}: not within {timeout:.0f} s; last {self.last}")

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture
def site(tmp_path):
    why = can_make_namespaces()
    if why:
        pytest.skip(why)
    net = Net()
    try:
        net.up()
        path = net.write_site(tmp_path, "site", PLACE)
        net.up_site(path, tmp_path, "--speed", "3")
        yield net, path, tmp_path
    finally:
        net.down_site(tmp_path)
        net.down()


def test_three_hosts_converge_over_mtls_survive_a_partition_and_a_router_restart(site):
    net, path, tmp = site
    w = Watch(net, path)
    try:
        tol = 0.1
        every = {"bridge", "camera", "controller", "drone", "fleet"}
        w.until(lambda o: (o["speed"] or 0) > 0.05 and every <= set(o["fresh"]), timeout=150,
                what="the robots driven across three hosts")
        # The robots' host loses the network while they drive: no command reaches a robot, and
        # each stops on its own timeout (0.15 s; the bridge's watchdog, 0.2 s, zeroes them too);
        # healed, they move again and the formation is reached.
        stops, lapses = w.last["watchdog_stops"] or 0, w.last["firmware_stops"] or 0
        net.link("robots", False)
        time.sleep(1.0)
        cut = w.last
        time.sleep(2.0)
        assert w.last["truths"] == cut["truths"] and w.last["acks"] == cut["acks"]  # really cut off
        net.link("robots", True)
        w.until(lambda o: (o["watchdog_stops"] or 0) > stops and (o["firmware_stops"] or 0) > lapses
                and "bridge" in o["fresh"] and o["acks"] > cut["acks"], timeout=60,
                what="every moving robot stopped while cut off, and commands flow again")
        w.until(lambda o: o["error"] is not None and o["error"] < tol, timeout=120,
                what="fig5 converges across three hosts")
        status = net.run("ground", sys.executable, "-m", "skyherd.services.cli", "status", "--site", str(path),
                         "--json", timeout=60)
        rows = json.loads(status.stdout)["services"]
        assert status.returncode == 0, rows
        assert {r["service"]: r["host"] for r in rows if r["service"] != "vehicle"} == {
            "router": "ground", "controller": "ground", "drone": "companion", "camera": "companion",
            "bridge": "robots", "fleet": "robots"}
        watch = net.run("ground", sys.executable, "-m", "skyherd.services.cli", "watch", "--site", str(path),
                        "--duration", "3", "--json", timeout=60)
        report = json.loads(watch.stdout)
        assert watch.returncode == 0 and report["formation_error_m"] < tol, (watch.stdout, watch.stderr)
        assert {"bridge", "camera", "controller", "drone", "fleet", "router"} <= set(report["services"])
        # The drone's host (camera, drone adapter, its vehicle) is cut off: no frame, no batch, and the
        # bridge's watchdog holds every robot; healed, frames and commands resume.
        stops = w.last["watchdog_stops"] or 0
        net.link("companion", False)
        time.sleep(1.0)
        cut = w.last
        time.sleep(2.0)
        assert w.last["acks"] == cut["acks"] and (w.last["speed"] or 0) == 0  # no batch accepted, robots held
        assert w.last["truths"] > cut["truths"]  # the robots' host still reports: only the camera is gone
        net.link("companion", True)
        w.until(lambda o: (o["watchdog_stops"] or 0) > stops and o["acks"] > cut["acks"] + 20 and o["error"] < tol,
                timeout=60, what="the camera back: commands resume")
        # The router is killed and comes back: every service reconnects by itself, and frames,
        # commands and the truth flow again (counted after the restart, not remembered).
        ctl = [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(tmp / "run-ground" / "supervisord.conf")]
        assert net.run("ground", *ctl, "stop", "router", timeout=60).returncode == 0
        time.sleep(2.0)
        gone = w.last
        assert net.run("ground", *ctl, "start", "router", timeout=60).returncode == 0
        w.until(lambda o: every <= set(o["fresh"]) and o["truths"] > gone["truths"] + 20
                and o["acks"] > gone["acks"] + 20 and o["error"] < tol,
                timeout=90, what="every service back through the restarted router")
        for h in HOSTS:
            logs = tmp / f"run-{h}" / "logs"
            for f in logs.glob("*.log"):
                assert "Traceback" not in f.read_text(errors="replace"), f
    finally:
        w.close()
