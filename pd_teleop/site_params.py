"""The tables of a site's parameters: the controller's, the simulation's, a driver's. No ROS.

``controller_table(role, tau_limit, device)`` is the controller node's one table; its
snapshot (``SiteParams`` of that table) is what the site core receives whole at the start
of a sample, what the real-time process is configured with, and what the offline
experiment runs each site with (``site_params``), so a parameter means the same in all
three. ``simulation_rows`` (the MuJoCo back-end: also ``sim_device``'s) and ``driver_rows``
(``sim_device`` and ``phantom_device``) are shared parts.
"""
from .defaults import (DEVICES, INTEGRATORS, PHYSICS_DT, PHYSICS_INTEGRATOR, Q0, ROLES, SCENE,
                       SHIPPED_GAINS, SHIPPED_LAMBDA,
                       URDF, peer_of)
from .params import Row, Table, unit_vector
from .passivity import CREDIT, MODES, SHARE, TANK_MAX
from .plausibility import FUTURE_TOLERANCE, MAX_RATE, MAX_SPEED, REACH_MARGIN

GRAVITY_MODELS = ('urdf', 'paper')
STALL_THRESHOLD = 0.15   #: default own-loop gap that decouples [s] (docs/safety.md)
#: device:=topic: joint states older than this are a lost device [s] (docs/safety.md: the
#: delivery gaps measured on this machine under load)
DEVICE_TIMEOUT = 0.15
#: device:=topic: joint states without a gap for this long before a lost device is back [s]
DEVICE_RECOVERY = 0.05
#: the controller's rows of the delay-robust mode, the link packets and the guard
LINK_ROWS = ('mode', 'tank_max', 'tank_share', 'tank_credit', 'link_topic', 'link_rate_hz',
             'peer_link_topic', 'peer_model_topic', 'gain_schedule', 'guard_enabled')


def role_row(namespace=''):
    """The ``role`` row; its default is the namespace's last element if that is a role."""
    ns_role = namespace.rstrip('/').rsplit('/', 1)[-1]
    return Row('role', ns_role if ns_role in ROLES else '',
               'which site this is; defaults to the namespace (/local, /remote)', live=False,
               consumer='node', choices=ROLES,
               hint=f'no -p role:=... given and the namespace {namespace!r} is not /local or '
               '/remote: run with -r __ns:=/local (or /remote) or -p role:=local')


def rate_row():
    return Row('rate_hz', 1000.0, 'servo loop rate (the filter is discretised at 1/rate_hz)', 'Hz',
               live=False, consumer='servo', lo=10.0, hi=20000.0)


def priority_rows():
    return [
        Row('servo_priority', 50, 'SCHED_FIFO priority of the servo thread (needs root or '
            'CAP_SYS_NICE, else a warning and normal scheduling); 0: normal scheduling',
            live=False, consumer='servo', lo=0, hi=99),
        Row('servo_spin_us', 0.0, 'the servo thread sleeps until this long before each '
            'deadline, then waits for it busy: it starts each tick on time (a thread woken '
            'from a sleep starts up to 0.2 ms late on a virtual machine, and runs slower), '
            "for this share of a core, which the node's executor and other processes then "
            'lack (docs/performance.md); 0: it sleeps to the deadline; not used by the HD '
            'scheduler (device phantom); below the servo period', 'µs', live=False,
            consumer='servo', lo=0.0, hi=900.0),
        dds_priority_row(),
    ]


def dds_priority_row():
    return Row('dds_priority', 60, "SCHED_FIFO priority of Fast DDS's reception threads (as "
               'servo_priority); above servo_priority (50), a message is delivered when it '
               'arrives, not when the servo thread next sleeps (docs/performance.md); 0: leave '
               'them as they are', live=False, consumer='servo', lo=0, hi=99)


def spin_below_period(p):
    """rule: ``servo_spin_us`` below the servo period."""
    if not p.servo_spin_us < 1e6 / p.rate_hz:
        raise ValueError(f'servo_spin_us {p.servo_spin_us:g} µs must be below the servo period, '
                         f'1/rate_hz = {1e6 / p.rate_hz:g} µs (rate_hz {p.rate_hz:g})')


def stall_above_period(p):
    """rule: ``stall_threshold`` above the servo period."""
    if not p.stall_threshold > 1.0 / p.rate_hz:
        raise ValueError(f'stall_threshold must be > the servo period {1.0 / p.rate_hz:g} s, got '
                         f'{p.stall_threshold:g}')


