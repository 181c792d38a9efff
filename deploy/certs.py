"""``skyherd certs``: a deployment's certificate authority and one certificate per identity.

Zenoh's mutual TLS names every session by its certificate's common name, and the router's access
control lists name those identities; so each service and each operator gets its own key and
certificate, signed by one CA that every router and client trusts:

* ``init DIR``: a new CA (``ca.pem``, ``ca.key``) and ``NAME.pem`` / ``NAME.key`` for the router,
  every service and every operator; the common name is ``NAME.FLEET.skyherd`` (:func:`identity`).
* ``add NAME --dir DIR``: one more, signed by the CA already there.
* ``client-config NAME --connect EP``: a service's client config (systemd units use these).
* ``router-config``: the router's config for one fleet -- mutual TLS with these certificates and
  the default-deny ACL of :mod:`skyherd.deploy.acl` (the shipped ``zenoh-router.json5`` is it).

The router's certificate carries the host names and addresses clients connect to (``--host``;
``localhost`` and ``127.0.0.1`` always), as TLS clients check the name they dialled. Private keys
are written 0600 in a 0700 directory and never overwritten (a clear error instead). Keys are
ECDSA P-256, certificates X.509 v3 from the ``cryptography`` library; nothing here talks to the
network.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path

# Everything that opens a Zenoh session in a skyherd stack (the launcher's service names) and the
# ROS 2 adapter (``skyherd ros2 robots``); operators are people (or their consoles) that engage and release the e-stop.
SERVICES: tuple[str, ...] = ("router", "fleet", "vehicle", "drone", "camera", "controller", "bridge", "recorder",
                             "health-watch", "ros2")
OPERATORS: tuple[str, ...] = ("operator",)
DAYS = 365


class CertError(Exception):
    """A certificate directory that cannot be used as asked (exists, misses its CA, bad name)."""


def identity(name: str, fleet: str = "default") -> str:
    """The common name the router's ACL knows a service or operator by."""
    return f"{name}.{fleet}.skyherd"


@dataclass(frozen=True)
class Issued:
    name: str
    cert: Path
    key: Path
    common_name: str


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as exc:  # a dependency; say what to do rather than a traceback
        raise CertError("the 'cryptography' package is missing: pip install cryptography") from exc
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _check_name(name: str) -> None:
    if not name or not all(c.isalnum() or c in "-_" for c in name) or len(name) > 48:
        raise CertError(f"bad identity name {name!r}: letters, digits, '-' and '_' only, at most 48")


def _write_key(path: Path, key) -> None:
    _, _, serialization, _, _, _ = _crypto()
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never readable by others, never replaced
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert) -> None:
    _, _, serialization, _, _, _ = _crypto()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(cert.public_bytes(serialization.Encoding.PEM))


def _load_ca(directory: Path):
    x509, _, serialization, _, _, _ = _crypto()
    cert_path, key_path = directory / "ca.pem", directory / "ca.key"
    if not (cert_path.is_file() and key_path.is_file()):
        raise CertError(f"{directory} has no CA (ca.pem, ca.key): run `skyherd certs init {directory}` first")
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    return cert, key


