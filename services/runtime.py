"""The small runtime every skyherd service shares.

* the common flags (``--mode --connect --listen --config --cfg``, ``--fleet``, ``--scenario``)
  and the ``zenoh.Config`` they make;
* :class:`Runtime`: one Zenoh session per service, typed publishers, subscribers that decode or
  count-and-drop (logged once per burst with the key and the reason), a liveliness token, and a
  1 Hz :class:`~skyherd.protocol.messages.ServiceHealth` with message rates and counters;
* :func:`serve`: run a service's loop in the foreground until SIGTERM/SIGINT.

A service is a class with ``name`` and ``run(stop: threading.Event)``; it can run as its own
process (``skyherd <service>``) or as a thread beside the others (the integration tests).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import re
import signal
import threading
import time
from collections import Counter, deque
from typing import Callable

import zenoh

from skyherd.protocol.keys import Keys
from skyherd.protocol.messages import Codec, DecodeError, ServiceHealth

DEFAULT_ROUTER: str = "tcp/127.0.0.1:7447"
HEALTH_PERIOD_S: float = 1.0
BURST_QUIET_S: float = 5.0  # a reject after this much quiet starts a new burst (and is logged)

log = logging.getLogger("skyherd")


def add_common_args(parser: argparse.ArgumentParser, scenario: bool = True, telemetry: bool = True) -> None:
    """The flags every service takes (``telemetry=False``: a command that logs nothing to Rerun)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["client", "peer", "router"], default="client",
                   help="Zenoh session mode (default client: talk through the router)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default {DEFAULT_ROUTER})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument("--config", metavar="FILE", help="a Zenoh JSON5 configuration file (flags override it)")
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE", default=[],
                   help="set one Zenoh configuration key, VALUE in JSON5, e.g. --cfg 'scouting/multicast/enabled:true'")
    parser.add_argument("--fleet", default="default", help="fleet name: the key prefix skyherd/<fleet>/ (default default)")
    if scenario:
        parser.add_argument("--scenario", default="fig5", help="built-in scenario name or .toml path (default fig5)")
    parser.add_argument("--log-level", default=os.environ.get("SKYHERD_LOG", "INFO"), help="logging level")
    if telemetry:
        from .telemetry import add_telemetry_args

        add_telemetry_args(parser)


def add_camera_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera", default=None, metavar="NAME",
                        help="which of the scenario's [[cameras]] this process is (required when it has several)")


def one_camera(world, name: str | None, role: str, fleet: str, prog: str):
    """``(world as camera name sees it, its keys, the service name)`` for a per-camera process
    (camera, drone, vehicle). A scenario with one camera keeps the plain keys and names."""
    names = world.camera_names
    if len(names) <= 1:
        if name is not None and names and name != names[0]:
            raise SystemExit(f"{prog}: --camera {name}: the scenario's one camera is {names[0]}")
        return world, Keys(fleet), role
    if name is None:
        raise SystemExit(f"{prog}: the scenario has {len(names)} cameras ({', '.join(names)}): "
                         f"say which this is with --camera NAME")
    if name not in names:
        raise SystemExit(f"{prog}: --camera {name}: no such camera; the scenario's are {', '.join(names)}")
    return world.for_camera(name), Keys(fleet, camera=name), f"{role}-{name}"


# Half-open connections (TCP accepted, no Zenoh handshake) hold one of Zenoh's 100 pending slots
# for 10 s each by default: 100 of them locked every new session out, a restarted controller
# failed with "Unable to connect" (issue 12, M10). A second to finish the handshake is plenty on
# a LAN; a thousand slots outlast a burst (the process's open-file limit is the next bound).
ROUTER_LIMITS: dict[str, int] = {"transport/unicast/accept_timeout": 1000, "transport/unicast/accept_pending": 1000}


