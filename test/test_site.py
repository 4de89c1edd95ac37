"""The site core and the pose plausibility checks, without ROS: refusals by cause, pinning,
holds, own-loop stalls (no torque step on re-coupling)."""
import numpy as np
import pytest

from pd_teleop import quaternion as quat
from pd_teleop.defaults import URDF
from pd_teleop.devices.base import DeviceError
from pd_teleop.devices.mujoco_sim import MujocoDevice
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.plausibility import CAUSES, PoseCheck, reach_of, turn_angle
from pd_teleop.resources import data_path
from pd_teleop.site import REFUSAL_CAUSES, Cause, SiteCore, State
from pd_teleop.site_params import site_params
from pd_teleop_sim.models import Q0

DT = 1e-3
XI = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope='module')
def kin():
    return ArmKinematics(data_path('urdf', URDF['remote']))


def test_reach_bounds_every_pose_of_the_arm(kin, rng):
    reach = reach_of(kin, margin=0.0)
    np.testing.assert_allclose(reach.centre, [-0.21, 0.0, 0.21])
    assert reach.radius == pytest.approx(0.42)
    dist = [np.linalg.norm(kin.pose(rng.uniform(kin.lower, kin.upper))[0] - reach.centre)
            for _ in range(500)]
    assert max(dist) <= reach.radius + 1e-12 and max(dist) > 0.5 * reach.radius


def check(**kw):
    kw.setdefault('frame_id', 'world')
    return PoseCheck(**kw)


def test_each_cause_is_refused_and_named(kin):
    c = check(reach=reach_of(kin))
    now = 10 ** 18
    p0 = np.array([0.0, 0.0, 0.1])
    assert c.check(p0, XI, now, 1.0, 'world', now) is None
    cases = [((np.array([np.nan, 0, 0]), XI, now), 'world', 'non_finite'),
             ((p0, np.array([0.9, 0.0, 0.0, 0.0]), now), 'world', 'not_unit'),
             ((p0, XI, now), 'map', 'frame'),
             ((np.array([1e6, 0.0, 0.0]), XI, now), 'world', 'reach'),
             ((p0 + [0.03, 0, 0], XI, now + 1_000_000), 'world', 'speed'),   # 30 mm in 1 ms
             ((p0, quat.from_axis_angle([0, 0, 1], 1.0), now + 1_000_000), 'world', 'speed'),
             ((p0, XI, now - 1_000_000), 'world', 'reordered'),
             ((p0, XI, now + 10 ** 10), 'world', 'future')]                  # 10 s ahead
    for (p, xi, stamp), frame, cause in cases:
        assert c.check(p, xi, stamp, 1.001, frame, now) == cause, (cause, c.detail)
        assert 'np.' not in c.detail
    assert c.last.stamp_ns == now                   # no refusal moved the reference
    assert set(CAUSES) == {cause for *_, cause in cases}


def test_a_refused_future_stamp_never_blocks_the_genuine_stream():
    """The issue's takeover: poses stamped 10 s ahead made every genuine one 'reordered'."""
    c = check()
    now = 10 ** 18
    refused = 0
    for i in range(1000):                           # genuine at 1 kHz, a forged one every 20
        t, stamp = 1.0 + i * DT, now + i * 1_000_000
        if i % 20 == 0:
            assert c.check([0.0, 0, 0], XI, stamp + 10 ** 10, t, 'world', stamp) == 'future'
            refused += 1
        assert c.check([0.0, 0, 1e-4 * i], XI, stamp, t, 'world', stamp) is None
    assert refused == 50


def test_a_fast_genuine_move_is_accepted_once_time_allows_and_the_reference_expires():
    c = check(expiry=0.25)
    assert c.check([0.0, 0, 0], XI, 0, 0.0, 'world') is None
    assert c.check([0.05, 0, 0], XI, 1_000_000, 0.001, 'world') == 'speed'
    assert c.check([0.05, 0, 0], XI, 20_000_000, 0.020, 'world') is None   # 3 m/s * 20 ms
    assert c.check([0.30, 0, 0], XI, 0, 0.5, 'world') is None   # silent 0.48 s: anywhere, any stamp


def core_on(role='remote', **kw):
    kin = ArmKinematics(data_path('urdf', URDF[role]))
    dev = MujocoDevice('scene_remote.xml' if role == 'remote' else 'scene_local.xml', Q0[role])
    dev.start()
    logs = []
    core = SiteCore(dev, kin, site_params(role, k=20.0, d=7.0, Lambda=1000.0, **kw),
                    log=lambda level, text: logs.append((level, text)))
    core.logs = logs
    return core


