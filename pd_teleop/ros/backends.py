"""The controller's device back-end, opened from its parameters: mujoco, topic or phantom."""
from pd_teleop.devices.base import DeviceError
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
        from pd_teleop.ros.surroundings import SimulatedSurroundings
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
