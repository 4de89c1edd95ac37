"""``controller``: one site of the teleoperator (``ros2 run pd_teleop controller``).

Runs in the site's namespace (``/local`` or ``/remote``). The node is glue around a
``pd_teleop.site.SiteCore`` (the sample's rules live there): parameters, topics, the
``~/engage`` service, diagnostics. The servo loop (``rate_hz``, 1 kHz by default) runs in a
thread of its own, apart from the executor (or in the PHANTOM's HD scheduler); per sample

    core.sense -> publish the own pose -> take the newest peer pose -> core.act -> core.sync

The pose exchange belongs to the servo thread: the executor never runs its subscription
(``pd_teleop.ros.servo_io``); the servo thread takes the newest peer pose itself. The remote
site's own servo thread holds its samples half a period after the local pose stamps
(``pd_teleop.servo.PhaseLock``), so each pose is about T/2 old when the other site uses it.
Parameter changes are validated by the executor and applied by the servo thread at the
start of its next sample.

Topics (relative names resolve in the namespace; ``~`` is the node's own):
    pose (out, PoseStamped)          own end-effector pose, each sample, best effort
    <peer_pose_topic> (in)           the peer's pose
    ~/pose_error (PoseStamped)       position p_i - p_j, orientation xi~ = xi_i (x) xi_j*
    ~/velocity_estimate (TwistStamped)  [v; omega] estimated from the filter output
    ~/joint_state (JointState)       measured q [rad], commanded effort tau [N m]
    ~/energy (Float64MultiArray)     ``pd_teleop.site.ENERGY_COLUMNS``
    /diagnostics (DiagnosticArray)   loop timing, coupling state, device state, 1 Hz
    link (out, Float64MultiArray)    ``passivity.LinkPacket`` for the peer (round-trip echo,
                                     tank energy) at ``link_rate_hz``
    <peer_link_topic> (in)           the peer's link packets
    ~/model (std_msgs/String, latched)   this site's ``guard.SiteModel`` as JSON (URDF name and
                                     SHA-256, k, d, Lambda, rate, mode, device lag), again on each change
    <peer_model_topic> (in)          the peer's model, for the guard

Guard (``pd_teleop.guard``): the round trip measured from the link echoes and the margin
the stability analysis predicts for both sites' models are on /diagnostics; a change of k,
d or Lambda the analysis predicts unstable is refused with the reason while
``guard_enabled`` (both sites in mode pd); a predicted instability otherwise warns.
Service: ~/engage (std_srvs/SetBool) sets ``enabled``; true also lifts a hold (below).

Who may drive the arm: the site couples to one peer publisher only. The servo thread takes
each peer pose with its sender's GID (``take_latest(with_info=True)``) and the core pins the
first accepted sender; a pose from another GID is refused and holds the coupling off. The
executor checks the graph (``peer_graph_rate_hz``): a second publisher on the peer topic,
or a pinned publisher that left while another took its place, holds the coupling off too
and is named (node and GID) in the log and on ``/diagnostics``. Only ``~/engage`` true
lifts a hold, and only while a single publisher is left (it is pinned then). The peer's
link packets are pinned the same way, by the core (another sender's packet is dropped and
holds the coupling) and by the graph check of the peer's link topic (``link_publishers``,
``pinned_link_publisher``, ``refused_link_publisher`` on ``/diagnostics``). Every peer
pose is checked by ``pd_teleop.plausibility`` (refusals by cause on ``/diagnostics``).

Shutdown: SIGINT/SIGTERM stop the coupling at the next servo sample (zero torque is
written from then on), then the servo loop stops and the device is left at zero torque
(``pd_teleop.ros.startup``).
"""
import queue
import time
from concurrent.futures import ThreadPoolExecutor

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool

from pd_teleop import quaternion as quat
from pd_teleop.control import check_gain
from pd_teleop.defaults import SHIPPED_GAINS, SHIPPED_LAMBDA, URDF, peer_of
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.resources import data_path
from pd_teleop.devices.from_parameters import DEVICES, open_device
from pd_teleop.plausibility import (FUTURE_TOLERANCE, JUMP_SLACK, MAX_RATE, MAX_SPEED,
                                    REACH_MARGIN, PoseCheck, reach_of)
from pd_teleop.ros.conversions import (PoseCdr, float64_array_cdr, joint_state_cdr, pose_from_cdr,
                                       twist_cdr)
from pd_teleop.ros.parameters import Param, ParameterTable, check_lambda, vector
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rows import (dds_priority_row, phantom_rows, priority_row, rate_row, role_rows,
                                spin_row, spin_seconds, topic_device_rows)
