"""What the two sites exchange besides the pose: the link packet and the round trip it times.

No ROS. ``LinkPacket`` travels each way (``SiteCore.link_packet``, ``offer_link``) in both
modes: its echo times the round trip (``DelayEstimator``, for the guard) and, in mode
``pspm``, it carries the energy sent to the peer's tank (``pd_teleop.passivity``).

Delay, with clocks that do not agree
------------------------------------
The two sites' clocks have an unknown offset (different machines), so a stamp from the peer
cannot be subtracted from our own time. Each site instead times a round trip on its own
clock only, as NTP does (Mills, RFC 5905, on-wire protocol without the offset part): every
sample it sends a ``LinkPacket`` with

    t_send   its own monotonic time,
    t_echo   the newest t_send received from the peer,
    hold     how long it held that echo before this send (on its own clock),

and a site that receives an echo of its own t_send computes

    rtt = t_receive - t_echo - hold        [s]

where t_receive and t_echo are both on its own clock and ``hold`` is a short interval on the
peer's (clock *rates* agree to parts per million; the offset cancels). The servo sampling
at both ends (a packet waits for the peer's next sample) is inside ``hold``, so ``rtt`` is
the transport of both ways plus at most one sample of reception quantisation per way. The
one-way delay is taken as rtt / 2 (a symmetric link); the guard uses a high quantile of the
recent round trips (``DelayEstimator``).

An echo is checked before use, so that not even the pinned peer (a faulty one) can steer the
estimate: its t_echo must lie within our own recent send times and not be older than the
newest echo already used (the peer always echoes the newest it has: an older one is a
replay, which would inflate the round trip), and its ``hold`` must not exceed what the peer
can have held, the longest interval between two of our recent sends plus ``HOLD_SLACK``
(our newest packet reached it at most that long before it sent; a larger hold would
shrink the round trip). An estimate with no round trip measured for ``STALE`` seconds is
no estimate (``round_trip(now)`` is None): the link went quiet.
"""
import math
import random
from collections import deque
from dataclasses import dataclass

import numpy as np

MAX_RTT = 5.0          #: round trips above this are implausible and ignored [s]
WINDOW = 1000          #: round trips kept for the estimate (1 s at 1 kHz)
QUANTILE = 0.95        #: quantile of the recent round trips the guard uses
HOLD_SLACK = 0.002     #: a peer's hold may exceed our send interval by this (its sampling) [s]
STALE = 2.0            #: no round trip for this long: no estimate [s]
SEND_WINDOW = 64       #: own sends whose longest interval bounds a peer's hold


@dataclass(frozen=True)
class LinkPacket:
    """What a site sends its peer besides the pose, once per sample (untrusted on receipt).

    session: random id of the sender's run (a restarted peer starts a new one); t_send [s]:
    sender's monotonic clock at sending; t_echo [s]: the newest ``t_send`` the sender has
    received from *us* (NaN before any), returned so we can time the round trip on our own
    clock; hold [s]: how long the sender held that echo before sending (its clock);
    energy [J]: cumulative energy the sender has put into the link toward us.
    """

    session: float
    t_send: float
    t_echo: float
    hold: float
    energy: float

    FIELDS = ('session', 't_send', 't_echo', 'hold', 'energy')

    def as_list(self):
        return [self.session, self.t_send, self.t_echo, self.hold, self.energy]

    @classmethod
    def from_list(cls, values):
        """A packet from 5 numbers; ValueError naming the field for anything implausible."""
        values = [float(v) for v in values]
        if len(values) != len(cls.FIELDS):
            raise ValueError(f'link packet needs {len(cls.FIELDS)} values {cls.FIELDS}, '
                             f'got {len(values)}')
        session, t_send, t_echo, hold, energy = values
        for name, v in (('session', session), ('t_send', t_send), ('hold', hold),
                        ('energy', energy)):
            if not math.isfinite(v):
                raise ValueError(f'link packet {name} must be finite, got {v}')
        if not (math.isnan(t_echo) or math.isfinite(t_echo)):
            raise ValueError(f'link packet t_echo must be finite or NaN, got {t_echo}')
        if hold < 0.0 or energy < 0.0:
            raise ValueError(f'link packet hold and energy must be >= 0, got {hold}, {energy}')
        return cls(session, t_send, t_echo, hold, energy)


