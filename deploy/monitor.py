"""An observer of a running stack: ground truth, bridge acks and service health, turned into
the figures ``skyherd run`` reports (formation error, convergence, distances, latency, drops).

Reads only what telemetry may read; commands nothing.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from skyherd.protocol.keys import Keys, camera_of, status_service_of
from skyherd.protocol.messages import CommandAck, DronePose, RobotStates, ServiceHealth
from skyherd.sim.kinematics import pairwise_min_distance

from skyherd.services.core.homography import rigid_alignment_rms
from skyherd.services.runtime import Runtime
from skyherd.services.simulation import converged_time


@dataclass
class Observations:
    sim_t: list[float] = field(default_factory=list)
    error: list[float] = field(default_factory=list)
    min_distance: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    ack_seqs: list[int] = field(default_factory=list)
    drone_errors: list[float] = field(default_factory=list)  # |reported - setpoint| while on mission
    last_drone: DronePose | None = None
    drones: dict[str, DronePose] = field(default_factory=dict)  # several cameras: each drone's last pose
    drone_transit_s: float = 0.0  # time the drone reported flying to its trajectory
    health: dict[str, ServiceHealth] = field(default_factory=dict)
    last_truth: RobotStates | None = None


class Monitor:
    """Subscribes on its own runtime (service name ``monitor``)."""

    def __init__(self, rt: Runtime, target_shape_m: np.ndarray):
        self.rt = rt
        self.target_shape_m = target_shape_m
        # Robots absent from the target (NaN rows) are not part of the formation error.
        finite = np.isfinite(target_shape_m).all(axis=1)
        self._rows = None if finite.all() else np.flatnonzero(finite)
        self.obs = Observations()
        self._lock = threading.Lock()
        rt.subscribe(rt.keys.truth, RobotStates, self._on_truth)
        rt.subscribe(rt.keys.acks, CommandAck, self._on_ack)
        rt.subscribe(rt.keys.status_all, ServiceHealth, self._on_health)
        rt.subscribe(rt.keys.drone_pose, DronePose, self._on_drone)
        rt.subscribe(rt.keys.drone_pose_all, DronePose, self._on_drone)

    def _on_drone(self, msg: DronePose, key: str) -> None:
        camera = camera_of(key)
        with self._lock:
            if camera is not None:
                self.obs.drones[camera] = msg
                return
            last = self.obs.last_drone
            if last is not None and last.phase == "transit" and msg.phase == "transit":
                self.obs.drone_transit_s += max(0.0, min((msg.stamp_ns - last.stamp_ns) * 1e-9, 1.0))
            self.obs.last_drone = msg
            if msg.setpoint is not None:
                self.obs.drone_errors.append(float(np.hypot(msg.x - msg.setpoint[0], msg.y - msg.setpoint[1])))

    def _on_truth(self, msg: RobotStates, _key: str) -> None:
        xy = np.column_stack([msg.x, msg.y])
        with self._lock:
            o = self.obs
            o.last_truth = msg
            o.sim_t.append(msg.sim_time_s)
            if self._rows is None:
                o.error.append(rigid_alignment_rms(xy, self.target_shape_m))
            else:
                o.error.append(rigid_alignment_rms(xy[self._rows], self.target_shape_m[self._rows]))
            o.min_distance.append(pairwise_min_distance(xy))

    def _on_ack(self, msg: CommandAck, _key: str) -> None:
        with self._lock:
            self.obs.latency_ms.append((msg.accepted_ns - msg.header.stamp_ns) * 1e-6)
            self.obs.compute_ms.append(msg.header.compute_ns * 1e-6)
            self.obs.ack_seqs.append(msg.header.seq)

    def _on_health(self, msg: ServiceHealth, key: str) -> None:
        if status_service_of(key) != msg.service:
            self.rt.reject(key, f"a health report for {msg.service!r} on another service's key", "forged_health")
            return
        with self._lock:
            self.obs.health[msg.service] = msg

    def services(self) -> dict[str, dict]:
        """Each service's latest health, as ``skyherd watch`` shows it."""
        now = time.time()
        with self._lock:
            return {name: {"state": h.state, "detail": h.detail, "uptime_s": round(h.uptime_s, 1),
                           "age_s": round(now - h.stamp_ns * 1e-9, 1)}
                    for name, h in sorted(self.obs.health.items()) if name != "monitor"}

    def wait_for(self, predicate, timeout_s: float, poll_s: float = 0.05) -> bool:
        """Poll ``predicate(observations)`` until true or ``timeout_s`` passes."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                if predicate(self.obs):
                    return True
            time.sleep(poll_s)
        with self._lock:
            return bool(predicate(self.obs))

    def report(self, tolerance_m: float, from_first_seen: bool = False) -> dict:
        """The ``skyherd run`` figures from everything observed so far. ``converged_s`` is on the
        fleet's clock, or, ``from_first_seen`` (``skyherd watch`` joining a running stack), from
        the first state this monitor saw: 0 when in formation all along."""
        with self._lock:
            o = self.obs
            err = np.asarray(o.error)
            t = np.asarray(o.sim_t)
            if from_first_seen and t.size:
                t = t - t[0]
            lat = np.asarray(o.latency_ms)
            seqs = np.asarray(sorted(set(o.ack_seqs)))
            rejected = {name: int(h.counters.get("rejected", 0) + h.counters.get("stale", 0)
                                  + h.counters.get("stale_batch", 0) + h.counters.get("unknown_id", 0)
                                  + h.counters.get("unknown_robot", 0) + h.counters.get("invalid", 0))
                        for name, h in sorted(o.health.items()) if name != "monitor"}
            frames_missing = int(seqs[-1] - seqs[0] + 1 - len(seqs)) if len(seqs) else 0
            return {
                "formation_error_m": float(err[-1]) if len(err) else None,
                "converged_s": converged_time(t, err, tolerance_m) if len(err) else None,
                "fleet_time_s": float(o.sim_t[-1]) if o.sim_t else None,
                "tolerance_m": tolerance_m,
                "min_distance_m": float(np.min(o.min_distance)) if o.min_distance else None,
                "sim_s": float(o.sim_t[-1] - o.sim_t[0]) if o.sim_t else 0.0,
                "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
                "compute_p50_ms": float(np.percentile(o.compute_ms, 50)) if o.compute_ms else None,
                "drone_tracking_error_m": (float(np.sqrt(np.mean(np.square(o.drone_errors))))
                                           if o.drone_errors else None),  # on mission: the transit apart
                "drone_transit_s": round(o.drone_transit_s, 2),
                "drone_phase": o.last_drone.phase if o.last_drone is not None else None,
                "drone_detail": o.health["drone"].detail if "drone" in o.health else None,
                **({"drones": {c: {"phase": d.phase, "x": round(d.x, 2), "y": round(d.y, 2),
                                   "height_m": round(d.height_m, 2)} for c, d in sorted(o.drones.items())}}
                   if o.drones else {}),
                "frames_commanded": len(seqs),
                "frames_missing": frames_missing,
                "rejected": rejected,
                "counters": {name: dict(h.counters) for name, h in sorted(o.health.items()) if name != "monitor"},
            }


def observe(endpoint: str, fleet: str, target_shape_m: np.ndarray,
            connect_wait_s: float | None = None, conf=None) -> tuple[Runtime, Monitor]:
    """A monitor on a fresh client session to ``endpoint`` (waiting for its router as a
    service does, or ``connect_wait_s``: 0 fails at once); ``conf``: that session's config
    instead (an operator's TLS identity, say)."""
    from skyherd.services.runtime import client_config

    kw = {} if connect_wait_s is None else {"connect_wait_s": connect_wait_s}
    rt = Runtime("monitor", Keys(fleet), conf if conf is not None else client_config(endpoint), **kw)
    return rt, Monitor(rt, target_shape_m)