def physics_divides_period(p):
    """rule: the servo period a whole multiple of ``physics_dt``."""
    ratio = 1.0 / (p.rate_hz * p.physics_dt)
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ValueError(f'servo period {1.0 / p.rate_hz} s is not a multiple of physics_dt '
                         f'{p.physics_dt} s')


def simulation_rows(role):
    """The MuJoCo back-end (controller with device:=mujoco, and sim_device)."""
    sim = 'simulation'
    return [
        Row('model', SCENE[role], 'MuJoCo scene (file under share/pd_teleop/models)',
            live=False, consumer=sim),
        Row('q0', tuple(Q0[role]), 'initial joint positions, URDF convention', 'rad', live=False,
            consumer=sim, size=6),
        Row('physics_dt', PHYSICS_DT, 'MuJoCo time step (default: one step per servo sample, '
            'with RK4 the exact zero-order hold of the continuous plant); the servo period must '
            'be a multiple', 's', live=False, consumer=sim, lo=1e-5, hi=1e-2),
        Row('physics_integrator', PHYSICS_INTEGRATOR, "MuJoCo's integrator (docs/experiment.md: "
            'RK4 at the servo period is nearer a fine reference than implicitfast at a twentieth '
            'of it)', live=False, consumer=sim, choices=INTEGRATORS),
        Row('friction', True, "the devices' joint damping and Coulomb friction", live=False,
            consumer=sim),
        Row('human', False, 'simulated human: true grasps the stylus now and moves it along '
            'a scripted path for human_duration; false lets go', consumer=sim),
        Row('human_duration', 18.0, 'how long the simulated human moves the arm', 's',
            consumer=sim, lo=0.1, hi=3600.0),
        Row('human_wrench_topic', 'human_wrench',
            'geometry_msgs/WrenchStamped pushing the end-effector (world frame, at ee)',
            live=False, consumer=sim),
        Row('wall', False, 'stiff wall in the environment (u_e)', consumer=sim),
        Row('wall_point', (0.06, 0.0, 0.0), 'a point of the wall plane', 'm', consumer=sim,
            size=3),
        Row('wall_normal', (-1.0, 0.0, 0.0), 'unit normal of the wall toward the free side',
            consumer=sim, size=3, check=unit_vector),
    ]


def phantom_rows(prefix='device:=phantom: '):
    """The OpenHaptics device of ``device:=phantom`` (controller) and of ``phantom_device``."""
    return [
        Row('device_name', '', prefix + 'OpenHaptics device name (empty: the default device)',
            live=False, consumer='device'),
        Row('hd_library', '', prefix + 'path of libHD.so (empty: $PD_TELEOP_HD_LIBRARY, else '
            'libHD.so from the library path)', live=False, consumer='device'),
        Row('hd_update_calibration', False, prefix + 'call hdUpdateCalibration when the device '
            'asks for it (only with the arm in its reset position)', live=False,
            consumer='device'),
    ]


def driver_rows():
    """The topics and command timeout of a driver node (sim_device, phantom_device)."""
    return [
        Row('joint_states_topic', 'joint_states', 'joint positions out (JointState)',
            live=False, consumer='device'),
        Row('effort_command_topic', 'effort_command', 'joint efforts in (JointState)',
            live=False, consumer='device'),
        Row('command_timeout', 0.05, 'an effort command older than this is dropped (zero '
            'torque)', 's', consumer='device', lo=0.001, hi=10.0),
    ]


