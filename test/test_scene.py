"""The arms' frames for TF (``pd_teleop.scene``), their messages (``ros.conversions``,
``ros.scene``) and the ``tf2_msgs/msg/TFMessage`` schema and hash (``recording.msgdef``)."""
import copy
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from pd_teleop.defaults import BASE_IN_WORLD, ROLES, URDF
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.quaternion import to_matrix
from pd_teleop.recording.msgdef import blocks, definition, msg_text, type_hash
from pd_teleop.resources import data_path
from pd_teleop.ros.conversions import pose_to_msg, tf_message_cdr, tf_values
from pd_teleop.ros.scene import SceneFeed
from pd_teleop.scene import ArmFrames

RNG = np.random.default_rng(21)


def text(role):
    return data_path('urdf', URDF[role]).read_text()


def homogeneous(x):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = to_matrix(x[3:]), x[:3]
    return T


def compose(transforms, child):
    tree = {c: (p, homogeneous(x)) for p, c, x in transforms}
    T = np.eye(4)
    while child != 'world':
        parent, M = tree[child]
        T, child = M @ T, parent
    return T


@pytest.mark.parametrize('role', ROLES)
def test_the_chain_of_transforms_is_the_forward_kinematics(role):
    """world -> <role>/ee composed from static + moving(q) equals the base placement plus
    ArmKinematics' pose at q (its own model, from the file), over random configurations."""
    frames = ArmFrames(text(role), f'{role}/', BASE_IN_WORLD[role])
    kin = ArmKinematics(data_path('urdf', URDF[role]))
    assert frames.joint_names == kin.joint_names
    assert [c for _, c, _ in frames.static] == [f'{role}/base_link', f'{role}/ee',
                                                 f'{role}/stylus_tip']
    assert frames.moving_pairs[0] == (f'{role}/base_link', f'{role}/turret')
    assert frames.moving_pairs[-1] == (f'{role}/gimbal_pitch_link', f'{role}/stylus')
    for q in RNG.uniform(kin.lower, kin.upper, (50, kin.nq)):
        T = compose(frames.static + frames.moving(q), f'{role}/ee')
        p, xi = kin.pose(q)
        np.testing.assert_allclose(T[:3, 3], np.add(BASE_IN_WORLD[role], p), rtol=0, atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], to_matrix(xi), rtol=0, atol=1e-12)
        seg = frames.segments(q)
        assert seg.shape == (8, 2, 3)
        np.testing.assert_allclose(seg[-2, 1], T[:3, 3], atol=1e-12)       # stylus -> ee


def test_a_text_that_is_no_urdf_is_refused():
    with pytest.raises(ValueError, match='not a URDF Pinocchio can read'):
        ArmFrames('<robot name="x"><link', 'local/', (0, 0, 0))


