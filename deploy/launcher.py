"""Start a whole stack: as threads in one process (each service with its own Zenoh session, for
the integration tests) or as separate processes (``skyherd run``, the latency benchmark).
``skyherd up`` starts the same command lines under supervisord (:mod:`.supervisor`).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from skyherd.protocol.keys import Keys, service_role
from skyherd.sim.scenario import Scenario, World

from skyherd.services.bridge import BridgeService
from skyherd.services.camera import CameraService, make_source
from skyherd.services.controller import ControllerService
from skyherd.services.fleet import FleetService
from skyherd.services.runtime import ROUTER_LIMITS, Runtime, client_config, free_port, free_udp_port, log

SERVICES: tuple[str, ...] = ("router", "fleet", "camera", "controller", "bridge")
DRONE_SERVICES: tuple[str, ...] = ("vehicle", "drone")  # the simulated autopilot and the MAVLink adapter
ZENOH_LESS: frozenset[str] = frozenset({"vehicle", "viewer"})  # MAVLink only, like a real autopilot; Rerun


def stack_services(drone: bool, recorder: bool = False, real_vehicle: bool = False,
                   ros2: bool = False, cameras: list[str] | None = None, real_cameras=frozenset()) -> tuple[str, ...]:
    """The processes of a stack, in start order (the recorder before anything it records);
    ``real_vehicle``: the adapter flies a vehicle at a MAVLink URL, no simulated one; ``ros2``:
    the robots listen on ROS 2 topics, driven by the ``ros2`` adapter after the bridge.
    ``cameras``: the names of several cameras -- each gets its own ``camera-<name>``,
    ``drone-<name>`` and ``vehicle-<name>`` (see :func:`skyherd.protocol.keys.service_role`);
    ``real_cameras``: those of them whose drone flies a real vehicle (no simulated one)."""
    flying = (("drone",) if real_vehicle else DRONE_SERVICES) if drone else ()
    rest = SERVICES[1:]
    if cameras and len(cameras) > 1:
        flying = tuple(f"{role}-{c}" for c in cameras for role in flying
                       if not (role == "vehicle" and c in real_cameras))
        rest = tuple(x for name in rest for x in ([f"camera-{c}" for c in cameras] if name == "camera" else [name]))
    return SERVICES[:1] + (("recorder",) if recorder else ()) + flying + rest + (("ros2",) if ros2 else ())


class PlanError(ValueError):
    """A stack that cannot be put together as asked (the message says why, for the user)."""


@dataclass(frozen=True)
class CameraPlan:
    """A stack's cameras (``names`` None: the one camera, plain names and keys) and how each
    drone talks MAVLink: ``ports``, the simulated vehicles' UDP ports (one, or one per camera),
    ``urls``, real vehicles (the ``--mavlink`` URL, or per camera its [[cameras]] ``mavlink``)."""

    names: list[str] | None
    ports: int | dict | None
    urls: str | dict | None

    @property
    def real_cameras(self) -> frozenset:
        return frozenset(self.urls) if isinstance(self.urls, dict) else frozenset()


def camera_plan(scenario: str, drone: bool, mavlink_url: str | None = None,
                mavlink_port: int | None = None) -> CameraPlan:
    """How the cameras of ``scenario`` fly (see :class:`CameraPlan`); PlanError for ``--mavlink``
    with several cameras (which vehicle would it be?)."""
    from skyherd.sim.scenario import camera_specs, load

    specs = camera_specs(load(scenario))
    if len(specs) <= 1:
        port = (mavlink_port or free_udp_port()) if drone and mavlink_url is None else None
        return CameraPlan(None, port, mavlink_url)
    names = [c.name for c in specs]
    if mavlink_url is not None:
        raise PlanError("--mavlink flies one vehicle; a scenario with several cameras names each one's vehicle "
                         "in its [[cameras]] entry (mavlink = \"URL\")")
    if not drone:
        return CameraPlan(names, None, None)
    urls = {c.name: c.mavlink for c in specs if c.mavlink}
    return CameraPlan(names, {c: free_udp_port() for c in names if c not in urls}, urls or None)


def per_camera(service: str, table: dict, default=None):
    """``table``'s entry for a per-camera service: its own name's (``camera-west``), else its
    role's (``camera``), else ``default``."""
    role, _ = service_role(service)
    return table.get(service, table.get(role, default))


