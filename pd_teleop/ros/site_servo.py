"""A site's servo side: device, ``SiteCore``, the pose exchange and the state topics.

``SiteServo`` is what runs each sample at a site, apart from the controller node's executor:

    core.sense -> publish the own pose (and, decimated, a link packet) -> take the newest
    peer pose and link packet -> core.act -> (decimated) a state topic -> core.sync

It lives either in the controller's own process, on the controller node (a thread of its
own, or the PHANTOM's HD scheduler), or in a process of its own on a node of its own
(``servo_process:=true``, ``pd_teleop.ros.servo_child``). The controller talks to it through
the same four calls in both cases, so both run the same code:

    command(name, *args)   a change for the servo thread, applied at the start of its next
                           sample (``COMMANDS``)
    snapshot()             plain values for the diagnostics (read once each)
    graph_view()           the pinned senders, for the graph check
    info()                 what start-up found (scheduling, the device's loop lag)

Every topic name it is given is resolved already (absolute): the same names on either node.
Its events (the core's, refused peer poses, throttled to one a second per kind) go to
``log(level, text)``.
"""
import functools
import queue
import time

from geometry_msgs.msg import PoseStamped, TwistStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from pd_teleop import passivity
from pd_teleop import quaternion as quat
from pd_teleop.defaults import peer_of
from pd_teleop.devices.from_parameters import open_device
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.plausibility import JUMP_SLACK, PoseCheck, reach_of
from pd_teleop.ros.conversions import (PoseCdr, float64_array_cdr, joint_state_cdr, pose_from_cdr,
                                       twist_cdr)
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rows import spin_seconds
from pd_teleop.ros.servo_io import servo_subscription, take_latest
from pd_teleop.ros.startup import StartupError, raise_dds_threads
from pd_teleop.servo import LatencyStats, PhaseLock, drain
from pd_teleop.site import ENERGY_COLUMNS, SiteCore

#: ``SiteCore`` setters a command may name (applied by the servo thread)
CORE_COMMANDS = ('set_lambda', 'set_gain_targets', 'set_tau_max', 'set_enabled',
                 'set_engage_ramp', 'set_peer_timeout', 'set_stall_threshold', 'hold')
#: every command ``SiteServo.command`` takes
COMMANDS = CORE_COMMANDS + ('release', 'surroundings', 'wrench', 'decimation')
THROTTLE = 1.0   #: a repeated warning of one kind at most once in this long [s]
#: history depth of the state topics (reliable, 100 Hz): 10 s, longer than Fast DDS's 3 s
#: heartbeat period, so a sample a reader lost (over UDP, its socket buffer full while its
#: threads wait for a core) can still be sent again when the reader asks for it
STATE_DEPTH = 1000


def decimation_for(rate_hz, dt):
    """Servo samples per published state sample at ``rate_hz`` [Hz], period ``dt`` [s]."""
    return max(1, int(round(1.0 / (rate_hz * dt))))


def topic_names(node, s, g):
    """The servo side's topics, resolved on the controller ``node`` (its namespace, its
    remappings, ``~`` its own name): {pose, peer_pose, error, twist, joint, energy, link,
    peer_link}."""
    r = node.resolve_topic_name
    return {'pose': r(s['pose_topic']), 'peer_pose': r(s['peer_pose_topic']),
            'error': r('~/pose_error'), 'twist': r('~/velocity_estimate'),
            'joint': r('~/joint_state'), 'energy': r('~/energy'),
            'link': r(g['link_topic']), 'peer_link': r(g['peer_link_topic'])}