def test_tf_message_cdr_equals_an_independent_serialiser():
    """The package's TFMessage bytes against rosbags' CDR serialiser, byte for byte."""
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = {n.rsplit('/', 1)[-1]: ts.types[n] for n in (
        'tf2_msgs/msg/TFMessage', 'geometry_msgs/msg/TransformStamped', 'std_msgs/msg/Header',
        'builtin_interfaces/msg/Time', 'geometry_msgs/msg/Transform',
        'geometry_msgs/msg/Vector3', 'geometry_msgs/msg/Quaternion')}
    frames = ArmFrames(text('remote'), 'remote/', BASE_IN_WORLD['remote'])
    for transforms in (frames.static, frames.moving(RNG.uniform(-0.5, 0.5, 6))):
        stamp = 1_700_000_000_123_456_789
        ours = tf_message_cdr([t[:2] for t in transforms]).pack(tf_values(transforms), stamp)
        msg = T['TFMessage'](transforms=[T['TransformStamped'](
            header=T['Header'](stamp=T['Time'](sec=stamp // 10**9, nanosec=stamp % 10**9),
                               frame_id=p), child_frame_id=c,
            transform=T['Transform'](translation=T['Vector3'](x=x[0], y=x[1], z=x[2]),
                                     rotation=T['Quaternion'](x=x[4], y=x[5], z=x[6], w=x[3])))
            for p, c, x in transforms])
        assert ours == bytes(ts.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'))


def rihs01(description):
    """rosidl's type hash of a type description (``rosidl_generator_type_description``):
    sha256 of its JSON without default values, separators ', ' and ': ', keys in order."""
    d = copy.deepcopy(description)
    for td in [d['type_description']] + d['referenced_type_descriptions']:
        for f in td['fields']:
            del f['default_value']
    return 'RIHS01_' + hashlib.sha256(json.dumps(d, separators=(', ', ': ')).encode()).hexdigest()


def test_the_tfmessage_schema_and_hash_are_rosbag2s():
    """The schema: the bundled one-line .msg, then TransformStamped's tree by rosbag2's walk;
    the hash: rosidl's algorithm, which gives the installed TransformStamped's own hash, on
    TFMessage's description (a sequence of TransformStamped: type id 145)."""
    parts = blocks(definition('tf2_msgs/msg/TFMessage'))
    assert parts[0] == ('', 'geometry_msgs/TransformStamped[] transforms\n')
    assert [n for n, _ in parts[1:]] == [
        'geometry_msgs/TransformStamped', 'geometry_msgs/Transform', 'geometry_msgs/Quaternion',
        'geometry_msgs/Vector3', 'std_msgs/Header', 'builtin_interfaces/Time']
    assert all(body == msg_text(n) for n, body in parts[1:])
    stamped = json.loads((Path(sys.prefix) / 'share/geometry_msgs/msg/TransformStamped.json')
                         .read_text())
    assert rihs01(stamped['type_description_msg']) == stamped['type_hashes'][0]['hash_string']
    own = stamped['type_description_msg']
    tf = {'type_description': {'type_name': 'tf2_msgs/msg/TFMessage', 'fields': [{
        'name': 'transforms', 'type': {'type_id': 145, 'capacity': 0, 'string_capacity': 0,
                                       'nested_type_name': 'geometry_msgs/msg/TransformStamped'},
        'default_value': ''}]}, 'referenced_type_descriptions': sorted(
            own['referenced_type_descriptions'] + [own['type_description']],
            key=lambda t: t['type_name'])}
    assert type_hash('tf2_msgs/msg/TFMessage') == rihs01(tf)
    marker = json.loads((Path(sys.prefix) / 'share/visualization_msgs/msg/Marker.json').read_text())
    assert type_hash('visualization_msgs/msg/Marker') == marker['type_hashes'][0]['hash_string']
    assert type_hash('no_such_msgs/msg/Nothing') == ''


def test_an_installed_tf2_msgs_comes_before_the_bundled_text(tmp_path, monkeypatch):
    (tmp_path / 'share/tf2_msgs/msg').mkdir(parents=True)
    (tmp_path / 'share/tf2_msgs/msg/TFMessage.msg').write_text('# installed\n'
                                                               'geometry_msgs/TransformStamped[] transforms\n')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    assert definition('tf2_msgs/msg/TFMessage').startswith('# installed\n')


def joint_state(names, q, stamp_ns):
    msg = JointState(name=list(names), position=[float(v) for v in q])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    return serialize_message(msg)


def test_the_feed_makes_tf_static_tf_and_markers_and_refuses_what_it_cannot_read():
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    decode = DecoderFactory().decoder_for('cdr', Schema(
        id=1, name='tf2_msgs/msg/TFMessage', encoding='ros2msg',
        data=definition('tf2_msgs/msg/TFMessage').encode()))
    logged = []
    feed = SceneFeed(logged.append)
    assert set(feed.inputs) == {f'/{s}/{t}' for s in ROLES
                                for t in ('robot_description', 'controller/joint_state', 'pose')}
    names = ArmKinematics(data_path('urdf', URDF['local'])).joint_names
    assert feed.offer('/local/controller/joint_state', joint_state(names, [0] * 6, 1), 5) == []
    (static,) = [d for t, d in feed.offer('/local/robot_description',
                                          serialize_message(String(data=text('local'))), 7)]
    (static,) = [decode(d) for t, d in feed.offer('/remote/robot_description',
                                                  serialize_message(String(data=text('remote'))), 9)]
    assert {t.child_frame_id for t in static.transforms} == {
        f'{s}/{n}' for s in ROLES for n in ('base_link', 'ee', 'stylus_tip')}
    pose = serialize_message(pose_to_msg([0.01, 0.02, 0.03], [1.0, 0, 0, 0], JointState().header.stamp,
                                         'world'))
    assert feed.offer('/remote/pose', pose, 10) == []                 # the local site's peer
    made = feed.offer('/local/controller/joint_state', joint_state(names, [0.1] * 6, 123), 11)
    assert [t for t, _ in made] == ['/tf', '/local/peer_pose_marker']
    tf = decode(made[0][1])
    assert [t.header.stamp.nanosec for t in tf.transforms] == [123] * 6
    assert feed.offer('/local/controller/joint_state', joint_state(names[:5], [0.1] * 5, 1), 12) == []
    assert feed.offer('/local/controller/joint_state', joint_state(names[:5], [0.1] * 5, 1), 13) == []
    assert feed.offer('/remote/robot_description', serialize_message(String(data='no')), 14) == []
    assert feed.refused == {'/local/controller/joint_state': 2, '/remote/robot_description': 1}
    assert len(logged) == 2 and 'missing' in logged[0] and 'not a URDF' in logged[1]
    assert feed.offer('/local/controller/energy', b'', 15) == []


def test_plot_session_draws_both_arms_at_the_moments_of_the_timeline(tmp_path):
    """arm_moments: each site's recorded joint state nearest each moment, drawn with the
    recorded URDF (segments as ArmFrames gives them); arms.png written; [] without them."""
    from types import SimpleNamespace as NS
    from pd_teleop.figures import arms_figure
    from pd_teleop.recording.plot_session import arm_moments
    t0 = 100.0
    msgs, q_of = {}, {}
    for role in ROLES:
        names = ArmKinematics(data_path('urdf', URDF[role])).joint_names
        q_of[role] = lambda t: [0.2 * np.sin(t + j) for j in range(6)]
        msgs[f'/{role}/robot_description'] = [(0, 0, NS(data=text(role)))]
        msgs[f'/{role}/controller/joint_state'] = [
            (0, 0, NS(header=NS(stamp=NS(sec=int(t0 + t), nanosec=int(round((t % 1) * 1e9)))),
                      name=list(reversed(names)), position=list(reversed(q_of[role](t)))))
            for t in np.arange(0.0, 30.0, 0.01)]
    rec = {'config': {'t_on': 1.5, 'human': True, 'human_t_on': 4.0, 'human_t_off': 22.0},
           't': np.arange(0.0, 25.0, 0.001)}
    moments = arm_moments(msgs, rec, t0)
    assert [m[0] for m in moments] == ['apart, t = 0.5 s', 'coupled, t = 2.5 s',
                                       'under the human, t = 13.0 s', 'end, t = 25.0 s']
    for (_, chains), when in zip(moments, (0.5, 2.5, 13.0, 24.999)):
        for role in ROLES:
            frames = ArmFrames(text(role), f'{role}/', BASE_IN_WORLD[role])
            np.testing.assert_allclose(chains[role], frames.segments(q_of[role](round(when, 2))),
                                       atol=1e-9)
    assert arms_figure(moments, tmp_path / 'arms.png').stat().st_size > 10_000
    assert arm_moments({k: v for k, v in msgs.items() if 'remote/robot' not in k}, rec, t0) == []
