import pytest

from skyherd.services.core.latency import LatencyEstimate

S = 1_000_000_000  # ns per second


def test_age_and_transit_on_a_real_time_clock():
    est = LatencyEstimate()
    assert est.frame(10 * S, 100.0, 10 * S + S // 20) == pytest.approx(0.05)  # 50 ms old on arrival
    est.sent(7, 20 * S)
    est.acked(7, 20 * S + S // 100)  # 10 ms controller -> bridge
    assert est.transit_s == pytest.approx(0.01)
    assert est.frame(11 * S, 101.0, 11 * S + S // 20) == pytest.approx(0.06)


def test_a_sped_up_frame_clock_is_measured_from_the_frames():
    """``--speed 3``: frame time runs three times as fast as the stamps; latency is wanted on
    the frame clock (that is the clock the robots move by)."""
    est = LatencyEstimate(window_s=2.0)
    for k in range(100):  # 30 Hz for 3.3 s
        stamp = k * S // 30
        lat = est.frame(stamp, 3.0 * k / 30, stamp + S // 10)
    assert est.rate == pytest.approx(3.0, rel=1e-3)
    assert lat == pytest.approx(0.3, rel=1e-3)


def test_restarts_skewed_clocks_and_unknown_acks_do_no_harm():
    est = LatencyEstimate(max_wall_s=1.0)
    assert est.frame(5 * S, 50.0, 4 * S) == 0.0  # stamped in the future (a camera clock ahead)
    assert est.frame(5 * S, 50.0, 60 * S) == 1.0  # absurdly old: capped
    est.frame(1 * S, 0.0, 1 * S)  # the camera restarted: its clocks went back
    assert est.rate == 1.0
    est.acked(99, 3 * S)  # never sent (another controller's batch): ignored
    assert est.transit_s == 0.0
    for seq in range(200):
        est.sent(seq, seq)
    assert len(est._sent) <= 64  # bounded, whatever the acks do


def test_the_controllers_own_compute_time_counts():
    """The latency is read before the tick, so the tick's own time was missing: a tick slowed to
    tens of milliseconds on a loaded machine (robots driving on meanwhile) went unallowed for.
    The largest recent compute time counts now, on the frame clock, within the cap."""
    est = LatencyEstimate(max_wall_s=1.0)
    assert est.frame(10 * S, 100.0, 10 * S + S // 20) == pytest.approx(0.05)
    est.computed(0.04)
    est.computed(0.01)
    assert est.compute_s == pytest.approx(0.04)
    assert est.frame(11 * S, 101.0, 11 * S + S // 20) == pytest.approx(0.09)
    est.computed(5.0)  # a frozen tick: capped like the rest
    assert est.frame(12 * S, 102.0, 12 * S) == pytest.approx(1.0)
