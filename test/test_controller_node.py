"""The controller node in-process, its servo thread stopped and ticked by hand (real rclpy)."""
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter

from pd_teleop.nodes.controller import GAIN_TAU, Controller


@pytest.fixture
def node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=100)            # a domain of its own: no peer
    n = Controller(namespace='/local', context=ctx,
                   parameter_overrides=[Parameter('servo_priority', value=0)])
    n.servo.stop()
    yield n
    n.close()
    n.destroy_node()
    rclpy.try_shutdown(context=ctx)


def peer_msg(p, stamp_ns):
    m = PoseStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = p
    m.pose.orientation.w = 1.0
    return m


def tick(node, n=1):
    for _ in range(n):
        node._tick(node._steps, time.monotonic_ns())


def test_a_gain_change_reaches_the_new_value_without_a_torque_step(node):
    node.device.sync = lambda dt: None                # the arm held still: only k changes tau
    tick(node, 5)
    p = node.last.p
    node._on_peer(peer_msg(p + [0.01, 0.0, 0.0], time.time_ns()))
    node._phase = 1.0
    node.coupled = True
    tick(node, 5)
    taus = []
    assert node.set_parameters([Parameter('k', value=200.0)])[0].successful
    for _ in range(int(5 * GAIN_TAU / node.dt)):
        node._on_peer(peer_msg(p + [0.01, 0.0, 0.0], time.time_ns()))
        tick(node)
        taus.append(node.last.tau_raw)
    steps = np.abs(np.diff(taus, axis=0)).max()
    total = np.abs(taus[-1] - taus[0]).max()
    assert node.ctrl.k == pytest.approx(200.0, rel=0.01)
    assert total > 0.1 and steps < 0.025 * total      # dt / GAIN_TAU = 1/50 of it per sample


def test_reordered_peer_poses_are_dropped_but_a_stale_one_does_not_block(node):
    now = time.time_ns()
    node._on_peer(peer_msg([0.0, 0.0, 0.0], now))
    node._on_peer(peer_msg([0.1, 0.0, 0.0], now - 1_000_000))      # older: reordered
    assert node._peer[0][0] == 0.0 and node.reordered_peer == 1
    node._on_peer(peer_msg([0.0, 0.0, 0.0], now + 10 ** 12))       # one stamp in the future
    time.sleep(node.peer_timeout + 0.02)
    node._on_peer(peer_msg([0.2, 0.0, 0.0], now))                  # accepted: the stored one is stale
    assert node._peer[0][0] == 0.2


def test_changing_the_engage_ramp_mid_ramp_does_not_step_the_scale(node):
    node._phase = 0.3
    from pd_teleop.nodes.controller import engage_scale
    before = engage_scale(node._phase)
    assert node.set_parameters([Parameter('engage_ramp', value=0.0)])[0].successful
    assert engage_scale(node._phase) == before
