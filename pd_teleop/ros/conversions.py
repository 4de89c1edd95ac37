"""Message <-> array conversions: the one place ROS messages meet the math.

Poses travel as ``geometry_msgs/PoseStamped`` (position in metres, orientation with named
fields x, y, z, w); inside the package they are ``p`` (3,) and ``xi = [eta, bx, by, bz]``.
Twists and wrenches are ``[v; omega]`` and ``[f; m]`` (6,); joint states are read by joint
name. Incoming messages are validated: a non-finite value, a non-unit quaternion or a
missing joint raises ValueError naming the field, and nothing is normalised silently.
"""
import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped

from pd_teleop import quaternion as quat


def pose_to_msg(p, xi, stamp, frame_id):
    """PoseStamped from position p (3,) [m] and unit quaternion xi (4,); stamp a Time msg."""
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    pos, ori = msg.pose.position, msg.pose.orientation
    pos.x, pos.y, pos.z = (float(v) for v in p)
    ori.w, ori.x, ori.y, ori.z = (float(v) for v in xi)
    return msg


def msg_to_pose(msg):
    """(p (3,), xi (4,)) from a PoseStamped; ValueError on non-finite or non-unit values."""
    pos, ori = msg.pose.position, msg.pose.orientation
    p = np.array([pos.x, pos.y, pos.z], dtype=float)
    if not np.all(np.isfinite(p)):
        raise ValueError(f'pose.position must be finite, got {p}')
    xi = quat.check_unit([ori.w, ori.x, ori.y, ori.z], 'pose.orientation')
    return p, xi


def twist_to_msg(twist, stamp, frame_id):
    """TwistStamped from [v; omega] (6,) [m/s, rad/s]."""
    msg = TwistStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    lin, ang = msg.twist.linear, msg.twist.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = (float(v) for v in twist)
    return msg


def msg_to_wrench(msg):
    """[f; m] (6,) [N, N m] from a WrenchStamped; ValueError on a non-finite value."""
    f, m = msg.wrench.force, msg.wrench.torque
    w = np.array([f.x, f.y, f.z, m.x, m.y, m.z], dtype=float)
    if not np.all(np.isfinite(w)):
        raise ValueError(f'non-finite values {w}')
    return w


def joint_values(msg, field, names):
    """A JointState field ('position' or 'effort') as an array in the order ``names``.

    Joints are matched by name (any order, extra joints ignored). ValueError with the
    reason if the field and the names differ in length, a joint is missing or a value is
    not finite.
    """
    values = getattr(msg, field)
    if len(values) != len(msg.name):
        raise ValueError(f'{len(msg.name)} names but {len(values)} {field} values')
    index = {n: i for i, n in enumerate(msg.name)}
    missing = [n for n in names if n not in index]
    if missing:
        raise ValueError(f'joints {missing} missing (got {list(msg.name)})')
    out = np.array([values[index[n]] for n in names], dtype=float)
    if not np.all(np.isfinite(out)):
        raise ValueError(f'non-finite {field} {out}')
    return out
