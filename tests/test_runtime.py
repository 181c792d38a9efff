"""The runtime's shared book-keeping, under the threads that really share it."""

from __future__ import annotations

import threading

import pytest

from skyherd.services.runtime import _Rate


def test_rate_can_be_read_while_the_subscriber_thread_counts():
    """Health reads rates on its own thread while Zenoh's callback threads count messages: the
    read once raised ``deque mutated during iteration`` (camera, live against ArduCopter SITL)."""
    rate = _Rate()
    stop = threading.Event()

    def count():
        while not stop.is_set():
            for _ in range(1000):
                rate.tick()

    threads = [threading.Thread(target=count) for _ in range(2)]
    for t in threads:
        t.start()
    errors = []
    try:
        for _ in range(3000):
            try:
                assert rate.per_s(window=3.0) >= 0.0
            except RuntimeError as exc:
                errors.append(exc)
                break
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not errors, errors[0]
    assert rate.per_s(window=3.0) > 0.0


def test_a_service_started_before_its_router_waits_for_it():
    """Services start together: they used to die with ``Unable to connect`` and a traceback
    until the router listened, to be restarted by supervisord (and under load a test lost that
    race). Now they wait, logging once; a one-shot tool (wait 0) still fails at once."""
    import time

    import pytest
    import zenoh

    from skyherd.protocol.keys import Keys
    from skyherd.deploy.launcher import free_port, router_config
    from skyherd.services.runtime import Runtime, client_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        Runtime("tool", Keys("wait"), client_config(endpoint), connect_wait_s=0.0)
    got: list = []
    t = threading.Thread(target=lambda: got.append(Runtime("late", Keys("wait"), client_config(endpoint),
                                                           connect_wait_s=20.0)))
    started = time.monotonic()
    t.start()
    time.sleep(1.0)
    router = Runtime("router", Keys("wait"), router_config(endpoint), connect_wait_s=0.0)
    try:
        t.join(timeout=20.0)
        assert got and time.monotonic() - started >= 1.0
        got[0].close()
    finally:
        router.close()


def test_garbage_on_many_distinct_keys_is_one_log_line_and_one_entry(caplog):
    """Issue 11, M6: garbage on 100k distinct robot/<n>/cmd keys grew the fleet ~22 MB and filled
    15 MB of logs (a line and an entry per key). Rejects are limited per kind of key."""
    import logging

    from skyherd.services.runtime import _Rejects

    rejects = _Rejects("fleet")
    with caplog.at_level(logging.WARNING, logger="skyherd"):
        for n in range(20_000):
            rejects(f"skyherd/f/robot/{n}/cmd", "not a valid VelocityCommand")
        for n in range(2_000):  # many kinds: the book-keeping stays bounded anyway
            rejects(f"skyherd/f/junk{n}", "not a valid VelocityCommand")
    robot_lines = [r for r in caplog.records if "/robot/" in r.getMessage()]
    assert len(robot_lines) == 1
    assert len(rejects._last) <= _Rejects.MAX_KINDS and len(rejects._suppressed) <= _Rejects.MAX_KINDS


def test_rates_are_exact_above_a_thousand_messages_a_second():
    """Issue 11, M9: rates were capped at 1365/s (a 4096-stamp deque over 3 s): the fleet showed
    1365/s while receiving 2998/s."""
    rate = _Rate()
    for _ in range(20_000):
        rate.tick()
    assert rate.per_s(window=3.0) * 3.0 == 20_000


def test_handler_errors_make_health_degraded_with_the_reason():
    """Issue 11, M2: exceptions inside handlers were counted as `errors` while health said ok."""
    import time

    import msgspec

    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Codec, EStop
    from skyherd.deploy.launcher import free_port, router_config
    from skyherd.services.runtime import Runtime

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Runtime("svc", Keys("h"), router_config(endpoint), connect_wait_s=0.0) as rt:
        assert rt.health().state == "ok"

        def broken(msg, key):
            raise ZeroDivisionError("a bug")

        rt.subscribe(rt.keys.estop("t"), EStop, broken)
        time.sleep(0.3)
        rt.session.put(rt.keys.estop("t"), Codec(EStop).encode(EStop(engaged=True, source="t")))
        deadline = time.monotonic() + 3
        while rt.counters["errors"] == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        h = rt.health()
        assert rt.counters["errors"] == 1 and h.state == "degraded" and "handler errors (1 so far" in h.detail
        assert msgspec.msgpack.decode(Codec(type(h)).encode(h))["state"] == "degraded"


