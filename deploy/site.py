"""One site file for a deployment over several hosts: who runs where, where the router is, the
certificates. ``skyherd up --site SITE.toml --host NAME`` starts NAME's services;
``skyherd status --site SITE.toml`` shows every host's.

::

    fleet = "lab"
    scenario = "fig5"
    certs = "tls"                 # `skyherd certs init tls --fleet lab --host 10.0.0.1` (relative: to this file)
    port = 7447                   # the router's, on its host's address
    operators = ["operator"]      # identities that may release the e-stop and set the target

    [hosts.ground]                # the ground station
    address = "10.0.0.1"
    services = ["router", "controller", "recorder"]

    [hosts.companion]             # the drone's companion computer
    address = "10.0.0.2"
    services = ["vehicle", "drone", "camera"]

    [hosts.robots]                # the robots, or their gateway
    address = "10.0.0.3"
    services = ["bridge", "fleet"]

With a scenario of several cameras each camera's services are placed by name --
``camera-<name>``, ``drone-<name>``, ``vehicle-<name>`` (each drone's companion computer, say) --
and every camera must be placed; their certificates come from ``skyherd certs init ... --scenario``.

Every service connects to ``tls/<router host's address>:<port>`` with its own certificate
(``<certs>/<service>.pem``); the router uses the default-deny ACL of :mod:`.acl` for the fleet.
Each host also runs a ``health-watch`` for its own services. Pure: parsing and validation only.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from skyherd.protocol.keys import PER_CAMERA, Keys, service_role

# What a site may place, and the order a host starts them in (the router first).
PLACEABLE: tuple[str, ...] = ("router", "recorder", "vehicle", "drone", "fleet", "ros2", "bridge", "camera",
                              "controller")
REQUIRED: tuple[str, ...] = ("router", "controller", "bridge", "camera")


class SiteError(ValueError):
    """A site file that cannot be run as written; the message says where and what."""


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    services: tuple[str, ...]


@dataclass(frozen=True)
class Site:
    path: Path
    fleet: str
    scenario: str
    certs: Path
    port: int
    operators: tuple[str, ...]
    hosts: dict[str, Host]

    @property
    def router_host(self) -> Host:
        return next(h for h in self.hosts.values() if "router" in h.services)

    @property
    def endpoint(self) -> str:
        return f"tls/{self.router_host.address}:{self.port}"

    cameras: tuple[str, ...] | None = None  # the scenario's, when it has several

    def _order(self, names) -> tuple[str, ...]:
        """Start order: by role as in PLACEABLE, a role's cameras in the scenario's order."""
        cams = list(self.cameras or ())

        def key(name: str):
            role, cam = service_role(name)
            return PLACEABLE.index(role), cams.index(cam) if cam in cams else -1

        return tuple(sorted(names, key=key))

    @property
    def services(self) -> tuple[str, ...]:
        return self._order({s for h in self.hosts.values() for s in h.services})

    def host(self, name: str) -> Host:
        if name not in self.hosts:
            raise SiteError(f"{self.path}: no host {name!r} (hosts: {', '.join(self.hosts)})")
        return self.hosts[name]

    def local_services(self, host: str) -> tuple[str, ...]:
        """``host``'s services in start order, its health-watch last."""
        return self._order(self.host(host).services) + ("health-watch",)

    def has(self, service: str) -> bool:
        return any(service in h.services for h in self.hosts.values())

    def check_certs(self, identities) -> None:
        """Every file the given identities need is there (a clear error before any process starts)."""
        missing = [str(self.certs / f) for f in ("ca.pem",) if not (self.certs / f).is_file()]
        for name in identities:
            missing += [str(self.certs / f"{name}.{ext}") for ext in ("pem", "key")
                        if not (self.certs / f"{name}.{ext}").is_file()]
        if missing:
            raise SiteError(f"{self.path}: missing certificate files {', '.join(missing)}: `skyherd certs init "
                            f"{self.certs} --fleet {self.fleet} --host {self.router_host.address}` makes them")

    def client_json5(self, identity: str) -> str:
        """The Zenoh config of a client with ``identity``'s certificate, to this site's router."""
        from .certs import client_file

        return client_file(identity, self.certs, self.endpoint)

    def router_json5(self) -> str:
        from .acl import router_file
        from .certs import identities_for

        return router_file(self.fleet, str(self.certs), self.endpoint,
                           services=identities_for(list(self.cameras) if self.cameras else None),
                           operators=self.operators)


