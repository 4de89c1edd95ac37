"""One site's servo sample, apart from ROS: the code path of the node and of the experiment.

A ``SiteCore`` owns what happens at one site in one servo sample of ``dt`` seconds. The
owner (the ``controller`` node's servo thread, or ``pd_teleop.experiment``) calls, per sample
at time t [s] of its own clock:

    pose = core.sense(t)          device read -> q -> pose, Jacobian, filter (11), gravity;
                                  the pose (p, xi) to send to the peer, or None when the
                                  device cannot be read (zero torque is written at once)
    core.offer_peer(p, xi, stamp_ns, t)   whenever a peer pose arrives (any number per sample)
    sample = core.act(t)          peer freshness -> engage ramp and gain slew -> law (12)
                                  -> limits -> fallbacks -> write tau; a ``StepResult``
    core.sync()                   end of the sample (a simulated device advances by dt)

Rules, in the order ``act`` applies them:

* **Device.** A ``DeviceError`` on reading makes the sample zero-torque with no pose sent
  (the peer then decouples too); the site reports it once and again when readings resume.
* **Peer.** The coupling is applied while ``enabled`` and the newest peer pose arrived at
  most ``peer_timeout`` seconds ago (reception time on the owner's clock). Every offered
  pose passes ``pd_teleop.plausibility.PoseCheck`` first (finite, unit, frame, reach,
  speed, stamp order, stamp not ahead of the local clock); a refused pose is counted by
  cause in ``refused`` and changes nothing (bytes that are no pose at all: cause
  'malformed', ``refuse_malformed``). A held pose that is stale no longer blocks
  newer stamps (a peer restarted with its clock behind).
* **Pinning.** Poses are offered with their ``sender`` (the publisher's GID). The first
  accepted sender is pinned (or the one ``release(pin=...)`` names); a pose from another
  sender is refused (cause 'publisher') and holds the coupling off, as ``hold(reason)``
  does (the owner's graph check). Only ``release`` (an explicit ~/engage) lifts a hold.
* **Late samples.** A gap between two ``sense`` calls of more than 1.5 dt (a missed
  deadline) first steps the filter (11) through the samples it missed, with the input
  interpolated linearly from the last pose to this one: the velocity estimate is then the
  average velocity over the gap, not the whole displacement over one dt (a damping kick
  of d Lambda |dp| otherwise).
* **Own stalls.** A gap between two ``sense`` calls longer than ``stall_threshold``
  seconds decouples: the filter (11) restarts from the current pose (zero output, its
  state is as stale as the peer pose held, which is dropped), and the coupling comes back
  through the engage ramp from the current error once a fresh peer pose arrives.
* **Engage.** On each (re)coupling the coupling torque ramps from 0 to full with
  0.5 - 0.5 cos(pi s), s from 0 to 1 over ``engage_ramp`` seconds (0: the paper's step).
  The ramp's rate is fixed when it starts: a change of ``engage_ramp`` applies from the
  next engagement, so it never steps the torque mid-ramp.
* **Gains.** k and d approach a new target with time constant ``gain_tau`` (a step in k
  would step the torque by dk J^T e); Lambda changes at once, bumplessly (the filter
  rescales its state); tau_max at once.
* **Fallback.** A law that fails (a non-finite value, a bad peer pose) gives gravity
  compensation only for that sample, within the limits.
* **Mode** (``mode``, fixed at construction). ``'pd'``: the paper's law (12) as above.
  ``'pspm'``: the same law toward a set-position that follows the peer's pose only as far
  as an energy tank pays (``pd_teleop.passivity``): passive for any delay, jitter and loss.
* **Link.** Besides the pose, each sample the site sends a ``passivity.LinkPacket``
  (``link_packet``: echo for the round-trip timing of ``pd_teleop.guard.DelayEstimator``
  and, in 'pspm', the tank's energy) and takes the peer's with ``offer_link``. Its sender
  is pinned as the poses' is (``link_pinned``): a packet from another sender is dropped
  and holds the coupling off until ``release``.

State read by other threads (diagnostics) is replaced whole, never mutated in place.
"""
import math
from dataclasses import dataclass