@dataclass(frozen=True)
class Ros2Plan:
    """How a stack's ROS 2 processes run: the interpreter with rclpy, the DDS domain and
    discovery range (localhost for a simulated ROS fleet: nothing leaves the machine)."""

    python: str
    domain_id: int
    discovery: str = "localhost"

    @classmethod
    def make(cls, domain_id: int | None = None, discovery: str = "localhost") -> "Ros2Plan":
        import os

        from skyherd.services.ros2_env import INSTALL_HINT, private_domain_id, ros2_python

        python = ros2_python()
        if python is None:
            raise RuntimeError(f"--robots ros2: {INSTALL_HINT}")
        if domain_id is None:
            env = os.environ.get("ROS_DOMAIN_ID")
            domain_id = int(env) if env and env.isdigit() else private_domain_id()
        return cls(python, domain_id, discovery)

    def flags(self) -> list[str]:
        return ["--domain-id", str(self.domain_id), "--discovery", self.discovery]


def router_config(endpoint: str):
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in ROUTER_LIMITS.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


@dataclass
class _Running:
    stop: threading.Event
    thread: threading.Thread | None = None
    runtime: Runtime | None = None
    service: object | None = None


@dataclass
class ThreadStack:
    """Every service as a thread of this process, each on its own Zenoh session, meeting at an
    embedded router on a private port. ``start()`` returns once all are up."""

    scenario: Scenario
    fleet: str = "test"
    speed: float = 1.0
    seed: int | None = None
    endpoint: str = ""
    bridge_timeout_s: float = 0.2
    avoidance: bool | None = None
    drone: bool = False  # fly the camera with the MAVLink adapter and a simulated vehicle
    autopilot: str = "ardupilot"
    source: str = "projection"  # the camera's frame source: "render" sees pixels
    target: object | None = None  # a Target for the controller instead of the scenario's
    jpeg_rate_hz: float = 0.0
    telemetry: object | None = None  # a TelemetryPlan: every service logs to Rerun
    tls_dir: str | None = None  # `skyherd certs init` output: mutual TLS and the default-deny ACL
    running: dict[str, _Running] = field(default_factory=dict)

    def __post_init__(self) -> None:
        scheme = "tls" if self.tls_dir else "tcp"
        self.endpoint = self.endpoint or f"{scheme}/127.0.0.1:{free_port()}"
        self.world = World.from_scenario(self.scenario, self.seed)
        self.keys = Keys(self.fleet)
        self.vehicles: dict = {}  # camera name (None: the one camera) -> its simulated vehicle
        if self.telemetry is not None and len(self.world.cameras) > 1:
            self.telemetry.cameras = self.world.camera_names

    @property
    def camera_names(self) -> list[str | None]:
        """Each camera's name, or [None]: the one camera of most scenarios (plain keys and names)."""
        return self.world.camera_names if len(self.world.cameras) > 1 else [None]

    @staticmethod
    def per_camera_name(role: str, camera: str | None) -> str:
        return role if camera is None else f"{role}-{camera}"

    def _spawn_vehicle(self, camera: str | None = None) -> int:
        """A simulated autopilot where ``camera``'s trajectory starts; returns its MAVLink port."""
        from skyherd.protocol.mavlink_modes import FLAVOURS
        from skyherd.sim.mavlink_vehicle import SimulatedVehicle

        x, y, _ = self.world.for_camera(camera).trajectory.pose(0.0)
        port = free_udp_port()
        vehicle = SimulatedVehicle(f"udpout:127.0.0.1:{port}", FLAVOURS[self.autopilot], home_ned=(y, x))
        self.vehicles[camera] = vehicle
        if camera is None:
            self.vehicle, self.mavlink_port = vehicle, port
        stop = threading.Event()
        name = self.per_camera_name("vehicle", camera)
        thread = threading.Thread(target=vehicle.run, args=(stop,), name=f"skyherd-{name}", daemon=True)
        self.running[name] = _Running(stop, thread)
        thread.start()
        return port

    def session_config(self, name: str, identity: str | None = None):
        """The Zenoh config of the service ``name`` (its certificate ``identity``, default the
        same name, under ``tls_dir``); ``router``: the embedded router's."""
        if self.tls_dir is None:
            return router_config(self.endpoint) if name == "router" else client_config(self.endpoint)
        import zenoh

        from .acl import router_file
        from .certs import client_file, identities_for

        d = self.tls_dir
        if name == "router":
            cameras = self.world.camera_names if len(self.world.cameras) > 1 else None
            text = router_file(self.fleet, str(d), self.endpoint, services=identities_for(cameras))
        else:
            text = client_file(identity or name, d, self.endpoint)
        return zenoh.Config.from_json5(text)

    def _spawn(self, name: str, make, keys: Keys | None = None) -> None:
        stop = threading.Event()
        ready = threading.Event()
        slot = _Running(stop)

        def body() -> None:
            conf = self.session_config(name)
            tel = self.telemetry.telemetry(name) if self.telemetry is not None else None
            with Runtime(name, keys or self.keys, conf, telemetry=tel) as rt:
                slot.runtime = rt
                slot.service = make(rt)
                ready.set()
                if slot.service is None:
                    stop.wait()
                else:
                    slot.service.run(stop)

        slot.thread = threading.Thread(target=body, name=f"skyherd-{name}", daemon=True)
        self.running[name] = slot
        slot.thread.start()
        if not ready.wait(10.0):
            raise RuntimeError(f"{name} did not start within 10 s")

    def start(self) -> "ThreadStack":
        w, sc = self.world, self.scenario
        self._spawn("router", lambda rt: None)
        if self.telemetry is not None and self.telemetry.recorder:
            from skyherd.services.recorder import RecorderService

            self._spawn("recorder", lambda rt: RecorderService(rt, w))
        wheels = (sc.robots.wheel_base_m, sc.robots.wheel_max_mps) if sc.robots.wheel_base_m is not None else None
        self._spawn("bridge", lambda rt: BridgeService(rt, list(range(w.n)), sc.controller.v_max_mps,
                                                        sc.controller.omega_max_rps, self.bridge_timeout_s,
                                                        wheels=wheels))
        self._spawn("controller", lambda rt: ControllerService.from_world(rt, w, self.avoidance, self.target))
        self._spawn("fleet", lambda rt: FleetService(rt, w, self.speed))
        several = len(self.camera_names) > 1
        for cam in self.camera_names:  # one drone, vehicle and camera per flying camera
            wc = w.for_camera(cam)
            keys = self.keys.for_camera(cam)
            if self.drone:
                from skyherd.services.drone import DroneAdapter, keep_in_view

                port = self._spawn_vehicle(cam)
                self._spawn(self.per_camera_name("drone", cam),
                            lambda rt, port=port, wc=wc: DroneAdapter(
                                rt, f"udpin:127.0.0.1:{port}", wc.trajectory, wc.cameras[0].height_m, self.autopilot,
                                intrinsics=wc.intrinsics, origin="home", hold_fleet=not several,
                                keep=keep_in_view(rt, wc, wc.cameras[0])), keys)
            source = make_source(self.source, sc, wc, pose_from_drone=self.drone)
            self._spawn(self.per_camera_name("camera", cam),
                        lambda rt, source=source: CameraService(rt, source, sc.controller.rate_hz, self.jpeg_rate_hz),
                        keys)
        return self

    def stop(self, name: str, timeout_s: float = 5.0) -> None:
        slot = self.running.pop(name, None)
        if slot is not None:
            slot.stop.set()
            slot.thread.join(timeout_s)

    def close(self) -> None:
        for role in ("camera", "controller", "drone", "vehicle", "fleet", "bridge", "recorder", "router"):
            for name in [n for n in list(self.running) if service_role(n)[0] == role]:
                self.stop(name)

    def __enter__(self) -> "ThreadStack":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def service_command(service: str, scenario: str, endpoint: str, fleet: str, speed: float = 1.0,
                    mavlink_port: int | None = None, autopilot: str = "ardupilot",
                    extra: dict[str, list[str]] | None = None, telemetry=None, estop_latch: str = "none",
                    keep_target: str | None = None, mavlink_url: str | None = None,
                    ros2: "Ros2Plan | None" = None) -> list[str]:
    """The command line of one service process (also what the supervisor config runs).
    ``mavlink_port`` set: the drone is flown over MAVLink on that UDP port of the loopback;
    ``telemetry`` a TelemetryPlan: the service's Rerun flags; ``estop_latch``: the bridge's latch
    file (``none`` for a stack that lives as long as its command, like ``skyherd run``);
    ``keep_target``: where the controller keeps a target set at run time across restarts;
    ``mavlink_url``: the drone adapter flies the real vehicle there instead (no ``vehicle``)."""
    name = service
    service, camera = service_role(name)
    which = ["--camera", camera] if camera else []
    if isinstance(mavlink_url, dict):  # several cameras: a real vehicle for some
        mavlink_url = mavlink_url.get(camera)
    if isinstance(mavlink_port, dict):  # ... one simulated vehicle (and port) for each of the others
        mavlink_port = None if mavlink_url is not None else mavlink_port.get(camera)
    own = list((extra or {}).get(service, [])) + (list((extra or {}).get(name, [])) if camera else [])
    if service == "vehicle":
        cmd = [sys.executable, "-m", "skyherd.sim.mavlink_vehicle", "--mavlink", f"udpout:127.0.0.1:{mavlink_port}",
               "--scenario", scenario, "--autopilot", autopilot]
        return cmd + which + own
    python, module = sys.executable, service
    on_ros = ros2 is not None and service in ("fleet", "ros2")
    if on_ros:  # the robots on ROS 2: the fleet is ROS 2 nodes, the adapter drives them, under rclpy's interpreter
        python, module = ros2.python, {"fleet": "ros2_fleet", "ros2": "ros2_robots"}[service]
    cmd = [python, "-m", f"skyherd.services.{module}", "--fleet", fleet]
    if service == "router":
        cmd += ["--listen", endpoint]
    else:
        cmd += ["--connect", endpoint, "--scenario", scenario]
    if service == "fleet":
        cmd += ["--speed", repr(speed)]
    if service == "bridge":
        cmd += ["--estop-latch", estop_latch]
    if service == "controller" and keep_target is not None:
        cmd += ["--keep-target", keep_target]
    if service == "drone" and mavlink_url is not None:
        # a real vehicle: the scenario's trajectory.origin places the flight (default: at take-off)
        cmd += ["--mavlink", mavlink_url] + (["--autopilot", autopilot] if autopilot in ("ardupilot", "px4") else [])
    elif service == "drone":
        # the simulated vehicle's local frame is the scenario's world by construction
        cmd += ["--mavlink", f"udpin:127.0.0.1:{mavlink_port}", "--origin", "home"]
    if service == "camera" and (mavlink_port is not None or mavlink_url is not None):
        cmd += ["--pose-from-drone"]
    if on_ros:
        cmd += ros2.flags()
    if telemetry is not None:
        cmd += telemetry.service_flags(name)
    return cmd + which + own


