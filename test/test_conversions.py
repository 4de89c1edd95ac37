import pytest
from builtin_interfaces.msg import Time
from numpy.testing import assert_allclose

from pd_teleop import quaternion as quat
from pd_teleop.ros.conversions import msg_to_pose, pose_to_msg


def test_round_trip_keeps_order_and_fields():
    xi = quat.from_axis_angle([1.0, 2.0, 3.0], 0.7)
    msg = pose_to_msg([0.1, -0.2, 0.3], xi, Time(sec=3, nanosec=5), 'local_world')
    assert msg.pose.orientation.w == pytest.approx(xi[0])
    assert msg.pose.orientation.z == pytest.approx(xi[3])
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == ('local_world', 3, 5)
    p, xi2 = msg_to_pose(msg)
    assert_allclose(p, [0.1, -0.2, 0.3])
    assert_allclose(xi2, xi)


def test_zero_quaternion_is_refused():
    # The ROS default orientation (w = 1) is valid; an all-zero quaternion is not.
    msg = pose_to_msg([0, 0, 0], [1, 0, 0, 0], Time(), 'w')
    msg.pose.orientation.w = 0.0
    with pytest.raises(ValueError, match='pose.orientation is not a unit'):
        msg_to_pose(msg)


def test_nan_position_is_refused():
    msg = pose_to_msg([0, 0, 0], [1, 0, 0, 0], Time(), 'w')
    msg.pose.position.y = float('nan')
    with pytest.raises(ValueError, match='position'):
        msg_to_pose(msg)
