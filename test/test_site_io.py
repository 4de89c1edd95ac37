"""A site's real-time side (``SiteIO``) in-process on a real rclpy node, ticked by hand.

Everything goes through the real-time process's own paths: peer poses through the
subscription's handler (CDR bytes), a new snapshot through ``configure`` (what the
controller sends on an accepted ``ros2 param set``, applied at the next tick), samples
through ``_tick``. The controller's side of a change (``set_parameters`` to the process):
``test_parameters.py``.
"""
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import deserialize_message, serialize_message

from pd_teleop.defaults import URDF
from pd_teleop.params import values_of
from pd_teleop.resources import data_path
from pd_teleop.ros.site_io import SiteIO
from pd_teleop.site import GAIN_TAU, engage_scale
from pd_teleop.site_params import controller_table

DT = 1e-3
TOPICS = {'pose': '/local/pose', 'peer_pose': '/remote/pose', 'error': '/local/e',
          'twist': '/local/v', 'joint': '/local/j', 'energy': '/local/energy',
          'link': '/local/link', 'peer_link': '/remote/link',
          'joint_states': '/local/joint_states', 'effort_command': '/local/effort_command'}


class Site:
    """A ``SiteIO`` on a node of its own, its servo loop not started; ``set(name=value)`` sends
    a new snapshot as the controller does."""

    def __init__(self, ctx):
        from pd_teleop.kinematics import ArmKinematics
        urdf = str(data_path('urdf', URDF['local']))
        self.table = controller_table('local', ArmKinematics(urdf).effort_limit)
        self.node = rclpy.create_node('controller_servo', namespace='/local', context=ctx)
        fixed = self.table.snapshot(servo_priority=0, gain_schedule=False)    # the rows: the gains
        self.io = SiteIO(self.node, self.table, fixed, TOPICS, urdf,
                         str(data_path('urdf', URDF['remote'])), lambda level, text: None)
        self.io.device.start()
        self.io.device.sync = lambda dt: None        # the arm held still: only the law changes tau
        self.core = self.io.core
        self.dt = DT

    def set(self, **changes):
        self.io.configure(values_of(self.table.replace(self.io.params, **changes)))
        self.io.params = self.table.replace(self.io.params, **changes)


@pytest.fixture
def node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=100)            # a domain of its own: no peer
    site = Site(ctx)
    yield site
    site.io.close()
    site.node.destroy_node()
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
            node.io._on_peer(peer_msg(peer, time.time_ns()))
        node.io._tick(node.core.samples, time.monotonic_ns())


def test_a_gain_change_reaches_the_new_value_without_a_torque_step(node):
    tick(node, 5)
    peer = node.core.last.p + [0.01, 0.0, 0.0]
    node.set(engage_ramp=0.0)
    tick(node, 5, peer)
    assert node.core.coupled
    taus = []
    node.set(k_p=400.0, k_o=50.0)
    for _ in range(int(5 * GAIN_TAU / node.dt)):
        tick(node, 1, peer)
        taus.append(node.core.last.tau_raw)
    steps = np.abs(np.diff(taus, axis=0)).max()
    total = np.abs(taus[-1] - taus[0]).max()
    assert node.core.ctrl.k == pytest.approx((400.0, 50.0), rel=0.01)
    assert total > 0.1 and steps < 0.025 * total      # dt / GAIN_TAU = 1/50 of it per sample


def test_reordered_peer_poses_are_dropped_but_a_stale_one_does_not_block(node):
    now = time.time_ns()
    node.io._on_peer(peer_msg([0.0, 0.0, 0.0], now))
    node.io._on_peer(peer_msg([0.1, 0.0, 0.0], now - 1_000_000))      # older: reordered
    assert node.core.peer.p[0] == 0.0 and node.core.refused['reordered'] == 1
    node.io._on_peer(peer_msg([0.0, 0.0, 0.0], now + 10 ** 12))       # one stamp in the future
    deadline = time.monotonic() + 5.0
    while node.core.peer_age(time.monotonic()) <= node.core.params.peer_timeout:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    node.io._on_peer(peer_msg([0.2, 0.0, 0.0], now))                  # accepted: the stored one is stale
    assert node.core.peer.p[0] == 0.2


def test_a_malformed_peer_pose_is_counted_and_changes_nothing(node):
    m = deserialize_message(peer_msg([0.0, 0.0, 0.0], time.time_ns()), PoseStamped)
    m.pose.orientation.w = 0.5                                     # not a unit quaternion
    node.io._on_peer(serialize_message(m))
    assert node.core.refused['not_unit'] == 1 and node.core.peer is None


def test_bytes_that_are_no_pose_are_refused_as_malformed(node):
    good = peer_msg([0.0, 0.0, 0.0], time.time_ns())
    for bad in (good[:-8], good + b'\0' * 8, b'\x00\x07' + good[2:], b''):
        node.io._on_peer(bad)
    assert node.core.refused['malformed'] == 4 and node.core.peer is None
    node.io._on_peer(good)                                            # a good one still counts
    assert node.core.peer is not None and node.core.refused['malformed'] == 4


def test_setting_the_engage_ramp_to_zero_mid_ramp_does_not_step_the_coupling(node):
    """The ramp under way keeps its rate; the new ramp time applies from the next engagement."""
    tick(node, 3)
    peer = node.core.last.p + [0.01, 0.0, 0.0]
    tick(node, 100, peer)                                          # 0.1 s into the 0.5 s ramp
    assert node.core.ramping
    coupling = []
    node.set(engage_ramp=0.0)
    for _ in range(20):
        tick(node, 1, peer)
        coupling.append(node.core.last.tau_raw - node.core.ctrl.gravity(node.core.q))
    coupling = np.array(coupling)
    assert node.core.ramping                                       # still ramping, not at 1
    assert np.abs(np.diff(coupling, axis=0)).max() < 0.02 * np.abs(coupling).max()
    assert node.core.params.engage_ramp == 0.0
    # The next engagement uses the new value: a step, as in the paper.
    node.set(enabled=False)
    tick(node, 2, peer)
    assert not node.core.coupled
    node.set(enabled=True)
    tick(node, 2, peer)
    assert node.core.coupled and not node.core.ramping


def test_the_engage_ramp_starts_from_zero_coupling_torque(node):
    tick(node, 3)
    gravity = node.core.last.tau.copy()
    peer = node.core.last.p + [0.02, 0.0, 0.0]
    tick(node, 1, peer)
    first = node.core.last
    assert first.coupled and np.allclose(first.tau, gravity, atol=1e-9)   # scale 0 at the start
    tick(node, int(node.core.params.engage_ramp / node.dt) + 5, peer)
    assert not node.core.ramping and engage_scale(1.0) == 1.0


def test_without_a_ramp_the_first_coupled_sample_applies_the_whole_law(node):
    """engage_ramp = 0 is the paper's step: no sample of zero coupling torque first."""
    node.set(engage_ramp=0.0)
    tick(node, 3)
    gravity = node.core.last.tau.copy()
    tick(node, 1, node.core.last.p + [0.02, 0.0, 0.0])
    res = node.core.last
    assert res.coupled and not node.core.ramping
    assert np.abs(res.tau - gravity).max() > 0.1            # the coupling torque, at once
