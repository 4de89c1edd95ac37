"""``controller``: one site of the teleoperator (``ros2 run pd_teleop controller``).

Runs in the site's namespace (``/local`` or ``/remote``). The node is glue around a
``pd_teleop.site.SiteCore`` (the sample's rules live there): parameters, topics, the
``~/engage`` service, diagnostics. The servo loop (``rate_hz``, 1 kHz by default) runs in a
thread of its own, apart from the executor (or in the PHANTOM's HD scheduler); per sample

    core.sense -> publish the own pose -> take the newest peer pose -> core.act -> core.sync

The pose exchange belongs to the servo thread: the executor never runs its subscription
(``pd_teleop.ros.servo_io``); the servo thread takes the newest peer pose itself. Parameter changes
are validated by the executor and applied by the servo thread at the start of its next
sample.

Topics (relative names resolve in the namespace; ``~`` is the node's own):
    pose (out, PoseStamped)          own end-effector pose, each sample, best effort
    <peer_pose_topic> (in)           the peer's pose
    ~/pose_error (PoseStamped)       position p_i - p_j, orientation xi~ = xi_i (x) xi_j*
    ~/velocity_estimate (TwistStamped)  [v; omega] estimated from the filter output
    ~/joint_state (JointState)       measured q [rad], commanded effort tau [N m]
    ~/energy (Float64MultiArray)     ``pd_teleop.site.ENERGY_COLUMNS``
    /diagnostics (DiagnosticArray)   loop timing, coupling state, device state, 1 Hz
Service: ~/engage (std_srvs/SetBool) sets ``enabled``; true also lifts a hold (below).

Who may drive the arm: the site couples to one peer publisher only. The servo thread takes
each peer pose with its sender's GID (``take_latest(with_info=True)``) and the core pins the
first accepted sender; a pose from another GID is refused and holds the coupling off. The
executor checks the graph (``peer_graph_rate_hz``): a second publisher on the peer topic,
or a pinned publisher that left while another took its place, holds the coupling off too
and is named (node and GID) in the log and on ``/diagnostics``. Only ``~/engage`` true
lifts a hold, and only while a single publisher is left (it is pinned then). Every peer
pose is checked by ``pd_teleop.plausibility`` (refusals by cause on ``/diagnostics``).

Shutdown: SIGINT/SIGTERM stop the coupling at the next servo sample (zero torque is
written from then on), then the servo loop stops and the device is left at zero torque
(``pd_teleop.ros.startup``).
"""
import queue
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import SetBool

from pd_teleop import quaternion as quat
from pd_teleop.control import check_gain
from pd_teleop.defaults import PAPER_GAINS, PAPER_LAMBDA, URDF, peer_of
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.resources import data_path
from pd_teleop.ros.backends import DEVICES, open_device
from pd_teleop.plausibility import (FUTURE_TOLERANCE, JUMP_SLACK, MAX_RATE, MAX_SPEED,
                                    REACH_MARGIN, PoseCheck, reach_of)
from pd_teleop.ros.conversions import pose_to_msg, twist_to_msg
from pd_teleop.ros.parameters import Param, ParameterTable, check_lambda, vector
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rows import phantom_rows, priority_row, rate_row, role_rows, topic_device_rows
from pd_teleop.ros.servo_io import servo_subscription, take_latest
from pd_teleop.ros.startup import StartupError, refuse_unknown, spin
from pd_teleop.servo import drain
from pd_teleop.site import (ENERGY_COLUMNS, GRAVITY_MODELS, REFUSAL_CAUSES, STALL_THRESHOLD,
                            SiteCore)

TRANSFORM_TOLERANCE = 0.005   #: HD transform vs URDF displacement that warns [m]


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