class _Filtered:
    """A logger whose lines pass a RepeatFilter on a clock the test sets (``now[0]``), kept in ``lines``."""

    def __init__(self, name: str, **filter_kw):
        import logging

        from skyherd.services.runtime import RepeatFilter

        self.now, self.lines = [0.0], []
        lines = self.lines

        class Keep(logging.Handler):
            def emit(self, record):
                lines.append(record.getMessage())

        self.logger = logging.getLogger(name)
        self.logger.propagate = False
        self.handler = Keep()
        self.handler.addFilter(RepeatFilter(clock=lambda: self.now[0], **filter_kw))
        self.logger.addHandler(self.handler)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.logger.removeHandler(self.handler)


def test_a_line_repeated_in_a_tight_loop_is_logged_once_a_second_with_a_count():
    with _Filtered("skyherd.test.repeats") as f:
        logger, now, lines = f.logger, f.now, f.lines
        for _ in range(3):  # 3 s of a flood: 1000 lines a second, then another line
            for _ in range(1000):
                logger.warning("link down: %s", "EOF")
                now[0] += 0.001
            now[0] += 0.05
            logger.warning("something else")
        assert lines == ["link down: EOF", "something else",
                         "link down: EOF (repeated 999 more times)", "something else",
                         "link down: EOF (repeated 999 more times)", "something else"]


def test_dropped_input_is_named_in_health_and_a_flood_of_it_is_degraded():
    """An attack on a live stack: garbage at 275k messages a second starved the control loop, and
    NaN commands zeroed every robot, while every service's health said "ok"."""
    import time

    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import EStop
    from skyherd.deploy.launcher import free_port, router_config
    from skyherd.services.runtime import REJECTS_FLOOD, Runtime

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Runtime("svc", Keys("f"), router_config(endpoint), connect_wait_s=0.0) as rt:
        rt.subscribe(rt.keys.estop("t"), EStop, lambda msg, key: None)
        time.sleep(0.3)
        assert rt.health().state == "ok"

        def garbage(count: int) -> None:
            before = rt.counters["rejected"]
            for _ in range(count):
                rt.session.put(rt.keys.estop("t"), b"\x00garbage")
            deadline = time.monotonic() + 5
            while rt.counters["rejected"] < before + count and time.monotonic() < deadline:
                time.sleep(0.02)

        garbage(3)  # a few: said, not degraded
        h = rt.health()
        assert h.state == "ok" and "dropped 3 input(s) in the last 5 s" in h.detail and "not a valid EStop" in h.detail
        garbage(REJECTS_FLOOD)
        h = rt.health()
        assert h.state == "degraded" and f"dropped {REJECTS_FLOOD + 3} input(s)" in h.detail


def test_lines_differing_only_in_numbers_are_repeats_and_a_huge_line_is_cut():
    """Found by an attack on a live stack: the camera logged one traceback five times a second,
    each line with its own frame number; the controller logged 100000 unknown ids in one line."""
    with _Filtered("skyherd.test.numbers", max_chars=100) as f:
        logger, now, lines = f.logger, f.now, f.lines
        for frame in range(50):  # 50 frames in one second, each failing
            logger.error("error capturing frame %d", frame)
            now[0] += 0.02
        logger.error("error capturing frame %d", 50)
        logger.warning("unknown robot id(s) %s", list(range(100000)))
        assert lines[:2] == ["error capturing frame 0", "error capturing frame 50 (repeated 49 more times)"]
        assert len(lines) == 3 and len(lines[2]) < 200 and lines[2].endswith("more characters)")


