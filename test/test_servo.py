"""The servo loop thread and its period statistics."""
import time

import numpy as np
import pytest

from pd_teleop.servo import BIN_NS, PeriodStats, ServoLoop


def wait_until(predicate, timeout, what):
    """Poll predicate() until true; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f'timed out waiting for {what}'
        time.sleep(0.001)


def test_percentiles_of_known_periods():
    s = PeriodStats(1_000_000, window=10)
    for p in [1_000_000] * 98 + [3_000_000, 9_000_000]:
        s.add(p)
    assert s.percentile(50) == pytest.approx(1e-3 + BIN_NS * 1e-9)   # upper edge of its bin
    assert s.percentile(99) == pytest.approx(3e-3 + BIN_NS * 1e-9)
    assert s.percentile(100) == pytest.approx(9e-3)
    assert s.summary()['max_s'] == pytest.approx(9e-3)
    assert list(s.recent()[-2:]) == pytest.approx([3e-3, 9e-3])      # window: the last 10


def test_overflow_bin_reports_the_maximum():
    s = PeriodStats(1_000_000)
    s.add(80_000_000)
    assert s.percentile(99) == pytest.approx(0.08)


def test_loop_ticks_at_its_rate_and_counts_overruns():
    ticks = []

    def tick(n, t_ns):
        ticks.append(t_ns)
        if n == 50:
            time.sleep(0.0105)          # one tick that overruns ten deadlines
    loop = ServoLoop(0.002, tick)
    loop.start()
    wait_until(lambda: len(ticks) >= 200, 10.0, '200 ticks')
    loop.stop()
    assert loop.error is None and not loop.running
    ticks = ticks[:200]
    periods = np.diff(ticks) * 1e-9
    # tick i starts at (or just after) t0 + (i + deadlines skipped before it) T: the span of
    # 200 ticks is 199 periods plus the skipped ones, plus the last tick's wake-up latency
    span = (ticks[-1] - ticks[0]) * 1e-9
    grid = (199 + loop.stats.missed) * 0.002
    assert grid - 1e-4 <= span <= grid + 0.005
    assert np.median(periods) == pytest.approx(0.002, abs=3e-4)
    assert loop.stats.overruns >= 1 and loop.stats.missed >= 4
    # ticks stay on the grid t0 + n T, before and after the overrun (no catch-up burst)
    phase = ((np.array(ticks) - ticks[0]) % 2_000_000) / 2_000_000
    phase = np.minimum(phase, 1 - phase)
    assert np.mean(phase < 0.25) > 0.9


def test_an_exception_in_the_tick_stops_the_loop_and_is_reported():
    seen = []

    def tick(n, t_ns):
        if n == 3:
            raise ValueError('boom')
    loop = ServoLoop(0.001, tick, on_error=seen.append)
    loop.start()
    wait_until(lambda: not loop.running, 5.0, 'the loop to stop')
    assert isinstance(loop.error, ValueError) and seen == [loop.error]


def test_period_must_be_positive():
    with pytest.raises(ValueError, match='period'):
        ServoLoop(0.0, lambda n, t: None)
