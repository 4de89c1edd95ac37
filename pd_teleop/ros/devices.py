"""A site's device back-end opened from its parameters, and the MuJoCo device's surroundings.

``open_device`` picks the controller's back-end (``device``: mujoco, topic or phantom) from
its snapshot; ``Surroundings`` keeps a MuJoCo device's surroundings (the simulated human,
the wall, a pushing wrench) in step with the snapshot, and ``WrenchInput`` takes the pushing
wrench from its topic.
"""
from geometry_msgs.msg import WrenchStamped

from pd_teleop.devices.base import DeviceError
from pd_teleop.ros.conversions import msg_to_wrench
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.startup import StartupError


def open_device(node, params, kin, topics=None):
    """(device, surroundings: the MuJoCo back-end's ``Surroundings``, else None) for
    ``params.device`` (a controller's or ``sim_device``'s snapshot); StartupError (one line) on
    failure. node: the ``topic`` device's endpoints'; kin: the arm's ``ArmKinematics``;
    topics: the ``topic`` device's resolved {'joint_states', 'effort_command'} (None: as the
    snapshot names them)."""
    kind = params.device
    if kind == 'mujoco':
        try:
            device = mujoco_device(params)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'device mujoco: {exc}') from exc
        return device, Surroundings(device, params)
    if kind == 'topic':
        from pd_teleop.ros.topic_device import TopicDevice
        topics = topics or {'joint_states': params.joint_states_topic,
                            'effort_command': params.effort_command_topic}
        return TopicDevice(node, kin.joint_names, kin.effort_limit, topics['joint_states'],
                           topics['effort_command'], params.device_timeout,
                           recovery=params.device_recovery), None
    from pd_teleop.devices.hd_api import HDLibraryError
    from pd_teleop.devices.openhaptics import PhantomDevice
    if params.rate_hz != 1000.0:
        raise StartupError(f'device phantom: the HD scheduler runs at 1 kHz; rate_hz must be '
                           f'1000.0, got {params.rate_hz}')
    try:
        return PhantomDevice(params.device_name, kin.effort_limit, library=params.hd_library or None,
                             update_calibration=params.hd_update_calibration), None
    except (HDLibraryError, DeviceError) as exc:
        raise StartupError(f'device phantom: {exc}') from exc


def mujoco_device(params):
    """The MuJoCo device of a snapshot with the simulation's rows (``simulation_rows``)."""
    from pd_teleop.devices.mujoco_sim import MujocoDevice
    return MujocoDevice(params.model, params.q0, physics_dt=params.physics_dt,
                        integrator=params.physics_integrator, friction=params.friction)


class Surroundings:
    """The simulated surroundings of a MuJoCo device (human, wall, a pushing wrench), kept in
    step with the snapshot. ``apply(params)`` and ``wrench(w)`` return a callable that
    applies the change to the device (or None: nothing changed); the owner runs it in the
    thread that steps the device. The snapshot's values are applied at construction."""

    HUMAN, WALL = ('human', 'human_duration'), ('wall', 'wall_point', 'wall_normal')

    def __init__(self, device, params):
        self.device, self.params = device, None
        self.apply(params)()

    def apply(self, params):
        old, self.params = self.params, params
        changed = [n for n in self.HUMAN + self.WALL
                   if old is None or getattr(params, n) != getattr(old, n)]
        if not changed:
            return None
        dev, p = self.device, params

        def run():
            if set(changed) & set(self.HUMAN):
                dev.set_human(p.human, p.human_duration)
            if set(changed) & set(self.WALL):
                dev.set_wall(p.wall, p.wall_point, p.wall_normal)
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