def load(path: str | Path) -> Site:
    """Read and check a site file."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise SiteError(f"no site file {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SiteError(f"{p}: not TOML: {exc}") from None
    unknown = set(raw) - {"fleet", "scenario", "certs", "port", "operators", "hosts"}
    if unknown:
        raise SiteError(f"{p}: unknown key(s) {', '.join(sorted(unknown))}")
    fleet = str(raw.get("fleet", "default"))
    if not Keys.valid_name(fleet):
        raise SiteError(f"{p}: fleet {fleet!r}: letters, digits, '_' or '-' only")
    port = raw.get("port", 7447)
    if not isinstance(port, int) or not 0 < port < 65536:
        raise SiteError(f"{p}: port must be 1..65535, got {port!r}")
    certs = Path(raw.get("certs", "tls"))
    certs = certs if certs.is_absolute() else (p.parent / certs).resolve()
    scenario = str(raw.get("scenario", "fig5"))
    cameras = _cameras(p, scenario)
    placeable = [s for s in PLACEABLE if not (cameras and s in PER_CAMERA)]
    if cameras:
        placeable += [f"{role}-{c}" for role in PER_CAMERA for c in cameras]
    hosts: dict[str, Host] = {}
    placed: dict[str, str] = {}
    for name, h in (raw.get("hosts") or {}).items():
        if not isinstance(h, dict) or set(h) - {"address", "services"} or "address" not in h:
            raise SiteError(f"{p}: [hosts.{name}] needs address = \"...\" and services = [...], nothing else")
        services = tuple(h.get("services", []))
        for s in services:
            if cameras and s in PER_CAMERA:
                raise SiteError(f"{p}: [hosts.{name}] {s!r}: the scenario has cameras {', '.join(cameras)}; place "
                                f"each by name ({', '.join(f'{s}-{c}' for c in cameras)})")
            if s not in placeable:
                raise SiteError(f"{p}: [hosts.{name}] unknown service {s!r} (one of {', '.join(placeable)})")
            if s in placed:
                raise SiteError(f"{p}: {s} is placed on both {placed[s]} and {name}")
            placed[s] = name
        hosts[name] = Host(name, str(h["address"]), services)
    required = [x for s in REQUIRED for x in ([f"{s}-{c}" for c in cameras] if cameras and s in PER_CAMERA else [s])]
    missing = [s for s in required if s not in placed]
    if not (placed.keys() & {"fleet", "ros2"}):
        missing.append("fleet (or ros2)")
    if missing:
        raise SiteError(f"{p}: no host runs {', '.join(missing)}")
    for c in (cameras or [None]):
        vehicle, drone = (f"vehicle-{c}", f"drone-{c}") if c else ("vehicle", "drone")
        if vehicle in placed and placed[vehicle] != placed.get(drone):
            raise SiteError(f"{p}: the simulated {vehicle} must run on {drone}'s host (they speak MAVLink over its "
                            f"loopback)")
    operators = tuple(raw.get("operators", ["operator"]))
    return Site(p, fleet, scenario, certs, port, operators, hosts, tuple(cameras) if cameras else None)


def _cameras(path: Path, scenario: str) -> list[str] | None:
    """The site's scenario's cameras when it has several (loaded as every service will load it)."""
    from skyherd.sim.scenario import ScenarioError

    from .certs import scenario_cameras

    try:
        return scenario_cameras(scenario)
    except ScenarioError as exc:
        raise SiteError(f"{path}: scenario: {exc}") from None
