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