def test_ctrl_c_while_a_service_waits_for_its_router_is_a_clean_exit():
    """Ctrl-C on a service still waiting for its router was not heard until the wait (60 s) was
    over, and then it failed with a traceback: the wait now ends at once, exit status 0."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from skyherd.deploy.launcher import free_port

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "skyherd.services.cli", "bridge", "--fleet", "ctrlc",
                             "--connect", f"tcp/127.0.0.1:{free_port()}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        deadline = time.monotonic() + 60.0
        seen = ""
        while "waiting for the Zenoh router" not in seen and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            seen += line
        assert "waiting for the Zenoh router" in seen, seen
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10.0)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "Traceback" not in out and "stopped while waiting" in out, out


def test_a_put_on_a_wildcard_key_reaches_no_service():
    """Issue 12, S3: a CommandBatch put on ``skyherd/<fleet>/**`` or ``.../controller/command$*``
    matched the bridge's exact subscription (Zenoh delivers a put to every subscriber whose key
    it intersects) and the bridge ignored the key: robots turned at 2.9 rad/s. A service now
    takes only concrete keys; the rest are counted and dropped. A real router between them."""
    import time

    import zenoh

    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Codec, EStop
    from skyherd.deploy.launcher import free_port, router_config
    from skyherd.services.runtime import Runtime, client_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("wild")
    router = Runtime("router", keys, router_config(endpoint), connect_wait_s=0.0)
    got = []
    try:
        with Runtime("bridge", keys, client_config(endpoint)) as rt, zenoh.open(client_config(endpoint)) as rogue:
            rt.subscribe(keys.estop_all, EStop, lambda msg, key: got.append(key))
            time.sleep(0.5)
            payload = Codec(EStop).encode(EStop(engaged=False, source="operator"))
            release = keys.estop("operator", engage=False)
            for key in (f"{keys.base}/**", f"{keys.base}/bridge/est$*/operator/release", f"{keys.base}/*/estop/*/*",
                        release):
                rogue.put(key, payload)
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
            assert got == [release]
            assert rt.counters["rejected"] == 3
    finally:
        router.close()


_ARENA_PROBE = """
import sys, threading
if sys.argv[1] == "1":
    from skyherd.services.runtime import _return_large_buffers
    assert _return_large_buffers()
def rss():
    with open("/proc/self/status") as f:
        return next(int(x.split()[1]) for x in f if x.startswith("VmRSS")) / 1024
def work(barrier):
    for _ in range(3):
        barrier.wait()
        b = bytearray(20 << 20)  # an oversize payload, zero-filled: its pages are touched
        barrier.wait()
        del b
r0 = rss()
for _ in range(3):
    bar = threading.Barrier(4)
    ts = [threading.Thread(target=work, args=(bar,)) for _ in range(4)]
    [t.start() for t in ts]
    [t.join() for t in ts]
print(rss() - r0)
"""


def test_oversize_payloads_freed_on_several_threads_leave_no_memory_behind():
    """The soak test's bridge grew 16 MB in each of two flood rounds once (35 MB in all) with
    nothing leaking: glibc's threshold for mapping a large block on its own follows the largest
    one freed, so after the first 20 MB payload the next ones came from heap arenas, one per
    receiving thread, which keep them. Services fix the threshold at start (``serve``). Four
    threads freeing 20 MB blocks three times: +80-120 MB without it, +0.2 MB with it."""
    import subprocess
    import sys

    from skyherd.services.runtime import _return_large_buffers

    if not _return_large_buffers():
        pytest.skip("no glibc mallopt on this machine: nothing to fix")
    grown = {fix: float(subprocess.run([sys.executable, "-c", _ARENA_PROBE, fix], capture_output=True, text=True,
                                       check=True, timeout=60).stdout) for fix in ("0", "1")}
    assert grown["0"] > 40.0, grown  # what the allocator keeps unless told (the bug)
    assert grown["1"] < 5.0, grown
