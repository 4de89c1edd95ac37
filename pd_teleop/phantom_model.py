"""The paper's gravity model (16) of the PHANTOM devices, with the parameters of Table I.

(16) is written with the device's own joint angles: q3 is the absolute angle of the
parallelogram (forearm), q4, q5 the gimbal yaw and pitch. The URDFs of this package use a
serial chain with a relative elbow, ``q3_urdf = q3_device - q2_device``
(``device_to_urdf`` / ``urdf_to_device`` below).

How (16) relates to the URDF gravity (``test/test_kinematics.py``): its second row is the
shoulder torque of the *serial* chain (with the forearm and gimbal terms of the third), so
(16) gives serial-chain torques at device angles. In the arm's vertical plane (q4 = 0) rows
1-3 equal the URDF's gravity but for the small masses the table does not list (the URDF's
1 g gimbal rings); rows 4-5 approximate the gimbal terms (row 5 has cos q3 cos q5 for the
exact cos(q3 + q5)), and rows 2-3 ignore the gimbal yaw q4.

Row 4, a correction. The exact yaw gravity of the stylus (mass m3, COM lc3 along it) is
-g m3 lc3 sin q3 cos q5 sin q4 (the potential m3 g lc3 (cos q4 cos q5 sin q3 + sin q5 cos q3));
(16) prints +g m3 lc3 sin(q3 + q5) sin q4, the opposite sign, so compensating with it as
printed *adds* to the yaw gravity torque. Our yaw convention is not the cause: row 4 is odd
in q4, so reversing the yaw axis leaves it unchanged, and rows 3 and 5, which agree with the
URDF, fix the stylus direction. ``gravity_eq16`` applies ``ROW4_SIGN`` = -1
(``as_printed=True`` gives the paper's row). Over the joint ranges (20000 uniform samples,
``test/test_phantom.py``), (16) so corrected differs from the URDF gravity by at most
0.16 / 0.16 / 0.088 / 0.088 N m on rows 2 / 3 / 4 / 5 for the local device (0.11 / 0.11 /
0.062 / 0.061 N m for the remote): rows 2-3 up to about 1.8 m3 lc3 g (the ignored q4), rows
4-5 up to m3 lc3 g. As printed, row 4 differs by up to 2 m3 lc3 g (0.176 N m).
"""
from dataclasses import dataclass

import numpy as np

G = 9.81  #: gravity constant [m/s^2]
#: sign applied to row 4 of (16): its printed sign is the opposite of the yaw gravity (docstring)
ROW4_SIGN = -1.0

#: Joint names of the URDF/MJCF models, in order (URDF joints, MJCF joints and actuators).
JOINT_NAMES = ('waist', 'shoulder', 'elbow', 'gimbal_yaw', 'gimbal_pitch', 'gimbal_roll')
_SHOULDER, _ELBOW = 1, 2  # indices in JOINT_NAMES


def _joint_vector(q, what: str) -> np.ndarray:
    try:
        q = np.array(q, dtype=float)  # a copy: callers' arrays are never modified
    except (TypeError, ValueError) as e:
        raise ValueError(f'{what} must be 6 real joint angles [rad]: {e}') from None
    if q.shape != (len(JOINT_NAMES),):
        raise ValueError(f'{what} must have shape ({len(JOINT_NAMES)},), got {q.shape}')
    if not np.all(np.isfinite(q)):
        raise ValueError(f'{what} must be finite, got {q}')
    return q


def device_to_urdf(q_device) -> np.ndarray:
    """Model (URDF/MJCF) joint angles from the PHANTOM's own angles, shape (6,) [rad].

    q_urdf = q_device except q_urdf[2] = q_device[2] - q_device[1] (relative elbow).
    Example: device (0, 0.2, 0.5, 0, 0, 0) -> model (0, 0.2, 0.3, 0, 0, 0).
    Raises ValueError on a wrong shape or non-finite values.
    """
    q = _joint_vector(q_device, 'q_device')
    q[_ELBOW] -= q[_SHOULDER]
    return q


