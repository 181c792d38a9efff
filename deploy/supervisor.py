"""``skyherd up / status / down``: the stack under supervisord.

Everything lives in a project-local run directory (default ``./.skyherd``): the generated
``supervisord.conf``, the control socket, the pid file, ``stack.json`` (what was started) and
``logs/``. supervisord restarts any service that exits and stops each by process group, so
``down`` leaves no process behind.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
import xmlrpc.client
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from skyherd.protocol.keys import service_role, status_service_of
from skyherd.deploy.launcher import ZENOH_LESS, camera_plan, service_command, stack_services

DEFAULT_RUN_DIR = ".skyherd"
DEFAULT_PORT = 7447


class StackError(RuntimeError):
    """Something the user must act on (already up, not up, failed to start)."""


@dataclass
class RunDir:
    path: Path

    @property
    def conf(self) -> Path:
        return self.path / "supervisord.conf"

    @property
    def sock(self) -> Path:
        return self.path / "supervisor.sock"

    @property
    def pidfile(self) -> Path:
        return self.path / "supervisord.pid"

    @property
    def stack(self) -> Path:
        return self.path / "stack.json"

    def supervisord_pid(self) -> int | None:
        """The pid of a live supervisord for this run dir, else None."""
        try:
            pid = int(self.pidfile.read_text().strip())
        except (OSError, ValueError):
            return None
        return pid if _alive(pid) else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie child of ours counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def rpc(run: RunDir):
    """An XML-RPC proxy to the run dir's supervisord (supervisor's own unix-socket transport)."""
    from supervisor.xmlrpc import SupervisorTransport

    transport = SupervisorTransport(None, None, f"unix://{run.sock}")
    return xmlrpc.client.ServerProxy("http://127.0.0.1", transport=transport)


def write_config(run: RunDir, scenario: str, port: int, fleet: str, speed: float, drone: bool = True,
                 autopilot: str = "ardupilot", mavlink_port: int | None = None,
                 extra: dict[str, list[str]] | None = None, telemetry=None,
                 viewer: list[str] | None = None, viewer_url: str | None = None, mavlink_url: str | None = None,
                 ros2=None, site=None, host: str | None = None) -> dict:
    """Fill deploy/supervisord.conf.in for this run; returns what was started (stack.json).
    ``telemetry``: a TelemetryPlan; ``viewer``: the Rerun viewer's command, started first.
    ``site`` (a :class:`skyherd.deploy.site.Site`) and ``host``: that host's services only, each
    connecting over mutual TLS with its own certificate (configs written to ``<run>/zenoh/``)."""
    endpoint = f"tcp/127.0.0.1:{port}"
    if site is not None:
        endpoint, scenario, fleet = site.endpoint, site.scenario, site.fleet
        services = site.local_services(host)
        drone = any(service_role(s)[0] == "drone" for s in services)
        site.check_certs(s for s in services if service_role(s)[0] != "vehicle")
        (run.path / "zenoh").mkdir(parents=True, exist_ok=True)
    plan = camera_plan(scenario, drone, mavlink_url, mavlink_port)
    cameras, mavlink_port, mavlink_url = plan.names, plan.ports, plan.urls
    if site is None:
        services = ((("viewer",) if viewer else ())
                    + stack_services(drone, telemetry is not None and telemetry.recorder, mavlink_url is not None
                                     and not cameras, ros2 is not None, cameras, plan.real_cameras)
                    + ("health-watch",))  # last: restarts a service that runs but no longer reports
    deploy = resources.files("skyherd.deploy")
    main_tpl = (deploy / "supervisord.conf.in").read_text()
    prog_tpl = (deploy / "program.conf.in").read_text()
    (run.path / "logs").mkdir(parents=True, exist_ok=True)
    programs = []
    for priority, name in enumerate(services, start=1):
        if name == "viewer":
            cmd = viewer
        elif name == "health-watch":
            cmd = [sys.executable, "-m", "skyherd.services.health_watch", "--fleet", fleet, "--connect", endpoint,
                   "--run-dir", str(run.path)]
        else:
            cmd = service_command(name, scenario, endpoint, fleet, speed, mavlink_port, autopilot, extra, telemetry,
                                  estop_latch=str(run.path / "estop.json"), keep_target=str(run.path / "target.json"),
                                  mavlink_url=mavlink_url, ros2=ros2)
        if site is not None and service_role(name)[0] != "vehicle":
            conf = run.path / "zenoh" / f"{name}.json5"
            conf.write_text(site.router_json5() if name == "router" else site.client_json5(name))
            cmd += ["--config", str(conf)]
            role, cam = service_role(name)
            if role == "camera" and site.has(f"drone-{cam}" if cam else "drone") and "--pose-from-drone" not in cmd:
                cmd.append("--pose-from-drone")  # the drone flies on another host: its pose comes over Zenoh
        programs.append(prog_tpl.format(name=name, command=shlex.join(cmd).replace("%", "%%"),
                                        priority=priority * 10, run_dir=run.path))
    run.conf.write_text(main_tpl.format(run_dir=run.path, cwd=Path.cwd(), fleet=fleet, programs="\n".join(programs)))
    info = {"scenario": scenario, "endpoint": endpoint, "fleet": fleet, "speed": speed, "services": list(services),
            "site": None if site is None else str(site.path), "host": host,
            "extra": extra or {}, "telemetry": telemetry.to_dict() if telemetry is not None else None,
            "viewer": viewer_url,
            "ros2": None if ros2 is None else {"domain_id": ros2.domain_id, "discovery": ros2.discovery},
            "cameras": cameras,
            "mavlink": (mavlink_url if isinstance(mavlink_url, str) else None if mavlink_port is None
                        else ", ".join(f"{c} udp 127.0.0.1:{p}" for c, p in mavlink_port.items()) + f" ({autopilot}, simulated)"
                        if isinstance(mavlink_port, dict) else f"udp 127.0.0.1:{mavlink_port} ({autopilot}, simulated)")}
    run.stack.write_text(json.dumps(info, indent=2))
    return info


def up(scenario: str, run_dir: str = DEFAULT_RUN_DIR, port: int = DEFAULT_PORT, fleet: str = "default",
       speed: float = 1.0, foreground: bool = False, wait_s: float = 20.0, drone: bool = True,
       autopilot: str = "ardupilot", extra: dict[str, list[str]] | None = None, telemetry=None,
       viewer: list[str] | None = None, viewer_url: str | None = None, say=None, mavlink_url: str | None = None,
       ros2=None, site=None, host: str | None = None) -> dict:
    """Start the stack under supervisord; returns the process table once all are RUNNING and
    the router listens. ``say(line)``, if given, hears how the start-up goes meanwhile.
    ``site`` and ``host``: only that host's services of a site (the router's port is checked only
    where the router runs)."""
    from skyherd.sim.scenario import load

    address = "127.0.0.1"
    if site is not None:
        scenario, port = site.scenario, site.port
        address = site.router_host.address
    load(scenario)  # a bad scenario fails here, with its message, not in five log files
    run = RunDir(Path(run_dir).resolve())
    pid = run.supervisord_pid()
    if pid is not None:
        raise StackError(f"a stack is already up in {run.path} (supervisord pid {pid}); `skyherd down` first")
    router_here = site is None or "router" in site.host(host).services
    if router_here and not _port_free(port, address):
        raise StackError(f"tcp port {port} on {address} is already in use (another stack?); pass --port")
    run.path.mkdir(parents=True, exist_ok=True)
    (run.path / "target.json").unlink(missing_ok=True)  # kept across controller restarts, not across stacks
    write_config(run, scenario, port, fleet, speed, drone, autopilot, extra=extra, telemetry=telemetry, viewer=viewer,
                 viewer_url=viewer_url, mavlink_url=mavlink_url, ros2=ros2, site=site, host=host)
    cmd = [sys.executable, "-m", "supervisor.supervisord", "-c", str(run.conf)]
    if foreground:
        os.execv(sys.executable, cmd + ["-n"])  # Ctrl-C stops supervisord and, with it, every service
    subprocess.run(cmd, check=True)
    try:
        started = time.monotonic()
        procs = wait_running(run, wait_s, say)
        if router_here:
            wait_listening(port, max(wait_s - (time.monotonic() - started), 1.0), run, address)
            if say is not None:
                say(f"router listening on {address}:{port}")
        return procs
    except StackError:
        down(str(run.path))  # do not leave a half-started stack behind
        raise


def _port_free(port: int, address: str = "127.0.0.1") -> bool:
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((address, port))
        except OSError:
            return False
    return True


def wait_listening(port: int, wait_s: float, run: RunDir, address: str = "127.0.0.1") -> None:
    """Until the router takes connections: RUNNING only means the process has started, and a
    client opened straight after (``up`` returning) must not find nobody there."""
    import socket

    end = time.monotonic() + wait_s
    while True:
        try:
            with socket.create_connection((address, port), timeout=1.0):
                return
        except OSError:
            if time.monotonic() > end:
                raise StackError(f"the router is running but not listening on {address}:{port} after "
                                 f"{wait_s:.0f} s; logs in {run.path / 'logs'}") from None
            time.sleep(0.1)


def processes(run: RunDir) -> list[dict]:
    return rpc(run).supervisor.getAllProcessInfo()


def wait_running(run: RunDir, wait_s: float, say=None) -> dict:
    end = time.monotonic() + wait_s
    last: list[dict] = []
    told = None
    while time.monotonic() < end:
        try:
            last = processes(run)
            running = sorted(p["name"] for p in last if p["statename"] == "RUNNING")
            if say is not None and last and running != told:
                told = running
                waiting = sorted(p["name"] for p in last if p["statename"] != "RUNNING")
                say(f"{len(running)}/{len(last)} services running"
                    + (f"; starting {', '.join(waiting)}" if waiting else ""))
            if last and len(running) == len(last):
                return {p["name"]: p for p in last}
        except (OSError, xmlrpc.client.Fault):
            pass  # socket not there yet
        time.sleep(0.2)
    states = ", ".join(f"{p['name']}={p['statename']}" for p in last) or "no answer from supervisord"
    raise StackError(f"the stack did not come up within {wait_s:.0f} s ({states}); logs in {run.path / 'logs'}")


def recording_of(run_dir: str = DEFAULT_RUN_DIR) -> str | None:
    """After ``down``: merge the services' telemetry files into the recording ``up --save``
    asked for; its path, or None when nothing was to be saved."""
    from skyherd.services.telemetry import TelemetryPlan

    run = RunDir(Path(run_dir).resolve())
    if not run.stack.is_file():
        return None
    plan = TelemetryPlan.from_dict(json.loads(run.stack.read_text()).get("telemetry"))
    return plan.finish()


def down(run_dir: str = DEFAULT_RUN_DIR, wait_s: float = 20.0) -> list[int]:
    """Stop every service and supervisord; returns the pids that were stopped. Raises
    StackError if any is still alive afterwards."""
    run = RunDir(Path(run_dir).resolve())
    pid = run.supervisord_pid()
    if pid is None:
        return []
    try:
        pids = [p["pid"] for p in processes(run) if p["pid"]]
        rpc(run).supervisor.shutdown()
    except (OSError, xmlrpc.client.Fault):
        pids = []
        os.kill(pid, 15)
    end = time.monotonic() + wait_s
    while time.monotonic() < end and any(_alive(p) for p in pids + [pid]):
        time.sleep(0.1)
    left = [p for p in pids + [pid] if _alive(p)]
    if left:
        raise StackError(f"still running after {wait_s:.0f} s: pids {left}")
    return pids


def status(run_dir: str = DEFAULT_RUN_DIR, listen_s: float = 1.5) -> tuple[bool, list[dict]]:
    """Each service's supervisor state, liveliness and health; ``ok`` only when all run."""
    run = RunDir(Path(run_dir).resolve())
    if run.supervisord_pid() is None:
        raise StackError(f"no stack is up in {run.path} (`skyherd up` starts one)")
    info = json.loads(run.stack.read_text())
    procs = {p["name"]: p for p in processes(run)}
    conf = None
    if info.get("site"):  # a host of a site: look through its router, over TLS
        from skyherd.deploy.site import load as load_site

        conf = _site_conf(load_site(info["site"]), None)
    alive, health = _zenoh_health(info["endpoint"], info["fleet"], listen_s, conf)
    rows = []
    for name in info["services"]:
        p = procs.get(name, {})
        h = health.get(name)
        rows.append({
            "service": name, "state": p.get("statename", "MISSING"), "pid": p.get("pid") or None,
            "uptime_s": (p["now"] - p["start"]) if p.get("statename") == "RUNNING" else None,
            # the simulated autopilot speaks MAVLink only: no liveliness token to look for
            "alive": None if service_role(name)[0] in ZENOH_LESS else name in alive,
            # RUNNING but no report while we listened: hung (health-watch will replace it)
            "health": h.state if h else ("silent" if p.get("statename") == "RUNNING" and service_role(name)[0] not in ZENOH_LESS
                                         else None),
            "detail": h.detail if h else "",
            "rates": dict(h.rates) if h else {}, "counters": dict(h.counters) if h else {},
        })
    ok = all(r["state"] == "RUNNING" and r["alive"] is not False for r in rows)
    return ok, rows


