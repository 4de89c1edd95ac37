"""A stand-in for one teleoperation site: the topics a site publishes, at its rates, from a process.

    python test/interop/site_publisher.py --role local [--rate 1000] [--slow-rate 100]
        [--duration 30] [--change-at 2.0] [--stamps out.npy] [--description]

Publishes on the site's topics with the site's types and QoS: ``/<role>/pose``
(PoseStamped, best effort, depth 1) and ``/<role>/joint_states`` (JointState) at ``--rate``;
``/<role>/controller/{pose_error, velocity_estimate, joint_state, energy}`` (PoseStamped,
TwistStamped, JointState, Float64MultiArray, reliable, depth 100) at ``--slow-rate``;
``/diagnostics`` (DiagnosticArray) at 1 Hz. The node is ``/<role>/controller`` with
parameters ``role``, ``k`` (17.0) and ``urdf``, so the recorder takes its parameter
snapshot; with ``--change-at T`` it sets ``k`` to 25.0 after T seconds (a parameter event).

Every message of a tick carries the same header stamp (the tick's time); the energy
message's first value is the tick number. The loop keeps absolute deadlines (no drift)
and stops after ``--duration`` seconds or at SIGINT/SIGTERM; with ``--stamps`` it then
saves the publication times [ns] of the poses it published (numpy .npy) and prints
``published N``. With ``--description`` it also publishes the role's URDF on
``/<role>/robot_description`` (latched, as the controller) and ``~/joint_state`` carries the
URDF's joint names, at q_j = 0.4 sin(t + j) [rad] (the recorder then makes ``/tf``).
"""
import argparse
import signal
import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

LATEST = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                    depth=1, durability=DurabilityPolicy.VOLATILE)
JOINTS = [f'joint{i}' for i in range(1, 7)]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument('--role', default='local')
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--slow-rate', type=float, default=100.0)
    ap.add_argument('--duration', type=float, default=30.0)
    ap.add_argument('--change-at', type=float, default=None)
    ap.add_argument('--stamps', default=None)
    ap.add_argument('--description', action='store_true')
    args = ap.parse_args(argv)
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    rclpy.init(args=['--ros-args', '-r', f'__ns:=/{args.role}'],
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node('controller', parameter_overrides=[
        Parameter('role', value=args.role), Parameter('k_p', value=17.0),
        Parameter('urdf', value='phantom_premium_1_5_high_force.urdf')],
        automatically_declare_parameters_from_overrides=True)
    fast = [(node.create_publisher(PoseStamped, f'/{args.role}/pose', LATEST), PoseStamped()),
            (node.create_publisher(JointState, f'/{args.role}/joint_states', LATEST), JointState())]
    slow = [(node.create_publisher(t, f'~/{name}', 100), t()) for name, t in (
        ('pose_error', PoseStamped), ('velocity_estimate', TwistStamped),
        ('joint_state', JointState), ('energy', Float64MultiArray))]
    diag = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
    for _, m in fast + slow:
        if isinstance(m, JointState):
            m.name, m.position, m.velocity, m.effort = JOINTS, [0.1] * 6, [0.0] * 6, [0.0] * 6
    if args.description:
        from pd_teleop.defaults import URDF
        from pd_teleop.kinematics import ArmKinematics
        from pd_teleop.resources import data_path
        from pd_teleop.ros.qos import QOS_LATCHED
        from std_msgs.msg import String
        urdf = data_path('urdf', URDF[args.role])
        described = node.create_publisher(String, 'robot_description', QOS_LATCHED)
        described.publish(String(data=urdf.read_text()))
        slow[2][1].name = list(ArmKinematics(urdf).joint_names)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)                         # parameter services, between ticks
    period, every = 1.0 / args.rate, max(1, round(args.rate / args.slow_rate))
    stamps = np.zeros(int(args.duration * args.rate) + 10, dtype=np.int64)
    start = time.monotonic()
    n = 0
    changed = args.change_at is None
    while not stop and n < stamps.size - 1:
        now = time.time_ns()
        sec, nsec = divmod(now, 1_000_000_000)
        msgs = fast if n % every else fast + slow
        for pub, m in msgs:
            if hasattr(m, 'header'):
                m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
            if isinstance(m, PoseStamped):
                m.pose.position.x = n * 1e-6
                m.pose.orientation.w = 1.0
            if isinstance(m, Float64MultiArray):
                m.data = [float(n), 0.0, 0.0, 1.0, 0.0]
            if args.description and m is slow[2][1]:
                m.position = [0.4 * np.sin(n * period + j) for j in range(6)]
            pub.publish(m)
        stamps[n] = now
        n += 1
        if n % int(args.rate) == 0:
            d = DiagnosticArray()
            d.header.stamp.sec, d.header.stamp.nanosec = sec, nsec
            d.status = [DiagnosticStatus(name=f'{args.role} servo', hardware_id=args.role,
                                         values=[KeyValue(key='rate_hz', value=f'{args.rate:.1f}')])]
            diag.publish(d)
        if not changed and time.monotonic() - start >= args.change_at:
            node.set_parameters([Parameter('k_p', value=25.0)])
            changed = True
        if time.monotonic() - start >= args.duration:
            break
        executor.spin_once(timeout_sec=0)
        delay = start + n * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    if args.stamps:
        np.save(args.stamps, stamps[:n])
    print(f'published {n}', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
