"""The delay-robust mode: passive set-position modulation with an energy tank (``mode='pspm'``).

The P+d coupling (12) is passive only without delay: with the peer's pose arriving T seconds
late, the spring at each site pulls its arm toward a *moving, old* set-position, and a
moving set-position does work on the spring that nothing accounts for. Split the proof's
storage per site, S_i = 1/2 x_dot^T M_i x_dot + 1/2 d_i |y_dot_i|^2 + W_i, with
W_i = 1/2 k_i |p_i - p_bar|^2 + k_i [(1 - eta~)^2 + |beta~|^2] the spring to the set-position
(p_bar, xi_bar) (``control.coupling_energy``; per axis, k_i and d_i are pairs: ``control``).
Along (14), as in the proof of Proposition 1,

    dS_i/dt = -d_i y_dot^T Lambda_i y_dot  +  (dW_i/dt caused by the set-position moving)
              + (human or environment power),

so the only source of energy is the jump of the set-position. Passive set-position
modulation (Lee and Huang, "Passive-set-position-modulation framework for interactive
robotic systems", IEEE T-RO 26(2), 2010) lets the set-position follow the received peer pose
only as far as an energy tank E_i >= 0 pays for it, sample by sample:

    dW = W_i(x_i[k], received) - W_i(x_i[k], set[k-1])      computed from positions only
    set[k] = received                      if dW <= E      (E -= dW; a dW < 0 is credited)
             the point on the way to it with W_i(set[k]) - W_i(set[k-1]) = E    otherwise
    E += credit * d_i y_dot^T Lambda_i y_dot dt     the filter's dissipation (11), per sample

No velocity is measured: dW is computed from the poses, the dissipation from the filter
output the law already uses. Energy moves between the sites in packets (the two-layer idea
of Franken, Stramigioli, Misra, Secchi, Macchelli, IEEE T-RO 27(4), 2011): a site sends a
fraction ``share`` of its tank each sample; a packet carries the *cumulative* energy sent,
so a lost packet loses nothing (the next carries it) and a reordered, repeated or
smaller one adds nothing; the tank is capped at ``tank_max`` (excess dissipated), which
also bounds what a forged packet can give. Energy is created nowhere (in flight or lost it
is only missing), so delay, jitter and loss cannot make the coupling active; the torque is
always the law (12) toward a set-position between the old one and the received one (no
torque spike from a late or jumping pose).

The tank pays for every change of the spring's energy that the controller causes, not only
for the set-position's moves: a change of the stiffness the law applies (a gain change
slewed by the core, the engage ramp's rise) costs dK_p w_p + dK_o w_o, w_* the spring's
energy per unit of position and orientation stiffness at the own pose and the set-position
(``control.spring_parts``); the stiffness pair moves toward the one asked for only as far as
the tank pays (``stiffness``). Each coupling starts with the set-position at the site's own pose,
so an engagement creates no spring energy either; the set-position then walks toward the
peer as the tank pays. W is ``control.coupling_energy``: the law's own spring, the same for
either sign of a quaternion, so the tank and the law price one hemisphere.

The cost: the set-position lags the peer whenever the tank is short, so the arms feel less
stiff coupling and may rest apart (position drift) until dissipation refills the tank;
``credit`` < 1 counts only part of the filter's dissipation (the sampled law dissipates less
than the continuous proof says). Units: [m], unit quaternions, [J], [s]. No ROS here.
"""
import math

import numpy as np

from . import quaternion as quat
from .control import as_pair, coupling_energy, filter_weights, spring_parts

MODES = ('pd', 'pspm')   #: SiteCore modes: the paper's law, or the law toward a modulated set-position
TANK_MAX = 0.2           #: default tank capacity [J]
SHARE = 0.02             #: default fraction of the tank sent to the peer per sample [-]
CREDIT = 0.5             #: default fraction of the filter's dissipation credited to the tank [-]
BISECTIONS = 10          #: resolution of a partial set-position step, 2^-10 of the way

def check_mode(mode):
    """mode if it is one of ``MODES``, else ValueError naming it."""
    if mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    return mode