def urdf_to_device(q_urdf) -> np.ndarray:
    """PHANTOM joint angles from the model (URDF/MJCF) angles, shape (6,) [rad].

    q_device = q_urdf except q_device[2] = q_urdf[2] + q_urdf[1] (absolute parallelogram angle).
    Example: model (0, 0.2, 0.3, 0, 0, 0) -> device (0, 0.2, 0.5, 0, 0, 0).
    Raises ValueError on a wrong shape or non-finite values.
    """
    q = _joint_vector(q_urdf, 'q_urdf')
    q[_ELBOW] += q[_SHOULDER]
    return q


def urdf_to_device_torque(tau_urdf) -> np.ndarray:
    """PHANTOM joint torques (device angles) from model joint torques, shape (6,) [N m].

    With q_urdf = A q_device (A = I but A[2, 1] = -1), equal power tau_d . qd_d = tau_u . qd_u
    gives tau_device = A^T tau_urdf: tau_device[1] = tau_urdf[1] - tau_urdf[2], others equal.
    Example: model (0, 0.5, 0.2, 0, 0, 0) -> device (0, 0.3, 0.2, 0, 0, 0).
    """
    tau = _joint_vector(tau_urdf, 'tau_urdf')
    tau[_SHOULDER] -= tau[_ELBOW]
    return tau


#: R_world_from_HD: world x, y, z = HD z, x, y (docs/models.md)
R_WORLD_FROM_HD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class GravityParameters:
    """Table I of the paper: segment masses [kg], lengths [m], centres of mass [m]."""

    m1: float
    m2: float
    m3: float
    l1: float
    l2: float
    l3: float
    lc1: float
    lc2: float
    lc3: float


#: PHANTOM Premium 1.5 (local robot), Table I.
TABLE_I_LOCAL = GravityParameters(m1=0.0056, m2=0.005, m3=0.09, l1=0.21, l2=0.21, l3=0.1,
                                  lc1=0.105, lc2=0.21, lc3=0.1)
#: PHANTOM Premium 1.5 High Force (remote robot), Table I.
TABLE_I_REMOTE = GravityParameters(m1=0.026, m2=0.01, m3=0.09, l1=0.21, l2=0.21, l3=0.07,
                                   lc1=0.105, lc2=0.21, lc3=0.07)


def gravity_eq16(q_device, P, g=G, as_printed=False):
    """Gravity torques (16) [N m], shape (6,), at device angles q_device (6,) [rad].

    Row 4 with its sign corrected (``ROW4_SIGN``, module docstring) unless ``as_printed``.
    """
    q1, q2, q3, q4, q5, q6 = np.asarray(q_device, dtype=float)
    row4 = 1.0 if as_printed else ROW4_SIGN
    return g * np.array([
        0.0,
        (P.m1 * P.lc1 + P.m2 * P.l1 + P.m3 * P.l1) * np.cos(q2)
        + (P.m2 * P.lc2 + P.m3 * P.l2) * np.sin(q3) + P.m3 * P.l3 * np.cos(q3 + q5),
        (P.m2 * P.l2 + P.m3 * P.l2) * np.sin(q3) + P.m3 * P.lc3 * np.cos(q3 + q5),
        row4 * P.m3 * P.lc3 * np.sin(q3 + q5) * np.sin(q4),
        P.m3 * P.lc3 * np.cos(q3) * np.cos(q5),
        0.0,
    ])


def gravity_eq16_urdf(q_urdf, P, g=G, as_printed=False):
    """(16) evaluated at URDF joint angles q_urdf (6,) (relative elbow) [N m]; row 4 corrected
    unless ``as_printed``."""
    return gravity_eq16(urdf_to_device(q_urdf), P, g, as_printed)
