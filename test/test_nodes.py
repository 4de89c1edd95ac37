"""The nodes with real rclpy over DDS: separate processes, parameter services, topic device."""
import math
import os
import signal
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter, parameter_dict_from_yaml_file, parameter_value_to_python
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool

from pd_teleop.defaults import SHIPPED_GAINS
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.site import ENERGY_COLUMNS as ENERGY_LABELS
from ros_helpers import (controller, diagnostics_of, held, pose_error_report, pose_error_within,
                         position_error, realtime_refusal, sim_device, wait_held, window,
                         without_realtime)

W = ENERGY_LABELS.index('W')
COUPLED = ENERGY_LABELS.index('coupled')


@pytest.fixture(scope='module')
def domain():
    return 1 + 2 * (os.getpid() % 50)          # odd ids in [1, 99]; test_recorder uses even


def energy(client, site='local'):
    """The newest ~/energy row of a site, or a row of NaN before the first one."""
    m = client.latest.get(f'/{site}/controller/energy')
    return list(m.data) if m is not None else [math.nan] * len(ENERGY_LABELS)


#: within 1 mm and 1 deg (a ~/pose_error message)
CONVERGED = pose_error_within(1e-3, math.radians(1.0))
#: a wait that only catches a hang (the runs on a loaded 2-core machine vary widely)
HANG = 300


def test_two_controller_processes_converge_over_dds_and_decouple_when_the_peer_is_lost(
        domain, client, tmp_path):
    """Engaged, the arms agree within 1 mm and 1 deg in every pose error over 2 s; the
    peer killed, the local site decouples, says so, and keeps publishing its pose."""
    local = controller(domain, tmp_path, 'local', 'enabled:=false')
    remote = controller(domain, tmp_path, 'remote', 'enabled:=false')
    try:
        client.subscribe(PoseStamped, '/local/controller/pose_error', keep=True, arrival=True)
        client.subscribe(Float64MultiArray, '/local/controller/energy')
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.wait_for(lambda: '/local/controller/pose_error' in client.latest, 40,
                        'the first pose error', (local, remote))
        first = position_error(client.latest['/local/controller/pose_error'])
        assert first > 0.05                      # the arms start about 0.12 m apart
        for site in ('local', 'remote'):
            engage = client.node.create_client(SetBool, f'/{site}/controller/engage')
            assert engage.wait_for_service(timeout_sec=10)
            assert client.call(lambda: engage.call_async(SetBool.Request(data=True))).success
        wait_held(client, '/local/controller/pose_error', CONVERGED, HANG,
                  'every pose error over 2 s within 1 mm and 1 deg', (local, remote))
        assert energy(client)[COUPLED] == 1.0
        remote.stop(signal.SIGKILL)              # the peer disappears without a word
        client.wait_for(lambda: energy(client)[COUPLED] == 0.0,
                        60, 'the local site to decouple', (local,))
        # the servo process's events reach the controller's log with its next query (10 Hz)
        client.wait_for(lambda: 'decoupled: peer pose' in local.output(), 30,
                        'the decoupling in the log', (local,))
        client.latest.pop('/local/pose', None)
        client.wait_for(lambda: '/local/pose' in client.latest, 30, 'the local pose', (local,))
    finally:
        assert local.stop() == 0, local.output()
        remote.stop()


def dump(client, node_name):
    """What ``ros2 param dump`` writes: {node: {ros__parameters: {name: value}}}."""
    pc = client.params(node_name)
    names = client.call(lambda: pc.list_parameters([], 0)).result.names
    values = client.call(lambda: pc.get_parameters(names)).values
    params = {n: parameter_value_to_python(v) for n, v in zip(names, values)}
    params = {n: (list(v) if not isinstance(v, (str, bool, int, float)) else v)
              for n, v in params.items()}
    return {node_name: {'ros__parameters': params}}


def set_param(client, pc, name, value):
    return client.call(lambda: pc.set_parameters([Parameter(name, value=value)])).results[0]


