"""The router's access control, default deny: each identity may use exactly the keys it needs.

Generated, not written by hand: every key comes from :class:`skyherd.protocol.keys.Keys`, so a
service that starts using a key has to say so here, and the test that drives every identity
through a real mTLS router with this ACL (``tests/test_deploy.py``) fails until it does.

Who may do what, per fleet (``s`` = ``skyherd/<fleet>/``):

================  ==================================================  =======================================
identity          puts                                                subscribes
================  ==================================================  =======================================
controller        ``controller/commands``, ``controller/telemetry``   ``camera/detections``,
                                                                      ``camera/*/detections``, ``bridge/ack``,
                  (and answers ``controller/target`` queries)         ``controller/target/set``
bridge            ``robot/*/cmd``, ``bridge/ack``                     ``controller/commands``, ``bridge/estop/*/*``
fleet             ``sim/truth``                                       ``robot/*/cmd``
ros2              --                                                  ``robot/*/cmd``
camera            ``camera/detections``, ``camera/image``             ``sim/truth``, ``drone/pose``
camera-<c>        ``camera/<c>/detections``, ``camera/<c>/image``     ``sim/truth``, ``drone/<c>/pose``
drone             ``drone/pose``, ``bridge/estop/drone/*``            ``camera/detections``,
                                                                      ``camera/*/detections`` (keep_in_view)
drone-<c>         ``drone/<c>/pose``                                  the same
recorder          --                                                  ``controller/*``, ``camera/**``,
                                                                      ``bridge/ack``, ``status/*``, ``sim/truth``,
                                                                      ``drone/pose``, ``drone/*/pose``
operator          ``bridge/estop/*/*`` (engage and release any stop),  everything of its fleet (read-only tools:
                  ``controller/target/set``                            ``status``, ``watch``, ``target snapshot``)
================  ==================================================  =======================================

Every identity also puts its own ``status/<name>`` and declares its own ``alive/<name>`` token,
and may engage (never release) an e-stop in its own name, ``bridge/estop/<name>/engage``: any
service that sees danger can stop the robots. Releasing is for operators; the one exception is
the drone adapter's own hold (``bridge/estop/drone/release``), which it engages when it loses its
vehicle and lifts when the vehicle is back -- an operator's stop it cannot touch. Operators'
tools run under their own service names (``monitor``, ``target-snapshot``, ``health-watch``).

Nothing else passes: a put the rules do not name is dropped at the router (ingress), and a
subscriber only ever receives keys it was granted (egress), whatever expression it declared.
Fleets are apart because every rule is rooted at one fleet's ``skyherd/<fleet>/``. Wildcard puts
(``s/**``, ``.../command$*``) match no rule's concrete key as an inclusion and are refused by
the services themselves too (:meth:`skyherd.services.runtime.Runtime.subscribe`).
"""

from __future__ import annotations

from dataclasses import dataclass

from skyherd.protocol.keys import Keys, service_role

from .certs import OPERATORS, identity

OPERATOR_TOOLS: tuple[str, ...] = ("monitor", "target-snapshot", "health-watch")


@dataclass(frozen=True)
class Grants:
    """What one identity may do: keys it puts, keys it receives, queryables it answers and keys
    it queries, liveliness tokens it declares and whether it watches liveliness."""

    put: tuple[str, ...] = ()
    sub: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()
    alive: tuple[str, ...] = ()
    watch_alive: bool = False


def grants(name: str, keys: Keys, operator: bool = False) -> Grants:
    """The grants of the service (or, ``operator``, the operator) called ``name``."""
    k = keys
    own = (k.status(name), k.estop(name))
    role, camera = service_role(name)
    if camera is not None:  # one of several cameras: the camera's grants, on that camera's own keys
        # (no e-stop release: one of several drones holds no robot, its camera only goes silent)
        g = grants(role, keys.for_camera(camera))
        mine = tuple(x for x in g.put[2:] if "/bridge/estop/" not in x)
        return Grants(put=(*own, *mine), sub=g.sub, alive=(k.liveliness(name),))
    if operator:
        tools = tuple(k.status(t) for t in OPERATOR_TOOLS)
        return Grants(put=(*own, *tools, f"{k.base}/bridge/estop/*/*", k.target_set),
                      sub=(f"{k.base}/**",), ask=(k.target, f"{k.base}/**"),
                      alive=(k.liveliness(name), *(k.liveliness(t) for t in OPERATOR_TOOLS)), watch_alive=True)
    table = {
        "controller": Grants(put=(k.commands, k.controller_telemetry),
                             sub=(k.detections, k.detections_all, k.acks, k.target_set), serve=(k.target,)),
        "bridge": Grants(put=(k.robot_cmd_all, k.acks), sub=(k.commands, k.estop_all)),
        "fleet": Grants(put=(k.truth,), sub=(k.robot_cmd_all,)),
        "ros2": Grants(sub=(k.robot_cmd_all,)),
        "camera": Grants(put=(k.detections, k.camera_image), sub=(k.truth, k.drone_pose)),
        # (it reads the detections for keep_in_view: which robots it answers for, which tie the views)
        "drone": Grants(put=(k.drone_pose, k.estop("drone", engage=False)), sub=(k.detections, k.detections_all)),
        "recorder": Grants(sub=(f"{k.base}/controller/*", f"{k.base}/camera/**", k.acks, k.status_all, k.truth,
                                k.drone_pose, k.drone_pose_all)),
        "health-watch": Grants(sub=(k.status_all,)),
        "router": Grants(),
        "vehicle": Grants(),
    }
    g = table.get(name, Grants())
    return Grants(put=(*own, *g.put), sub=g.sub, serve=g.serve, ask=g.ask, alive=(k.liveliness(name),))


