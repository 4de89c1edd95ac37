"""The controller node in-process, its servo thread stopped and ticked by hand (real rclpy).

Everything goes through the node's own paths: peer poses through the subscription callback,
parameter changes through ``set_parameters`` (validated by the executor side, applied by the
servo thread at its next tick), samples through ``_tick``.
"""
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from pd_teleop.nodes.controller import Controller
from pd_teleop.site import GAIN_TAU, engage_scale


@pytest.fixture
def node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=100)            # a domain of its own: no peer
    n = Controller(namespace='/local', context=ctx,
                   parameter_overrides=[Parameter('servo_priority', value=0),
                                        Parameter('servo_process', value=False)])
    n.site.servo.stop()
    n.site.device.sync = lambda dt: None                   # the arm held still: only the law changes tau
    yield n
    n.close()
    n.destroy_node()
    rclpy.try_shutdown(context=ctx)


def peer_msg(p, stamp_ns):
    m = PoseStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    m.header.frame_id = 'world'
    m.pose.position.x, m.pose.position.y, m.pose.position.z = p
    m.pose.orientation.w = 1.0
    return serialize_message(m)           # the servo thread takes the CDR bytes


def tick(node, n=1, peer=None):
    """n servo samples; with ``peer`` (a position), a fresh peer pose before each."""
    for _ in range(n):
        if peer is not None:
            node.site._on_peer(peer_msg(peer, time.time_ns()))
        node.site._tick(node.site.core.samples, time.monotonic_ns())


def test_a_gain_change_reaches_the_new_value_without_a_torque_step(node):
    tick(node, 5)
    peer = node.site.core.last.p + [0.01, 0.0, 0.0]
    assert node.set_parameters([Parameter('engage_ramp', value=0.0)])[0].successful
    tick(node, 5, peer)
    assert node.site.core.coupled
    taus = []
    assert node.set_parameters([Parameter('k', value=200.0)])[0].successful
    for _ in range(int(5 * GAIN_TAU / node.dt)):
        tick(node, 1, peer)
        taus.append(node.site.core.last.tau_raw)
    steps = np.abs(np.diff(taus, axis=0)).max()
    total = np.abs(taus[-1] - taus[0]).max()
    assert node.site.core.ctrl.k == pytest.approx(200.0, rel=0.01)
    assert total > 0.1 and steps < 0.025 * total      # dt / GAIN_TAU = 1/50 of it per sample


def test_reordered_peer_poses_are_dropped_but_a_stale_one_does_not_block(node):
    now = time.time_ns()
    node.site._on_peer(peer_msg([0.0, 0.0, 0.0], now))
    node.site._on_peer(peer_msg([0.1, 0.0, 0.0], now - 1_000_000))      # older: reordered
    assert node.site.core.peer.p[0] == 0.0 and node.site.core.reordered_peer == 1
    node.site._on_peer(peer_msg([0.0, 0.0, 0.0], now + 10 ** 12))       # one stamp in the future
    deadline = time.monotonic() + 5.0
    while node.site.core.peer_age(time.monotonic()) <= node.site.core.peer_timeout:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    node.site._on_peer(peer_msg([0.2, 0.0, 0.0], now))                  # accepted: the stored one is stale
    assert node.site.core.peer.p[0] == 0.2


def test_a_malformed_peer_pose_is_counted_and_changes_nothing(node):
    m = deserialize_message(peer_msg([0.0, 0.0, 0.0], time.time_ns()), PoseStamped)
    m.pose.orientation.w = 0.5                                     # not a unit quaternion
    node.site._on_peer(serialize_message(m))
    assert node.site.core.refused['not_unit'] == 1 and node.site.core.peer is None


def test_bytes_that_are_no_pose_are_refused_as_malformed(node):
    good = peer_msg([0.0, 0.0, 0.0], time.time_ns())
    for bad in (good[:-8], good + b'\0' * 8, b'\x00\x07' + good[2:], b''):
        node.site._on_peer(bad)
    assert node.site.core.refused['malformed'] == 4 and node.site.core.peer is None
    node.site._on_peer(good)                                            # a good one still counts
    assert node.site.core.peer is not None and node.site.core.refused['malformed'] == 4


def test_setting_the_engage_ramp_to_zero_mid_ramp_does_not_step_the_coupling(node):
    """The ramp under way keeps its rate; the new ramp time applies from the next engagement."""
    tick(node, 3)
    peer = node.site.core.last.p + [0.01, 0.0, 0.0]
    tick(node, 100, peer)                                          # 0.1 s into the 0.5 s ramp
    assert node.site.core.ramping
    coupling = []
    assert node.set_parameters([Parameter('engage_ramp', value=0.0)])[0].successful
    for _ in range(20):
        tick(node, 1, peer)
        coupling.append(node.site.core.last.tau_raw - node.site.core.ctrl.gravity(node.site.core.q))
    coupling = np.array(coupling)
    assert node.site.core.ramping                                       # still ramping, not at 1
    assert np.abs(np.diff(coupling, axis=0)).max() < 0.02 * np.abs(coupling).max()
    assert node.site.core.engage_ramp == 0.0
    # The next engagement uses the new value: a step, as in the paper.
    assert node.set_parameters([Parameter('enabled', value=False)])[0].successful
    tick(node, 2, peer)
    assert not node.site.core.coupled
    assert node.set_parameters([Parameter('enabled', value=True)])[0].successful
    tick(node, 2, peer)
    assert node.site.core.coupled and not node.site.core.ramping


def test_the_engage_ramp_starts_from_zero_coupling_torque(node):
    tick(node, 3)
    gravity = node.site.core.last.tau.copy()
    peer = node.site.core.last.p + [0.02, 0.0, 0.0]
    tick(node, 1, peer)
    first = node.site.core.last
    assert first.coupled and np.allclose(first.tau, gravity, atol=1e-9)   # scale 0 at the start
    tick(node, int(node.site.core.engage_ramp / node.dt) + 5, peer)
    assert not node.site.core.ramping and engage_scale(1.0) == 1.0


def test_a_site_is_one_node_in_the_graph(node):
    """No helper node: `ros2 param list` has no node without parameter services to wait for."""
    names = {(n, ns) for n, ns in node.get_node_names_and_namespaces()}
    assert ('controller', '/local') in names
    assert not any(n.endswith('_servo') for n, _ in names)


def test_without_a_ramp_the_first_coupled_sample_applies_the_whole_law(node):
    """engage_ramp = 0 is the paper's step: no sample of zero coupling torque first."""
    assert node.set_parameters([Parameter('engage_ramp', value=0.0)])[0].successful
    tick(node, 3)
    gravity = node.site.core.last.tau.copy()
    tick(node, 1, node.site.core.last.p + [0.02, 0.0, 0.0])
    res = node.site.core.last
    assert res.coupled and not node.site.core.ramping
    assert np.abs(res.tau - gravity).max() > 0.1            # the coupling torque, at once
