"""``sim_device``: the MuJoCo arm as a standalone driver node (``ros2 run pd_teleop sim_device``).

For a controller started with ``device:=topic`` in another process or on another computer.
Its physics loop runs in a thread of its own at ``rate_hz``; per period it applies the
newest effort command (zero torque when none arrived within ``command_timeout``: a lost
controller leaves the arm to gravity, as a real device's amplifier watchdog does),
advances the physics by one period and publishes the joint positions.

Topics (in the node's namespace, both best effort, keep last 1):
    joint_states (out, sensor_msgs/JointState)   positions [rad], URDF convention
    effort_command (in, sensor_msgs/JointState)  effort [N m] by joint name
    human_wrench (in, geometry_msgs/WrenchStamped)  pushes the end-effector

Each effort command's header stamp names the joint state it answers (``devices.topic``);
the node counts how many samples late the answers drive the arm (``servo.LoopLag``) and
publishes the counts on ``/diagnostics`` once a second (``ros.driver_status``).

Effort commands are taken from one publisher only (``pd_teleop.ros.pinning``): the first
sender is pinned, commands from any other are dropped, counted and the sender named in a
throttled warning; once the pinned publisher has left the graph (a controller restart) the
next sole publisher is pinned.
"""
import queue
import time

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState

from pd_teleop.ros.parameters import ParameterTable
from pd_teleop.phantom_model import JOINT_NAMES
from pd_teleop.servo import LoopLag, ServoLoop, drain
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rows import (dds_priority_row, driver_topic_rows, priority_row, rate_row,
                                role_rows, sim_rows, spin_row, spin_seconds)
from pd_teleop.ros.pinning import SenderPin, follow_graph_timer, pinned_efforts
from pd_teleop.ros.conversions import joint_state_cdr, stamp_ns
from pd_teleop.ros.servo_io import servo_subscription, take_latest
from pd_teleop.ros.driver_status import driver_diagnostics
from pd_teleop.ros.startup import (StartupError, raise_dds_threads, refuse_unknown, spin,
                                   watch_failure)
from pd_teleop.devices.from_parameters import SimulatedSurroundings


def driver_rows():
    return [
        rate_row(),
        priority_row(),
        spin_row(),
        dds_priority_row(),
    ] + driver_topic_rows()


class SimDevice(Node):
    def __init__(self, **kwargs):
        super().__init__('sim_device', **kwargs)
        self.failed = False
        self.loop = None
        self.table = ParameterTable(self)
        role = self.table.declare(role_rows(self))['role']
        v = self.table.declare(driver_rows())
        sv = self.table.declare(sim_rows(role))
        self.dt = 1.0 / v['rate_hz']
        try:
            self.spin = spin_seconds(v)
        except ValueError as exc:
            raise StartupError(str(exc)) from exc
        self._pending = queue.SimpleQueue()
        try:
            self.surroundings = SimulatedSurroundings(self, sv, self.dt, self._pending)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(str(exc)) from exc
        self.device = self.surroundings.device
        self.command_timeout = v['command_timeout']
        self._command = None         # (tau, monotonic receive time, stamp it answers [ns])
        self.lag = LoopLag()
        self.rejected = 0
        self.table.on_change(self._on_change)
        self.pub = self.create_publisher(JointState, v['joint_states_topic'], QOS_LATEST)
        self.sub = servo_subscription(self, JointState, v['effort_command_topic'],
                                      self._on_command, QOS_LATEST)
        self.pin = SenderPin(self, self.sub.topic_name)
        follow_graph_timer(self, self.pin)
        self._state_cdr = joint_state_cdr(JOINT_NAMES, ('position',))   # CDR bytes, as the controller
        watch_failure(self)
        refuse_unknown(self)
        self.device.start()
        self.loop = ServoLoop(self.dt, self._tick, name=f'{role}-sim', on_error=self._on_error,
                              priority=v['servo_priority'], spin=self.spin)
        self.loop.start()
        raise_dds_threads(self, v['dds_priority'])
        driver_diagnostics(self, self.lag, lambda: self.rejected, self.loop, role)
        self.get_logger().info(f"{role} simulated arm ({sv['model']}) at {v['rate_hz']:.0f} Hz on "
                               f"{self.pub.topic_name}, efforts from {v['effort_command_topic']}")

    def _on_change(self, ch):
        self.command_timeout = ch.get('command_timeout', self.command_timeout)
        self._pending.put(self.surroundings.apply(ch))

    def _on_command(self, msg, info=None):
        try:
            tau = pinned_efforts(self.pin, msg, info, JOINT_NAMES)
        except ValueError as exc:
            return self._reject(str(exc))
        self._command = (np.clip(tau, -self.device.torque_limit, self.device.torque_limit),
                         time.monotonic(), stamp_ns(msg.header.stamp))

    def _reject(self, why):
        self.rejected += 1
        self.get_logger().warn(f'effort command dropped: {why}', throttle_duration_sec=1.0)

    def _tick(self, n, t_ns):
        drain(self._pending)
        take_latest(self.sub, self._on_command, with_info=True)
        cmd = self._command
        fresh = cmd is not None and time.monotonic() - cmd[1] <= self.command_timeout
        self.device.write_torques(cmd[0] if fresh else np.zeros(self.device.nq))
        if fresh:
            self.lag.applied(n, cmd[2])
        self.device.sync(self.dt)
        now_ns = self.get_clock().now().nanoseconds
        self.pub.publish(self._state_cdr.pack(self.device.read_positions(), now_ns))
        self.lag.published(n + 1, now_ns)              # the reading sample n + 1 starts from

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
