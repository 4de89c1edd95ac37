"""A driver node's topics (``sim_device``, ``phantom_device``): effort commands in, joint states out.

For a controller started with ``device:=topic``. ``DriverIO`` is what both driver nodes do
besides running their device:

* the effort commands (``sensor_msgs/JointState``, by joint name), taken in the driver's
  loop with their sender, from one publisher only (``graph.follow_graph``: once the pinned
  publisher has left, the next sole one is pinned); a command from another sender, or a
  malformed one, is dropped, counted and named in a throttled warning; one older than
  ``command_timeout`` is none (zero torque, as a real amplifier's watchdog);
* the joint states (``joint_states``, CDR bytes, stamped with the sample time);
* the loop lag (``servo.LoopLag``: a command's stamp names the joint state it answers) and
  ``/diagnostics`` once a second, ``pd_teleop driver: <node>``
  (``defaults.DRIVER_STATUS_PREFIX``): WARN when more than ``LATE_SHARE`` of the last
  second's samples were driven two or more samples late (the shipped gains are predicted
  stable with one: ``docs/stability.md``), or none was driven by a command.
"""
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from sensor_msgs.msg import JointState

from pd_teleop.defaults import DRIVER_STATUS_PREFIX
from pd_teleop.phantom_model import JOINT_NAMES
from pd_teleop.pinning import SenderPin, gid_label
from pd_teleop.ros.conversions import joint_state_cdr, joint_values, stamp_ns
from pd_teleop.ros.diagnostics import diagnostic_array
from pd_teleop.ros.graph import follow_graph_timer
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rclpy_api import PolledSubscription
from pd_teleop.servo import LoopLag

LATE_SHARE = 0.01   #: share of a second's samples at lag >= 2 above which the status warns


class DriverIO:
    """The driver topics of ``node`` with its snapshot ``params`` (module docstring); loop: its
    ``servo.ServoLoop`` (its period figures on /diagnostics), or None (the HD scheduler);
    clamp: callable(tau) -> tau, the device's torque limits applied to each command."""

    def __init__(self, node, params, role, loop=None, clamp=None):
        self.node, self.params, self.role, self.loop = node, params, role, loop
        self.clamp = clamp or (lambda tau: tau)
        self.lag = LoopLag()
        self.rejected = 0
        self._command = None         # (tau, monotonic receive time, stamp it answers [ns])
        self.pub = node.create_publisher(JointState, params.joint_states_topic, QOS_LATEST)
        self.sub = PolledSubscription(node, JointState, params.effort_command_topic,
                                      self._on_command, QOS_LATEST, sender=True)
        self.pin = SenderPin()
        self.names = follow_graph_timer(node, self.pin, self.sub.topic_name)
        self._state_cdr = joint_state_cdr(JOINT_NAMES, ('position',))   # as the controller's
        self._pub_diag = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._last = {'late': 0, 'driven': 0}
        node.create_timer(1.0, self._diagnostics)

    def _on_command(self, msg, info=None):
        gid = None if info is None else info['publisher_gid']
        try:
            if not self.pin.take(gid):
                raise ValueError(f'from {gid_label(gid, self.names)}, not the pinned '
                                 f'{gid_label(self.pin.pinned, self.names)}')
            tau = joint_values(msg, 'effort', JOINT_NAMES)
        except ValueError as exc:
            self.rejected += 1
            self.node.get_logger().warn(f'effort command dropped: {exc}', throttle_duration_sec=1.0)
            return
        self._command = (self.clamp(tau), time.monotonic(), stamp_ns(msg.header.stamp))

    def command(self, n):
        """The newest fresh effort command (n,) [N m] for sample n, or None (zero torque)."""
        self.sub.take()
        cmd = self._command
        if cmd is None or time.monotonic() - cmd[1] > self.params.command_timeout:
            return None
        self.lag.applied(n, cmd[2])
        return cmd[0]

    def publish(self, q, k):
        """The joint state q (n,) [rad] that sample k's torque will be computed from."""
        now_ns = self.node.get_clock().now().nanoseconds
        self.pub.publish(self._state_cdr.pack(q, now_ns))
        self.lag.published(k, now_ns)

    def _diagnostics(self):
        counts = list(self.lag.counts)            # one copy: the driver's loop adds meanwhile
        late, driven = sum(counts[2:]), sum(counts)
        new_late, new_driven = late - self._last['late'], driven - self._last['driven']
        self._last.update(late=late, driven=driven)
        values = {k: str(v) for k, v in self.lag.summary().items()}
        share = new_late / new_driven if new_driven else float('nan')
        values['loop_lag_2_or_more_last_s'] = f'{share:.4f}'
        values['rejected_commands'] = str(self.rejected)
        if self.loop is not None:
            st = self.loop.stats.summary()
            values.update({'rate_hz': f"{st['rate_hz']:.1f}",
                           'period_p99_ms': f"{st['p99_s'] * 1e3:.3f}",
                           'period_max_ms': f"{st['max_s'] * 1e3:.3f}",
                           'missed_deadlines': str(st['missed'])})
        level, message = DiagnosticStatus.OK, 'driven at most one sample late'
        if new_driven == 0:
            level, message = DiagnosticStatus.WARN, 'no effort command applied'
        elif share > LATE_SHARE:
            level = DiagnosticStatus.WARN
            message = f'{share:.1%} of the last second driven two or more samples late'
        self._pub_diag.publish(diagnostic_array(
            self.node, DRIVER_STATUS_PREFIX + self.node.get_fully_qualified_name(), self.role,
            level, message, values))