def live_rows(role, effort_limit):
    """Changeable at run time (ros2 param set); applied at the next servo sample."""
    k, d = PAPER_GAINS[role]
    return [
        Param('k', k, 'stiffness gain k_i of (12), > 0', 'N/m, N m', lo=0.0, hi=1e4,
              check=lambda v: check_gain('k', v)),
        Param('d', d, 'damping gain d_i of (12), > 0', 'N s/m, N m s', lo=0.0, hi=1e4,
              check=lambda v: check_gain('d', v)),
        Param('Lambda', [PAPER_LAMBDA] * 7, 'filter (11) rates: 7 values [p; xi] or one for all',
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
              'the coupling comes back through the engage ramp', 's', lo=0.002, hi=10.0),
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
            urdf = s['urdf'] if s['urdf'].startswith('/') else data_path('urdf', s['urdf'])
            kin = ArmKinematics(urdf)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'urdf: {exc}') from exc
        v = self.table.declare(live_rows(role, kin.effort_limit))
        self.role, self.dt, self.frame_id = role, 1.0 / s['rate_hz'], s['frame_id']
        self._decimation = self._decimation_for(v['diagnostics_rate_hz'])
        if v['stall_threshold'] <= self.dt:
            raise StartupError(f"stall_threshold must be > the servo period {self.dt:g} s, got "
                               f"{v['stall_threshold']:g}")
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
                             log=self._log, check=check, stall_threshold=v['stall_threshold'])
        self.peer_topic = None
        self._graph = {}                      # publishers on the peer topic: {gid: node name}
        self._graph_held = None               # the hold the graph check asked for (or None)
        self.table.on_change(self._on_change)

        self.pub_pose = self.create_publisher(PoseStamped, s['pose_topic'], QOS_LATEST)
        self.sub_peer = servo_subscription(self, PoseStamped, s['peer_pose_topic'], self._on_peer,
                                           QOS_LATEST)
        self.peer_topic = self.sub_peer.topic_name
        self.create_timer(1.0 / s['peer_graph_rate_hz'], self._check_graph)
        self.pub_error = self.create_publisher(PoseStamped, '~/pose_error', 100)
        self.pub_twist = self.create_publisher(TwistStamped, '~/velocity_estimate', 100)
        self.pub_joint = self.create_publisher(JointState, '~/joint_state', 100)
        self.pub_energy = self.create_publisher(Float64MultiArray, '~/energy', 100)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(SetBool, '~/engage', self._on_engage)
        self.create_timer(1.0, self._publish_diagnostics)
        self._joint_msg = JointState(name=list(kin.joint_names))
        self._energy_msg = Float64MultiArray()
        self._energy_msg.layout.dim = [MultiArrayDimension(
            label=','.join(ENERGY_COLUMNS), size=len(ENERGY_COLUMNS), stride=len(ENERGY_COLUMNS))]

        try:
            refuse_unknown(self)              # a misspelt parameter before the device moves
        except StartupError:
            self.device.stop()
            raise
        self.device.start()
        try:
            self.servo = self.device.servo_loop(self.dt, self._tick, name=f'{role}-servo',
                                                on_error=self._on_servo_error,
                                                priority=s['servo_priority'])
            self.servo.start()
        except (ValueError, RuntimeError) as exc:      # e.g. an HDError starting the scheduler
            self.device.stop()
            raise StartupError(f"device {s['device']}: the servo loop did not start: {exc}") from exc
        if 'refused' in self.servo.scheduling:
            self.get_logger().warn(f'servo thread: {self.servo.scheduling}; running with normal '
                                   'scheduling (more period jitter)')
        self.get_logger().info(
            f"{role} site: device {s['device']}, {s['rate_hz']:.0f} Hz, k={v['k']}, d={v['d']}, "
            f"Lambda={v['Lambda']}, peer {s['peer_pose_topic']}, "
            f"{'enabled' if v['enabled'] else 'disabled'}")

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

    def _on_peer(self, msg, info=None):
        """A peer pose (taken by the servo thread, with its message info): offered to the
        core, which checks it (plausibility, pinned sender); refusals logged throttled."""
        pos, ori = msg.pose.position, msg.pose.orientation
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        sender = None if info is None else info['publisher_gid']
        now_ns, t = time.time_ns(), time.monotonic()
        if info is not None and info['received_timestamp'] > 0:
            # the age since this computer's DDS received it (both on the local wall clock):
            # a pose that waited through our own stall is as old as it is, not fresh
            t -= max(0.0, (now_ns - info['received_timestamp']) * 1e-9)
        cause = self.core.offer_peer((pos.x, pos.y, pos.z), (ori.w, ori.x, ori.y, ori.z), stamp,
                                     t, frame_id=msg.header.frame_id, now_ns=now_ns,
                                     sender=sender)
        if cause is not None:
            detail = self.core.last_refusal[1]
            if cause == 'publisher':
                detail = f'from {self._publisher_name(sender)}, pinned ' \
                         f'{self._publisher_name(self.core.pinned)}'
            self.get_logger().warn(f'peer pose refused ({cause}): {detail}',
                                   throttle_duration_sec=1.0)

    def _publisher_name(self, gid):
        """'node (gid 01..)' of a publisher GID on the peer topic, from the last graph check."""
        if gid is None:
            return 'none'
        return f"{self._graph.get(gid, 'a node not in the graph')} (gid {gid.hex()})"

    def _check_graph(self):
        """Publishers on the peer topic: a second one, or a new one in place of the pinned
        one, holds the coupling off (until ~/engage) and is named."""
        infos = self.get_publishers_info_by_topic(self.peer_topic)
        graph = {bytes(i.endpoint_gid): (i.node_namespace.rstrip('/') + '/' + i.node_name)
                 for i in infos}
        self._graph = graph
        pinned = self.core.pinned
        reason = None
        if len(graph) > 1:
            others = [f'{n} (gid {g.hex()})' for g, n in graph.items() if g != pinned]
            reason = (f'{len(graph)} publishers on {self.peer_topic}: pinned '
                      f'{self._publisher_name(pinned)}, other: {", ".join(others)}')
        elif pinned is not None and graph and pinned not in graph:
            (gid, name), = graph.items()
            reason = (f'the publisher on {self.peer_topic} changed: {name} (gid {gid.hex()}) '
                      f'in place of the pinned gid {pinned.hex()}')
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
            put(lambda: core.set_stall_threshold(max(ch['stall_threshold'], 2 * self.dt)))
        if 'diagnostics_rate_hz' in ch:
            self._decimation = self._decimation_for(ch['diagnostics_rate_hz'])
        if self.surroundings is not None:
            put(self.surroundings.apply(ch))
        self.get_logger().info('parameters changed: ' + ', '.join(f'{k}={v}' for k, v in ch.items()))

    def _on_engage(self, request, response):
        if request.data:                  # an explicit engage lifts a hold, pinning the peer
            self._check_graph()
            if len(self._graph) > 1:
                response.success = False
                response.message = (f'not engaged: {len(self._graph)} publishers on '
                                    f'{self.peer_topic}: ' + ', '.join(
                                        f'{n} (gid {g.hex()})' for g, n in self._graph.items()))
                return response
            pin = next(iter(self._graph), None)
            self._pending.put(lambda: self.core.release(pin=pin))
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
        drain(self._pending)
        now = time.monotonic()
        pose = core.sense(now)
        if pose is not None:
            stamp = self.get_clock().now().to_msg()      # the sample time
            self.pub_pose.publish(pose_to_msg(pose[0], pose[1], stamp, self.frame_id))
        take_latest(self.sub_peer, self._on_peer, with_info=True)
        res = core.act(now)
        if res is not None and n % self._decimation == 0:
            self._publish_state(res)
        core.sync()

    def _decimation_for(self, rate_hz):
        """Servo samples per published diagnostics sample at ``rate_hz``."""
        return max(1, int(round(1.0 / (rate_hz * self.dt))))

    def _publish_state(self, res):
        core = self.core
        stamp = self.get_clock().now().to_msg()
        peer, xi_peer = core.peer, core.peer_orientation(res)
        if xi_peer is not None:
            self.pub_error.publish(pose_to_msg(res.p - peer.p, quat.disparity(res.xi, xi_peer),
                                               stamp, self.frame_id))
        self.pub_twist.publish(twist_to_msg(core.velocity_estimate(res), stamp, self.frame_id))
        self._joint_msg.header.stamp = stamp
        self._joint_msg.position = core.q.tolist()
        self._joint_msg.effort = res.tau.tolist()
        self.pub_joint.publish(self._joint_msg)
        self._energy_msg.data = core.energy_row(res)
        self.pub_energy.publish(self._energy_msg)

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
            'periods': str(st['periods']), 'scheduling': self.servo.scheduling,
            'coupled': str(coupled), 'enabled': str(core.enabled),
            'peer_age_s': f'{age:.4f}' if age is not None else 'none',
            'refused_peer_poses': str(sum(refused.values())),
            **{f'refused_{cause}': str(refused[cause]) for cause in REFUSAL_CAUSES},
            'held': held if held is not None else 'no',
            'pinned_peer': self._publisher_name(pinned),
            'intruder': self._graph_held or 'none',
            'peer_publishers': ', '.join(self._graph.values()) or 'none',
            'stalls': str(core.stalls),
            'torque_step_max_last_s': f'{step_max:.4f}',
            'longest_period_ms': f'{core.longest_gap * 1e3:.1f}',
            'saturated': str(last.saturated) if last is not None else 'n/a',
        }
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

    def on_shutdown_signal(self):
        """SIGINT/SIGTERM (signal thread): coupling off at the next servo sample."""
        self._stopping = True

    def close(self):
        """Stop the servo loop and leave zero torque on the device."""
        self._stopping = True
        if self.servo is not None:
            self.servo.stop()
        if self.device is not None:
            self.device.stop()


def main(args=None):
    return spin(Controller, args)


if __name__ == '__main__':
    raise SystemExit(main())
