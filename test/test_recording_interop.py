"""A live recording read by independent tools: Foxglove's parser, ``mcap doctor``, rosbag2's rules.

The recording: two site stand-ins (every topic a site publishes, five of them at 1 kHz,
from their own processes, each with its URDF on ``robot_description`` and moving joints)
with a parameter change, recorded while two CPU hogs load the machine, stopped with SIGINT;
the recorder makes ``/tf``, ``/tf_static`` and the peer-pose markers from them.

* Foxglove: ``test/interop/foxglove_decode.mjs`` (every channel and message decoded; the
  transforms of every ``/tf`` message against Pinocchio's forward kinematics at the recorded
  joint states) with the npm packages Foxglove uses
  (``@foxglove/rosmsg`` with ``ros2: true``, ``@foxglove/rosmsg2-serialization``,
  ``@mcap/core``), installed at pinned versions into ``$PD_TELEOP_NODE_MODULES`` (default
  ``~/.cache/pd_teleop-node``); skipped, saying why, without node/npm or the registry, or
  when ``npm install`` fails or has not finished within ``NPM_TIMEOUT`` s.
* ``mcap doctor --strict-message-order`` (the official Rust CLI of github.com/foxglove/mcap,
  ``rust/cli``): ``$PD_TELEOP_MCAP_CLI`` if set, else the one installed at
  ``${XDG_CACHE_HOME:-~/.cache}/pd_teleop/mcap-cli/bin/mcap``, else ``mcap`` on PATH;
  skipped, saying where it was looked for, when there is none.
* rosbag2's rules, restated from its Jazzy sources: the schema text
  (``local_message_definition_source.cpp``), the ``rosbag2`` metadata record as
  ``YAML::convert<BagMetadata>::decode`` reads it (``yaml.hpp``, version 9), the channel
  metadata as ``mcap_storage.cpp`` writes and ``qos.cpp`` reads it.
"""
import json
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import yaml

from interop.sites import hogs, set_gain, site
from pd_teleop.recording.msgdef import SEPARATOR, blocks, dependencies, msg_text
from pd_teleop.ros.scene import MADE
from ros_helpers import Client, recorder

HERE = Path(__file__).resolve().parent
NPM_PACKAGES = ('@mcap/core@2.2.2', '@foxglove/rosmsg@5.0.5',
                '@foxglove/rosmsg2-serialization@3.1.0', 'fzstd@0.1.1')
NPM_TIMEOUT = 300                   # s, for four small packages: a hung npm is a skip, not an error
TOPICS = [f'/{s}/{t}' for s in ('local', 'remote') for t in (
    'pose', 'joint_states', 'controller/pose_error', 'controller/velocity_estimate',
    'controller/joint_state', 'controller/energy', 'robot_description')] + [
    '/diagnostics', '/parameter_events']


@pytest.fixture(scope='module')
def domain():
    return 2 + 2 * (os.getpid() % 49)          # the recorder tests' ids: modules run in turn


@pytest.fixture(scope='module')
def recording(domain, tmp_path_factory):
    """(path, recorder log) of a recording of two sites under load, stopped with SIGINT."""
    tmp = tmp_path_factory.mktemp('interop')
    path = tmp / 'session.mcap'
    load = hogs(2, 120, tmp)                   # bounds: all are stopped when recorded
    sites = [site(domain, tmp, role, '--slow-rate', '1000', '--duration', '120', '--description')
             for role in ('local', 'remote')]
    rec = recorder(domain, tmp, path)
    client = Client(domain)
    try:
        wait_until(lambda: rec.output().count('recording /') >= len(TOPICS)
                   and rec.output().count('parameters of') == 2
                   and 'first message on /remote/pose' in rec.output()
                   and 'first message on /local/pose' in rec.output(), 90,
                   'the recorder to subscribe and receive', rec)
        set_gain(client, '/local/controller', 25.0)       # a parameter event while recording
        wait_until(lambda: path.stat().st_size > 1_000_000, 90, 'the recording to grow', rec)
        assert rec.stop(timeout=60) == 0, rec.output()       # a hang guard
    finally:
        for p in [rec] + sites + load:
            p.stop()
        client.close()
    return path, rec.output()