def free_port() -> int:
    """A TCP port on the loopback nobody listens on right now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """``zenoh.Config`` from the common flags. Multicast scouting is off unless asked for: on one
    machine everything meets at the router, and a lab network stays quiet."""
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    elif args.mode == "client" and not args.config:
        conf.insert_json5("connect/endpoints", json.dumps([DEFAULT_ROUTER]))
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if not args.config:
        conf.insert_json5("scouting/multicast/enabled", "false")
    for item in args.cfg:
        key, sep, value = item.partition(":")
        if not sep:
            raise SystemExit(f"--cfg expects KEY:VALUE, got {item!r}")
        conf.insert_json5(key, value)
    return conf


def client_config(endpoint: str) -> zenoh.Config:
    """A client session to one router endpoint (what the launcher and tests use)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def tls_client_json(endpoint: str, ca, cert=None, key=None) -> str:
    """A client's Zenoh config (JSON, which JSON5 reads) to a TLS router: the CA it trusts and,
    for mutual TLS, this identity's certificate and key (``skyherd certs``); scouting off."""
    tls = {"root_ca_certificate": str(ca)}
    if cert is not None:
        tls.update(connect_certificate=str(cert), connect_private_key=str(key), enable_mtls=True)
    return json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                       "scouting": {"multicast": {"enabled": False}}, "transport": {"link": {"tls": tls}}},
                      indent=2) + "\n"


def tls_client_config(endpoint: str, ca, cert=None, key=None) -> zenoh.Config:
    """:func:`tls_client_json` as a ``zenoh.Config``."""
    return zenoh.Config.from_json5(tls_client_json(endpoint, ca, cert, key))


_NUMBERED = re.compile(r"/\d+(?=/|$)")


class _Rejects:
    """Logs the first dropped payload of each burst per kind of key, with its reason, and counts
    the rest. Kinds, not keys: ``robot/17/cmd`` and ``robot/90210/cmd`` are one kind, so
    garbage on 100k distinct keys is one line a second and one entry here, not 100k of each
    (issue 11 M6: 22 MB per 100k keys, and logs rotated away)."""

    MAX_KINDS = 256  # beyond, the oldest are forgotten (a kind per subscription is the norm)

    def __init__(self, service: str):
        self.service = service
        self._last: dict[str, float] = {}
        self._suppressed: Counter = Counter()
        self._lock = threading.Lock()
        self.total = 0  # bad payloads dropped so far (malformed or invalid, see BAD_INPUT)
        self.latest = ""  # the last one's reason and key, for the health report

    def __call__(self, key: str, reason: str, bad: bool = True) -> None:
        now = time.monotonic()
        kind = _NUMBERED.sub("/*", key)
        with self._lock:
            if bad:  # malformed or invalid, not a condition of the scene (see BAD_INPUT)
                self.total += 1
                self.latest = f"{reason[:160]} (on {key[:80]})"
            last = self._last.pop(kind, None)
            self._last[kind] = now  # re-inserted: the dict stays ordered by last use
            if len(self._last) > self.MAX_KINDS:
                oldest = next(iter(self._last))
                del self._last[oldest]
                self._suppressed.pop(oldest, None)
            if last is None or now - last > BURST_QUIET_S:
                n = self._suppressed.pop(kind, 0)
                extra = f" ({n} more on {kind} since the last report)" if n else ""
                log.warning("%s: dropped a payload on %s: %s%s", self.service, key, reason, extra)
            else:
                self._suppressed[kind] += 1


class _Rate:
    """Messages per second over the last few seconds, exact at any rate: counts in quarter-second
    buckets (a deque of stamps capped at 4096 read 1365/s for a fleet receiving 2998/s, issue
    11 M9). Counted on the subscriber's threads, read on the health thread, under a lock."""

    __slots__ = ("_buckets", "_lock")
    PER_S = 4  # buckets per second
    KEEP_S = 10.0  # the longest window asked for

    def __init__(self) -> None:
        self._buckets: deque[list[int]] = deque()  # [bucket number, messages in it], oldest first
        self._lock = threading.Lock()

    def tick(self) -> None:
        bucket = int(time.monotonic() * self.PER_S)
        with self._lock:
            b = self._buckets
            if b and b[-1][0] == bucket:
                b[-1][1] += 1
                return
            b.append([bucket, 1])
            oldest = bucket - int(self.KEEP_S * self.PER_S)
            while b[0][0] < oldest:
                b.popleft()

    def per_s(self, window: float = 3.0) -> float:
        since = int((time.monotonic() - window) * self.PER_S)
        with self._lock:
            n = sum(count for bucket, count in self._buckets if bucket > since)
        return n / window


class Publisher:
    """A declared Zenoh publisher that encodes typed messages and counts them."""

    def __init__(self, rt: "Runtime", key: str, codec: Codec, must_arrive: bool = False):
        # must_arrive: blocking congestion control at a high priority, for low-rate messages
        # whose loss is read as a fault (health: a dropped report looks like a hung service).
        self._pub = (rt.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                  priority=zenoh.Priority.INTERACTIVE_HIGH)
                     if must_arrive else rt.session.declare_publisher(key))
        self._codec = codec
        self._rt = rt
        self._rate = rt._rate(f"out:{key}")

    def put(self, msg) -> None:
        self._pub.put(self._codec.encode(msg))
        self._rt.counters["published"] += 1
        self._rate.tick()


