"""The P+d controller (12)-(13) of the paper and the energy V of its proof.

Gains per axis
--------------
Each gain of (12) is a pair (position, orientation): k = (k_p [N/m], k_o [N m]) acts as
K = diag(k_p I3, k_o I3) on e_ij, d = (d_p [N s/m], d_o [N m s]) as D = diag(d_p I3, d_o I3)
on Psi y_dot (``gain_pair``; one value is the paper's scalar, k_p = k_o). The proof of
Proposition 1 goes through term by term with V_i = 1/2 (x_dot^T M_i x_dot + y_dot^T D'_i
y_dot), D'_i = diag(d_p I3, d_o I4) (``filter_weights``), for any d_p, d_o > 0; its cross
terms cancel in V = V_l + a V_r + W only if one a serves both axes, a = k_p,l/k_p,r =
k_o,l/k_o,r: the two sites' stiffnesses proportional (``lyapunov_V`` is NaN otherwise; the
linearised analysis, ``pd_teleop.stability``, holds either way).

Sign convention, derived from the paper's models
------------------------------------------------
The paper writes the two sites with opposite signs because of how (1)/(5) place the
control action:

    local  (1): M q_dd + C q_d + g_bar = tau_h - tau_l,    tau_l = J_l^T u_l
    remote (1): M q_dd + C q_d + g_bar = tau_r - tau_e,    tau_r = J_r^T u_r

so the torque the local *actuators* apply is -tau_l and the remote's is +tau_r. With (12),

    u_l =  k_l e_lr + d_l Psi_l y_dot_l - g_l,      u_r = -k_r e_rl - d_r Psi_r y_dot_r + g_r,

and g_i = (J_i^dagger)^T g_bar_i (so J_i^T g_i = g_bar_i for a non-singular J_i), both
actuator torques take one form:

    tau_i = J_i^T ( -k_i e_ij - d_i Psi_i y_dot_i ) + g_bar_i(q_i),     (i, j) = (l, r), (r, l)

which ``coupling_torques`` (the J^T term) and ``limit_torques`` (adding g_bar within the
torque limits) compute for either site. The gravity term is applied in
joint space (g_bar directly) rather than through (J^dagger)^T, which is the same away from
singularities and stays bounded at them. No velocity is used anywhere: y_dot comes from the
filter (11).

One orientation hemisphere for the pair
---------------------------------------
The orientation part of e_ij is (10)'s beta~ times g(eta~) (``quaternion.hemisphere``):
exactly (10) for disparities below 174 deg, and the same for either sign of a quaternion,
so both sites compute opposite errors from any pair of poses (``law_error``), whatever
sign each holds and whenever each (re)engaged. The spring's potential is then
W = 1/2 k |p~|^2 + 2 k (1 - G(eta~)) (``coupling_energy``), the proof's W wherever g = 1.

Cost of a sample
----------------
``Psi``, ``coupling_wrench`` and ``coupling_torques`` are the law written as the paper
writes it (the reference the tests hold the servo path to). ``SiteController`` evaluates the
same expressions per sample without building Psi: the pose error (10) and
Psi(xi) y_dot = [y_dot_v; 1/2 U(xi)^T y_dot_w] with U(xi)^T w = -beta w_0 + eta w_v + beta x w_v
are a few scalar products, then one product with J. Everything that can be checked once
(gains, limits, which kinematics calls are safe to skip checks on) is checked when it is set;
per sample only the untrusted inputs are (q, the peer pose), each with one reduction whose
failure falls back to the exact test and its message.
"""
import math
from dataclasses import dataclass

import numpy as np

from . import quaternion as quat
from .defaults import check_role
from .filter import VelocityFilter, as_lambda
from .limits import limit_torques, limited
from .quaternion import HEMISPHERE_BAND

_NAN4 = np.full(4, np.nan)    # xi_peer of a decoupled sample (copied, never handed out)


def Psi(xi):
    """Psi(xi) of (13), shape (6, 7): [[I3, 0_3x4], [0_3x3, 1/2 U(xi)^T]]."""
    out = np.zeros((6, 7))
    out[:3, :3] = np.eye(3)
    out[3:, 3:] = 0.5 * quat.U(xi).T
    return out


def law_error(p_i, xi_i, p_j, xi_j):
    """The law's pose error (6,): [p_i - p_j; g(eta~) beta~_ij], (10) with one hemisphere
    for the pair (module docstring); p_* [m] (3,), xi_* unit quaternions (4,)."""
    e = quat.pose_error(p_i, xi_i, p_j, xi_j)
    e[3:] *= quat.hemisphere(float(quat.disparity(xi_i, xi_j)[0]))
    return e


