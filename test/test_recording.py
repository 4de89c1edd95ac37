"""Message definitions, the MCAP session writer and the crash-tolerant reader (no ROS graph)."""
import json

import pytest

from pd_teleop.recording.msgdef import (SEPARATOR, DefinitionNotFound, blocks, definition,
                                        dependencies, msg_text)
from pd_teleop.recording.mcap_session import ReorderBuffer, SessionWriter, read_session

# CDR of std_msgs/String 'hi' (encapsulation header, length 3, bytes, padding)
HI = b'\x00\x01\x00\x00\x03\x00\x00\x00hi\x00'


def test_pose_stamped_definition_is_rosbag2s_depth_first_sorted_as_the_fields_name_them():
    text = definition('geometry_msgs/msg/PoseStamped')
    parts = blocks(text)
    # PoseStamped uses {std_msgs/Header, geometry_msgs/Pose}: sorted, each followed by its own
    # dependencies before the next (depth-first), named as the field writes them
    assert [name for name, _ in parts[1:]] == [
        'geometry_msgs/Pose', 'geometry_msgs/Point', 'geometry_msgs/Quaternion',
        'std_msgs/Header', 'builtin_interfaces/Time']
    # each block is the .msg file verbatim; the root has no MSG line
    assert parts[0][1] == msg_text('geometry_msgs/msg/PoseStamped')
    for name, body in parts[1:-1]:
        assert body == msg_text(name), name
    assert parts[-1][1] == msg_text('builtin_interfaces/Time')
    assert f'\n\n{SEPARATOR}\nMSG: std_msgs/Header\n' in text      # blank line, separator


def test_parameter_event_blocks_are_in_the_order_of_a_rosbag2_jazzy_bag():
    # rosbag2's own test bag rosbag2_cpp/test/rosbag2_cpp/bags/only_topics.mcap (written by
    # ros2 bag record) has exactly these blocks for rcl_interfaces/msg/ParameterEvent
    names = ('builtin_interfaces/Time', 'rcl_interfaces/Parameter', 'rcl_interfaces/ParameterValue')
    text = definition('rcl_interfaces/msg/ParameterEvent')
    assert text == msg_text('rcl_interfaces/msg/ParameterEvent') + ''.join(
        f'\n{SEPARATOR}\nMSG: {n}\n' + msg_text(n) for n in names)


def test_dependencies_follow_rosbag2s_field_type_rule():
    text = ('byte OK=0\nstring<=8 name  # a bounded string\nKeyValue[] values\nfloat64[3] v\n'
            'geometry_msgs/Point[<=4] points\nHeader header\n# Comment words\n  char c\n')
    # constants and primitives are not dependencies, a bare name is in the package of the
    # text (rosbag2 does not special-case Header), the result is sorted (a std::set)
    assert dependencies(text, 'diagnostic_msgs') == [
        'diagnostic_msgs/Header', 'diagnostic_msgs/KeyValue', 'geometry_msgs/Point']


def test_a_type_rosbag2_would_write_as_idl_is_refused(tmp_path, monkeypatch):
    share = tmp_path / 'share' / 'fake_msgs' / 'msg'
    share.mkdir(parents=True)
    (share / 'Wide.msg').write_text('wstring name\n')     # wstring: not a rosbag2 primitive
    (share / 'Plain.msg').write_text('Wide[] items\nuint8 n\n')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    with pytest.raises(DefinitionNotFound, match='ros2idl'):
        definition('fake_msgs/msg/Plain')


def test_every_type_the_sites_publish_has_a_definition():
    for t in ('geometry_msgs/msg/TwistStamped', 'sensor_msgs/msg/JointState',
              'std_msgs/msg/Float64MultiArray', 'diagnostic_msgs/msg/DiagnosticArray',
              'rcl_interfaces/msg/ParameterEvent', 'geometry_msgs/msg/WrenchStamped'):
        assert definition(t).count('MSG: ') >= 1


def test_unknown_types_are_refused_naming_where_it_looked():
    with pytest.raises(DefinitionNotFound, match='looked in'):
        definition('no_such_msgs/msg/Thing')
    with pytest.raises(DefinitionNotFound, match='not a message type'):
        definition('std_msgs/String')


