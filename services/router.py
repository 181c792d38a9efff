"""``skyherd router``: the embedded Zenoh router, a Python session in router mode.

One machine then needs nothing beyond pip: every service connects to it as a client. Listens on
``tcp/127.0.0.1:7447`` unless ``--listen`` or the ``--config`` file says where, multicast scouting
off. On several hosts, point the services
at real routers instead (``deploy/zenoh-router.json5``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading

import zenoh

from skyherd.protocol.keys import Keys

from .runtime import DEFAULT_ROUTER, ROUTER_LIMITS, Runtime, add_common_args, log, serve, setup_logging, zenoh_config


def run_router(conf, keys: Keys, stop: threading.Event, telemetry=None) -> None:
    with Runtime("router", keys, conf, telemetry=telemetry):
        log.info("router: up")
        stop.wait()


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="skyherd router", description=__doc__.splitlines()[0])
    add_common_args(parser, scenario=False)
    parser.set_defaults(mode="router")
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    setup_logging(args.log_level)
    args.mode = "router"
    conf = zenoh_config(args)
    default = zenoh.Config()
    if not args.listen and conf.get_json("listen/endpoints") == default.get_json("listen/endpoints"):
        # Only when neither flag nor file says where: the file's endpoints (TLS, say) used to be
        # replaced by this plain-TCP default, so the documented mTLS router took anyone.
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_ROUTER]))
    for key, value in ROUTER_LIMITS.items():  # unless the file sets its own
        if conf.get_json(key) == default.get_json(key):
            conf.insert_json5(key, json.dumps(value))
    where = json.loads(conf.get_json("listen/endpoints"))
    log.info("router: listening on %s", ", ".join(where.get("router", []) if isinstance(where, dict) else where))
    from .telemetry import Telemetry

    return serve(lambda stop: run_router(conf, Keys(args.fleet), stop, Telemetry.from_args("router", args)))


if __name__ == "__main__":
    sys.exit(main())