class ProcessStack:
    """Every service as its own process (children of this one), on a private port."""

    def __init__(self, scenario: str, fleet: str = "run", speed: float = 1.0, endpoint: str | None = None,
                 extra: dict[str, list[str]] | None = None, log_dir=None, drone: bool = False,
                 autopilot: str = "ardupilot", telemetry=None, mavlink_url: str | None = None,
                 ros2: Ros2Plan | None = None):
        self.scenario = scenario
        self.mavlink_url = mavlink_url
        self.ros2 = ros2
        self.fleet = fleet
        self.speed = speed
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.extra = extra or {}
        self.log_dir = log_dir
        plan = camera_plan(scenario, drone, mavlink_url)
        self.cameras, self.mavlink_port, self.mavlink_url = plan.names, plan.ports, plan.urls
        self.services = stack_services(drone, telemetry is not None and telemetry.recorder, mavlink_url is not None,
                                       ros2 is not None, self.cameras, plan.real_cameras)
        self.autopilot = autopilot
        self.telemetry = telemetry
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self) -> "ProcessStack":
        try:
            self._start()
        except BaseException:
            self.close()  # never leave half a stack running
            raise
        return self

    def _start(self) -> None:
        for name in self.services:
            out = subprocess.DEVNULL
            if self.log_dir is not None:
                out = open(f"{self.log_dir}/{name}.log", "wb")  # noqa: SIM115 (closed with the process)
            self.procs[name] = subprocess.Popen(
                service_command(name, self.scenario, self.endpoint, self.fleet, self.speed, self.mavlink_port,
                                self.autopilot, self.extra, self.telemetry, mavlink_url=self.mavlink_url,
                                ros2=self.ros2),
                stdout=out, stderr=subprocess.STDOUT)
            if name == "router":
                self._wait_listening(10.0)  # clients dial once, at start

    def _wait_listening(self, timeout_s: float) -> None:
        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.procs["router"].poll() is not None:
                raise RuntimeError(f"the router exited at start (code {self.procs['router'].returncode})")
            with socket.socket() as s:
                s.settimeout(0.2)
                if s.connect_ex((host, int(port))) == 0:
                    return
            time.sleep(0.05)
        raise RuntimeError(f"the router did not listen on {self.endpoint} within {timeout_s:.0f} s")

    def close(self, timeout_s: float = 5.0) -> None:
        """SIGTERM the services, then the router: their last health reports still get out."""
        for group in ([n for n in self.services if n != "router"], ["router"]):
            for name in group:
                p = self.procs.get(name)
                if p is not None and p.poll() is None:
                    p.terminate()
            for name in group:
                p = self.procs.get(name)
                if p is None:
                    continue
                try:
                    p.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop on SIGTERM; killing it", name)
                    p.kill()
                    p.wait()

    def __enter__(self) -> "ProcessStack":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