def write_atomically(path: str, data: bytes) -> None:
    """Replace ``path`` with ``data`` so that a crash mid-write leaves the old file, never half
    of one (state that must outlive a restart: the e-stop latch, a kept target)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


ERRORS_WINDOW_S: float = 30.0  # handler errors this recent make health "degraded"
REJECTS_WINDOW_S: float = 5.0  # dropped payloads this recent are named in the health detail...
REJECTS_FLOOD: int = 50  # ...and this many in that window make it "degraded" (a flood, a broken peer)
# The reject counters that mean malformed or invalid input (what a flood or a broken peer sends),
# as against conditions of the scene or the start-up: a marker not in the fleet, a robot not in
# the target, a frame out of order, a batch gone stale while a controller restarted.
BAD_INPUT = frozenset({"rejected", "invalid", "bad_pose", "bad_stamp", "forged_health", "estop_sources_full"})
ROUTER_WAIT_S: float = 60.0  # a service started before its router waits this long for it


_STOPPING = threading.Event()  # set by serve()'s signal handler: a service asked to stop


class StoppedWaiting(Exception):
    """The service was asked to stop before its router answered (serve() exits 0 on it)."""


def open_session(conf: zenoh.Config, name: str, wait_s: float) -> zenoh.Session:
    """``zenoh.open``, waiting up to ``wait_s`` for a router that is not listening yet (services
    start together; crashing with a traceback until the router is up, to be restarted by the
    supervisor, was the old way). Logs once while it waits; retries with a growing pause."""
    end = time.monotonic() + wait_s
    pause, told = 0.05, False
    while True:
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            if "Unable to connect" not in str(exc) or time.monotonic() + pause > end:
                raise
            if not told:
                log.info("%s: waiting for the Zenoh router (%s)", name, str(exc).split(" at ", 1)[0])
                told = True
            if _STOPPING.wait(pause):  # SIGINT / SIGTERM while waiting: leave, cleanly
                raise StoppedWaiting(f"{name}: stopped while waiting for the Zenoh router")
            pause = min(2 * pause, 1.0)
            continue
        if told:
            log.info("%s: connected to the Zenoh router", name)
        return session


class Runtime:
    """One service's Zenoh session and bookkeeping. Use as a context manager. ``connect_wait_s``:
    how long to wait for a router that does not answer yet (0: fail at once, for one-shot tools)."""

    def __init__(self, name: str, keys: Keys, conf: zenoh.Config, health_period: float = HEALTH_PERIOD_S,
                 telemetry=None, connect_wait_s: float = ROUTER_WAIT_S):
        from .telemetry import Telemetry

        self.name = name
        self.keys = keys
        self.telemetry = telemetry if telemetry is not None else Telemetry(name)  # disabled without a sink
        self.session = open_session(conf, name, connect_wait_s)
        self.counters: Counter = Counter()
        self.detail = ""
        self.degraded = False
        self._rates: dict[str, _Rate] = {}
        self._rejects = _Rejects(name)
        self._reject_hist: deque = deque([(time.monotonic(), 0)])  # (time, total dropped) at each report
        self._health_lock = threading.Lock()
        self._subscribers: list = []
        self.subscribed: list[str] = []  # key expressions, in declaration order
        self._local = threading.local()
        self._started = time.monotonic()
        self._health_period = health_period
        self._errors_seen, self._errors_at = 0, -math.inf  # handler errors, when the count last grew
        self._health_stop = threading.Event()
        self._token = self.session.liveliness().declare_token(keys.liveliness(name))
        self._health_pub = Publisher(self, keys.status(name), Codec(ServiceHealth), must_arrive=True)
        self._health_thread = threading.Thread(target=self._health_loop, name=f"{name}-health", daemon=True)
        self._health_thread.start()
        # Start-up is over: everything allocated so far (modules, numpy, zenoh, rerun) lives as
        # long as the process. Moving it out of the collector's sight stops every full
        # collection from re-scanning it; measured a third off a decode-and-compute loop.
        gc.freeze()

    def __enter__(self) -> "Runtime":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _rate(self, label: str) -> _Rate:
        rate = self._rates.get(label)
        if rate is None:
            rate = self._rates[label] = _Rate()
        return rate

    def publisher(self, key: str, msg_type: type) -> Publisher:
        return Publisher(self, key, Codec(msg_type))

    def subscribe(self, key: str, msg_type: type, handler: Callable[[object, str], None]) -> None:
        """Call ``handler(message, key)`` for each valid ``msg_type`` payload on ``key``; count
        and drop anything else. A handler's exception is logged and counted, never fatal."""
        codec = Codec(msg_type)
        rate = self._rate(f"in:{key}")
        local = self._local

        def on_sample(sample: zenoh.Sample) -> None:
            local.arrived_ns = time.perf_counter_ns()
            actual_key = str(sample.key_expr)
            self.counters["received"] += 1
            rate.tick()
            if "*" in actual_key or "$" in actual_key:
                # A put on a wildcard (skyherd/f/**, .../command$*) reaches every subscriber whose
                # key it intersects: a camera could command robots through the bridge's exact
                # subscription that way (issue 12, S3). Only concrete keys address a service.
                self.counters["rejected"] += 1
                self._rejects(actual_key, "a wildcard key expression cannot address a service")
                return
            try:
                size = len(sample.payload)
                if size > codec.max_bytes:  # refused before it is copied out of Zenoh's buffer
                    raise DecodeError(f"payload of {size} bytes is over the {codec.max_bytes}-byte limit")
                msg = codec.decode(sample.payload.to_bytes())
            except DecodeError as exc:
                self.counters["rejected"] += 1
                self._rejects(actual_key, f"not a valid {msg_type.__name__}: {exc}")
                return
            try:
                handler(msg, actual_key)
            except Exception:  # a bug in one message's handling must not stop the service
                self.counters["errors"] += 1
                log.exception("%s: error handling a message on %s", self.name, actual_key)

        self._subscribers.append(self.session.declare_subscriber(key, on_sample))
        self.subscribed.append(key)

    def arrived_ns(self) -> int:
        """``perf_counter_ns`` when the message being handled on this thread arrived (before
        decoding): services count their processing from here, codec included."""
        return getattr(self._local, "arrived_ns", time.perf_counter_ns())

    def reject(self, key: str, reason: str, counter: str = "rejected") -> None:
        """Count and log (once per burst) a message that decoded but cannot be used."""
        self.counters[counter] += 1
        self._rejects(key, reason, counter in BAD_INPUT)

    def health(self) -> ServiceHealth:
        """The report. Handler errors in the last ERRORS_WINDOW_S make it ``degraded`` whatever
        the service says (issue 11: exceptions were counted while health said "ok")."""
        counters = dict(self.counters)
        counters.update(self.telemetry.counters)
        now = time.monotonic()
        errors = counters.get("errors", 0)
        if errors != self._errors_seen:
            self._errors_seen, self._errors_at = errors, now
        recent = now - self._errors_at <= ERRORS_WINDOW_S
        detail = self.detail
        if recent:
            note = f"handler errors ({errors} so far, the last {now - self._errors_at:.0f} s ago; see the log)"
            detail = f"{detail}; {note}" if detail else note
        # Bad input dropped lately (BAD_INPUT): said, and a flood of it is "degraded" -- garbage
        # at 275k/s, or NaN commands zeroing every robot, once left every service "ok" (an attack).
        with self._health_lock:  # the health thread and report_now() from handlers
            hist = self._reject_hist
            hist.append((now, self._rejects.total))
            while len(hist) > 2 and hist[1][0] <= now - REJECTS_WINDOW_S:
                hist.popleft()
            dropped = self._rejects.total - hist[0][1]
        if dropped:
            note = f"dropped {dropped} input(s) in the last {REJECTS_WINDOW_S:.0f} s, the last: {self._rejects.latest}"
            detail = f"{detail}; {note}" if detail else note
        flood = dropped >= REJECTS_FLOOD
        return ServiceHealth(
            service=self.name, pid=os.getpid(), stamp_ns=time.time_ns(),
            uptime_s=round(now - self._started, 3),
            state="degraded" if self.degraded or recent or flood else "ok", detail=detail[:4096],
            rates={k: round(r.per_s(), 2) for k, r in list(self._rates.items())},
            counters=counters)

    def report_now(self) -> None:
        """Publish a health report at once (a state change someone waits to see confirmed)."""
        try:
            self._health_pub.put(self.health())
        except Exception:
            log.exception("%s: could not publish health", self.name)

    def _health_loop(self) -> None:
        from .telemetry import log_health

        while not self._health_stop.wait(self._health_period):
            try:
                health = self.health()
                self._health_pub.put(health)
                self.telemetry.submit(log_health, health)
            except Exception:  # the session may be closing
                if not self._health_stop.is_set():
                    log.exception("%s: could not publish health", self.name)

    def close(self) -> None:
        if self._health_stop.is_set():
            return
        self._health_stop.set()
        try:
            health = self.health()
            self._health_pub.put(health)  # a last report: final counters are not lost
            from .telemetry import log_health

            self.telemetry.submit(log_health, health)
        except Exception:
            pass
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:
                pass
        try:
            self._token.undeclare()
        except Exception:
            pass
        self.session.close()
        self.telemetry.close()  # after the last health report: it is in the recording too


