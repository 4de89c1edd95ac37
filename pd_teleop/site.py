"""One site's servo sample, apart from ROS: the code path of the node and of the experiment.

A ``SiteCore`` owns one site's servo sample of dt = 1/``rate_hz`` s. It is built with a
snapshot of the controller's table (``pd_teleop.site_params``), and ``configure(params)``
hands it the whole new one between samples. The owner (the site's real-time process, or
``pd_teleop.experiment``) calls, per sample at time t [s] of its own clock:

    pose = core.sense(t)          device -> q -> pose, Jacobian, filter (11), gravity; the
                                  pose (p, xi) to send, None when the device failed
    core.offer_peer(p, xi, stamp_ns, t)   per peer pose received (any number per sample)
    sample = core.act(t)          state -> engage ramp, gain slew -> law (12) -> limits -> tau
    core.sync()                   end of the sample (a simulated device advances by dt)

The coupling's condition is one ``State``, decided once per sample by ``_next_state`` (the
one place its transitions are written, in the order they apply: device lost, own stall,
failed measurement, disabled, held with a typed ``Cause``, peer pose missing or older than
``peer_timeout``, ramping, coupled). The rules (docs/safety.md, "What a site accepts"):
a stall longer than ``stall_threshold`` restarts the filter and drops the peer pose; a late
sample steps the filter through the samples it missed on a linear hold; every peer pose
passes ``plausibility.PoseCheck`` and its sender's ``pinning.SenderPin`` (another sender
holds the coupling until ``release``, an explicit ~/engage); each coupling starts with the
0.5 - 0.5 cos(pi s) ramp over ``engage_ramp`` s; k and d approach new values with
``GAIN_TAU``; a failed law gives gravity compensation for that sample. ``mode`` 'pd' is the
paper's law (12); 'pspm' couples to a set-position an energy tank pays for
(``pd_teleop.passivity``). Each sample sends a ``link.LinkPacket`` (``link_packet``: the
round trip's echo, the tank's energy) and takes the peer's (``offer_link``).

State read by other threads (diagnostics) is replaced whole, never mutated in place.
"""
import enum
import math
from dataclasses import dataclass

import numpy as np

from . import quaternion as quat
from .control import SiteController, coupling_energy, filter_weights
from .defaults import check_role
from .devices.base import DeviceError
from .link import DelayEstimator, LinkPacket
from .passivity import SetPositionModulator
from .phantom_model import TABLE_I_LOCAL, TABLE_I_REMOTE, gravity_eq16_urdf
from .pinning import SenderPin, gid_label
from .plausibility import CAUSES, PoseCheck
from .schedule import GainSchedule

#: columns of the energy row (``SiteCore.energy_row``, the node's ``~/energy``)
ENERGY_COLUMNS = ('kinetic', 'filter', 'W', 'coupled', 'saturated')
GAIN_TAU = 0.05   #: time constant with which k and d approach a new value [s]
#: refusal causes of peer poses counted in ``SiteCore.refused``
REFUSAL_CAUSES = CAUSES + ('publisher', 'malformed')
MAX_CATCH_UP = 10000     #: most filter samples stepped for one late sample
SCHEDULE_PERIOD = 0.1    #: how often a site looks its round trip up in the gain schedule [s]
#: the round trips of this last stretch decide the schedule's entry [s]: a longer round trip
#: shows in its 95th percentile after 5 % of it, a shorter one after 95 %
SCHEDULE_WINDOW = 0.5


class State(enum.Enum):
    """The coupling's condition at a site (``SiteCore.state``), with the text reported."""

    DISABLED = 'disabled (gravity only)'
    WAITING = 'waiting for a fresh peer pose (gravity only)'
    HELD = 'held until ~/engage (gravity only)'
    STALLED = 'own servo loop stalled (gravity only, restarting)'
    DEVICE_LOST = 'device lost (zero torque)'
    FALLBACK = 'law failed this sample (gravity only)'
    RAMPING = 'coupled, engage ramp under way'
    COUPLED = 'coupled'

    @property
    def coupled(self):
        return self in (State.RAMPING, State.COUPLED)


