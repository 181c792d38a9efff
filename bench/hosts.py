"""``skyherd bench hosts``: frame -> bridge latency across three network-namespace hosts over mutual
TLS, against the same run's single-host stack on loopback TCP (issue 12; target <= 1.5x).

The site puts the router and the controller on ``ground``, the camera on ``companion`` and the
bridge and the simulated robots on ``robots`` (:mod:`skyherd.deploy.netns`, root only): every
frame crosses two veth links and two TLS sessions each way through the router, where the
baseline's processes meet at one router on 127.0.0.1 in plain TCP. Latency is the bridge's
acceptance of a batch less its frame's stamp (``CommandAck``), as ``bench latency`` measures it;
all namespaces share the machine's clock. Figures go to the README with the command.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PLACE = {"ground": ["router", "controller"], "companion": ["camera"], "robots": ["bridge", "fleet"]}


def _measure(mon, seconds: float) -> dict:
    """Latency of the acks seen over ``seconds`` once the stack is warm."""
    mon.wait_for(lambda o: len(o.latency_ms) > 5, 60.0)
    with mon._lock:
        mon.obs.latency_ms.clear()
        mon.obs.ack_seqs.clear()
    time.sleep(seconds)
    with mon._lock:
        lat = list(mon.obs.latency_ms)
    if not lat:
        raise RuntimeError("no command batch was acknowledged while measuring")
    return {"p50_ms": round(float(np.percentile(lat, 50)), 3), "p99_ms": round(float(np.percentile(lat, 99)), 3),
            "batches": len(lat)}


def observe_site(site_file: str, seconds: float) -> dict:
    """Inside the ground namespace: watch the site with an operator's certificate."""
    import zenoh

    from skyherd.deploy.site import load
    from skyherd.sim.scenario import World, load as load_scenario

    from skyherd.deploy.monitor import observe

    site = load(site_file)
    world = World.from_scenario(load_scenario(site.scenario))
    rt, mon = observe(site.endpoint, site.fleet, world.target_shape_m,
                      conf=zenoh.Config.from_json5(site.client_json5("operator")))
    try:
        return _measure(mon, seconds)
    finally:
        rt.close()


def bench_hosts(seconds: float = 10.0, progress: bool = False) -> dict:
    from skyherd.deploy.netns import Net, can_make_namespaces
    from skyherd.sim.scenario import World, load

    from skyherd.deploy.launcher import ProcessStack
    from skyherd.deploy.monitor import observe

    why = can_make_namespaces()
    if why:
        raise SystemExit(f"skyherd bench hosts: {why}")
    say = (lambda m: print(f"bench hosts: {m}", file=sys.stderr, flush=True)) if progress else (lambda m: None)
    world = World.from_scenario(load("fig5"))
    say("one host, loopback TCP ...")
    with ProcessStack("fig5", fleet="benchlo") as stack:
        rt, mon = observe(stack.endpoint, stack.fleet, world.target_shape_m)
        try:
            loopback = _measure(mon, seconds)
        finally:
            rt.close()
    net = Net()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        try:
            say("three namespace hosts, mutual TLS ...")
            net.up()
            site = net.write_site(tmp, "benchhosts", PLACE)
            net.up_site(site, tmp)
            r = net.run("ground", sys.executable, "-m", "skyherd.bench.hosts", "--observe", str(site),
                        "--seconds", str(seconds), timeout=seconds + 120)
            if r.returncode:
                raise RuntimeError(f"the observer failed: {r.stderr.strip()[-500:]}")
            across = json.loads(r.stdout)
        finally:
            net.down_site(tmp)
            net.down()
    return {"loopback_tcp": loopback, "hosts_mtls": across,
            "ratio_p50": round(across["p50_ms"] / loopback["p50_ms"], 3),
            "ratio_p99": round(across["p99_ms"] / loopback["p99_ms"], 3)}


def format_table(r: dict) -> str:
    lo, hs = r["loopback_tcp"], r["hosts_mtls"]
    return "\n".join([
        "| stack | frame -> bridge p50 (ms) | p99 (ms) | batches |",
        "|---|---|---|---|",
        f"| one host, loopback TCP | {lo['p50_ms']:.2f} | {lo['p99_ms']:.2f} | {lo['batches']} |",
        f"| three namespace hosts, mutual TLS | {hs['p50_ms']:.2f} | {hs['p99_ms']:.2f} | {hs['batches']} |",
        f"| ratio | {r['ratio_p50']:.2f}x | {r['ratio_p99']:.2f}x | |",
    ])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m skyherd.bench.hosts")
    p.add_argument("--observe", metavar="SITE", help="(inside the ground namespace) measure and print JSON")
    p.add_argument("--seconds", type=float, default=10.0)
    a = p.parse_args(argv)
    if a.observe:
        print(json.dumps(observe_site(a.observe, a.seconds)))
        return 0
    print(format_table(bench_hosts(a.seconds, progress=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
