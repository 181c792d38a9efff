"""The shipped deployment files load and do what they say."""

import json
import time
from importlib import resources
from pathlib import Path

import pytest

import zenoh

from skyherd.deploy.launcher import free_port
from skyherd.services.runtime import client_config


def test_the_shipped_router_file_is_the_generated_one():
    """deploy/zenoh-router.json5 is `skyherd certs router-config` for fleet default: its ACL is the
    key table's (tests/test_acl.py drives that ACL through a real mTLS router)."""
    from skyherd.deploy.acl import router_file

    assert (resources.files("skyherd.deploy") / "zenoh-router.json5").read_text() == router_file()


def test_supervisor_templates_are_packaged():
    deploy = resources.files("skyherd.deploy")
    assert "{programs}" in (deploy / "supervisord.conf.in").read_text()
    assert "autorestart=true" in (deploy / "program.conf.in").read_text()
    assert "killasgroup=true" in (deploy / "program.conf.in").read_text()


def _router_config_with(tmp_path, certs_dir, port):
    """deploy/zenoh-router.json5 as shipped, its certificate paths and address pointed here."""
    text = (resources.files("skyherd.deploy") / "zenoh-router.json5").read_text()
    text = text.replace("/etc/skyherd/tls/", f"{certs_dir}/").replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}")
    path = tmp_path / "router.json5"
    path.write_text(text)
    return path