class SetPositionModulator:
    """One site's passive set-position modulation and energy tank (module docstring).

    Per coupled servo sample: ``set_position(k, p, xi, p_peer, xi_peer)`` gives the
    set-position (p_bar (3,) [m], xi_bar (4,)) and the stiffness pair K the law applies,
    then ``dissipated(d, Lambda, y_dot, dt)`` credits the filter's dissipation and ``send()``
    the cumulative energy for the outgoing packet; ``receive(session, energy)`` whenever a
    peer packet arrives; ``engage(p, xi)`` at each (re)coupling, at the own pose.

    Parameters
    ----------
    tank_max : capacity [J]. share : fraction of the tank sent per sample, in [0, 1].
    credit : fraction of the filter's dissipation credited, in [0, 1].
    """

    def __init__(self, tank_max=TANK_MAX, share=SHARE, credit=CREDIT):
        if not (math.isfinite(tank_max) and tank_max > 0.0):
            raise ValueError(f'tank_max must be finite and > 0 [J], got {tank_max}')
        if not 0.0 <= share <= 1.0:
            raise ValueError(f'share must be in [0, 1], got {share}')
        if not 0.0 <= credit <= 1.0:
            raise ValueError(f'credit must be in [0, 1], got {credit}')
        self.tank_max, self.share, self.credit = float(tank_max), float(share), float(credit)
        self.E = 0.0               #: tank level [J]
        self.sent = 0.0            #: cumulative energy sent to the peer [J]
        self.received = 0.0        #: cumulative energy accepted from the peer [J]
        self.spent = 0.0           #: cumulative energy paid for set-position and stiffness [J]
        self.credited = 0.0        #: cumulative dissipation and released spring energy [J]
        self.from_dissipation = 0.0   #: the part of it from the filter's dissipation [J]
        self.discarded = 0.0       #: energy dropped at the cap [J]
        self.fraction = 1.0        #: how far the last step went toward the received pose
        self.limited = 0           #: samples where the set-position stopped short
        self.lag = 0.0             #: |received position - set-position| of the last sample [m]
        self.stiffness = (0.0, 0.0)   #: (K_p, K_o) the spring has, paid for [N/m, N m]
        self._set = None           # (p_bar, xi_bar)
        self._peer_session = None
        self._peer_total = 0.0

    def engage(self, p, xi, stiffness=(0.0, 0.0)):
        """A new coupling at the own pose (p (3,) [m], xi (4,)): the set-position starts
        there and the spring at zero stiffness (no energy created). Or, taking over a coupling
        of mode pd, at its set-position (the peer's pose) with its stiffness: the spring's
        energy is the P+d coupling's, none created, none paid."""
        self._set = (np.array(p, dtype=float), np.array(xi, dtype=float))
        self.stiffness, self.fraction = tuple(map(float, stiffness)), 1.0

    def _pay(self, amount):
        """Take ``amount`` [J] from the tank (a negative amount is credited)."""
        if amount >= 0.0:
            self.E -= amount
            self.spent += amount
        else:
            self.credited += self._add(-amount)

    def _add(self, amount):
        room = self.tank_max - self.E
        accepted = min(amount, max(room, 0.0))
        self.discarded += amount - accepted
        self.E += accepted
        return accepted

    def set_position(self, k, p, xi, p_peer, xi_peer):
        """(p_bar, xi_bar, K): the set-position and the stiffness the law applies this sample.

        Own pose (p, xi), received (p_peer, xi_peer); k = (k_p, k_o) [N/m, N m] the stiffness
        the law asks for (its gain times the engage ramp). The stiffness first goes toward k
        as far as the tank pays, then the set-position toward the received pose at that
        stiffness.
        """
        p_peer = np.asarray(p_peer, dtype=float)
        xi_peer = quat.continuous(np.asarray(xi_peer, dtype=float), xi)
        if self._set is None:                     # not engaged: start at the own pose
            self.engage(p, xi)
        p0, xi0 = self._set
        xi0 = quat.continuous(xi0, xi_peer)
        w = spring_parts(p, xi, p0, xi0)          # the spring's energy per unit stiffness
        (K_p, K_o), (k_p, k_o) = self.stiffness, as_pair(k)
        cost = (k_p - K_p) * w[0] + (k_o - K_o) * w[1]
        f = 1.0 if cost <= self.E else self.E / cost    # the way toward k the tank pays for
        K = (float(K_p + f * (k_p - K_p)), float(K_o + f * (k_o - K_o)))
        self._pay(f * cost)
        self.stiffness = K
        W0 = K[0] * w[0] + K[1] * w[1]

        def at(s):
            xs = (1.0 - s) * xi0 + s * xi_peer
            return p0 + s * (p_peer - p0), xs / np.linalg.norm(xs)

        dW = coupling_energy(K, p, xi, p_peer, xi_peer) - W0
        if dW <= self.E:
            s, new = 1.0, (p_peer.copy(), xi_peer.copy())
        else:                                     # the furthest point the tank pays for
            lo, hi = 0.0, 1.0
            for _ in range(BISECTIONS):
                mid = 0.5 * (lo + hi)
                if coupling_energy(K, p, xi, *at(mid)) - W0 <= self.E:
                    lo = mid
                else:
                    hi = mid
            s, new = lo, at(lo)
            dW = coupling_energy(K, p, xi, *new) - W0
            self.limited += 1
        self._pay(dW)
        self._set = new
        self.fraction = s
        self.lag = float(np.linalg.norm(p_peer - new[0]))
        return new[0], new[1], K

    def dissipated(self, d, Lambda, y_dot, dt):
        """Credit ``credit`` y_dot^T D' Lambda y_dot dt [J] of the filter (11) for one sample,
        d = (d_p, d_o) (``control.filter_weights``)."""
        y_dot = np.asarray(y_dot, dtype=float)
        w = filter_weights(d) * np.asarray(Lambda)
        amount = self.credit * float(y_dot @ (w * y_dot)) * float(dt)
        if math.isfinite(amount) and amount > 0.0:
            accepted = self._add(amount)
            self.credited += accepted
            self.from_dissipation += accepted

    def send(self, samples=1):
        """Move ``share`` per sample of the tank, for ``samples`` samples since the last send,
        into the link: 1 - (1 - share)^samples of it. The cumulative total sent [J]."""
        amount = (1.0 - (1.0 - self.share) ** max(int(samples), 1)) * max(self.E, 0.0)
        self.E -= amount
        self.sent += amount
        return self.sent

    def receive(self, session, energy):
        """A peer's cumulative energy ``energy`` [J] of its run ``session``; the energy added [J].

        A new session (a restarted peer) sets the baseline and adds nothing; a total at or
        below the last one adds nothing; the tank stays at most ``tank_max``.
        """
        if not (math.isfinite(energy) and energy >= 0.0):
            raise ValueError(f'peer energy must be finite and >= 0 [J], got {energy}')
        if session != self._peer_session:
            self._peer_session, self._peer_total = session, float(energy)
            return 0.0
        gain = float(energy) - self._peer_total
        if gain <= 0.0:
            return 0.0
        self._peer_total = float(energy)
        accepted = self._add(gain)
        self.received += accepted
        return accepted