class RepeatFilter(logging.Filter):
    """No log line more than once per ``every_s``: a repeat inside that time is dropped and
    counted, and the next one let through says how many were dropped since. A service whose
    link is down must not write 400 MB of the same line (issue 13: a lost TCP autopilot did).

    Lines are the same when their logger, level and text with its arguments filled in are,
    numbers aside: "error capturing frame 812" and "... frame 813" are one line (a camera with
    a bad pose logged the same traceback five times a second, each with its frame number).
    Distinct lines are remembered up to ``keep`` (the oldest forgotten first). A line longer
    than ``max_chars`` is cut there, saying how much was left out (a forged message with 100000
    unknown ids made one line of 689 KB)."""

    _NUMBER = re.compile(r"\d+(\.\d+)?")

    def __init__(self, every_s: float = 1.0, keep: int = 1024, clock: Callable[[], float] = time.monotonic,
                 max_chars: int = 2000):
        super().__init__()
        self.every_s, self.keep, self.clock, self.max_chars = every_s, keep, clock, max_chars
        self._seen: dict[tuple, list] = {}  # line -> [last let through, dropped since]
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            text = record.getMessage()
        except Exception:  # a malformed call: let logging report it as it does
            return True
        if len(text) > self.max_chars:
            text = f"{text[:self.max_chars]} ... ({len(text) - self.max_chars} more characters)"
            record.msg, record.args = text, None
        key = (record.name, record.levelno, self._NUMBER.sub("#", text))
        now = self.clock()
        with self._lock:
            seen = self._seen.get(key)
            if seen is not None and now - seen[0] < self.every_s:
                seen[1] += 1
                return False
            dropped = seen[1] if seen is not None else 0
            self._seen.pop(key, None)
            self._seen[key] = [now, 0]  # re-inserted: the dict keeps the most recent last
            while len(self._seen) > self.keep:
                self._seen.pop(next(iter(self._seen)))
        if dropped:
            record.msg, record.args = f"{text} (repeated {dropped} more times)", None
        return True