def test_parameters_live_refused_and_round_trip(domain, client, tmp_path):
    # One site, disengaged, its gains fixed (the rows), with a peer pose published by the test
    # 10 mm away.
    local = controller(domain, tmp_path, 'local', 'enabled:=false', 'gain_schedule:=false')
    try:
        client.subscribe(Float64MultiArray, '/local/controller/energy', keep=True, arrival=True)
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.subscribe(JointState, '/local/controller/joint_state', keep=True, arrival=True)
        client.wait_for(lambda: '/local/pose' in client.latest, 40, 'the local pose', (local,))
        own = client.latest['/local/pose']
        peer_pub = client.node.create_publisher(PoseStamped, '/remote/pose', QOS_LATEST)
        peer = PoseStamped()
        peer.header.frame_id = 'world'
        peer.pose.position.x = own.pose.position.x + 0.01
        peer.pose.position.y, peer.pose.position.z = own.pose.position.y, own.pose.position.z
        peer.pose.orientation = own.pose.orientation

        def publish_peer():
            peer.header.stamp = client.node.get_clock().now().to_msg()
            peer_pub.publish(peer)
        client.node.create_timer(0.005, publish_peer)
        client.wait_for(lambda: not math.isnan(energy(client)[W]),
                        60, 'W with the peer pose', (local,))
        k0 = SHIPPED_GAINS['local']['k_p']                           # the controller's default
        W1 = 0.5 * k0 * 0.01 ** 2                                    # 1/2 k_p |p~|^2
        client.wait_for(lambda: energy(client)[W] == pytest.approx(W1, rel=0.02), 60,
                        f'W = {W1} J', (local,))

        pc = client.params('/local/controller')
        # no peer: the guard cannot predict, so it refuses a raise (fails closed), saying why
        res = set_param(client, pc, 'k_p', 2 * k0)
        assert not res.successful and 'cannot be predicted: no peer model yet' in res.reason
        assert set_param(client, pc, 'guard_enabled', False).successful
        assert set_param(client, pc, 'k_p', 2 * k0).successful
        # k_p approaches 2 k0 with a 50 ms time constant: W doubles
        client.wait_for(lambda: energy(client)[W] == pytest.approx(2 * W1, rel=0.02), 60,
                        f'W = {2 * W1} J after k_p = {2 * k0}', (local,))

        for name, value, words in (('k_p', -1.0, 'out of range'), ('k_o', float('nan'), 'Parameter k_o'),
                                   ('d_p', 0.0, 'd_p must be > 0'),
                                   ('k', 10.0, "unknown parameter 'k' (did you mean 'k_p' or 'k_o'?)"),
                                   ('Lambda', [1.0, 2.0], '1 or 7 values'),
                                   ('Lambda', [1000.0] * 6 + [-1.0], '> 0'),
                                   ('tau_max', [100.0] * 6, '<='), ('peer_timeout', 0.0, 'out of range'),
                                   ('role', 'remote', 'read-only'), ('device', 'topic', 'read-only'),
                                   ('rate_hz', 500.0, 'read-only')):
            res = set_param(client, pc, name, value)
            assert not res.successful, (name, value)
            assert words in res.reason and name in res.reason, (name, value, res.reason)
        got = client.call(lambda: pc.get_parameters(['k_p', 'role', 'device'])).values
        assert [parameter_value_to_python(v) for v in got] == [2 * k0, 'local', 'mujoco']

        # A one-value Lambda is accepted; the dump/load round trip restores what was set.
        assert set_param(client, pc, 'Lambda', [500.0]).successful
        assert set_param(client, pc, 'd_o', 2.5).successful
        path = tmp_path / 'local_dump.yaml'
        path.write_text(yaml.safe_dump(dump(client, '/local/controller')))
        assert set_param(client, pc, 'k_p', 10.0).successful
        assert set_param(client, pc, 'Lambda', [800.0] * 7).successful
        loaded = parameter_dict_from_yaml_file(str(path))
        results = client.call(lambda: pc.set_parameters(list(loaded.values()))).results
        by_name = dict(zip(loaded, results))
        assert all(by_name[n].successful for n in ('k_p', 'd_o', 'Lambda', 'tau_max', 'enabled'))
        assert not by_name['role'].successful and not by_name['device'].successful
        got = client.call(lambda: pc.get_parameters(['k_p', 'd_o', 'Lambda'])).values
        assert [parameter_value_to_python(v) for v in got][:2] == [2 * k0, 2.5]
        assert list(parameter_value_to_python(got[2])) == [500.0]

        # Torque limits act live: the gimbal pitch's gravity torque (about 0.09 N m) is above
        # the new 0.05 N m before the change; after it, from the first compliant joint state
        # on, every one over 2 s is within the new limits, the pitch held at its limit.
        small = np.array([0.3, 0.3, 0.3, 0.05, 0.05, 0.02])
        key = '/local/controller/joint_state'

        def compliant(m):
            return bool(np.all(np.abs(m.effort) <= small + 1e-9))
        before, _ = window(client, key, 1.0)
        assert before and not compliant(before[-1]), before[-1:] and before[-1].effort
        assert set_param(client, pc, 'tau_max', small.tolist()).successful
        client.wait_for(lambda: any(compliant(m) for m in window(client, key, 0.5)[0]), HANG,
                        'a joint state within the new limits', (local,))
        t1 = next(t for t, m in client.history[key] if compliant(m) and t > time.monotonic() - 1.0)
        client.wait_for(lambda: time.monotonic() > t1 + 2.0, 60, '2 s of joint states', (local,))
        after = [m for t, m in client.history[key] if t >= t1]
        assert len(after) >= 40 and all(compliant(m) for m in after), [
            list(m.effort) for m in after if not compliant(m)][:3]
        assert any(abs(abs(m.effort[4]) - 0.05) < 1e-9 for m in after)   # the limit binds
        assert set_param(client, pc, 'tau_max', [1.72, 1.44, 1.44, 0.188, 0.188, 0.048]).successful
        engage = client.node.create_client(SetBool, '/local/controller/engage')
        assert engage.wait_for_service(timeout_sec=10)
        res = client.call(lambda: engage.call_async(SetBool.Request(data=True)))
        assert res.success, res.message
        wait_held(client, '/local/controller/energy', lambda m: m.data[W] < 0.05 * W1, HANG,
                  'every W over 2 s below 5 % of the 10 mm offset (the arm on the peer pose)',
                  (local,))
    finally:
        assert local.stop() == 0, local.output()