class Cause(enum.Enum):
    """Why the coupling is held until ~/engage (``SiteCore.cause``)."""

    POSE_PUBLISHER = 'a second publisher on the peer topic'
    LINK_PUBLISHER = 'a second publisher on the peer link topic'
    GRAPH = "the peer topics' publishers changed"
    CONTROLLER_SILENT = 'no word from the controller'


def engage_scale(phase):
    """Coupling scale in [0, 1] at ramp progress ``phase`` in [0, 1]: 0.5 - 0.5 cos(pi phase).

    C1, with zero slope at both ends. engage_scale(0) = 0, engage_scale(0.5) = 0.5,
    engage_scale(1) = 1.
    """
    phase = min(max(phase, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * phase)


def gains(params):
    """((k_p, k_o), (d_p, d_o)): the gains of (12) per axis (``control``) of a snapshot or of
    its dict (a run's recorded config)."""
    get = params.get if isinstance(params, dict) else params.__getattribute__
    return (float(get('k_p')), float(get('k_o'))), (float(get('d_p')), float(get('d_o')))


def gains_text(params):
    """'k_p=.., k_o=.., d_p=.., d_o=..' of ``gains(params)``, for logs and titles."""
    (k_p, k_o), (d_p, d_o) = gains(params)
    return f'k_p={k_p:g}, k_o={k_o:g}, d_p={d_p:g}, d_o={d_o:g}'


def gravity_model(kin, role, which):
    """The gravity compensation g_bar(q) (n,) [N m] of a site: 'urdf' (Pinocchio) or 'paper' (16)."""
    if which == 'urdf':
        return kin.gravity
    table = TABLE_I_LOCAL if check_role(role) == 'local' else TABLE_I_REMOTE
    return lambda q: gravity_eq16_urdf(q, table)


@dataclass(frozen=True)
class PeerPose:
    """A peer pose as accepted: p (3,) [m], xi (4,), reception time [s], stamp [ns]."""

    p: np.ndarray
    xi: np.ndarray
    received: float
    stamp_ns: int


def _quiet(level, text):
    """Default log sink of a core: nothing."""


class SiteCore:
    """One site: a device, its kinematics, the controller and the rules of the module docstring.

    device : a ``pd_teleop.devices.base.Device`` (started by the owner); kin : the
    ``ArmKinematics`` of its URDF; params : a snapshot of ``site_params.controller_table``
    (role, rate, gains, limits, mode, timeouts); check : the ``PoseCheck`` of peer poses
    (default: finite, unit and stamp order only); log : callable(level, text), level 'info',
    'warn' or 'error', for the site's events.
    """

    def __init__(self, device, kin, params, check=None, log=None):
        self.device, self.kin, self.params = device, kin, params
        self.role = check_role(params.role)
        self.dt = 1.0 / params.rate_hz
        self.ctrl = SiteController(kin, self.role, *gains(params), params.Lambda, self.dt,
                                   params.tau_max, gravity=gravity_model(kin, self.role,
                                                                         params.gravity))
        self.log = log or _quiet
        self._gain_target = (self.ctrl.k, self.ctrl.d)
        self.pose_check = check or PoseCheck(max_speed=None, future_tolerance=None)
        self.pose_check.expiry = params.peer_timeout
        self.state, self.cause = State.WAITING, None   #: the coupling's condition, a hold's cause
        self.hold_detail = ''         #: the hold's details (who, what)
        self.peer = None              #: newest accepted ``PeerPose`` (or None)
        #: peer poses refused, by cause (keys fixed: safe to copy from another thread)
        self.refused = dict.fromkeys(REFUSAL_CAUSES, 0)
        self.last_refusal = None      #: (cause, detail) of the newest refusal
        self.pose_pin, self.link_pin = SenderPin(), SenderPin()   #: the peer's senders
        #: {gid: node name} of the senders the owner's graph check saw: names them in refusals
        #: (replaced whole, never changed in place)
        self.sender_names = {}
        self.stalls = 0               #: own-loop stalls that decoupled
        self.longest_gap = 0.0        #: longest gap between two samples seen [s]
        self._t_sense = None
        #: largest per-sample change of the commanded torque, max_j |tau_j[k] - tau_j[k-1]|
        #: [N m], over coupled samples (re-couplings included, the drop of a decoupling not),
        #: since the owner last set it to 0 (diagnostics)
        self.torque_step_max = 0.0
        self._tau_prev = None
        self._u_prev = None           # the last sample's pose (p (3,), xi (4,)): the filter input
        self.caught_up = 0            #: filter samples stepped for missed deadlines
        self._last_decoupling = None  # the state and detail the coupling last ended with
        self.device_error = None      #: text of the device's failure, None while it reads
        self.last = None              #: ``StepResult`` of the last sample that computed one
        self.q = None                 #: joint positions of the last sample read [rad]
        self.samples = 0              #: samples sensed
        self._phase = 0.0             # engage ramp progress in [0, 1]
        self._rate = 1.0              # ramp progress per sample of the running ramp
        self._sensed = False
        self._stalled_gap = None      # a stall found by sense, for this sample's state
        self._reference = None        # (device reference position, model position) at start
        self.tank = self._new_tank() if params.mode == 'pspm' else None
        self._schedule = None         # the ``GainSchedule`` (loaded when first followed)
        #: (scale, rho, round trip [s]) of the gain schedule's entry in use; None: not followed
        self.scheduled = None
        self._t_schedule = -math.inf
        self._pose = None
        self.delay = DelayEstimator()
        self.rejected_link = 0        #: peer link packets dropped (implausible, other sender)
        self._link_sample = None      # ``samples`` at the last link packet

    @property
    def mode(self):
        """'pspm' while the tank modulates the set-position (the row, or the gain schedule where
        no P+d gains are stable), else 'pd'."""
        return 'pd' if self.tank is None else 'pspm'

    def _new_tank(self):
        p = self.params
        return SetPositionModulator(p.tank_max, p.tank_share, p.tank_credit)

    # --- configuration (owner's thread, between samples) ---------------------------------------
    def configure(self, params):
        """The whole new snapshot (validated by its table); the fixed rows stay as built."""
        old, self.params = self.params, params
        if (gains(params) != gains(old) or params.gain_schedule != old.gain_schedule) \
                and not params.gain_schedule:       # approached over GAIN_TAU: no step
            self._gain_target = gains(params)
        if not params.gain_schedule:
            self.scheduled = None
        self._t_schedule = -math.inf                 # the schedule looked up at the next sample
        if params.Lambda != old.Lambda:
            self.ctrl.set_gains(Lambda=params.Lambda)
        if params.tau_max != old.tau_max:
            self.ctrl.set_tau_max(params.tau_max)
        self.pose_check.expiry = params.peer_timeout

    @property
    def coupled(self):
        """The coupling was applied in the last sample."""
        return self.state.coupled

    def hold(self, cause, detail=''):
        """Hold the coupling off until ``release`` (a ``Cause``, with its details)."""
        if self.cause is None:
            self.cause, self.hold_detail = Cause(cause), str(detail)

    def release(self, pin=None, link_pin=None):
        """Lift a hold (an explicit engage): pin ``pin`` for the poses and ``link_pin`` for the
        link packets (None: the next accepted sender), forget the pose reference (the next
        pose is checked on its own)."""
        self.cause, self.hold_detail = None, ''
        self.pose_pin.release(pin)
        self.link_pin.release(link_pin)
        self.peer = None
        self.pose_check.forget()

    # --- the peer ------------------------------------------------------------------------------
    def _from(self, pin, sender):
        names = self.sender_names
        return f'from {gid_label(sender, names)}, pinned {gid_label(pin.pinned, names)}'

    def offer_peer(self, p, xi, stamp_ns, t, frame_id=None, now_ns=None, sender=None):
        """A peer pose received at time t [s] (p (3,) [m], xi (4,), its stamp [ns]).

        frame_id: its header frame; now_ns: the local wall clock [ns]; sender: who sent it
        (the publisher's GID; None: not known, no pinning). Returns None if accepted, else
        the cause of the refusal (``REFUSAL_CAUSES``); ``last_refusal`` has the details.
        """
        if not self.pose_pin.accepts(sender):
            detail = self._from(self.pose_pin, sender)
            self.hold(Cause.POSE_PUBLISHER, detail)
            return self._refuse('publisher', detail)
        cause = self.pose_check.check(p, xi, stamp_ns, t, frame_id=frame_id, now_ns=now_ns)
        if cause is not None:
            return self._refuse(cause, self.pose_check.detail)
        if self.cause is None:
            self.pose_pin.pin(sender)
        self.peer = PeerPose(np.asarray(p, dtype=float), np.asarray(xi, dtype=float), t,
                             int(stamp_ns))
        return None

    def refuse_malformed(self, detail):
        """Count a peer message that could not be decoded as a pose (cause 'malformed')."""
        return self._refuse('malformed', detail)

    def _refuse(self, cause, detail):
        self.refused[cause] += 1
        self.last_refusal = (cause, detail)
        return cause

    def peer_age(self, t):
        """Seconds since the held peer pose arrived (None without one)."""
        peer = self.peer
        return None if peer is None else t - peer.received

    # --- the sample ----------------------------------------------------------------------------
    def sense(self, t):
        """Read the device and measure; the pose (p, xi) to send, or None (device failed)."""
        self._sensed = False
        gap = None
        if self._t_sense is not None:
            gap = t - self._t_sense
            self.longest_gap = max(self.longest_gap, gap)
            if gap > self.params.stall_threshold:
                self._stall(gap)
                gap = None
        self._t_sense = t
        try:
            q = self.device.read_positions()
        except DeviceError as exc:
            self._device_lost(exc)
            return None
        if self.device_error is not None:
            self.log('info', f'device reading again (was: {self.device_error})')
            self.device_error = None
            self._restart()
            gap = None
        self.q = q
        self.samples += 1
        try:
            if gap is not None and gap > 1.5 * self.dt and self._u_prev is not None:
                self._catch_up(q, gap)
            pose = self.ctrl.sense(q)
        except (ValueError, FloatingPointError) as exc:
            self.log('error', f'measurement failed, gravity only: {exc}')
            self.ctrl.filter.reset()          # restarts from the next pose it can measure
            self._u_prev = None
            return None
        self._u_prev = pose                        # concatenated only for a catch-up
        self._sensed = True
        self._pose = pose                          # for the set-position modulation
        return pose

    def _catch_up(self, q, gap):
        """Step the filter through the n - 1 samples missed in ``gap`` seconds, its input
        interpolated linearly from the last [p; xi] to the one at q (first-order hold)."""
        n = min(int(round(gap / self.dt)), MAX_CATCH_UP)
        if n < 2:
            return
        p, xi = self.kin.pose(q)
        u0 = np.concatenate(self._u_prev)
        u1 = np.concatenate((p, quat.continuous(xi, u0[3:])))
        for k in range(1, n):
            self.ctrl.filter.update(u0 + (u1 - u0) * (k / n))
        self.caught_up += n - 1

    def _next_state(self, t):
        """This sample's ``State`` and the detail of a decoupled one: the transitions, in one
        place (module docstring's order)."""
        if self.device_error is not None:
            return State.DEVICE_LOST, f'device lost ({self.device_error})'
        if self._stalled_gap is not None:
            return State.STALLED, (f'own servo loop stalled {self._stalled_gap:.3f} s '
                                   f'(stall_threshold {self.params.stall_threshold:g} s)')
        if not self._sensed:
            return State.FALLBACK, 'measurement failed'
        if not self.params.enabled:
            return State.DISABLED, 'disabled'
        if self.cause is not None:
            return State.HELD, f'held: {self.cause.value} ({self.hold_detail})'
        peer = self.peer
        if peer is None or t - peer.received > self.params.peer_timeout:
            return State.WAITING, ('peer pose lost' if peer is None else
                                   f'peer pose {t - peer.received:.3f} s old')
        if self.coupled and self._phase >= 1.0:
            return State.COUPLED, ''
        return State.RAMPING, ''

    def _enter(self, state, detail):
        """Make ``state`` this sample's; log a coupling's start and end, start its ramp."""
        was = self.state
        if state.coupled and not was.coupled:
            ramp = self.params.engage_ramp
            # a ramp starts from zero coupling torque; without one (engage_ramp = 0, the
            # paper's step) the law applies in full from this first coupled sample
            self._phase, self._rate = (0.0, self.dt / ramp) if ramp > 0 else (1.0, 1.0)
            state = State.RAMPING if ramp > 0 else State.COUPLED
            if self.tank is not None:
                self.tank.engage(*self._pose)
            text = f' (engage ramp {ramp:g} s)' if ramp > 0 else ''
            self.log('info', f'coupled{text}' if self._last_decoupling is None else
                     f'coupled again{text} after: {self._last_decoupling}')
        elif was.coupled and not state.coupled:
            self._last_decoupling = detail
            if state is not State.DEVICE_LOST:        # the loss itself was logged
                self.log('warn', 'decoupled: ' + detail)
        self.state = state

    def act(self, t):
        """Compute and write this sample's torque; the ``StepResult`` (None without one).

        t: the time now [s], on the clock of ``sense``. A loop stopped between ``sense`` and
        ``act`` for more than ``stall_threshold`` (a SIGSTOP, a starved thread) acts on a
        reading that is stale and may hold a peer pose that arrived since: that is a stall
        too (decouple, gravity only, restart), or the coupling would come back at once,
        without the ramp.
        """
        if (self._sensed and self._t_sense is not None
                and t - self._t_sense > self.params.stall_threshold):
            self._stall(t - self._t_sense)
            self._t_sense = t                      # counted once, not again by the next sense
            self._sensed = False
        state, detail = self._next_state(t)
        self._stalled_gap = None
        self._enter(state, detail)
        if state is State.DEVICE_LOST:
            return None
        if not self._sensed:                       # q read but not measured: gravity only
            self.device.write_torques(self.ctrl.gravity_only(self.q))
            return None
        self._sensed = False
        self._follow_schedule(t)
        self._approach_gains()
        try:
            # the coupling's scale this sample: the spring and the damping the law applies
            # are scale k and scale d, and the tank accounts for exactly those
            scale = engage_scale(self._phase) if state.coupled else None
            if self._tank_wanted() != (self.tank is not None):
                self._switch_mode(scale)
            if state.coupled:
                p_set, xi_set, K = self._set_position(self.peer, scale)
                res = self.ctrl.act(p_set, xi_set, scale, K)
                self._phase = min(1.0, self._phase + self._rate)
                if self.tank is not None:
                    self.tank.dissipated(scale * np.asarray(self.ctrl.d), self.ctrl.filter.Lambda,
                                         res.y_dot, self.dt)
            else:
                res = self.ctrl.act()
        except (ValueError, FloatingPointError) as exc:
            self.log('error', f'servo step failed, gravity only: {exc}')
            self._enter(State.FALLBACK, f'servo step failed: {exc}')
            self.device.write_torques(self.ctrl.gravity_only(self.q))
            return None
        self.device.write_torques(res.tau)
        tau = res.tau.tolist()                     # the largest joint's change, on floats
        if self._tau_prev is not None and state.coupled:
            step = max(abs(a - b) for a, b in zip(tau, self._tau_prev))
            if step > self.torque_step_max:
                self.torque_step_max = step
        self._tau_prev = tau
        self.last = res
        if self._reference is None:
            ref = self.device.reference_position()
            if ref is not None:
                self._reference = (ref.copy(), res.p.copy())
        return res

    def sync(self):
        """End of the sample: the device advances by dt (a simulator) or does nothing."""
        self.device.sync(self.dt)

    def _stall(self, gap):
        """Own loop stalled ``gap`` seconds: this sample is ``STALLED``; restart the filter,
        drop the peer pose."""
        self.stalls += 1
        self._stalled_gap = gap
        self._restart()

    def _restart(self):
        """Forget what a gap in the samples made stale: the filter, the last input, the peer."""
        self.ctrl.filter.reset()
        self._u_prev = None
        self.peer = None
        self.pose_check.forget()

    def zero_torque(self):
        """Command zero torque now (shutdown, a failed loop); errors are the device's."""
        self.state = State.DISABLED
        self.device.write_torques(np.zeros(self.kin.nq))

    @property
    def ramping(self):
        """True while an engage ramp runs (the torque is not yet the law's)."""
        return self.coupled and self._phase < 1.0

    @property
    def slewing(self):
        """True while k or d still approach their targets."""
        return (self.ctrl.k, self.ctrl.d) != self._gain_target

    # --- delay-robust mode and link ----------------------------------------------------------
    def _set_position(self, peer, scale):
        """(p_set, xi_set, K): the pose the law couples to and the stiffness pair it applies:
        the peer's and None (``scale`` times the gains, 'pd'), or the modulated ones ('pspm':
        the tank pays for the set-position's moves and for every change of the stiffness,
        the gain's slew and the engage ramp included)."""
        if self.tank is None:
            return peer.p, peer.xi, None
        k_p, k_o = self.ctrl.k
        return self.tank.set_position((scale * k_p, scale * k_o), self._pose[0], self._pose[1],
                                      peer.p, peer.xi)

    def link_packet(self, t):
        """The ``LinkPacket`` to send with this sample's pose (own time t [s]); any number of
        samples apart (the tank sends its share for each sample since the last packet)."""
        tank, last = self.tank, self._link_sample
        self._link_sample = self.samples
        n = 1 if last is None else self.samples - last
        energy = 0.0 if tank is None else (tank.send(n) if self.coupled else tank.sent)
        return self.delay.outgoing(t, energy)

    def offer_link(self, values, t, sender=None):
        """A peer link packet (a ``LinkPacket`` or its 5 values) received at own time t [s].

        sender: the publisher's GID (None: not known, no pinning), pinned as the poses' is:
        a packet from another sender is dropped and holds the coupling off until ``release``
        (its echo would fake the round trip the guard predicts with, its energy would fill
        the tank of 'pspm'). Returns None if used, else the reason it was dropped.
        """
        if not self.link_pin.accepts(sender):
            self.rejected_link += 1
            reason = 'link packet ' + self._from(self.link_pin, sender)
            self.hold(Cause.LINK_PUBLISHER, reason)
            return reason
        try:
            packet = values if isinstance(values, LinkPacket) else LinkPacket.from_list(values)
            self.delay.incoming(packet, t)
            if self.tank is not None:
                self.tank.receive(packet.session, packet.energy)
        except (ValueError, TypeError) as exc:
            self.rejected_link += 1
            return str(exc)
        if self.cause is None:
            self.link_pin.pin(sender)                  # the first sender of a valid packet
        return None

    def _tank_wanted(self):
        return self.params.mode == 'pspm' or (self.scheduled is not None
                                              and self.scheduled[0] is None)

    def _follow_schedule(self, t):
        """Every ``SCHEDULE_PERIOD``, with ``gain_schedule``: the entry of the round trip measured
        over the last ``SCHEDULE_WINDOW`` (``schedule.GainSchedule``), its gains the slew's
        target, none the delay-robust mode's cue. Without a round trip (none yet, or stale)
        the gains stay."""
        p = self.params
        if not p.gain_schedule or t - self._t_schedule < SCHEDULE_PERIOD:
            return
        self._t_schedule = t
        rtt = self.delay.round_trip(t, last=int(SCHEDULE_WINDOW * p.link_rate_hz))
        if rtt is None:
            return
        self._schedule = self._schedule or GainSchedule.load(self.role)
        (scale, rho), old = self._schedule.at(rtt), self.scheduled
        if scale is not None:
            self._gain_target = self._schedule.gains(scale)
        self.scheduled = (scale, rho, rtt)
        if old is None or old[0] != scale:
            self.log('info', f'gain schedule at a round trip of {rtt * 1e3:.1f} ms: ' + (
                'no P+d gains predicted stable, the delay-robust mode' if scale is None else
                f'{scale:g} x the shipped gains, predicted rho {rho:.4f}'))

    def _switch_mode(self, scale):
        """Into or out of the tank's set-position modulation (``_tank_wanted``), without a
        torque step: coupled, the tank starts at the pose and the stiffness the law couples to
        now (no energy made, none spent), and ends only in a sample whose set-position reached
        the peer's pose at the full stiffness (the law's torque the same either way)."""
        if self.tank is None:
            self.tank = self._new_tank()
            if scale is not None:
                k_p, k_o = self.ctrl.k
                self.tank.engage(self.peer.p, self.peer.xi, (scale * k_p, scale * k_o))
        elif scale is not None and not (self.tank.fraction == 1.0 and np.allclose(
                self.tank.stiffness, np.multiply(scale, self.ctrl.k), rtol=1e-9, atol=0.0)):
            return
        else:
            self.tank = None
        self.log('info', f'mode {self.mode}' + (' (coupled: no torque step)' if scale is not None
                                                else ''))

    def _approach_gains(self):
        target, now = self._gain_target, (self.ctrl.k, self.ctrl.d)
        if now != target:
            a = min(1.0, self.dt / GAIN_TAU)
            new = tuple(tuple(g + a * (t - g) for g, t in zip(*pair)) for pair in zip(now, target))
            if all(abs(g - t) <= 1e-9 * t for pair in zip(new, target) for g, t in zip(*pair)):
                new = target
            self.ctrl.set_gains(k=new[0], d=new[1])

    def _device_lost(self, exc):
        if self.device_error is None:
            self.log('info' if self.samples == 0 else 'error',
                     f'waiting for the device: {exc}' if self.samples == 0 else
                     f'device lost, zero torque, not sending the pose: {exc}')
        self.device_error = str(exc)
        try:
            self.device.write_torques(np.zeros(self.kin.nq))
        except Exception as err:  # noqa: BLE001 - the device is already failing
            self.log('error', f'zero torque could not be written: {err}')

    # --- what the site reports -----------------------------------------------------------------
    def velocity_estimate(self, res):
        """[v; omega] (6,) [m/s, rad/s], world frame, from the filter output of ``res``.

        y_dot ~ [v; xi_dot] / lambda below lambda (11), and omega = 2 U(xi)^T xi_dot (8).
        """
        lam = self.ctrl.filter.Lambda
        v = lam[:3] * res.y_dot[:3]
        w = 2.0 * quat.U(res.xi).T @ (lam[3:] * res.y_dot[3:])
        return np.concatenate((v, w))

    def peer_orientation(self, res):
        """The peer orientation of ``res`` as the law used it (or the held one, sign-matched)."""
        if res.coupled:
            return res.xi_peer
        return None if self.peer is None else quat.continuous(self.peer.xi, res.xi)

    def energy_row(self, res):
        """[kinetic, filter, W, coupled, saturated] (``ENERGY_COLUMNS``) of ``res`` [J, J, J, -, -].

        kinetic: 1/2 q_dot^T M q_dot where the device knows it (NaN otherwise); filter:
        1/2 y_dot^T D' y_dot (``control.filter_weights``); W: the coupling potential of the proof with the live k (NaN
        without a peer pose).
        """
        xi_peer = self.peer_orientation(res)
        W = (coupling_energy(self.ctrl.k, res.p, res.xi, self.peer.p, xi_peer)
             if xi_peer is not None else float('nan'))
        return [float(self.device.kinetic_energy()),
                float(0.5 * res.y_dot @ (filter_weights(self.ctrl.d) * res.y_dot)), float(W),
                float(res.coupled), float(res.saturated)]

    def kinematics_mismatch(self):
        """|(p_dev - p_dev,0) - (p - p_0)| [m]: the device's own wrist point against the URDF
        kinematics, both as displacements since the first sample (None if the device has no
        reference position, e.g. anything but the PHANTOM's HD transform)."""
        ref, last = self._reference, self.last
        now = self.device.reference_position()
        if ref is None or last is None or now is None:
            return None
        return float(np.linalg.norm((now - ref[0]) - (last.p - ref[1])))
