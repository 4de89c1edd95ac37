"""The controller (12) as the paper writes it, against the actuator form the sites apply."""
import numpy as np
import pytest

from pd_teleop import quaternion as quat
from pd_teleop.control import Psi, coupling_wrench, law_12


def test_law_12_by_hand():
    """e = [0.01, 0, 0, 0, 0, 0.02], y_dot = [0.1, 0, 0, 0, 0, 0, 0], xi = identity, k = 17, d = 1.5.

    Psi(identity) y_dot = [0.1, 0, 0, 0, 0, 0] (the orientation rows read y_dot[3:] through
    1/2 U^T, and U(identity)^T = [0 | I3]), so u_l = k e + d Psi y_dot = [0.32, 0, 0, 0, 0, 0.34].
    """
    e = np.array([0.01, 0, 0, 0, 0, 0.02])
    y_dot = np.array([0.1, 0, 0, 0, 0, 0, 0])
    xi = np.array([1.0, 0, 0, 0])
    u_l = law_12('local', e, y_dot, xi, 17.0, 1.5)
    np.testing.assert_allclose(u_l, [0.17 + 0.15, 0, 0, 0, 0, 0.34], atol=1e-12)
    # The remote law has the opposite signs; with g = 0 it is the same expression negated.
    np.testing.assert_allclose(law_12('remote', e, y_dot, xi, 17.0, 1.5), -u_l, atol=1e-12)


def test_the_actuators_apply_minus_u_l_and_plus_u_r(rng):
    """(1): the local actuators apply -tau_l = -J^T u_l, the remote ones +J^T u_r."""
    for _ in range(20):
        e, y_dot = rng.normal(size=6), rng.normal(size=7)
        q = rng.normal(size=4)
        xi = quat.check_unit(q / np.linalg.norm(q))
        k, d = rng.uniform(1, 30), rng.uniform(0.1, 10)
        w = coupling_wrench(e, y_dot, xi, k, d)
        np.testing.assert_allclose(w, -k * e - d * Psi(xi) @ y_dot)
        np.testing.assert_allclose(-law_12('local', e, y_dot, xi, k, d), w)
        np.testing.assert_allclose(law_12('remote', e, y_dot, xi, k, d), w)
        g = rng.normal(size=6)        # the gravity term enters with the paper's signs
        np.testing.assert_allclose(law_12('local', e, y_dot, xi, k, d, g), -w - g)
        np.testing.assert_allclose(law_12('remote', e, y_dot, xi, k, d, g), w + g)


def test_law_12_refuses_an_unknown_role():
    with pytest.raises(ValueError, match='role'):
        law_12('master', np.zeros(6), np.zeros(7), np.array([1.0, 0, 0, 0]), 1.0, 1.0)