def test_topic_device_with_a_separate_sim_device_node(domain, client, tmp_path):
    procs = [sim_device(domain, tmp_path, 'local'),
             controller(domain, tmp_path, 'local', 'device:=topic'),
             controller(domain, tmp_path, 'remote')]
    try:
        client.subscribe(PoseStamped, '/local/controller/pose_error', keep=True, arrival=True)
        client.subscribe(JointState, '/local/effort_command', QOS_LATEST)
        client.subscribe(DiagnosticArray, '/diagnostics', keep=True)

        def newest(node):
            found = [d for d in (diagnostics_of(m, node) for m in client.history.get('/diagnostics', []))
                     if d is not None]
            return found[-1] if found else None
        # every pose error of the last 2 s within 4 mm and 1 deg: the Coulomb friction's
        # dead band of the shipped gains (0.04 N / 10 N/m, docs/stability.md; on an
        # overloaded machine the last millimetres below it took over 90 s in 2 of about 25
        # runs, the driver at 800 Hz), and no gimbal chatter
        key = '/local/controller/pose_error'
        settled = pose_error_within(4e-3, math.radians(1.0))
        try:
            client.wait_for(lambda: held(client, key, settled), HANG,
                            'the arms to agree within 4 mm and 1 deg for 2 s', procs)
        except AssertionError as exc:
            raise AssertionError(f'{exc}\n{pose_error_report(client, key)}\nsim_device: '
                                 f"{newest('/local/sim_device')}\ncontroller: "
                                 f"{newest('/local/controller')}") from None
        # the driver counts, per sample, how old the reading behind its torque is; with the
        # DDS reception threads raised most samples are driven at most a sample late (the
        # shipped gains' limit), against about a tenth at normal scheduling (docs/stability.md)
        def counts():
            lags = newest('/local/sim_device')
            return [0] if lags is None else [int(lags[k]) for k in (
                'loop_lag_0', 'loop_lag_1', 'loop_lag_2', 'loop_lag_3_or_more')]
        client.wait_for(lambda: sum(counts()) > 1000 and newest('/local/controller') is not None,
                        60, 'a thousand samples counted by the driver')
        c = counts()
        assert sum(c[:2]) > 0.5 * sum(c), newest('/local/sim_device')
        tau = np.array(client.latest['/local/effort_command'].effort)
        assert np.abs(tau).max() > 0.01            # gravity compensation at least
        assert procs[1].stop() == 0, procs[1].output()   # the controller stops: zero torque
        client.wait_for(lambda: np.all(np.array(client.latest['/local/effort_command'].effort) == 0.0),
                        30, 'a zero effort command')
    finally:
        for p in procs:
            p.stop()