def new_session():
    """A random session id (an integer below 2^31 held in a float, exact in float64)."""
    return float(random.SystemRandom().randrange(1, 2 ** 31))


class DelayEstimator:
    """Round-trip timing on the own clock from echoed send times (module docstring).

    ``outgoing(t, energy)`` builds the packet to send at own time t [s]; ``incoming(packet,
    t)`` takes a peer packet received at own time t and returns the round trip it measured
    [s] (None if it carried no usable echo).
    """

    def __init__(self, window=WINDOW, max_rtt=MAX_RTT, session=None):
        self.session = new_session() if session is None else float(session)
        self.max_rtt = float(max_rtt)
        self._rtts = deque(maxlen=int(window))
        self._echo = None           # (peer session, peer t_send, own reception time)
        self._first_send = None     # own time of the first packet sent
        self._last_send = None      # own time of the newest packet sent [s]
        self._gaps = deque()        # (index, gap) of recent send intervals, gaps decreasing
        self._sent = 0              # packets sent
        self._newest_echo = -math.inf    # the newest t_echo used [s]
        self.rejected = 0           #: packets with an implausible echo, hold or send time
        self.last_rtt_time = None   #: own time of the newest round trip measured [s]

    def outgoing(self, t, energy=0.0):
        """The ``LinkPacket`` to send at own time t [s] carrying the cumulative ``energy`` [J]."""
        if self._first_send is None:
            self._first_send = t
        if self._last_send is not None:           # the window's largest interval, kept as a
            gap, gaps = t - self._last_send, self._gaps   # decreasing deque (O(1) a packet)
            while gaps and gaps[-1][1] <= gap:
                gaps.pop()
            gaps.append((self._sent, gap))
            if gaps[0][0] <= self._sent - SEND_WINDOW:
                gaps.popleft()
        self._last_send = t
        self._sent += 1
        if self._echo is None:
            return LinkPacket(self.session, t, float('nan'), 0.0, float(energy))
        _, t_peer, t_rx = self._echo
        return LinkPacket(self.session, t, t_peer, max(0.0, t - t_rx), float(energy))

    def incoming(self, packet, t):
        """A peer packet received at own time t [s]; the round trip measured [s] or None."""
        echo = self._echo
        if echo is None or packet.session != echo[0] or packet.t_send > echo[1]:
            self._echo = (packet.session, packet.t_send, t)
        if math.isnan(packet.t_echo):
            return None
        rtt = t - packet.t_echo - packet.hold
        if (self._last_send is None or packet.t_echo < self._first_send
                or packet.t_echo > self._last_send or packet.t_echo < self._newest_echo
                or packet.hold > self.max_hold()
                or not 0.0 <= rtt <= self.max_rtt):
            self.rejected += 1
            return None
        self._newest_echo = packet.t_echo
        self._rtts.append(rtt)
        self.last_rtt_time = t
        return rtt

    def max_hold(self):
        """The longest hold a peer can honestly report [s]: our longest interval between two
        of the last ``SEND_WINDOW`` sends plus ``HOLD_SLACK`` (no bound before two sends)."""
        gaps = self._gaps
        return gaps[0][1] + HOLD_SLACK if gaps else math.inf

    @property
    def count(self):
        return len(self._rtts)

    def round_trip(self, now=None, quantile=QUANTILE, last=None):
        """The ``quantile`` of the recent round trips [s] (of the ``last`` ones only, if given);
        None before any, and when the newest is more than ``STALE`` older than own time
        ``now`` [s] (None: not checked)."""
        rtts = list(self._rtts)                         # one copy: the servo thread appends
        rtts, last = rtts[-last:] if last else rtts, self.last_rtt_time
        if not rtts or (now is not None and last is not None and now - last > STALE):
            return None
        return float(np.quantile(rtts, quantile))

    def median(self, now=None):
        return self.round_trip(now, 0.5)