def wait_until(predicate, timeout, what, proc):
    import time
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        assert proc.proc.poll() is None, f'{proc.log.name} exited:\n{proc.output()}'
        time.sleep(0.05)
    raise AssertionError(f'timed out after {timeout} s waiting for {what}\n{proc.output()[-3000:]}')


# --- Foxglove -------------------------------------------------------------------------------
@pytest.fixture(scope='session')
def node_modules():
    node, npm = shutil.which('node'), shutil.which('npm')
    if not node or not npm:
        pytest.skip('Foxglove parser check: node and npm are not installed')
    where = Path(os.environ.get('PD_TELEOP_NODE_MODULES',
                                Path.home() / '.cache' / 'pd_teleop-node'))
    installed = where / 'node_modules'
    wanted = {p.rsplit('@', 1)[0]: p.rsplit('@', 1)[1] for p in NPM_PACKAGES}
    def have():
        try:
            return all(json.loads((installed / name / 'package.json').read_text())['version'] == v
                       for name, v in wanted.items())
        except (OSError, ValueError, KeyError):
            return False
    if not have():
        where.mkdir(parents=True, exist_ok=True)
        why = npm_install(npm, where, NPM_PACKAGES)
        if why is None and not have():
            why = f'npm install exited 0, but {installed} lacks {" ".join(NPM_PACKAGES)}'
        if why is not None:
            pytest.skip(f'Foxglove parser check: {why}')
    return installed