from pd_teleop.ros.servo_io import servo_subscription, take_latest
from pd_teleop.ros.startup import StartupError, raise_dds_threads, refuse_unknown, spin
from pd_teleop.servo import LatencyStats, PhaseLock, drain
from pd_teleop.site import (ENERGY_COLUMNS, GRAVITY_MODELS, REFUSAL_CAUSES, STALL_THRESHOLD,
                            SiteCore)
from pd_teleop import passivity                                   # guard and mode
from pd_teleop.guard import AnalysisProcess, Guard, SiteModel, urdf_digest

TRANSFORM_TOLERANCE = 0.005   #: HD transform vs URDF displacement that warns [m]
#: the site model: reliable, the last one kept for late subscribers (latched)
QOS_MODEL = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)


def link_rows(role):
    """The delay-robust mode, the link packets and the guard."""
    peer = peer_of(role)
    return [
        Param('mode', 'pd', "coupling: pd (the paper's law) or pspm (passive set-position "
              'modulation, stable for any delay and loss; docs/delay.md)', read_only=True,
              choices=passivity.MODES),
        Param('tank_max', passivity.TANK_MAX, 'mode pspm: energy tank capacity', 'J',
              read_only=True, lo=1e-6, hi=10.0),
        Param('tank_share', passivity.SHARE, 'mode pspm: fraction of the tank sent to the peer '
              'each sample', read_only=True, lo=0.0, hi=1.0),
        Param('tank_credit', passivity.CREDIT, "mode pspm: fraction of the filter's dissipation "
              'credited to the tank', read_only=True, lo=0.0, hi=1.0),
        Param('link_topic', 'link', 'own link packets (Float64MultiArray, out)', read_only=True),
        Param('link_rate_hz', 200.0, 'rate of the link packets (round-trip echo, tank energy); '
              'at most rate_hz', 'Hz', read_only=True, lo=1.0, hi=10000.0),
        Param('peer_link_topic', f'/{peer}/link', "the peer's link packets (in)", read_only=True),
        Param('peer_model_topic', f'/{peer}/controller/model', "the peer's site model "
              '(String, JSON, latched; in)', read_only=True),
        Param('guard_enabled', True, 'refuse a change of k, d or Lambda that the stability '
              'analysis predicts unstable at the measured delay (false: warn only)'),
    ]


def structural_rows(role):
    """Fixed at start-up (read-only)."""
    return [
        Param('device', 'mujoco', 'device back-end', read_only=True, choices=DEVICES),
        Param('urdf', URDF[role], 'URDF of the arm (file under share/pd_teleop/urdf, '
              'or an absolute path)', read_only=True),
        Param('gravity', 'urdf', 'gravity compensation: urdf (Pinocchio) or paper (eq. 16)',
              read_only=True, choices=GRAVITY_MODELS),
        rate_row(),
        priority_row(),
        spin_row(),
        dds_priority_row(),
        Param('frame_id', 'world', 'frame of the published poses (the site\'s world)',
              read_only=True),
        Param('pose_topic', 'pose', 'own end-effector pose (PoseStamped, out)', read_only=True),
        Param('peer_pose_topic', f'/{peer_of(role)}/pose', "the peer's pose (PoseStamped, in)",
              read_only=True),
        Param('peer_urdf', URDF[peer_of(role)], "URDF of the peer's arm: its reach bounds the "
              'peer poses accepted', read_only=True),
        Param('peer_frame_id', 'world', 'frame_id a peer pose must carry', read_only=True),
        Param('reach_margin', REACH_MARGIN, "added to the peer arm's reach", 'm',
              read_only=True, lo=0.0, hi=1.0),
        Param('peer_max_speed', MAX_SPEED, 'fastest plausible peer end-effector speed', 'm/s',
              read_only=True, lo=0.01, hi=100.0),
        Param('peer_max_rate', MAX_RATE, 'fastest plausible peer end-effector rotation', 'rad/s',
              read_only=True, lo=0.01, hi=1000.0),
        Param('stamp_tolerance', FUTURE_TOLERANCE, 'a peer stamp further ahead of the local '
              "clock is refused (the sites' clocks must agree within it)", 's',
              read_only=True, lo=0.0, hi=10.0),
        Param('peer_graph_rate_hz', 10.0, 'rate of the check for other publishers on the peer '
              'topic', 'Hz', read_only=True, lo=0.1, hi=100.0),
    ] + topic_device_rows() + phantom_rows()


