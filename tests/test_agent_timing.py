"""The timing a robot's retries follow: learnt from clean ticks only, backed off, capped."""

from __future__ import annotations

import pytest

from nsb_swarm.agent.node import TickPeriod
from nsb_swarm.protocol.config import retry_delay


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _ticks(period: TickPeriod, clock: FakeClock, lengths: list[float], retried: bool = False) -> None:
    for length in lengths:
        period.start_tick()
        if retried:
            period.retried()
        clock.now += length


def test_the_usual_tick_is_learnt_from_clean_ticks_only():
    clock = FakeClock()
    period = TickPeriod(clock)
    _ticks(period, clock, [0.2] * 10)
    assert period.period == pytest.approx(0.2)
    _ticks(period, clock, [5.0] * 20, retried=True)  # a lossy stretch: every tick needed a retry
    period.start_tick()
    assert period.period == pytest.approx(0.2)
    assert period.retry_interval(0.1) == pytest.approx(0.4)


def test_retries_wait_twice_the_usual_tick_doubling_per_fruitless_retry_up_to_ten_times_the_floor():
    assert retry_delay(0.1, 0.01) == pytest.approx(0.1)  # a fast swarm: the floor
    assert retry_delay(0.1, 0.2) == pytest.approx(0.4)
    assert retry_delay(0.1, 0.2, stalled=1) == pytest.approx(0.8)
    assert retry_delay(0.1, 0.2, stalled=5) == pytest.approx(1.0)  # the cap
    assert retry_delay(0.1, 30.0) == pytest.approx(1.0)