def reception_threads(pid):
    """{thread name: (policy, real-time priority)} of the Fast DDS reception threads of process
    ``pid``, from /proc (policy 0 SCHED_OTHER, 1 SCHED_FIFO; fields 41 and 40 of proc(5))."""
    from pd_teleop.ros.startup import fastdds_reception
    out = {}
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            with open(f'/proc/{pid}/task/{tid}/comm') as f:
                name = f.read().strip()
            with open(f'/proc/{pid}/task/{tid}/stat') as f:
                fields = f.read().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if fastdds_reception(name):
            out[f'{name} ({tid})'] = (int(fields[38]), int(fields[37]))
    return out


def dds_scheduling_of_a_controller(client, domain, tmp_path, name, prefix=()):
    """Start a disengaged controller (under ``prefix``); (its servo process's dds_scheduling as
    /diagnostics reports it, that process's reception threads from /proc, its log)."""
    local = controller(domain, tmp_path, 'local', 'enabled:=false', name=name, prefix=prefix)
    try:
        client.wait_for(lambda: 'realtime_process' in client.diag.get('local/controller', {}),
                        HANG, 'the diagnostics of the controller', (local,))
        d = client.diag['local/controller']
        pid = int(d['realtime_process'].split()[1])
        return d['dds_scheduling'], reception_threads(pid), local.output()
    finally:
        assert local.stop() == 0, local.output()


def test_with_real_time_permission_the_dds_reception_threads_run_at_sched_fifo_60(
        domain, client, tmp_path):
    """dds_priority 60 (the default): the servo process reports SCHED_FIFO 60 for its DDS
    reception threads, and /proc shows every one of them at SCHED_FIFO 60."""
    refusal = realtime_refusal(60)
    if refusal is not None:
        pytest.skip(f'SCHED_FIFO needs root or CAP_SYS_NICE: {refusal}')
    text, threads, _ = dds_scheduling_of_a_controller(client, domain, tmp_path, 'fifo')
    assert text.startswith('SCHED_FIFO 60 ('), text
    assert threads and set(threads.values()) == {(1, 60)}, threads


def test_without_real_time_permission_the_dds_reception_threads_stay_normal_saying_why(
        domain, client, tmp_path):
    """The controller without CAP_SYS_NICE (setpriv, when this process has it): the servo
    process reports SCHED_OTHER with the kernel's refusal, and /proc shows every reception
    thread at normal scheduling."""
    prefix, why = without_realtime()
    if prefix is None:
        pytest.skip(f'no process without real-time permission can be started: {why}')
    text, threads, out = dds_scheduling_of_a_controller(client, domain, tmp_path, 'no_fifo',
                                                        prefix=prefix)
    assert text.startswith('SCHED_OTHER (SCHED_FIFO 60 refused: [Errno 1] Operation not '
                           'permitted'), text
    assert threads and set(threads.values()) == {(0, 0)}, threads
    assert 'SCHED_FIFO 60 refused' in out, out[-3000:]


def test_bad_start_up_parameters_are_refused_with_a_reason(domain, tmp_path):
    for params, words in ((('k_p:=-2.0',), 'k_p out of range'),
                          (('Lambda:=[1.0, 2.0]',), '7 values'), (('urdf:=nope.urdf',), 'nope.urdf'),
                          (('k_o:=20',), 'k_o'), (('rate_hz:=300.0',), 'not a multiple of physics_dt'),
                          (('model:=nope.xml',), 'nope.xml'),
                          (('rate_hz:=2000.0', 'servo_spin_us:=600.0'),
                           'servo_spin_us 600 µs must be below the servo period'),
                          (('Lambda:=[true, true, true, true, true, true, true]',), 'Lambda')):
        p = controller(domain, tmp_path, 'local', *params, name='bad')
        p.proc.wait(60)
        out = p.output()
        assert p.proc.returncode == 2, out
        assert words in out and 'Traceback' not in out, out
        p.stop()


