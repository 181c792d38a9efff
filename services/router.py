"""``skyherd router``: the embedded Zenoh router, a Python session in router mode.

One machine then needs nothing beyond pip: every service connects to it as a client. Listens on
``tcp/127.0.0.1:7447`` by default, multicast scouting off. On several hosts, point the services
at real routers instead (``deploy/zenoh-router.json5``).
"""

from __future__ import annotations

import argparse
import sys
import threading

from skyherd.protocol.keys import Keys

from .runtime import DEFAULT_ROUTER, Runtime, add_common_args, log, serve, setup_logging, zenoh_config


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
    if not args.listen:
        args.listen = [DEFAULT_ROUTER]
    conf = zenoh_config(args)
    from .telemetry import Telemetry

    return serve(lambda stop: run_router(conf, Keys(args.fleet), stop, Telemetry.from_args("router", args)))


if __name__ == "__main__":
    sys.exit(main())
