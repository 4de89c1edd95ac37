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


def file_messages(path):
    """Every Message record of an MCAP file, in file order (the MCAP library's stream reader)."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    with open(path, 'rb') as f:
        return [r for r in StreamReader(f).records if isinstance(r, Message)]


def test_every_topic_type_and_count_read_back_by_rosbags(session):
    """Every topic's count and type as rosbags reads them, and the ingest latency the recorder
    reports against the file's own times: a message is handed to the writer at least the 5 ms
    reorder window after its reception (log time), but at the stop (the last DRAIN_S + 0.5 s
    of log times, bound 0 there), so each of its latencies is at least its log - publish
    time plus that; the k-th smallest of them is then at least the k-th smallest of these
    bounds, and the reported median, p99 and max (upper edges of 0.1 ms bins) are too."""
    from rosbags.highlevel import AnyReader
    from pd_teleop.ros.recording import DRAIN_S, REORDER_NS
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
    msgs = file_messages(path)
    assert lat['messages'] == sum(written.values()) == len(msgs)
    log_ns = np.array([m.log_time for m in msgs])
    at_stop = log_ns > log_ns.max() - (DRAIN_S + 0.5) * 1e9
    bound = np.sort((log_ns - np.array([m.publish_time for m in msgs])
                     + np.where(at_stop, 0, REORDER_NS)) * 1e-6)           # [ms]
    n = bound.size
    for key, q in (('median', 0.5), ('p99', 0.99)):
        assert lat[key] >= bound[int(np.ceil(q * n)) - 1], (key, lat, bound[int(np.ceil(q * n)) - 1])
    assert lat['max'] >= bound[-1], (lat, bound[-1])
    assert lat['median'] >= REORDER_NS * 1e-6, lat
    line = f"ingest latency (publication to write): median {lat['median']:.1f} ms, p99 {lat['p99']:.1f} ms"
    assert line in log, log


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
    msgs = file_messages(session[0])
    log = [m.log_time for m in msgs]
    assert log == sorted(log)
    delay = np.array([m.log_time - m.publish_time for m in msgs])
    assert (delay >= 0).mean() > 0.99 and np.median(delay) < 50e6      # same host clock


def test_session_metadata_and_the_parameter_change(session):
    path, _, _, _ = session
    _, metadata, _ = read_session(path, topics=[])
    params = json.loads(metadata['pd_teleop.parameters /local/controller']['parameters'])
    assert (params['k_p'], params['role']) == (17.0, 'local')
    files = json.loads(metadata['pd_teleop.parameters /remote/controller']['files'])
    assert files['urdf']['name'] == 'phantom_premium_1_5_high_force.urdf'
    assert len(files['urdf']['sha256']) == 64
    session_md = metadata['pd_teleop.session']
    assert session_md['ros_distro'] and session_md['package_version'] and session_md['start_time']
    changes = json.loads(metadata['pd_teleop.parameter_changes']['changes'])
    assert [(c['node'], c['name'], c['old'], c['new']) for c in changes] == [
        ('/local/controller', 'k_p', 17.0, 25.0)]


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
        ('/local/controller', 'k_p', 17.0, 25.0)]
    assert summary['gains_final']['local']['k_p'] == 25.0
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


def test_a_killed_recorder_under_load_keeps_all_but_its_last_chunk(domain, tmp_path):
    """SIGKILL beside two CPU hogs: the file is readable up to its last complete chunk, with
    every pose between the first and the last recovered one (but transport gaps), and it was
    last written at most one chunk period before the kill (a chunk is closed every
    FLUSH_PERIOD, 0.5 s, on the recording thread; + 0.1 s for one round of that thread and
    the file's time stamp). That is what a kill loses to the chunking (docs/recording.md);
    what the recorder had not yet taken comes on top, with the load, and is printed."""
    from pd_teleop.ros.recording import FLUSH_PERIOD
    load = hogs(2, 120, tmp_path)
    stamps = tmp_path / 'local.npy'
    s = site(domain, tmp_path, 'local', '--duration', '120', '--stamps', str(stamps))
    path = tmp_path / 'killed.mcap'
    rec = recorder(domain, tmp_path, path, '/local/pose')
    try:
        wait_for_log(rec, 'recording /', 1, 90, [s])
        end = time.monotonic() + 120                 # a hang guard: some chunks written
        while path.stat().st_size < 60_000 and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(1.0)
        t_kill = time.time_ns()
        rec.stop(signal.SIGKILL)
        written_ns = path.stat().st_mtime_ns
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
    since_write = (t_kill - written_ns) * 1e-9
    print(f'\nkill: file last written {since_write:.3f} s before the kill; {lost_s:.3f} s of '
          'poses lost')
    assert 0.0 <= since_write <= FLUSH_PERIOD + 0.1, since_write
    assert lost_s >= 0.0
    span = ticks.max() - ticks.min() + 1               # and nothing before the last chunk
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


def first_coupled(path):
    """({site: publish time [s] of its first ~/energy row flagged coupled}, the larger of the two
    energy topics' median periods [s], the later of the two first pose stamps [s]), read from
    the MCAP file with the mcap-ros2 decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from pd_teleop.site import ENERGY_COLUMNS
    col = ENERGY_COLUMNS.index('coupled')
    times, first, pose0 = {}, {}, {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(
                topics=['/local/controller/energy', '/remote/controller/energy',
                        '/local/pose', '/remote/pose']):
            site_ = channel.topic.split('/')[1]
            if channel.topic.endswith('/pose'):
                pose0.setdefault(site_, msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
                continue
            times.setdefault(site_, []).append(message.publish_time * 1e-9)
            if msg.data[col] == 1.0:
                first.setdefault(site_, message.publish_time * 1e-9)
    period = max(float(np.median(np.diff(t))) for t in times.values())
    return first, period, max(pose0.values())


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
    assert summary['V_at_coupling'] > 0.0
    # the first coupled samples, read from the recording's ~/energy rows themselves (their
    # publish times; session time from the later of the two first pose stamps), agree with
    # the summary to within the energy topic's period
    first, period, t0 = first_coupled(tmp_path / 'session.mcap')
    for site_ in ('local', 'remote'):
        assert abs(summary[f'first_coupled_{site_}_s'] - (first[site_] - t0)) <= period, (
            site_, summary[f'first_coupled_{site_}_s'], first[site_] - t0, period)
    skew = abs(first['local'] - first['remote'])
    assert abs(summary['engage_skew_s'] - skew) <= period, (summary['engage_skew_s'], skew)
    assert {c['name'] for c in summary['parameter_changes']} >= {'enabled', 'human'}
    assert (tmp_path / 'session.mcap').stat().st_size > 100_000
    assert (tmp_path / 'fig7_pose_errors.png').is_file()