def sample(core, t, peer=None, sender='peer', stamp_ns=None):
    pose = core.sense(t)
    if peer is not None:
        core.offer_peer(peer, XI if len(peer) == 3 else peer[3:], stamp_ns or int(t * 1e9), t,
                        sender=sender)
    res = core.act(t)
    core.sync()
    return pose, res


def test_pinning_a_second_sender_holds_the_coupling_until_release():
    core = core_on()
    t = 0.0
    p0, _ = sample(core, t)
    target = p0[0] + [0.01, 0, 0]
    for i in range(1, 50):
        sample(core, i * DT, target, sender='genuine')
    assert core.coupled and core.pose_pin.pinned == 'genuine'
    t = 50 * DT
    core.sense(t)
    assert core.offer_peer(target + [0.03, 0, 0], XI, int(t * 1e9), t, sender='intruder') == 'publisher'
    core.act(t)
    core.sync()
    assert not core.coupled and core.refused['publisher'] == 1 and 'intruder' in core.hold_detail
    assert core.state is State.HELD and core.cause is Cause.POSE_PUBLISHER
    for i in range(51, 80):                          # genuine poses keep coming: still held
        sample(core, i * DT, target, sender='genuine')
    assert not core.coupled and any('decoupled: held' in text for _, text in core.logs)
    core.release(pin='genuine')
    for i in range(80, 90):
        sample(core, i * DT, target, sender='genuine')
    assert core.coupled and core.ramping
    assert any(text.startswith('coupled again') for _, text in core.logs)
    assert set(core.refused) == set(REFUSAL_CAUSES)


def test_a_refused_sender_is_named_by_the_graph_view_it_was_given():
    """GIDs (bytes) as the servo side's message info gives them: hex, plus the node name when
    the owner's graph check named it (``sender_names``)."""
    core = core_on()
    genuine, intruder = bytes(range(16)), bytes(range(16, 32))
    p0, _ = sample(core, 0.0)
    sample(core, DT, p0[0], sender=genuine)
    assert core.pose_pin.pinned == genuine
    t = 2 * DT
    core.sense(t)
    assert core.offer_peer(p0[0], XI, int(t * 1e9), t, sender=intruder) == 'publisher'
    assert core.last_refusal[1] == (f'from a node not in the graph (gid {intruder.hex()}), pinned '
                                    f'a node not in the graph (gid {genuine.hex()})')
    core.sender_names = {genuine: '/remote/controller_servo', intruder: '/intruder'}
    assert core.offer_peer(p0[0], XI, int(t * 1e9), t, sender=intruder) == 'publisher'
    assert core.last_refusal[1] == (f'from /intruder (gid {intruder.hex()}), pinned '
                                    f'/remote/controller_servo (gid {genuine.hex()})')


def stalled_coupling(stall_threshold):
    """Coupling torques (600, 6) [N m] of the 0.6 s after a 2 s stall, and the core."""
    core = core_on(stall_threshold=stall_threshold)
    p0, _ = sample(core, 0.0)
    p0 = p0[0]
    t = 0.0
    for i in range(1, 800):                          # coupled and settled on the peer
        t = i * DT
        sample(core, t, p0)
    assert core.coupled and not core.ramping
    g = core.ctrl.gravity
    before = core.last.tau_raw - g(core.q)
    t += 2.0                                         # 2 s with no sample; the peer moved 96 mm
    moved = p0 + [0.0, 0.096, 0.0]
    coupling = []
    for _i in range(600):
        t += DT
        _, res = sample(core, t, moved)
        coupling.append(res.tau_raw - g(core.q))
    return np.array(coupling), before, core


def test_an_own_stall_decouples_and_recouples_through_the_ramp_without_a_step():
    """The issue: SIGSTOP 2 s while the peer moved 96 mm, then a coupling torque step."""
    coupling, before, core = stalled_coupling(0.05)
    assert core.stalls == 1 and any('stalled 2.001 s' in text for _, text in core.logs)
    assert core.coupled and abs(core.longest_gap - 2.001) < 1e-9
    steps = np.abs(np.diff(coupling, axis=0)).max()
    peak = np.abs(coupling).max()
    assert peak > 0.1                                # the coupling did come back in full
    assert np.abs(coupling[0]).max() < 1e-9          # from zero coupling (ramp at 0) ...
    assert steps < 0.02 * peak, (steps, peak)        # ... without a step
    # Without the stall rule (a threshold above the gap): the full coupling at once (and a
    # damping kick from the filter).
    unguarded, before, _ = stalled_coupling(10.0)
    assert np.abs(unguarded[0] - before).max() > 0.5 * peak


