"""The servo thread's subscriptions: never run by an executor, taken by the servo thread (real rclpy)."""
import time

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor

from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.servo_io import servo_subscription, take_latest


def test_the_executor_never_runs_a_servo_subscription_and_take_latest_gets_its_messages():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=98)
    node = rclpy.create_node('servo_io_test', context=ctx)
    by_executor, by_servo = [], []
    sub = servo_subscription(node, PoseStamped, 'x', by_executor.append, QOS_LATEST)
    pub = node.create_publisher(PoseStamped, 'x', QOS_LATEST)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        deadline = time.monotonic() + 10.0
        while not by_servo:                       # until matched and a message arrives
            assert time.monotonic() < deadline, 'no message taken'
            m = PoseStamped()
            m.pose.position.x = 1.0
            pub.publish(m)
            ex.spin_once(timeout_sec=0.01)        # the executor is spun, but not for this
            take_latest(sub, by_servo.append)
        for _ in range(50):
            pub.publish(PoseStamped())
            ex.spin_once(timeout_sec=0.001)
        assert by_executor == []
        assert take_latest(sub, by_servo.append) >= 1           # keep last 1: the newest
        assert take_latest(sub, by_servo.append) == 0           # nothing left
        take_latest(sub)                                        # default: the callback
        assert by_executor == []
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_take_latest_takes_one_from_a_depth_1_subscription_and_all_from_a_deeper_one():
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=97)
    node = rclpy.create_node('servo_io_depth', context=ctx)
    deep_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latest, deep, info = [], [], []
    sub1 = servo_subscription(node, PoseStamped, 'a', latest.append, QOS_LATEST)
    sub10 = servo_subscription(node, PoseStamped, 'b', deep.append, deep_qos)
    pub1 = node.create_publisher(PoseStamped, 'a', QOS_LATEST)
    pub10 = node.create_publisher(PoseStamped, 'b', deep_qos)
    try:
        deadline = time.monotonic() + 10.0
        while pub1.get_subscription_count() < 1 or pub10.get_subscription_count() < 1:
            assert time.monotonic() < deadline, 'not matched'
            time.sleep(0.01)
        time.sleep(0.2)
        for i in range(5):
            m = PoseStamped()
            m.pose.position.x = float(i)
            pub1.publish(m)
            pub10.publish(m)
        time.sleep(0.2)                           # delivered (same process)
        assert take_latest(sub10, deep.append) == 5           # a queue: every message
        assert [m.pose.position.x for m in deep] == [0.0, 1.0, 2.0, 3.0, 4.0]
        from pd_teleop.ros.servo_io import GidTaker
        taker = sub1._gid_taker = GidTaker(sub1)
        calls, take = [], taker.take
        taker.take = lambda: calls.append(1) or take()
        assert take_latest(sub1, lambda m, i: info.append((m, i)), with_info=True) == 1
        assert info[0][0].pose.position.x == 4.0              # the newest
        assert len(calls) == 1                                # no confirming empty take
        assert take_latest(sub1, latest.append) == 0          # nothing left
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