def controller_table(role, tau_limit, device='mujoco', namespace=None):
    """The controller's table for ``role``, its arm's effort limits ``tau_limit`` (n,) [N m]
    (``tau_max``'s default and bound) and ``device`` (the simulation's rows with 'mujoco');
    namespace: the node's, for the role's default (None: ``role``)."""
    peer = peer_of(role)
    gains = SHIPPED_GAINS[role]
    tau_limit = tuple(float(x) for x in tau_limit)
    def fixed(*args, **kw):            # a row fixed at start-up
        return Row(*args, live=False, **kw)
    rows = [
        role_row(f'/{role}' if namespace is None else namespace),
        fixed('device', 'mujoco', 'device back-end', consumer='device', choices=DEVICES),
        fixed('urdf', URDF[role], 'URDF of the arm (file under share/pd_teleop/urdf, or an absolute '
              'path)', consumer='core'),
        fixed('gravity', 'urdf', 'gravity compensation: urdf (Pinocchio) or paper (eq. 16)',
              choices=GRAVITY_MODELS),
        rate_row(), *priority_rows(),
        fixed('executor_priority', 10, "SCHED_FIFO priority of the controller's executor thread "
              "and of the real-time process's main thread, which answers it: below servo_priority "
              'and dds_priority, above every normal thread, so that ~/engage, parameter changes '
              'and diagnostics are served sooner while the real-time servo threads fill the cores '
              '(two sites engaged together couple closer in time; docs/performance.md); 0: leave '
              'them', consumer='node', lo=0, hi=99),
        fixed('servo_transports', 'DEFAULT', "Fast DDS's transports in the real-time process "
              '(FASTDDS_BUILTIN_TRANSPORTS): DEFAULT (shared memory and UDPv4), or UDPv4 only (a '
              "reader's shared-memory port, locked by a thread that waits for a core, can block the "
              'servo thread that writes to it for a third of a second on a loaded machine; over '
              'UDP a slow reader loses samples instead: docs/performance.md)', consumer='servo',
              choices=('DEFAULT', 'UDPv4')),
        fixed('frame_id', 'world', "frame of the published poses (the site's world)", consumer='servo'),
        fixed('pose_topic', 'pose', 'own end-effector pose (PoseStamped, out)', consumer='servo'),
        fixed('peer_pose_topic', f'/{peer}/pose', "the peer's pose (PoseStamped, in)", consumer='servo'),
        fixed('peer_urdf', URDF[peer], "URDF of the peer's arm: its reach bounds the peer poses "
              'accepted', consumer='core'),
        fixed('peer_frame_id', 'world', 'frame_id a peer pose must carry'),
        fixed('reach_margin', REACH_MARGIN, "added to the peer arm's reach", 'm', lo=0.0, hi=1.0),
        fixed('peer_max_speed', MAX_SPEED, 'fastest plausible peer end-effector speed', 'm/s',
              lo=0.01, hi=100.0),
        fixed('peer_max_rate', MAX_RATE, 'fastest plausible peer end-effector rotation', 'rad/s',
              lo=0.01, hi=1000.0),
        fixed('stamp_tolerance', FUTURE_TOLERANCE, 'a peer stamp further ahead of the local clock '
              "is refused (the sites' clocks must agree within it)", 's', lo=0.0, hi=10.0),
        fixed('peer_graph_rate_hz', 10.0, 'rate of the check for other publishers on the peer '
              'topic', 'Hz', consumer='node', lo=0.1, hi=100.0),
        fixed('joint_states_topic', 'joint_states', 'device:=topic: joint positions in '
              '(JointState)', consumer='device'),
        fixed('effort_command_topic', 'effort_command', 'device:=topic: joint efforts out '
              '(JointState)', consumer='device'),
        fixed('device_timeout', DEVICE_TIMEOUT, 'device:=topic: joint states older than this are '
              'a lost device (zero torque, no pose sent)', 's', consumer='device', lo=0.001, hi=10.0),
        fixed('device_recovery', DEVICE_RECOVERY, 'device:=topic: a lost device is back after '
              'joint states for this long without a gap above device_timeout', 's',
              consumer='device', lo=0.0, hi=10.0),
        *phantom_rows(),
        # --- live: applied at the next servo sample ---
        *(Row(name, gains[name], f'{what} gain of (12) on the {axis} error (in use with '
              'gain_schedule false)', unit, positive=True, hi=1e4) for name, what, axis, unit in (
                  ('k_p', 'stiffness', 'position', 'N/m'), ('k_o', 'stiffness', 'orientation', 'N m'),
                  ('d_p', 'damping', 'position', 'N s/m'), ('d_o', 'damping', 'orientation', 'N m s'))),
        Row('Lambda', (SHIPPED_LAMBDA,) * 7, 'filter (11) rates: 7 values [p; xi] or one for all',
            '1/s', size=(1, 7), scalar_ok=True, positive=True),
        Row('tau_max', tau_limit, "joint torque limits, at most the URDF's effort limits", 'N m',
            size=len(tau_limit), positive=True, hi=tau_limit),
        Row('enabled', True, 'coupling engaged (also set by the ~/engage service)'),
        Row('engage_ramp', 0.5, 'coupling torque ramps from 0 to full over this time when '
            'engaging (0: a step, as in the paper); a change applies from the next engagement',
            's', lo=0.0, hi=10.0),
        Row('peer_timeout', 0.25, 'a peer pose older than this decouples the arms', 's',
            lo=0.001, hi=10.0),
        Row('stall_threshold', STALL_THRESHOLD, 'a servo period longer than this decouples; the '
            'coupling comes back through the engage ramp; more than the servo period', 's',
            lo=0.002, hi=10.0),
        Row('diagnostics_rate_hz', 100.0, 'rate of ~/pose_error, ~/velocity_estimate, '
            '~/joint_state, ~/energy', 'Hz', consumer='servo', lo=1.0, hi=10000.0),
        # --- an emulated link into this site (pd_teleop.delay_line; docs/delay.md) ---
        Row('emulated_delay_ms', 0.0, "emulated link: each of the peer's poses and link packets "
            'is released in the servo sample nearest its stamp plus this (on the half-sample grid '
            'both ways while the remote locks its phase to it); a change is approached at 0.1 ms '
            'per ms', 'ms', consumer='servo', lo=0.0, hi=1000.0),
        Row('emulated_jitter_ms', 0.0, "emulated link: extra delay of each of the peer's "
            'messages, uniform in [0, emulated_jitter_ms]', 'ms', consumer='servo', lo=0.0,
            hi=1000.0),
        Row('emulated_loss', 0.0, "emulated link: probability that a peer's message is dropped",
            consumer='servo', lo=0.0, hi=1.0),
        Row('emulated_seed', 0, 'emulated link: seed of the loss and jitter draws',
            consumer='servo', lo=0, hi=2 ** 31 - 1),
        # --- the delay-robust mode, the link and the guard ---
        fixed('mode', 'pd', "coupling: pd (the paper's law) or pspm (passive set-position "
              'modulation, stable for any delay and loss; docs/delay.md)', choices=MODES),
        fixed('tank_max', TANK_MAX, 'mode pspm: energy tank capacity', 'J', lo=1e-6, hi=10.0),
        fixed('tank_share', SHARE, 'mode pspm: fraction of the tank sent to the peer each sample',
              lo=0.0, hi=1.0),
        fixed('tank_credit', CREDIT, "mode pspm: fraction of the filter's dissipation credited to "
              'the tank', lo=0.0, hi=1.0),
        fixed('link_topic', 'link', 'own link packets (Float64MultiArray, out)', consumer='servo'),
        fixed('link_rate_hz', 200.0, 'rate of the link packets (round-trip echo, tank energy); at '
              'most rate_hz', 'Hz', consumer='servo', lo=1.0, hi=10000.0),
        fixed('peer_link_topic', f'/{peer}/link', "the peer's link packets (in)", consumer='servo'),
        fixed('peer_model_topic', f'/{peer}/controller/model', "the peer's site model (String, "
              'JSON, latched; in)', consumer='guard'),
        Row('gain_schedule', True, 'the gains in use follow the round trip measured over the last '
            '0.5 s: the stiffest of the shipped gains times a scale predicted stable with a '
            '6 dB gain margin, the delay-robust mode where none is (config/gain_schedule.json, '
            'docs/stability.md); false: the rows k_p, k_o, d_p, d_o', consumer='core'),
        Row('guard_enabled', True, 'refuse a raise of a gain or of Lambda that the stability '
            'analysis predicts unstable at the measured delay, or cannot predict (false: warn '
            'only)',
            consumer='guard'),
    ]
    rules = [spin_below_period, stall_above_period]
    if device == 'mujoco':
        rows += simulation_rows(role)
        rules.append(physics_divides_period)
    return Table('SiteParams', rows, rules)


def per_axis(values):
    """``values`` with ``k`` and ``d`` (the paper's scalars) as both axes' gains (k_p = k_o = k,
    d_p = d_o = d); a row named for one axis wins."""
    out = {f'{g}_{a}': values[g] for g in ('k', 'd') if g in values for a in ('p', 'o')}
    out.update({n: v for n, v in values.items() if n not in ('k', 'd')})
    return out


def site_params(role, tau_limit=None, /, **values):
    """The controller's snapshot for ``role`` with ``values`` (the offline experiment's and the
    tests' sites; ``k``, ``d``: ``per_axis``; the gains as given: ``gain_schedule`` false unless
    given); tau_limit: the torque limits' bound (None: the role's URDF's effort limits)."""
    values = {'gain_schedule': False, **per_axis(values)}
    if tau_limit is None:
        from .kinematics import ArmKinematics
        from .resources import data_path
        tau_limit = ArmKinematics(data_path('urdf', values.get('urdf', URDF[role]))).effort_limit
    values['role'] = role
    return controller_table(role, tau_limit, values.get('device', 'mujoco')).snapshot(**values)
