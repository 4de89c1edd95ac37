"""Message definitions, the MCAP session writer and the crash-tolerant reader (no ROS graph)."""
import json

import pytest

from pd_teleop.recording.msgdef import SEPARATOR, DefinitionNotFound, definition, dependencies
from pd_teleop.recording.mcap_session import SessionWriter, read_session

# CDR of std_msgs/String 'hi' (encapsulation header, length 3, bytes, padding)
HI = b'\x00\x01\x00\x00\x03\x00\x00\x00hi\x00'


def test_pose_stamped_definition_is_complete_and_in_rosbag2s_format():
    text = definition('geometry_msgs/msg/PoseStamped')
    blocks = text.split(SEPARATOR + '\n')
    names = [b.splitlines()[0] for b in blocks[1:]]
    assert names == ['MSG: std_msgs/msg/Header', 'MSG: geometry_msgs/msg/Pose',
                     'MSG: builtin_interfaces/msg/Time', 'MSG: geometry_msgs/msg/Point',
                     'MSG: geometry_msgs/msg/Quaternion']
    assert 'std_msgs/Header header' in blocks[0] and 'float64 w 1' in blocks[-1]


def test_dependencies_skip_constants_primitives_and_strip_arrays():
    text = 'byte OK=0\nstring<=8 name  # a bounded string\nKeyValue[] values\nfloat64[3] v\n' \
           'geometry_msgs/Point[<=4] points\nHeader header\n'
    assert dependencies(text, 'diagnostic_msgs') == [
        'diagnostic_msgs/msg/KeyValue', 'geometry_msgs/msg/Point', 'std_msgs/msg/Header']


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


def test_a_file_cut_short_keeps_the_chunks_already_written(tmp_path):
    path = tmp_path / 's.mcap'
    w = write(path, 40, close=False, flush_period=0.0)    # every message closes a chunk
    w._file.close()
    data = path.read_bytes()
    counts = []
    for frac in (0.5, 0.75, 0.9):                          # a crash anywhere in the file
        cut = tmp_path / f'cut{frac}.mcap'
        cut.write_bytes(data[:int(len(data) * frac)])
        messages, _, complete = read_session(cut)
        assert not complete
        counts.append(len(messages['/a']))
    # each cut keeps every chunk before it: about frac x 40 messages, none lost before the cut
    for frac, n in zip((0.5, 0.75, 0.9), counts):
        assert int(frac * 40) - 2 <= n < 40, (frac, n)
    assert counts == sorted(counts)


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