def write(path, n, close=True, flush_period=1.0):
    w = SessionWriter(path, flush_period=flush_period)
    w.add_channel('/a', 'std_msgs/msg/String', definition('std_msgs/msg/String'),
                  [{'history': 'keep_last', 'depth': 1, 'reliability': 'best_effort',
                    'durability': 'volatile', 'deadline': {'sec': 0, 'nsec': 0},
                    'lifespan': {'sec': 0, 'nsec': 0}, 'liveliness': 'automatic',
                    'liveliness_lease_duration': {'sec': 0, 'nsec': 0}}])
    w.metadata('pd_teleop.session', {'start_time': 'now', 'topics': ['/a']})
    for i in range(n):
        w.write('/a', HI, log_time=1000 + i, publish_time=900 + i, sequence=i)
    if close:
        w.close()
    return w


def test_round_trip_with_an_independent_reader(tmp_path):
    from rosbags.highlevel import AnyReader
    path = tmp_path / 's.mcap'
    write(path, 50)
    with AnyReader([path]) as reader:
        (conn,) = reader.connections
        assert (conn.topic, conn.msgtype, conn.msgcount) == ('/a', 'std_msgs/msg/String', 50)
        assert conn.ext.offered_qos_profiles[0].reliability.name == 'BEST_EFFORT'
        msgs = [reader.deserialize(raw, conn.msgtype).data for _, _, raw in reader.messages()]
    assert msgs == ['hi'] * 50
    messages, metadata, complete = read_session(path)
    assert complete and [m.data for _, _, m in messages['/a']] == ['hi'] * 50
    assert messages['/a'][3][:2] == (1003, 903)
    assert metadata['pd_teleop.session']['topics'] == '["/a"]'


def chunk_ends(data):
    """Byte offsets at which each Chunk record of an MCAP file ends (records walked by hand)."""
    ends, pos = [], 8                                       # after the magic
    while pos + 9 <= len(data):
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], 'little')
        pos += 9 + length
        if opcode == 0x06:
            ends.append(pos)
    return ends


def test_a_file_cut_short_keeps_every_chunk_before_the_cut(tmp_path):
    path = tmp_path / 's.mcap'
    w = write(path, 40, close=False, flush_period=0.0)    # every message closes a chunk
    w._file.close()
    data = path.read_bytes()
    ends = chunk_ends(data)
    assert len(ends) == 40
    for frac in (0.3, 0.5, 0.75, 0.9, 0.99):               # a crash anywhere in the file
        cut = tmp_path / f'cut{frac}.mcap'
        cut.write_bytes(data[:int(len(data) * frac)])
        messages, _, complete = read_session(cut)
        assert not complete
        expected = sum(1 for e in ends if e <= int(len(data) * frac))
        assert len(messages.get('/a', [])) == expected > 0, frac


def test_log_times_never_decrease_and_late_messages_are_counted_not_dropped(tmp_path):
    path = tmp_path / 'order.mcap'
    w = write(path, 0, close=False)
    buf = ReorderBuffer()
    for t in (30, 10, 20, 10, 50, 40):                   # pushed out of order
        buf.push(t, '/a', HI, t - 5, t)
    released = buf.pop_until(30)
    assert [m[2] for m in released] == [10, 10, 20, 30] and len(buf) == 2
    for m in released:
        w.write(*m)
    w.write('/a', HI, 25, 20)                            # arrives after 30 was written
    for m in buf.pop_all():
        w.write(*m)
    w.close()
    messages, _, _ = read_session(path)
    log = [lt for lt, _, _ in messages['/a']]
    assert log == [10, 10, 20, 30, 30, 40, 50]           # the late one at the latest log time
    assert [pt for _, pt, _ in messages['/a']][4] == 20  # its publish time is kept
    assert (w.late['/a'], w.max_late_ns, w.written['/a']) == (1, 5, 7)


def test_an_idle_writer_still_closes_its_chunk_within_the_flush_period(tmp_path):
    path = tmp_path / 'idle.mcap'
    w = write(path, 5, close=False, flush_period=0.2)
    assert not chunk_ends(path.read_bytes())             # still in the open chunk
    w.maybe_flush(now=w._last_flush + 0.1)
    assert not chunk_ends(path.read_bytes())
    w.maybe_flush(now=w._last_flush + 0.25)              # no new message: closed anyway
    assert len(chunk_ends(path.read_bytes())) == 1
    messages, _, complete = read_session(path)
    assert not complete and len(messages['/a']) == 5
    w.close()


