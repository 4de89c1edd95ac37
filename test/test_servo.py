"""The servo loop thread and its period statistics."""
import math
import time

import numpy as np
import pytest

from pd_teleop.servo import BIN_NS, PeriodStats, ServoLoop, sorted_percentile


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
    """On the real clock: the rate, and a tick that overruns ten deadlines counted (the exact
    grid after an overrun is checked on a virtual clock below, which load cannot move)."""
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
    periods = np.diff(ticks[:200]) * 1e-9
    assert np.median(periods) == pytest.approx(0.002, abs=3e-4)
    assert loop.stats.overruns >= 1 and loop.stats.missed >= 4


def test_after_an_overrun_the_loop_drops_the_passed_deadlines_and_keeps_its_grid():
    """A virtual clock: each sleep wakes 0-300 us late (seeded), each tick costs 100 us, and
    tick 50 costs 10.5 ms. Tick 50 starts at 100 ms (+ its wake-up) and ends past 110.5 ms: the
    deadlines 102-108 ms are wholly passed (4 missed, 1 overrun), tick 51 starts at once (the
    110 ms deadline is passed too) and tick k >= 52 on the grid 2 (k + 4) ms. A catch-up burst
    (the passed deadlines ticked back to back) would give periods near 0."""
    T = 2_000_000
    rng = np.random.default_rng(7)
    vt = [0]

    def sleep(s):
        vt[0] += int(round(s * 1e9)) + int(rng.integers(0, 300_000))

    ticks = []

    def tick(n, t_ns):
        ticks.append(t_ns)
        vt[0] += 10_500_000 if n == 50 else 100_000
        if n == 199:
            loop.stop()
    loop = ServoLoop(T * 1e-9, tick, clock=lambda: vt[0], sleep=sleep)
    loop._run()                                  # on this thread: the clock is virtual
    assert loop.error is None and len(ticks) == 200
    assert (loop.stats.overruns, loop.stats.missed) == (1, 4)
    k = np.arange(200)
    grid = T * (k + 4 * (k >= 52))
    late = np.array(ticks) - grid
    on_grid = (k != 0) & (k != 51)
    assert np.all((late[on_grid] >= 0) & (late[on_grid] < 300_000)), late[on_grid].max()
    assert ticks[51] - ticks[50] >= 10_500_000 and ticks[51] < 112 * 1_000_000
    periods = np.diff(ticks)
    assert np.all(periods > 0.5 * T), np.sort(periods)[:4]
    assert loop.stats.summary()['missed'] == 4


def test_a_clock_reading_ahead_does_not_make_the_loop_sleep_through_it():
    """One reading of the clock 1 s ahead (after tick 20): the overrun catch-up moves the
    deadline 1 s on; the loop cuts that wait short and counts it, ticking on within
    milliseconds instead of after a second (seen once on a loaded virtual machine)."""
    ticks, glitch = [], [False]

    def clock():
        if glitch[0]:
            glitch[0] = False
            return time.monotonic_ns() + 1_000_000_000
        return time.monotonic_ns()

    def tick(n, t_ns):
        ticks.append(time.monotonic_ns())
        if n == 20:
            glitch[0] = True            # the loop's next reading, its overrun check
    loop = ServoLoop(0.002, tick, clock=clock)
    loop.start()
    wait_until(lambda: len(ticks) >= 40, 5.0, '40 ticks')
    loop.stop()
    gaps = np.diff(ticks[:40]) * 1e-9
    assert loop.stats.deadline_resets == 1 and loop.stats.summary()['deadline_resets'] == 1
    assert gaps[20] < 0.5, gaps[18:23]             # without the cut: about 1 s
    assert loop.stats.missed >= 400                # the reading's "overrun" is still counted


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


def test_counts_of_long_periods_and_latency_percentiles():
    from pd_teleop.servo import LatencyStats
    s = PeriodStats(1_000_000)
    for p in [1_000_000] * 90 + [1_600_000] * 6 + [2_500_000] * 3 + [40_000_000]:
        s.add(p)
    st = s.summary()
    assert (st['over_1_5ms'], st['over_2ms']) == (10, 4)
    lat = LatencyStats()
    assert np.isnan(lat.summary()['p99_s'])
    for ns in [200_000] * 98 + [900_000, -5_000]:      # a negative age counts as 0
        lat.add(ns)
    st = lat.summary()
    assert st['n'] == 100 and lat.min_ns == -5_000
    assert st['p50_s'] == pytest.approx(200e-6 + BIN_NS * 1e-9)
    assert st['max_s'] == pytest.approx(900e-6)


