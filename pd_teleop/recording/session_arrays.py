"""A recorded session turned into the experiment's arrays: resampling, velocities, V. No ROS.

Input is what the sites publish, as time series (stamps in seconds of one clock):

* each site's pose (``pose``, every servo sample): t (n,), p (n, 3) [m], xi (n, 4);
* each site's ``~/energy`` (decimated): t (m,), rows [kinetic, filter, W, coupled, saturated].

``experiment_record`` resamples both sites on one uniform grid and returns the dict that
``pd_teleop.experiment.summarize`` and ``pd_teleop.figures.experiment_figures`` read. The
velocities (Figs 8-9) are differentiated from the recorded poses (the controllers never
measure them): v = dp/dt and omega = 2 U(xi)^T dxi/dt (world frame, from (8)).
"""
import numpy as np

from pd_teleop import quaternion as quat
from pd_teleop.control import proof_ratio
from pd_teleop.site import ENERGY_COLUMNS


def unwrap(xi):
    """Sign-continuous copy of a quaternion sequence (n, 4): no jump between xi and -xi."""
    xi = np.array(xi, dtype=float)
    flips = np.einsum('ij,ij->i', xi[1:], xi[:-1]) < 0.0
    sign = np.concatenate(([1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)))
    return xi * sign[:, None]


def resample(t, p, xi, grid):
    """Poses at the times ``grid`` (linear in p; normalised linear in the unwrapped xi); NaN
    outside [t[0], t[-1]] (no extrapolation)."""
    t = np.asarray(t, dtype=float)
    order = np.argsort(t, kind='stable')
    t, p, xi = t[order], np.asarray(p)[order], unwrap(np.asarray(xi)[order])
    pg = np.column_stack([np.interp(grid, t, p[:, c], left=np.nan, right=np.nan) for c in range(3)])
    xg = np.column_stack([np.interp(grid, t, xi[:, c], left=np.nan, right=np.nan) for c in range(4)])
    xg /= np.linalg.norm(xg, axis=1, keepdims=True)
    return pg, xg


def twist(t, p, xi):
    """[v; omega] (n, 6) [m/s, rad/s], world frame, by central differences of a pose series."""
    xi = unwrap(xi)
    v = np.gradient(p, t, axis=0)
    xd = np.gradient(xi, t, axis=0)
    eta, beta = xi[:, :1], xi[:, 1:]
    # omega = 2 U(xi)^T xi_dot, U^T = [-beta, eta I + S(beta)]
    omega = 2.0 * (-xd[:, :1] * beta + eta * xd[:, 1:] + np.cross(beta, xd[:, 1:]))
    return np.hstack((v, omega))


def experiment_record(pose_l, pose_r, energy_l, energy_r, config, dt, external=None):
    """The experiment's record dict from two sites' time series, on a grid over the time both
    sites' poses cover (the stamps' own origin).

    pose_* = (t, p, xi); energy_* = (t, rows (m, 5)); config: the experiment's config keys
    (local and remote {k_p, k_o, d_p, d_o, Lambda}, t_on, human, human_t_on, human_t_off); dt: grid step [s];
    external: callable(grid) -> bool mask of samples with a human or environment wrench.
    V = V_l + a V_r + W (``control.proof_ratio``), V_i = kinetic_i + filter_i, W the local
    site's (NaN where a site could not tell, or the stiffnesses are not proportional)."""
    t0 = max(pose_l[0][0], pose_r[0][0])
    t1 = min(pose_l[0][-1], pose_r[0][-1])
    if not t1 > t0:
        raise ValueError('the two sites\' pose recordings do not overlap in time')
    grid = t0 + np.arange(int(np.floor((t1 - t0) / dt)) + 1) * dt
    p_l, xi_l = resample(*pose_l, grid)
    p_r, xi_r = resample(*pose_r, grid)
    xi_r = np.where((np.einsum('ij,ij->i', xi_l, xi_r) < 0)[:, None], -xi_r, xi_r)
    e = np.array([quat.pose_error(a, b, c, d) for a, b, c, d in zip(p_l, xi_l, p_r, xi_r)])

    def column(energy, name, kind='linear'):
        te, rows = np.asarray(energy[0], dtype=float), np.asarray(energy[1], dtype=float)
        if te.size == 0:
            return np.full(grid.size, np.nan)
        c = rows[:, ENERGY_COLUMNS.index(name)]
        if kind == 'previous':                        # flags: the value last published
            i = np.searchsorted(te, grid, side='right') - 1
            return np.where(i >= 0, c[np.clip(i, 0, None)], 0.0)
        return np.interp(grid, te, c, left=np.nan)       # the last value held at the end

    V_l = column(energy_l, 'kinetic') + column(energy_l, 'filter')
    V_r = column(energy_r, 'kinetic') + column(energy_r, 'filter')
    coupled_l = column(energy_l, 'coupled', 'previous') > 0.5
    coupled_r = column(energy_r, 'coupled', 'previous') > 0.5
    coupled = coupled_l & coupled_r
    k = [(config[s]['k_p'], config[s]['k_o']) for s in ('local', 'remote')]
    ratio = proof_ratio(*k) if np.isfinite(k).all() else float('nan')    # NaN: not recorded
    V = np.where(coupled, V_l + ratio * V_r + column(energy_l, 'W'), np.nan)
    return {
        't': grid, 'p_l': p_l, 'xi_l': xi_l, 'p_r': p_r, 'xi_r': xi_r, 'e': e,
        'twist_l': twist(grid, p_l, xi_l), 'twist_r': twist(grid, p_r, xi_r), 'V': V,
        'coupled': coupled, 'coupled_l': coupled_l, 'coupled_r': coupled_r,
        'saturated': (column(energy_l, 'saturated', 'previous') > 0.5)
        | (column(energy_r, 'saturated', 'previous') > 0.5),
        'at_limit': np.zeros(grid.size, dtype=bool),
        'external': external(grid) if external else np.zeros(grid.size, dtype=bool),
        'config': dict(config, dt=dt),
    }