def test_rosbag2_metadata_at_open_and_close_and_channel_metadata(tmp_path):
    import yaml
    from mcap.reader import make_reader
    path = tmp_path / 's.mcap'
    w = write(path, 0, close=False)
    _, metadata, complete = read_session(path, topics=[])     # a crash now: the record is there
    assert not complete
    at_open = yaml.safe_load(metadata['rosbag2']['serialized_metadata'])
    assert (at_open['version'], at_open['message_count'], at_open['topics_with_message_count'],
            at_open['starting_time']['nanoseconds_since_epoch']) == (9, 0, [], 2**63 - 1)
    for i in range(3):
        w.write('/a', HI, log_time=1000 + 10 * i, publish_time=900 + i)
    w.close()
    with open(path, 'rb') as f:
        reader = make_reader(f)
        records = list(reader.iter_metadata())
        (channel,) = reader.get_summary().channels.values()
    final = yaml.safe_load([r for r in records if r.name == 'rosbag2'][-1].metadata[
        'serialized_metadata'])
    assert (final['message_count'], final['duration']['nanoseconds'],
            final['starting_time']['nanoseconds_since_epoch']) == (3, 20, 1000)
    (topic,) = final['topics_with_message_count']
    assert topic['message_count'] == 3 and topic['topic_metadata']['name'] == '/a'
    assert topic['topic_metadata']['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    assert final['relative_file_paths'] == ['s.mcap'] and final['files'][0]['message_count'] == 3
    assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}


def test_an_unwritable_path_is_a_clear_error(tmp_path):
    with pytest.raises(OSError, match='cannot write the recording'):
        SessionWriter(tmp_path / 'no' / 'such' / 'dir' / 's.mcap')


def test_channels_that_cannot_be_decoded_are_skipped_not_fatal(tmp_path):
    from mcap.writer import Writer
    path = tmp_path / 'mixed.mcap'
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros2')
        good = w.register_channel('/a', 'cdr', w.register_schema(
            'std_msgs/msg/String', 'ros2msg', definition('std_msgs/msg/String').encode()))
        idl = w.register_channel('/b', 'cdr', w.register_schema(
            'std_msgs/msg/String', 'ros2idl', b'module std_msgs { };'))
        none = w.register_channel('/c', 'cdr', 0)                  # no schema at all
        for i in range(30):
            for ch in (good, idl, none):
                w.add_message(ch, log_time=i, data=HI, publish_time=i)
        w.add_message(good, log_time=99, data=b'\x00\x01', publish_time=99)   # truncated CDR
        w.finish()
    messages, metadata, complete = read_session(path)
    assert complete and len(messages['/a']) == 30 and '/b' not in messages
    assert json.loads(metadata['pd_teleop.read']['skipped']) == {'/a': 1, '/b': 30, '/c': 30}


def test_the_record_at_open_is_the_one_rosbag2_writes():
    """rosbag2's own test bag (rosbag2_cpp/test/rosbag2_cpp/bags/only_topics.mcap, written by
    ros2 bag record, metadata version 8, distro rolling) opens with exactly this record."""
    from pd_teleop.recording.mcap_session import bag_metadata, yaml_cpp_dump
    rosbag2 = ('version: 8\nstorage_identifier: mcap\nduration:\n  nanoseconds: 0\n'
               'starting_time:\n  nanoseconds_since_epoch: 9223372036854775807\n'
               'message_count: 0\ntopics_with_message_count:\n  []\ncompression_format: ""\n'
               'compression_mode: ""\nrelative_file_paths:\n  - abc_0.mcap\nfiles:\n'
               '  - path: abc_0.mcap\n    starting_time:\n'
               '      nanoseconds_since_epoch: 9223372036854775807\n    duration:\n'
               '      nanoseconds: 0\n    message_count: 0\ncustom_data: ~\nros_distro: rolling')
    ours = bag_metadata('abc_0.mcap', 'rolling', [])
    assert ours.pop('version') == 9                      # Jazzy's BagMetadata version
    assert yaml_cpp_dump({'version': 8, **ours}) == rosbag2