def test_phase_lock_brings_the_peer_age_to_half_a_period():
    """Two 1 ms loops, the follower's deadlines moved by PhaseLock: the age of the leader's
    sample when the follower takes it (transport 0.1 ms) goes to T/2 from any start phase."""
    from pd_teleop.servo import PhaseLock
    T = 1_000_000
    for start in (50_000, 400_000, 900_000, 990_000):
        lock, phase = PhaseLock(T), start      # follower's sample time after the leader's
        for _ in range(600):
            age = (phase - 100_000) % T + 100_000 if phase < 100_000 else phase
            step = lock.update(age)
            assert abs(step) <= 20_000
            phase = (phase + step) % T
        assert abs(lock.error_ns) < 2_000, (start, lock.error_ns)
    with pytest.raises(ValueError):
        PhaseLock(T, gain=1.5)


def test_shift_moves_the_following_ticks():
    """A virtual clock (sleeps exact, ticks free): tick 20 asks for half a period later, and
    every following tick starts on the grid shifted by exactly that; the earlier ones on the
    old grid. (On the real clock a loaded machine moves the ticks, not the grid.)"""
    T, vt, ticks = 2_000_000, [1_000_000_000], []

    def sleep(s):
        vt[0] += int(round(s * 1e9))

    def tick(n, t_ns):
        ticks.append(t_ns)
        if n == 20:
            loop.shift(500_000)                 # half a period later from now on
        if n == 59:
            loop.stop()
    loop = ServoLoop(T * 1e-9, tick, clock=lambda: vt[0], sleep=sleep)
    loop._run()                                  # on this thread: the clock is virtual
    k = np.arange(60)
    expected = 1_000_000_000 + k * T + 500_000 * (k > 20)
    assert loop.error is None and ticks == expected.tolist(), np.array(ticks) - expected


def test_cpu_share_tells_a_busy_thread_from_a_sleeping_one():
    """The share is this thread's CPU time over the wall time between two samples, as the test
    measures them itself around the samples: a busy wait (until it had 50 ms of CPU, however
    long a loaded machine takes to give it) and a 50 ms sleep."""
    from pd_teleop.servo import PeriodStats
    st = PeriodStats(1_000_000)
    assert math.isnan(st.summary()['cpu_share'])
    w0, c0 = time.monotonic_ns(), time.thread_time_ns()
    st.sample_cpu(w0)
    while time.thread_time_ns() - c0 < 50_000_000:      # busy
        pass
    w1, c1 = time.monotonic_ns(), time.thread_time_ns()
    st.sample_cpu(w1)
    busy = st.summary()['cpu_share']
    time.sleep(0.05)                                    # idle
    w2, c2 = time.monotonic_ns(), time.thread_time_ns()
    st.sample_cpu(w2)
    idle = st.summary()['cpu_share']
    assert busy == pytest.approx((c1 - c0) / (w1 - w0), abs=0.01), (busy, c1 - c0, w1 - w0)
    assert idle == pytest.approx((c2 - c1) / (w2 - w1), abs=0.01), (idle, c2 - c1, w2 - w1)
    assert idle < 0.05 and busy > 10 * idle, (busy, idle)


def test_loop_lag_counts_each_sample_by_the_age_of_the_reading_behind_its_torque():
    """Readings of samples 0..9 (stamps 1000 + k); sample m driven by the answer to reading
    k counts lag m - k, once per sample (a held answer ages by one each sample); stamps
    that are not among the last ``window`` readings are counted apart; lags of 3 and more
    share the last bin."""
    from pd_teleop.servo import LoopLag
    lag = LoopLag(window=8)
    for k in range(10):
        lag.published(k, 1000 + k)
    lag.applied(9, 1009)           # the reading of this very sample: 0 (as in-process)
    lag.applied(10, 1009)          # the same answer held over the next sample: 1
    lag.applied(11, 1009)          # and the one after: 2
    lag.applied(11, 1008)          # 3
    lag.applied(15, 1004)          # 11: the last bin
    lag.applied(16, 1001)          # out of the window of 8: unknown
    lag.applied(16, 0)             # a zero stamp: unknown
    assert lag.counts == [1, 1, 1, 2] and lag.unknown == 2
    assert lag.summary() == {'loop_lag_0': 1, 'loop_lag_1': 1, 'loop_lag_2': 1,
                             'loop_lag_3_or_more': 2, 'loop_lag_unknown': 2}


def named_thread_raise(priority=7):
    """Name a thread like Fast DDS's shared-memory reception thread, ask ``raise_threads``
    for SCHED_FIFO ``priority`` on the reception threads; what came of it: {raised, refused,
    the named thread's and this (main) thread's policy and priority}."""
    import ctypes
    import os
    import threading
    from pd_teleop.ros.startup import fastdds_reception
    from pd_teleop.servo import raise_threads
    libc = ctypes.CDLL(None, use_errno=True)
    named, done, tid = threading.Event(), threading.Event(), []

    def body():
        libc.prctl(15, b'dds.shm.65000', 0, 0, 0)         # PR_SET_NAME
        tid.append(threading.get_native_id())
        named.set()
        done.wait(60)
    t = threading.Thread(target=body)
    t.start()
    try:
        assert named.wait(60)
        raised, refused = raise_threads(fastdds_reception, priority)
        return {'raised': raised, 'refused': refused,
                'thread': [os.sched_getscheduler(tid[0]), os.sched_getparam(tid[0]).sched_priority],
                'main': [os.sched_getscheduler(0), os.sched_getparam(0).sched_priority]}
    finally:
        done.set()
        t.join()


