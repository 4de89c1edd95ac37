"""The device back-ends opened from a node's parameters (ROS side of ``pd_teleop.devices``).

``open_device`` picks the controller's back-end (mujoco, topic or phantom);
``SimulatedSurroundings`` builds the MuJoCo device and keeps its surroundings (simulated human,
wall, a pushing wrench topic) in step with the node's parameters.
"""
from geometry_msgs.msg import WrenchStamped

from pd_teleop.devices.base import DeviceError
from pd_teleop.ros.conversions import msg_to_wrench
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rows import sim_rows
from pd_teleop.ros.startup import StartupError

DEVICES = ('mujoco', 'topic', 'phantom')


def open_device(node, values, kin, dt, pending):
    """(device, surroundings) for ``values['device']``; StartupError (one line) on failure.

    node: the controller (declares the simulation's rows for ``mujoco``, holds the ``topic``
    device's endpoints); values: the structural parameters;
    kin: the arm's ``ArmKinematics`` (joint names and effort limits); dt: servo period [s];
    pending: the queue of work for the servo thread. ``surroundings`` is the MuJoCo
    back-end's ``SimulatedSurroundings`` (None for the others).
    """
    kind = values['device']
    if kind == 'mujoco':
        sv = node.table.declare(sim_rows(values['role']))
        try:
            surroundings = SimulatedSurroundings(node, sv, dt, pending)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'device mujoco: {exc}') from exc
        return surroundings.device, surroundings
    if kind == 'topic':
        from pd_teleop.devices.topic import TopicDevice
        return TopicDevice(node, kin.joint_names, kin.effort_limit, values['joint_states_topic'],
                           values['effort_command_topic'], values['device_timeout'],
                           recovery=values['device_recovery']), None
    if kind == 'phantom':
        from pd_teleop.devices.hd_api import HDLibraryError
        from pd_teleop.devices.openhaptics import PhantomDevice
        if abs(dt - 1e-3) > 1e-12:
            raise StartupError(f'device phantom: the HD scheduler runs at 1 kHz; rate_hz must '
                               f'be 1000.0, got {1.0 / dt}')
        try:
            return PhantomDevice(values['device_name'], kin.effort_limit,
                                 library=values['hd_library'] or None,
                                 update_calibration=values['hd_update_calibration']), None
        except (HDLibraryError, DeviceError) as exc:
            raise StartupError(f'device phantom: {exc}') from exc
    raise StartupError(f'device must be one of {DEVICES}, got {kind!r}')


class SimulatedSurroundings:
    """Builds the MuJoCo device from the parameters and keeps it in step with them.

    ``apply(values)`` returns a callable applying live changes (human, wall) to the device;
    the owner runs it in the thread that steps the device. The WrenchStamped subscription
    validates each message and drops bad ones with a warning (nothing is applied); good ones
    go through ``pending`` (the owner's queue of work for that thread) too.
    """

    def __init__(self, node, values, period, pending):
        from pd_teleop.devices.mujoco_sim import MujocoDevice
        ratio = period / values['physics_dt']
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"servo period {period} s is not a multiple of physics_dt "
                             f"{values['physics_dt']} s")
        self.node = node
        self.pending = pending
        self.device = MujocoDevice(values['model'], values['q0'], physics_dt=values['physics_dt'],
                                   friction=values['friction'])
        self.values = dict(values)
        self.apply(values)()
        node.create_subscription(WrenchStamped, values['human_wrench_topic'], self._on_wrench,
                                 QOS_LATEST)
        self.rejected_wrenches = 0

    def apply(self, changes):
        self.values.update(changes)
        v, dev = self.values, self.device

        def run():
            if 'human' in changes or 'human_duration' in changes:
                dev.set_human(v['human'], v['human_duration'])
            if {'wall', 'wall_point', 'wall_normal'} & changes.keys():
                dev.set_wall(v['wall'], v['wall_point'], v['wall_normal'])
        return run

    def _on_wrench(self, msg):
        try:
            w = msg_to_wrench(msg)
        except ValueError as exc:
            self.rejected_wrenches += 1
            self.node.get_logger().warn(f'human wrench ignored: {exc}', throttle_duration_sec=1.0)
            return
        self.pending.put(lambda: self.device.set_external_wrench(w))
