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
