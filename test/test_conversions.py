import pytest
from builtin_interfaces.msg import Time
from numpy.testing import assert_allclose

from pd_teleop import quaternion as quat
from pd_teleop.ros.conversions import pose_from_cdr, pose_to_msg


def test_round_trip_keeps_order_and_fields():
    from rclpy.serialization import serialize_message
    xi = quat.from_axis_angle([1.0, 2.0, 3.0], 0.7)
    msg = pose_to_msg([0.1, -0.2, 0.3], xi, Time(sec=3, nanosec=5), 'local_world')
    assert msg.pose.orientation.w == pytest.approx(xi[0])
    assert msg.pose.orientation.z == pytest.approx(xi[3])
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == ('local_world', 3, 5)
    stamp, frame_id, p, xi2 = pose_from_cdr(serialize_message(msg))
    assert (stamp, frame_id) == (3_000_000_005, 'local_world')
    assert_allclose(p, [0.1, -0.2, 0.3])
    assert_allclose(xi2, xi)


# --- PoseStamped as CDR bytes (the servo thread's path), against rclpy.serialization ------------
FRAMES = ['', 'w', 'world', 'abcdefg', 'abcdefgh', 'local_world', 'wörld']


def _padding(frame_id):
    """Byte offsets of the CDR padding (rclpy leaves it uninitialised: not compared)."""
    end = 16 + len(frame_id.encode()) + 1
    return set(range(end, end + (-(end - 4) % 8)))


@pytest.mark.parametrize('frame_id', FRAMES)
def test_pose_cdr_is_the_bytes_rclpy_serialises(frame_id):
    from rclpy.serialization import deserialize_message, serialize_message
    from geometry_msgs.msg import PoseStamped
    from pd_teleop.ros.conversions import PoseCdr
    xi = quat.from_axis_angle([1.0, -2.0, 0.5], 2.2)
    ours = PoseCdr(frame_id).pack([0.1, -0.2, 0.3], xi, 1_700_000_123_456_789_012)
    theirs = serialize_message(pose_to_msg([0.1, -0.2, 0.3], xi, Time(sec=1_700_000_123,
                                                                        nanosec=456_789_012), frame_id))
    assert len(ours) == len(theirs)
    pad = _padding(frame_id)
    assert all(ours[i] == theirs[i] for i in range(len(ours)) if i not in pad)
    assert all(ours[i] == 0 for i in pad)
    back = deserialize_message(ours, PoseStamped)
    assert back.header.frame_id == frame_id and back.header.stamp.nanosec == 456_789_012
    o = back.pose.orientation
    assert_allclose([o.w, o.x, o.y, o.z], xi, rtol=0, atol=0)


@pytest.mark.parametrize('frame_id', FRAMES)
def test_pose_from_cdr_reads_what_rclpy_serialises(frame_id):
    from rclpy.serialization import serialize_message
    xi = quat.from_axis_angle([0.3, 0.2, -1.0], -1.1)
    data = serialize_message(pose_to_msg([1.5, -0.25, 3e-3], xi, Time(sec=-3, nanosec=999_999_999),
                                         frame_id))
    stamp, fid, p, xi2 = pose_from_cdr(data)
    assert (stamp, fid) == (-3 * 10 ** 9 + 999_999_999, frame_id)
    assert p == (1.5, -0.25, 3e-3) and xi2 == tuple(xi)


