"""Stability of the sampled, delayed two-site loop: (11) and (12) on a continuous plant.

Proposition 1 is proved for continuous time without delay; the loop that runs is sampled
every ``dt`` (a zero-order hold of the torque) and gets the peer's pose ``delay`` samples
late. This module linearises it about both arms at rest at one common end-effector pose and
gives the spectral radius of its transition matrix (stable if < 1).

Model (both sites i, j in {l, r}, i != j; joint space, SI units, world frame of each site):

* Plant, continuous: M_i(q0_i) dq_i'' = tau_i - D_i dq_i'. M_i is Pinocchio's ``crba`` of the
  URDF plus the rotor inertia (``armature``, which the URDF cannot hold: it is read from the
  MJCF twin), D_i the URDF's joint damping. Gravity compensation by the URDF model cancels
  gravity (no residual stiffness); Coulomb friction is left out (it only helps at rest).
  Discretised exactly with a zero-order hold over dt, as one RK4 step (the simulated
  devices' own, equal to it to five digits of rho), or, for comparison, as MuJoCo's
  ``implicitfast`` integrator with n substeps (``LoopConfig.substeps``).
* Sensing: p_i = p0 + Jv_i dq_i; the orientation turns by phi_i = Jw_i dq_i (world frame),
  so xi_i = xi0 + 1/2 U(xi0) phi_i (8). The filter input [p; xi] is G_i dq_i with
  G_i = [Jv_i; 1/2 U(xi0) Jw_i] (7 x 6).
* Filter (11), exact ZOH as ``filter.VelocityFilter``: y[k+1] = a y[k] + b G dq[k] with
  a = exp(-Lambda dt), b = (1 - a)/Lambda; output y_dot[k] = -Lambda y[k] + G dq[k].
* Law (12) with the actuator sign (``control.coupling_torques``):
  tau_i[k] = J_i^T (-K_i e_ij[k] - D_i Psi(xi0) y_dot_i[k]), with the pose error (10)
  linearised, beta~_ij = (phi_i - phi_j)/2 (half the relative rotation vector), so
  e_ij[k] = E (J_i dq_i[k] - J_j dq_j[k - delay_ji]),  E = diag(I3, I3/2).
* Transport: the pose of site j reaches site i ``delay_ji`` samples after it was measured
  (0: within the same sample, as ``experiment`` with no delay); the state holds the pose
  history (6 joint angles per sample in flight).

The sample's torque is computed from the positions read at its start and held for dt, as
with an in-process device. Over topics (``device:=topic``) the reading and the torque cross
DDS, so the torque from the reading of sample k drives the arm from sample k + lag on
(``lag_l``, ``lag_r``; the state then holds the torques in flight).

Entry points (no ROS): ``ArmPlant.from_urdf`` (one arm at rest), ``package_plants`` (both
PHANTOMs), ``LoopConfig``, ``spectral_radius`` (< 1: stable), ``margin``,
``critical_gain_scale``, ``critical_damping``; the maps are ``pd_teleop.stability_map``.
"""
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from . import quaternion as quat
from .control import axis_gains, gain_pair
from .defaults import PAPER_GAINS, PAPER_LAMBDA, Q0, ROLES, SHIPPED_GAINS, SHIPPED_LAMBDA, URDF
from .filter import as_lambda
from .phantom_model import JOINT_NAMES
from .resources import data_path

#: joints of the gimbal (indices in JOINT_NAMES)
GIMBAL = (3, 4, 5)
#: E of the linearised pose error: e = E [dp; phi], beta~ ~ phi / 2
E_POSE = np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
#: MJCF robot file of each URDF of the package (the armature lives there only)
MJCF_OF_URDF = {URDF['local']: 'phantom_premium_1_5.xml',
                URDF['remote']: 'phantom_premium_1_5_high_force.xml'}