def npm_install(npm, where, packages, timeout=NPM_TIMEOUT):
    """None if ``npm install`` of ``packages`` into ``where`` exits 0 within ``timeout`` s, else why.

    npm runs in a session of its own: on a timeout it is killed with all it started, so that
    nothing is left holding its output open.
    """
    try:
        proc = subprocess.Popen([npm, 'install', '--prefix', str(where), '--no-audit', '--no-fund',
                                 '--no-save', *packages], stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
    except OSError as e:
        return f'npm could not be started: {e}'
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            err = ''
        return f'npm install timed out after {timeout} s{last_lines(err)}'
    if proc.returncode != 0:
        return f'npm install {" ".join(packages)} failed (exit status {proc.returncode}){last_lines(err)}'
    return None


def last_lines(text, chars=500):
    text = (text or '').strip()
    return f': {text[-chars:]}' if text else ''


def test_a_hung_or_failing_npm_install_is_a_reason_to_skip(tmp_path):
    """What the Foxglove check skips with when npm hangs (its child too) or fails."""
    import time
    hung, failing = tmp_path / 'hung-npm', tmp_path / 'failing-npm'
    hung.write_text('#!/bin/sh\necho "npm http fetch GET https://registry.npmjs.org/fzstd" >&2\n'
                    'sleep 60\n')
    failing.write_text('#!/bin/sh\necho "npm error code E404" >&2\nexit 1\n')
    for f in (hung, failing):
        f.chmod(0o755)
    start = time.monotonic()
    why = npm_install(str(hung), tmp_path, NPM_PACKAGES[:1], timeout=1)
    assert time.monotonic() - start < 10, why                 # the sleeping child is gone too
    assert why == 'npm install timed out after 1 s: npm http fetch GET https://registry.npmjs.org/fzstd'
    why = npm_install(str(failing), tmp_path, NPM_PACKAGES[:1])
    assert why == 'npm install @mcap/core@2.2.2 failed (exit status 1): npm error code E404'
    assert npm_install(str(tmp_path / 'no-npm'), tmp_path, NPM_PACKAGES[:1]).startswith(
        'npm could not be started:')


def foxglove(node_modules, path, dump=()):
    out = subprocess.run(['node', str(HERE / 'interop' / 'foxglove_decode.mjs'), str(node_modules),
                          str(path), ','.join(dump)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_every_channel_and_message_decodes_in_foxglove(recording, node_modules):
    path, _ = recording
    result = foxglove(node_modules, path)
    assert result['complete']
    assert {n for n, s in result['schemas'].items() if not s['ok']} == set(), result['schemas']
    assert sorted(result['channels']) == sorted(TOPICS + list(MADE))
    for topic, ch in result['channels'].items():
        assert ch['ok'] and ch['messages'] > 0, (topic, ch)
        assert ch['decoded'] == ch['messages'] and ch['failed'] == 0, (topic, ch)
    assert result['channels']['/local/pose']['messages'] > 1000


def test_every_tf_message_decodes_in_foxglove_and_is_the_forward_kinematics(recording,
                                                                             node_modules):
    """Decoded by Foxglove's parser: /tf_static (the last one: both sites' static frames) and
    each /tf message (one site's six joints, stamped as one of its recorded joint states)
    compose world -> <site>/ee to the base placement plus ArmKinematics' pose at that joint
    state's angles, within 1e-9 m and 1e-9 (rotation matrix entries)."""
    import numpy as np
    from pd_teleop.defaults import BASE_IN_WORLD, ROLES, URDF
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.quaternion import to_matrix
    from pd_teleop.resources import data_path
    from test_viewer import chain, matrix
    joints = [f'/{s}/controller/joint_state' for s in ROLES]
    result = foxglove(node_modules, recording[0], ['/tf', '/tf_static'] + joints)
    assert result['channels']['/tf']['failed'] == 0
    dump = result['dump']
    def frames(msg):
        return {t['child_frame_id']: (t['header']['frame_id'], matrix(
            [t['transform']['translation'][a] for a in 'xyz'],
            [t['transform']['rotation'][a] for a in 'xyzw'])) for t in msg['transforms']}
    static = frames(dump['/tf_static'][-1])
    assert len(dump['/tf']) == result['channels']['/tf']['messages'] > 1000
    checked = {}
    for role, topic in zip(ROLES, joints):
        kin = ArmKinematics(data_path('urdf', URDF[role]))
        q_at = {(m['header']['stamp']['sec'], m['header']['stamp']['nanosec']): m['position']
                for m in dump[topic]}
        for msg in dump['/tf']:
            head = msg['transforms'][0]['header']
            if not head['frame_id'].startswith(f'{role}/'):
                continue
            T = chain(static | frames(msg), f'{role}/ee')
            p, xi = kin.pose(q_at[(head['stamp']['sec'], head['stamp']['nanosec'])])
            np.testing.assert_allclose(T[:3, 3], np.add(BASE_IN_WORLD[role], p), rtol=0, atol=1e-9)
            np.testing.assert_allclose(T[:3, :3], to_matrix(xi), rtol=0, atol=1e-9)
            checked[role] = checked.get(role, 0) + 1
    assert sum(checked.values()) == len(dump['/tf']) and min(checked.values()) > 500, checked


def test_the_foxglove_check_rejects_the_old_schema_layout(node_modules, tmp_path):
    """The check can fail: breadth-first blocks named pkg/msg/Type are what Foxglove refused."""
    from mcap.writer import Writer
    root = msg_text('geometry_msgs/msg/PoseStamped')
    old = root + ''.join(f'{SEPARATOR}\nMSG: {n}\n' + msg_text(n) for n in (
        'std_msgs/msg/Header', 'geometry_msgs/msg/Pose', 'builtin_interfaces/msg/Time',
        'geometry_msgs/msg/Point', 'geometry_msgs/msg/Quaternion'))
    path = tmp_path / 'old.mcap'
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros2')
        w.register_channel('/p', 'cdr', w.register_schema(
            'geometry_msgs/msg/PoseStamped', 'ros2msg', old.encode()))
        w.finish()
    (schema,) = foxglove(node_modules, path)['schemas'].values()
    assert not schema['ok'] and "'std_msgs/Header'" in schema['error']


# --- mcap doctor ----------------------------------------------------------------------------
def cached_mcap_cli():
    """Where the official MCAP CLI is installed for this suite, outside the repository."""
    cache = os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache'
    return Path(cache) / 'pd_teleop' / 'mcap-cli' / 'bin' / 'mcap'


@pytest.fixture(scope='session')
def mcap_cli():
    """The official MCAP CLI: $PD_TELEOP_MCAP_CLI, else the cached one, else ``mcap`` on PATH."""
    override, cached = os.environ.get('PD_TELEOP_MCAP_CLI'), cached_mcap_cli()
    if override:
        cli = override
        if not (Path(cli).is_file() and os.access(cli, os.X_OK)):
            pytest.skip(f'mcap doctor: PD_TELEOP_MCAP_CLI={cli} is not an executable file')
    elif cached.is_file() and os.access(cached, os.X_OK):
        cli = str(cached)
    else:
        cli = shutil.which('mcap')
        if not cli:
            pytest.skip(f'mcap doctor: the official MCAP CLI is not installed: not at {cached}, '
                        'no mcap on PATH, PD_TELEOP_MCAP_CLI not set (install it there: a release '
                        'binary or one built from a foxglove/mcap source tree, rust/cli)')
    out = subprocess.run([cli, '--version'], capture_output=True, text=True, timeout=30)
    if out.returncode != 0 or 'mcap' not in out.stdout:
        pytest.skip(f'mcap doctor: {cli} is not the MCAP CLI ({out.stdout}{out.stderr})')
    return cli


def doctor(cli, path):
    out = subprocess.run([cli, 'doctor', '--strict-message-order', str(path)],
                         capture_output=True, text=True, timeout=120)
    return out.returncode, [ln for ln in (out.stdout + out.stderr).splitlines() if ln.strip()]


def test_mcap_doctor_finds_no_error_and_no_warning(recording, mcap_cli):
    status, lines = doctor(mcap_cli, recording[0])
    assert (status, lines) == (0, [])


def test_mcap_doctor_would_see_log_times_going_back(mcap_cli, tmp_path):
    from mcap.writer import Writer
    path = tmp_path / 'back.mcap'
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros2')
        ch = w.register_channel('/a', 'cdr', 0)
        for t in (10, 5, 20):
            w.add_message(ch, log_time=t, data=b'x', publish_time=t)
        w.finish()
    status, lines = doctor(mcap_cli, path)
    assert status != 0 and any('less than the latest log time' in ln for ln in lines)


# --- rosbag2's rules --------------------------------------------------------------------------
def records(path):
    from mcap.stream_reader import StreamReader
    with open(path, 'rb') as f:
        return list(StreamReader(f).records)


def test_schemas_follow_rosbag2s_rules(recording):
    """Each schema rebuilt from the .msg files by rosbag2's walk: sorted, depth-first, once."""
    from mcap.records import Schema
    schemas = [r for r in records(recording[0]) if isinstance(r, Schema)]
    assert {s.name for s in schemas} >= {'geometry_msgs/msg/PoseStamped',
                                         'sensor_msgs/msg/JointState',
                                         'diagnostic_msgs/msg/DiagnosticArray'}
    for s in schemas:
        text = s.data.decode()
        assert s.encoding == 'ros2msg'
        expected = rosbag2_walk(s.name, s.name.split('/')[0], set())
        parts = blocks(text)
        assert [n for n, _ in parts[1:]] == expected, s.name
        assert all(re.fullmatch(r'[a-z0-9_]+/[A-Za-z0-9_]+', n) for n in expected), expected
        assert parts[0][1] == msg_text(s.name) and all(
            body == msg_text(n) for n, body in parts[1:]), s.name


def rosbag2_walk(name, pkg, seen):
    """The dependency names in rosbag2's order: sorted, each first seen followed by its own."""
    out = []
    for dep in dependencies(msg_text(name), pkg):
        if dep not in seen:
            seen.add(dep)
            out += [dep] + rosbag2_walk(dep, dep.split('/')[0], seen)
    return out


def bag_metadata_as_rosbag2_decodes_it(text):
    """The fields ``YAML::convert<rosbag2_storage::BagMetadata>::decode`` reads (version 9)."""
    node = yaml.safe_load(text)
    assert node['version'] == 9
    out = {'storage_identifier': str(node['storage_identifier']),
           'duration_ns': int(node['duration']['nanoseconds']),
           'start_ns': int(node['starting_time']['nanoseconds_since_epoch']),
           'message_count': int(node['message_count']),
           'relative_file_paths': [str(p) for p in node['relative_file_paths']],
           'compression': (str(node['compression_format']), str(node['compression_mode'])),
           'files': [(str(f['path']), int(f['starting_time']['nanoseconds_since_epoch']),
                      int(f['duration']['nanoseconds']), int(f['message_count']))
                     for f in node['files']],
           'custom_data': node['custom_data'] or {},
           'ros_distro': str(node['ros_distro']), 'topics': {}}
    for t in node['topics_with_message_count']:
        md = t['topic_metadata']
        out['topics'][md['name']] = {
            'type': str(md['type']), 'serialization_format': str(md['serialization_format']),
            'qos': [qos_as_rosbag2_decodes_it(q) for q in md['offered_qos_profiles']],
            'type_description_hash': str(md['type_description_hash']),
            'message_count': int(t['message_count'])}
    return out


def qos_as_rosbag2_decodes_it(q):
    """``YAML::convert<rclcpp::QoS>::decode``, version 9 (policy names, rmw_time_t)."""
    names = {'history': {'system_default', 'keep_last', 'keep_all', 'unknown'},
             'reliability': {'system_default', 'reliable', 'best_effort', 'unknown',
                             'best_available'},
             'durability': {'system_default', 'transient_local', 'volatile', 'unknown',
                            'best_available'},
             'liveliness': {'system_default', 'automatic', 'manual_by_topic', 'unknown',
                            'best_available'}}
    for key, allowed in names.items():
        assert q[key] in allowed, (key, q[key])
    for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
        assert int(q[key]['sec']) >= 0 and int(q[key]['nsec']) >= 0
    assert int(q['depth']) >= 0 and q['avoid_ros_namespace_conventions'] is False
    return q


def test_rosbag2_metadata_record_and_channel_metadata(recording):
    from mcap.records import Channel, Message, Metadata
    path, _ = recording
    recs = records(path)
    rosbag2 = [r for r in recs if isinstance(r, Metadata) and r.name == 'rosbag2']
    assert len(rosbag2) == 2                                # at open and at close
    assert set(rosbag2[-1].metadata) == {'serialized_metadata'}
    at_open = bag_metadata_as_rosbag2_decodes_it(rosbag2[0].metadata['serialized_metadata'])
    assert at_open['message_count'] == 0 and at_open['topics'] == {}
    final = bag_metadata_as_rosbag2_decodes_it(rosbag2[-1].metadata['serialized_metadata'])
    messages = [r for r in recs if isinstance(r, Message)]
    channels = {r.id: r for r in recs if isinstance(r, Channel)}
    log = [m.log_time for m in messages]
    assert final['storage_identifier'] == 'mcap' and final['ros_distro'] == 'jazzy'
    assert final['message_count'] == len(messages)
    assert (final['start_ns'], final['duration_ns']) == (min(log), max(log) - min(log))
    assert final['relative_file_paths'] == [path.name]
    assert final['files'] == [(path.name, min(log), max(log) - min(log), len(messages))]
    per_topic = {}
    for m in messages:
        per_topic[channels[m.channel_id].topic] = per_topic.get(channels[m.channel_id].topic, 0) + 1
    assert {t: v['message_count'] for t, v in final['topics'].items()} == per_topic
    assert final['topics']['/local/pose']['qos'][0]['reliability'] == 'best_effort'
    for ch in channels.values():
        assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
        assert re.fullmatch(r'RIHS01_[0-9a-f]{64}', ch.metadata['topic_type_hash']), ch.topic
        assert ch.metadata['topic_type_hash'] == final['topics'][ch.topic]['type_description_hash']
        qos = yaml.safe_load(ch.metadata['offered_qos_profiles'])
        assert [qos_as_rosbag2_decodes_it(q) for q in qos] == final['topics'][ch.topic]['qos']
    assert log == sorted(log)                               # reception order in the file