def test_pose_from_cdr_reads_big_endian_too():
    import struct
    data = (b'\x00\x00\x00\x00' + struct.pack('>iII', 4, 5, 2) + b'w\x00' + b'\x00' * 2
            + struct.pack('>7d', 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0))
    assert pose_from_cdr(data) == (4_000_000_005, 'w', (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize('mangle, match', [
    (lambda b: b[:-1], 'expected'),                       # truncated
    (lambda b: b + b'\x00' * 8, 'expected'),              # bytes left over
    (lambda b: b'\x00\x06' + b[2:], 'not a CDR'),         # XCDR2: not what ROS 2 Jazzy sends
    (lambda b: b[:12] + b'\xff\xff\x00\x00' + b[16:], 'does not fit'),  # frame_id past the end
    (lambda b: b[:21] + b'x' + b[22:], 'does not fit'),   # the frame_id's NUL overwritten
    (lambda b: b[:8] + b'\x00\xca\x9a\x3b' + b[12:], 'nanosec'),        # nanosec = 1e9
    (lambda b: b[:10], 'not a CDR'),
])
def test_pose_from_cdr_refuses_what_is_no_pose(mangle, match):
    from pd_teleop.ros.conversions import PoseCdr, pose_from_cdr
    good = PoseCdr('world').pack([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], 0)
    with pytest.raises(ValueError, match=match):
        pose_from_cdr(mangle(good))


# --- the other messages of a servo loop as CDR bytes (CdrTemplate), against rclpy --------------
def _same_bytes(ours, theirs, padding):
    """ours == rclpy's bytes except at our padding (rclpy leaves it uninitialised, ours is 0).

    rclpy's ``serialize_message`` may end with a few bytes past the message (its buffer is
    sized by an estimate that counts an alignment for each empty sequence): the message is
    the first len(ours) bytes, which a strict reader (``deserialize_message``) then reads.
    """
    assert len(theirs) - len(ours) in range(0, 17), (len(ours), len(theirs))
    bad = [i for i in range(len(ours)) if i not in padding and ours[i] != theirs[i]]
    assert not bad, f'bytes differ at {bad}: ours {ours.hex()}, rclpy {theirs.hex()}'
    assert all(ours[i] == 0 for i in padding)


@pytest.mark.parametrize('frame_id', FRAMES)
def test_twist_cdr_is_the_bytes_rclpy_serialises(frame_id):
    from geometry_msgs.msg import TwistStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from pd_teleop.ros.conversions import twist_cdr
    values = [0.1, -2.0, 3e-5, 4.0, -5.5, 6.25]
    template = twist_cdr(frame_id)
    ours = template.pack(values, 1_700_000_123_456_789_012)
    msg = TwistStamped()
    msg.header.stamp, msg.header.frame_id = Time(sec=1_700_000_123, nanosec=456_789_012), frame_id
    t = msg.twist
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = values
    _same_bytes(ours, serialize_message(msg), template.padding)
    back = deserialize_message(ours, TwistStamped)
    assert back.header.frame_id == frame_id and back.twist.angular.z == 6.25


NAMES = [['waist'], ['j1', 'joint_two', 'x', 'abc', 'abcd', 'wrist_3'],
         ['a' * 7, 'b' * 8, 'c' * 9, 'ö', 'e', 'f']]


@pytest.mark.parametrize('names', NAMES)
@pytest.mark.parametrize('fields', [('position',), ('effort',), ('position', 'effort'),
                                    ('position', 'velocity', 'effort')])
def test_joint_state_cdr_is_the_bytes_rclpy_serialises(names, fields):
    import numpy as np
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    from pd_teleop.ros.conversions import joint_state_cdr
    n = len(names)
    values = {f: [0.5 * i - k for i in range(n)] for k, f in enumerate(fields)}
    template = joint_state_cdr(names, fields, 'base')
    ours = template.pack(np.concatenate([values[f] for f in fields]), 5_000_000_007)
    msg = JointState(name=names)
    msg.header.stamp, msg.header.frame_id = Time(sec=5, nanosec=7), 'base'
    for f in fields:
        setattr(msg, f, values[f])
    _same_bytes(ours, serialize_message(msg), template.padding)
    back = deserialize_message(ours, JointState)
    assert list(back.name) == names and (back.header.stamp.sec, back.header.stamp.nanosec) == (5, 7)
    for f in ('position', 'velocity', 'effort'):
        assert list(getattr(back, f)) == values.get(f, [])


@pytest.mark.parametrize('label, size', [('', 1), ('a', 5), ('local:kinetic,filter,W', 6),
                                         ('remote:' + 'x' * 40, 3)])
def test_float64_array_cdr_is_the_bytes_rclpy_serialises(label, size):
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from pd_teleop.ros.conversions import float64_array_cdr
    values = [float(i) - 0.5 for i in range(size)]
    template = float64_array_cdr(label, size)
    ours = template.pack(values)
    msg = Float64MultiArray(data=values)
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=size)]
    _same_bytes(ours, serialize_message(msg), template.padding)
    back = deserialize_message(ours, Float64MultiArray)
    assert list(back.data) == values and back.layout.dim[0].label == label


def test_cdr_templates_refuse_a_wrong_count_or_field():
    from pd_teleop.ros.conversions import joint_state_cdr, twist_cdr
    with pytest.raises(ValueError, match='5 values for a message of 6'):
        twist_cdr('w').pack([0.0] * 5, 0)
    with pytest.raises(ValueError, match='needs its stamp_ns'):
        twist_cdr('w').pack([0.0] * 6)
    with pytest.raises(ValueError, match='fields must be'):
        joint_state_cdr(['a'], ('positions',))
    with pytest.raises(ValueError, match='fields must be'):
        joint_state_cdr(['a'], ())
    with pytest.raises(ValueError, match='in that order'):
        joint_state_cdr(['a'], ('effort', 'position'))        # values would be swapped
