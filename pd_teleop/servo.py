"""A fixed-rate servo loop in a thread of its own, with period statistics. No ROS.

The loop wakes at absolute deadlines t0 + n T (``time.monotonic_ns``), so a late wake-up
does not shift the following ones. A tick that ends after the next deadline is an overrun:
the next tick starts at once, late; deadlines that passed wholly during the overrun are
skipped (no burst of catch-up ticks) and counted as missed.

Timing is kept as a histogram of the measured periods (start-to-start, 10 µs bins up to
50 ms, one overflow bin), so percentiles over a whole session cost O(1) memory, plus a
window of the last ``window`` periods for "right now" figures.
"""
import contextlib
import gc
import os
import sys
import threading
import time
from collections import deque

import numpy as np

BIN_NS = 10_000           #: histogram bin width [ns] (10 µs)
N_BINS = 5_000            #: 50 ms of bins, then one overflow bin
SWITCH_INTERVAL = 1e-4    #: interpreter thread switch interval for a servo loop [s]


def prepare_interpreter(switch_interval=SWITCH_INTERVAL):
    """Before a servo loop starts: lower the thread switch interval (a woken thread waits for
    the GIL up to it: 5 ms by default) and ``gc.freeze()`` the start-up objects."""
    if switch_interval is not None and sys.getswitchinterval() > switch_interval:
        sys.setswitchinterval(switch_interval)
    gc.freeze()