def test_start_up_errors_are_one_line_naming_the_value(domain, tmp_path):
    """Params file missing or not YAML, a misspelt parameter, an integer Lambda, no namespace."""
    from ros_helpers import NodeProcess
    bad = tmp_path / 'bad.yaml'
    bad.write_text('controller: [ros__parameters\n')
    cases = (
        (['-r', '__ns:=/local', '--params-file', 'config/nowhere.yaml'], 'params file config/nowhere.yaml not found'),
        (['-r', '__ns:=/local', '--params-file', str(bad)], 'is not YAML'),
        (['-r', '__ns:=/local', '-p', 'kp:=3.0'], "unknown parameter 'kp' (did you mean 'k_p'?)"),
        (['-r', '__ns:=/local', '-p', 'Lambda:=[1000, 1000, 1000, 1000, 1000, 1000, 1000]'],
         'write 1000.0, not 1000'),
        ([], "the namespace '/' is not /local or /remote"),
    )
    for args, words in cases:
        p = NodeProcess('pd_teleop.nodes.controller', domain, tmp_path, 'bad', args)
        p.proc.wait(60)
        out = p.output()
        p.stop()
        assert p.proc.returncode == 2, out
        assert words in out and 'Traceback' not in out and 'np.' not in out, out
        assert len([line for line in out.splitlines() if line.startswith('error:')]) == 1, out


def test_a_wrench_topic_pushes_the_simulated_arm_and_bad_wrenches_are_ignored(domain, client, tmp_path):
    from geometry_msgs.msg import WrenchStamped
    local = controller(domain, tmp_path, 'local', 'enabled:=false')
    try:
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.wait_for(lambda: '/local/pose' in client.latest, 40, 'the local pose', (local,))
        z0 = client.latest['/local/pose'].pose.position.z
        pub = client.node.create_publisher(WrenchStamped, '/local/human_wrench', QOS_LATEST)
        client.wait_for(lambda: pub.get_subscription_count() > 0, 10, 'the wrench subscriber')
        w = WrenchStamped()
        w.wrench.force.z = float('nan')
        for _ in range(20):
            pub.publish(w)
            client.spin_for(0.01)
        assert abs(client.latest['/local/pose'].pose.position.z - z0) < 1e-4
        w.wrench.force.z = 1.0                              # 1 N up at the end-effector
        for _ in range(50):
            pub.publish(w)
            client.spin_for(0.01)
        assert client.latest['/local/pose'].pose.position.z - z0 > 2e-3
        assert 'human wrench ignored: non-finite' in local.output()
    finally:
        assert local.stop() == 0, local.output()


def test_topic_device_refuses_bad_joint_states(domain, client, tmp_path):
    local = controller(domain, tmp_path, 'local', 'device:=topic', 'enabled:=false')
    try:
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.subscribe(JointState, '/local/effort_command', QOS_LATEST)
        pub = client.node.create_publisher(JointState, '/local/joint_states', QOS_LATEST)
        names = ['waist', 'shoulder', 'elbow', 'gimbal_yaw', 'gimbal_pitch', 'gimbal_roll']
        bad = [JointState(name=names[:5], position=[0.0] * 5),
               JointState(name=names, position=[0.0] * 5 + [float('nan')]),
               JointState(name=names, position=[0.0] * 4)]
        client.wait_for(lambda: 'waiting for the device' in local.output(), 40, 'the controller')
        why = ("joints ['gimbal_roll'] missing", 'non-finite position', '6 names but 4 position values')
        for m, text in zip(bad, why):                       # warnings are throttled to 1 s
            def refused(m=m, text=text):
                pub.publish(m)
                return text in local.output()
            client.wait_for(refused, 20, f'the warning {text!r}')
        assert '/local/pose' not in client.latest          # no valid reading, no pose
        good = JointState(name=list(reversed(names)), position=[0.0, 0, 0, 0, 0.1, 0.0])

        def torque_from_good_state():
            pub.publish(good)
            m = client.latest.get('/local/effort_command')
            return '/local/pose' in client.latest and m is not None and np.abs(m.effort).max() > 0.01
        client.wait_for(torque_from_good_state, 10, 'gravity torque from a valid joint state', (local,))
    finally:
        assert local.stop() == 0, local.output()


