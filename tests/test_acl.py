"""Issue 12: the router's access control, default deny, generated from the key table
(``deploy/acl.py``), against a real Zenoh router over mutual TLS with certificates minted here:
every identity does what it needs, and every other (identity, key) pair is tried and dropped."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from skyherd.deploy import acl, certs
from skyherd.protocol.keys import Keys
from skyherd.deploy.launcher import free_port
from skyherd.services.runtime import tls_client_config

FLEET = "acl"
K = Keys(FLEET)
SERVICES = certs.SERVICES


def _every_key() -> list[str]:
    """Every concrete key a client could put on in this fleet (and one of another fleet's)."""
    keys = [K.detections, K.commands, K.robot_cmd(0), K.robot_cmd(17), K.acks, K.drone_pose, K.truth,
            K.controller_telemetry, K.camera_image, K.target_set]
    for src in (*SERVICES, "operator"):
        keys += [K.estop(src), K.estop(src, engage=False), K.status(src)]
    keys += [K.status("monitor"), Keys("other").commands, Keys("other").estop("operator", engage=False)]
    return list(dict.fromkeys(keys))


def _allowed(name: str, operator: bool, key: str) -> bool:
    g = acl.grants(name, K, operator)
    return any(zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)) for pattern in g.put)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    d = tmp_path_factory.mktemp("acl")
    certs.init(d / "certs", fleet=FLEET, operators=("operator",))
    certs.init(d / "other-ca", fleet=FLEET)
    certs.add(d / "certs", "stranger", fleet="other")  # this CA, a name this fleet's ACL does not know
    port = free_port()
    conf = zenoh.Config.from_json5(acl.router_file(FLEET, str(d / "certs"), f"tls/127.0.0.1:{port}"))
    session = zenoh.open(conf)
    sessions = []

    def connect(name: str, directory=None):
        directory = directory or d / "certs"
        s = zenoh.open(tls_client_config(f"tls/127.0.0.1:{port}", d / "certs" / "ca.pem",
                                         directory / f"{name}.pem", directory / f"{name}.key"))
        sessions.append(s)
        return s

    yield connect, d
    for s in sessions:
        s.close()
    session.close()


def _collect(session, expr: str, payload: bool = False) -> list:
    got: list = []
    session.declare_subscriber(expr, lambda s: got.append(tuple(json.loads(s.payload.to_bytes())) if payload
                                                          else str(s.key_expr)))
    return got


def _settle(got: list, n: int, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)  # and nothing more


def test_every_identity_puts_what_it_needs_and_nothing_else_gets_through(router):
    connect, _ = router
    watcher = connect("operator")  # hears everything of its fleet (puts of its own session never go
    heard = _collect(watcher, f"{K.base}/**", payload=True)  # through the router: another session puts)
    other_fleet = _collect(watcher, "skyherd/other/**")
    time.sleep(0.5)
    expected = []
    every = _every_key()
    for name, operator in [(n, False) for n in SERVICES] + [("operator", True)]:
        s = connect(name)
        time.sleep(0.2)
        for key in every:
            s.put(key, json.dumps([name, key]).encode())
            if _allowed(name, operator, key) and key.startswith(K.base + "/"):
                expected.append((name, key))
    _settle(heard, len(expected))
    assert sorted(heard) == sorted(expected)  # exactly the granted puts, from the right identities
    assert other_fleet == []  # and no identity of this fleet reaches another fleet's keys
    # Spot checks of what the table means, so a change to it is a change to these lines too.
    for name, key in [("camera", K.commands), ("camera", K.robot_cmd(0)), ("controller", K.robot_cmd(0)),
                      ("camera", K.estop("operator", engage=False)), ("drone", K.estop("operator", engage=False)),
                      ("camera", K.target_set), ("fleet", K.detections), ("recorder", K.status("bridge")),
                      ("camera", K.estop("camera", engage=False))]:
        assert not _allowed(name, False, key), (name, key)
    for name, key in [("controller", K.commands), ("bridge", K.robot_cmd(17)), ("camera", K.estop("camera")),
                      ("drone", K.estop("drone", engage=False)), ("fleet", K.truth)]:
        assert _allowed(name, False, key), (name, key)
    assert _allowed("operator", True, K.estop("drone", engage=False))