class SiteServo:
    """One site's servo side (module docstring).

    node: the node its endpoints are on; cfg: the controller's validated parameters,
    {role, s (structural), v (live), g (mode, link, guard), sim (the MuJoCo rows or None),
    urdf, peer_urdf (paths), names (``topic_names``)}; log(level, text): its events;
    on_error(exc): the servo loop failed (called in the failing thread after zero torque);
    stop_flag: a shared value whose ``value`` set stops the coupling (a shutdown signal
    taken by another process).
    StartupError (one line) if the device or the loop cannot start.
    """

    def __init__(self, node, cfg, log, on_error=None, stop_flag=None):
        s, v, g = cfg['s'], cfg['v'], cfg['g']
        self.node, self.log, self.on_error = node, log, on_error
        self.role, self.dt, self.s = cfg['role'], 1.0 / s['rate_hz'], s
        self.failed = None                    # the servo loop's error (text), once it failed
        self._stopping = False                # shutdown signalled: zero torque from now on
        self._stop_flag = stop_flag           # the same, set by another process (.value)
        self._pending = queue.SimpleQueue()   # work for the servo thread (commands)
        self._warned = {}                     # kind -> last time [s] (throttle)
        kin = ArmKinematics(cfg['urdf'])
        reach = reach_of(ArmKinematics(cfg['peer_urdf']), s['reach_margin'])
        check = PoseCheck(frame_id=s['peer_frame_id'], reach=reach, max_speed=s['peer_max_speed'],
                          max_rate=s['peer_max_rate'], slack=JUMP_SLACK,
                          future_tolerance=s['stamp_tolerance'])
        self.device, self.surroundings = open_device(node, s, cfg['sim'], kin, self.dt)
        self.core = SiteCore(self.device, kin, self.role, v['k'], v['d'], v['Lambda'], self.dt,
                             v['tau_max'], gravity=s['gravity'], enabled=v['enabled'],
                             engage_ramp=v['engage_ramp'], peer_timeout=v['peer_timeout'],
                             log=log, mode=g['mode'],
                             tank=dict(tank_max=g['tank_max'], share=g['tank_share'],
                                       credit=g['tank_credit']),
                             check=check, stall_threshold=v['stall_threshold'])
        self.decimation = decimation_for(v['diagnostics_rate_hz'], self.dt)
        self.peer_latency = LatencyStats()    # peer pose stamp -> taken for this sample [ns]
        self._peer_age_max = None             # the largest of those since the last snapshot
        self._peer_age, self.phase_lock = None, None
        self.servo, self.dds_scheduling = None, 'not started'

        names, frame_id = cfg['names'], s['frame_id']
        self.pub_pose = node.create_publisher(PoseStamped, names['pose'], QOS_LATEST)
        self._pose_cdr = PoseCdr(frame_id)    # the servo thread publishes CDR bytes
        self.sub_peer = servo_subscription(node, PoseStamped, names['peer_pose'], self._on_peer,
                                           QOS_LATEST, raw=True)
        self.pub_error = node.create_publisher(PoseStamped, names['error'], STATE_DEPTH)
        self.pub_twist = node.create_publisher(TwistStamped, names['twist'], STATE_DEPTH)
        self.pub_joint = node.create_publisher(JointState, names['joint'], STATE_DEPTH)
        self.pub_energy = node.create_publisher(Float64MultiArray, names['energy'], STATE_DEPTH)
        # the state messages as CDR bytes too (each packed in a few µs, against 20-60 µs for
        # building and converting the message objects in the servo thread)
        self._twist_cdr = twist_cdr(frame_id)
        self._joint_cdr = joint_state_cdr(kin.joint_names, ('position', 'effort'))
        self._energy_cdr = float64_array_cdr(','.join(ENERGY_COLUMNS), len(ENERGY_COLUMNS))
        self._link_decimation = max(1, int(round(s['rate_hz'] / g['link_rate_hz'])))
        self._link_cdr = float64_array_cdr(f'{self.role}:' + ','.join(passivity.LinkPacket.FIELDS),
                                           len(passivity.LinkPacket.FIELDS))
        self._peer_link_label = f'{peer_of(self.role)}:' + ','.join(passivity.LinkPacket.FIELDS)
        self.pub_link = node.create_publisher(Float64MultiArray, names['link'], QOS_LATEST)
        self.sub_link = servo_subscription(node, Float64MultiArray, names['peer_link'],
                                           self._on_link, QOS_LATEST)

    # --- start, stop ---------------------------------------------------------------------------
    def start(self):
        """Start the device and the servo loop, raise the DDS reception threads."""
        s = self.s
        self.device.start()
        try:
            self.servo = self.device.servo_loop(self.dt, self._tick, name=f'{self.role}-servo',
                                                on_error=self._on_servo_error,
                                                priority=s['servo_priority'],
                                                spin=spin_seconds(s))
            self.servo.start()
        except (ValueError, RuntimeError) as exc:      # e.g. an HDError starting the scheduler
            self.device.stop()
            raise StartupError(f"device {s['device']}: the servo loop did not start: {exc}") from exc
        self.dds_scheduling = raise_dds_threads(self.node, s['dds_priority'])
        if self.role == 'remote' and callable(getattr(self.servo, 'shift', None)):  # not HD
            self.phase_lock = PhaseLock(int(round(self.dt * 1e9)))   # samples T/2 after the local's

    def stop_coupling(self):
        """Shutdown signalled: zero torque from the next sample on."""
        self._stopping = True

    def close(self):
        """Stop the servo loop and leave zero torque on the device."""
        self._stopping = True
        if self.servo is not None:
            self.servo.stop()
        self.device.stop()

    def info(self):
        """What start-up found: {scheduling, dds_scheduling, loop_lag, phase_lock}."""
        return {'scheduling': self.servo.scheduling if self.servo is not None else 'not started',
                'dds_scheduling': self.dds_scheduling, 'loop_lag': self.device.loop_lag,
                'phase_lock': self.phase_lock is not None}

    # --- from the controller -------------------------------------------------------------------
    def command(self, name, *args, **kwargs):
        """Queue a change for the servo thread (``COMMANDS``); ValueError for another name."""
        core = self.core
        if name == 'decimation':                # the state topics' rate [Hz]
            self.decimation = decimation_for(args[0], self.dt)
            return
        if name in CORE_COMMANDS:
            fn = functools.partial(getattr(core, name), *args, **kwargs)
        elif name == 'release':                 # (pin, link_pin): an explicit engage
            pin, link_pin = args
            release = getattr(self.device, 'release', None)

            def fn():
                core.release(pin=pin, link_pin=link_pin)
                if release is not None:
                    release()
        elif name in ('surroundings', 'wrench'):
            if self.surroundings is None:
                raise ValueError(f'{name}: device {self.s["device"]} has no simulated surroundings')
            fn = (self.surroundings.apply if name == 'surroundings' else
                  self.surroundings.wrench)(*args)
        else:
            raise ValueError(f'unknown servo command {name!r} (one of {", ".join(COMMANDS)})')
        self._pending.put(fn)

    def graph_view(self, names=None):
        """(pinned peer GID, pinned link GID, a warning about the joint states' publishers
        with ``device:=topic`` or None). names: {gid: node name} of the publishers the
        controller's graph check saw, kept to name a refused sender in the log."""
        if names is not None:
            self.core.sender_names = dict(names)    # replaced whole: the servo thread reads it
        core, warning = self.core, None
        pin = getattr(self.device, 'pin', None)
        if pin is not None and len(pin.look()) > 1:
            warning = (f'{len(pin.graph)} publishers of joint states on {pin.topic}: '
                       + ', '.join(pin.graph.values()) + f'; pinned {pin.name(pin.pinned)}')
        return core.pinned, core.link_pinned, warning

    def snapshot(self):
        """The diagnostics' values, each shared value read once (the servo thread replaces
        them between reads); the torque-step and peer-age maxima restart."""
        core, dev = self.core, self.device
        last, tank, delay = core.last, core.tank, core.delay
        step_max, core.torque_step_max = core.torque_step_max, 0.0
        age_max, self._peer_age_max = self._peer_age_max, None
        rtt = delay.round_trip()
        lock = self.phase_lock
        snap = {
            'stats': self.servo.stats.summary(), 'scheduling': self.servo.scheduling,
            'dds_scheduling': self.dds_scheduling, 'failed': self.failed,
            'device_error': core.device_error, 'coupled': core.coupled, 'enabled': core.enabled,
            'held': core.held, 'pinned': core.pinned, 'refused': dict(core.refused),
            'link_pinned': core.link_pinned, 'refused_link_sender': core.refused_link_sender,
            'torque_step_max': step_max, 'peer_age': core.peer_age(time.monotonic()),
            'stalls': core.stalls, 'longest_gap': core.longest_gap,
            'saturated': None if last is None else bool(last.saturated),
            'latency': self.peer_latency.summary(), 'peer_age_max_ns': age_max,
            'phase_lock': (None if lock is None else
                           {'updates': lock.updates, 'error_ns': lock.error_ns}),
            'mode': core.mode, 'round_trip': rtt,
            'round_trip_median': delay.median() if rtt is not None else None,
            'round_trip_samples': delay.count,
            'rejected_link_packets': core.rejected_link + delay.rejected,
            'tank': None if tank is None else {'E': tank.E, 'lag': tank.lag,
                                               'limited': tank.limited},
            'mismatch': core.kinematics_mismatch(), 'topic_device': None}
        rejected = getattr(dev, 'rejected', None)
        if isinstance(rejected, dict):                  # device:=topic
            snap['topic_device'] = {'rejected': dict(rejected), 'gaps': dict(dev.gaps),
                                    'losses': dev.losses, 'publisher': dev.pin.name(dev.pin.pinned)}
        return snap

    # --- servo thread --------------------------------------------------------------------------
    def _warn(self, kind, text):
        """A warning of ``kind``, at most once a second."""
        now = time.monotonic()
        if now - self._warned.get(kind, -THROTTLE) >= THROTTLE:
            self._warned[kind] = now
            self.log('warn', text)

    def _on_peer(self, data, info=None):
        """A peer pose, CDR bytes taken by the servo thread with its message info: decoded,
        offered to the core, which checks it (plausibility, pinned sender)."""
        sender = None if info is None else info['publisher_gid']
        try:
            stamp, frame_id, p, xi = pose_from_cdr(data)
        except ValueError as exc:
            self.core.refuse_malformed(str(exc))
            self._warn('malformed', f'peer pose refused (malformed): {exc}')
            return
        now_ns, t = time.time_ns(), time.monotonic()
        if info is not None and info['received_timestamp'] > 0:
            # the age since this computer's DDS received it (both on the local wall clock):
            # a pose that waited through our own stall is as old as it is, not fresh
            t -= max(0.0, (now_ns - info['received_timestamp']) * 1e-9)
        cause = self.core.offer_peer(p, xi, stamp, t, frame_id=frame_id, now_ns=now_ns,
                                     sender=sender)
        if cause is None:                            # accepted: its age steers the phase lock
            self._peer_age = now_ns - stamp          # same clock as get_clock() (no sim time)
            if self.core.coupled:                    # used by the law: its age
                self.peer_latency.add(self._peer_age)
                if self._peer_age_max is None or self._peer_age > self._peer_age_max:
                    self._peer_age_max = self._peer_age
        else:
            self._warn(cause, f'peer pose refused ({cause}): {self.core.last_refusal[1]}')

    def _on_link(self, msg, info=None):
        """A peer link packet (servo thread) with its message info: the sender's label, then
        the core's checks (its sender pinned as the poses')."""
        label = msg.layout.dim[0].label if msg.layout.dim else ''
        sender = None if info is None else info['publisher_gid']
        reason = (f'label {label!r}, expected {self._peer_link_label!r}'
                  if label != self._peer_link_label else
                  self.core.offer_link(list(msg.data), time.monotonic(), sender=sender))
        if reason is not None:
            self._warn('link', f'peer link packet ignored: {reason}')

    def _tick(self, n, t_ns):
        core = self.core
        if self._stopping or (self._stop_flag is not None and self._stop_flag.value):
            core.zero_torque()             # shutdown signalled: no coupling, zero torque
            return
        if self._pending.qsize():
            drain(self._pending)
        now = time.monotonic()
        pose = core.sense(now)
        if pose is not None:              # stamped with the sample time (the system clock)
            self.pub_pose.publish(self._pose_cdr.pack(pose[0], pose[1], time.time_ns()))
        if pose is not None and n % self._link_decimation == 0:
            self.pub_link.publish(self._link_cdr.pack(core.link_packet(now).as_list()))
        take_latest(self.sub_peer, self._on_peer, with_info=True)
        take_latest(self.sub_link, self._on_link, with_info=True)
        if self.phase_lock is not None and self._peer_age is not None:
            self.servo.shift(self.phase_lock.update(self._peer_age))
            self._peer_age = None
        res = core.act(time.monotonic())      # now: a stop since sense() is a stall too
        k, dec = n % self.decimation, self.decimation
        if res is not None and (k < 4 if dec >= 4 else k == 0):   # one state message per sample
            self._publish_state(res, k if dec >= 4 else None)
        core.sync()

    def _publish_state(self, res, part=None):
        """The state topics of ``res``: all four (part None) or one (0 error, 1 twist, 2 joints,
        3 energy), so a decimated sample is not one long servo tick."""
        core = self.core
        now_ns = time.time_ns()
        if part in (None, 0):
            peer, xi_peer = core.peer, core.peer_orientation(res)
            if xi_peer is not None:
                self.pub_error.publish(self._pose_cdr.pack(res.p - peer.p,
                                                           quat.disparity(res.xi, xi_peer), now_ns))
        if part in (None, 1):
            self.pub_twist.publish(self._twist_cdr.pack(core.velocity_estimate(res), now_ns))
        if part in (None, 2):
            self.pub_joint.publish(self._joint_cdr.pack(core.q.tolist() + res.tau.tolist(), now_ns))
        if part in (None, 3):
            self.pub_energy.publish(self._energy_cdr.pack(core.energy_row(res)))

    def _on_servo_error(self, exc):
        """The servo loop failed (its thread, or the HD callback): zero torque, then tell the
        owner (which exits); the device is stopped by ``close``, never from inside the HD
        callback."""
        try:
            self.core.zero_torque()
        except Exception:  # noqa: BLE001 - the device may be what failed
            pass
        self.failed = f'{type(exc).__name__}: {exc}'
        if self.on_error is not None:
            self.on_error(exc)
