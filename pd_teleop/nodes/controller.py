"""``controller``: one site of the teleoperator (``ros2 run pd_teleop controller``).

Runs in the site's namespace (``/local`` or ``/remote``). The servo loop (``rate_hz``, 1 kHz
by default) runs in a thread of its own, apart from the executor; per sample it

    reads q from the device -> pose and Jacobian (Pinocchio) -> filter (11) -> torques (12)
    -> limits -> writes tau to the device -> publishes its pose for the peer.

The last peer pose received (validated on reception) is all it takes from the other site.
Coupling is applied while ``enabled`` is true and the peer pose is younger than
``peer_timeout``; it is engaged through a smooth ramp of ``engage_ramp`` seconds from zero
coupling torque (no torque step), and dropped at once when the peer is lost or disabled
(gravity compensation only). A device that cannot be read gets zero torque and the pose is
not published, so the peer decouples too. Parameter changes are queued by the executor and
applied by the servo thread at the start of its next sample.

Topics (relative names resolve in the namespace; ``~`` is the node's own):
    pose (out, PoseStamped)          own end-effector pose, each sample, best effort
    <peer_pose_topic> (in)           the peer's pose
    ~/pose_error (PoseStamped)       position p_i - p_j, orientation xi~ = xi_i (x) xi_j*
    ~/velocity_estimate (TwistStamped)  [v; omega] estimated from the filter output
    ~/joint_state (JointState)       measured q [rad], commanded effort tau [N m]
    ~/energy (Float64MultiArray)     [kinetic, filter, W, coupled, saturated] (see ENERGY_COLUMNS)
    /diagnostics (DiagnosticArray)   loop timing, coupling state, device state, 1 Hz
Service: ~/engage (std_srvs/SetBool) sets ``enabled``.
"""
import queue
import time
from functools import partial

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import SetBool

from pd_teleop_sim.models import URDF

from .. import quaternion as quat
from ..control import SiteController, check_gain, coupling_energy, limit_torques
from ..conversions import msg_to_pose, pose_to_msg, twist_to_msg
from ..device import DeviceError
from ..experiment import ExperimentConfig
from ..kinematics import ArmKinematics
from ..parameters import Param, ParameterTable, check_lambda, vector
from ..phantom import TABLE_I_LOCAL, TABLE_I_REMOTE, gravity_eq16_urdf
from ..resources import data_path
from .common import (QOS_LATEST, SimulatedSurroundings, StartupError, drain, priority_row,
                     rate_row, role_rows, servo_node, sim_rows, spin, take_latest)

#: the paper's gains (Section IV)
PAPER = ExperimentConfig()
GAINS = {'local': (PAPER.k_l, PAPER.d_l), 'remote': (PAPER.k_r, PAPER.d_r)}
DEVICES = ('mujoco', 'topic', 'phantom')
ENERGY_COLUMNS = ('kinetic', 'filter', 'W', 'coupled', 'saturated')


def structural_rows(role):
    """Fixed at start-up (read-only)."""
    peer = 'remote' if role == 'local' else 'local'
    return [
        Param('device', 'mujoco', 'device back-end', read_only=True, choices=DEVICES),
        Param('urdf', URDF[role], 'URDF of the arm (file under share/pd_teleop/urdf, '
              'or an absolute path)', read_only=True),
        Param('gravity', 'urdf', 'gravity compensation: urdf (Pinocchio) or paper (eq. 16)',
              read_only=True, choices=('urdf', 'paper')),
        rate_row(),
        priority_row(),
        Param('frame_id', 'world', 'frame of the published poses (the site\'s world)',
              read_only=True),
        Param('pose_topic', 'pose', 'own end-effector pose (PoseStamped, out)', read_only=True),
        Param('peer_pose_topic', f'/{peer}/pose', "the peer's pose (PoseStamped, in)",
              read_only=True),
        Param('joint_states_topic', 'joint_states', 'device:=topic: joint positions in '
              '(JointState)', read_only=True),
        Param('effort_command_topic', 'effort_command', 'device:=topic: joint efforts out '
              '(JointState)', read_only=True),
        Param('device_timeout', 0.05, 'device:=topic: joint states older than this are '
              'a lost device', 's', read_only=True, lo=0.001, hi=10.0),
        Param('device_name', '', 'device:=phantom: OpenHaptics device name (empty: the '
              'default device)', read_only=True),
        Param('hd_library', '', 'device:=phantom: path of libHD.so (empty: $PD_TELEOP_HD_LIBRARY, '
              'else libHD.so from the library path)', read_only=True),
        Param('hd_update_calibration', False, 'device:=phantom: call hdUpdateCalibration when '
              'the device asks for it (only with the arm in its reset position)', read_only=True),
    ]


