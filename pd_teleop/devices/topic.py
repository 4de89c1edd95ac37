"""``device:=topic``: the controller drives a separate driver node over two topics.

    <joint_states_topic>     sensor_msgs/JointState in   positions [rad], URDF convention
    <effort_command_topic>   sensor_msgs/JointState out  effort [N m], names in model order

Both best effort, keep last 1 (``QOS_LATEST``), on the controller's node; the servo
thread takes the newest joint state itself in ``read_positions``. Joint states are matched by name (any
order, extra joints ignored); a message without all the arm's joints, with a non-finite
position or with positions and names of different lengths is dropped with a warning and
counted. ``read_positions`` raises ``DeviceError`` until a first state arrives and when the
newest one is older than ``timeout`` seconds (measured on reception, on this computer's
monotonic clock, so the two computers' clocks need not agree).
"""
import time

import numpy as np
from sensor_msgs.msg import JointState

from pd_teleop.ros.conversions import joint_values
from pd_teleop.devices.base import Device, DeviceError
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.servo_io import servo_subscription, take_latest


class TopicDevice(Device):
    def __init__(self, node, joint_names, torque_limit, joint_states_topic, effort_command_topic,
                 timeout):
        self.node = node
        self.joint_names = tuple(joint_names)
        self.nq = len(self.joint_names)
        self.torque_limit = np.asarray(torque_limit, dtype=float)
        self.timeout = float(timeout)
        self.rejected = 0
        self._latest = None          # (q, monotonic receive time)
        self._states_topic = joint_states_topic
        self._pub = node.create_publisher(JointState, effort_command_topic, QOS_LATEST)
        # taken by the servo thread in read_positions (the executor never runs it)
        self._sub = servo_subscription(node, JointState, joint_states_topic, self._on_state,
                                       QOS_LATEST)
        self._cmd = JointState(name=list(self.joint_names))

    def _reject(self, why):
        self.rejected += 1
        self.node.get_logger().warn(f'joint state on {self._states_topic} dropped: {why}',
                                    throttle_duration_sec=1.0)

    def _on_state(self, msg):
        try:
            q = joint_values(msg, 'position', self.joint_names)
        except ValueError as exc:
            return self._reject(str(exc))
        self._latest = (q, time.monotonic())

    def read_positions(self):
        take_latest(self._sub)
        latest = self._latest
        if latest is None:
            raise DeviceError(f'no joint state received yet on {self._states_topic}')
        age = time.monotonic() - latest[1]
        if age > self.timeout:
            raise DeviceError(f'joint states on {self._states_topic} stale ({age:.3f} s old, '
                              f'timeout {self.timeout} s)')
        return latest[0].copy()

    def write_torques(self, tau):
        tau = self.check_torques(tau)
        self._cmd.header.stamp = self.node.get_clock().now().to_msg()
        self._cmd.effort = tau.tolist()
        self._pub.publish(self._cmd)

    def stop(self):
        """Publish a zero effort command (three times: the topic is best effort)."""
        for _ in range(3):
            try:
                self.write_torques(np.zeros(self.nq))
            except Exception:  # noqa: BLE001 - the context may already be shut down
                return
            time.sleep(0.002)
