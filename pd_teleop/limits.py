"""Joint torque limits: the one check of a torque command, and limiting that keeps the wrench's
direction. Used by the law (``control``), every device back-end and the simulation. No ROS.
"""
import math

import numpy as np

_sum = np.add.reduce          # one reduction, without ndarray.sum's Python wrapper


def check_torques(tau, n):
    """tau as a float (n,) array [N m]; ValueError on a wrong count or a non-finite value.

    The one check of a torque command, used by every device back-end before it applies one.
    """
    tau = np.asarray(tau, dtype=float)
    # a NaN or an infinity makes the sum non-finite; a finite sum needs no other test
    if tau.shape != (n,) or not math.isfinite(_sum(tau)) and not np.all(np.isfinite(tau)):
        raise ValueError(f'expected {n} finite joint torques [N m], got {tau!r}')
    return tau


def limit_torques(tau_c, g_bar, tau_max):
    """Scale the coupling torque so every joint stays within its limit; keep its direction.

    Returns (tau, alpha) with tau = alpha tau_c + g_bar, alpha in [0, 1] the largest value for
    which |tau_j| <= tau_max_j on every joint. Scaling the whole coupling torque (instead of
    clipping each joint) keeps the end-effector wrench J^T-consistent: clipping one joint of
    J^T u changes the wrench's direction and can drive the arms apart when the gimbal
    saturates. If gravity alone exceeds a limit (alpha = 0), that joint is clipped.
    """
    tau_c = np.asarray(tau_c, dtype=float)
    g_bar = np.asarray(g_bar, dtype=float)
    tau_max = np.asarray(tau_max, dtype=float)
    total = tau_c + g_bar
    over = (np.abs(total) > tau_max) & (tau_c != 0.0)          # joints over their limit
    # the scale that brings each of them to its limit, at least 0 (gravity alone over it)
    a = (np.copysign(tau_max[over], tau_c[over]) - g_bar[over]) / tau_c[over]
    alpha = float(min(1.0, np.maximum(a, 0.0).min())) if a.size else 1.0
    return np.clip(alpha * tau_c + g_bar, -tau_max, tau_max), alpha


def limited(tau_c, g_bar, tau_max, total):
    """``limit_torques`` on lists of n floats, given total = tau_c + g_bar: (tau (n floats),
    alpha). The servo path's version (n is 6: Python floats cost less than the ufuncs and
    boolean indexing of the reference); a NaN stays a NaN, as there."""
    alpha = 1.0
    for c, g, m, t in zip(tau_c, g_bar, tau_max, total):
        if abs(t) > m and c != 0.0:                  # this joint over its limit
            a = (math.copysign(m, c) - g) / c        # the scale that brings it to the limit
            if a < alpha:
                alpha = a if a > 0.0 else 0.0
    tau = []
    for c, g, m in zip(tau_c, g_bar, tau_max):
        v = alpha * c + g
        tau.append(m if v > m else -m if v < -m else v)
    return tau, alpha