def live_rows(role, effort_limit, period=None):
    """Changeable at run time (ros2 param set); applied at the next servo sample.

    period: the servo period [s], below which ``stall_threshold`` is refused (None: not known).
    """
    k, d = SHIPPED_GAINS[role]

    def above_period(value):
        if period is not None and not value > period:
            raise ValueError(f'stall_threshold must be > the servo period {period:g} s, got {value:g}')
    return [
        Param('k', k, 'stiffness gain k_i of (12), > 0', 'N/m, N m', lo=0.0, hi=1e4,
              check=lambda v: check_gain('k', v)),
        Param('d', d, 'damping gain d_i of (12), > 0', 'N s/m, N m s', lo=0.0, hi=1e4,
              check=lambda v: check_gain('d', v)),
        Param('Lambda', [SHIPPED_LAMBDA] * 7, 'filter (11) rates: 7 values [p; xi] or one for all',
              '1/s', dynamic=True, check=check_lambda),
        Param('tau_max', [float(x) for x in effort_limit], 'joint torque limits, at most the '
              "URDF's effort limits", 'N m',
              check=vector('tau_max', len(effort_limit), lo=1e-9, hi=effort_limit, unit='N m')),
        Param('enabled', True, 'coupling engaged (also set by the ~/engage service)'),
        Param('engage_ramp', 0.5, 'coupling torque ramps from 0 to full over this time '
              'when engaging (0: a step, as in the paper); a change applies from the next '
              'engagement', 's', lo=0.0, hi=10.0),
        Param('peer_timeout', 0.25, 'a peer pose older than this decouples the arms', 's',
              lo=0.001, hi=10.0),
        Param('stall_threshold', STALL_THRESHOLD, 'a servo period longer than this decouples; '
              'the coupling comes back through the engage ramp; more than the servo period', 's',
              lo=0.002, hi=10.0, check=above_period),
        Param('diagnostics_rate_hz', 100.0, 'rate of ~/pose_error, ~/velocity_estimate, '
              '~/joint_state, ~/energy', 'Hz', lo=1.0, hi=10000.0),
    ]


