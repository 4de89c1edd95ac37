"""The ``channel`` node with real rclpy: delay, loss, messages relayed unchanged, parameters.

The test publishes serialized poses (sequence number n in the stamp's nanosec) and keeps the
bytes of every relayed one; the channel's own counts (its /diagnostics) say how many it took.
"""
import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from pd_teleop.ros.qos import QOS_LATEST
from ros_helpers import Client, NodeProcess

#: a domain no other module uses (ids 160-199): the channel draws its loss once per message it
#: takes on any of its four topics, so no other node may publish there
DOMAIN = 160 + os.getpid() % 40
#: the test's reader of the relayed topic: best effort as the channel's writer, but deep enough
#: that no relayed message is overwritten before the test takes it
QOS_DEEP = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                      depth=1000, durability=DurabilityPolicy.VOLATILE)


@pytest.fixture
def channel(tmp_path):
    procs = []

    def start(*params):
        args = [a for p in params for a in ('-p', p)]
        proc = NodeProcess('pd_teleop.nodes.channel', DOMAIN, tmp_path, f'channel{len(procs)}', args)
        procs.append(proc)
        return proc
    client = Client(DOMAIN)
    client.channel_diag = []

    def on_diag(msg):
        for st in msg.status:
            if st.name.endswith('/channel'):
                client.channel_diag.append((Time.from_msg(msg.header.stamp).nanoseconds,
                                            {kv.key: kv.value for kv in st.values}))
    client.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    yield start, client
    client.close()
    for p in procs:
        p.stop()


def pose(seq, sec=1):
    m = PoseStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, seq
    m.header.frame_id = 'world'
    m.pose.position.x = seq * 1e-3
    m.pose.orientation.w = 1.0
    return m


def channel_counts(client, proc, topic, since_ns):
    """The channel's counts {relayed, dropped} of ``topic`` and all its values, from its first
    diagnostics stamped at least ``since_ns`` [ns, ROS clock] with nothing queued."""
    def found():
        return [v for t, v in client.channel_diag if t >= since_ns and v['queued'] == '0']
    client.wait_for(lambda: found(), 120, 'the channel to have relayed everything', [proc])
    values = found()[0]
    return {k: int(values[f'{topic} {k}']) for k in ('relayed', 'dropped')}, values


def relay(client, proc, n, period=0.004, topic='/local/pose', after=1.0):
    """Publish poses 1..n on ``topic`` (serialized, every ``period`` s) and collect what the
    channel relays. Returns (sent {seq: (time, bytes)}, got {seq: [(time, bytes), ...]}, the
    channel's counts {relayed, dropped} of these n, its diagnostics values, and how many
    messages it took before them) [s, monotonic].

    First a warm-up: marker poses (stamp sec 0) until one comes back, so the channel's reader
    has matched the test's writer (discovery is not symmetric: a writer can see a reader that
    does not take its samples yet). The counts are differences of the channel's own counts
    between diagnostics stamped ``after`` s past the warm-up and past the last send, each
    with nothing queued; then every relayed message has arrived (a hang guard only)."""
    sent, got, markers = {}, {}, []

    def on(raw):
        stamp = deserialize_message(raw, PoseStamped).header.stamp
        if stamp.sec == 0:
            markers.append(stamp.nanosec)
        else:
            got.setdefault(stamp.nanosec, []).append((time.monotonic(), raw))
    client.node.create_subscription(PoseStamped, topic + '_delayed', on, QOS_DEEP, raw=True)
    pub = client.node.create_publisher(PoseStamped, topic, QOS_LATEST)
    client.wait_for(lambda: pub.get_subscription_count() > 0 and
                    client.node.count_publishers(topic + '_delayed') > 0, 60, 'the channel', [proc])
    k = [0]

    def marker_back():
        k[0] += 1
        pub.publish(pose(k[0], sec=0))
        client.spin_for(0.01)
        return bool(markers)
    client.wait_for(marker_back, 60, 'a warm-up pose relayed back', [proc])
    now = client.node.get_clock().now().nanoseconds
    before, _ = channel_counts(client, proc, topic, now + int(after * 1e9))
    for seq in range(1, n + 1):
        data = serialize_message(pose(seq))
        sent[seq] = (time.monotonic(), data)
        pub.publish(data)
        client.spin_for(period)
    now = client.node.get_clock().now().nanoseconds
    total, values = channel_counts(client, proc, topic, now + int(after * 1e9))
    counts = {c: total[c] - before[c] for c in total}
    client.wait_for(lambda: sum(map(len, got.values())) >= counts['relayed'], 60,
                    'every relayed message', [proc])
    return sent, got, counts, values, before['relayed'] + before['dropped']


def test_poses_arrive_after_the_delay_unchanged(channel):
    """No loss set: the channel takes all 150 (its count), relays every one once, byte for
    byte as sent, none before the 30 ms delay; its own hold (reception to release, on its
    clock) has a median of the delay to within the relay's 1 ms tick and a wake-up."""
    start, client = channel
    proc = start('delay_ms:=30.0')
    sent, got, counts, values, _ = relay(client, proc, 150)
    assert counts == {'relayed': 150, 'dropped': 0}, values
    assert sorted(got) == list(range(1, 151)), sorted(set(range(1, 151)) - set(got))
    assert all(len(v) == 1 for v in got.values())
    for seq, [(_, raw)] in got.items():
        assert raw == sent[seq][1], seq                    # the CDR bytes, unchanged
    holds = np.array([got[s][0][0] - sent[s][0] for s in got])
    assert holds.min() >= 0.030 - 1e-6, holds.min()         # never before the delay
    assert 30.0 <= float(values['/local/pose hold_median_ms']) <= 32.0, values
    assert np.median(holds) < 1.0, np.median(holds)        # over DDS: a hang guard only


def test_the_loss_drops_exactly_the_seeded_draws(channel):
    """loss 0.5, seed 7: the channel draws numpy's default_rng(7).random() once per message it
    takes and drops it when the draw is below 0.5. After the w warm-up messages it took, the
    300 poses meet draws w..w+299: the drops are those below 0.5 (140 of the first 300, for
    w = 0), and the relayed poses exactly those whose draw is >= 0.5, byte for byte."""
    start, client = channel
    proc = start('loss:=0.5', 'seed:=7')
    n = 300
    sent, got, counts, values, w = relay(client, proc, n)
    draws = np.random.default_rng(7).random(w + n)[w:]
    kept = [int(i) + 1 for i in np.flatnonzero(draws >= 0.5)]
    assert counts == {'relayed': len(kept), 'dropped': n - len(kept)}, (w, counts, values)
    assert sorted(got) == kept, (w, sorted(set(got) ^ set(kept))[:20])
    assert all(len(v) == 1 and v[0][1] == sent[s][1] for s, v in got.items())
    assert 0 < len(kept) < n                               # both kinds occurred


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
    sent, got, counts, _, _ = relay(client, proc, 60)
    assert counts == {'relayed': 60, 'dropped': 0} and len(got) == 60
    assert min(got[s][0][0] - sent[s][0] for s in got) >= 0.020 - 1e-6   # the new delay
