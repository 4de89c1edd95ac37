"""The link's faults with real nodes over DDS: an intruder on the peer topic, implausible peer
poses, a stalled site, a flapping device, and the shutdown. Each test prints the figure that
docs/safety.md quotes (measured on a loaded 2-core machine: timings vary with the load)."""
import contextlib
import copy
import os
import signal
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from pd_teleop.defaults import SHIPPED_GAINS
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.site import ENERGY_COLUMNS
from ros_helpers import controller, engage, pose_error_within, site_coupled, wait_held

W = ENERGY_COLUMNS.index('W')
COUPLED = ENERGY_COLUMNS.index('coupled')
#: a reader that keeps every message of a best-effort topic the test spins for
QOS_EVERY = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                       depth=1000, durability=DurabilityPolicy.VOLATILE)
NAMES = ['waist', 'shoulder', 'elbow', 'gimbal_yaw', 'gimbal_pitch', 'gimbal_roll']


@pytest.fixture(scope='module')
def domain():
    return 2 + 2 * ((os.getpid() + 17) % 49)     # even ids in [2, 98], apart from test_nodes'


coupled = site_coupled


def pose_of(msg):
    p = msg.pose.position
    return np.array([p.x, p.y, p.z])


def stamp_now(node):
    return node.get_clock().now().to_msg()


def engage_only_once_the_intruder_left(client, intruder, timer, pub, topic, procs):
    """~/engage of the local site: refused (naming the intruder and the topic) while the
    intruder publishes on ``topic``; once it left the graph the site stays held until an
    engage, which then re-couples."""
    res = engage(client, 'local')
    assert not res.success and '/intruder' in res.message and topic in res.message
    intruder.destroy_timer(timer)
    intruder.destroy_publisher(pub)
    client.wait_for(lambda: len(client.node.get_publishers_info_by_topic(topic)) == 1,
                    60, 'the intruder to leave the graph')
    client.spin_for(0.5)
    assert not coupled(client, 'local')            # still held: no engage yet
    res = engage(client, 'local')
    assert res.success, res.message
    client.wait_for(lambda: coupled(client, 'local'), 60, 'coupling again after ~/engage', procs)


@contextlib.contextmanager
def coupled_pair_and_intruder(domain, client, tmp_path):
    """Both controllers coupled, and a third node (``intruder``) in the client's executor:
    (local, remote, procs, intruder); on exit the intruder is destroyed and both controllers
    must stop cleanly."""
    local = controller(domain, tmp_path, 'local')
    remote = controller(domain, tmp_path, 'remote')
    procs = (local, remote)
    intruder = Node('intruder', context=client.context)
    client.executor.add_node(intruder)
    try:
        for site in ('local', 'remote'):
            client.subscribe(Float64MultiArray, f'/{site}/controller/energy')
        client.wait_for(lambda: coupled(client, 'local') and coupled(client, 'remote'), 300,
                        'both sites coupled', procs)
        yield local, remote, procs, intruder
    finally:
        intruder.destroy_node()
        assert local.stop() == 0, local.output()
        assert remote.stop() == 0, remote.output()


