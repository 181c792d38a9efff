"""The shipped deployment files load and do what they say."""

import json
import time
from importlib import resources

import zenoh

from skyherd.services.launcher import free_port
from skyherd.services.runtime import client_config


def test_router_acl_blocks_robot_commands_from_observers():
    """deploy/zenoh-router.json5's rule, with the loopback interface standing in for the
    observers' certificates (TLS identities need certificates a test cannot mint)."""
    conf = zenoh.Config.from_file(str(resources.files("skyherd.deploy") / "zenoh-router.json5"))
    port = free_port()
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("transport/link/tls", "{}")
    conf.insert_json5("access_control/subjects", json.dumps([{"id": "observers", "interfaces": ["lo"]}]))
    got = []
    with zenoh.open(conf), zenoh.open(client_config(f"tcp/127.0.0.1:{port}")) as sink, \
            zenoh.open(client_config(f"tcp/127.0.0.1:{port}")) as source:
        sink.declare_subscriber("skyherd/**", lambda s: got.append(str(s.key_expr)))
        time.sleep(0.5)
        for key in ("skyherd/f/controller/commands", "skyherd/f/robot/3/cmd", "skyherd/f/camera/detections"):
            source.put(key, b"x")
        time.sleep(0.5)
    assert got == ["skyherd/f/camera/detections"]


def test_supervisor_templates_are_packaged():
    deploy = resources.files("skyherd.deploy")
    assert "{programs}" in (deploy / "supervisord.conf.in").read_text()
    assert "autorestart=true" in (deploy / "program.conf.in").read_text()
    assert "killasgroup=true" in (deploy / "program.conf.in").read_text()
