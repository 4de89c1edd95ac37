"""The recorder on live sessions (real rclpy, separate processes), and plot_session on them.

The sites are stand-ins (``test/interop/site_publisher.py``: every topic a site publishes,
with its types, QoS and rates, from a process of its own); the demo test runs the real
two-site demo.
"""
import json
import os
import resource
import signal
import time

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray

from interop.sites import hogs, set_gain, site
from pd_teleop.recording.mcap_session import read_session
from ros_helpers import Client, recorder

SITE_TOPICS = ['/local/pose', '/remote/pose', '/local/joint_states', '/remote/joint_states',
               '/local/controller/energy', '/remote/controller/energy',
               '/local/controller/pose_error', '/local/controller/joint_state',
               '/local/controller/velocity_estimate', '/diagnostics', '/parameter_events']


@pytest.fixture(scope='module')
def domain():
    return 2 + 2 * (os.getpid() % 49)          # even ids in [2, 98]; test_nodes uses odd


def wait_for_log(proc, text, count, timeout, others=()):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.output().count(text) >= count:
            return
        for p in (proc, *others):
            assert p.proc.poll() is None, f'{p.log.name} exited:\n{p.output()}'
        time.sleep(0.05)
    raise AssertionError(f'timed out after {timeout} s waiting for {count} x {text!r}\n'
                         f'{proc.output()[-3000:]}')


@pytest.fixture(scope='module')
def session(domain, tmp_path_factory):
    """A live two-site session with a gain change, recorded; plus what a test node received."""
    tmp = tmp_path_factory.mktemp('session')
    path = tmp / 'session.mcap'
    client = Client(domain)
    rec = recorder(domain, tmp, path)
    sites = [site(domain, tmp, 'local', '--duration', '120'),
             site(domain, tmp, 'remote', '--duration', '120')]
    try:
        client.subscribe(Float64MultiArray, '/local/controller/energy', keep=True)
        client.wait_for(lambda: len(client.history.get('/local/controller/energy', [])) > 300
                        and rec.output().count('parameters of /') == 2, 60,
                        'energy messages and the parameter snapshots', sites + [rec])
        set_gain(client, '/local/controller', 25.0)
        client.spin_for(1.0)
        assert rec.stop() == 0, rec.output()
        received = list(client.history['/local/controller/energy'])
    finally:
        for p in [rec] + sites:
            p.stop()
        client.close()
    return path, rec.output(), received, tmp


def test_every_topic_type_and_count_read_back_by_rosbags(session):
    from rosbags.highlevel import AnyReader
    path, log, _, _ = session
    _, metadata, complete = read_session(path, topics=[])
    assert complete
    counts = {k: json.loads(v) for k, v in metadata['pd_teleop.counts'].items()}
    written, received = counts['written'], counts['received']
    assert written == received and set(counts['not_written'].values()) == {0}
    with AnyReader([path]) as reader:
        found = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
    for topic in SITE_TOPICS:
        assert found.get(topic, 0) > 0, (topic, found)
        assert found[topic] == written[topic], topic
    assert types['/local/pose'] == 'geometry_msgs/msg/PoseStamped'
    assert types['/diagnostics'] == 'diagnostic_msgs/msg/DiagnosticArray'
    assert found['/local/pose'] > 1000
    line = next(ln for ln in log.splitlines() if ln.strip().startswith('/local/pose '))
    assert f"received {written['/local/pose']:>7}  written {written['/local/pose']:>7}" in line
    lat = counts['ingest_latency_ms']
    assert lat['messages'] == sum(written.values()) and 0 < lat['median'] <= lat['p99'] <= lat['max']
    assert 'ingest latency (publication to write): median' in log


def test_values_match_what_was_published(session):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    path, _, received, _ = session
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        recorded = {msg.data[0] for _, _, _, msg in reader.iter_decoded_messages(
            topics=['/local/controller/energy'])}
    got = [m.data[0] for m in received]             # the site's tick numbers
    # the recorder subscribes when it discovers the topic: from its first message on,
    # everything the test node received is in the file
    first = next(i for i, k in enumerate(got) if k in recorded)
    assert first < len(got) // 2
    missing = [i for i, k in enumerate(got) if i >= first and k not in recorded]
    assert not missing, (first, len(got), missing[:20])


def test_log_times_are_in_reception_order_and_publish_times_are_the_sources(session):
    from mcap.stream_reader import StreamReader
    from mcap.records import Message
    path = session[0]
    with open(path, 'rb') as f:
        msgs = [r for r in StreamReader(f).records if isinstance(r, Message)]
    log = [m.log_time for m in msgs]
    assert log == sorted(log)
    delay = np.array([m.log_time - m.publish_time for m in msgs])
    assert (delay >= 0).mean() > 0.99 and np.median(delay) < 50e6      # same host clock


def test_session_metadata_and_the_parameter_change(session):
    path, _, _, _ = session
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