def test_reception_thread_names():
    from pd_teleop.ros.startup import fastdds_reception
    assert fastdds_reception('dds.shm.7411') and fastdds_reception('dds.udp.7400')
    assert not any(fastdds_reception(n) for n in ('dds.shm.wdog', 'dds.ev.0', 'python', 'dds.udp.'))


def test_raise_threads_sets_fifo_on_the_named_threads_only():
    """With real-time permission: the thread named like a Fast DDS reception thread is raised
    to SCHED_FIFO 7, this one is not."""
    import os
    from ros_helpers import realtime_refusal
    refusal = realtime_refusal(7)
    if refusal is not None:
        pytest.skip(f'SCHED_FIFO needs root or CAP_SYS_NICE: {refusal}')
    got = named_thread_raise(7)
    assert got['refused'] is None and got['raised'] == ['dds.shm.65000'], got
    assert got['thread'] == [os.SCHED_FIFO, 7], got
    assert got['main'] == [os.SCHED_OTHER, 0], got


def test_raise_threads_without_permission_says_why_and_raises_nothing():
    """Without real-time permission (here, or in a process without CAP_SYS_NICE when this one
    has it): the refusal is the kernel's reason and no thread changes."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path
    from ros_helpers import without_realtime
    prefix, why = without_realtime()
    if prefix is None:
        pytest.skip(f'no process without real-time permission can be started: {why}')
    if prefix == ():
        got = named_thread_raise(7)
    else:
        here = Path(__file__).resolve().parent
        code = ('import json, sys; sys.path[:0] = sys.argv[1:3]; '
                'from test_servo import named_thread_raise; print(json.dumps(named_thread_raise(7)))')
        out = subprocess.run([*prefix, sys.executable, '-c', code, str(here), str(here.parent)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr
        got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got['raised'] == [] and got['refused'] == '[Errno 1] Operation not permitted', got
    assert got['thread'] == [os.SCHED_OTHER, 0] and got['main'] == [os.SCHED_OTHER, 0], got


@pytest.mark.parametrize('values', [[3.0], [1.0, 2.0], list(range(1000)), [0.5, 0.5, 7.0, 9.25, 11.0]])
@pytest.mark.parametrize('q', [0, 50, 99, 100])
def test_sorted_percentile_is_numpys_default(values, q):
    assert sorted_percentile(np.array(values), q) == pytest.approx(np.percentile(values, q), abs=1e-12)


def test_sorted_percentile_of_nothing_is_nan_and_imports_nothing():
    import subprocess
    import sys
    assert math.isnan(sorted_percentile(np.zeros(0), 99))
    code = ('import sys, numpy as np; from pd_teleop.servo import PeriodStats; s = PeriodStats(10**6); '
            '[s.add(10**6 + i) for i in range(50)]; s.summary(); print("numpy.ma" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == 'False'        # np.percentile's first call imports numpy.ma


def test_a_spinning_loop_starts_no_tick_before_its_deadline_and_refuses_a_spin_of_a_period():
    """Every tick starts at or after its own deadline: the loop's first clock reading d0 plus
    (n + deadlines dropped so far) periods (the loop's grid, read from the loop's own clock
    and counters, not from the first tick's start, which a busy machine can delay). A wait
    that ended at the spin's start would start ticks 1.5 ms early."""
    readings, starts = [], []

    def clock():
        t = time.monotonic_ns()
        if not readings:
            readings.append(t)                # d0: the loop's first deadline
        return t

    def tick(n, t_ns):
        starts.append((t_ns, loop.stats.missed))
    loop = ServoLoop(0.002, tick, spin=0.0015, clock=clock)
    loop.start()
    wait_until(lambda: len(starts) >= 100, 60.0, '100 ticks')
    loop.stop()
    assert loop.error is None
    d0 = readings[0]
    late = [t - (d0 + (n + missed) * 2_000_000) for n, (t, missed) in enumerate(starts)]
    assert min(late) >= 0, (min(late), late[:10])
    with pytest.raises(ValueError, match='spin must be in'):
        ServoLoop(0.001, lambda n, t: None, spin=0.001)
    with pytest.raises(ValueError, match='spin must be in'):
        ServoLoop(0.001, lambda n, t: None, spin=-1e-6)
