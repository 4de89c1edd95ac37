"""The recorder and plot_session on live sessions (real rclpy, separate processes)."""
import json
import os
import resource
import signal
import time

import pytest
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from pd_teleop.recording.plot_session import main as plot_session
from pd_teleop.recording.mcap_session import read_session
from ros_helpers import Client, controller, recorder

SITE_TOPICS = ['/local/pose', '/remote/pose', '/local/controller/energy',
               '/remote/controller/energy', '/local/controller/pose_error',
               '/local/controller/joint_state', '/local/controller/velocity_estimate',
               '/diagnostics', '/parameter_events']


@pytest.fixture(scope='module')
def domain():
    return 2 + 2 * (os.getpid() % 49)          # even ids in [2, 98]; test_nodes uses odd


@pytest.fixture(scope='module')
def session(domain, tmp_path_factory):
    """A live two-site session with a gain change, recorded; plus what a test node received."""
    tmp = tmp_path_factory.mktemp('session')
    path = tmp / 'session.mcap'
    client = Client(domain)
    rec = recorder(domain, tmp, path)
    time.sleep(1.0)
    sites = [controller(domain, tmp, 'local'), controller(domain, tmp, 'remote')]
    try:
        client.subscribe(Float64MultiArray, '/local/controller/energy', keep=True)
        client.wait_for(lambda: len(client.history.get('/local/controller/energy', [])) > 100
                        and 'parameters of /local/controller recorded' in rec.output(),
                        60, 'energy messages and the parameter snapshot', sites + [rec])
        pc = client.params('/local/controller')
        assert client.call(pc.set_parameters([Parameter('k', value=25.0)])).results[0].successful
        client.spin_for(2.0)
        assert rec.stop() == 0, rec.output()
        received = list(client.history['/local/controller/energy'])
    finally:
        for p in sites:
            p.stop()
        client.close()
    return path, rec.output(), received, tmp


