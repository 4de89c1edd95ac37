"""Unit quaternions as used by the paper (Section II-B).

Order (the one order of the whole package): ``xi = [eta, beta_x, beta_y, beta_z]``, scalar
part first, Hamilton product, ``xi`` and ``-xi`` are the same rotation. Rotations act on
column vectors, ``R(xi)`` maps a frame's axes into the world frame, and angular velocities
``omega`` are expressed in the world frame, so that (8) reads
``d(xi)/dt = 1/2 U(xi) omega``.

Conversions to other orders live at the edges only: ``to_pinocchio``/``from_pinocchio``
(x, y, z, w). MuJoCo's (w, x, y, z) is this order, so its quaternions need none.
"""
import numpy as np

#: Largest accepted deviation of |xi| from 1 for a measured or received quaternion.
UNIT_TOLERANCE = 1e-6
#: |eta~| below which the law's orientation error fades from one hemisphere to the other
#: (``hemisphere``): disparities above 2 acos(0.05) = 174.3 deg
HEMISPHERE_BAND = 0.05


def skew(a):
    """S(a) of the paper: the 3x3 skew-symmetric matrix with S(a) b = a x b."""
    a = np.asarray(a, dtype=float)
    return np.array([[0.0, -a[2], a[1]],
                     [a[2], 0.0, -a[0]],
                     [-a[1], a[0], 0.0]])


def check_unit(xi, name='quaternion', tol=UNIT_TOLERANCE):
    """Return ``xi`` as a float array of shape (4,) after checking it is a unit quaternion.

    Raises ValueError naming ``name`` if the shape is wrong, a component is not finite or
    | |xi| - 1 | > tol. Nothing is normalised silently.
    """
    xi = np.asarray(xi, dtype=float)
    if xi.shape != (4,):
        raise ValueError(f'{name} must have 4 components [eta, bx, by, bz], got shape {xi.shape}')
    # Fast acceptance: | |xi|^2 - 1 | <= tol implies | |xi| - 1 | <= tol (|xi| + 1 > 1) and
    # is false for a NaN or an infinity; everything else gets the exact checks below.
    if abs(float(xi @ xi) - 1.0) <= tol:
        return xi
    if not np.all(np.isfinite(xi)):
        raise ValueError(f'{name} has a non-finite component: {xi}')
    norm = np.sqrt(xi @ xi)
    if abs(norm - 1.0) > tol:
        raise ValueError(f'{name} is not a unit quaternion: |xi| = {norm:.9g} (tolerance {tol:g})')
    return xi


def conjugate(xi):
    """xi* = [eta, -beta]."""
    xi = np.asarray(xi, dtype=float)
    return np.array([xi[0], -xi[1], -xi[2], -xi[3]])


def product(a, b):
    """Hamilton product a (x) b = [ea eb - ba.bb,  ea bb + eb ba + ba x bb]."""
    a0, a1, a2, a3 = np.asarray(a, dtype=float).tolist()     # Python floats: fast scalar math
    b0, b1, b2, b3 = np.asarray(b, dtype=float).tolist()
    return np.array([a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
                     a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2,
                     a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3,
                     a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1])


def disparity(xi_i, xi_j):
    """Orientation disparity xi~_ij = xi_i (x) xi_j* (Section II-B), the rotation R_i R_j^T.

    Equals [eta_i eta_j + beta_i.beta_j,  eta_j beta_i - eta_i beta_j - S(beta_i) beta_j].
    """
    return product(xi_i, conjugate(xi_j))


def pose_error(p_i, xi_i, p_j, xi_j):
    """Pose error e_ij of (10), shape (6,): [p_i - p_j;  beta~_ij].

    p_* in metres (3,), xi_* unit quaternions (4,), both in the world frame of the site.
    beta~_ij = eta_j beta_i - eta_i beta_j - S(beta_i) beta_j is the vector part of the
    disparity; e_ij = -e_ji.
    """
    e = np.empty(6)
    e[:3] = np.asarray(p_i, dtype=float) - np.asarray(p_j, dtype=float)
    e[3:] = disparity(xi_i, xi_j)[1:]
    return e