def setup_logging(level: str) -> None:
    """Every service's logging: one line per record, repeats limited by :class:`RepeatFilter`."""
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s %(message)s")
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RepeatFilter) for f in handler.filters):
            handler.addFilter(RepeatFilter())


# Allocations at least this large are mapped and unmapped on their own (glibc's M_MMAP_THRESHOLD),
# never kept by the heap: see _return_large_buffers.
LARGE_BUFFER_BYTES: int = 4 << 20


def _return_large_buffers() -> bool:
    """Fix glibc's threshold for mapping large allocations on their own, so that memory they took
    goes back to the system when freed. By default the threshold follows the largest block freed,
    up to 32 MiB: after an oversize payload (a flood of 20 MB ones) every later one of that size
    came from a heap arena, which keeps it, and each receiving thread has its own arena, so a
    service's RSS stepped up 16-35 MB per round of a flood (the soak test, now and then). 4 MiB
    keeps a camera frame (1280 x 720 x 3: 2.7 MB) on the heap, reused. Not glibc (no mallopt):
    nothing to do. Returns whether it was set."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(-3, LARGE_BUFFER_BYTES))  # -3: M_MMAP_THRESHOLD


def serve(run: Callable[[threading.Event], None]) -> int:
    """Run ``run(stop)`` until SIGTERM or SIGINT sets ``stop``; return the exit status."""
    _return_large_buffers()
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()
        _STOPPING.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        run(stop)
    except StoppedWaiting as exc:
        log.info("%s", exc)
    return 0
