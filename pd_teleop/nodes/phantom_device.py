"""``phantom_device``: one PHANTOM as a driver node (``ros2 run pd_teleop phantom_device``).

For a controller started with ``device:=topic`` in another process or on another computer.
Each frame of the HD scheduler's 1 kHz callback (``pd_teleop.devices.openhaptics``) it
publishes the joint positions and applies the newest effort command, clamped; zero torque
when none arrived within ``command_timeout``, on a device error and on shutdown (the
topics, the pinned command sender, the loop lag and ``/diagnostics``: ``ros.driver``).

Topics (in the node's namespace, best effort, keep last 1):
    joint_states (out, sensor_msgs/JointState)   positions [rad], URDF convention
    effort_command (in, sensor_msgs/JointState)  effort [N m] by joint name, URDF convention
"""
from rclpy.node import Node

from pd_teleop.defaults import URDF
from pd_teleop.devices import DeviceError
from pd_teleop.devices.hd_api import HDLibraryError
from pd_teleop.devices.openhaptics import PhantomDevice
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.params import Row, Table
from pd_teleop.resources import data_path
from pd_teleop.ros.driver import DriverIO
from pd_teleop.ros.parameters import NodeParameters
from pd_teleop.ros.startup import (StartupError, raise_dds_threads, refuse_unknown, spin,
                                   watch_failure)
from pd_teleop.site_params import dds_priority_row, driver_rows, phantom_rows, role_row


def phantom_device_table(role, namespace=None):
    return Table('PhantomDeviceParams', [
        role_row(f'/{role}' if namespace is None else namespace), *phantom_rows(prefix=''),
        dds_priority_row(),
        Row('urdf', URDF[role], 'URDF whose effort limits clamp the torques', live=False,
            consumer='device'),
        *driver_rows()])


class PhantomDriver(Node):
    def __init__(self, **kwargs):
        super().__init__('phantom_device', **kwargs)
        self.failed = False
        self.device = self.loop = None
        ns = self.get_namespace()
        self.params = NodeParameters(self, phantom_device_table('local', ns))
        role = self.params.declare(names=('role',))['role']
        self.params.declare(phantom_device_table(role, ns))
        p = self.params.start()
        refuse_unknown(self)                  # a misspelt parameter before the device opens
        try:
            limits = ArmKinematics(data_path('urdf', p.urdf)).effort_limit
            self.device = PhantomDevice(p.device_name, limits, library=p.hd_library or None,
                                        update_calibration=p.hd_update_calibration)
        except (FileNotFoundError, HDLibraryError, DeviceError) as exc:
            raise StartupError(f'phantom_device: {exc}') from exc
        self.io = DriverIO(self, p, role)
        self.params.on_change(lambda snapshot, changes: setattr(self.io, 'params', snapshot))
        watch_failure(self)
        self.loop = self.device.servo_loop(1e-3, self._tick, on_error=self._on_error)
        self.loop.start()
        raise_dds_threads(self, p.dds_priority)
        self.get_logger().info(f"PHANTOM {p.device_name or '(default)'} at 1 kHz (HD scheduler) "
                               f'on {self.io.pub.topic_name}')

    def _tick(self, n, t_ns):
        try:
            q = self.device.read_positions()
        except DeviceError:
            if self.device.fault is not None:
                raise                                  # latched: reported, the node exits
            return                                     # no valid reading: zero torque, no state
        tau = self.io.command(n)
        if tau is not None:
            self.device.write_torques(tau)             # not writing = zero torque (stale)
        self.io.publish(q, n)                          # read at the start of this frame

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
