"""Parameter rows shared by several nodes: role, servo rate and priority, MuJoCo, driver topics."""
from pd_teleop.defaults import PHYSICS_DT, ROLES, SCENE
from pd_teleop.ros.parameters import Param, positive, vector

#: device:=topic: joint states older than this are a lost device [s] (docs/safety.md: the
#: delivery gaps measured on this machine under load)
DEVICE_TIMEOUT = 0.15
#: device:=topic: joint states without a gap for this long before a lost device is back [s]
DEVICE_RECOVERY = 0.05


def role_rows(node):
    """The ``role`` row; its default is the last namespace element if that is a role."""
    ns = node.get_namespace()
    ns_role = ns.rstrip('/').rsplit('/', 1)[-1]
    return [Param('role', ns_role if ns_role in ROLES else '',
                  'which site this is; defaults to the namespace (/local, /remote)',
                  read_only=True, choices=ROLES,
                  hint=f"no -p role:=... given and the namespace {ns!r} is not /local or "
                  "/remote: run with -r __ns:=/local (or /remote) or -p role:=local")]


def rate_row(default=1000.0):
    return Param('rate_hz', default, 'servo loop rate (the filter is discretised at 1/rate_hz)',
                 'Hz', read_only=True, lo=10.0, hi=10000.0, check=positive('rate_hz'))


def priority_row():
    return Param('servo_priority', 50, 'SCHED_FIFO priority of the servo thread (needs root or '
                 'CAP_SYS_NICE, else a warning and normal scheduling); 0: normal scheduling',
                 read_only=True, lo=0, hi=99)


def spin_row():
    return Param('servo_spin_us', 0.0, 'the servo thread sleeps until this long before each '
                 'deadline, then waits for it busy: it starts each tick on time (a thread woken '
                 'from a sleep starts up to 0.2 ms late on a virtual machine, and runs slower), '
                 'for this share of a core, which the node\'s executor and other processes then '
                 'lack (docs/performance.md); 0: it sleeps to the deadline; not used by the HD '
                 'scheduler (device phantom)', 'µs', read_only=True, lo=0.0, hi=900.0)


def spin_seconds(values):
    """``servo_spin_us`` of the declared ``values`` in seconds; ValueError naming both
    parameters unless it is below the servo period 1/``rate_hz``."""
    spin_us, period_us = values['servo_spin_us'], 1e6 / values['rate_hz']
    if not spin_us < period_us:
        raise ValueError(f'servo_spin_us {spin_us:g} µs must be below the servo period, '
                         f"1/rate_hz = {period_us:g} µs (rate_hz {values['rate_hz']:g})")
    return spin_us * 1e-6


def executor_priority_row():
    return Param('executor_priority', 10, "SCHED_FIFO priority of the controller's executor "
                 "thread and of the servo process's main thread, which answers it (with "
                 'servo_process only): below servo_priority and dds_priority, above every '
                 'normal thread, so that ~/engage, parameter changes and diagnostics are served '
                 'sooner while the real-time servo threads fill the cores (two sites engaged '
                 'together couple closer in time; docs/performance.md); 0: leave them',
                 read_only=True, lo=0, hi=99)


def dds_priority_row():
    return Param('dds_priority', 60, "SCHED_FIFO priority of Fast DDS's reception threads (as "
                 'servo_priority); above servo_priority (50), a message is delivered when it '
                 'arrives, not when the servo thread next sleeps (docs/performance.md); 0: leave '
                 'them as they are',
                 read_only=True, lo=0, hi=99)


def sim_rows(role):
    """Parameters of the MuJoCo back-end (controller with device:=mujoco, and sim_device)."""
    from pd_teleop.defaults import Q0
    return [
        Param('model', SCENE[role],
              'MuJoCo scene (file under share/pd_teleop/models)', read_only=True),
        Param('q0', list(Q0[role]), 'initial joint positions, URDF convention', 'rad',
              read_only=True, check=vector('q0', 6)),
        Param('physics_dt', PHYSICS_DT, 'MuJoCo time step (default dt/20 at 1 kHz: a continuous '
              'plant); the servo period must be a multiple', 's',
              read_only=True, lo=1e-5, hi=1e-2),
        Param('friction', True, "the devices' joint damping and Coulomb friction", read_only=True),
        Param('human', False, 'simulated human: true grasps the stylus now and moves it along '
              'a scripted path for human_duration; false lets go'),
        Param('human_duration', 18.0, 'how long the simulated human moves the arm', 's',
              lo=0.1, hi=3600.0),
        Param('human_wrench_topic', 'human_wrench',
              'geometry_msgs/WrenchStamped pushing the end-effector (world frame, at ee)',
              read_only=True),
        Param('wall', False, 'stiff wall in the environment (u_e)'),
        Param('wall_point', [0.06, 0.0, 0.0], 'a point of the wall plane', 'm',
              check=vector('wall_point', 3)),
        Param('wall_normal', [-1.0, 0.0, 0.0], 'unit normal of the wall toward the free side',
              check=vector('wall_normal', 3, unit_norm=True)),
    ]


def driver_topic_rows():
    """The topics and command timeout of a driver node (sim_device, phantom_device)."""
    return [
        Param('joint_states_topic', 'joint_states', 'joint positions out (JointState)',
              read_only=True),
        Param('effort_command_topic', 'effort_command', 'joint efforts in (JointState)',
              read_only=True),
        Param('command_timeout', 0.05, 'an effort command older than this is dropped (zero '
              'torque)', 's', lo=0.001, hi=10.0),
    ]


def phantom_rows(prefix='device:=phantom: '):
    """The OpenHaptics device of ``device:=phantom`` (controller) and of ``phantom_device``."""
    return [
        Param('device_name', '', prefix + 'OpenHaptics device name (empty: the default device)',
              read_only=True),
        Param('hd_library', '', prefix + 'path of libHD.so (empty: $PD_TELEOP_HD_LIBRARY, else '
              'libHD.so from the library path)', read_only=True),
        Param('hd_update_calibration', False, prefix + 'call hdUpdateCalibration when the device '
              'asks for it (only with the arm in its reset position)', read_only=True),
    ]


def topic_device_rows():
    """The driver node's topics of ``device:=topic`` (controller side)."""
    return [
        Param('joint_states_topic', 'joint_states', 'device:=topic: joint positions in '
              '(JointState)', read_only=True),
        Param('effort_command_topic', 'effort_command', 'device:=topic: joint efforts out '
              '(JointState)', read_only=True),
        Param('device_timeout', DEVICE_TIMEOUT, 'device:=topic: joint states older than this '
              'are a lost device (zero torque, no pose sent)', 's', read_only=True, lo=0.001,
              hi=10.0),
        Param('device_recovery', DEVICE_RECOVERY, 'device:=topic: a lost device is back after '
              'joint states for this long without a gap above device_timeout', 's',
              read_only=True, lo=0.0, hi=10.0),
    ]
