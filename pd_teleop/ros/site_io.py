"""A site's real-time side: its device, its ``SiteCore``, the pose and link exchange, state topics.

``SiteIO`` runs in the site's real-time process (``pd_teleop.ros.site_process``), each
sample of its servo loop (``ServoLoop``, or the PHANTOM's HD scheduler):

    configure the core with the newest snapshot -> core.sense -> publish the own pose (and,
    decimated, a link packet) -> take the newest peer pose and link packet (with an emulated
    link, into its ``DelayLine`` s, then offer what they release) -> core.act -> (decimated) a
    state topic -> core.sync

The controller reaches it only through ``site_process``'s messages: ``configure``, a hold,
a release, a wrench, applied by the servo thread at the start of its next sample; and the
queries ``status()`` and ``pins()``. Its topic names come resolved; its events (refused
peer poses throttled to one a second per kind) go to ``log(level, text)``.
"""
import contextlib
import queue
import time
from dataclasses import dataclass
from typing import Optional

from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from pd_teleop import quaternion as quat
from pd_teleop.defaults import peer_of
from pd_teleop.delay_line import DelayLine, grid_delay
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.link import LinkPacket
from pd_teleop.params import values_of
from pd_teleop.pinning import gid_label
from pd_teleop.plausibility import JUMP_SLACK, PoseCheck, reach_of
from pd_teleop.ros.conversions import (PoseCdr, float64_array_cdr, joint_state_cdr, pose_from_cdr,
                                       twist_cdr)
from pd_teleop.ros.devices import open_device
from pd_teleop.ros.diagnostics import status_values
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rclpy_api import PolledSubscription
from pd_teleop.ros.startup import StartupError, raise_dds_threads
from pd_teleop.servo import LatencyStats, PhaseLock
from pd_teleop.site import ENERGY_COLUMNS, Cause, SiteCore, State

THROTTLE = 1.0   #: a repeated warning of one kind at most once in this long [s]
#: history depth of the state topics (reliable, 100 Hz): 10 s, longer than Fast DDS's 3 s
#: heartbeat period, so a sample a reader lost (over UDP, its socket buffer full while its
#: threads wait for a core) can still be sent again when the reader asks for it
STATE_DEPTH = 1000
#: the peer's poses: the pose exchange's QoS, the last 16 kept. The servo thread takes them
#: all each sample and uses the newest; with an emulated link it puts each into the link,
#: for the sites then sample in phase and two can arrive between two samples (a stall of up
#: to 16 ms loses none)
QOS_QUEUED = QoSProfile(reliability=QOS_LATEST.reliability, durability=QOS_LATEST.durability,
                        history=QOS_LATEST.history, depth=16)


def decimation_for(rate_hz, dt):
    """Servo samples per published state sample at ``rate_hz`` [Hz], period ``dt`` [s]."""
    return max(1, int(round(1.0 / (rate_hz * dt))))


@dataclass(frozen=True)
class SiteStatus:
    """What the real-time side reports once a second (``SiteIO.status``): its coupling's
    ``State`` and hold ``Cause``, what the controller acts on, and the ``/diagnostics``
    values as text (``ros.diagnostics.status_values``)."""

    params: dict                #: the values of the snapshot the core runs with
    state: State
    cause: Optional[Cause]
    failed: Optional[str]       #: the servo loop's error, once it failed
    round_trip: Optional[float]  #: the link's round trip [s] (None before one)
    level: bytes                #: the DiagnosticStatus level of the state
    message: str
    values: dict                #: {key: text}


