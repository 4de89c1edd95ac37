"""Kinematics and gravity of one arm with Pinocchio, from its URDF.

Frames: the world frame is the URDF's ``base_link``; the end-effector frame is ``ee``
(the PHANTOM's wrist point with the stylus orientation). The Jacobian is the geometric
Jacobian of (2) with world-aligned axes, ``[v; omega] = J(q) q_dot`` with v the velocity of
the ``ee`` origin and omega the angular velocity, both in world coordinates
(``pinocchio.LOCAL_WORLD_ALIGNED``).

The Pinocchio model is built once and one ``pinocchio.Data`` is reused as workspace (one
object, one thread). Per sample: Pinocchio's in-place algorithms on it and one
``pinocchio.SE3ToXYZQUAT`` (Eigen's robust rotation-to-quaternion). The public methods
check q; ``pose_jacobian_checked`` and ``gravity_checked`` are the same computations for a
q the caller has checked (``SiteController.sense``).
"""
import math
from pathlib import Path

import numpy as np
import pinocchio as pin


def pose_of(M):
    """[p; xi] (7,) of the placement M (``pinocchio.SE3``): p [m], xi = [eta, beta], eta >= 0."""
    x, y, z, bx, by, bz, eta = pin.SE3ToXYZQUAT(M).tolist()
    if eta < 0.0:
        eta, bx, by, bz = -eta, -bx, -by, -bz
    return np.array((x, y, z, eta, bx, by, bz))


class ArmKinematics:
    """Pose, Jacobian and gravity torques of the arm of ``urdf`` (a path), end-effector frame
    ``ee_frame``."""

    def __init__(self, urdf, ee_frame='ee'):
        urdf = Path(urdf)
        if not urdf.is_file():
            raise FileNotFoundError(f'URDF not found: {urdf}')
        self.model = pin.buildModelFromUrdf(str(urdf))
        self.data = self.model.createData()
        if not self.model.existFrame(ee_frame):
            raise ValueError(f'URDF {urdf.name} has no frame {ee_frame!r}')
        self.ee_id = self.model.getFrameId(ee_frame)
        self.nq = self.model.nq
        self.joint_names = tuple(self.model.names[1:])
        self.effort_limit = np.array(self.model.effortLimit, dtype=float)
        self.lower = np.array(self.model.lowerPositionLimit, dtype=float)
        self.upper = np.array(self.model.upperPositionLimit, dtype=float)

    def check_q(self, q):
        """q as a float (nq,) array; ValueError on a wrong joint count or a non-finite angle."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f'expected {self.nq} joint positions, got shape {q.shape}')
        # a NaN or an infinity makes the sum non-finite; a finite sum needs no other test
        if not math.isfinite(np.add.reduce(q)) and not np.all(np.isfinite(q)):
            raise ValueError(f'joint positions must be finite, got {q}')
        return q

    def pose_jacobian(self, q):
        """(p, xi, J) at q [rad]: p (3,) [m] and xi (4,) [eta, beta] of ``ee`` in the world frame
        (eta >= 0; the caller makes it sign-continuous), J (6, nq) world-aligned."""
        x, J = self.pose_jacobian_checked(self.check_q(q))
        return x[:3], x[3:], J

    def pose_jacobian_checked(self, q):
        """``pose_jacobian`` for a q already checked (``check_q``): ([p; xi] (7,), J (6, nq)),
        each a new array (p = x[:3] [m], xi = x[3:], eta >= 0)."""
        model, data, ee = self.model, self.data, self.ee_id
        pin.computeJointJacobians(model, data, q)          # forward kinematics + joint Jacobians
        x = pose_of(pin.updateFramePlacement(model, data, ee))
        return x, pin.getFrameJacobian(model, data, ee, pin.LOCAL_WORLD_ALIGNED)

    def pose(self, q):
        """End-effector position (3,) [m] and orientation xi (4,) in the world frame."""
        q = self.check_q(q)
        pin.forwardKinematics(self.model, self.data, q)
        x = pose_of(pin.updateFramePlacement(self.model, self.data, self.ee_id))
        return x[:3], x[3:]

    def jacobian(self, q):
        """Geometric Jacobian (6, nq) of (2), world-aligned: [v; omega] = J q_dot."""
        q = self.check_q(q)
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee_id,
                                        pin.LOCAL_WORLD_ALIGNED).copy()

    def gravity(self, q):
        """Joint gravity torques g_bar(q) (nq,) [N m] of (1), from the URDF inertias."""
        return self.gravity_checked(self.check_q(q))

    def gravity_checked(self, q):
        """``gravity`` for a q already checked (``check_q``); a new (nq,) array [N m]."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()