def test_plot_session_without_a_human_phase(session, capsys):
    """No human in the session: no 'max error under the human', not 0 mm; no numpy warning."""
    import warnings
    from pd_teleop.recording.plot_session import main as plot_session
    path, _, _, tmp = session
    out = tmp / 'figures'
    with warnings.catch_warnings():
        warnings.simplefilter('error', RuntimeWarning)   # numpy's warnings fail the test
        assert plot_session([str(path), '--out', str(out)]) == 0
    printed = capsys.readouterr()
    assert 'no human phase' in printed.out and 'RuntimeWarning' not in printed.err
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['max_position_error_m'] is None and summary['max_orientation_error_rad'] is None
    assert [(c['node'], c['name'], c['old'], c['new']) for c in summary['parameter_changes']] == [
        ('/local/controller', 'k', 17.0, 25.0)]
    assert summary['gains_final']['local']['k'] == 25.0
    assert summary['recorder_counts']['written'] == summary['recorder_counts']['received']


def test_ctrl_c_under_load_closes_the_file(domain, tmp_path):
    """The issue's case: only the two poses recorded while the machine is loaded."""
    load = hogs(2, 120, tmp_path)              # bounds: all are stopped when recorded
    sites = [site(domain, tmp_path, r, '--slow-rate', '1000', '--duration', '120')
             for r in ('local', 'remote')]
    path = tmp_path / 'poses.mcap'
    rec = recorder(domain, tmp_path, path, '/local/pose', '/remote/pose', name='poses')
    try:
        wait_for_log(rec, 'recording /', 2, 90, sites)
        end = time.monotonic() + 60
        while path.stat().st_size < 150_000 and time.monotonic() < end:
            time.sleep(0.05)
        status = rec.stop(timeout=60)                # a hang guard, not a timing target
        out = rec.output()
        assert status == 0 and 'error' not in out, out
    finally:
        for p in [rec] + sites + load:
            p.stop()
    messages, metadata, complete = read_session(path)
    assert complete and set(messages) == {'/local/pose', '/remote/pose'}
    counts = {k: json.loads(v) for k, v in metadata['pd_teleop.counts'].items()}
    assert counts['received'] == counts['written'] == {t: len(m) for t, m in messages.items()}
    assert counts['stop']['still_waiting'] == [] and 'stop: took what was waiting' in out
    for topic, m in messages.items():
        # the poses' tick numbers: every one between the first and the last, except the
        # sequence gaps the recorder reports (lost before it received them)
        ticks = np.array([round(msg.pose.position.x * 1e6) for _, _, msg in m])
        assert np.all(np.diff(ticks) > 0), topic
        holes = int(ticks[-1] - ticks[0] + 1 - ticks.size)
        assert holes == counts['gaps'][topic], (topic, holes, counts['gaps'])


def test_a_killed_recorder_under_load_loses_at_most_the_last_second(domain, tmp_path):
    load = hogs(2, 120, tmp_path)
    stamps = tmp_path / 'local.npy'
    s = site(domain, tmp_path, 'local', '--duration', '120', '--stamps', str(stamps))
    path = tmp_path / 'killed.mcap'
    rec = recorder(domain, tmp_path, path, '/local/pose')
    try:
        wait_for_log(rec, 'recording /', 1, 90, [s])
        end = time.monotonic() + 60
        while path.stat().st_size < 60_000 and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(1.0)
        t_kill = time.time_ns()
    finally:
        rec.stop(signal.SIGKILL)
        s.stop()
        for p in load:
            p.stop()
    published = np.load(stamps)                       # published[n]: when tick n was published
    messages, _, complete = read_session(path)
    assert not complete
    ticks = np.array([round(msg.pose.position.x * 1e6) for _, _, msg in messages['/local/pose']])
    assert ticks.size > 1000
    lost_s = (t_kill - published[ticks.max()]) * 1e-9
    assert 0 <= lost_s <= 1.0, lost_s                 # at most the last second is lost
    span = ticks.max() - ticks.min() + 1               # and nothing before it
    assert ticks.size >= 0.99 * span, (ticks.size, span)


def test_bad_input_is_a_clear_error(domain, tmp_path):
    rec = recorder(domain, tmp_path, tmp_path / 'x.mcap', '/no/such/topic', '--discovery-timeout',
                   '1', name='unknown')
    rec.proc.wait(60)
    assert rec.proc.returncode == 2 and 'no publisher of' in rec.output(), rec.output()
    assert not (tmp_path / 'x.mcap').exists()
    rec = recorder(domain, tmp_path, '/proc/forbidden.mcap', name='unwritable')
    rec.proc.wait(60)
    assert rec.proc.returncode == 2 and 'cannot write the recording' in rec.output(), rec.output()


def test_a_full_disk_stops_the_recording_and_keeps_what_was_written(domain, tmp_path):
    def limit():                                   # the file may not grow past 100 kB
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
    s = site(domain, tmp_path, 'local', '--duration', '60')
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
        s.stop()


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
    # the recording holds the engagement (uncoupled samples of both sites before it), and the
    # sites were apart when it began (V at coupling, once both coupled, is smaller by what the
    # site that coupled first pulled in before the other's ~/engage landed: engage_skew_s)
    assert summary['recording_complete']
    assert summary['first_coupled_local_s'] > 0.5 and summary['first_coupled_remote_s'] > 0.5
    assert summary['position_error_at_engage_m'] > 0.05 and summary['orientation_error_at_engage_rad'] > 0.5
    assert summary['V_at_coupling'] > 0.0 and summary['engage_skew_s'] >= 0.0
    assert {c['name'] for c in summary['parameter_changes']} >= {'enabled', 'human'}
    assert (tmp_path / 'session.mcap').stat().st_size > 100_000
    assert (tmp_path / 'fig7_pose_errors.png').is_file()