def test_a_stall_between_sense_and_act_decouples_too():
    """Stopped after ``sense`` (SIGSTOP mid-sample) for 2 s while the peer moved 96 mm: the
    pose taken on resume is not coupled at once (the step of the issue, in full) but through
    the ramp, and the stall is counted once."""
    core = core_on(stall_threshold=0.05)
    p0 = sample(core, 0.0)[0][0]
    t = 0.0
    for i in range(1, 800):
        t = i * DT
        sample(core, t, p0)
    assert core.coupled and not core.ramping
    g = core.ctrl.gravity
    last = core.last.tau_raw - g(core.q)
    core.sense(t + DT)                               # the sample starts ...
    t += 2.0 + DT                                    # ... and the loop stops for 2 s
    moved = p0 + [0.0, 0.096, 0.0]
    core.offer_peer(moved, XI, int(t * 1e9), t, sender='peer')   # arrived meanwhile
    res = core.act(t)
    core.sync()
    assert res is None and not core.coupled and core.stalls == 1
    assert any('stalled 2.000 s' in text for _, text in core.logs), core.logs
    coupling = [last]
    for _i in range(600):
        t += DT
        _, res = sample(core, t, moved)
        coupling.append(res.tau_raw - g(core.q))
    coupling = np.array(coupling)
    assert core.stalls == 1 and core.coupled
    peak = np.abs(coupling).max()
    assert peak > 0.1 and np.abs(coupling[1]).max() < 1e-9      # back from zero coupling
    assert np.abs(np.diff(coupling[1:], axis=0)).max() < 0.02 * peak


class HeldDevice:
    """A device whose joint positions the test sets (a hand holding it: no dynamics);
    ``fail`` makes reads raise DeviceError; its kinetic energy is ``kinetic``."""

    kinetic = float('nan')

    def __init__(self, q):
        self.q = np.array(q, dtype=float)
        self.tau = None
        self.fail = False

    def read_positions(self):
        if self.fail:
            raise DeviceError('unplugged')
        return self.q.copy()

    def write_torques(self, tau):
        self.tau = np.array(tau)

    def sync(self, dt):
        pass

    def kinetic_energy(self):
        return self.kinetic

    def reference_position(self):
        return None


def test_a_late_sample_steps_the_filter_through_the_missed_ones():
    """A 20 ms gap of a moving arm: the estimate is the velocity, not the jump over one dt."""
    kin = ArmKinematics(data_path('urdf', URDF['local']))
    dev = HeldDevice(Q0['local'])
    core = SiteCore(dev, kin, site_params('local', k=17.0, d=1.5, Lambda=1000.0))
    qdot = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])          # waist at 0.5 rad/s
    t = 0.0
    for _ in range(200):
        t += DT
        dev.q = dev.q + qdot * DT
        core.sense(t)
        res = core.act(t)
    steady = core.velocity_estimate(res)[:3]       # (the discrete filter's gain included)
    v_true = (kin.jacobian(dev.q) @ qdot)[:3]
    assert np.dot(steady, v_true) > 0.9 * np.linalg.norm(steady) * np.linalg.norm(v_true)
    t += 0.020                                                # 19 samples missed
    dev.q = dev.q + qdot * 0.020
    core.sense(t)
    res = core.act(t)
    assert core.caught_up == 19 and core.stalls == 0
    np.testing.assert_allclose(core.velocity_estimate(res)[:3], steady, rtol=0.05, atol=1e-4)


def test_turn_angle_is_the_angle_of_the_disparity_for_either_sign():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 4)))
        b = b * rng.uniform(0.999, 1.001)                        # within the unit tolerance
        expected = quat.angle(quat.disparity(a, b))
        assert turn_angle(tuple(a), tuple(b)) == pytest.approx(expected, abs=1e-12)
        assert turn_angle(tuple(-a), tuple(b)) == pytest.approx(expected, abs=1e-12)
    assert turn_angle((1.0, 0.0, 0.0, 0.0), tuple(quat.from_axis_angle([0, 0, 1], 0.3))) \
        == pytest.approx(0.3)