def gain_pair(name, value):
    """A gain of (12) per axis, (position, orientation) as two floats, from one value (the
    paper's scalar: both) or two; ValueError unless each is finite and > 0."""
    v = np.asarray(value, dtype=float).ravel()
    if v.size not in (1, 2) or not np.all(np.isfinite(v) & (v > 0.0)):
        raise ValueError(f'gain {name} must be one or two (position, orientation) finite values '
                         f'> 0, got {value!r}')
    return (float(v[0]), float(v[-1]))


def as_pair(value):
    """One value or a pair (position, orientation) as a pair (2,) array, unchecked."""
    return np.broadcast_to(np.asarray(value, dtype=float).ravel(), (2,))


def axis_gains(pair):
    """(6,) diag of K or D from one value or a pair (position, orientation), on [p; beta]."""
    return np.repeat(as_pair(pair), 3)


def filter_weights(d):
    """(7,) diag of D' = diag(d_p I3, d_o I4): the damping on the filter output y_dot (11)."""
    return np.repeat(as_pair(d), (3, 4))


def law_12(role, e_ij, y_dot, xi, k, d, g=None):
    """The controller (12) exactly as the paper writes it: u_i (6,) [N; N m].

        u_l =  k_l e_lr + d_l Psi_l y_dot_l - g_l        (role 'local')
        u_r = -k_r e_rl - d_r Psi_r y_dot_r + g_r        (role 'remote')

    e_ij (6,) pose error (10) [m; -]; y_dot (7,) filter output (11); xi (4,) own orientation;
    k, d: gains (``gain_pair``) [N/m, N m], [N s/m, N m s]; g (6,) the operational-space
    gravity g_i of (5) (None: zero). The actuators apply -u_l at the local site and +u_r at the remote one
    (module docstring), so both apply ``coupling_wrench`` when g = 0.
    """
    u = coupling_wrench(e_ij, y_dot, xi, k, d)
    if g is not None:
        u = u + np.asarray(g, dtype=float)
    return -u if check_role(role) == 'local' else u


def coupling_wrench(e_ij, y_dot, xi, k, d):
    """The wrench the actuators of either site apply, -K e_ij - D Psi(xi) y_dot (6,) [N; N m].

    The coupling part of (12) with the actuator sign (``law_12``); world frame, at ``ee``;
    k, d: gains per axis (``gain_pair``).
    """
    return -axis_gains(k) * e_ij - axis_gains(d) * (Psi(xi) @ y_dot)


def coupling_torques(J, e_ij, y_dot, xi, k, d):
    """Coupling part of the actuator torques (3), J^T(-K e_ij - D Psi(xi) y_dot) [N m], (n,).

    J (6, n) world-aligned Jacobian of (2); the other arguments as in ``coupling_wrench``.
    """
    return J.T @ coupling_wrench(e_ij, y_dot, xi, k, d)


@dataclass(slots=True)
class StepResult:
    """What one servo step computed (all world-frame, SI)."""

    tau: np.ndarray        #: (n,) commanded joint torques, within the limits [N m]
    tau_raw: np.ndarray    #: (n,) torques of the law before limiting [N m]
    alpha: float           #: scale applied to the coupling torque by the limits (1: none)
    p: np.ndarray          #: (3,) own end-effector position [m]
    xi: np.ndarray         #: (4,) own orientation, sign-continuous
    xi_peer: np.ndarray    #: (4,) peer orientation as used (sign-continuous)
    e: np.ndarray          #: (6,) pose error e_ij of (10), zeros when decoupled
    y_dot: np.ndarray      #: (7,) filter output
    coupled: bool          #: whether the coupling terms were applied

    @property
    def saturated(self):
        """True when a torque limit changed the law's torque (coupling scaled or a joint clipped)."""
        return self.alpha < 1.0 or not np.array_equal(self.tau, self.tau_raw)