def test_an_intruder_on_the_peer_topic_decouples_is_named_and_only_engage_recouples(
        domain, client, tmp_path):
    with coupled_pair_and_intruder(domain, client, tmp_path) as (local, remote, procs, intruder):
        for site in ('local', 'remote'):
            client.subscribe(PoseStamped, f'/{site}/pose', QOS_LATEST)
        client.subscribe(PoseStamped, '/local/controller/pose_error', keep=True, arrival=True)
        wait_held(client, '/local/controller/pose_error', pose_error_within(2e-3, np.radians(1.0)),
                  300, 'every pose error over 2 s within 2 mm and 1 deg', procs)
        assert coupled(client, 'local') and coupled(client, 'remote')
        client.wait_for(lambda: '/local/pose' in client.latest and '/remote/pose' in client.latest,
                        60, 'both poses', procs)
        p_local0 = pose_of(client.latest['/local/pose'])
        # A third node publishes valid poses 30 mm off on /remote/pose at up to 1 kHz.
        pub = intruder.create_publisher(PoseStamped, '/remote/pose', QOS_LATEST)
        fake = PoseStamped()
        fake.header.frame_id = 'world'

        def publish_fake():
            real = client.latest['/remote/pose']
            fake.pose = real.pose
            fake.pose.position.x = real.pose.position.x + 0.03
            fake.header.stamp = stamp_now(intruder)
            pub.publish(fake)
        timer = intruder.create_timer(0.001, publish_fake)
        t0 = time.monotonic()
        client.wait_for(lambda: not coupled(client, 'local'), 60, 'the local site to decouple', procs)
        t_decouple = time.monotonic() - t0
        moved = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:                  # the intruder keeps publishing
            client.executor.spin_once(timeout_sec=0.005)
            moved.append(np.linalg.norm(pose_of(client.latest['/local/pose']) - p_local0))
        # both paths: the pin refuses the intruder's poses (counted) and the graph check sees
        # two publishers on the topic and names them (whichever held the coupling first)
        def both():
            d = client.diag.get('local/controller', {})
            return (int(d.get('refused_publisher', 0)) > 0
                    and '2 publishers on /remote/pose' in d.get('intruder', ''))
        client.wait_for(both, 60, 'the pin refusing intruder poses and the graph check naming 2 '
                        'publishers, on /diagnostics', procs)
        diag = client.diag['local/controller']
        print(f'\nintruder: decoupled after {t_decouple * 1e3:.0f} ms, the local arm moved at most '
              f'{max(moved) * 1e3:.2f} mm, {diag["refused_publisher"]} intruder poses refused')
        assert diag['held'] != 'no' and '/intruder' in diag['intruder']
        assert '/intruder' in diag['peer_publishers']
        assert max(moved) < 0.005                      # not dragged the 30 mm
        client.wait_for(lambda: '/intruder' in local.output() and 'decoupling' in local.output(),
                        30, 'the decoupling, naming the intruder, in the log', procs)
        # the servo side's refusal line names the sender by the graph check's view
        client.wait_for(lambda: 'peer pose refused (publisher): from /intruder (gid ' in local.output()
                        and ', pinned /remote/controller_servo (gid ' in local.output(),
                        30, 'a refusal line naming the intruder and the pinned peer', procs)
        engage_only_once_the_intruder_left(client, intruder, timer, pub, '/remote/pose', procs)
        client.wait_for(lambda: 'coupled again' in local.output(), 30, 'the INFO line', procs)


def test_an_intruder_on_the_peer_link_topic_decouples_is_named_and_only_engage_recouples(
        domain, client, tmp_path):
    """Link packets carry the echo of the round trip the guard predicts with and, in 'pspm',
    the tank's energy: their sender is pinned as the poses' is."""
    from std_msgs.msg import MultiArrayDimension
    from pd_teleop.link import LinkPacket
    with coupled_pair_and_intruder(domain, client, tmp_path) as (local, remote, procs, intruder):
        # a third node sends well-formed link packets with the remote's label: a fake echo
        # (a round trip of 0) and 1 J of tank energy a packet
        pub = intruder.create_publisher(Float64MultiArray, '/remote/link', QOS_LATEST)
        fake = Float64MultiArray()
        fake.layout.dim = [MultiArrayDimension(label='remote:' + ','.join(LinkPacket.FIELDS),
                                               size=5, stride=5)]
        sent = [0]

        def publish_fake():
            sent[0] += 1
            fake.data = LinkPacket(7.0, time.monotonic(), float('nan'), 0.0, float(sent[0])).as_list()
            pub.publish(fake)
        timer = intruder.create_timer(0.005, publish_fake)
        client.wait_for(lambda: not coupled(client, 'local'), 60, 'the local site to decouple', procs)
        client.wait_for(lambda: 'local/controller' in client.diag
                        and '/intruder' in client.diag['local/controller']['intruder'], 60,
                        'the link intruder named on /diagnostics', procs)
        diag = client.diag['local/controller']
        print(f'\nlink intruder: {diag["refused_link_publisher"]} packets refused; held: {diag["held"]}')
        assert diag['held'] != 'no' and '/remote/link' in diag['intruder']
        assert int(diag['refused_link_publisher']) > 0        # the core's pin drops them too
        assert '/intruder' in diag['link_publishers']
        # the pinned sender named once the controller's own graph has it (the servo process
        # discovered it first: a loaded machine delays the controller's endpoint discovery)
        client.wait_for(lambda: client.diag['local/controller']['pinned_link_publisher'].startswith(
            '/remote/controller_servo'), 60, 'the pinned link publisher named', procs)
        engage_only_once_the_intruder_left(client, intruder, timer, pub, '/remote/link', procs)