def test_controller_and_driver_on_the_libhd_test_double(domain, client, tmp_path, libhd):
    """device:=phantom in the controller, and phantom_device + device:=topic, on the double."""
    from ros_helpers import NodeProcess
    local = controller(domain, tmp_path, 'local', 'device:=phantom', f'hd_library:={libhd}',
                       'enabled:=false', 'device_name:=left')
    try:
        client.subscribe(PoseStamped, '/local/pose', QOS_LATEST)
        client.subscribe(DiagnosticArray, '/diagnostics')
        def diag():
            m = client.latest.get('/diagnostics')
            return {kv.key: kv.value for kv in m.status[0].values} if m else {}
        client.wait_for(lambda: '/local/pose' in client.latest
                        and int(diag().get('periods', 0)) > 1500, 40,
                        'the pose and a second diagnostics from the HD scheduler', (local,))
        values = diag()
        # the double's arm has no gravity: compensating it moves the arm far from its start
        from pd_teleop.kinematics import ArmKinematics
        from pd_teleop.phantom_model import device_to_urdf
        from pd_teleop_sim.models import LOCAL_URDF, urdf_path
        p0, _ = ArmKinematics(urdf_path(LOCAL_URDF)).pose(device_to_urdf([0, 0.1, 0.3, 0, 0, 0]))
        p = client.latest['/local/pose'].pose.position
        assert np.linalg.norm([p.x - p0[0], p.y - p0[1], p.z - p0[2]]) > 0.01
        assert values['scheduling'].startswith('HD scheduler')
        assert float(values['hd_transform_mismatch_mm']) < 0.01    # the double's FK = the URDF's
    finally:
        assert local.stop() == 0, local.output()
    driver = NodeProcess('pd_teleop.nodes.phantom_device', domain, tmp_path, 'driver',
                         ['-r', '__ns:=/remote', '-p', f'hd_library:={libhd}'])
    remote = controller(domain, tmp_path, 'remote', 'device:=topic', 'enabled:=false')
    try:
        client.subscribe(PoseStamped, '/remote/pose', QOS_LATEST)
        client.subscribe(JointState, '/remote/joint_states', QOS_LATEST)
        client.wait_for(lambda: '/remote/pose' in client.latest
                        and '/remote/joint_states' in client.latest, 40,
                        'the remote pose from phantom_device joint states', (driver, remote))
        assert len(client.latest['/remote/joint_states'].position) == 6
        # the driver reads at the start of each HD frame and publishes that reading, so an
        # answer drives the arm one frame later at the earliest: no sample at lag 0
        client.subscribe(DiagnosticArray, '/diagnostics', keep=True)

        def lags():
            for m in reversed(client.history.get('/diagnostics', [])):
                d = diagnostics_of(m, '/remote/phantom_device')
                if d is not None:
                    return d
            return None
        bins = ('loop_lag_0', 'loop_lag_1', 'loop_lag_2', 'loop_lag_3_or_more')
        client.wait_for(lambda: lags() is not None and sum(int(lags()[k]) for k in bins) > 500,
                        20, 'the driver to count 500 driven samples', (driver, remote))
        d = lags()
        assert d['loop_lag_0'] == '0' and int(d['loop_lag_1']) > 0, d
    finally:
        assert remote.stop() == 0, remote.output()
        assert driver.stop() == 0, driver.output()


def test_phantom_without_the_library_is_one_clear_line(domain, tmp_path):
    p = controller(domain, tmp_path, 'local', 'device:=phantom', 'hd_library:=/nonexistent/libHD.so',
                   name='nolib')
    p.proc.wait(60)
    out = p.output()
    assert p.proc.returncode == 2 and 'HD library not loaded' in out and 'Traceback' not in out, out
    p.stop()