def test_every_topic_type_and_count_read_back_by_rosbags(session):
    from rosbags.highlevel import AnyReader
    path, log, _, _ = session
    _, metadata, complete = read_session(path, topics=[])
    assert complete
    written = json.loads(metadata['pd_teleop.counts']['written'])
    received = json.loads(metadata['pd_teleop.counts']['received'])
    assert written == received
    with AnyReader([path]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
    for topic in SITE_TOPICS:
        assert counts.get(topic, 0) > 0, (topic, counts)
        assert counts[topic] == written[topic], topic
    assert types['/local/pose'] == 'geometry_msgs/msg/PoseStamped'
    assert types['/diagnostics'] == 'diagnostic_msgs/msg/DiagnosticArray'
    assert counts['/local/pose'] > 1000
    line = next(ln for ln in log.splitlines() if ln.strip().startswith('/local/pose '))
    assert f"received {written['/local/pose']:>7}  written {written['/local/pose']:>7}" in line


def test_values_match_what_was_published(session):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    path, _, received, _ = session
    def key(values):                      # NaN (W before the peer is known) compares by repr
        return tuple(repr(float(v)) for v in values)
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        recorded = {key(msg.data) for _, _, _, msg in reader.iter_decoded_messages(
            topics=['/local/controller/energy'])}
    got = [key(m.data) for m in received]
    # the recorder subscribes when it discovers the topic: from its first message on,
    # everything the test node received is in the file
    first = next(i for i, k in enumerate(got) if k in recorded)
    assert first < len(got) // 2
    missing = [i for i, k in enumerate(got) if i >= first and k not in recorded]
    assert not missing, (first, len(got), missing[:20])


def test_session_metadata_and_the_parameter_change(session):
    path, _, _, tmp = session
    _, metadata, _ = read_session(path, topics=[])
    params = json.loads(metadata['pd_teleop.parameters /local/controller']['parameters'])
    assert (params['k'], params['role']) == (17.0, 'local')
    files = json.loads(metadata['pd_teleop.parameters /remote/controller']['files'])
    assert files['urdf']['name'] == 'phantom_premium_1_5_high_force.urdf'
    assert len(files['urdf']['sha256']) == 64
    session_md = metadata['pd_teleop.session']
    assert session_md['ros_distro'] and session_md['package_version'] and session_md['start_time']
    changes = json.loads(metadata['pd_teleop.parameter_changes']['changes'])
    assert [(c['node'], c['name'], c['old'], c['new']) for c in changes] == [
        ('/local/controller', 'k', 17.0, 25.0)]
    out = tmp / 'figures'
    assert plot_session([str(path), '--out', str(out)]) == 0
    summary = json.loads((out / 'summary.json').read_text())
    assert [(c['node'], c['name'], c['old'], c['new']) for c in summary['parameter_changes']] == [
        ('/local/controller', 'k', 17.0, 25.0)]
    assert summary['gains_final']['local']['k'] == 25.0
    for key in ('final_position_error_m', 'max_position_error_m', 'lyapunov_max_increase',
                'V_at_coupling', 'V_final', 'servo_timing'):
        assert key in summary
    for name in ('fig5_positions', 'fig6_orientations', 'fig7_pose_errors',
                 'fig8_linear_velocities', 'fig9_angular_velocities', 'energy_V', 'gains',
                 'loop_timing'):
        assert (out / f'{name}.png').stat().st_size > 10_000, name


def test_a_killed_recorder_leaves_a_readable_file(domain, tmp_path):
    client = Client(domain)
    path = tmp_path / 'killed.mcap'
    site = controller(domain, tmp_path, 'local', 'enabled:=false')
    rec = recorder(domain, tmp_path, path, '/local/pose')
    try:
        client.wait_for(lambda: path.exists() and path.stat().st_size > 100_000, 60,
                        'the recording to grow', (site, rec))
        client.spin_for(2.0)
        rec.stop(signal.SIGKILL)
        messages, _, complete = read_session(path)
        assert not complete
        t = [stamp for stamp, _, _ in messages['/local/pose']]
        # at most the last second (one chunk flush period) is lost: 1 kHz from the first
        span = (t[-1] - t[0]) * 1e-9
        assert len(t) > 0.9 * span * 1000 and span > 1.0
        assert plot_session([str(path), '--out', str(tmp_path / 'f')]) == 2   # one site only
    finally:
        site.stop()
        client.close()


def test_bad_input_is_a_clear_error(domain, tmp_path):
    rec = recorder(domain, tmp_path, tmp_path / 'x.mcap', '/no/such/topic', name='unknown')
    rec.proc.wait(60)
    assert rec.proc.returncode == 2 and 'no publisher of' in rec.output(), rec.output()
    assert not (tmp_path / 'x.mcap').exists()
    rec = recorder(domain, tmp_path, '/proc/forbidden.mcap', name='unwritable')
    rec.proc.wait(60)
    assert rec.proc.returncode == 2 and 'cannot write the recording' in rec.output(), rec.output()


def test_a_full_disk_stops_the_recording_and_keeps_what_was_written(domain, tmp_path):
    def limit():                                   # the file may not grow past 300 kB
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
    site = controller(domain, tmp_path, 'local', 'enabled:=false')
    path = tmp_path / 'full.mcap'
    rec = recorder(domain, tmp_path, path, '/local/pose', name='full', preexec_fn=limit)
    try:
        rec.proc.wait(90)
        out = rec.output()
        assert rec.proc.returncode == 1 and 'write to' in out and 'failed' in out, out
        messages, _, _ = read_session(path)
        assert len(messages['/local/pose']) > 500
    finally:
        rec.stop()
        site.stop()


def test_the_demo_runs_both_sites_records_and_summarises(domain, tmp_path):
    """make demo's program, shortened: recorder, two controllers, the timeline, plot_session."""
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain + 1 if domain < 98 else 3),
               PYTHONPATH=str(root))
    out = subprocess.run([sys.executable, '-m', 'pd_teleop.nodes.demo', '--out', str(tmp_path),
                          '--t-end', '7'], env=env, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    for text in ('engaging the coupling', 'the simulated human grasps', 'final position error',
                 'servo loop', 'recorder:', 'wrote'):
        assert text in out.stdout, (text, out.stdout)
    summary = json.loads((tmp_path / 'summary.json').read_text())
    assert summary['recording_complete'] and summary['V_at_coupling'] > 1.0
    assert {c['name'] for c in summary['parameter_changes']} >= {'enabled', 'human'}
    assert (tmp_path / 'session.mcap').stat().st_size > 100_000
    assert (tmp_path / 'fig7_pose_errors.png').is_file()
