"""A simulated human hand and a remote environment (a stiff wall).

Both return the wrench [f; m] (6,) [N, N m] applied at the end-effector, world frame:
``u_h`` of (5) for the hand on the local arm and ``u_e`` for the wall on the remote arm.
They read the true end-effector twist (they are the physical world, not the controller).
"""
from dataclasses import dataclass

import numpy as np

from pd_teleop import quaternion as quat


def smooth_window(t, t_on, t_off, ramp):
    """0 before t_on and after t_off, 1 in between, with C1 cosine ramps of ``ramp`` s."""
    if t <= t_on or t >= t_off:
        return 0.0
    a = min(1.0, (t - t_on) / ramp, (t_off - t) / ramp)
    return 0.5 - 0.5 * np.cos(np.pi * a)


@dataclass
class HandParameters:
    """Spring-damper model of a hand holding the stylus (values typical of a relaxed grasp)."""

    K_p: float = 150.0      #: translational stiffness [N/m]
    B_p: float = 4.0        #: translational damping [N s/m]
    K_o: float = 1.5        #: rotational stiffness [N m/rad]
    B_o: float = 0.02       #: rotational damping [N m s/rad]
    t_on: float = 4.0       #: the hand grasps at [s]
    t_off: float = 22.0     #: and releases at [s]
    ramp: float = 1.0       #: the scripted path fades in/out over [s]
    amplitude: tuple = (0.04, 0.05, 0.03)  #: path amplitude per axis [m]
    frequency: float = 0.15  #: path frequency [Hz]
    angle: float = 0.35     #: orientation swing [rad]


class SimulatedHand:
    """A spring-damper hand coupled to a scripted target that moves the end-effector.

    The impedance is passive but the target moves, so the hand does net work on the arm, as a
    person does: the active operator of Section IV, not assumption A1. From ``t_on`` it holds
    the stylus where it is (anchor pose p0, xi0) and its target moves along a smooth Lissajous
    loop and a rotation swing, faded in and out at the anchor; from ``t_off`` it lets go
    (zero wrench). The wrench is

        f = K_p (p_target - p) + B_p (v_target - v),   m = K_o theta a + B_o (w_target - omega)

    with (theta, a) the axis-angle of xi_target (x) xi*, all in world coordinates.
    """

    def __init__(self, params=None):
        self.P = params or HandParameters()
        self._anchor = None

    def target(self, t):
        """Target pose (p (3,), xi (4,)) at time t; requires the anchor to be set."""
        P = self.P
        p0, xi0 = self._anchor
        w = smooth_window(t, P.t_on, P.t_off, P.ramp)
        s = t - P.t_on
        wt = 2 * np.pi * P.frequency * s
        A = np.asarray(P.amplitude)
        offset = A * np.array([np.sin(wt), np.sin(2 * wt), 1 - np.cos(wt)]) * w
        swing = quat.from_axis_angle([0.3, 1.0, 0.5], P.angle * w * np.sin(wt))
        return p0 + offset, quat.product(swing, xi0)

    def wrench(self, t, p, xi, twist):
        """u_h (6,) at time t for the end-effector pose (p, xi) and twist [v; omega]."""
        P = self.P
        if t < P.t_on:
            self._anchor = None
        if t < P.t_on or t >= P.t_off:
            return np.zeros(6)
        if self._anchor is None:
            self._anchor = (np.array(p, dtype=float), np.array(xi, dtype=float))
        h = 1e-4
        p_t, xi_t = self.target(t)
        p_n, xi_n = self.target(t + h)
        v_t = (p_n - p_t) / h
        xi_n = quat.continuous(xi_n, xi_t)
        w_t = 2.0 * quat.product(xi_n - xi_t, quat.conjugate(xi_t))[1:] / h  # world rate
        err = quat.continuous(quat.disparity(xi_t, xi), np.array([1.0, 0, 0, 0]))
        theta = quat.angle(err)
        n = np.linalg.norm(err[1:])
        rot = theta * err[1:] / n if n > 1e-12 else np.zeros(3)
        f = P.K_p * (p_t - p) + P.B_p * (v_t - twist[:3])
        m = P.K_o * rot + P.B_o * (w_t - twist[3:])
        return np.concatenate((f, m))


@dataclass
class Wall:
    """A stiff unilateral wall: a plane through ``point`` whose free side ``normal`` faces.

    The arm is inside when delta = -(p - point) . n > 0; the wall then pushes it out along n
    with K delta + B (inward speed), never pulling. u_e of (5) (M x_dd + ... = u_r - u_e) is
    the force the arm exerts on the wall, so the arm gets -u_e. Defaults: the plane
    x = 0.06 m facing -x, as drawn in the remote scene.
    """

    point: tuple = (0.06, 0.0, 0.0)   #: a point of the plane [m]
    normal: tuple = (-1.0, 0.0, 0.0)  #: unit normal toward the free side
    K: float = 3000.0                 #: stiffness [N/m]
    B: float = 5.0                    #: damping while in contact [N s/m]

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or not np.isclose(np.linalg.norm(n), 1.0):
            raise ValueError(f'wall normal must be a unit 3-vector, got {self.normal}')
        self._n, self._o = n, np.asarray(self.point, dtype=float)

    def penetration(self, p):
        """Depth of p inside the wall [m] (negative outside)."""
        return -float((np.asarray(p) - self._o) @ self._n)

    def u_e(self, p, twist):
        """u_e (6,) [N, N m] for end-effector position p and twist [v; omega]."""
        delta = self.penetration(p)
        out = np.zeros(6)
        if delta > 0.0:
            push = max(0.0, self.K * delta - self.B * float(twist[:3] @ self._n))
            out[:3] = -push * self._n
        return out
