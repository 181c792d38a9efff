"""Run inside a test's network namespace: watch a site's fleet through its router with an
operator's certificate and print one JSON line per second (formation error, robots' top speed,
the bridge's watchdog stops, services seen). Stops on stdin EOF or after --seconds."""

import argparse
import json
import time

import zenoh

from skyherd.deploy.site import load
from skyherd.deploy.monitor import observe
from skyherd.sim.scenario import World, load as load_scenario

p = argparse.ArgumentParser()
p.add_argument("site")
p.add_argument("--seconds", type=float, default=120.0)
a = p.parse_args()
site = load(a.site)
world = World.from_scenario(load_scenario(site.scenario))
rt, mon = observe(site.endpoint, site.fleet, world.target_shape_m,
                  conf=zenoh.Config.from_json5(site.client_json5("operator")))
end = time.monotonic() + a.seconds
while time.monotonic() < end:
    time.sleep(0.25)
    o = mon.obs
    bridge = o.health.get("bridge")
    print(json.dumps({
        "t": time.monotonic(),
        "error": o.error[-1] if o.error else None,
        "speed": max(map(abs, o.last_truth.v)) if o.last_truth is not None else None,
        "watchdog_stops": bridge.counters.get("watchdog_stops", 0) if bridge else None,
        "firmware_stops": o.health["fleet"].counters.get("firmware_stops", 0) if "fleet" in o.health else None,
        "services": sorted(o.health),
        # reports of the last 2 s only: who is heard now, not who was once
        "fresh": sorted(n for n, h in o.health.items() if time.time_ns() - h.stamp_ns < 2e9),
        "truths": len(o.sim_t), "acks": len(o.ack_seqs),
    }), flush=True)
rt.close()