def live_rows(role, effort_limit):
    """Changeable at run time (ros2 param set); applied at the next servo sample."""
    k, d = GAINS[role]
    return [
        Param('k', k, 'stiffness gain k_i of (12), > 0', 'N/m, N m', lo=0.0, hi=1e4,
              check=lambda v: check_gain('k', v)),
        Param('d', d, 'damping gain d_i of (12), > 0', 'N s/m, N m s', lo=0.0, hi=1e4,
              check=lambda v: check_gain('d', v)),
        Param('Lambda', [float(PAPER.Lambda)] * 7, 'filter (11) rates: 7 values [p; xi] or one for all',
              '1/s', dynamic=True, check=check_lambda),
        Param('tau_max', [float(x) for x in effort_limit], 'joint torque limits, at most the '
              "URDF's effort limits", 'N m',
              check=vector('tau_max', len(effort_limit), lo=1e-9, hi=effort_limit, unit='N m')),
        Param('enabled', True, 'coupling engaged (also set by the ~/engage service)'),
        Param('engage_ramp', 0.5, 'coupling torque ramps from 0 to full over this time '
              'when engaging (0: a step, as in the paper)', 's', lo=0.0, hi=10.0),
        Param('peer_timeout', 0.25, 'a peer pose older than this decouples the arms', 's',
              lo=0.001, hi=10.0),
        Param('diagnostics_rate_hz', 100.0, 'rate of ~/pose_error, ~/velocity_estimate, '
              '~/joint_state, ~/energy', 'Hz', lo=1.0, hi=10000.0),
    ]


GAIN_TAU = 0.05   #: time constant with which k and d approach a new value [s]
TRANSFORM_TOLERANCE = 0.005   #: HD transform vs URDF displacement that warns [m]