class Controller(Node):
    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        self.failed = False
        self.servo = None
        self.device = None
        self.table = ParameterTable(self)
        role = self.table.declare(role_rows(self))['role']
        s = self.table.declare(structural_rows(role))
        s['role'] = role
        try:
            spin = spin_seconds(s)
        except ValueError as exc:
            raise StartupError(str(exc)) from exc
        try:
            urdf = s['urdf'] if s['urdf'].startswith('/') else data_path('urdf', s['urdf'])
            kin = ArmKinematics(urdf)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'urdf: {exc}') from exc
        v = self.table.declare(live_rows(role, kin.effort_limit, 1.0 / s['rate_hz']))
        g = self.table.declare(link_rows(role))            # mode, link, guard
        self.role, self.dt, self.frame_id = role, 1.0 / s['rate_hz'], s['frame_id']
        self._decimation = self._decimation_for(v['diagnostics_rate_hz'])
        self.peer_latency = LatencyStats()    # peer pose stamp -> taken for this sample [ns]
        self._peer_age_max = None             # the largest of those since the last diagnostics
        self._peer_age, self.phase_lock = None, None
        try:
            peer_urdf = s['peer_urdf'] if s['peer_urdf'].startswith('/') else data_path(
                'urdf', s['peer_urdf'])
            reach = reach_of(ArmKinematics(peer_urdf), s['reach_margin'])
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'peer_urdf: {exc}') from exc
        check = PoseCheck(frame_id=s['peer_frame_id'], reach=reach, max_speed=s['peer_max_speed'],
                          max_rate=s['peer_max_rate'], slack=JUMP_SLACK,
                          future_tolerance=s['stamp_tolerance'])
        self._pending = queue.SimpleQueue()   # work for the servo thread (parameter changes)
        self._stopping = False                # a shutdown signal: zero torque from now on
        self.device, self.surroundings = open_device(self, s, kin, self.dt, self._pending)
        self.core = SiteCore(self.device, kin, role, v['k'], v['d'], v['Lambda'], self.dt,
                             v['tau_max'], gravity=s['gravity'], enabled=v['enabled'],
                             engage_ramp=v['engage_ramp'], peer_timeout=v['peer_timeout'],
                             log=self._log, mode=g['mode'],
                             tank=dict(tank_max=g['tank_max'], share=g['tank_share'],
                                       credit=g['tank_credit']),
                             check=check, stall_threshold=v['stall_threshold'])
        self.peer_topic = None
        self._graph = {}                      # publishers on the peer topic: {gid: node name}
        self._link_graph = {}                 # publishers on the peer's link topic
        self._graph_held = None               # the hold the graph check asked for (or None)
        self.table.on_change(self._on_change)
        self._setup_guard(s, v, g, urdf)

        self.pub_pose = self.create_publisher(PoseStamped, s['pose_topic'], QOS_LATEST)
        self._pose_cdr = PoseCdr(self.frame_id)   # the servo thread publishes CDR bytes
        self.sub_peer = servo_subscription(self, PoseStamped, s['peer_pose_topic'], self._on_peer,
                                           QOS_LATEST, raw=True)
        self.peer_topic = self.sub_peer.topic_name
        self.create_timer(1.0 / s['peer_graph_rate_hz'], self._check_graph)
        self.pub_error = self.create_publisher(PoseStamped, '~/pose_error', 100)
        self.pub_twist = self.create_publisher(TwistStamped, '~/velocity_estimate', 100)
        self.pub_joint = self.create_publisher(JointState, '~/joint_state', 100)
        self.pub_energy = self.create_publisher(Float64MultiArray, '~/energy', 100)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(SetBool, '~/engage', self._on_engage)
        self.create_timer(1.0, self._publish_diagnostics)
        # the state messages as CDR bytes too (each packed in a few µs, against 20-60 µs for
        # building and converting the message objects in the servo thread)
        self._twist_cdr = twist_cdr(self.frame_id)
        self._joint_cdr = joint_state_cdr(kin.joint_names, ('position', 'effort'))
        self._energy_cdr = float64_array_cdr(','.join(ENERGY_COLUMNS), len(ENERGY_COLUMNS))

        try:
            refuse_unknown(self)              # a misspelt parameter before the device moves
        except StartupError:
            self.device.stop()
            raise
        self.device.start()
        try:
            self.servo = self.device.servo_loop(self.dt, self._tick, name=f'{role}-servo',
                                                on_error=self._on_servo_error,
                                                priority=s['servo_priority'],
                                                spin=spin)
            self.servo.start()
        except (ValueError, RuntimeError) as exc:      # e.g. an HDError starting the scheduler
            self.device.stop()
            raise StartupError(f"device {s['device']}: the servo loop did not start: {exc}") from exc
        if s['device'] == 'phantom' and s['servo_spin_us'] > 0:
            self.get_logger().info('servo_spin_us not used: the HD scheduler times the servo loop')
        self.dds_scheduling = raise_dds_threads(self, s['dds_priority'])
        if role == 'remote' and callable(getattr(self.servo, 'shift', None)):  # not the HD scheduler
            self.phase_lock = PhaseLock(int(round(self.dt * 1e9)))   # samples T/2 after the local's
        if 'refused' in self.servo.scheduling:
            self.get_logger().warn(f'servo thread: {self.servo.scheduling}; running with normal '
                                   'scheduling (more period jitter)')
        self.get_logger().info(
            f"{role} site: device {s['device']}, {s['rate_hz']:.0f} Hz, k={v['k']}, d={v['d']}, "
            f"Lambda={v['Lambda']}, peer {s['peer_pose_topic']}, "
            f"{'enabled' if v['enabled'] else 'disabled'}"
            f"{', phase-locked to the peer' if self.phase_lock else ''}")

    # --- executor side ---------------------------------------------------------------------
    def _log(self, level, text):
        """The core's events: errors throttled (they can repeat each sample), others not."""
        logger = self.get_logger()
        if text.startswith('device'):       # a flapping device: one line a second each way
            if level == 'error':
                logger.error(text, throttle_duration_sec=1.0)
            else:
                logger.info(text, throttle_duration_sec=1.0)
        elif level == 'error':
            logger.error(text, throttle_duration_sec=1.0)
        elif level == 'warn':
            logger.warn(text)
        else:
            logger.info(text)

    def _on_peer(self, data, info=None):
        """A peer pose, CDR bytes taken by the servo thread with its message info: decoded,
        offered to the core, which checks it (plausibility, pinned sender); refusals logged
        throttled."""
        sender = None if info is None else info['publisher_gid']
        try:
            stamp, frame_id, p, xi = pose_from_cdr(data)
        except ValueError as exc:
            self.core.refuse_malformed(str(exc))
            self.get_logger().warn(f'peer pose refused (malformed): {exc}', throttle_duration_sec=1.0)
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
            detail = self.core.last_refusal[1]
            if cause == 'publisher':
                detail = f'from {self._publisher_name(sender)}, pinned ' \
                         f'{self._publisher_name(self.core.pinned)}'
            self.get_logger().warn(f'peer pose refused ({cause}): {detail}',
                                   throttle_duration_sec=1.0)

    def _publisher_name(self, gid, graph=None):
        """'node (gid 01..)' of a publisher GID on the peer topic (or of ``graph``, the link
        topic's), from the last graph check."""
        if gid is None:
            return 'none'
        graph = self._graph if graph is None else graph
        return f"{graph.get(gid, 'a node not in the graph')} (gid {gid.hex()})"

    def _publishers_on(self, topic):
        """{gid: node name} of the publishers on ``topic`` now."""
        return {bytes(i.endpoint_gid): (i.node_namespace.rstrip('/') + '/' + i.node_name)
                for i in self.get_publishers_info_by_topic(topic)}

    def _intrusion(self, topic, graph, pinned):
        """Why the publishers ``graph`` on ``topic`` hold the coupling off (None: they do not):
        a second one, or a new one in place of the pinned one."""
        if len(graph) > 1:
            others = [f'{n} (gid {g.hex()})' for g, n in graph.items() if g != pinned]
            return (f'{len(graph)} publishers on {topic}: pinned '
                    f'{self._publisher_name(pinned, graph)}, other: {", ".join(others)}')
        if pinned is not None and graph and pinned not in graph:
            (gid, name), = graph.items()
            return (f'the publisher on {topic} changed: {name} (gid {gid.hex()}) in place of '
                    f'the pinned gid {pinned.hex()}')
        return None

    def _check_graph(self):
        """Publishers on the peer topic and on the peer's link topic: a second one, or a new
        one in place of the pinned one, holds the coupling off (until ~/engage) and is named."""
        self._graph = self._publishers_on(self.peer_topic)
        self._link_graph = self._publishers_on(self.link_topic)
        reason = (self._intrusion(self.peer_topic, self._graph, self.core.pinned)
                  or self._intrusion(self.link_topic, self._link_graph, self.core.link_pinned))
        if reason is not None and self._graph_held is None:     # newly seen: hold and name it
            self._pending.put(lambda: self.core.hold(reason))
            self.get_logger().error(f'decoupling: {reason}; call ~/engage to re-engage once '
                                    'only the peer publishes')
        self._graph_held = reason
        pin = getattr(self.device, 'pin', None)         # device:=topic: names for the log
        if pin is not None and len(pin.look()) > 1:
            self.get_logger().warn(f'{len(pin.graph)} publishers of joint states on {pin.topic}: '
                                   + ', '.join(pin.graph.values()) + f'; pinned '
                                   f'{pin.name(pin.pinned)}', throttle_duration_sec=5.0)

    def _on_change(self, ch):
        core, put = self.core, self._pending.put
        if 'Lambda' in ch:                  # bumpless by construction (filter state rescaled)
            put(lambda: core.set_lambda(ch['Lambda']))
        if 'k' in ch or 'd' in ch:          # approached over GAIN_TAU: no torque step
            put(lambda: core.set_gain_targets(k=ch.get('k'), d=ch.get('d')))
        if 'tau_max' in ch:
            put(lambda: core.set_tau_max(ch['tau_max']))
        if 'enabled' in ch:
            put(lambda: core.set_enabled(ch['enabled']))
        if 'engage_ramp' in ch:
            put(lambda: core.set_engage_ramp(ch['engage_ramp']))
        if 'peer_timeout' in ch:
            put(lambda: core.set_peer_timeout(ch['peer_timeout']))
        if 'stall_threshold' in ch:
            put(lambda: core.set_stall_threshold(ch['stall_threshold']))
        if 'diagnostics_rate_hz' in ch:
            self._decimation = self._decimation_for(ch['diagnostics_rate_hz'])
        if self.surroundings is not None:
            put(self.surroundings.apply(ch))
        self._guard_changed(ch)
        self.get_logger().info('parameters changed: ' + ', '.join(f'{k}={v}' for k, v in ch.items()))

    def _on_engage(self, request, response):
        if request.data:                  # an explicit engage lifts a hold, pinning the peer
            self._check_graph()
            for topic, graph in ((self.peer_topic, self._graph),
                                 (self.link_topic, self._link_graph)):
                if len(graph) > 1:
                    response.success = False
                    response.message = (f'not engaged: {len(graph)} publishers on {topic}: '
                                        + ', '.join(f'{n} (gid {g.hex()})'
                                                    for g, n in graph.items()))
                    return response
            pin, link_pin = next(iter(self._graph), None), next(iter(self._link_graph), None)
            self._pending.put(lambda: self.core.release(pin=pin, link_pin=link_pin))
            release = getattr(self.device, 'release', None)
            if release is not None:
                self._pending.put(release)
            self._graph_held = None
        result = self.set_parameters([Parameter('enabled', value=bool(request.data))])[0]
        response.success = result.successful
        response.message = ('coupling ' + ('engaged' if request.data else 'disengaged')
                            if result.successful else result.reason)
        return response

    # --- servo thread ------------------------------------------------------------------------
    def _tick(self, n, t_ns):
        core = self.core
        if self._stopping:                 # shutdown signalled: no coupling, zero torque
            core.zero_torque()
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
        k, dec = n % self._decimation, self._decimation
        if res is not None and (k < 4 if dec >= 4 else k == 0):   # one state message per sample
            self._publish_state(res, k if dec >= 4 else None)
        core.sync()

    def _decimation_for(self, rate_hz):
        """Servo samples per published diagnostics sample at ``rate_hz``."""
        return max(1, int(round(1.0 / (rate_hz * self.dt))))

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
        """The servo loop failed (its thread, or the HD callback): zero torque, then exit.

        Runs in the failing thread; the device is stopped by ``close`` from the main thread
        (the 1 Hz watchdog raises SystemExit), never from inside the HD callback.
        """
        try:
            self.core.zero_torque()
        except Exception:  # noqa: BLE001 - the device may be what failed
            pass
        if not self.context.ok():      # shutting down (Ctrl-C): publishing failed, not a fault
            return
        self.failed = True
        self.get_logger().fatal(f'servo loop failed: {exc}; zero torque, stopping')

    # --- diagnostics and shutdown --------------------------------------------------------------
    def _publish_diagnostics(self):
        if self.failed:
            raise SystemExit(1)
        core = self.core
        st = self.servo.stats.summary()
        # each shared value read once: the servo thread replaces them between our reads
        device_error, coupled, last = core.device_error, core.coupled, core.last
        held, pinned, refused = core.held, core.pinned, dict(core.refused)
        step_max, core.torque_step_max = core.torque_step_max, 0.0   # over the last second
        age = core.peer_age(time.monotonic())
        status = DiagnosticStatus(name=f'pd_teleop: {self.get_fully_qualified_name()}',
                                  hardware_id=self.role)
        if device_error is not None:
            status.level, status.message = DiagnosticStatus.ERROR, f'device: {device_error}'
        elif held is not None:
            status.level, status.message = DiagnosticStatus.ERROR, f'decoupled, held: {held}'
        elif not coupled:
            status.level, status.message = DiagnosticStatus.WARN, 'decoupled (gravity only)'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'coupled'
        values = {
            'rate_hz': f"{st['rate_hz']:.1f}",
            'period_p50_ms': f"{st['p50_s'] * 1e3:.3f}",
            'period_p99_ms': f"{st['p99_s'] * 1e3:.3f}",
            'period_max_ms': f"{st['max_s'] * 1e3:.3f}",
            'period_p99_last_1000_ms': f"{st['recent_p99_s'] * 1e3:.3f}",
            'period_max_last_1000_ms': f"{st['recent_max_s'] * 1e3:.3f}",
            'overruns': str(st['overruns']), 'missed_deadlines': str(st['missed']),
            'servo_cpu_share': f"{st['cpu_share']:.3f}",
            'periods': str(st['periods']), 'scheduling': self.servo.scheduling,
            'dds_scheduling': self.dds_scheduling,
            'coupled': str(coupled), 'enabled': str(core.enabled),
            'peer_age_s': f'{age:.4f}' if age is not None else 'none',
            'refused_peer_poses': str(sum(refused.values())),
            **{f'refused_{cause}': str(refused[cause]) for cause in REFUSAL_CAUSES},
            'held': held if held is not None else 'no',
            'pinned_peer': self._publisher_name(pinned),
            'intruder': self._graph_held or 'none',
            'peer_publishers': ', '.join(self._graph.values()) or 'none',
            'pinned_link_publisher': self._publisher_name(core.link_pinned, self._link_graph),
            'link_publishers': ', '.join(self._link_graph.values()) or 'none',
            'refused_link_publisher': str(core.refused_link_sender),
            'stalls': str(core.stalls),
            'torque_step_max_last_s': f'{step_max:.4f}',
            'longest_period_ms': f'{core.longest_gap * 1e3:.1f}',
            'saturated': str(last.saturated) if last is not None else 'n/a',
        }
        # --- loop steadiness and peer latency (benchmarks/bench.py reads these) ---
        lat = self.peer_latency.summary()
        age_max, self._peer_age_max = self._peer_age_max, None       # over the last second
        values.update({'periods_over_1_5ms': str(st['over_1_5ms']),
                       'periods_over_2ms': str(st['over_2ms']),
                       'peer_latency_p50_ms': f"{lat['p50_s'] * 1e3:.3f}",
                       'peer_latency_p99_ms': f"{lat['p99_s'] * 1e3:.3f}",
                       'peer_latency_max_ms': f"{lat['max_s'] * 1e3:.3f}",
                       'peer_latency_max_last_s_ms': (f'{age_max * 1e-6:.3f}' if age_max is not None
                                                      else 'none'),
                       'phase_lock': 'peer' if self.phase_lock else 'off',
                       'phase_lock_error_ms': ('off' if not self.phase_lock else
                                               'none yet' if not self.phase_lock.updates else
                                               f'{self.phase_lock.error_ns * 1e-6:.3f}')})
        values.update(self._guard_diagnostics(status))
        rejected, gaps = getattr(self.device, 'rejected', None), getattr(self.device, 'gaps', None)
        if isinstance(rejected, dict):                  # device:=topic
            values.update({f'rejected_joint_states_{c}': str(n) for c, n in dict(rejected).items()})
            gaps = dict(gaps)
            values['joint_state_gap_max_ms'] = f"{gaps.pop('max_s') * 1e3:.1f}"
            values.update({f'joint_state_gaps_over_{b * 1e3:g}_ms': str(n) for b, n in gaps.items()})
            values['device_losses'] = str(self.device.losses)
            values['joint_state_publisher'] = self.device.pin.name(self.device.pin.pinned)
        mismatch = core.kinematics_mismatch()
        if mismatch is not None:
            values['hd_transform_mismatch_mm'] = f'{mismatch * 1e3:.2f}'
            if mismatch > TRANSFORM_TOLERANCE and status.level == DiagnosticStatus.OK:
                status.level = DiagnosticStatus.WARN
                status.message = (f'HD transform and URDF kinematics disagree by '
                                  f'{mismatch * 1e3:.1f} mm (device_name, URDF or conventions?)')
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    # --- the guard, the link and the site models ----------------------------------------------
    def _setup_guard(self, s, v, g, urdf):
        self._link_decimation = max(1, int(round(s['rate_hz'] / g['link_rate_hz'])))
        self._link_cdr = float64_array_cdr(f'{self.role}:' + ','.join(passivity.LinkPacket.FIELDS),
                                           len(passivity.LinkPacket.FIELDS))
        self._peer_link_label = f'{peer_of(self.role)}:' + ','.join(passivity.LinkPacket.FIELDS)
        self.pub_link = self.create_publisher(Float64MultiArray, g['link_topic'], QOS_LATEST)
        self.sub_link = servo_subscription(self, Float64MultiArray, g['peer_link_topic'],
                                           self._on_link, QOS_LATEST)
        self.link_topic = self.sub_link.topic_name
        model = SiteModel(self.role, s['urdf'], urdf_digest(urdf), v['k'], v['d'], v['Lambda'],
                          s['rate_hz'], g['mode'], lag=self.device.loop_lag)
        # the analysis (seconds for a long delay on a busy machine) runs in a process of its
        # own at nice 19, never holding the servo thread's interpreter lock
        # (``guard.AnalysisProcess``); the guard's updates wait for it in a worker thread, and
        # the on-set check of a k, d or Lambda change (``_guard_check``) in the executor, from
        # the memo of earlier evaluations where it can
        self.guard = Guard(model, self.dt, enabled=g['guard_enabled'], analysis=AnalysisProcess())
        self._guard_pool = ThreadPoolExecutor(1, thread_name_prefix=f'{self.role}-guard')
        self.rejected_models = 0
        self.pub_model = self.create_publisher(String, '~/model', QOS_MODEL)
        self.pub_model.publish(String(data=model.to_json()))
        self.create_subscription(String, g['peer_model_topic'], self._on_peer_model, QOS_MODEL)
        self.add_on_set_parameters_callback(self._guard_check)

    def _on_link(self, msg, info=None):
        """A peer link packet (servo thread) with its message info: the sender's label, then
        the core's checks (its sender pinned as the poses')."""
        label = msg.layout.dim[0].label if msg.layout.dim else ''
        sender = None if info is None else info['publisher_gid']
        reason = (f'label {label!r}, expected {self._peer_link_label!r}'
                  if label != self._peer_link_label else
                  self.core.offer_link(list(msg.data), time.monotonic(), sender=sender))
        if reason is not None:
            self.get_logger().warn(f'peer link packet ignored: {reason}', throttle_duration_sec=1.0)

    def _on_peer_model(self, msg):
        try:
            peer = SiteModel.from_json(msg.data)
            if peer.role == self.role:
                raise ValueError(f'peer model has our own role {peer.role!r}')
        except (ValueError, TypeError) as exc:
            self.rejected_models += 1
            self.get_logger().warn(f'peer model ignored: {exc}')
            return
        self.get_logger().info(f'peer model: {peer.role} {peer.urdf}, k={peer.k}, d={peer.d}, '
                               f'mode {peer.mode}, device lag {peer.lag}')
        self._guard_submit(self.guard.set_peer, peer)

    def _guard_submit(self, fn, *args):
        """Run a guard update in the worker; warn when its new margin predicts instability."""
        def done(future):
            if future.cancelled():                    # shutting down
                return
            exc = future.exception()
            if exc is not None:
                self.get_logger().error(f'guard: {exc!r}')
            elif future.result() is not None:
                self._warn_unstable(future.result())
        self._guard_pool.submit(fn, *args).add_done_callback(done)

    def _guard_check(self, params):
        """On-set: refuse k, d, Lambda changes the analysis predicts unstable (with the reason)."""
        from rcl_interfaces.msg import SetParametersResult
        from pd_teleop.ros.parameters import plain
        changes = {p.name: plain(p.value) for p in params}
        settings = {name: changes[name] for name in ('k', 'd', 'Lambda') if name in changes}
        if not settings or not changes.get('guard_enabled', self.guard.enabled):
            return SetParametersResult(successful=True)
        try:
            reason = self.guard.check(**settings)
        except (ValueError, TypeError):           # the table's own check gives that reason
            return SetParametersResult(successful=True)
        return SetParametersResult(successful=reason is None, reason=reason or '')

    def _guard_changed(self, ch):
        """Accepted changes: the new model to the peer, the margin predicted again."""
        if 'guard_enabled' in ch:
            self.guard.enabled = bool(ch['guard_enabled'])
        settings = {name: ch[name] for name in ('k', 'd', 'Lambda') if name in ch}
        if settings:
            # the own model is updated here, in the executor, at once (a reference replaced
            # whole): the next change and its check build on it even while the worker is
            # still busy with an earlier evaluation; the worker only re-evaluates
            own = self.guard.own = self.guard.own.with_settings(**settings)
            self.pub_model.publish(String(data=own.to_json()))
            self._guard_submit(self.guard.evaluate)

    def _warn_unstable(self, margin):
        if margin.stable is False:
            self.get_logger().warn(f'the guard predicts instability: {margin.text}'
                                   + (' (mode pspm keeps the coupling passive)'
                                      if self.core.mode == 'pspm' else ''))

    def _guard_diagnostics(self, status):
        """Diagnostics keys of the guard; re-evaluates on a delay change and warns."""
        core, guard = self.core, self.guard
        rtt = core.delay.round_trip()
        self._guard_submit(guard.set_delay, rtt)
        m = guard.margin
        out = {'mode': core.mode,
               'round_trip_ms': f'{rtt * 1e3:.3f}' if rtt is not None else 'none',
               'round_trip_median_ms': (f'{core.delay.median() * 1e3:.3f}'
                                        if rtt is not None else 'none'),
               'round_trip_samples': str(core.delay.count),
               'rejected_link_packets': str(core.rejected_link + core.delay.rejected),
               'predicted_rho': f'{m.rho:.5f}', 'predicted_margin': f'{m.margin:.5f}',
               'prediction': m.text, 'guard_enabled': str(guard.enabled)}
        tank = core.tank
        if tank is not None:
            out.update({'tank_J': f'{tank.E:.5f}', 'set_position_lag_mm': f'{tank.lag * 1e3:.2f}',
                        'tank_limited_samples': str(tank.limited)})
        if m.stable is False and status.level == DiagnosticStatus.OK:
            status.level = DiagnosticStatus.WARN
            status.message = 'predicted unstable: ' + m.text
        return out

    def on_shutdown_signal(self):
        """SIGINT/SIGTERM (signal thread): coupling off at the next servo sample."""
        self._stopping = True

    def close(self):
        """Stop the servo loop and leave zero torque on the device."""
        self._stopping = True
        if self.servo is not None:
            self.servo.stop()
        if getattr(self, '_guard_pool', None) is not None:
            self._guard_pool.shutdown(wait=False, cancel_futures=True)
            self.guard.analysis.close()
        if self.device is not None:
            self.device.stop()


def main(args=None):
    return spin(Controller, args)


if __name__ == '__main__':
    raise SystemExit(main())