class SiteIO:
    """One site's real-time side (module docstring) on ``node``; table, params: the
    controller's table and snapshot; topics: the resolved names {pose, peer_pose, error,
    twist, joint, energy, link, peer_link, joint_states, effort_command}; urdf, peer_urdf:
    paths; log(level, text): its events; stop_flag: a shared value whose ``value`` set stops
    the coupling (a shutdown signal taken by another process). StartupError (one line) if the
    device cannot open."""

    def __init__(self, node, table, params, topics, urdf, peer_urdf, log, stop_flag=None):
        self.node, self.table, self.params, self.log = node, table, params, log
        self.role, self.dt = params.role, 1.0 / params.rate_hz
        self.failed = None                    # the servo loop's error (text), once it failed
        self._stopping = False                # shutdown signalled: zero torque from now on
        self._stop_flag = stop_flag           # the same, set by another process (.value)
        self._pending = queue.SimpleQueue()   # work for the servo thread
        self._warned = {}                     # kind -> last time [s] (throttle)
        kin = ArmKinematics(urdf)
        p = params
        check = PoseCheck(frame_id=p.peer_frame_id,
                          reach=reach_of(ArmKinematics(peer_urdf), p.reach_margin),
                          max_speed=p.peer_max_speed, max_rate=p.peer_max_rate, slack=JUMP_SLACK,
                          future_tolerance=p.stamp_tolerance)
        self.device, self.surroundings = open_device(node, p, kin, topics)
        self.core = SiteCore(self.device, kin, p, check=check, log=log)
        self.decimation = decimation_for(p.diagnostics_rate_hz, self.dt)
        self.peer_latency = LatencyStats()    # peer pose stamp -> taken for this sample [ns]
        self.peer_age_max = None             # the largest of those since the last status
        self._peer_age, self.phase_lock = None, None
        period_ns = int(round(self.dt * 1e9))
        #: the emulated link into this site (rows emulated_*): the peer's poses, its link packets
        self.pose_line, self.link_line = DelayLine(period_ns, 0), DelayLine(period_ns, 1)
        self._emulate(p)
        self.servo, self.dds_scheduling = None, 'not started'

        self.pub_pose = node.create_publisher(PoseStamped, topics['pose'], QOS_LATEST)
        self._pose_cdr = PoseCdr(p.frame_id)  # the servo thread publishes CDR bytes
        self.sub_peer = PolledSubscription(node, PoseStamped, topics['peer_pose'], self._on_peer,
                                           QOS_QUEUED, raw=True, sender=True)
        self._newest = None                  # (CDR bytes, info) of the newest waiting peer pose
        self.pub_error = node.create_publisher(PoseStamped, topics['error'], STATE_DEPTH)
        self.pub_twist = node.create_publisher(TwistStamped, topics['twist'], STATE_DEPTH)
        self.pub_joint = node.create_publisher(JointState, topics['joint'], STATE_DEPTH)
        self.pub_energy = node.create_publisher(Float64MultiArray, topics['energy'], STATE_DEPTH)
        # the state messages as CDR bytes too
        self._twist_cdr = twist_cdr(p.frame_id)
        self._joint_cdr = joint_state_cdr(kin.joint_names, ('position', 'effort'))
        self._energy_cdr = float64_array_cdr(','.join(ENERGY_COLUMNS), len(ENERGY_COLUMNS))
        self._link_decimation = max(1, int(round(p.rate_hz / p.link_rate_hz)))
        fields = ','.join(LinkPacket.FIELDS)
        self._link_cdr = float64_array_cdr(f'{self.role}:{fields}', len(LinkPacket.FIELDS))
        self._peer_link_label = f'{peer_of(self.role)}:{fields}'
        self.pub_link = node.create_publisher(Float64MultiArray, topics['link'], QOS_LATEST)
        self.sub_link = PolledSubscription(node, Float64MultiArray, topics['peer_link'],
                                           self._on_link, QOS_LATEST, sender=True)

    # --- start, stop ---------------------------------------------------------------------------
    def start(self):
        """Start the device and the servo loop, raise the DDS reception threads."""
        p = self.params
        self.device.start()
        try:
            self.servo = self.device.servo_loop(self.dt, self._tick, name=f'{self.role}-servo',
                                                on_error=self._on_servo_error,
                                                priority=p.servo_priority,
                                                spin=p.servo_spin_us * 1e-6)
            self.servo.start()
        except (ValueError, RuntimeError) as exc:      # e.g. an HDError starting the scheduler
            self.device.stop()
            raise StartupError(f'device {p.device}: the servo loop did not start: {exc}') from exc
        self.dds_scheduling = raise_dds_threads(self.node, p.dds_priority)
        if self.role == 'remote' and callable(getattr(self.servo, 'shift', None)):  # not HD
            self.phase_lock = PhaseLock(int(round(self.dt * 1e9)))   # samples T/2 after the local's
            self._emulate(p)                 # or on the grid of the emulated delay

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

    # --- from the controller (the process's main thread) --------------------------------------
    def configure(self, values):
        """The controller's whole new snapshot (its values): the core, the surroundings and
        the state topics' rate take it at the start of the next sample."""
        params = self.table.snapshot(**values)
        self._pending.put(lambda: self._configure(params))

    def _configure(self, params):
        self.core.configure(params)
        self._emulate(params)
        self.decimation = decimation_for(params.diagnostics_rate_hz, self.dt)
        if self.surroundings is not None:
            run = self.surroundings.apply(params)
            if run is not None:
                run()
        self.params = params

    def _emulate(self, p):
        """The emulated link's setting: both lines, and the phase the remote locks to (its
        delay's on the half-sample grid, ``delay_line.grid_delay``; T/2 without one)."""
        for line in (self.pose_line, self.link_line):
            line.set(p.emulated_delay_ms * 1e6, p.emulated_jitter_ms * 1e6, p.emulated_loss,
                     p.emulated_seed)
        if self.phase_lock is not None:
            T = self.phase_lock.period_ns
            self.phase_lock.target_ns = grid_delay(p.emulated_delay_ms * 1e6, T) % T

    def hold(self, cause, detail):
        self._pending.put(lambda: self.core.hold(cause, detail))

    def release(self, pin, link_pin):
        """An explicit engage: the pins (and the topic device's) set, the hold lifted."""
        release = getattr(self.device, 'release', None)
        if release is not None:
            release()                          # a graph query: here, not in the servo thread
        self._pending.put(lambda: (self.core.release(pin=pin, link_pin=link_pin),
                                   self.pose_line.restart()))   # its figures: from the engagement

    def wrench(self, w):
        if self.surroundings is None:
            raise ValueError(f'wrench: device {self.params.device} has no simulated surroundings')
        self._pending.put(self.surroundings.wrench(w))

    def pins(self, names):
        """(pinned peer GID, pinned link GID, a warning about the joint states' publishers
        with ``device:=topic`` or None). names: {gid: node name} of the publishers the
        controller's graph check saw, kept to name a refused sender in the log."""
        core = self.core
        core.sender_names = dict(names)    # replaced whole: the servo thread reads it
        warning = getattr(self.device, 'publisher_warning', lambda: None)()   # device:=topic
        return core.pose_pin.pinned, core.link_pin.pinned, warning

    def status(self):
        """The ``SiteStatus`` now, senders named by the controller's last graph (``pins``)."""
        core, names = self.core, self.core.sender_names
        level, message, values = status_values(self, lambda gid: gid_label(gid, names))
        return SiteStatus(values_of(core.params), core.state, core.cause, self.failed,
                          core.delay.round_trip(time.monotonic()), level, message, values)

    # --- servo thread --------------------------------------------------------------------------
    def _warn(self, kind, text):
        """A warning of ``kind``, at most once a second."""
        now = time.monotonic()
        if now - self._warned.get(kind, -THROTTLE) >= THROTTLE:
            self._warned[kind] = now
            self.log('warn', text)

    def _keep_newest(self, data, info):
        self._newest = (data, info)

    def _on_peer(self, data, info=None):
        """A peer pose, CDR bytes taken by the servo thread with its message info: decoded,
        then offered to the core (``_offer_peer``), or put into the emulated link."""
        try:
            stamp, frame_id, p, xi = pose_from_cdr(data)
        except ValueError as exc:
            self.core.refuse_malformed(str(exc))
            self._warn('malformed', f'peer pose refused (malformed): {exc}')
            return
        pose = (stamp, frame_id, p, xi) + ((None, 0) if info is None else
                                           (info['publisher_gid'], info['received_timestamp']))
        if self.pose_line.active:
            self.pose_line.put(stamp, pose)
        else:
            self._offer_peer(*pose)

    def _offer_peer(self, stamp, frame_id, p, xi, sender, received, due=0, sample_ns=None):
        """A peer pose to the core, which checks it (plausibility, pinned sender); received:
        when this computer's DDS received it, due: when the emulated link delivered it,
        sample_ns: the time of the sample it was released in, its age's reference [ns, the
        wall clock; 0, None: not known]."""
        now_ns, t = time.time_ns(), time.monotonic()
        received = max(received, due)
        if received > 0:
            # the age since this computer's DDS received it (both on the local wall clock):
            # a pose that waited through our own stall is as old as it is, not fresh
            t -= max(0.0, (now_ns - received) * 1e-9)
        cause = self.core.offer_peer(p, xi, stamp, t, frame_id=frame_id, now_ns=now_ns,
                                     sender=sender)
        if cause is None:                            # accepted: its age steers the phase lock
            self._peer_age = (sample_ns or now_ns) - stamp   # the clock of get_clock() (no sim time)
            if self.core.coupled:                    # used by the law: its age
                self.peer_latency.add(self._peer_age)
                if self.peer_age_max is None or self._peer_age > self.peer_age_max:
                    self.peer_age_max = self._peer_age
        else:
            self._warn(cause, f'peer pose refused ({cause}): {self.core.last_refusal[1]}')

    def _on_link(self, msg, info=None):
        """A peer link packet (servo thread) with its message info: the sender's label, then
        the core's checks (its sender pinned as the poses'), or first the emulated link
        (stamped by the sender's DDS writer)."""
        label = msg.layout.dim[0].label if msg.layout.dim else ''
        packet = (list(msg.data), None if info is None else info['publisher_gid'])
        if label != self._peer_link_label:
            self._warn('link', f'peer link packet ignored: label {label!r}, expected '
                       f'{self._peer_link_label!r}')
        elif self.link_line.active:
            self.link_line.put(time.time_ns() if info is None else info['source_timestamp'], packet)
        else:
            self._offer_link(*packet)

    def _offer_link(self, values, sender):
        reason = self.core.offer_link(values, time.monotonic(), sender=sender)
        if reason is not None:
            self._warn('link', f'peer link packet ignored: {reason}')

    def _tick(self, n, t_ns):
        core = self.core
        if self._stopping or (self._stop_flag is not None and self._stop_flag.value):
            core.zero_torque()             # shutdown signalled: no coupling, zero torque
            return
        while not self._pending.empty():
            self._pending.get_nowait()()
        now = time.monotonic()
        pose = core.sense(now)
        sample_ns = time.time_ns()        # the sample time (the system clock): the pose's stamp
        if pose is not None:
            self.pub_pose.publish(self._pose_cdr.pack(pose[0], pose[1], sample_ns))
        if pose is not None and n % self._link_decimation == 0:
            self.pub_link.publish(self._link_cdr.pack(core.link_packet(now).as_list()))
        if self.pose_line.active:
            self.sub_peer.take()                  # every waiting pose, into the emulated link
        else:
            self._newest = None                   # the newest only (a keep-last-1 queue's)
            self.sub_peer.take(self._keep_newest)
            if self._newest is not None:
                self._on_peer(*self._newest)
        self.sub_link.take()
        for packet, _ in self.link_line.take(sample_ns):   # the emulated link: what is due
            self._offer_link(*packet)
        for pose, due in self.pose_line.take(sample_ns):
            self._offer_peer(*pose, due=due, sample_ns=sample_ns)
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
        """The servo loop failed (its thread, or the HD callback): zero torque, then report it
        in the next status (the controller exits); the device is stopped by ``close``, never
        from inside the HD callback."""
        with contextlib.suppress(Exception):     # the device may be what failed
            self.core.zero_torque()
        self.failed = f'{type(exc).__name__}: {exc}'
        self.log('fatal', f'servo loop failed: {exc}; zero torque, stopping')
