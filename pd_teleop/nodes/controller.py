"""``controller``: one site of the teleoperator (``ros2 run pd_teleop controller``).

Runs in the site's namespace (``/local`` or ``/remote``). The node is glue: parameters,
the ``~/engage`` service, the graph check, the guard and diagnostics. The servo side
(``pd_teleop.ros.site_servo.SiteServo``: the device, a ``pd_teleop.site.SiteCore``, the pose
and link exchange and the state topics; the sample's rules live in the core) runs the servo
loop (``rate_hz``, 1 kHz by default) apart from the executor, per sample

    core.sense -> publish the own pose -> take the newest peer pose -> core.act -> core.sync

in a thread of this process (or in the PHANTOM's HD scheduler), or, with
``servo_process:=true``, in a process of its own that no executor shares, on a node
``controller_servo`` in the same namespace (``pd_teleop.ros.servo_child``). The pose exchange
belongs to the servo thread: no executor runs its subscription (``pd_teleop.ros.servo_io``);
the servo thread takes the newest peer pose itself. The remote site's own servo thread holds
its samples half a period after the local pose stamps (``pd_teleop.servo.PhaseLock``), so
each pose is about T/2 old when the other site uses it. Parameter changes are validated by
the executor and applied by the servo thread at the start of its next sample.

Topics (relative names resolve in the namespace; ``~`` is the node's own):
    pose (out, PoseStamped)          own end-effector pose, each sample, best effort
                                     (with servo_process, this and the other servo-side
                                     topics are the controller_servo node's)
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
from concurrent.futures import ThreadPoolExecutor

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import SetBool

from pd_teleop.control import check_gain
from pd_teleop.defaults import SHIPPED_GAINS, SHIPPED_LAMBDA, URDF, peer_of
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.resources import data_path
from pd_teleop.devices.from_parameters import DEVICES, WrenchInput
from pd_teleop.plausibility import FUTURE_TOLERANCE, MAX_RATE, MAX_SPEED, REACH_MARGIN
from pd_teleop.ros.parameters import Param, ParameterTable, check_lambda, vector
from pd_teleop.ros.rows import (dds_priority_row, executor_priority_row, phantom_rows, priority_row, rate_row,
                                role_rows, sim_rows, spin_row, spin_seconds, topic_device_rows)
from pd_teleop.ros.peer_model import PeerModelInput
from pd_teleop.servo import lower_this_thread, raise_this_thread
from pd_teleop.ros.pinning import gid_label, publishers_by_gid
from pd_teleop.ros.servo_child import ServoChild, ServoProcessError
from pd_teleop.ros.site_servo import SiteServo, topic_names
from pd_teleop.ros.startup import (StartupError, command_line, process_ros_args, raise_dds_threads, refuse_unknown,
                                   spin)
from pd_teleop.site import GRAVITY_MODELS, REFUSAL_CAUSES, STALL_THRESHOLD
from pd_teleop import passivity                                   # guard and mode
from pd_teleop.guard import AnalysisProcess, Guard, SiteModel, urdf_digest

#: the MuJoCo back-end's live parameters (simulated human, wall)
SIM_LIVE = tuple(row.name for row in sim_rows('local') if not row.read_only)
TRANSFORM_TOLERANCE = 0.005   #: HD transform vs URDF displacement that warns [m]
#: the site model: reliable, the last one kept for late subscribers (latched)
QOS_MODEL = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: the peer model's subscription: ten kept between two takes (0.2 s; the history is one for
#: all publishers of the topic, so a publisher sending more than that in 0.2 s still pushes
#: others' out: it is then refused at ~/engage and named on /diagnostics)
QOS_PEER_MODEL = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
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
        executor_priority_row(),
        Param('servo_process', True, 'run the servo side (device, control law, pose and link '
              'exchange, state topics) in a process of its own, which no executor shares, on a '
              'node <name>_servo; this node keeps its parameters, services, the guard and '
              '/diagnostics; false: in a thread of this process, beside the executor '
              '(docs/performance.md)', read_only=True),
        Param('servo_transports', 'DEFAULT', "Fast DDS's transports in the servo process "
              "(FASTDDS_BUILTIN_TRANSPORTS): DEFAULT (shared memory and UDPv4), or UDPv4 only "
              "(a reader's shared-memory port, locked by a thread that waits for a core, can "
              'block the servo thread that writes to it for a third of a second on a loaded '
              'machine; over UDP a slow reader loses samples instead: docs/performance.md)',
              read_only=True, choices=('DEFAULT', 'UDPv4')),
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
        self.site = None                      # the servo side (SiteServo, or its ServoChild)
        self.table = ParameterTable(self)
        role = self.table.declare(role_rows(self))['role']
        s = self.table.declare(structural_rows(role))
        s['role'] = role
        try:
            spin_seconds(s)                   # checked against the period (used by the servo side)
        except ValueError as exc:
            raise StartupError(str(exc)) from exc
        try:
            urdf = s['urdf'] if s['urdf'].startswith('/') else data_path('urdf', s['urdf'])
            kin = ArmKinematics(urdf)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'urdf: {exc}') from exc
        v = self.table.declare(live_rows(role, kin.effort_limit, 1.0 / s['rate_hz']))
        g = self.table.declare(link_rows(role))            # mode, link, guard
        self.role, self.dt, self.mode = role, 1.0 / s['rate_hz'], g['mode']
        try:
            peer_urdf = s['peer_urdf'] if s['peer_urdf'].startswith('/') else data_path(
                'urdf', s['peer_urdf'])
            ArmKinematics(peer_urdf)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'peer_urdf: {exc}') from exc
        sv = self.table.declare(sim_rows(role)) if s['device'] == 'mujoco' else None
        names = topic_names(self, s, g)
        self.peer_topic, self.link_topic = names['peer_pose'], names['peer_link']
        self._graph = {}                      # publishers on the peer topic: {gid: node name}
        self._link_graph = {}                 # publishers on the peer's link topic
        self._graph_held = None               # the hold the graph check asked for (or None)
        refuse_unknown(self)                  # a misspelt parameter before the device moves
        servo_s = dict(s)                     # the topic device's topics, resolved here too
        for topic in ('joint_states_topic', 'effort_command_topic'):
            servo_s[topic] = self.resolve_topic_name(s[topic])
        cfg = dict(role=role, s=servo_s, v=v, g=g, sim=sv, urdf=urdf, peer_urdf=peer_urdf,
                   names=names)
        if s['servo_process']:
            cfg.update(node_name=f'{self.get_name()}_servo', namespace=self.get_namespace(),
                       domain_id=self.context.get_domain_id(),
                       transports=s['servo_transports'], executor_priority=s['executor_priority'],
                       ros_args=process_ros_args(command_line()))
            self.site = ServoChild(cfg, self._log)
        else:
            self.site = SiteServo(self, cfg, self._log, on_error=self._on_servo_error)
            self.site.start()
        try:
            self._start(s, v, g, sv, urdf)
        except BaseException:
            self.site.close()
            raise

    def _start(self, s, v, g, sv, urdf):
        """The executor side, once the servo side runs."""
        info = self.site.info()
        # with the servo side in a process of its own, this process's DDS reception threads
        # too: they keep the graph the intruder check reads (discovery, node names) up to date
        # while the real-time servo threads fill the cores
        self.dds_scheduling = (raise_dds_threads(self, s['dds_priority']) if s['servo_process']
                               else None)
        # and its executor (this thread), which ~/engage, the parameters and the diagnostics
        # wait on (its worker threads are lowered again: ``_guard_pool``)
        self.executor_scheduling = (raise_this_thread(s['executor_priority']) if s['servo_process']
                                    else None)
        self.table.on_change(self._on_change)
        self._setup_guard(s, v, g, urdf, info['loop_lag'])
        if sv is not None:                    # the pushing wrench, validated here
            self.wrench_input = WrenchInput(self, sv['human_wrench_topic'],
                                            lambda w: self._command('wrench', w))
        self.create_timer(1.0 / s['peer_graph_rate_hz'], self._check_graph)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(SetBool, '~/engage', self._on_engage)
        self.create_timer(1.0, self._publish_diagnostics)
        if s['device'] == 'phantom' and s['servo_spin_us'] > 0:
            self.get_logger().info('servo_spin_us not used: the HD scheduler times the servo loop')
        if 'refused' in info['scheduling']:
            self.get_logger().warn(f"servo thread: {info['scheduling']}; running with normal "
                                   'scheduling (more period jitter)')
        where = (f"in its own process (pid {info['pid']})" if s['servo_process'] else
                 'in a thread of this process')
        self.get_logger().info(
            f"{self.role} site: device {s['device']}, {s['rate_hz']:.0f} Hz, k={v['k']}, "
            f"d={v['d']}, Lambda={v['Lambda']}, peer {s['peer_pose_topic']}, "
            f"{'enabled' if v['enabled'] else 'disabled'}, servo loop {where}"
            f"{', phase-locked to the peer' if info['phase_lock'] else ''}")

    # --- executor side ---------------------------------------------------------------------
    def _log(self, level, text):
        """The core's events: errors throttled (they can repeat each sample), others not."""
        logger = self.get_logger()
        if text.startswith('device'):       # a flapping device: one line a second each way
            if level == 'error':
                logger.error(text, throttle_duration_sec=1.0)
            else:
                logger.info(text, throttle_duration_sec=1.0)
        elif level == 'fatal':
            logger.fatal(text)
        elif level == 'error':
            logger.error(text, throttle_duration_sec=1.0)
        elif level == 'warn':
            logger.warn(text)
        else:
            logger.info(text)

    def _publisher_name(self, gid, graph=None):
        """'node (gid 01..)' of a publisher GID on the peer topic (or of ``graph``, the link
        topic's), from the last graph check."""
        return gid_label(gid, self._graph if graph is None else graph)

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
        self._graph = publishers_by_gid(self, self.peer_topic)
        self._link_graph = publishers_by_gid(self, self.link_topic)
        pinned, link_pinned, warning = self._servo_call(
            lambda: self.site.graph_view(self._graph | self._link_graph))
        reason = (self._intrusion(self.peer_topic, self._graph, pinned)
                  or self._intrusion(self.link_topic, self._link_graph, link_pinned))
        if reason is not None and self._graph_held is None:     # newly seen: hold and name it
            self._command('hold', reason)
            self.get_logger().error(f'decoupling: {reason}; call ~/engage to re-engage once '
                                    'only the peer publishes')
        self._graph_held = reason
        if warning is not None:                          # device:=topic: names for the log
            self.get_logger().warn(warning, throttle_duration_sec=5.0)

    def _command(self, name, *args, **kwargs):
        """A change for the servo side; a servo process that is gone is a failed servo loop
        (logged once; the 1 Hz watchdog then ends the node)."""
        try:
            self.site.command(name, *args, **kwargs)
        except ServoProcessError as exc:
            if not self.failed:
                self.get_logger().fatal(f'servo loop failed: {exc}; stopping')
            self.failed = True

    def _servo_call(self, query):
        """A query of the servo side; a servo process that died or does not answer is a
        failed servo loop (logged, then the node exits)."""
        try:
            return query()
        except ServoProcessError as exc:
            self.failed = True
            self.get_logger().fatal(f'servo loop failed: {exc}; stopping')
            raise SystemExit(1) from exc

    def _on_change(self, ch):
        command = self._command
        if 'Lambda' in ch:                  # bumpless by construction (filter state rescaled)
            command('set_lambda', ch['Lambda'])
        if 'k' in ch or 'd' in ch:          # approached over GAIN_TAU: no torque step
            command('set_gain_targets', k=ch.get('k'), d=ch.get('d'))
        for name, setter in (('tau_max', 'set_tau_max'), ('enabled', 'set_enabled'),
                             ('engage_ramp', 'set_engage_ramp'),
                             ('peer_timeout', 'set_peer_timeout'),
                             ('stall_threshold', 'set_stall_threshold')):
            if name in ch:
                command(setter, ch[name])
        if 'diagnostics_rate_hz' in ch:
            command('decimation', ch['diagnostics_rate_hz'])
        surroundings = {n: ch[n] for n in SIM_LIVE if n in ch}
        if surroundings:
            command('surroundings', surroundings)
        self._guard_changed(ch)
        self.get_logger().info('parameters changed: ' + ', '.join(f'{k}={v}' for k, v in ch.items()))

    def _on_engage(self, request, response):
        if request.data:                  # an explicit engage lifts a hold, pinning the peer
            self._check_graph()
            for topic, graph in ((self.peer_topic, self._graph),
                                 (self.link_topic, self._link_graph),
                                 (self.peer_model.topic, self.peer_model.publishers())):
                if len(graph) > 1:
                    response.success = False
                    response.message = (f'not engaged: {len(graph)} publishers on {topic}: '
                                        + ', '.join(f'{n} (gid {g.hex()})'
                                                    for g, n in graph.items()))
                    return response
            pin, link_pin = next(iter(self._graph), None), next(iter(self._link_graph), None)
            self._command('release', pin, link_pin)       # and the topic device's pin
            self._graph_held = None
            self.peer_model.engage()
        result = self.set_parameters([Parameter('enabled', value=bool(request.data))])[0]
        response.success = result.successful
        response.message = ('coupling ' + ('engaged' if request.data else 'disengaged')
                            if result.successful else result.reason)
        return response

    def _on_servo_error(self, exc):
        """The servo loop failed (its thread, or the HD callback), after zero torque: exit.

        Runs in the failing thread; the device is stopped by ``close`` from the main thread
        (the 1 Hz watchdog raises SystemExit), never from inside the HD callback.
        """
        if not self.context.ok():      # shutting down (Ctrl-C): publishing failed, not a fault
            return
        self.failed = True
        self.get_logger().fatal(f'servo loop failed: {exc}; zero torque, stopping')

    # --- diagnostics and shutdown --------------------------------------------------------------
    def _publish_diagnostics(self):
        if self.failed:
            raise SystemExit(1)
        snap = self._servo_call(self.site.snapshot)
        if snap['failed'] is not None:      # the servo process's loop (it logged why)
            self.failed = True
            raise SystemExit(1)
        st = snap['stats']
        device_error, coupled, held, refused = (snap['device_error'], snap['coupled'],
                                                snap['held'], snap['refused'])
        age = snap['peer_age']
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
        info = self.site.info()
        values = {
            'rate_hz': f"{st['rate_hz']:.1f}",
            'period_p50_ms': f"{st['p50_s'] * 1e3:.3f}",
            'period_p99_ms': f"{st['p99_s'] * 1e3:.3f}",
            'period_max_ms': f"{st['max_s'] * 1e3:.3f}",
            'period_p99_last_1000_ms': f"{st['recent_p99_s'] * 1e3:.3f}",
            'period_max_last_1000_ms': f"{st['recent_max_s'] * 1e3:.3f}",
            'overruns': str(st['overruns']), 'missed_deadlines': str(st['missed']),
            'deadline_resets': str(st['deadline_resets']),
            'servo_cpu_share': f"{st['cpu_share']:.3f}",
            'periods': str(st['periods']), 'scheduling': snap['scheduling'],
            'dds_scheduling': snap['dds_scheduling'],
            **({'controller_dds_scheduling': self.dds_scheduling} if self.dds_scheduling else {}),
            **({'executor_scheduling': self.executor_scheduling} if self.executor_scheduling else {}),
            **({'servo_main_scheduling': info['main_scheduling']} if 'main_scheduling' in info else {}),
            'servo_process': f"pid {info['pid']}" if 'pid' in info else 'no (a thread)',
            'coupled': str(coupled), 'enabled': str(snap['enabled']),
            'peer_age_s': f'{age:.4f}' if age is not None else 'none',
            'refused_peer_poses': str(sum(refused.values())),
            **{f'refused_{cause}': str(refused[cause]) for cause in REFUSAL_CAUSES},
            'held': held if held is not None else 'no',
            'pinned_peer': self._publisher_name(snap['pinned']),
            'intruder': self._graph_held or 'none',
            'peer_publishers': ', '.join(self._graph.values()) or 'none',
            'pinned_link_publisher': self._publisher_name(snap['link_pinned'], self._link_graph),
            'link_publishers': ', '.join(self._link_graph.values()) or 'none',
            'refused_link_publisher': str(snap['refused_link_sender']),
            'stalls': str(snap['stalls']),
            'torque_step_max_last_s': f"{snap['torque_step_max']:.4f}",
            'longest_period_ms': f"{snap['longest_gap'] * 1e3:.1f}",
            'saturated': str(snap['saturated']) if snap['saturated'] is not None else 'n/a',
        }
        # --- loop steadiness and peer latency (benchmarks/bench.py reads these) ---
        lat, age_max, lock = snap['latency'], snap['peer_age_max_ns'], snap['phase_lock']
        values.update({'periods_over_1_5ms': str(st['over_1_5ms']),
                       'periods_over_2ms': str(st['over_2ms']),
                       'peer_latency_p50_ms': f"{lat['p50_s'] * 1e3:.3f}",
                       'peer_latency_p99_ms': f"{lat['p99_s'] * 1e3:.3f}",
                       'peer_latency_max_ms': f"{lat['max_s'] * 1e3:.3f}",
                       'peer_latency_max_last_s_ms': (f'{age_max * 1e-6:.3f}' if age_max is not None
                                                      else 'none'),
                       'phase_lock': 'peer' if lock else 'off',
                       'phase_lock_error_ms': ('off' if not lock else
                                               'none yet' if not lock['updates'] else
                                               f"{lock['error_ns'] * 1e-6:.3f}")})
        values.update(self._guard_diagnostics(status, snap))
        dev = snap['topic_device']
        if dev is not None:                             # device:=topic
            values.update({f'rejected_joint_states_{c}': str(n) for c, n in dev['rejected'].items()})
            gaps = dict(dev['gaps'])
            values['joint_state_gap_max_ms'] = f"{gaps.pop('max_s') * 1e3:.1f}"
            values.update({f'joint_state_gaps_over_{b * 1e3:g}_ms': str(n) for b, n in gaps.items()})
            values['device_losses'] = str(dev['losses'])
            values['joint_state_publisher'] = dev['publisher']
        mismatch = snap['mismatch']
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
    def _setup_guard(self, s, v, g, urdf, lag):
        """The site model (lag: the device's loop lag), its topics and the guard."""
        model = SiteModel(self.role, s['urdf'], urdf_digest(urdf), v['k'], v['d'], v['Lambda'],
                          s['rate_hz'], g['mode'], lag=lag)
        # the analysis (seconds for a long delay on a busy machine) runs in a process of its
        # own at nice 19, never holding the servo thread's interpreter lock
        # (``guard.AnalysisProcess``); the guard's updates wait for it in a worker thread, and
        # the on-set check of a k, d or Lambda change (``_guard_check``) in the executor, from
        # the memo of earlier evaluations where it can
        self.guard = Guard(model, self.dt, enabled=g['guard_enabled'], analysis=AnalysisProcess())
        self._guard_pool = ThreadPoolExecutor(1, thread_name_prefix=f'{self.role}-guard',
                                              initializer=lower_this_thread)
        self.pub_model = self.create_publisher(String, '~/model', QOS_MODEL)
        self.pub_model.publish(String(data=model.to_json()))
        # the peer's model, pinned to one sender as the peer's poses are (``PeerModelInput``)
        self.peer_model = PeerModelInput(self, g['peer_model_topic'], self.role,
                                         lambda peer: self._guard_submit(self.guard.set_peer, peer),
                                         QOS_PEER_MODEL)
        self.add_on_set_parameters_callback(self._guard_check)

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
                                      if self.mode == 'pspm' else ''))

    def _guard_diagnostics(self, status, snap):
        """Diagnostics keys of the guard; re-evaluates on a delay change and warns."""
        guard, rtt = self.guard, snap['round_trip']
        self._guard_submit(guard.set_delay, rtt)
        m = guard.margin
        out = {'mode': snap['mode'],
               'round_trip_ms': f'{rtt * 1e3:.3f}' if rtt is not None else 'none',
               'round_trip_median_ms': (f"{snap['round_trip_median'] * 1e3:.3f}"
                                        if rtt is not None else 'none'),
               'round_trip_samples': str(snap['round_trip_samples']),
               'rejected_link_packets': str(snap['rejected_link_packets']),
               **self.peer_model.diagnostics(),
               'predicted_rho': f'{m.rho:.5f}', 'predicted_margin': f'{m.margin:.5f}',
               'prediction': m.text, 'guard_enabled': str(guard.enabled)}
        tank = snap['tank']
        if tank is not None:
            out.update({'tank_J': f"{tank['E']:.5f}",
                        'set_position_lag_mm': f"{tank['lag'] * 1e3:.2f}",
                        'tank_limited_samples': str(tank['limited'])})
        if m.stable is False and status.level == DiagnosticStatus.OK:
            status.level = DiagnosticStatus.WARN
            status.message = 'predicted unstable: ' + m.text
        return out

    def on_shutdown_signal(self):
        """SIGINT/SIGTERM (signal thread): coupling off at the next servo sample."""
        if self.site is not None:
            self.site.stop_coupling()

    def close(self):
        """Stop the servo loop and leave zero torque on the device."""
        if self.site is not None:
            self.site.close()
        if getattr(self, '_guard_pool', None) is not None:
            self._guard_pool.shutdown(wait=False, cancel_futures=True)
            self.guard.analysis.close()


def main(args=None):
    return spin(Controller, args)


if __name__ == '__main__':
    raise SystemExit(main())