def _issue(directory: Path, name: str, common_name: str, ca_cert, ca_key, hosts=(), days: int = DAYS,
           now: dt.datetime | None = None) -> Issued:
    x509, hashes, _, ec, EKU, NameOID = _crypto()
    _check_name(name)
    cert_path, key_path = directory / f"{name}.pem", directory / f"{name}.key"
    for p in (cert_path, key_path):
        if p.exists():
            raise CertError(f"{p} exists: remove it first to issue {name} again")
    now = now or dt.datetime.now(dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    alt = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            # Every session both dials and may listen (peers, the router's own links).
            .add_extension(x509.ExtendedKeyUsage([EKU.CLIENT_AUTH, EKU.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_key(key_path, key)
    _write_cert(cert_path, cert)
    return Issued(name, cert_path, key_path, common_name)


def scenario_cameras(scenario: str | None) -> list[str] | None:
    """The camera names of a scenario (by name or path) with several, else None."""
    if scenario is None:
        return None
    from skyherd.sim.scenario import camera_specs, load

    names = [c.name for c in camera_specs(load(scenario))]
    return names if len(names) > 1 else None


def identities_for(cameras: list[str] | None, services=SERVICES) -> list[str]:
    """``services``, with ``camera``, ``drone`` and ``vehicle`` as ``camera-<name>`` and so on
    for each of several ``cameras`` (each is an identity of its own)."""
    from skyherd.protocol.keys import PER_CAMERA

    names = cameras or []
    if len(names) <= 1:
        return list(services)
    out: list[str] = []
    for s in services:
        out += [f"{s}-{c}" for c in names] if s in PER_CAMERA else [s]
    return out


def init(directory: str | Path, fleet: str = "default", services=SERVICES, operators=OPERATORS, hosts=(),
         days: int = DAYS, now: dt.datetime | None = None) -> list[Issued]:
    """A new CA in ``directory`` (made 0700; it must not hold one already) and one certificate per
    service and operator. ``hosts``: names and addresses the router is reached at."""
    x509, hashes, _, ec, _, NameOID = _crypto()
    d = Path(directory)
    if (d / "ca.pem").exists() or (d / "ca.key").exists():
        raise CertError(f"{d} already holds a CA: use `skyherd certs add NAME --dir {d}`, or another directory")
    names = list(dict.fromkeys([*services, *operators]))
    for n in names:
        _check_name(n)
    d.mkdir(parents=True, exist_ok=True)
    d.chmod(0o700)
    now = now or dt.datetime.now(dt.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"skyherd {fleet} CA")])
    ca = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write_key(d / "ca.key", ca_key)
    _write_cert(d / "ca.pem", ca)
    return [_issue(d, n, identity(n, fleet), ca, ca_key, hosts if n == "router" else (), days, now) for n in names]


def add(directory: str | Path, name: str, fleet: str = "default", hosts=(), days: int = DAYS,
        now: dt.datetime | None = None) -> Issued:
    """One more certificate, signed by the CA in ``directory``."""
    d = Path(directory)
    ca, ca_key = _load_ca(d)
    return _issue(d, name, identity(name, fleet), ca, ca_key, hosts, days, now)


def client_file(name: str, directory: str | Path, endpoint: str) -> str:
    """A Zenoh client config for identity ``name``: mutual TLS with its certificate (in
    ``directory``) to the router at ``endpoint``."""
    from skyherd.services.runtime import tls_client_json

    _check_name(name)
    d = Path(directory)
    return tls_client_json(endpoint, d / "ca.pem", d / f"{name}.pem", d / f"{name}.key")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd certs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="certs_command", required=True, metavar="ACTION")
    p = sub.add_parser("init", help="a new CA and a certificate per service and operator")
    p.add_argument("dir", help="directory to create them in (made 0700)")
    p.add_argument("--fleet", default="default", help="fleet name, part of every common name (default default)")
    p.add_argument("--services", default=",".join(SERVICES), help=f"comma-separated (default {','.join(SERVICES)})")
    p.add_argument("--operators", default=",".join(OPERATORS), help="comma-separated (default operator)")
    p.add_argument("--scenario", default=None,
                   help="with several cameras: camera, drone and vehicle become camera-<name>, ... for each")
    p.add_argument("--host", action="append", default=[], metavar="NAME|ADDRESS",
                   help="a name or address clients reach the router at (repeatable; localhost is always in)")
    p.add_argument("--days", type=int, default=DAYS, help=f"validity (default {DAYS})")
    p = sub.add_parser("add", help="one more certificate from the CA in --dir")
    p.add_argument("name", help="the identity: a service or an operator")
    p.add_argument("--dir", required=True, help="the directory `certs init` made")
    p.add_argument("--fleet", default="default", help="fleet name (default default)")
    p.add_argument("--host", action="append", default=[], metavar="NAME|ADDRESS",
                   help="a name or address this identity listens at (repeatable)")
    p.add_argument("--days", type=int, default=DAYS, help=f"validity (default {DAYS})")
    p = sub.add_parser("router-config", help="print a router config: mutual TLS, default-deny ACL for one fleet")
    p.add_argument("--dir", default="/etc/skyherd/tls", help="where the router finds ca.pem, router.pem, router.key")
    p.add_argument("--fleet", default="default", help="fleet name (default default)")
    p.add_argument("--listen", default="tls/0.0.0.0:7447", help="endpoint (default tls/0.0.0.0:7447)")
    p.add_argument("--operators", default=",".join(OPERATORS), help="comma-separated operator identities")
    p.add_argument("--scenario", default=None, help="with several cameras: grants for camera-<name>, ... too")
    p = sub.add_parser("client-config", help="print a service's client config: its certificate, the router over TLS")
    p.add_argument("name", help="the identity (its NAME.pem and NAME.key in --dir)")
    p.add_argument("--dir", default="/etc/skyherd/tls", help="where ca.pem and the identity's pair are")
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="the router, e.g. tls/10.0.0.1:7447")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    try:
        if args.certs_command == "client-config":
            print(client_file(args.name, args.dir, args.connect), end="")
            return 0
        if args.certs_command == "router-config":
            from .acl import router_file

            print(router_file(args.fleet, args.dir, args.listen, services=identities_for(scenario_cameras(args.scenario)),
                              operators=[x for x in args.operators.split(",") if x]), end="")
            return 0
        if args.certs_command == "init":
            split = lambda s: [x for x in s.split(",") if x]  # noqa: E731
            services = identities_for(scenario_cameras(args.scenario), split(args.services))
            issued = init(args.dir, args.fleet, services, split(args.operators), args.host, args.days)
            print(f"{args.dir}/ca.pem  CA of fleet {args.fleet}")
        else:
            issued = [add(args.dir, args.name, args.fleet, args.host, args.days)]
    except CertError as exc:
        print(f"skyherd certs: {exc}", file=sys.stderr)
        return 2
    for i in issued:
        print(f"{i.cert}  {i.common_name}  (key {i.key.name}, 0600)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