# --- matrix exponential -----------------------------------------------------------------------
_PADE13 = (64764752532480000., 32382376266240000., 7771770303897600., 1187353796428800.,
           129060195264000., 10559470521600., 670442572800., 33522128640., 1323241920.,
           40840800., 960960., 16380., 182., 1.)


def expm(A):
    """Matrix exponential exp(A) of a square real matrix (n, n).

    Scaling and squaring with the [13/13] Pade approximant (Higham 2005, SIAM J. Matrix
    Anal. Appl. 26(4), the method of scipy.linalg.expm): A is scaled by 2^-s so that its
    1-norm is at most 5.37, the approximant evaluated, and the result squared s times.
    Example: expm([[0, -t], [t, 0]]) = [[cos t, -sin t], [sin t, cos t]].
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or not np.all(np.isfinite(A)):
        raise ValueError(f'expm needs a finite square matrix, got shape {A.shape}')
    norm = np.linalg.norm(A, 1)
    s = max(0, int(math.ceil(math.log2(norm / 5.371920351148152)))) if norm > 0 else 0
    A = A / (2.0 ** s)
    b = _PADE13
    I = np.eye(A.shape[0])
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * I)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * I
    X = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        X = X @ X
    return X


# --- one arm ----------------------------------------------------------------------------------
def mjcf_armature(path, joint_names=JOINT_NAMES):
    """Rotor inertia (``armature``) [kg m^2] of each named joint of an MJCF robot file, (n,):
    the joint's own attribute, else the nearest ``<default class>`` that sets it (the joint's
    class and its parents, then the childclass of enclosing bodies), else 0."""
    root = ET.parse(path).getroot()
    defaults = {}     # class -> (parent class, attributes of its <joint>)

    def walk_defaults(node, parent):
        for child in node.findall('default'):
            name = child.get('class', 'main')
            joint = child.find('joint')
            defaults[name] = (parent, dict(joint.attrib) if joint is not None else {})
            walk_defaults(child, name)
    for top in root.findall('default'):
        walk_defaults(top, None)

    def from_class(name):
        while name is not None and name in defaults:
            parent, attrs = defaults[name]
            if 'armature' in attrs:
                return float(attrs['armature'])
            name = parent
        return None

    found = {}

    def walk_bodies(node, childclass):
        for body in node.findall('body'):
            cls = body.get('childclass', childclass)
            for joint in body.findall('joint'):
                value = joint.get('armature')
                value = float(value) if value is not None else from_class(joint.get('class', cls))
                found[joint.get('name')] = 0.0 if value is None else value
            walk_bodies(body, cls)
    for world in root.findall('worldbody'):
        walk_bodies(world, None)
    missing = [n for n in joint_names if n not in found]
    if missing:
        raise ValueError(f'{Path(path).name}: no joint {missing}')
    return np.array([found[n] for n in joint_names])


@dataclass(frozen=True)
class ArmPlant:
    """One arm at rest at q0 (n,) [rad], linearised: M (n, n) joint inertia with armature
    [kg m^2]; D (n,) joint viscous damping [N m s/rad]; J (6, n) world-aligned Jacobian of
    ``ee`` (2); xi0 (4,), p0 (3,) [m] its pose."""

    M: np.ndarray
    D: np.ndarray
    J: np.ndarray
    xi0: np.ndarray
    q0: np.ndarray
    p0: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_urdf(cls, urdf, q, mjcf=None, armature=None, damping=None, ee_frame='ee'):
        """Linearise the arm of ``urdf`` at q (n,) [rad] (URDF angles).

        Armature: ``armature`` (n,) if given, else read from ``mjcf`` (an MJCF robot file),
        else from the package's MJCF twin of a package URDF, else zero. Damping: ``damping``
        (n,) if given, else the URDF's ``<dynamics damping>``.
        """
        model = pin.buildModelFromUrdf(str(urdf))
        data = model.createData()
        q = np.asarray(q, dtype=float)
        if q.shape != (model.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f'q must be {model.nq} finite joint angles [rad], got {q!r}')
        if armature is None:
            if mjcf is None and Path(urdf).name in MJCF_OF_URDF:
                mjcf = data_path('models', MJCF_OF_URDF[Path(urdf).name])
            armature = mjcf_armature(mjcf) if mjcf is not None else np.zeros(model.nq)
        armature = np.asarray(armature, dtype=float)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T + np.diag(armature)
        fid = model.getFrameId(ee_frame)
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED).copy()
        oMee = data.oMf[fid]
        D = np.array(model.damping if damping is None else damping, dtype=float)
        return cls(M=M, D=D, J=J, xi0=quat.from_matrix(oMee.rotation), q0=q.copy(),
                   p0=oMee.translation.copy())

    @property
    def n(self):
        return self.M.shape[0]

    def with_damping(self, D):
        """The same arm with joint damping D (n,) [N m s/rad]."""
        return replace(self, D=np.asarray(D, dtype=float))

    def G(self):
        """Filter input map (7, n): [p; xi] - [p0; xi0] = G dq (first order)."""
        return np.vstack((self.J[:3], 0.5 * quat.U(self.xi0) @ self.J[3:]))

    def discretise(self, dt, substeps=None):
        """(Phi, Gamma): x[k+1] = Phi x[k] + Gamma tau[k], x = [dq; dq'] (2n), tau held over dt.

        ``substeps`` None: the exact zero-order hold of the continuous plant. 'rk4': one
        classical Runge-Kutta step over dt with tau held, the simulated devices' own step
        (``defaults.PHYSICS_INTEGRATOR``): for x' = A x + B tau it is the hold's series to
        fourth order, Phi = sum_{i<=4} (A dt)^i / i!, Gamma = sum_{i<4} (A dt)^i / (i+1)! B dt.
        An integer n: MuJoCo's ``implicitfast`` step repeated n times at dt/n (velocity first,
        damping implicit: v+ = v + h (M + h D)^-1 (tau - D v), q+ = q + h v+).
        """
        n = self.n
        Minv = np.linalg.inv(self.M)
        if substeps is None or substeps == 'rk4':
            A = np.zeros((3 * n, 3 * n))
            A[:n, n:2 * n] = np.eye(n)
            A[n:2 * n, n:2 * n] = -Minv @ np.diag(self.D)
            A[n:2 * n, 2 * n:] = Minv
            if substeps is None:
                F = expm(A * dt)
            else:
                F, term = np.eye(3 * n), np.eye(3 * n)
                for i in range(1, 5):
                    term = term @ (A * dt) / i
                    F = F + term
            return F[:2 * n, :2 * n], F[:2 * n, 2 * n:]
        h = dt / int(substeps)
        W = np.linalg.inv(self.M + h * np.diag(self.D))
        step = np.zeros((2 * n, 2 * n))
        step[n:, n:] = np.eye(n) - h * W @ np.diag(self.D)
        step[:n, :n] = np.eye(n)
        step[:n, n:] = h * step[n:, n:]
        gin = np.vstack((h * h * W, h * W))
        Phi, Gam = np.eye(2 * n), np.zeros((2 * n, n))
        for _ in range(int(substeps)):
            Phi, Gam = step @ Phi, step @ Gam + gin
        return Phi, Gam


def package_plants(q_l=None, q_r=None, damping_l=None, damping_r=None):
    """(plant_l, plant_r) of the package's two PHANTOMs (URDF + MJCF armature) at q_l, q_r,
    by default both at the local arm's initial pose ``Q0['local']``: a common end-effector
    pose (the two devices share their geometry up to the wrist point)."""
    q_l = Q0['local'] if q_l is None else q_l
    q_r = q_l if q_r is None else q_r
    return (ArmPlant.from_urdf(data_path('urdf', URDF['local']), q_l, damping=damping_l),
            ArmPlant.from_urdf(data_path('urdf', URDF['remote']), q_r, damping=damping_r))


# --- the loop ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopConfig:
    """The sampled two-site loop: gains of (12), filter rates (11), period, transport, arms.

    k_*, d_*: gains per axis (``control.gain_pair``: one value or (position, orientation))
    [N/m, N m], [N s/m, N m s]; Lambda_* one value or 7 [1/s]; dt [s]; delay_lr,
    delay_rl [samples]: local -> remote and back; plants: ``ArmPlant``; substeps: None (exact
    ZOH), 'rk4' (one RK4 step: the simulated devices') or n (MuJoCo implicitfast at dt/n);
    lag_l, lag_r [samples]: reading to torque (module docstring).
    """

    k_l: float = PAPER_GAINS['local'][0]
    d_l: float = PAPER_GAINS['local'][1]
    k_r: float = PAPER_GAINS['remote'][0]
    d_r: float = PAPER_GAINS['remote'][1]
    Lambda_l: object = PAPER_LAMBDA
    Lambda_r: object = PAPER_LAMBDA
    dt: float = 1e-3
    delay_lr: int = 0
    delay_rl: int = 0
    plant_l: ArmPlant = None
    plant_r: ArmPlant = None
    substeps: object = None
    lag_l: int = 0
    lag_r: int = 0

    @classmethod
    def shipped(cls, **kw):
        """The loop with the package's shipped gains per axis and Lambda (``defaults``)."""
        g = {f'{x}_{r[0]}': (SHIPPED_GAINS[r][f'{x}_p'], SHIPPED_GAINS[r][f'{x}_o'])
             for r in ROLES for x in 'kd'}
        return cls(**g, Lambda_l=SHIPPED_LAMBDA, Lambda_r=SHIPPED_LAMBDA, **kw)

    def scaled(self, s):
        """The same loop with every gain of both sites multiplied by s."""
        return replace(self, **{n: tuple(s * g for g in gain_pair(n, getattr(self, n)))
                                for n in ('k_l', 'd_l', 'k_r', 'd_r')})

    def with_delay(self, delay_lr, delay_rl=None):
        return replace(self, delay_lr=int(delay_lr),
                       delay_rl=int(delay_lr if delay_rl is None else delay_rl))

    def resolved(self):
        """This config with the package's plants filled in where none is given."""
        if self.plant_l is not None and self.plant_r is not None:
            return self
        pl, pr = package_plants()
        return replace(self, plant_l=self.plant_l or pl, plant_r=self.plant_r or pr)


def _check(cfg):
    for name in ('k_l', 'd_l', 'k_r', 'd_r'):
        gain_pair(name, getattr(cfg, name))
    if not (np.isfinite(cfg.dt) and cfg.dt > 0):
        raise ValueError(f'dt must be finite and > 0, got {cfg.dt}')
    for name in ('delay_lr', 'delay_rl', 'lag_l', 'lag_r'):
        v = getattr(cfg, name)
        if int(v) != v or v < 0:
            raise ValueError(f'{name} must be a whole number of samples >= 0, got {v}')
    if cfg.plant_l is None or cfg.plant_r is None:
        raise ValueError('LoopConfig needs plant_l and plant_r (ArmPlant; see package_plants)')


_DISCRETE_CACHE = {}


def _discrete(plant, dt, substeps):
    key = (id(plant), float(dt), substeps)
    hit = _DISCRETE_CACHE.get(key)
    if hit is None or hit[0] is not plant:
        hit = (plant, plant.discretise(dt, substeps))
        if len(_DISCRETE_CACHE) > 64:
            _DISCRETE_CACHE.clear()
        _DISCRETE_CACHE[key] = hit
    return hit[1]


def _layout(cfg):
    """The state's layout of ``transition_matrix``: (n, delay, lag, ox, oy, ob, ot, N), per site
    (pairs, local first) n joints, delay of its poses and lag of its torques [samples], offsets
    of its joint state, filter state, poses and torques in flight; N the state's size."""
    n = (cfg.plant_l.n, cfg.plant_r.n)
    delay = (int(cfg.delay_lr), int(cfg.delay_rl))   # delay of the pose *sent by* site 0, 1
    lag = (int(cfg.lag_l), int(cfg.lag_r))
    ox = (0, 2 * n[0])
    oy = (2 * (n[0] + n[1]), 2 * (n[0] + n[1]) + 7)
    ob = (oy[1] + 7, oy[1] + 7 + delay[0] * n[0])
    ot = (ob[1] + delay[1] * n[1], ob[1] + delay[1] * n[1] + lag[0] * n[0])
    return n, delay, lag, ox, oy, ob, ot, ot[1] + lag[1] * n[1]


def transition_matrix(cfg):
    """Closed-loop transition matrix A (N, N) of the linearised sampled loop, z[k+1] = A z[k].

    State z = [dq_l, dq_l', dq_r, dq_r', y_l, y_r, local poses in flight (delay_lr x n),
    remote poses in flight (delay_rl x n), local torques in flight (lag_l x n), remote
    torques in flight (lag_r x n)]; see the module docstring for the model. With a lag, the
    torque computed at sample k enters the lag's first slot, moves one slot per sample, and
    the plant is driven over sample k by the last slot: the torque computed at k - lag.
    """
    cfg = cfg.resolved()
    _check(cfg)
    P = (cfg.plant_l, cfg.plant_r)
    n, delay, lag, ox, oy, ob, ot, N = _layout(cfg)
    k = (np.diag(axis_gains(cfg.k_l)), np.diag(axis_gains(cfg.k_r)))     # K_i (6, 6)
    d = (np.diag(axis_gains(cfg.d_l)), np.diag(axis_gains(cfg.d_r)))     # D_i (6, 6)
    lam = (as_lambda(cfg.Lambda_l), as_lambda(cfg.Lambda_r))
    A = np.zeros((N, N))
    for i in (0, 1):
        j = 1 - i
        Pi, Pj = P[i], P[j]
        Phi, Gam = _discrete(Pi, cfg.dt, cfg.substeps)
        Gi = Pi.G()
        Psi = np.zeros((6, 7))
        Psi[:3, :3] = np.eye(3)
        Psi[3:, 3:] = 0.5 * quat.U(Pi.xi0).T
        JT = Pi.J.T
        # torque rows: tau_i = T z; the peer's pose is its oldest one in flight
        T = np.zeros((n[i], N))
        T[:, ox[i]:ox[i] + n[i]] = -JT @ (k[i] @ E_POSE @ Pi.J + d[i] @ Psi @ Gi)
        T[:, oy[i]:oy[i] + 7] = JT @ d[i] @ Psi @ np.diag(lam[i])
        c = ox[j] if delay[j] == 0 else ob[j] + (delay[j] - 1) * n[j]
        T[:, c:c + n[j]] += JT @ k[i] @ E_POSE @ Pj.J
        rows = slice(ox[i], ox[i] + 2 * n[i])
        A[rows, ox[i]:ox[i] + 2 * n[i]] += Phi
        if lag[i] == 0:
            A[rows] += Gam @ T
        else:                           # torques in flight: slot 0 = T z[k], slot m = slot m-1
            A[ot[i]:ot[i] + n[i]] = T
            for m in range(1, lag[i]):
                r = ot[i] + m * n[i]
                A[r:r + n[i], r - n[i]:r] = np.eye(n[i])
            last = ot[i] + (lag[i] - 1) * n[i]
            A[rows, last:last + n[i]] += Gam
        # filter (11), exact ZOH
        a = np.exp(-lam[i] * cfg.dt)
        b = -np.expm1(-lam[i] * cfg.dt) / lam[i]
        A[oy[i]:oy[i] + 7, oy[i]:oy[i] + 7] = np.diag(a)
        A[oy[i]:oy[i] + 7, ox[i]:ox[i] + n[i]] = b[:, None] * Gi
        # poses of site i in flight: slot 0 = dq_i[k], slot m = slot m-1
        for m in range(delay[i]):
            r = ob[i] + m * n[i]
            src = ox[i] if m == 0 else r - n[i]
            A[r:r + n[i], src:src + n[i]] = np.eye(n[i])
    return A


@dataclass(frozen=True)
class Mode:
    """The least stable mode: |z| (the spectral radius), frequency [Hz], ``joints``: (site,
    joint name, share) of its joint motion, largest first, the shares of |dq| summing to 1."""

    rho: float
    frequency_hz: float
    joints: tuple

    def describe(self, top=3):
        parts = ', '.join(f'{site} {name} {share:.0%}' for site, name, share in self.joints[:top])
        return f'|z| = {self.rho:.4f} at {self.frequency_hz:.1f} Hz ({parts})'


def equilibrium_basis(cfg):
    """Orthonormal basis (N, n) of the loop's equilibria: the two arms at rest at a common pose.

    Any common displacement is an equilibrium of (12) (e = 0, y_dot = 0): dq_l = a,
    dq_r = J_r^-1 J_l a, zero velocities, the filters at their steady state y = G dq / Lambda,
    every pose in flight equal to the arm's, every torque in flight zero. A maps each such
    state to itself (n eigenvalues exactly 1): the paper's result is convergence to *a*
    common pose, so stability is decided by the other eigenvalues (``reduced_matrix``).
    """
    cfg = cfg.resolved()
    P = (cfg.plant_l, cfg.plant_r)
    n = (P[0].n, P[1].n)
    if n[0] != 6 or n[1] != 6:
        raise ValueError('the equilibrium set needs two 6-joint arms (square Jacobians)')
    lam = (as_lambda(cfg.Lambda_l), as_lambda(cfg.Lambda_r))
    dq_r = np.linalg.solve(P[1].J, P[0].J)          # dq_r per unit dq_l
    A = transition_matrix(cfg)
    _, delay, _, ox, oy, ob, _, N = _layout(cfg)
    B = np.zeros((N, 6))                             # torques in flight: zero at rest
    for i, dq in ((0, np.eye(6)), (1, dq_r)):
        B[ox[i]:ox[i] + 6] = dq
        B[oy[i]:oy[i] + 7] = (P[i].G() @ dq) / lam[i][:, None]
        for m in range(delay[i]):
            B[ob[i] + m * 6:ob[i] + (m + 1) * 6] = dq
    Q, _ = np.linalg.qr(B)
    return Q, A


def _complement(Q, A):
    """W (N, N - n): an orthonormal complement of the equilibria Q in the state space of A."""
    full, _ = np.linalg.qr(np.hstack((Q, np.eye(A.shape[0]))))
    return full[:, Q.shape[1]:A.shape[0]]


def reduced_matrix(cfg):
    """The transition matrix on the quotient by the equilibrium set (N - n, N - n).

    With Q (the equilibria, A Q = Q) and W its orthonormal complement, A in the basis [Q W] is
    block triangular, so the eigenvalues of A are n ones and those of W^T A W.
    """
    Q, A = equilibrium_basis(cfg)
    if not np.allclose(A @ Q, Q, atol=1e-9):
        raise ArithmeticError('the common-pose states are not fixed points of the loop model')
    W = _complement(Q, A)
    return W.T @ A @ W


def spectral_radius(cfg):
    """Largest |eigenvalue| of the loop apart from its equilibria (``reduced_matrix``): < 1 is
    a stable loop (every motion decays to a common pose at rest)."""
    return float(np.max(np.abs(np.linalg.eigvals(reduced_matrix(cfg)))))


def dominant_mode(cfg, names=JOINT_NAMES):
    """The ``Mode`` of the eigenvalue of largest modulus (the one that decides stability)."""
    cfg = cfg.resolved()
    Q, A = equilibrium_basis(cfg)
    W = _complement(Q, A)
    w, V = np.linalg.eig(W.T @ A @ W)
    i = int(np.argmax(np.abs(w)))
    nl, nr = cfg.plant_l.n, cfg.plant_r.n
    v = W @ V[:, i]     # a representative of the mode in the full state (up to equilibria)
    amp = np.concatenate((np.abs(v[:nl]), np.abs(v[2 * nl:2 * nl + nr])))
    amp = amp / amp.sum() if amp.sum() > 0 else amp
    sites = [('local', names[j]) for j in range(nl)] + [('remote', names[j]) for j in range(nr)]
    joints = tuple((*sites[j], float(amp[j])) for j in np.argsort(-amp))
    return Mode(rho=float(abs(w[i])), frequency_hz=float(abs(np.angle(w[i])) / (2 * np.pi * cfg.dt)),
                joints=joints)


def _bisect(stable, lo, hi, tol):
    """Boundary of ``stable`` on [lo, hi] (stable(lo) != stable(hi)) to tolerance tol (relative)."""
    s_lo = stable(lo)
    while hi - lo > tol * max(abs(hi), 1e-12):
        mid = 0.5 * (lo + hi)
        if stable(mid) == s_lo:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def critical_gain_scale(cfg, s_max=64.0, tol=1e-3):
    """Largest s such that k and d of both sites times s keep rho < 1 (inf up to s_max): the
    gain margin (below 1: the gains are unstable). Only the first crossing from s -> 0
    upwards is sought (scales are tried on a doubling grid)."""
    cfg = cfg.resolved()

    def stable(s):
        return spectral_radius(cfg.scaled(s)) < 1.0
    lo = 1.0 / 64
    if not stable(lo):
        return 0.0
    hi = lo
    while stable(hi):
        lo, hi = hi, 2 * hi
        if hi > s_max:
            return math.inf
    return _bisect(stable, lo, hi, tol)


def critical_damping(cfg, joints=GIMBAL, D_max=1.0, tol=1e-3):
    """Smallest viscous damping [N m s/rad] of ``joints`` (both arms) that makes rho < 1: 0 if
    the loop is stable without damping on them, inf if D_max does not suffice."""
    cfg = cfg.resolved()

    def with_D(p, value):
        D = p.D.copy()
        D[list(joints)] = value
        return p.with_damping(D)

    def stable(value):
        return spectral_radius(replace(cfg, plant_l=with_D(cfg.plant_l, value),
                                       plant_r=with_D(cfg.plant_r, value))) < 1.0
    if stable(0.0):
        return 0.0
    if not stable(D_max):
        return math.inf
    return _bisect(stable, 0.0, D_max, tol)


@dataclass(frozen=True)
class Margin:
    """What ``margin`` predicts for a loop: rho, stable, critical gain scale, dominant mode."""

    rho: float
    stable: bool
    gain_scale: float
    mode: Mode

    def as_dict(self):
        return {'rho': self.rho, 'stable': self.stable, 'gain_scale': self.gain_scale,
                'mode_hz': self.mode.frequency_hz,
                'mode_joints': [list(j) for j in self.mode.joints[:4]]}


def margin(cfg):
    """The predicted ``Margin(rho, stable, gain_scale, mode)`` of ``cfg``; ``gain_scale``
    (``critical_gain_scale``): how much k and d may grow together (2 = 6 dB of gain margin)."""
    cfg = cfg.resolved()
    mode = dominant_mode(cfg)
    return Margin(rho=mode.rho, stable=mode.rho < 1.0, gain_scale=critical_gain_scale(cfg), mode=mode)


def split_round_trip(rtt_samples):
    """(delay_lr, delay_rl) of a round trip of ``rtt_samples`` samples: ceil and floor halves."""
    rtt = int(rtt_samples)
    if rtt < 0:
        raise ValueError(f'round trip must be >= 0 samples, got {rtt_samples}')
    return (rtt + 1) // 2, rtt // 2
