"""The ``channel`` node with real rclpy: delay, loss, messages relayed unchanged, parameters."""
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from pd_teleop.ros.qos import QOS_LATEST
from ros_helpers import Client, NodeProcess

DOMAIN = 87


@pytest.fixture
def channel(tmp_path):
    procs = []

    def start(*params):
        args = [a for p in params for a in ('-p', p)]
        proc = NodeProcess('pd_teleop.nodes.channel', DOMAIN, tmp_path, f'channel{len(procs)}', args)
        procs.append(proc)
        return proc
    client = Client(DOMAIN)
    yield start, client
    client.close()
    for p in procs:
        p.stop()


def pose(seq):
    m = PoseStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = 1, seq
    m.header.frame_id = 'world'
    m.pose.position.x = seq * 1e-3
    m.pose.orientation.w = 1.0
    return m


def relay(client, proc, n, period=0.004, topic='/local/pose'):
    """Publish n poses on ``topic``; {seq: (sent, received)} [s, monotonic] of those relayed."""
    sent, got = {}, {}

    def on(msg):
        got.setdefault(msg.header.stamp.nanosec, time.monotonic())
    client.node.create_subscription(PoseStamped, topic + '_delayed', on, QOS_LATEST)
    pub = client.node.create_publisher(PoseStamped, topic, QOS_LATEST)
    client.wait_for(lambda: pub.get_subscription_count() > 0 and
                    client.node.count_publishers(topic + '_delayed') > 0, 30, 'the channel', [proc])
    for seq in range(1, n + 1):
        sent[seq] = time.monotonic()
        pub.publish(pose(seq))
        client.spin_for(period)
    client.spin_for(0.5)
    return {s: (sent[s], got[s]) for s in got}


def test_poses_arrive_after_the_delay_unchanged(channel):
    start, client = channel
    proc = start('delay_ms:=30.0')
    out = relay(client, proc, 150)
    holds = np.array([b - a for a, b in out.values()])
    assert len(out) >= 30                          # best effort: on a busy machine many are lost
    assert holds.min() >= 0.029                    # never before the delay
    assert 0.030 <= np.median(holds) < 0.080, np.median(holds)


def test_the_loss_drops_about_that_fraction(channel):
    start, client = channel
    proc = start('loss:=0.5', 'seed:=7')
    out = relay(client, proc, 300)
    # binomial(300, 0.5): 3 sd = 26 messages; a busy machine loses a few more
    assert 90 <= len(out) <= 176, len(out)


def test_link_packets_are_relayed_as_they_came(channel):
    start, client = channel
    proc = start('delay_ms:=5.0')
    got = []
    client.node.create_subscription(Float64MultiArray, '/remote/link_delayed', got.append, QOS_LATEST)
    pub = client.node.create_publisher(Float64MultiArray, '/remote/link', QOS_LATEST)
    client.wait_for(lambda: pub.get_subscription_count() > 0, 30, 'the channel', [proc])
    msg = Float64MultiArray(data=[7.0, 1.5, float('nan'), 0.001, 0.25])
    msg.layout.dim = [MultiArrayDimension(label='remote:session,t_send,t_echo,hold,energy', size=5,
                                          stride=5)]
    client.wait_for(lambda: pub.publish(msg) or bool(got), 30, 'a relayed packet', [proc])
    assert got[0].layout.dim[0].label == msg.layout.dim[0].label
    np.testing.assert_array_equal(got[0].data, msg.data)


def test_parameters_out_of_range_are_refused_and_changes_apply(channel):
    start, client = channel
    proc = start()
    params = client.params('/channel')
    res = client.call(lambda: params.set_parameters([Parameter('loss', value=1.5)]))
    assert not res.results[0].successful and 'loss' in res.results[0].reason
    res = client.call(lambda: params.set_parameters([Parameter('delay_ms', value=20.0)]))
    assert res.results[0].successful
    out = relay(client, proc, 60)
    assert min(b - a for a, b in out.values()) >= 0.019
