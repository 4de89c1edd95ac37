"""``sim_device``: the MuJoCo arm as a standalone driver node (``ros2 run pd_teleop sim_device``).

For a controller started with ``device:=topic`` in another process or on another computer.
A thread of its own, each period at ``rate_hz``, applies the newest effort command (zero
torque when none arrived within ``command_timeout``), advances the physics by one period
and publishes the joint positions (``pd_teleop.ros.driver``: the topics, the pinned
command sender, the loop lag and ``/diagnostics``).

Topics (in the node's namespace, best effort, keep last 1):
    joint_states (out, sensor_msgs/JointState)   positions [rad], URDF convention
    effort_command (in, sensor_msgs/JointState)  effort [N m] by joint name
    human_wrench (in, geometry_msgs/WrenchStamped)  pushes the end-effector
"""
import queue

import numpy as np
from rclpy.node import Node

from pd_teleop.params import Table
from pd_teleop.ros.devices import Surroundings, WrenchInput, mujoco_device
from pd_teleop.ros.driver import DriverIO
from pd_teleop.ros.parameters import NodeParameters
from pd_teleop.ros.startup import (StartupError, raise_dds_threads, refuse_unknown, spin,
                                   watch_failure)
from pd_teleop.servo import ServoLoop
from pd_teleop.site_params import (driver_rows, physics_divides_period, priority_rows, rate_row,
                                   role_row, simulation_rows, spin_below_period)


def sim_device_table(role, namespace=None):
    return Table('SimDeviceParams', [role_row(f'/{role}' if namespace is None else namespace),
                                     rate_row(), *priority_rows(), *driver_rows(),
                                     *simulation_rows(role)],
                 [spin_below_period, physics_divides_period])


class SimDevice(Node):
    def __init__(self, **kwargs):
        super().__init__('sim_device', **kwargs)
        self.failed = False
        self.loop = None
        ns = self.get_namespace()
        self.params = NodeParameters(self, sim_device_table('local', ns))
        role = self.params.declare(names=('role',))['role']
        self.params.declare(sim_device_table(role, ns))
        try:
            p = self.params.start()
            self.device = mujoco_device(p)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(str(exc)) from exc
        refuse_unknown(self)
        self.dt = 1.0 / p.rate_hz
        self._pending = queue.SimpleQueue()   # work for the physics thread
        self.surroundings = Surroundings(self.device, p)
        WrenchInput(self, p.human_wrench_topic, lambda w: self._pending.put(
            self.surroundings.wrench(w)))
        self.params.on_change(self._on_change)
        watch_failure(self)
        self.device.start()
        self.loop = ServoLoop(self.dt, self._tick, name=f'{role}-sim', on_error=self._on_error,
                              priority=p.servo_priority, spin=p.servo_spin_us * 1e-6)
        self.io = DriverIO(self, p, role, self.loop, clamp=lambda tau: np.clip(
            tau, -self.device.torque_limit, self.device.torque_limit))
        self.loop.start()
        raise_dds_threads(self, p.dds_priority)
        self.get_logger().info(f'{role} simulated arm ({p.model}) at {p.rate_hz:.0f} Hz on '
                               f'{self.io.pub.topic_name}, efforts from {p.effort_command_topic}')

    def _on_change(self, snapshot, changes):
        self.io.params = snapshot
        run = self.surroundings.apply(snapshot)
        if run is not None:
            self._pending.put(run)

    def _tick(self, n, t_ns):
        while not self._pending.empty():
            self._pending.get_nowait()()
        tau = self.io.command(n)
        self.device.write_torques(tau if tau is not None else np.zeros(self.device.nq))
        self.device.sync(self.dt)
        self.io.publish(self.device.read_positions(), n + 1)   # the reading sample n + 1 starts from

    def _on_error(self, exc):
        if self.context.ok():
            self.failed = True
            self.get_logger().fatal(f'simulation stopped: {exc!r}')
        self.device.stop()

    def close(self):
        if self.loop is not None:
            self.loop.stop()
            self.device.stop()


def main(args=None):
    return spin(SimDevice, args)


if __name__ == '__main__':
    raise SystemExit(main())