def access_control(fleet: str = "default", services=None, operators=OPERATORS) -> dict:
    """The ``access_control`` section of a router's config for one fleet, default deny."""
    from .certs import SERVICES

    keys = Keys(fleet)
    rules, subjects, policies = [], [], []
    everyone = [(n, False) for n in (SERVICES if services is None else services)] + [(n, True) for n in operators]
    for name, operator in everyone:
        g = grants(name, keys, operator)
        sid = f"{'operator' if operator else 'service'}-{name}"
        subjects.append({"id": sid, "cert_common_names": [identity(name, fleet)]})
        mine = []

        def rule(suffix: str, flows: list[str], messages: list[str], key_exprs) -> None:
            if key_exprs:
                rid = f"{sid}-{suffix}"
                rules.append({"id": rid, "permission": "allow", "flows": flows, "messages": messages,
                              "key_exprs": list(key_exprs)})
                mine.append(rid)

        rule("put", ["ingress"], ["put"], g.put)
        # A declared publisher sends only while it knows of a matching subscriber, so the router
        # must tell it of theirs -- including wide ones (an operator's ``s/**``, the recorder's
        # ``status/*``) that no single key it may put includes. Declarations carry key
        # expressions, not data: every identity is told of its fleet's.
        rule("matching", ["egress"], ["declare_subscriber", "declare_queryable"], [f"{keys.base}/**"])
        rule("sub", ["ingress"], ["declare_subscriber"], g.sub)
        rule("receive", ["egress"], ["put"], g.sub)
        rule("serve", ["ingress"], ["declare_queryable", "reply"], g.serve)
        rule("asked", ["egress"], ["query"], g.serve)
        rule("ask", ["ingress"], ["query"], g.ask)
        rule("answer", ["egress"], ["reply"], g.ask)
        rule("alive", ["ingress"], ["liveliness_token"], g.alive)
        if g.watch_alive:
            rule("watch", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"],
                 [keys.liveliness_all])
            rule("seen", ["egress"], ["liveliness_token", "reply"], [keys.liveliness_all])
        policies.append({"rules": mine, "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_file(fleet: str = "default", certs_dir: str = "/etc/skyherd/tls", listen: str = "tls/0.0.0.0:7447",
                services=None, operators=OPERATORS) -> str:
    """A whole router config (JSON, which JSON5 reads): mutual TLS with ``certs_dir``'s CA and the
    router's certificate, multicast scouting off, bounded pending handshakes, this ACL."""
    import json

    from skyherd.services.runtime import ROUTER_LIMITS

    unicast = {key.rsplit("/", 1)[1]: value for key, value in ROUTER_LIMITS.items()}
    conf = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "unicast": unicast,
            "link": {"tls": {"root_ca_certificate": f"{certs_dir}/ca.pem",
                             "listen_certificate": f"{certs_dir}/router.pem",
                             "listen_private_key": f"{certs_dir}/router.key",
                             "enable_mtls": True}},
        },
        "access_control": access_control(fleet, services, operators),
    }
    header = (f"// Zenoh router for skyherd fleet {fleet!r} on several hosts, generated by\n"
              f"//   skyherd certs router-config --fleet {fleet} --dir {certs_dir} --listen {listen}\n"
              "// Start it with `skyherd router --config FILE` (or zenohd -c FILE); services connect with\n"
              "// --connect tls/ROUTER:7447 and their own certificate (deploy/README.md). Default deny: see\n"
              "// skyherd/deploy/acl.py for who may put and receive what.\n")
    return header + json.dumps(conf, indent=2) + "\n"