def engage_scale(phase):
    """Coupling scale in [0, 1] at ramp progress ``phase`` in [0, 1]: 0.5 - 0.5 cos(pi phase).

    The controller advances the phase by dt / engage_ramp per sample, so changing
    ``engage_ramp`` mid-ramp changes the rate only, never the scale (C1, zero slope at ends).
    """
    phase = min(max(phase, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * phase)


class Controller(Node):
    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        self.failed = False
        self.servo = None
        self.device = None
        self.table = ParameterTable(self)
        role = self.table.declare(role_rows(self))['role']
        s = self.table.declare(structural_rows(role))
        try:
            urdf = s['urdf'] if s['urdf'].startswith('/') else data_path('urdf', s['urdf'])
            self.kin = ArmKinematics(urdf)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'urdf: {exc}') from exc
        v = self.table.declare(live_rows(role, self.kin.effort_limit))
        self.role, self.dt, self.frame_id = role, 1.0 / s['rate_hz'], s['frame_id']
        gravity = self.kin.gravity if s['gravity'] == 'urdf' else partial(
            gravity_eq16_urdf, table=TABLE_I_LOCAL if role == 'local' else TABLE_I_REMOTE)
        self.ctrl = SiteController(self.kin, role, v['k'], v['d'], v['Lambda'], self.dt,
                                   v['tau_max'], gravity=gravity)
        self.enabled, self.engage_ramp = v['enabled'], v['engage_ramp']
        self.peer_timeout = v['peer_timeout']
        self._decimation = self._decimation_for(v['diagnostics_rate_hz'])
        # The pose exchange belongs to the servo thread: its endpoints live on a second node
        # that no executor spins, and the servo takes the newest peer pose itself each sample.
        self.io = servo_node(self)
        self.surroundings = None
        self._pending = queue.SimpleQueue()   # work for the servo thread (parameter changes)
        if s['device'] == 'mujoco':
            sv = self.table.declare(sim_rows(role))
            try:
                self.surroundings = SimulatedSurroundings(self, sv, self.dt, self._pending)
            except (FileNotFoundError, ValueError) as exc:
                raise StartupError(f'device mujoco: {exc}') from exc
            self.device = self.surroundings.device
        elif s['device'] == 'topic':
            from .topic_device import TopicDevice
            self.device = TopicDevice(self.io, self.kin.joint_names, self.kin.effort_limit,
                                      s['joint_states_topic'], s['effort_command_topic'],
                                      s['device_timeout'])
        else:
            from ..hd import HDLibraryError
            from ..phantom_device import PhantomDevice
            if abs(s['rate_hz'] - 1000.0) > 1e-9:
                raise StartupError(f"device phantom: the HD scheduler runs at 1 kHz; rate_hz must "
                                   f"be 1000.0, got {s['rate_hz']}")
            try:
                self.device = PhantomDevice(s['device_name'], self.kin.effort_limit,
                                            library=s['hd_library'] or None,
                                            update_calibration=s['hd_update_calibration'])
            except (HDLibraryError, DeviceError) as exc:
                raise StartupError(f'device phantom: {exc}') from exc
        self.table.on_change(self._on_change)

        # state shared with the servo thread (each a single reference, replaced whole)
        self._peer = None             # (p, xi, monotonic receive time, stamp ns)
        self.rejected_peer = 0
        self.reordered_peer = 0
        self.coupled = False
        self._phase = 0.0             # engage ramp progress in [0, 1]
        self._gain_target = (self.ctrl.k, self.ctrl.d)
        self._device_error = None
        self.last = None              # last StepResult
        self._transform_ref = None
        self._hd_device = hasattr(self.device, 'position_hd')   # device:=phantom
        self._steps = 0

        self.pub_pose = self.io.create_publisher(PoseStamped, s['pose_topic'], QOS_LATEST)
        self.sub_peer = self.io.create_subscription(PoseStamped, s['peer_pose_topic'],
                                                    self._on_peer, QOS_LATEST)
        self.pub_error = self.create_publisher(PoseStamped, '~/pose_error', 100)
        self.pub_twist = self.create_publisher(TwistStamped, '~/velocity_estimate', 100)
        self.pub_joint = self.create_publisher(JointState, '~/joint_state', 100)
        self.pub_energy = self.create_publisher(Float64MultiArray, '~/energy', 100)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(SetBool, '~/engage', self._on_engage)
        self.create_timer(1.0, self._publish_diagnostics)
        self._joint_msg = JointState(name=list(self.kin.joint_names))
        self._energy_msg = Float64MultiArray()
        self._energy_msg.layout.dim = [MultiArrayDimension(
            label=','.join(ENERGY_COLUMNS), size=len(ENERGY_LABELS), stride=len(ENERGY_LABELS))]

        from ..servo import ServoLoop
        self.device.start()
        loop = getattr(self.device, 'servo_loop', None) or ServoLoop   # the HD scheduler, or ours
        try:
            self.servo = loop(self.dt, self._tick, name=f'{role}-servo',
                              on_error=self._on_servo_error, priority=s['servo_priority'])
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
            f"{'enabled' if self.enabled else 'disabled'}")

    # --- executor side ---------------------------------------------------------------------
    def _on_peer(self, msg):
        try:
            p, xi = msg_to_pose(msg)
        except ValueError as exc:
            self.rejected_peer += 1
            self.get_logger().warn(f'peer pose ignored: {exc}', throttle_duration_sec=1.0)
            return
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        old, now = self._peer, time.monotonic()
        if old is not None and stamp < old[3] and now - old[2] <= self.peer_timeout:
            # older than the (still fresh) one we have: reordered in transport. A stored pose
            # that is stale no longer blocks (a peer restarted with its clock behind).
            self.reordered_peer += 1
            return
        self._peer = (p, xi, now, stamp)

    def _on_change(self, ch):
        if 'Lambda' in ch:                  # bumpless by construction (filter state rescaled)
            self._pending.put(lambda: self.ctrl.set_gains(Lambda=ch['Lambda']))
        if 'k' in ch or 'd' in ch:          # approached over GAIN_TAU: no torque step
            target = (ch.get('k', self._gain_target[0]), ch.get('d', self._gain_target[1]))
            self._gain_target = target
        if 'tau_max' in ch:
            self._pending.put(lambda: self.ctrl.set_tau_max(ch['tau_max']))
        if 'enabled' in ch:
            self.enabled = bool(ch['enabled'])
        self.engage_ramp = ch.get('engage_ramp', self.engage_ramp)
        self.peer_timeout = ch.get('peer_timeout', self.peer_timeout)
        if 'diagnostics_rate_hz' in ch:
            self._decimation = self._decimation_for(ch['diagnostics_rate_hz'])
        if self.surroundings is not None:
            self._pending.put(self.surroundings.apply(ch))
        self.get_logger().info('parameters changed: ' + ', '.join(f'{k}={v}' for k, v in ch.items()))

    def _on_engage(self, request, response):
        result = self.set_parameters([Parameter('enabled', value=bool(request.data))])[0]
        response.success = result.successful
        response.message = ('coupling ' + ('engaged' if request.data else 'disengaged')
                            if result.successful else result.reason)
        return response

    # --- servo thread ------------------------------------------------------------------------
    def _tick(self, n, t_ns):
        drain(self._pending)
        try:
            q = self.device.read_positions()
            stamp = self.get_clock().now().to_msg()      # the sample time
        except DeviceError as exc:
            self._lost_device(exc)
            return
        if self._device_error is not None:
            self.get_logger().info(f'device reading again (was: {self._device_error})')
            self._device_error = None
        take_latest(self.sub_peer, self._on_peer)
        peer = self._peer
        fresh = peer is not None and time.monotonic() - peer[2] <= self.peer_timeout
        couple = self.enabled and fresh
        if couple and not self.coupled:
            self._phase = 0.0
        if self.coupled and not couple:
            self.get_logger().warn('decoupled: ' + ('disabled' if not self.enabled else
                                   'peer pose lost' if peer is None else
                                   f'peer pose {time.monotonic() - peer[2]:.3f} s old'))
        self.coupled = couple
        self._approach_gains()
        try:
            if couple:
                res = self.ctrl.step(q, peer[0], peer[1], engage_scale(self._phase))
                self._phase = min(1.0, self._phase + self.dt / self.engage_ramp
                                  if self.engage_ramp > 0 else 1.0)
            else:
                res = self.ctrl.step(q)
            tau = res.tau
        except (ValueError, FloatingPointError) as exc:
            self.get_logger().error(f'servo step failed, gravity only: {exc}',
                                    throttle_duration_sec=1.0)
            self.coupled, res = False, None
            tau = self._gravity_only(q)
        self.device.write_torques(tau)
        if res is not None:
            self.last = res
            if self._hd_device and self._transform_ref is None and self.device.position_hd is not None:
                self._transform_ref = (self.device.position_hd.copy(), res.p.copy())
            self.pub_pose.publish(pose_to_msg(res.p, res.xi, stamp, self.frame_id))
            if n % self._decimation == 0:
                self._publish_state(q, res, peer if fresh else None)
        self._steps += 1
        self.device.sync(self.dt)

    def _decimation_for(self, rate_hz):
        """Servo samples per published diagnostics sample at ``rate_hz``."""
        return max(1, int(round(1.0 / (rate_hz * self.dt))))

    def _approach_gains(self):
        """k and d move toward their targets with time constant GAIN_TAU (no torque step)."""
        k_t, d_t = self._gain_target
        k, d = self.ctrl.k, self.ctrl.d
        if k != k_t or d != d_t:
            a = min(1.0, self.dt / GAIN_TAU)
            k, d = k + a * (k_t - k), d + a * (d_t - d)
            if abs(k - k_t) <= 1e-9 * k_t and abs(d - d_t) <= 1e-9 * d_t:
                k, d = k_t, d_t
            self.ctrl.set_gains(k=k, d=d)

    def _gravity_only(self, q):
        try:
            tau, _ = limit_torques(np.zeros(self.kin.nq), self.ctrl.gravity(q), self.ctrl.tau_max)
            if np.all(np.isfinite(tau)):
                return tau
        except (ValueError, FloatingPointError):
            pass
        return np.zeros(self.kin.nq)

    def _lost_device(self, exc):
        if self._device_error is None:
            if self._steps == 0:
                self.get_logger().info(f'waiting for the device: {exc}')
            else:
                self.get_logger().error(f'device lost, zero torque, not publishing the pose: {exc}')
        self._device_error = str(exc)
        self.coupled = False
        try:
            self.device.write_torques(np.zeros(self.kin.nq))
        except Exception as err:  # noqa: BLE001 - the device is already failing
            self.get_logger().error(f'zero torque could not be written: {err}',
                                    throttle_duration_sec=1.0)

    def _publish_state(self, q, res, peer):
        stamp = self.get_clock().now().to_msg()
        W = float('nan')
        if peer is not None:
            xi_peer = res.xi_peer if res.coupled else quat.continuous(peer[1], res.xi)
            xt = quat.disparity(res.xi, xi_peer)
            self.pub_error.publish(pose_to_msg(res.p - peer[0], xt, stamp, self.frame_id))
            W = coupling_energy(self.ctrl.k, res.p, res.xi, peer[0], xi_peer)
        lam = self.ctrl.filter.Lambda
        v_hat = lam[:3] * res.y_dot[:3]
        w_hat = 2.0 * quat.U(res.xi).T @ (lam[3:] * res.y_dot[3:])
        self.pub_twist.publish(twist_to_msg(np.concatenate((v_hat, w_hat)), stamp, self.frame_id))
        self._joint_msg.header.stamp = stamp
        self._joint_msg.position = q.tolist()
        self._joint_msg.effort = res.tau.tolist()
        self.pub_joint.publish(self._joint_msg)
        self._energy_msg.data = [float(self.device.kinetic_energy()),
                                 float(0.5 * self.ctrl.d * res.y_dot @ res.y_dot), float(W),
                                 float(res.coupled), float(res.saturated)]
        self.pub_energy.publish(self._energy_msg)

    def _on_servo_error(self, exc):
        """The servo loop failed (its thread, or the HD callback): zero torque, then exit.

        Runs in the failing thread; the device is stopped by ``close`` from the main thread
        (the 1 Hz watchdog raises SystemExit), never from inside the HD callback.
        """
        try:
            self.device.write_torques(np.zeros(self.kin.nq))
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
        st = self.servo.stats.summary()
        status = DiagnosticStatus(name=f'pd_teleop: {self.get_fully_qualified_name()}',
                                  hardware_id=self.role)
        if self._device_error is not None:
            status.level, status.message = DiagnosticStatus.ERROR, 'device: ' + self._device_error
        elif not self.coupled:
            status.level, status.message = DiagnosticStatus.WARN, 'decoupled (gravity only)'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'coupled'
        peer = self._peer
        values = {
            'rate_hz': f"{st['rate_hz']:.1f}",
            'period_p50_ms': f"{st['p50_s'] * 1e3:.3f}",
            'period_p99_ms': f"{st['p99_s'] * 1e3:.3f}",
            'period_max_ms': f"{st['max_s'] * 1e3:.3f}",
            'period_p99_last_1000_ms': f"{st['recent_p99_s'] * 1e3:.3f}",
            'period_max_last_1000_ms': f"{st['recent_max_s'] * 1e3:.3f}",
            'overruns': str(st['overruns']), 'missed_deadlines': str(st['missed']),
            'periods': str(st['periods']), 'scheduling': self.servo.scheduling,
            'coupled': str(self.coupled), 'enabled': str(self.enabled),
            'peer_age_s': f'{time.monotonic() - peer[2]:.4f}' if peer else 'none',
            'rejected_peer_poses': str(self.rejected_peer),
            'reordered_peer_poses': str(self.reordered_peer),
            'saturated': str(self.last.saturated) if self.last else 'n/a',
        }
        mismatch = self._transform_mismatch()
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

    def _transform_mismatch(self):
        """device:=phantom: |(p_HD - p_HD,0) - (p - p_0)| [m], the device's own wrist point
        (HD_CURRENT_TRANSFORM) against the URDF kinematics, both displacements since the first
        sample (the HD origin is the device's); None for other devices."""
        p_hd, last = getattr(self.device, 'position_hd', None), self.last
        if p_hd is None or last is None or self._transform_ref is None:
            return None
        return float(np.linalg.norm((p_hd - self._transform_ref[0]) - (last.p - self._transform_ref[1])))

    def close(self):
        """Stop the servo loop and leave zero torque on the device."""
        if self.servo is not None:
            self.servo.stop()
        if self.device is not None:
            self.device.stop()
        if getattr(self, 'io', None) is not None:
            self.io.destroy_node()


def main(args=None):
    return spin(Controller, args)


if __name__ == '__main__':
    raise SystemExit(main())