def _listening_ports(pid: int) -> set[int]:
    """TCP ports a process listens on, from /proc (its socket inodes against /proc/net/tcp*)."""
    import os

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                    ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def test_the_documented_tls_router_listens_on_tls_only_and_wants_a_certificate_from_its_ca(tmp_path):
    """Issue 12, S1: `skyherd router --config deploy/zenoh-router.json5`, as deploy/README says,
    listened on plain tcp/127.0.0.1:7447 (the default --listen replaced the file's TLS endpoint):
    TLS clients could not connect, and any local client without a certificate could. Real
    certificates, minted by `skyherd certs`, and a real router process; no certificate, another CA's
    and an expired one are refused."""
    import os
    import subprocess
    import sys

    import pytest

    from skyherd.deploy import certs
    from skyherd.services.runtime import tls_client_config

    good, other = tmp_path / "certs", tmp_path / "other"
    certs.init(good)  # fleet "default": the common names the shipped ACL lists
    certs.init(other)  # a CA the router does not trust
    import datetime as dt

    long_ago = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=3)
    certs.add(good, "stale", now=long_ago, days=1)  # this CA's, expired two days ago
    port = free_port()
    cfg = _router_config_with(tmp_path, good, port)
    proc = subprocess.Popen([sys.executable, "-m", "skyherd.services.cli", "router", "--config", str(cfg),
                             "--fleet", "tlstest"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        seen = ""
        deadline = time.monotonic() + 60
        while "router: up" not in seen and time.monotonic() < deadline:
            seen += proc.stdout.readline()
        assert "router: up" in seen, seen
        # Nothing of the router's listens in the clear on the old default port.
        assert 7447 not in _listening_ports(proc.pid)
        endpoint = f"tls/127.0.0.1:{port}"
        ident = lambda d, n: tls_client_config(endpoint, d / "ca.pem", d / f"{n}.pem", d / f"{n}.key")  # noqa: E731
        got = []
        with zenoh.open(ident(good, "bridge")) as sink, zenoh.open(ident(good, "camera")) as source, \
                zenoh.open(ident(good, "controller")) as controller:
            sink.declare_subscriber("skyherd/default/robot/3/cmd", lambda s: got.append(str(s.key_expr)))
            controller.declare_subscriber("skyherd/default/camera/detections", lambda s: got.append(str(s.key_expr)))
            time.sleep(0.5)
            source.put("skyherd/default/robot/3/cmd", b"x")  # only the bridge commands robots: denied
            source.put("skyherd/default/camera/detections", b"x")
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
        # Identities of its CA talk through it, and its ACL knows the camera's certificate.
        assert got == ["skyherd/default/camera/detections"]
        refused = {
            "plain tcp": client_config(f"tcp/127.0.0.1:{port}"),
            "no certificate": tls_client_config(endpoint, good / "ca.pem"),
            "another CA's certificate": tls_client_config(endpoint, good / "ca.pem", other / "camera.pem",
                                                          other / "camera.key"),
            "an expired certificate": tls_client_config(endpoint, good / "ca.pem", good / "stale.pem", good / "stale.key"),
        }
        for why, conf in refused.items():
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf).close()
                raise AssertionError(f"{why}: connected")
        assert f"listening on tls/127.0.0.1:{port}" in seen, seen  # and it says where
        assert port in _listening_ports(proc.pid)  # (the /proc look sees its sockets at all)
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_certs_init_mints_a_ca_and_one_identity_per_service_with_private_keys_kept_private(tmp_path, capsys):
    import stat

    from cryptography import x509
    from cryptography.x509.oid import NameOID

    from skyherd.deploy import certs
    from skyherd.services.cli import main

    d = tmp_path / "tls"
    assert main(["certs", "init", str(d), "--fleet", "lab", "--operators", "alice,bob", "--host", "10.0.0.7"]) == 0
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for name in (*certs.SERVICES, "alice", "bob"):
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f"{name}.lab.skyherd"
        cert.verify_directly_issued_by(ca)  # raises if not signed by this CA
    router = x509.load_pem_x509_certificate((d / "router.pem").read_bytes())
    alt = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in alt.get_values_for_type(x509.DNSName)
    assert {str(a) for a in alt.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.7"}
    # One more from the same CA; nothing is ever overwritten; a directory without a CA is said.
    assert main(["certs", "add", "carol", "--dir", str(d), "--fleet", "lab"]) == 0
    x509.load_pem_x509_certificate((d / "carol.pem").read_bytes()).verify_directly_issued_by(ca)
    capsys.readouterr()
    assert main(["certs", "add", "carol", "--dir", str(d)]) == 2
    assert main(["certs", "init", str(d)]) == 2
    assert main(["certs", "add", "dave", "--dir", str(tmp_path / "empty")]) == 2
    assert main(["certs", "add", "../evil", "--dir", str(d)]) == 2
    err = capsys.readouterr().err
    assert "carol.pem exists" in err and "already holds a CA" in err and "has no CA" in err and "bad identity" in err
    # A service's client config for a systemd unit: its own pair, the router over TLS, one Zenoh reads.
    assert main(["certs", "client-config", "camera", "--dir", str(d), "--connect", "tls/10.0.0.1:7447"]) == 0
    conf = zenoh.Config.from_json5(capsys.readouterr().out)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str(d / "camera.pem")


def test_half_open_connections_do_not_lock_new_sessions_out_of_the_router():
    """Issue 12, M10: 100 TCP connections that never finish Zenoh's handshake took every pending
    slot for 10 s each; a service starting meanwhile failed with "Unable to connect". The
    embedded router (`skyherd up`) and the shipped router file both bound it now."""
    import socket

    from skyherd.deploy.launcher import router_config

    shipped = zenoh.Config.from_file(str(resources.files("skyherd.deploy") / "zenoh-router.json5"))
    for key in ("transport/unicast/accept_timeout", "transport/unicast/accept_pending"):
        assert json.loads(shipped.get_json(key)) == json.loads(router_config("tcp/127.0.0.1:1").get_json(key))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(router_config(endpoint))
    flood = [socket.create_connection(("127.0.0.1", port)) for _ in range(150)]
    try:
        time.sleep(0.3)
        started = time.monotonic()
        with zenoh.open(client_config(endpoint)) as late:  # once: no retry to hide a lock-out
            late.put("skyherd/flood/alive", b"x")
        assert time.monotonic() - started < 2.0
    finally:
        for s in flood:
            s.close()
        router.close()


def test_a_site_places_each_cameras_services_by_name(tmp_path):
    from skyherd.deploy.site import SiteError, load as load_site

    def site(*hosts: str) -> Path:
        path = tmp_path / "site.toml"
        body = "\n".join(f'[hosts.h{i}]\naddress = "10.0.0.{i + 1}"\nservices = {h}\n' for i, h in enumerate(hosts))
        path.write_text(f'fleet = "lab"\nscenario = "wide40"\ncerts = "tls"\n{body}')
        return path

    ground = '["router", "controller", "bridge", "fleet"]'
    s = load_site(site(ground, '["vehicle-west", "drone-west", "camera-west"]',
                       '["vehicle-east", "drone-east", "camera-east"]'))
    assert s.cameras == ("west", "east")
    assert s.local_services("h1") == ("vehicle-west", "drone-west", "camera-west", "health-watch")
    # The router's ACL knows every camera's identities.
    assert '"service-camera-east"' in s.router_json5() and '"service-camera"' not in s.router_json5()
    with pytest.raises(SiteError, match=r"'camera'.*cameras west, east.*camera-west, camera-east"):
        load_site(site('["router", "controller", "bridge", "fleet", "camera"]'))
    with pytest.raises(SiteError, match="no host runs camera-east"):
        load_site(site(ground, '["camera-west"]'))
    with pytest.raises(SiteError, match="vehicle-east must run on drone-east's host"):
        load_site(site(ground, '["camera-west", "camera-east", "vehicle-east"]', '["drone-east"]'))


def test_certs_for_several_cameras(tmp_path):
    from skyherd.deploy.certs import main as certs_main

    assert certs_main(["init", str(tmp_path / "tls"), "--fleet", "lab", "--scenario", "relay"]) == 0
    made = sorted(p.name for p in (tmp_path / "tls").glob("*.pem"))
    assert {"camera-left.pem", "drone-middle.pem", "vehicle-right.pem", "controller.pem"} <= set(made)
    assert "camera.pem" not in made
