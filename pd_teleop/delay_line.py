"""An emulated link at the receiving site: each peer message held for a delay. No ROS.

A ``DelayLine`` stands between a site's reception of its peer's messages (poses, link
packets) and its servo samples. ``put(stamp_ns, item)`` takes a message stamped by its
sender [ns, the wall clock both sites share]: it is lost with probability ``loss``, else
due at

    due = stamp + d + u,        u ~ U(0, jitter),

d the set delay (a later change of it approached at ``SLEW`` ns per ns of stamps, so that
the peer's motion never jumps). ``take(now_ns)``, once per servo sample, returns the
messages due within half a period of now, in stamp order: each is released in the sample
nearest its due instant (a jittered one can overtake an older one, which the site then
drops as reordered). The draws come from ``numpy.random.default_rng([seed, stream])``, one
per message in the order put (loss, then jitter), so a run is deterministic for its messages.

The delay as delivered is release - stamp, on the receiver's clock (``delivered``, for
every message taken), and its error release - due (``error``, ``recent_error``: the last
``WINDOW``). A site that samples once per period T can deliver an age only on its sample
grid: two sites half a sample apart (``PhaseLock``'s default) deliver (k + 1/2) T each
way; ``grid_delay`` is the delay on the half-sample grid nearest the set one, whose phase
(``grid_delay % T``) the following site locks to, so both ways are delivered within T/4.
"""
import heapq
from collections import deque

import numpy as np

from .servo import LatencyStats, sorted_percentile

SLEW = 0.1        #: a new delay is approached at this many ns per ns of stamps (0.1 ms/ms)
WINDOW = 1000     #: releases kept for the recent error (1 s of poses at 1 kHz)


def grid_delay(delay_ns, period_ns):
    """The one-way age nearest ``delay_ns`` [ns] that two sites sampling every ``period_ns``
    in a fixed phase deliver both ways: a whole number of half periods, at least one (the
    exchange's own half sample). grid_delay(2.2e6, 1e6) = 2e6; grid_delay(0, 1e6) = 5e5."""
    half = period_ns // 2
    return max(1, round(delay_ns / half)) * half


class DelayLine:
    """One direction of an emulated link, at the receiver (module docstring); period_ns: the
    servo period [ns]; stream: which of a site's lines (its own draws)."""

    def __init__(self, period_ns, stream=0):
        self.period_ns, self.stream = int(period_ns), stream
        self.delay_ns = self.jitter_ns = 0
        self.loss, self.seed, self.rng = 0.0, None, None
        self._delay = 0.0              # the delay applied now [ns] (approaching delay_ns)
        self._stamp = None             # the newest stamp put
        self._queue, self._n = [], 0   # (due, n, stamp, item)
        self.restart()

    def restart(self):
        """The figures from now on (a new setting, an engagement)."""
        #: the delivered delay [ns] less ``base_ns`` (a histogram spans 50 ms: it starts a sample
        #: below the set delay), and |release - due| [ns]
        self.base_ns = max(0, self.delay_ns - self.period_ns)
        self.delivered, self.error = LatencyStats(), LatencyStats()
        self.recent_error = deque(maxlen=WINDOW)                    #: |release - due| [ns]
        self.late = 0        #: released more than half a period after due (arrived late, or
        #                      the receiver's samples were)
        self.lost = 0        #: dropped by the loss draw

    def set(self, delay_ns, jitter_ns, loss, seed):
        """A new setting, for the messages put from now on (the figures restart)."""
        new = (int(delay_ns), int(jitter_ns), float(loss))
        old, (self.delay_ns, self.jitter_ns, self.loss) = (self.delay_ns, self.jitter_ns, self.loss), new
        if new != old:
            self.restart()
        if seed != self.seed:
            self.seed, self.rng = seed, np.random.default_rng([int(seed), self.stream])

    @property
    def active(self):
        """True while set, or still slewing or holding messages (the site then puts into it)."""
        return bool(self.delay_ns or self.jitter_ns or self.loss or self._delay or self._queue)

    @property
    def queued(self):
        return len(self._queue)

    def put(self, stamp_ns, item):
        """A received message stamped ``stamp_ns``; False if the loss draw dropped it."""
        if self.loss and self.rng.random() < self.loss:
            self.lost += 1
            return False
        if self._stamp is None:                     # the first message: the setting at once
            self._delay, self._stamp = float(self.delay_ns), stamp_ns
        step = SLEW * max(0, stamp_ns - self._stamp)
        self._delay += min(step, max(-step, self.delay_ns - self._delay))
        self._stamp = max(self._stamp, stamp_ns)
        u = self.rng.uniform(0.0, self.jitter_ns) if self.jitter_ns else 0.0
        heapq.heappush(self._queue, (stamp_ns + int(self._delay + u), self._n, stamp_ns, item))
        self._n += 1
        return True

    def take(self, now_ns):
        """[(item, due_ns)] released in the servo sample at ``now_ns``, in stamp order."""
        q, out, half = self._queue, [], self.period_ns // 2
        while q and q[0][0] <= now_ns + half:
            due, _, stamp, item = heapq.heappop(q)
            out.append((stamp, due, item))
            err = abs(now_ns - due)
            self.late += now_ns - due > half
            self.delivered.add(now_ns - stamp - self.base_ns)
            self.error.add(err)
            self.recent_error.append(err)
        out.sort(key=lambda e: e[0])
        return [(item, due) for _, due, item in out]

    def figures(self):
        """{min, p50, p99, max} of the delivered delay and {error_p99, recent_error_p99} [s]
        since the figures restarted (percentiles to 10 µs; more than 49 ms above the set delay:
        the max); None before a release."""
        d, b = self.delivered, self.base_ns * 1e-9
        if not d.n:
            return None
        return {'min': d.min_ns * 1e-9 + b, 'p50': d.percentile(50) + b, 'p99': d.percentile(99) + b,
                'max': d.max_ns * 1e-9 + b, 'error_p99': self.error.percentile(99),
                'recent_error_p99': sorted_percentile(sorted(self.recent_error), 99) * 1e-9}
