"""The device back-ends opened from a node's parameters (ROS side of ``pd_teleop.devices``).

``open_device`` picks the controller's back-end (mujoco, topic or phantom); ``Surroundings``
keeps a MuJoCo device's surroundings (simulated human, wall, a pushing wrench) in step with
the node's parameters, ``WrenchInput`` takes the pushing wrench from its topic, and
``SimulatedSurroundings`` puts the three together for ``sim_device``.
"""
from geometry_msgs.msg import WrenchStamped

from pd_teleop.devices.base import DeviceError
from pd_teleop.ros.conversions import msg_to_wrench
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.startup import StartupError

DEVICES = ('mujoco', 'topic', 'phantom')


def open_device(node, values, sim_values, kin, dt):
    """(device, surroundings) for ``values['device']``; StartupError (one line) on failure.

    node: the node holding the ``topic`` device's endpoints (the controller, or its servo
    process's node); values: the structural parameters; sim_values: the MuJoCo back-end's
    (``rows.sim_rows``, declared by the controller; None for the others);
    kin: the arm's ``ArmKinematics`` (joint names and effort limits); dt: servo period [s].
    ``surroundings`` is the MuJoCo back-end's ``Surroundings`` (None for the others).
    """
    kind = values['device']
    if kind == 'mujoco':
        try:
            device = mujoco_device(sim_values, dt)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'device mujoco: {exc}') from exc
        return device, Surroundings(device, sim_values)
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


def mujoco_device(values, period):
    """The MuJoCo device of the simulation's parameters ``values`` (``rows.sim_rows``);
    ValueError unless the servo ``period`` [s] is a multiple of ``physics_dt``."""
    from pd_teleop.devices.mujoco_sim import MujocoDevice
    ratio = period / values['physics_dt']
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ValueError(f"servo period {period} s is not a multiple of physics_dt "
                         f"{values['physics_dt']} s")
    return MujocoDevice(values['model'], values['q0'], physics_dt=values['physics_dt'],
                        friction=values['friction'])


class Surroundings:
    """The simulated surroundings of a MuJoCo device (human, wall, a pushing wrench), kept in
    step with the parameters.

    ``apply(changes)`` and ``wrench(w)`` return a callable that applies them to the device;
    the owner runs it in the thread that steps the device. The current values are applied
    at construction.
    """

    def __init__(self, device, values):
        self.device = device
        self.values = dict(values)
        self.apply(values)()

    def apply(self, changes):
        self.values.update(changes)
        v, dev = self.values, self.device

        def run():
            if 'human' in changes or 'human_duration' in changes:
                dev.set_human(v['human'], v['human_duration'])
            if {'wall', 'wall_point', 'wall_normal'} & changes.keys():
                dev.set_wall(v['wall'], v['wall_point'], v['wall_normal'])
        return run

    def wrench(self, w):
        """w: (6,) [f; m] at the end-effector, world frame [N, N m] (validated)."""
        return lambda: self.device.set_external_wrench(w)


class WrenchInput:
    """The ``human_wrench_topic`` subscription of a node: each WrenchStamped is validated
    (``msg_to_wrench``) and handed to ``on_wrench(w)``; a bad one is dropped with a warning
    and counted, nothing applied."""

    def __init__(self, node, topic, on_wrench):
        self.node, self.on_wrench = node, on_wrench
        self.rejected = 0
        node.create_subscription(WrenchStamped, topic, self._on_wrench, QOS_LATEST)

    def _on_wrench(self, msg):
        try:
            w = msg_to_wrench(msg)
        except ValueError as exc:
            self.rejected += 1
            self.node.get_logger().warn(f'human wrench ignored: {exc}', throttle_duration_sec=1.0)
            return
        self.on_wrench(w)


class SimulatedSurroundings:
    """A node's MuJoCo device and its surroundings (``sim_device``): built from the
    simulation's parameters; wrenches from the topic go through ``pending`` (the owner's
    queue of work for the thread that steps the device)."""

    def __init__(self, node, values, period, pending):
        self.device = mujoco_device(values, period)
        self.surroundings = Surroundings(self.device, values)
        self.apply = self.surroundings.apply
        self.input = WrenchInput(node, values['human_wrench_topic'],
                                 lambda w: pending.put(self.surroundings.wrench(w)))
