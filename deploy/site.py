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

Every service connects to ``tls/<router host's address>:<port>`` with its own certificate
(``<certs>/<service>.pem``); the router uses the default-deny ACL of :mod:`.acl` for the fleet.
Each host also runs a ``health-watch`` for its own services. Pure: parsing and validation only.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from skyherd.protocol.keys import Keys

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

    @property
    def services(self) -> tuple[str, ...]:
        return tuple(s for s in PLACEABLE if any(s in h.services for h in self.hosts.values()))

    def host(self, name: str) -> Host:
        if name not in self.hosts:
            raise SiteError(f"{self.path}: no host {name!r} (hosts: {', '.join(self.hosts)})")
        return self.hosts[name]

    def local_services(self, host: str) -> tuple[str, ...]:
        """``host``'s services in start order, its health-watch last."""
        mine = self.host(host).services
        return tuple(s for s in PLACEABLE if s in mine) + ("health-watch",)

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
        from .certs import SERVICES

        return router_file(self.fleet, str(self.certs), self.endpoint, services=SERVICES, operators=self.operators)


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
    hosts: dict[str, Host] = {}
    placed: dict[str, str] = {}
    for name, h in (raw.get("hosts") or {}).items():
        if not isinstance(h, dict) or set(h) - {"address", "services"} or "address" not in h:
            raise SiteError(f"{p}: [hosts.{name}] needs address = \"...\" and services = [...], nothing else")
        services = tuple(h.get("services", []))
        for s in services:
            if s not in PLACEABLE:
                raise SiteError(f"{p}: [hosts.{name}] unknown service {s!r} (one of {', '.join(PLACEABLE)})")
            if s in placed:
                raise SiteError(f"{p}: {s} is placed on both {placed[s]} and {name}")
            placed[s] = name
        hosts[name] = Host(name, str(h["address"]), services)
    missing = [s for s in REQUIRED if s not in placed]
    if not (placed.keys() & {"fleet", "ros2"}):
        missing.append("fleet (or ros2)")
    if missing:
        raise SiteError(f"{p}: no host runs {', '.join(missing)}")
    if "vehicle" in placed and placed["vehicle"] != placed.get("drone"):
        raise SiteError(f"{p}: the simulated vehicle must run on the drone's host (they speak MAVLink over its loopback)")
    operators = tuple(raw.get("operators", ["operator"]))
    return Site(p, fleet, str(raw.get("scenario", "fig5")), certs, port, operators, hosts)
