"""``phantom_device``: one PHANTOM as a driver node (``ros2 run pd_teleop phantom_device``).

For a controller started with ``device:=topic`` (in another process or on another
computer). Its loop is the HD scheduler's 1 kHz callback: each frame it publishes the joint
positions (URDF convention) and applies the newest effort command, clamped; zero torque
when none arrived within ``command_timeout``, on a device error and on shutdown
(``pd_teleop.phantom_device``).

Topics (in the node's namespace, best effort, keep last 1):
    joint_states (out, sensor_msgs/JointState)   positions [rad], URDF convention
    effort_command (in, sensor_msgs/JointState)  effort [N m] by joint name, URDF convention

Effort commands are taken from one publisher only, as in ``sim_device``
(``pd_teleop.ros.pinning``), and how many samples late they answer a state is counted and
published on ``/diagnostics``, as there (``ros.driver_status``).
"""
import time

from rclpy.node import Node
from sensor_msgs.msg import JointState

from pd_teleop.devices import DeviceError
from pd_teleop.devices.hd_api import HDLibraryError
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.ros.parameters import Param, ParameterTable
from pd_teleop.phantom_model import JOINT_NAMES
from pd_teleop.devices.openhaptics import PhantomDevice
from pd_teleop.defaults import URDF
from pd_teleop.resources import data_path
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rows import dds_priority_row, driver_topic_rows, phantom_rows, role_rows
from pd_teleop.ros.pinning import SenderPin, follow_graph_timer, pinned_efforts
from pd_teleop.ros.conversions import joint_state_cdr, stamp_ns
from pd_teleop.ros.servo_io import servo_subscription, take_latest
from pd_teleop.ros.driver_status import driver_diagnostics
from pd_teleop.servo import LoopLag
from pd_teleop.ros.startup import (StartupError, raise_dds_threads, refuse_unknown, spin,
                                   watch_failure)


def driver_rows(role):
    return phantom_rows(prefix='') + [dds_priority_row()] + [
        Param('urdf', URDF[role], 'URDF whose effort limits clamp the torques',
              read_only=True),
    ] + driver_topic_rows()


class PhantomDriver(Node):
    def __init__(self, **kwargs):
        super().__init__('phantom_device', **kwargs)
        self.failed = False
        self.device = self.loop = None
        self.table = ParameterTable(self)
        role = self.table.declare(role_rows(self))['role']
        v = self.table.declare(driver_rows(role))
        refuse_unknown(self)                  # a misspelt parameter before the device opens
        try:
            limits = ArmKinematics(data_path('urdf', v['urdf'])).effort_limit
            self.device = PhantomDevice(v['device_name'], limits, library=v['hd_library'] or None,
                                        update_calibration=v['hd_update_calibration'])
        except (FileNotFoundError, HDLibraryError, DeviceError) as exc:
            raise StartupError(f'phantom_device: {exc}') from exc
        self.command_timeout = v['command_timeout']
        self.table.on_change(lambda ch: setattr(self, 'command_timeout',
                                                ch.get('command_timeout', self.command_timeout)))
        self._command = None         # (tau, monotonic receive time, stamp it answers [ns])
        self.lag = LoopLag()
        self.pub = self.create_publisher(JointState, v['joint_states_topic'], QOS_LATEST)
        self.sub = servo_subscription(self, JointState, v['effort_command_topic'],
                                      self._on_command, QOS_LATEST)
        self.pin = SenderPin(self, self.sub.topic_name)
        self.rejected = 0
        follow_graph_timer(self, self.pin)
        self._state_cdr = joint_state_cdr(JOINT_NAMES, ('position',))   # CDR bytes, as the controller
        watch_failure(self)
        self.loop = self.device.servo_loop(1e-3, self._tick, on_error=self._on_error)
        self.loop.start()
        raise_dds_threads(self, v['dds_priority'])
        driver_diagnostics(self, self.lag, lambda: self.rejected, None, role)
        self.get_logger().info(f"PHANTOM {v['device_name'] or '(default)'} at 1 kHz (HD scheduler) "
                               f"on {self.pub.topic_name}")

    def _on_command(self, msg, info=None):
        try:
            tau = pinned_efforts(self.pin, msg, info, JOINT_NAMES)
        except ValueError as exc:
            self.rejected += 1
            self.get_logger().warn(f'effort command dropped: {exc}', throttle_duration_sec=1.0)
            return
        self._command = (tau, time.monotonic(), stamp_ns(msg.header.stamp))

    def _tick(self, n, t_ns):
        try:
            q = self.device.read_positions()
        except DeviceError:
            if self.device.fault is not None:
                raise                                  # latched: reported, the node exits
            return                                     # no valid reading: zero torque, no state
        take_latest(self.sub, self._on_command, with_info=True)
        cmd = self._command
        if cmd is not None and time.monotonic() - cmd[1] <= self.command_timeout:
            self.device.write_torques(cmd[0])        # not writing = zero torque (stale)
            self.lag.applied(n, cmd[2])
        now_ns = self.get_clock().now().nanoseconds
        self.pub.publish(self._state_cdr.pack(q, now_ns))
        self.lag.published(n, now_ns)                  # read at the start of this frame

    def _on_error(self, exc):
        if self.context.ok():
            self.get_logger().error(f'PHANTOM: {exc}; zero torque')
            if self.device.fault is not None:
                self.failed = True

    def close(self):
        if self.device is not None:
            self.device.stop()


def main(args=None):
    return spin(PhantomDriver, args)


if __name__ == '__main__':
    raise SystemExit(main())