def _site_identity(site, identity: str | None) -> str:
    """The certificate a status look uses: the one asked for, else the site's first operator
    whose files are here, else this host's health-watch (health only, no liveliness)."""
    if identity:
        site.check_certs([identity])
        return identity
    for name in (*site.operators, "health-watch"):
        if (site.certs / f"{name}.pem").is_file() and (site.certs / f"{name}.key").is_file():
            return name
    site.check_certs([site.operators[0] if site.operators else "operator"])  # says what is missing
    return "operator"


def _site_conf(site, identity: str | None):
    import zenoh

    return zenoh.Config.from_json5(site.client_json5(_site_identity(site, identity)))


def site_status(site, identity: str | None = None, listen_s: float = 1.5) -> tuple[bool, list[dict]]:
    """Every host's services of a site as the router sees them (liveliness and health; process
    states are each host's own: `skyherd status` there)."""
    alive, health = _zenoh_health(site.endpoint, site.fleet, listen_s, _site_conf(site, identity))
    rows = []
    for host in site.hosts.values():
        for name in site.local_services(host.name):
            if name == "health-watch":  # one per host, all on one key: each host's own `skyherd status` shows it
                continue
            h = health.get(name)
            rows.append({
                "service": name, "host": host.name, "state": host.name, "pid": None, "uptime_s": None,
                "alive": None if service_role(name)[0] in ZENOH_LESS else name in alive,
                "health": h.state if h else (None if service_role(name)[0] in ZENOH_LESS else "silent"),
                "detail": h.detail if h else "", "rates": dict(h.rates) if h else {},
                "counters": dict(h.counters) if h else {},
            })
    ok = all(r["alive"] is not False and r["health"] != "silent" for r in rows)
    return ok, rows


def _zenoh_health(endpoint: str, fleet: str, listen_s: float, conf=None):
    """Liveliness tokens present now, and the latest health report of each service."""
    import zenoh

    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Codec, ServiceHealth

    from skyherd.services.runtime import client_config

    keys = Keys(fleet)
    codec = Codec(ServiceHealth)
    health: dict = {}

    def on_health(sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes())
        except Exception:
            return
        if status_service_of(str(sample.key_expr)) == msg.service:  # else forged: see status_service_of
            health[msg.service] = msg

    try:
        session = zenoh.open(conf if conf is not None else client_config(endpoint))
    except zenoh.ZError:
        return set(), {}
    try:
        sub = session.declare_subscriber(keys.status_all, on_health)
        alive = set()
        for reply in session.liveliness().get(keys.liveliness_all, timeout=2.0):
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        time.sleep(listen_s)
        sub.undeclare()
    finally:
        session.close()
    return alive, health