def test_implausible_poses_of_the_pinned_peer_are_refused_by_cause_and_never_poison_it(
        domain, client, tmp_path):
    """x = 1e6 m, a wrong frame, a non-unit quaternion, stamps 10 s ahead (50 Hz each), mixed
    into a genuine 10 mm offset stream at 200 Hz from the same publisher: over 3 s every
    ~/energy row coupled with W of the 10 mm offset (never the 1e6 m), every effort of
    gravity and a 10 mm pull only, each kind refused by its cause, the genuine poses never."""
    local = controller(domain, tmp_path, 'local', 'engage_ramp:=0.0')
    try:
        client.subscribe(Float64MultiArray, '/local/controller/energy', keep=True, qos=1000)
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.subscribe(JointState, '/local/controller/joint_state', keep=True, qos=1000)
        client.wait_for(lambda: '/local/pose' in client.latest, 40, 'the local pose', (local,))
        own = client.latest['/local/pose']
        pub = client.node.create_publisher(PoseStamped, '/remote/pose', QOS_LATEST)
        genuine = PoseStamped()
        genuine.header.frame_id = 'world'
        genuine.pose = own.pose
        genuine.pose.position.x += 0.01
        n = [0]

        def publish():
            n[0] += 1
            genuine.header.stamp = stamp_now(client.node)
            pub.publish(genuine)
            if n[0] % 4:
                return
            bad = copy.deepcopy(genuine)
            kind = (n[0] // 4) % 4
            if kind == 0:
                bad.pose.position.x = 1e6
            elif kind == 1:
                bad.header.frame_id = 'map'
            elif kind == 2:
                bad.pose.orientation.w *= 1.5
            else:
                bad.header.stamp.sec += 10
            pub.publish(bad)
        client.node.create_timer(0.005, publish)
        client.wait_for(lambda: coupled(client, 'local'), 60, 'coupling to the genuine poses', (local,))
        client.history.pop('/local/controller/joint_state', None)
        client.history.pop('/local/controller/energy', None)
        client.spin_for(3.0)
        rows = np.array([m.data for m in client.history['/local/controller/energy']])
        client.wait_for(lambda: int(client.diag.get('local/controller', {}).get('refused_future', 0)) > 20,
                        60, 'refusals on /diagnostics', (local,))
        d = client.diag['local/controller']
        counts = {c: int(d[f'refused_{c}']) for c in ('reach', 'frame', 'not_unit', 'future',
                                                      'reordered', 'speed', 'publisher')}
        print(f'\nimplausible poses refused by cause: {counts}')
        for cause in ('reach', 'frame', 'not_unit', 'future'):
            assert counts[cause] > 20, counts
        assert counts['reordered'] == 0 and counts['speed'] == 0, counts   # genuine never refused
        assert len(rows) >= 100 and np.all(rows[:, COUPLED] == 1.0), rows[:, COUPLED].min()
        print(f'largest W over 3 s: {rows[:, W].max():.2e} J')
        # W of a 12 mm offset at the site's stiffness, 1/2 k_p |p~|^2: the 10 mm offset, not 1e6 m
        bound = 0.5 * SHIPPED_GAINS['local']['k_p'] * 0.012 ** 2
        assert np.all(rows[:, W] < bound), (rows[:, W].max(), bound)
        effort = np.array([m.effort for m in client.history['/local/controller/joint_state']])
        # gravity and a 10 mm pull only: no joint near its torque limit (the URDF's effort
        # limits, tau_max's default), where a pull toward x = 1e6 m would hold them all
        from pd_teleop.defaults import URDF
        from pd_teleop.kinematics import ArmKinematics
        from pd_teleop.resources import data_path
        limit = ArmKinematics(data_path('urdf', URDF['local'])).effort_limit
        share = np.abs(effort) / limit
        print(f'largest |effort| over 3 s: {np.abs(effort).max():.3f} N m, '
              f'{share.max():.0%} of its joint\'s limit')
        assert len(effort) >= 100 and share.max() < 0.8, share.max(axis=0)
        client.wait_for(lambda: 'peer pose refused' in local.output(), 30,
                        'the refusals in the log', (local,))
    finally:
        assert local.stop() == 0, local.output()


def test_a_stalled_site_decouples_and_recouples_through_the_ramp(domain, client, tmp_path):
    """SIGSTOP the remote 2 s while the simulated human moves the local arm, then SIGCONT.

    The figure: the largest per-sample change of the remote's torque command over coupled
    samples (re-coupling included), from its /diagnostics (``torque_step_max_last_s``, the
    largest over each second). Before this rule: 0.04 -> 0.46 N m within 10 ms."""
    local = controller(domain, tmp_path, 'local', 'human:=true', 'human_duration:=60.0')
    remote = controller(domain, tmp_path, 'remote')
    procs = (local, remote)
    steps, last_diag, stalled = [], {}, []

    def remote_diag():
        d = client.diag.pop('remote/controller', None)
        if d is not None:
            steps.append(float(d['torque_step_max_last_s']))
            last_diag.update(d)
        return d
    try:
        for site in ('local', 'remote'):
            client.subscribe(Float64MultiArray, f'/{site}/controller/energy')
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.wait_for(lambda: coupled(client, 'local') and coupled(client, 'remote'), 300,
                        'both sites coupled', procs)
        client.wait_for(lambda: remote_diag() is not None and len(steps) >= 2, 60,
                        'two remote diagnostics while coupled', procs)
        before = max(steps)
        p0 = pose_of(client.latest['/local/pose'])
        # the whole site stalls: the controller and its real-time process (stopping the
        # controller alone leaves the real-time side running, coupled)
        stalled = [remote.proc.pid, int(last_diag['realtime_process'].split()[1])]
        for pid in stalled:
            os.kill(pid, signal.SIGSTOP)
        client.spin_for(2.0)
        moved = np.linalg.norm(pose_of(client.latest['/local/pose']) - p0)
        steps.clear()
        for pid in reversed(stalled):
            os.kill(pid, signal.SIGCONT)
        client.wait_for(lambda: remote_diag() is not None and len(steps) >= 3, 60,
                        'three remote diagnostics after SIGCONT', procs)
        after = max(steps)
        out = remote.output()
        print(f'\nstall: the local arm moved {moved * 1e3:.0f} mm during the 2 s stop; largest '
              f'per-sample torque change of the remote: {before:.4f} N m while coupled before, '
              f'{after:.4f} N m in the 3 s after SIGCONT')
        assert 'own servo loop stalled' in out, out[-3000:]
        client.wait_for(lambda: coupled(client, 'remote'), 60, 'the remote coupled again', procs)
        client.wait_for(lambda: 'coupled again' in remote.output(), 30,   # the next query's events
                        "'coupled again' in the log", procs)
        assert moved > 0.01                      # the error did grow during the stall
        assert after < 0.2, (before, after)      # the re-coupling step: 0.42 N m
    finally:
        for pid in reversed(stalled):
            os.kill(pid, signal.SIGCONT)
        assert local.stop() == 0, local.output()
        assert remote.stop() == 0, remote.output()


def joint_state(q):
    return JointState(name=NAMES, position=[float(v) for v in q])


def test_diagnostics_survive_a_flapping_device_and_the_logs_are_throttled(domain, client, tmp_path):
    """device:=topic with joint states that come for 0.3 s and stop for 0.3 s, for 6 s: the
    diagnostics keep coming (they read the shared state once), each loss is counted."""
    local = controller(domain, tmp_path, 'local', 'device:=topic', 'enabled:=false')
    try:
        pub = client.node.create_publisher(JointState, '/local/joint_states', QOS_LATEST)
        q = [0.0, 0.0, 0.0, 0.0, 0.1, 0.0]
        levels, n_diag = set(), 0
        client.wait_for(lambda: 'waiting for the device' in local.output(), 40, 'the controller',
                        (local,))

        def reading():                # the servo side's subscription matched (discovery)
            pub.publish(joint_state(q))
            d = client.diag.get('local/controller')
            return d is not None and not d['_message'].startswith('device')
        client.wait_for(reading, 60, 'the device reading', (local,))
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            phase = (time.monotonic() % 0.6) < 0.3
            if phase:
                pub.publish(joint_state(q))
            client.executor.spin_once(timeout_sec=0.001)
            d = client.diag.pop('local/controller', None)
            if d is not None:
                n_diag += 1
                last = d
                levels.add(ord(d['_level']) if isinstance(d['_level'], bytes) else d['_level'])
            assert local.proc.poll() is None, local.output()
        d = last
        out = local.output()
        losses = int(d['device_losses'])
        lost_lines = out.count('device lost')
        print(f'\nflapping: {losses} losses in 6 s, {lost_lines} "device lost" log lines, '
              f'{n_diag} diagnostics, levels seen {sorted(levels)}')
        assert losses >= 4 and 'Traceback' not in out
        assert n_diag >= 3
        assert lost_lines <= 8 and out.count('device reading again') <= 8   # throttled, 1 s
    finally:
        assert local.stop() == 0, local.output()



#: docs/safety.md: no non-zero effort command answers a joint state stamped later than this
#: after the signal (the next one or two 1 kHz servo samples)
SHUTDOWN_BOUND_NS = 2_000_000


def shutdown_once(client, domain, tmp_path, sig, name):
    """One coupled controller (device:=topic, the test its driver and peer) stopped by ``sig``.

    Returns (the effort commands [(arrival [s, monotonic], stamp - signal [ns], non-zero)] in
    the order published, the stamps of the joint states published after the signal [ns from
    it], the signal's monotonic time)."""
    local = controller(domain, tmp_path, 'local', 'device:=topic', 'engage_ramp:=0.0', name=name)
    key = '/local/effort_command'
    timers = []
    try:
        client.history.pop(key, None)
        states = client.node.create_publisher(JointState, '/local/joint_states', QOS_LATEST)
        peer_pub = client.node.create_publisher(PoseStamped, '/remote/pose', QOS_LATEST)
        q = [0.0, 0.0, 0.0, 0.0, 0.1, 0.0]

        def publish_state():
            m = joint_state(q)
            m.header.stamp = stamp_now(client.node)
            states.publish(m)
            return Time.from_msg(m.header.stamp).nanoseconds

        def publish_peer():
            own = client.latest.get('/local/pose')
            if own is not None:
                peer = PoseStamped()
                peer.header.frame_id = 'world'
                peer.header.stamp = stamp_now(client.node)
                peer.pose = own.pose
                peer.pose.position.x += 0.01
                peer_pub.publish(peer)
        timers += [client.node.create_timer(0.002, publish_state),
                   client.node.create_timer(0.005, publish_peer)]
        client.wait_for(lambda: coupled(client, 'local'), 120, 'the coupling', (local,))
        client.spin_for(0.5)
        # from the signal on, joint states as fast as the test can publish them (not the
        # timer): a coupling torque after the bound would answer one of them
        client.node.destroy_timer(timers.pop(0))
        publish_state()
        t_signal_ns = client.node.get_clock().now().nanoseconds      # the stamps' clock
        t_signal = time.monotonic()
        local.proc.send_signal(sig)
        published = []
        end = time.monotonic() + 60                                  # a hang guard
        while local.proc.poll() is None and time.monotonic() < end:
            published.append(publish_state() - t_signal_ns)
            client.executor.spin_once(timeout_sec=0.0005)
        client.spin_for(0.5)
        assert local.proc.returncode == 0, local.output()
        cmds = [(t, Time.from_msg(m.header.stamp).nanoseconds - t_signal_ns, bool(np.any(m.effort)))
                for t, m in client.history.get(key, [])]
        return cmds, published, t_signal
    finally:
        for t in timers:
            client.node.destroy_timer(t)
        local.stop()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_shutdown_stops_the_coupling_within_two_servo_periods(domain, client, tmp_path, sig):
    """device:=topic: the test is the driver (joint states stamped with its clock, 500 Hz) and
    the peer (a pose 10 mm off); from the signal on it publishes joint states as fast as it
    can. An effort command's stamp is that of the joint state it answers, so the stamps say
    what the signal stopped: no non-zero command answers a joint state stamped more than 2 ms
    after the signal (docs/safety.md); zero ones end the stream, the first answering the
    newest state. The signal reaches the controller, not its real-time process: the
    controller tells it. Arrival over DDS has a loose bound of its own (a hang guard).

    The bound is observed only if the test did send states stamped 2-10 ms after the signal;
    a run in which a starved test process sent none is done again (at most three times),
    its commands still checked against the bound."""
    client.subscribe(JointState, '/local/effort_command', QOS_EVERY, keep=True, arrival=True)
    client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
    client.subscribe(Float64MultiArray, '/local/controller/energy')
    for attempt in range(1, 4):
        cmds, published, t_signal = shutdown_once(client, domain, tmp_path, sig,
                                                  f'shutdown_{sig.name}_{attempt}')
        # in the order published (one publisher, in order); a zero command can also be an
        # older one (a joint-state gap on a loaded machine reads as a lost device), so the
        # shutdown's zero-torque sequence is the run of zero commands that ends the stream
        assert any(c[2] and c[1] < 0 for c in cmds), 'no coupling torque before the signal'
        tail = next((i for i, c in enumerate(reversed(cmds)) if c[2]), len(cmds))
        assert tail >= 1, 'the stream did not end with a zero effort command'
        final_zero = cmds[len(cmds) - tail]
        nonzero = [c[1] for c in cmds if c[2]]
        late = [ns for ns in nonzero if ns > SHUTDOWN_BOUND_NS]
        observed = any(SHUTDOWN_BOUND_NS < ns <= 5 * SHUTDOWN_BOUND_NS for ns in published)
        print(f'\n{sig.name} (run {attempt}): the last non-zero effort command answers a joint '
              f'state stamped {nonzero[-1] * 1e-6:+.2f} ms from the signal (bound +2 ms); '
              f'{tail} zero ones end the stream, the first stamped {final_zero[1] * 1e-6:+.2f} '
              f'ms, arrived {(final_zero[0] - t_signal) * 1e3:.1f} ms after the signal'
              + ('' if observed else '; no state sent 2-10 ms after the signal: again'))
        assert not late, [f'{ns * 1e-6:.2f} ms' for ns in late]      # the documented bound
        assert final_zero[1] >= nonzero[-1]           # it answers the newest state, no older
        assert cmds[-1][0] - t_signal < 10.0                       # over DDS: a loose bound
        if observed:
            return
    raise AssertionError('in three runs the test sent no joint state stamped 2-10 ms after the '
                         f'signal (a starved test process): {[round(ns * 1e-6, 2) for ns in published[:10]]} ms')


def test_joint_states_from_another_node_after_the_driver_died_are_refused_until_engage(
        domain, client, tmp_path):
    local = controller(domain, tmp_path, 'local', 'device:=topic', 'enabled:=false')
    fake = Node('fake_driver', context=client.context)
    client.executor.add_node(fake)
    try:
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        driver = client.node.create_publisher(JointState, '/local/joint_states', QOS_LATEST)
        q = [0.0, 0.0, 0.0, 0.0, 0.1, 0.0]
        timer = client.node.create_timer(0.002, lambda: driver.publish(joint_state(q)))
        client.wait_for(lambda: '/local/pose' in client.latest, 40, 'the pose from the driver',
                        (local,))
        client.node.destroy_timer(timer)              # the driver dies
        client.node.destroy_publisher(driver)
        pub = fake.create_publisher(JointState, '/local/joint_states', QOS_LATEST)
        fake.create_timer(0.002, lambda: pub.publish(joint_state(q)))
        client.wait_for(lambda: 'device lost' in local.output(), 60, 'the device lost', (local,))
        client.wait_for(lambda: int(client.diag.get('local/controller', {}).get(
            'rejected_joint_states_publisher', 0)) > 100, 60, 'refused joint states', (local,))
        client.latest.pop('/local/pose')
        client.spin_for(1.0)
        assert '/local/pose' not in client.latest      # the fake states drive nothing
        d = client.diag['local/controller']
        print(f"\nfake joint states: {d['rejected_joint_states_publisher']} refused; device "
              f"{d['_message']}")
        assert 'unpinned' in d['_message']
        client.wait_for(lambda: 'from /fake_driver' in local.output(), 30,
                        'the refused driver named in the log', (local,))
        assert engage(client, 'local').success        # the operator accepts the new driver
        client.wait_for(lambda: '/local/pose' in client.latest, 60, 'the pose again', (local,))
    finally:
        fake.destroy_node()
        assert local.stop() == 0, local.output()


def test_sim_device_takes_effort_commands_from_one_publisher(domain, client, tmp_path):
    from ros_helpers import sim_device
    sim = sim_device(domain, tmp_path, 'local')
    other = Node('intruder', context=client.context)
    client.executor.add_node(other)
    try:
        client.subscribe(JointState, '/local/joint_states', QOS_LATEST)
        client.wait_for(lambda: '/local/joint_states' in client.latest, 40, 'the joint states',
                        (sim,))
        mine = client.node.create_publisher(JointState, '/local/effort_command', QOS_LATEST)
        cmd = JointState(name=NAMES, effort=[0.0] * 6)
        t1 = client.node.create_timer(0.005, lambda: mine.publish(cmd))
        client.spin_for(0.5)
        theirs = other.create_publisher(JointState, '/local/effort_command', QOS_LATEST)
        big = JointState(name=NAMES, effort=[1.0, 1.0, 1.0, 0.1, 0.1, 0.04])
        other.create_timer(0.005, lambda: theirs.publish(big))
        client.wait_for(lambda: 'effort command dropped: from /intruder' in sim.output(), 60,
                        'the intruder named', (sim,))
        client.node.destroy_timer(t1)                 # the pinned controller leaves
        client.node.destroy_publisher(mine)
        client.wait_for(lambda: 'now pinned: /intruder' in sim.output(), 60,
                        'the next sole publisher pinned', (sim,))
    finally:
        other.destroy_node()
        assert sim.stop() == 0, sim.output()