class SiteController:
    """One site's controller: filter (11), law (12)-(13), torque limits. No ROS, no velocity.

    A servo sample is ``sense(q)`` (pose, Jacobian, sign-continuous quaternion, filter,
    gravity; returns the pose to send to the peer) then ``act(p_peer, xi_peer)`` (law and
    limits); ``step`` does both. With ``p_peer=None`` (no peer pose, or coupling off) the
    torque is gravity compensation only while the filter keeps running, so the coupling can
    be switched on later without resetting it.

    Parameters
    ----------
    arm : ``ArmKinematics`` (or anything with ``pose_jacobian(q)`` and ``gravity(q)``).
    role : 'local' or 'remote' (only names the site; both use the same law).
    k, d : gains of (12), per axis (``gain_pair``). Lambda : filter rates (scalar or 7) [1/s].
    dt : sample time [s].
    tau_max : (n,) joint torque limits [N m]; see ``limit_torques``.
    gravity : callable q -> g_bar (n,); defaults to ``arm.gravity``.
    """

    def __init__(self, arm, role, k, d, Lambda, dt, tau_max, gravity=None):
        self.arm = arm
        self.role = check_role(role)
        self.k = gain_pair('k', k)        #: (k_p, k_o) [N/m, N m]
        self.d = gain_pair('d', d)        #: (d_p, d_o) [N s/m, N m s]
        self.filter = VelocityFilter(Lambda, dt)
        self.set_tau_max(tau_max)
        self.gravity = gravity if gravity is not None else arm.gravity
        # ArmKinematics checks q once per sample (check_q) and then runs unchecked calls;
        # any other arm (a test double) is called through pose_jacobian and gravity.
        self._checked = all(callable(getattr(arm, name, None)) for name in
                            ('check_q', 'pose_jacobian_checked', 'gravity_checked'))
        own_gravity = self._checked and self.gravity == arm.gravity
        self._gravity_checked = arm.gravity_checked if own_gravity else self.gravity
        self._zeros = np.zeros(self.arm.nq)      # coupling torque when decoupled (read only)
        self._xi_prev = None
        self._xi_peer_prev = None
        self._sensed = None        # (p, xi, J, y_dot, g_bar, [p; xi] as floats) of the sample

    def set_tau_max(self, tau_max):
        tau_max = np.asarray(tau_max, dtype=float)
        if tau_max.shape != (self.arm.nq,) or not np.all(np.isfinite(tau_max)) or np.any(tau_max <= 0):
            raise ValueError(f'tau_max must be {self.arm.nq} finite values > 0 [N m], got {tau_max}')
        self.tau_max = tau_max.copy()
        self._tau_max_list = tau_max.tolist()   # the per-sample check on scalars

    def set_gains(self, k=None, d=None, Lambda=None):
        """Change k, d and/or Lambda; validated together, applied at the next step, no jump."""
        new_k = self.k if k is None else gain_pair('k', k)
        new_d = self.d if d is None else gain_pair('d', d)
        if Lambda is not None:
            self.filter.set_lambda(as_lambda(Lambda))
        self.k, self.d = new_k, new_d

    def _continuous_peer(self, xi_peer, xi):
        """The peer orientation (4 floats), checked as unit, sign-continuous.

        First peer sample after (re)coupling: the sign closest to our own orientation xi
        (4 floats), so the error starts on the short way round (eta~ >= 0); afterwards the
        sign closest to the previous peer sample's (continuity).
        """
        xi_peer = np.asarray(xi_peer, dtype=float)
        if xi_peer.shape != (4,):
            quat.check_unit(xi_peer, 'peer orientation')     # raises, naming the shape
        ej, bjx, bjy, bjz = xi_peer.tolist()
        # | |xi|^2 - 1 | <= tol is check_unit's fast acceptance (false for a NaN or an
        # infinity); anything else gets its exact test and message
        if not abs(ej * ej + bjx * bjx + bjy * bjy + bjz * bjz - 1.0) <= quat.UNIT_TOLERANCE:
            quat.check_unit(xi_peer, 'peer orientation')
        re, rx, ry, rz = xi if self._xi_peer_prev is None else self._xi_peer_prev
        if ej * re + bjx * rx + bjy * ry + bjz * rz < 0.0:
            ej, bjx, bjy, bjz = -ej, -bjx, -bjy, -bjz
        self._xi_peer_prev = xi_peer = (ej, bjx, bjy, bjz)
        return xi_peer

    def sense(self, q):
        """The measurement half of a sample at joint positions q (n,) [rad].

        Pose and Jacobian (2) from q, the sign-continuous quaternion, the filter (11) and the
        gravity torques; kept for ``act``. Returns the pose (p (3,) [m], xi (4,)) that the
        site sends to its peer. Raises ValueError on a wrong joint count or a non-finite q.
        """
        if self._checked:
            q = self.arm.check_q(q)
            x, J = self.arm.pose_jacobian_checked(q)           # [p; xi] (7,), a new array
            g_bar = self._gravity_checked(q)
        else:
            p, xi, J = self.arm.pose_jacobian(q)
            x = np.concatenate((p, xi))
            g_bar = self.gravity(q)
        xi, xl = x[3:], x.tolist()                # the arithmetic of act is on floats
        prev = self._xi_prev
        if prev is not None and xl[3] * prev[0] + xl[4] * prev[1] + xl[5] * prev[2] \
                + xl[6] * prev[3] < 0.0:
            xi *= -1.0                                          # sign continuity (x is ours)
            xl[3:] = [-c for c in xl[3:]]
        self._xi_prev = xl[3:]
        y_dot = self.filter.advance(x) if self._checked else self.filter.update(x)
        p = x[:3]
        self._sensed = (p, xi, J, y_dot, g_bar, xl)
        return p, xi

    def act(self, p_peer=None, xi_peer=None, scale=1.0, k=None):
        """The torque half of the sample ``sense`` measured: law (12)-(13) and limits.

        With ``p_peer=None`` (no peer pose, or coupling off) the torque is gravity
        compensation only. ``scale`` in [0, 1] multiplies the coupling torque (a soft engage
        ramps it from 0 to 1, so coupling starts without a torque step); 1 is the law as
        written; ``k`` (None: ``scale`` times the gain) is the stiffness pair the law applies
        (the delay-robust mode's tank pays for the spring, ``pd_teleop.passivity``). Returns a
        ``StepResult``.
        """
        if self._sensed is None:
            raise ValueError('act() needs a sense() of the same sample first')
        p, xi, J, y_dot, g_bar, xl = self._sensed
        self._sensed = None
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f'coupling scale must be in [0, 1], got {scale}')
        coupled = p_peer is not None
        if coupled:
            p_peer = np.asarray(p_peer, dtype=float)
            qx, qy, qz = p_peer.tolist() if p_peer.shape == (3,) else (math.nan,) * 3
            if not math.isfinite(qx + qy + qz) and not (
                    math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)):
                raise ValueError(f'peer position must be 3 finite values [m], got {p_peer!r}')
            xi_l = xl[3:]
            xi_peer = self._continuous_peer(xi_peer, xi_l)
            e, u = self._coupling(xl[:3], xi_l, (qx, qy, qz), xi_peer, y_dot.tolist(), scale, k)
            tau_c = np.array(u).dot(J)                  # J^T u (n,)
            e, xi_peer = np.array(e), np.array(xi_peer)
        else:
            self._xi_peer_prev = None
            xi_peer = _NAN4.copy()
            e = np.zeros(6)
            tau_c = self._zeros
        total = tau_c + g_bar
        total_l, tau_max = total.tolist(), self._tau_max_list
        for t, m in zip(total_l, tau_max):
            if not -m <= t <= m:                        # over a limit, or not finite
                break
        else:                                           # within the limits, hence finite
            return StepResult(total.copy(), total, 1.0, p, xi, xi_peer, e, y_dot, coupled)
        if not math.isfinite(sum(total_l)) and not all(map(math.isfinite, total_l)):
            raise FloatingPointError(f'non-finite torque computed: coupling {tau_c}, '
                                     f'gravity {g_bar}')
        tau, alpha = limited(tau_c.tolist(), g_bar.tolist(), tau_max, total_l)
        return StepResult(np.array(tau), total, alpha, p, xi, xi_peer, e, y_dot, coupled)

    def _coupling(self, p, xi, p_peer, xi_peer, y_dot, scale, k=None):
        """(e_ij (6 floats), u = -K e_ij - scale D Psi(xi) y_dot (6 floats)), the wrench whose
        J^T u is ``coupling_torques``: ``law_error`` and Psi y_dot evaluated on scalars (no Psi,
        U or S matrices built). p, p_peer: 3 floats [m]; xi, xi_peer: 4 floats; y_dot: 7
        floats; k: the stiffness pair applied (the delay-robust mode's tank), else scale K."""
        px, py, pz = p
        qx, qy, qz = p_peer
        ei, bix, biy, biz = xi
        ej, bjx, bjy, bjz = xi_peer
        vx, vy, vz, w0, wx, wy, wz = y_dot
        # e_ij (10): [p_i - p_j; g(eta~) (eta_j beta_i - eta_i beta_j - beta_i x beta_j)]
        g = ei * ej + bix * bjx + biy * bjy + biz * bjz          # eta~ = eta_i eta_j + b_i.b_j
        g = 1.0 if g >= HEMISPHERE_BAND else max(-1.0, g / HEMISPHERE_BAND)
        e = (px - qx, py - qy, pz - qz,
             g * (ej * bix - ei * bjx - (biy * bjz - biz * bjy)),
             g * (ej * biy - ei * bjy - (biz * bjx - bix * bjz)),
             g * (ej * biz - ei * bjz - (bix * bjy - biy * bjx)))
        # 1/2 U(xi)^T y_dot_w = 1/2 (-beta w0 + eta w_v + beta x w_v)
        ox = 0.5 * (-bix * w0 + ei * wx + (biy * wz - biz * wy))
        oy = 0.5 * (-biy * w0 + ei * wy + (biz * wx - bix * wz))
        oz = 0.5 * (-biz * w0 + ei * wz + (bix * wy - biy * wx))
        kp, ko = (-scale * self.k[0], -scale * self.k[1]) if k is None else (-k[0], -k[1])
        dp, do = -scale * self.d[0], -scale * self.d[1]
        return e, (kp * e[0] + dp * vx, kp * e[1] + dp * vy, kp * e[2] + dp * vz,
                   ko * e[3] + do * ox, ko * e[4] + do * oy, ko * e[5] + do * oz)

    def step(self, q, p_peer=None, xi_peer=None, scale=1.0):
        """One whole servo sample, ``sense(q)`` then ``act(p_peer, xi_peer, scale)``."""
        self.sense(q)
        return self.act(p_peer, xi_peer, scale)

    def gravity_only(self, q):
        """Fallback torque: gravity g_bar(q) within the limits, or zeros if even that fails."""
        try:
            tau, _ = limit_torques(np.zeros(self.arm.nq), self.gravity(q), self.tau_max)
            if np.all(np.isfinite(tau)):
                return tau
        except (ValueError, FloatingPointError):
            pass
        return np.zeros(self.arm.nq)


