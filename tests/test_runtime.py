"""The runtime's shared book-keeping, under the threads that really share it."""

from __future__ import annotations

import threading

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