def count_over(hist, threshold_ns):
    """Entries of a ``BIN_NS`` histogram in bins starting at or above ``threshold_ns``: with
    10 µs bins, "periods > 2 ms" to the bin width (a period of 2.000-2.009 ms counts)."""
    return int(hist[min(int(threshold_ns) // BIN_NS, N_BINS):].sum())


def sorted_percentile(values, q):
    """q-th percentile (0..100) of sorted ``values`` (NaN when empty), interpolated linearly
    as ``np.percentile``'s default, which it replaces in the 1 Hz diagnostics: its first call
    imports ``numpy.ma`` (8-17 ms holding the interpreter lock, beside a running servo loop)."""
    m = len(values)
    if m == 0:
        return float('nan')
    h = (m - 1) * q / 100.0
    i = int(h)
    lo = float(values[i])
    return lo if i + 1 >= m else lo + (float(values[i + 1]) - lo) * (h - i)


class LatencyStats:
    """Histogram of latencies [ns] (``BIN_NS`` bins, one overflow bin) with p50/p99/max: a
    sample's age at its use (the peer pose's stamp to the servo sample that takes it); a
    negative age (clocks of two machines) counts as 0 in the histogram, and as is in min."""

    def __init__(self):
        self.hist = np.zeros(N_BINS + 1, dtype=np.int64)
        self.n = self.max_ns = self.min_ns = 0

    def add(self, ns):
        self.hist[min(max(ns, 0) // BIN_NS, N_BINS)] += 1
        if self.n == 0 or ns < self.min_ns:
            self.min_ns = ns
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile(self, q):
        """q-th percentile (0..100) [s], to the bin width (upper bin edge); NaN when empty."""
        if self.n == 0:
            return float('nan')
        cum = np.cumsum(self.hist)
        i = int(np.searchsorted(cum, np.ceil(q / 100.0 * self.n)))
        return min((i + 1) * BIN_NS, self.max_ns) * 1e-9 if i < N_BINS else self.max_ns * 1e-9

    def summary(self):
        """{'n', 'p50_s', 'p99_s', 'max_s'} [count, s]."""
        return {'n': self.n, 'p50_s': self.percentile(50), 'p99_s': self.percentile(99),
                'max_s': self.max_ns * 1e-9 if self.n else float('nan')}


class PeriodStats(LatencyStats):
    """Histogram (``LatencyStats``'s) and recent window of loop periods [ns]."""

    def __init__(self, period_ns, window=1000):
        super().__init__()
        self.period_ns = int(period_ns)
        self.window = np.zeros(int(window), dtype=np.int64)
        self.overruns = 0     #: ticks that started more than one period late
        self.missed = 0       #: deadlines skipped because of overruns
        #: waits longer than two periods found and cut short (the clock stepped; ServoLoop)
        self.deadline_resets = 0
        #: CPU time of the loop's thread per wall time over the last window (NaN until known)
        self.cpu_share = float('nan')
        self._cpu_ref = None

    def sample_cpu(self, now_ns):
        """Called by the loop's own thread once a window: updates ``cpu_share``."""
        cpu = time.thread_time_ns()
        if self._cpu_ref is not None:
            cpu0, wall0 = self._cpu_ref
            self.cpu_share = (cpu - cpu0) / max(1, now_ns - wall0)
        self._cpu_ref = (cpu, now_ns)

    def add(self, period_ns):
        self.window[self.n % self.window.size] = period_ns
        super().add(period_ns)

    def recent(self):
        """Periods of the last window [s] (fewer at start-up)."""
        m = min(self.n, self.window.size)
        return np.sort(self.window[:m]) * 1e-9 if m else np.zeros(0)

    def summary(self):
        """Dict of timing figures [s, Hz, counts] over the whole run and the recent window."""
        recent = self.recent()
        rate = 1.0 / recent.mean() if recent.size else float('nan')
        return {
            'periods': self.n,
            'rate_hz': rate,
            'p50_s': self.percentile(50), 'p99_s': self.percentile(99), 'max_s': self.max_ns * 1e-9,
            'recent_p99_s': sorted_percentile(recent, 99),
            'recent_max_s': float(recent[-1]) if recent.size else float('nan'),
            'overruns': self.overruns, 'missed': self.missed,
            'deadline_resets': self.deadline_resets,
            'over_1_5ms': count_over(self.hist, 1_500_000),   # periods > 1.5 ms (bin width)
            'over_2ms': count_over(self.hist, 2_000_000),     # periods > 2 ms
            'cpu_share': self.cpu_share,
        }


class PhaseLock:
    """Hold a loop's samples a set time after a peer loop's samples (cross-site latency).

    Free-running loops drift in phase: a pose waits 0 to one period T for the receiver's
    next sample. The follower site locks its phase instead: with a the age of the newest
    peer sample when taken (this loop's clock minus the peer's stamp),

        err = wrap(a - target)  in [-T/2, T/2),      shift = clip(-gain err, +-max_step)

    moves the next deadlines by ``shift`` (``ServoLoop.shift``): err <- (1 - gain) err. With
    target T/2 each site's pose is about T/2 old when the other uses it. A period changes
    by at most ``max_step`` (2 % by default), so the filter's (11) dt holds within that.
    Clocks offset from each other shift the phase held, never beyond the free-running ages.
    """

    def __init__(self, period_ns, target_ns=None, gain=0.05, max_step_ns=20_000):
        self.period_ns = int(period_ns)
        self.target_ns = self.period_ns // 2 if target_ns is None else int(target_ns)
        if not (0 < gain < 1 and max_step_ns > 0 and self.period_ns > 0):
            raise ValueError(f'phase lock needs 0 < gain < 1, max_step > 0 and a period > 0, '
                             f'got {gain}, {max_step_ns}, {period_ns}')
        self.gain, self.max_step_ns = float(gain), int(max_step_ns)
        self.error_ns = 0    #: the last phase error [ns]
        self.updates = 0     #: ages taken so far (0: the lock has not acted yet)

    def update(self, age_ns):
        """Deadline shift [ns] for the age [ns] of the newest peer sample just taken."""
        T = self.period_ns
        self.updates += 1
        self.error_ns = (int(age_ns) - self.target_ns + T // 2) % T - T // 2
        return max(-self.max_step_ns, min(self.max_step_ns, int(-self.gain * self.error_ns)))


class LoopLag:
    """A driver's count, per sample, of the age in samples of the reading its torque was
    computed from (``stability.LoopConfig.lag_l``).

    ``published(k, stamp_ns)``: the reading of sample k went out with this stamp, which the
    effort command answering it carries (``ros.topic_device``); ``applied(m, stamp_ns)``:
    sample m drives the arm with that command, at lag m - k (a held command counts each
    sample). ``counts[i]``: samples at lag i (the last bin: that many or more); ``unknown``:
    commands answering none of the last ``window`` readings (a zero stamp, another driver's).
    """

    BINS = 4

    def __init__(self, window=256):
        self._sent = {}                  # stamp [ns] -> sample k of the reading
        self._order = deque()
        self.window = int(window)
        self.counts = [0] * self.BINS
        self.unknown = 0

    def published(self, k, stamp_ns):
        self._sent[stamp_ns] = k
        self._order.append(stamp_ns)
        if len(self._order) > self.window:
            self._sent.pop(self._order.popleft(), None)

    def applied(self, m, stamp_ns):
        k = self._sent.get(stamp_ns)
        if k is None:
            self.unknown += 1
            return
        self.counts[min(self.BINS - 1, max(0, m - k))] += 1

    def summary(self):
        """{'loop_lag_0': samples, ..., 'loop_lag_3_or_more': samples, 'loop_lag_unknown': samples}"""
        out = {f'loop_lag_{i}': c for i, c in enumerate(self.counts[:-1])}
        out[f'loop_lag_{self.BINS - 1}_or_more'] = self.counts[-1]
        out['loop_lag_unknown'] = self.unknown
        return out


def raise_threads(match, priority):
    """SCHED_FIFO at ``priority`` for this process's threads whose name ``match(name)`` accepts:
    (raised names, refusal or None); no permission (root or CAP_SYS_NICE needed) is a refusal
    with the reason; a thread that ends meanwhile is skipped."""
    raised = []
    try:
        tasks = os.listdir('/proc/self/task')
    except OSError as exc:
        return raised, f'no /proc/self/task: {exc}'
    for tid in tasks:
        try:
            with open(f'/proc/self/task/{tid}/comm') as f:
                name = f.read().strip()
        except OSError:
            continue
        if not match(name):
            continue
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(int(priority)))
        except ProcessLookupError:
            continue
        except (PermissionError, OSError) as exc:
            return raised, str(exc)
        raised.append(name)
    return raised, None


def raise_this_thread(priority):
    """SCHED_FIFO ``priority`` for the calling thread, with ``SCHED_RESET_ON_FORK`` (a spawned
    process starts at normal scheduling; its threads inherit it, ``lower_this_thread`` undoes
    that); 0 leaves it. Returns the scheduling it got as text, a refusal too (not an error)."""
    if priority <= 0:
        return 'unchanged (priority 0)'
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(int(priority)))
    except (PermissionError, OSError, AttributeError) as exc:
        return f'SCHED_OTHER (SCHED_FIFO {priority} refused: {exc})'
    return f'SCHED_FIFO {priority}'


def lower_this_thread():
    """Normal scheduling for the calling thread (a worker started by a raised thread)."""
    with contextlib.suppress(PermissionError, OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class ServoLoop:
    """Call ``tick(n, t_ns)`` every ``period`` seconds from a dedicated thread.

    ``tick`` gets the tick count n and its start time (monotonic ns). An exception in ``tick``
    stops the loop, is kept in ``error`` and goes to ``on_error(exc)`` if given. ``stop()``
    ends the loop after the current tick and joins the thread.

    spin [s]: the thread sleeps until ``spin`` before each deadline, then waits for it busy
    (0: it sleeps to the deadline). A thread woken from a sleep starts up to 0.1-0.2 ms late
    on these virtual cores and runs slower; a busy wait starts the tick on time, for up to
    ``spin / period`` of a core (docs/performance.md).

    A wait longer than two periods means the clock stepped (the overrun catch-up then jumps
    the deadline ahead: a 1.05 s sleep was seen once on a loaded virtual machine); it is cut
    short, the deadline set to now, and counted (``stats.deadline_resets``). clock: the
    monotonic clock [ns]; sleep: the sleep [s] (a test may make both virtual).
    """

    def __init__(self, period, tick, name='servo', on_error=None, switch_interval=SWITCH_INTERVAL,
                 priority=0, spin=0.0, clock=time.monotonic_ns, sleep=time.sleep):
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f'servo period must be > 0 [s], got {period}')
        if not (np.isfinite(spin) and 0.0 <= spin < period):
            raise ValueError(f'servo spin must be in [0, period {period:g} s), got {spin}')
        self.spin_ns = int(round(spin * 1e9))
        self.period_ns = int(round(period * 1e9))
        self.tick, self.clock, self.sleep, self.on_error = tick, clock, sleep, on_error
        self.switch_interval = switch_interval
        self.stats = PeriodStats(self.period_ns)
        self.priority = int(priority)
        self.scheduling = 'SCHED_OTHER'   #: what the thread got (set when it starts)
        self.error = None
        self._shift_ns = 0
        self._stop = threading.Event()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self):
        """Start the thread; returns once it has set its scheduling (see ``scheduling``)."""
        prepare_interpreter(self.switch_interval)
        self._thread.start()
        self._started.wait(5.0)

    def stop(self, timeout=2.0):
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    def shift(self, ns):
        """Move the next deadlines by ns [ns] (positive: later); called from ``tick``."""
        self._shift_ns += int(ns)

    @property
    def running(self):
        return self._thread.is_alive()

    def _run(self):
        if self.priority > 0:                      # SCHED_FIFO if permitted
            self.scheduling = raise_this_thread(self.priority)
        self._started.set()
        T, spin, clock, sleep = self.period_ns, self.spin_ns, self.clock, self.sleep
        deadline, last, n = clock(), None, 0
        try:
            while not self._stop.is_set():
                now = clock()
                if deadline - now > 2 * T:             # the clock stepped (class docstring)
                    self.stats.deadline_resets += 1
                    deadline = now
                if deadline - spin - now > 0:
                    sleep((deadline - spin - now) * 1e-9)
                    now = clock()
                while now < deadline:                  # the busy wait of ``spin`` (if any)
                    now = clock()
                if last is not None:
                    self.stats.add(now - last)
                last = now
                self.tick(n, now)
                if n % 1000 == 0:
                    self.stats.sample_cpu(now)
                n += 1
                deadline += T
                if self._shift_ns:                 # a phase shift asked for by the tick
                    deadline += self._shift_ns
                    self._shift_ns = 0
                late = clock() - deadline
                if late > 0:                       # this tick overran the next deadline
                    skipped = late // T            # deadlines wholly passed are dropped
                    self.stats.overruns += 1
                    self.stats.missed += int(skipped)
                    deadline += skipped * T
        except Exception as exc:  # noqa: BLE001 - kept and reported; the owner decides
            self.error = exc
            if self.on_error is not None:
                self.on_error(exc)
