"""The benchmarks' paired timing: what it reports, on a clock the test controls."""

from __future__ import annotations

import types

import pytest

from skyherd.bench import controller


class _Clock:
    """A fake ``perf_counter`` the timed functions advance; ``speed`` stands for the machine's."""

    def __init__(self) -> None:
        self.now, self.speed = 0.0, 1.0

    def perf_counter(self) -> float:
        self.now += 1e-9  # reading the clock is not free, so the calibration loop ends
        return self.now


def test_paired_ratio_is_the_median_of_per_round_ratios_not_a_ratio_of_medians(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(controller, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    # Round r (1..9) runs at machine speed 1 (r <= 5) or 5 (later); in rounds 1-4 something
    # slows b alone by 2x. Per-round ratios: 1.5 x4, 3 x5 -> median 3. The ratio of the
    # medians would be 3 / 2 = 1.5, so the test tells the two definitions apart.
    state = {"last": None, "round": 0}

    def a():
        if state["last"] == "b":
            state["round"] += 1
        state["last"] = "a"
        clock.speed = 1.0 if state["round"] <= 5 else 5.0
        clock.now += 3e-6 * clock.speed

    def b():
        state["last"] = "b"
        spike = 2.0 if 1 <= state["round"] <= 4 else 1.0
        clock.now += 1e-6 * clock.speed * spike

    ta, tb, ratio = controller._paired(a, b, budget_s=0.05, rounds=9)
    assert ratio == pytest.approx(3.0, rel=0.01)
    assert ta == pytest.approx(3e-6, rel=0.01) and tb == pytest.approx(2e-6, rel=0.01)


def test_paired_on_real_functions_gives_positive_finite_figures():
    ta, tb, ratio = controller._paired(lambda: sum(range(200)), lambda: sum(range(20)), budget_s=0.02, rounds=3)
    assert 0 < ta < 1 and 0 < tb < 1 and 0 < ratio < float("inf")