def test_wildcard_and_sub_chunk_tricks_and_foreign_certificates_get_nothing_through(router):
    connect, d = router
    bridge = connect("bridge")
    got = _collect(bridge, K.commands)
    estops = _collect(bridge, K.estop_all)
    camera = connect("camera")
    time.sleep(0.5)
    for key in (f"{K.base}/**", f"{K.base}/controller/command$*", f"{K.base}/*/commands", "skyherd/*/controller/commands",
                f"{K.base}/bridge/estop/operator/*", f"{K.base}/bridge/estop/*/release", "**"):
        camera.put(key, b"{}")
    camera.put(K.commands, b"{}")  # and the plain key
    stranger = connect("stranger")
    for key in (K.commands, K.estop("operator", engage=False), K.estop("stranger")):
        stranger.put(key, b"{}")
    time.sleep(0.8)
    assert got == [] and estops == []
    # A certificate from another CA is refused at the handshake.
    with pytest.raises(zenoh.ZError):
        connect("controller", d / "other-ca")


def test_subscribers_receive_only_their_granted_keys_whatever_they_declare(router):
    connect, _ = router
    camera = connect("camera")
    snooped = _collect(camera, f"{K.base}/**")  # more than it was granted: refused at the router...
    truth = _collect(camera, K.truth)  # ...while its own is granted (and delivered to both, in the session)
    controller, fleet, drone = connect("controller"), connect("fleet"), connect("drone")
    time.sleep(0.5)
    controller.put(K.commands, b"{}")
    fleet.put(K.truth, b"{}")
    drone.put(K.drone_pose, b"{}")
    _settle(truth, 1)
    assert snooped == [K.truth] and truth == [K.truth]  # no commands, no pose it did not declare itself


def test_the_controller_answers_target_queries_and_operators_see_every_service_alive(router):
    connect, _ = router
    controller = connect("controller")
    controller.declare_queryable(K.target, lambda q: q.reply(K.target, b"target"))
    tokens = [controller.liveliness().declare_token(K.liveliness("controller"))]
    bridge = connect("bridge")
    tokens.append(bridge.liveliness().declare_token(K.liveliness("bridge")))
    tokens.append(bridge.liveliness().declare_token(K.liveliness("controller")))  # not its own: refused
    op = connect("operator")
    time.sleep(0.5)
    answers = [r.ok.payload.to_bytes() for r in op.get(K.target, timeout=3.0) if r.ok is not None]
    assert answers == [b"target"]
    camera = connect("camera")
    assert [r for r in camera.get(K.target, timeout=1.0) if r.ok is not None] == []  # not granted
    alive = sorted(str(r.ok.key_expr) for r in op.liveliness().get(K.liveliness_all, timeout=3.0) if r.ok is not None)
    assert alive == sorted({K.liveliness("controller"), K.liveliness("bridge")})
    assert alive.count(K.liveliness("controller")) == 1


def test_the_live_stack_converges_over_mutual_tls_under_the_default_deny_acl(tmp_path):
    """Every service of the live stack on its own certificate, through a router whose ACL lets
    each do exactly what the table says: if a service needed a key the table forgets, the
    formation would not be reached. An operator watches; nothing is rejected anywhere."""
    from skyherd.deploy.launcher import ThreadStack
    from skyherd.deploy.monitor import observe
    from skyherd.sim.scenario import load

    d = tmp_path / "certs"
    certs.init(d, fleet="tlsstack")
    stack = ThreadStack(load("fig5"), fleet="tlsstack", speed=4.0, tls_dir=str(d)).start()
    rt, mon = observe(stack.endpoint, stack.fleet, stack.world.target_shape_m,
                      conf=stack.session_config("monitor", identity="operator"))
    try:
        tol = stack.scenario.metrics.tolerance_m
        assert stack.endpoint.startswith("tls/")
        assert mon.wait_for(lambda o: o.error and o.error[-1] < tol and o.sim_t[-1] > 10, timeout_s=40)
        assert mon.wait_for(lambda o: {"controller", "bridge", "camera", "fleet"} <= set(o.health), timeout_s=5)
        for name in ("controller", "bridge", "camera", "fleet"):
            counters = stack.running[name].runtime.counters
            assert counters["rejected"] == 0 and counters["errors"] == 0, (name, dict(counters))
    finally:
        rt.close()
        stack.close()