def hemisphere(eta, band=HEMISPHERE_BAND):
    """g(eta~) = clip(eta~ / band, -1, 1), the factor of beta~ in the law's orientation error.

    xi_j and -xi_j are one rotation, but (10)'s beta~ changes sign with xi_j: a law on beta~
    alone pulls each site toward whichever sign it holds, and two sites holding different
    signs (one re-engaged past 180 deg, the other continuous) pull the same way. g beta~ is
    the same for both signs (g is odd), so both sites compute one error from one pair of
    orientations: e_ij = -e_ji always. g = 1 (the paper's (10)) below 174.3 deg; through
    180 deg the error turns over continuously. Its potential is ``hemisphere_potential``.
    """
    return min(1.0, max(-1.0, eta / band))


def hemisphere_potential(eta, band=HEMISPHERE_BAND):
    """G(eta~) with G' = g (``hemisphere``), even, C1: |eta~| outside the band,
    eta~^2 / (2 band) + band / 2 inside. The spring's orientation potential is
    2 k (1 - G(eta~)), which is the proof's k [(1 - eta~)^2 + |beta~|^2] = 2 k (1 - eta~)
    wherever g = 1: d/dt 2 k (1 - G) = k g beta~^T omega~ by (9), the power of the law's
    orientation term, so the proof's storage holds with it."""
    a = abs(eta)
    return a if a >= band else eta * eta / (2.0 * band) + 0.5 * band


def U(xi):
    """U(xi) of (8), shape (4, 3): [-beta^T;  eta I3 - S(beta)], so xi_dot = 1/2 U(xi) omega."""
    eta, beta = xi[0], np.asarray(xi[1:], dtype=float)
    out = np.empty((4, 3))
    out[0] = -beta
    out[1:] = eta * np.eye(3) - skew(beta)
    return out


def angle(xi):
    """Rotation angle in [0, pi] (rad) of unit quaternion xi, the same for xi and -xi."""
    xi = np.asarray(xi, dtype=float)
    return 2.0 * np.arctan2(np.linalg.norm(xi[1:]), abs(xi[0]))


def continuous(xi, xi_prev):
    """Return xi or -xi, whichever is closer to xi_prev (sign continuity between samples).

    Both represent the same rotation; a measurement that flips sign from one sample to the
    next would otherwise make the filter (11) see a jump of 2 |xi| and the torque jump.
    """
    xi = np.asarray(xi, dtype=float)
    return -xi if xi @ xi_prev < 0.0 else xi


def from_matrix(R):
    """Unit quaternion (eta >= 0) of a rotation matrix R (3x3), robust for every rotation.

    Shepperd's method: uses the largest of the four squared components, so it never divides
    by a small number (rotations by pi included).
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f'rotation matrix must be a finite 3x3 array, got {R!r}')
    t = np.trace(R)
    d = np.array([t, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(d))
    q = np.empty(4)
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q[:] = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + 2.0 * R[0, 0] - t)
        q[:] = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + 2.0 * R[1, 1] - t)
        q[:] = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + 2.0 * R[2, 2] - t)
        q[:] = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def to_matrix(xi):
    """Rotation matrix (3x3) of unit quaternion xi: R = (eta^2 - b.b) I + 2 b b^T + 2 eta S(b)."""
    eta, b = xi[0], np.asarray(xi[1:], dtype=float)
    return (eta * eta - b @ b) * np.eye(3) + 2.0 * np.outer(b, b) + 2.0 * eta * skew(b)


def from_axis_angle(axis, theta):
    """Unit quaternion of a rotation by theta (rad) about the unit vector ``axis``."""
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis)
    if n == 0.0:
        raise ValueError('rotation axis must be non-zero')
    return np.concatenate(([np.cos(theta / 2.0)], np.sin(theta / 2.0) * axis / n))


def to_pinocchio(xi):
    """[eta, bx, by, bz] -> Pinocchio/Eigen coefficient order [x, y, z, w]."""
    return np.array([xi[1], xi[2], xi[3], xi[0]])


def from_pinocchio(q_xyzw):
    """Pinocchio/Eigen [x, y, z, w] -> [eta, bx, by, bz]."""
    return np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]])