def spring_parts(p_i, xi_i, p_j, xi_j):
    """(1/2 |p_i - p_j|^2, 2 (1 - G(eta~))): the coupling spring's energy per unit k_p and per
    unit k_o [m^2, -], xi~ = xi_i (x) xi_j*.

    The orientation part is the proof of Proposition 1's (1 - eta~)^2 + |beta~|^2 = 2 (1 - eta~)
    wherever eta~ >= ``HEMISPHERE_BAND`` (``quaternion.hemisphere_potential``), the same for
    either sign of xi_j.
    """
    dp = np.asarray(p_i) - np.asarray(p_j)
    eta = float(np.dot(xi_i, xi_j))                       # eta~ = eta_i eta_j + b_i . b_j
    return 0.5 * float(dp @ dp), 2.0 * (1.0 - quat.hemisphere_potential(eta))


def coupling_energy(k, p_i, xi_i, p_j, xi_j):
    """W = 1/2 k_p |p_i - p_j|^2 + 2 k_o (1 - G(eta~)) [J]: the potential of the coupling
    spring of ``law_error`` (``spring_parts``), k = (k_p, k_o) (``gain_pair``; k_l in the
    proof; not checked: a tank's stiffness may be 0)."""
    k_p, k_o = as_pair(k)
    w_p, w_o = spring_parts(p_i, xi_i, p_j, xi_j)
    return k_p * w_p + k_o * w_o