import numpy as np

from . import quaternion as quat
from .control import SiteController, coupling_energy, lyapunov_V  # noqa: F401 - lyapunov_V re-exported
from .defaults import check_role
from .devices.base import DeviceError
from .phantom_model import TABLE_I_LOCAL, TABLE_I_REMOTE, gravity_eq16_urdf
from .guard import DelayEstimator                              # link and delay
from .passivity import LinkPacket, SetPositionModulator, check_mode  # delay-robust mode
from .plausibility import CAUSES, PoseCheck

#: columns of the energy row (``SiteCore.energy_row``, the node's ``~/energy``)
ENERGY_COLUMNS = ('kinetic', 'filter', 'W', 'coupled', 'saturated')
GAIN_TAU = 0.05   #: time constant with which k and d approach a new value [s]
GRAVITY_MODELS = ('urdf', 'paper')
#: refusal causes of peer poses counted in ``SiteCore.refused``
REFUSAL_CAUSES = CAUSES + ('publisher', 'malformed')
MAX_CATCH_UP = 10000     #: most filter samples stepped for one late sample
STALL_THRESHOLD = 0.15   #: default own-loop gap that decouples [s] (docs/safety.md)


def engage_scale(phase):
    """Coupling scale in [0, 1] at ramp progress ``phase`` in [0, 1]: 0.5 - 0.5 cos(pi phase).

    C1, with zero slope at both ends. engage_scale(0) = 0, engage_scale(0.5) = 0.5,
    engage_scale(1) = 1.
    """
    phase = min(max(phase, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * phase)


def gravity_model(kin, role, which):
    """The gravity compensation g_bar(q) (n,) [N m] of a site: 'urdf' (Pinocchio) or 'paper' (16)."""
    if which == 'urdf':
        return kin.gravity
    if which == 'paper':
        table = TABLE_I_LOCAL if check_role(role) == 'local' else TABLE_I_REMOTE

        def gravity(q):
            return gravity_eq16_urdf(q, table)
        return gravity
    raise ValueError(f'gravity must be one of {GRAVITY_MODELS}, got {which!r}')


@dataclass(frozen=True)
class PeerPose:
    """A peer pose as accepted: p (3,) [m], xi (4,), reception time [s], stamp [ns]."""

    p: np.ndarray
    xi: np.ndarray
    received: float
    stamp_ns: int


def _sender_text(sender, names):
    """A sender id for a message: 'node (gid hex)' by ``names`` {gid: node name}, or the
    GID alone if the node is not named there (yet)."""
    if not isinstance(sender, (bytes, bytearray)):
        return str(sender)
    name = names.get(bytes(sender))
    return f'gid {sender.hex()}' if name is None else f'{name} (gid {sender.hex()})'


def _quiet(level, text):
    """Default log sink of a core: nothing."""


class SiteCore:
    """One site: a device, its kinematics, the controller and the rules of the module docstring.

    Parameters
    ----------
    device : a ``pd_teleop.devices.base.Device`` (started by the owner).
    kin : ``ArmKinematics`` of the device's URDF.
    role : 'local' or 'remote'.
    k, d, Lambda, dt, tau_max : as ``SiteController`` (gains of (12), filter rates [1/s],
        sample time [s], joint torque limits (n,) [N m]).
    gravity : 'urdf' or 'paper' (``gravity_model``).
    enabled : coupling wanted (``set_enabled``). engage_ramp [s], peer_timeout [s], gain_tau [s].
    log : callable(level, text) with level 'info', 'warn' or 'error' for the site's events.
    mode : 'pd' (the paper's law) or 'pspm' (the delay-robust mode, ``pd_teleop.passivity``).
    tank : options of the ``passivity.SetPositionModulator`` in 'pspm' (tank_max, share, credit).
    check : the ``PoseCheck`` of peer poses (default: finite, unit and stamp order only).
    stall_threshold : own-loop gap that decouples [s] (None: off).
    """

    def __init__(self, device, kin, role, k, d, Lambda, dt, tau_max, gravity='urdf',
                 enabled=True, engage_ramp=0.5, peer_timeout=0.25, gain_tau=GAIN_TAU, log=None,
                 mode='pd', tank=None, check=None, stall_threshold=None):
        self.device = device
        self.kin = kin
        self.role = check_role(role)
        self.dt = float(dt)
        self.ctrl = SiteController(kin, role, k, d, Lambda, dt, tau_max,
                                   gravity=gravity_model(kin, role, gravity))
        self.log = log or _quiet
        self.enabled = bool(enabled)
        self.engage_ramp = float(engage_ramp)
        self.peer_timeout = float(peer_timeout)
        self.gain_tau = float(gain_tau)
        self._gain_target = (self.ctrl.k, self.ctrl.d)
        self.peer = None              #: newest accepted ``PeerPose`` (or None)
        self.check = check or PoseCheck(max_speed=None, future_tolerance=None)
        self.check.expiry = self.peer_timeout
        #: peer poses refused, by cause (keys fixed: safe to copy from another thread)
        self.refused = dict.fromkeys(REFUSAL_CAUSES, 0)
        self.last_refusal = None      #: (cause, detail) of the newest refusal
        self.pinned = None            #: sender whose poses are accepted (None: the next one)
        self.link_pinned = None       #: sender whose link packets are accepted (None: the next)
        #: {gid: node name} of the senders the owner's graph check saw: names them in refusals
        #: (replaced whole, never changed in place)
        self.sender_names = {}
        self.refused_link_sender = 0  #: link packets refused as from another sender
        self.held = None              #: why the coupling is held off until ``release`` (or None)
        self.stall_threshold = stall_threshold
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
        self._was_coupled = False     # coupled at some time before (for 'coupled again')
        self._why_decoupled = ''
        self.coupled = False          #: the coupling was applied in the last sample
        self.device_error = None      #: text of the device's failure, None while it reads
        self.last = None              #: ``StepResult`` of the last sample that computed one
        self.q = None                 #: joint positions of the last sample read [rad]
        self.samples = 0              #: samples sensed
        self._phase = 0.0             # engage ramp progress in [0, 1]
        self._rate = 1.0              # ramp progress per sample of the running ramp
        self._engaging = False        # this sample starts a coupling
        self._sensed = False
        self._reference = None        # (device reference position, model position) at start
        # --- delay-robust mode and link (see the Mode and Link rules) ---
        self.mode = check_mode(mode)
        self.tank = SetPositionModulator(**(tank or {})) if self.mode == 'pspm' else None
        self._pose = None
        self.delay = DelayEstimator()
        self.rejected_link = 0        #: peer link packets dropped as implausible
        self._link_sample = None      # ``samples`` at the last link packet

    # --- configuration (owner's thread between samples) --------------------------------------
    def set_enabled(self, enabled):
        self.enabled = bool(enabled)

    def set_gain_targets(self, k=None, d=None):
        """New targets for k and/or d (validated now), approached over ``gain_tau``."""
        from .control import check_gain
        k_t = self._gain_target[0] if k is None else check_gain('k', k)
        d_t = self._gain_target[1] if d is None else check_gain('d', d)
        self._gain_target = (k_t, d_t)

    @property
    def gain_target(self):
        """(k, d) the gains approach [N/m, N m; N s/m, N m s]."""
        return self._gain_target

    def set_lambda(self, Lambda):
        self.ctrl.set_gains(Lambda=Lambda)

    def set_tau_max(self, tau_max):
        self.ctrl.set_tau_max(tau_max)

    def set_engage_ramp(self, seconds):
        """Ramp time of the next engagement [s] (the running ramp keeps its rate)."""
        if not (math.isfinite(seconds) and seconds >= 0.0):
            raise ValueError(f'engage_ramp must be finite and >= 0 [s], got {seconds}')
        self.engage_ramp = float(seconds)

    def set_peer_timeout(self, seconds):
        if not (math.isfinite(seconds) and seconds > 0.0):
            raise ValueError(f'peer_timeout must be finite and > 0 [s], got {seconds}')
        self.peer_timeout = float(seconds)
        self.check.expiry = self.peer_timeout

    def set_stall_threshold(self, seconds):
        if seconds is not None and not (math.isfinite(seconds) and seconds > self.dt):
            raise ValueError(f'stall_threshold must be finite and > dt = {self.dt:g} s, got {seconds}')
        self.stall_threshold = None if seconds is None else float(seconds)

    def hold(self, reason):
        """Hold the coupling off until ``release`` (e.g. a second publisher on the peer topic)."""
        if self.held is None:
            self.held = str(reason)

    def release(self, pin=None, link_pin=None):
        """Lift a hold (an explicit engage): pin ``pin`` for the poses and ``link_pin`` for the
        link packets (None: the next accepted sender), forget the pose reference (the next
        pose is checked on its own)."""
        self.held = None
        self.pinned = pin
        self.link_pinned = link_pin
        self.peer = None
        self.check.forget()

    # --- the peer --------------------------------------------------------------------------------
    @property
    def reordered_peer(self):
        """Peer poses dropped as older than the last accepted one."""
        return self.refused['reordered']

    def offer_peer(self, p, xi, stamp_ns, t, frame_id=None, now_ns=None, sender=None):
        """A peer pose received at time t [s] (p (3,) [m], xi (4,), its stamp [ns]).

        frame_id: its header frame; now_ns: the local wall clock [ns]; sender: who sent it
        (the publisher's GID; None: not known, no pinning). Returns None if accepted, else
        the cause of the refusal (``REFUSAL_CAUSES``); ``last_refusal`` has the details.
        """
        if sender is not None and self.pinned is not None and sender != self.pinned:
            names = self.sender_names
            return self._refuse('publisher', f'from {_sender_text(sender, names)}, pinned '
                                f'{_sender_text(self.pinned, names)}', hold=True)
        cause = self.check.check(p, xi, stamp_ns, t, frame_id=frame_id, now_ns=now_ns)
        if cause is not None:
            return self._refuse(cause, self.check.detail)
        if sender is not None and self.pinned is None and self.held is None:
            self.pinned = sender
        self.peer = PeerPose(np.asarray(p, dtype=float), np.asarray(xi, dtype=float), t,
                             int(stamp_ns))
        return None

    def refuse_malformed(self, detail):
        """Count a peer message that could not be decoded as a pose (cause 'malformed')."""
        return self._refuse('malformed', detail)

    def _refuse(self, cause, detail, hold=False):
        self.refused[cause] += 1
        self.last_refusal = (cause, detail)
        if hold:
            self.hold(f'a second publisher on the peer topic ({detail})')
        return cause

    def peer_age(self, t):
        """Seconds since the held peer pose arrived (None without one)."""
        peer = self.peer
        return None if peer is None else t - peer.received

    # --- the sample ------------------------------------------------------------------------------
    def sense(self, t):
        """Read the device and measure; the pose (p, xi) to send, or None (device failed)."""
        self._sensed = False
        gap = None
        if self._t_sense is not None:
            gap = t - self._t_sense
            self.longest_gap = max(self.longest_gap, gap)
            if self.stall_threshold is not None and gap > self.stall_threshold:
                self._stalled(gap)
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
            self._restart()                        # its state is as stale as after a stall
            gap = None
        self.q = q
        self.samples += 1
        try:
            if gap is not None and gap > 1.5 * self.dt and self._u_prev is not None:
                self._catch_up(q, gap)
            pose = self.ctrl.sense(q)
        except (ValueError, FloatingPointError) as exc:
            self.log('error', f'measurement failed, gravity only: {exc}')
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

    def act(self, t):
        """Compute and write this sample's torque; the ``StepResult`` (None without one).

        t: the time now [s], on the clock of ``sense``. A loop stopped between ``sense`` and
        ``act`` for more than ``stall_threshold`` (a SIGSTOP, a starved thread) acts on a
        reading that is stale and may hold a peer pose that arrived since: that is a stall
        too (decouple, gravity only, restart), or the coupling would come back at once,
        without the ramp.
        """
        if self.device_error is not None:
            return None
        if (self._sensed and self.stall_threshold is not None and self._t_sense is not None
                and t - self._t_sense > self.stall_threshold):
            self._stalled(t - self._t_sense)
            self._t_sense = t                      # counted once, not again by the next sense
            self._sensed = False
        if not self._sensed:                       # q read but not measured: gravity only
            self.coupled = False
            self.device.write_torques(self.ctrl.gravity_only(self.q))
            return None
        self._sensed = False
        peer = self.peer
        fresh = peer is not None and t - peer.received <= self.peer_timeout
        couple = self.enabled and fresh and self.held is None
        if couple and not self.coupled:
            # a ramp starts from zero coupling torque; without one (engage_ramp = 0, the
            # paper's step) the law applies in full from this first coupled sample
            self._phase = 0.0 if self.engage_ramp > 0 else 1.0
            self._rate = self.dt / self.engage_ramp if self.engage_ramp > 0 else 1.0
            self._engaging = True                  # first sample of this coupling
            ramp = f' (engage ramp {self.engage_ramp:g} s)' if self.engage_ramp > 0 else ''
            self.log('info', f'coupled again{ramp} after: {self._why_decoupled}'
                     if self._was_coupled else f'coupled{ramp}')
            self._was_coupled = True
        elif self.coupled and not couple:
            self._decoupled('disabled' if not self.enabled else
                            f'held: {self.held}' if self.held is not None else
                            'peer pose lost' if peer is None else
                            f'peer pose {t - peer.received:.3f} s old')
        self.coupled = couple
        self._approach_gains()
        try:
            if couple:
                # the coupling's scale this sample: the spring and the damping the law applies
                # are scale k and scale d, and the tank accounts for exactly those
                scale = engage_scale(self._phase)
                p_set, xi_set = self._set_position(peer, scale)   # the peer pose, or modulated
                res = self.ctrl.act(p_set, xi_set, scale)
                self._phase = min(1.0, self._phase + self._rate)
                self._engaging = False
                if self.tank is not None:
                    self.tank.dissipated(scale * self.ctrl.d, self.ctrl.filter.Lambda, res.y_dot,
                                         self.dt)
            else:
                res = self.ctrl.act()
        except (ValueError, FloatingPointError) as exc:
            self.log('error', f'servo step failed, gravity only: {exc}')
            self.coupled = False
            self.device.write_torques(self.ctrl.gravity_only(self.q))
            return None
        self.device.write_torques(res.tau)
        tau = res.tau.tolist()                     # the largest joint's change, on floats
        if self._tau_prev is not None and couple:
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

    def _decoupled(self, why):
        self._why_decoupled = why
        self.log('warn', 'decoupled: ' + why)

    def _stalled(self, gap):
        """Own loop stalled ``gap`` seconds: decouple, restart the filter, drop the peer pose."""
        self.stalls += 1
        if self.coupled:
            self._decoupled(f'own servo loop stalled {gap:.3f} s (stall_threshold '
                            f'{self.stall_threshold:g} s)')
        self.coupled = False
        self._restart()

    def _restart(self):
        """Forget what a gap in the samples made stale: the filter, the last input, the peer."""
        self.ctrl.filter.reset()
        self._u_prev = None
        self.peer = None
        self.check.forget()

    def zero_torque(self):
        """Command zero torque now (shutdown, a failed loop); errors are the device's."""
        self.coupled = False
        self.device.write_torques(np.zeros(self.kin.nq))

    @property
    def ramping(self):
        """True while an engage ramp runs (the torque is not yet the law's)."""
        return self.coupled and self._phase < 1.0

    @property
    def slewing(self):
        """True while k or d still approach their targets."""
        return (self.ctrl.k, self.ctrl.d) != self._gain_target

    # --- delay-robust mode and link ---------------------------------------------------
    def _set_position(self, peer, scale=1.0):
        """The pose the law couples to: the peer's ('pd'), or the modulated one ('pspm'), its
        spring energy at the stiffness the law applies (scale k)."""
        if self.tank is None:
            return peer.p, peer.xi
        if self._engaging:                         # first sample of a coupling
            self.tank.engage()
        return self.tank.set_position(scale * self.ctrl.k, self._pose[0], self._pose[1], peer.p,
                                      peer.xi)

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

        sender: the publisher's GID (None: not known, no pinning). The first sender is pinned
        (or the one ``release(link_pin=...)`` names), as for the poses: a packet from another
        sender is dropped and holds the coupling off until ``release`` (its echo would fake
        the round trip the guard predicts with, its energy would fill the tank of 'pspm').
        Returns None if used, else the reason it was dropped.
        """
        if sender is not None and self.link_pinned is not None and sender != self.link_pinned:
            self.rejected_link += 1
            self.refused_link_sender += 1
            names = self.sender_names
            reason = (f'link packet from {_sender_text(sender, names)}, pinned '
                      f'{_sender_text(self.link_pinned, names)}')
            self.hold(f'a second publisher on the peer link topic ({reason})')
            return reason
        try:
            packet = values if isinstance(values, LinkPacket) else LinkPacket.from_list(values)
            self.delay.incoming(packet, t)
            if self.tank is not None:
                self.tank.receive(packet.session, packet.energy)
        except (ValueError, TypeError) as exc:
            self.rejected_link += 1
            return str(exc)
        if sender is not None and self.link_pinned is None and self.held is None:
            self.link_pinned = sender                  # the first sender of a valid packet
        return None

    def _approach_gains(self):
        k_t, d_t = self._gain_target
        k, d = self.ctrl.k, self.ctrl.d
        if k != k_t or d != d_t:
            a = min(1.0, self.dt / self.gain_tau)
            k, d = k + a * (k_t - k), d + a * (d_t - d)
            if abs(k - k_t) <= 1e-9 * k_t and abs(d - d_t) <= 1e-9 * d_t:
                k, d = k_t, d_t
            self.ctrl.set_gains(k=k, d=d)

    def _device_lost(self, exc):
        if self.device_error is None:
            self.log('info' if self.samples == 0 else 'error',
                     f'waiting for the device: {exc}' if self.samples == 0 else
                     f'device lost, zero torque, not sending the pose: {exc}')
        self.device_error = str(exc)
        if self.coupled:
            self._why_decoupled = f'device lost ({exc})'
        self.coupled = False
        try:
            self.device.write_torques(np.zeros(self.kin.nq))
        except Exception as err:  # noqa: BLE001 - the device is already failing
            self.log('error', f'zero torque could not be written: {err}')

    # --- what the site reports -------------------------------------------------------------------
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
        1/2 d |y_dot|^2; W: the coupling potential of the proof with the live k (NaN
        without a peer pose).
        """
        xi_peer = self.peer_orientation(res)
        W = (coupling_energy(self.ctrl.k, res.p, res.xi, self.peer.p, xi_peer)
             if xi_peer is not None else float('nan'))
        return [float(self.device.kinetic_energy()),
                float(0.5 * self.ctrl.d * res.y_dot @ res.y_dot), float(W),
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
