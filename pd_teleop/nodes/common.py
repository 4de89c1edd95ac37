"""ROS glue shared by the nodes: QoS profiles, the simulation's parameter rows, start-up.

QoS of the pose exchange and of joint states: best effort, keep last 1, volatile. A servo
loop needs the newest sample, never a queue of old ones: a reliable profile would
retransmit a lost pose after newer ones were published (head-of-line blocking) and a deeper
history would deliver stale poses in bursts. Publishers and subscribers must agree; a
``ros2 topic echo`` or recorder subscribes best effort too (a reliable subscriber does not
match a best-effort publisher).
"""
import queue
import signal
import sys

import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..control import ROLES
from ..conversions import msg_to_wrench
from ..parameters import Param, positive, vector

#: the newest sample only (pose exchange, joint states, effort commands, human wrench)
QOS_LATEST = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                        depth=1, durability=DurabilityPolicy.VOLATILE)

def role_rows(node):
    """The ``role`` row; its default is the last namespace element if that is a role."""
    ns_role = node.get_namespace().rstrip('/').rsplit('/', 1)[-1]
    return [Param('role', ns_role if ns_role in ROLES else '',
                  'which site this is; defaults to the namespace (/local, /remote)',
                  read_only=True, choices=ROLES)]


def sim_rows(role):
    """Parameters of the MuJoCo back-end (controller with device:=mujoco, and sim_device)."""
    from pd_teleop_sim.models import Q0, SCENE
    return [
        Param('model', SCENE[role],
              'MuJoCo scene (file under share/pd_teleop/models)', read_only=True),
        Param('q0', list(Q0[role]), 'initial joint positions, URDF convention', 'rad',
              read_only=True, check=vector('q0', 6)),
        Param('physics_dt', 5e-4, 'MuJoCo time step; the servo period must be a multiple', 's',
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


class SimulatedSurroundings:
    """Builds the MuJoCo device from the parameters and keeps it in step with them.

    ``apply(values)`` returns a callable applying live changes (human, wall) to the device;
    the owner runs it in the thread that steps the device. The WrenchStamped subscription
    validates each message and drops bad ones with a warning (nothing is applied); good ones
    go through ``pending`` (the owner's queue of work for that thread) too.
    """

    def __init__(self, node, values, period, pending):
        from pd_teleop_sim.device import MujocoDevice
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


def priority_row():
    return Param('servo_priority', 50, 'SCHED_FIFO priority of the servo thread (needs root or '
                 'CAP_SYS_NICE, else a warning and normal scheduling); 0: normal scheduling',
                 read_only=True, lo=0, hi=99)


def rate_row(default=1000.0):
    return Param('rate_hz', default, 'servo loop rate (the filter is discretised at 1/rate_hz)',
                 'Hz', read_only=True, lo=10.0, hi=10000.0, check=positive('rate_hz'))


def servo_node(node):
    """A node for the servo thread's own topics, ``<name>_servo`` in the same namespace.

    No executor spins it: the servo thread publishes on it and takes its subscriptions'
    messages with ``take_latest``. It has no parameter services and no rosout; its topics
    are named by the owner's parameters (command-line remappings do not apply to it).
    """
    return rclpy.create_node(node.get_name() + '_servo', namespace=node.get_namespace(),
                             context=node.context, use_global_arguments=False,
                             start_parameter_services=False, enable_rosout=False)


def take_latest(sub, handle):
    """Take every message waiting on subscription ``sub`` now (non-blocking), each to handle(msg).

    For subscriptions of a node that no executor spins: a servo thread reads its inputs
    itself, so they never wait behind the executor's other work.
    """
    while True:
        with sub.handle:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is None:
            return
        handle(taken[0])


def handle_signals():
    """SIGINT and SIGTERM raise KeyboardInterrupt in the main thread (also when started in
    the background by a shell, which would leave SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)


def ignore_signals():
    """SIGINT and SIGTERM ignored from now on (while a node brings its device to rest)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def watch_failure(node, period=0.5):
    """A timer that ends the spin (SystemExit 1) once ``node.failed`` is set by a loop thread."""
    def check():
        if node.failed:
            raise SystemExit(1)
    return node.create_timer(period, check)


def interrupt(signum, frame):
    """SIGTERM handler: end like Ctrl-C (KeyboardInterrupt), so ``finally`` blocks run."""
    raise KeyboardInterrupt


def drain(pending):
    """Run every callable waiting in the queue ``pending`` (in the caller's thread)."""
    while True:
        try:
            fn = pending.get_nowait()
        except queue.Empty:
            return
        try:
            fn()
        except (ValueError, TypeError) as exc:   # validated before queuing; never stop the loop
            print(f'pd_teleop: a queued change failed and was skipped: {exc}', file=sys.stderr)


def spin(node_factory, args=None):
    """Jazzy entry point: init, build the node, spin, then close the node and shut down.

    A start-up error (bad parameter, missing model or library) is printed as one line and
    the process exits with status 2, so a wrong ``--ros-args`` is not a traceback.
    SIGINT and SIGTERM end the spin with the context still valid, so ``close`` can still
    publish (a zero effort command) before the shutdown.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    handle_signals()
    node = None
    status = 0
    try:
        node = node_factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (StartupError, InvalidParameterValueException, InvalidParameterTypeException) as exc:
        print(f'error: {exc}', file=sys.stderr)
        status = 2
    finally:
        ignore_signals()                                 # a second Ctrl-C must not skip close()
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status if node is None or not getattr(node, 'failed', False) else 1


class StartupError(RuntimeError):
    """A node cannot start (bad parameter value, missing file or library)."""
