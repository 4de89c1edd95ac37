"""``pd_teleop.ros.rclpy_api``, the one module that reaches into rclpy (real rclpy): a polled
subscription no executor runs, the sender's GID as the graph lists it (the rmw layout the
ctypes take assumes, checked against rclpy's own endpoint GIDs), the command line's
parameter overrides; and a clear error when an internal it needs is missing."""
import time

import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor

from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros import rclpy_api
from pd_teleop.ros.rclpy_api import PolledSubscription


def test_the_executor_never_runs_a_polled_subscription_and_take_gets_its_messages():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=98)
    node = rclpy.create_node('polled_test', context=ctx)
    by_executor, by_servo = [], []
    sub = PolledSubscription(node, PoseStamped, 'x', by_executor.append, QOS_LATEST)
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
            sub.take(by_servo.append)
        for _ in range(50):
            pub.publish(PoseStamped())
            ex.spin_once(timeout_sec=0.001)
        assert by_executor == []
        assert sub.take(by_servo.append) >= 1           # keep last 1: the newest
        assert sub.take(by_servo.append) == 0           # nothing left
        sub.take()                                              # default: the callback
        assert by_executor == []
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_take_takes_one_from_a_depth_1_subscription_and_all_from_a_deeper_one():
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=97)
    node = rclpy.create_node('polled_depth', context=ctx)
    deep_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latest, deep, info = [], [], []
    sub1 = PolledSubscription(node, PoseStamped, 'a', latest.append, QOS_LATEST, sender=True)
    sub10 = PolledSubscription(node, PoseStamped, 'b', deep.append, deep_qos)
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
        assert sub10.take(deep.append) == 5                   # a queue: every message
        assert [m.pose.position.x for m in deep] == [0.0, 1.0, 2.0, 3.0, 4.0]
        taker = sub1._taker
        calls, take = [], taker.take
        taker.take = lambda: calls.append(1) or take()
        assert sub1.take(lambda m, i: info.append((m, i))) == 1
        assert info[0][0].pose.position.x == 4.0              # the newest
        assert len(calls) == 1                                # no confirming empty take
        assert sub1.take(latest.append) == 0                  # nothing left
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_each_message_carries_the_gid_of_its_publisher():
    from rclpy.node import Node
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=99)
    nodes = [Node(name, context=ctx) for name in ('site', 'peer', 'intruder')]
    try:
        sub = PolledSubscription(nodes[0], PoseStamped, '/gid_test', lambda m: None, 10, sender=True)
        pubs = [n.create_publisher(PoseStamped, '/gid_test', 10) for n in nodes[1:]]
        deadline = time.monotonic() + 10
        while sub.publisher_count() < 2:
            assert time.monotonic() < deadline, 'publishers not matched'
            time.sleep(0.01)
        graph = {bytes(i.endpoint_gid): i.node_name
                 for i in nodes[0].get_publishers_info_by_topic('/gid_test')}
        for k, pub in enumerate(pubs):
            m = PoseStamped()
            m.header.frame_id = f'from{k}'
            m.pose.position.x = float(k)
            pub.publish(m)
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 2:
            assert time.monotonic() < deadline, got
            sub.take(lambda msg, info: got.append((msg, info)))
            time.sleep(0.01)
        names = {msg.header.frame_id: graph.get(info['publisher_gid']) for msg, info in got}
        assert names == {'from0': 'peer', 'from1': 'intruder'}
        assert all(info['source_timestamp'] > 0 for _, info in got)
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_the_internals_it_needs_exist_and_a_missing_one_is_named(monkeypatch):
    """``check`` passes on this rclpy; a Subscription without ``take_message`` (an rclpy that
    changed) is one clear line naming it and the module, not an AttributeError in a loop."""
    rclpy_api.check()
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl
    monkeypatch.delattr(impl.Subscription, 'take_message')
    with pytest.raises(RuntimeError, match=r'Subscription\.take_message .*rclpy_api\.py'):
        rclpy_api.check()


def test_parameter_overrides_are_the_command_line_ones():
    from rclpy.parameter import Parameter
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=96)
    node = rclpy.create_node('overrides', context=ctx,
                             parameter_overrides=[Parameter('a', value=1.5)])
    try:
        assert set(rclpy_api.parameter_overrides(node)) == {'a'}
        assert rclpy_api.parameter_overrides(node)['a'].value == 1.5
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