def proof_ratio(k_l, k_r):
    """a = k_p,l / k_p,r of V = V_l + a V_r + W, NaN unless k_o,l / k_o,r is the same (module
    docstring: the stiffnesses of the two sites proportional)."""
    (kpl, kol), (kpr, kor) = gain_pair('k_l', k_l), gain_pair('k_r', k_r)
    a = kpl / kpr
    return a if abs(kol / kor - a) <= 1e-9 * a else float('nan')


def lyapunov_V(k_l, k_r, d_l, d_r, kinetic_l, kinetic_r, y_dot_l, y_dot_r, p_l, xi_l, p_r, xi_r):
    """V = V_l + a V_r + W of the proof of Proposition 1 (with u_h = u_e = 0) [J], a = k_l / k_r.

    V_i = 1/2 (x_dot^T M_i x_dot + y_dot_i^T D'_i y_dot_i) (``filter_weights``), where
    x_dot^T M_i x_dot = q_dot^T M_bar q_dot is twice the kinetic energy (``kinetic_i`` is that
    kinetic energy, known in simulation only); W = ``coupling_energy(k_l, p_l, xi_l, p_r,
    xi_r)``. Gains per axis (``gain_pair``); NaN unless the two sites' stiffnesses are
    proportional (module docstring: no single a exists, V is no Lyapunov function).
    """
    a = proof_ratio(k_l, k_r)
    V_l = kinetic_l + 0.5 * float(y_dot_l @ (filter_weights(d_l) * y_dot_l))
    V_r = kinetic_r + 0.5 * float(y_dot_r @ (filter_weights(d_r) * y_dot_r))
    return V_l + a * V_r + coupling_energy(k_l, p_l, xi_l, p_r, xi_r)
