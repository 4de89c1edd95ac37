import numpy as np
import pinocchio as pin
import pytest
from numpy.testing import assert_allclose

from pd_teleop import quaternion as quat
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.phantom_model import (TABLE_I_LOCAL, TABLE_I_REMOTE, gravity_eq16_urdf,
                                     urdf_to_device)
from pd_teleop.resources import data_path

URDFS = {'local': 'phantom_premium_1_5.urdf', 'remote': 'phantom_premium_1_5_high_force.urdf'}
TABLE = {'local': TABLE_I_LOCAL, 'remote': TABLE_I_REMOTE}


@pytest.fixture(params=sorted(URDFS))
def site(request):
    return request.param


@pytest.fixture
def arm(site):
    return ArmKinematics(data_path('urdf', URDFS[site]))


def random_q(arm, rng):
    return rng.uniform(0.8 * arm.lower, 0.8 * arm.upper)


def test_home_pose_is_the_world_origin(arm):
    p, xi = arm.pose(np.zeros(6))
    assert_allclose(p, 0, atol=1e-12)
    assert_allclose(xi, [1, 0, 0, 0], atol=1e-12)


def test_pose_and_pose_jacobian_agree(arm, site, rng):
    # Each call must use its own q: evaluate on one object after another configuration,
    # and compare with a fresh object that never saw anything else.
    q_other, q = random_q(arm, rng), random_q(arm, rng)
    fresh = ArmKinematics(data_path('urdf', URDFS[site]))
    p_ref, xi_ref = fresh.pose(q)
    arm.pose(q_other)
    p2, xi2, J = arm.pose_jacobian(q)
    assert_allclose(p2, p_ref, atol=1e-15)
    assert_allclose(xi2, xi_ref, atol=1e-15)
    arm.pose_jacobian(q_other)
    assert_allclose(arm.pose(q)[0], p_ref, atol=1e-15)
    assert_allclose(J, fresh.jacobian(q))


def test_jacobian_linear_rows_by_finite_differences(arm, rng):
    h = 1e-6
    for _ in range(5):
        q = random_q(arm, rng)
        J = arm.jacobian(q)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            dp = (arm.pose(q + dq)[0] - arm.pose(q - dq)[0]) / (2 * h)
            assert_allclose(J[:3, j], dp, atol=1e-8)


def test_quaternion_rate_is_half_U_omega(arm, rng):
    """d(xi)/dt = 1/2 U(xi) omega with omega = J_omega q_dot, by finite differences along q(t)."""
    h = 1e-6
    for _ in range(5):
        q, q_dot = random_q(arm, rng), rng.normal(size=6)
        xi = arm.pose(q)[1]
        xi_p = quat.continuous(arm.pose(q + h * q_dot)[1], xi)
        xi_m = quat.continuous(arm.pose(q - h * q_dot)[1], xi)
        omega = arm.jacobian(q)[3:] @ q_dot
        assert_allclose((xi_p - xi_m) / (2 * h), 0.5 * quat.U(xi) @ omega, atol=1e-8)


def test_gravity_is_the_gradient_of_potential_energy(arm, rng):
    h = 1e-6
    for _ in range(5):
        q = random_q(arm, rng)
        grad = np.empty(6)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            up = pin.computePotentialEnergy(arm.model, arm.data, q + dq)
            dn = pin.computePotentialEnergy(arm.model, arm.data, q - dq)
            grad[j] = (up - dn) / (2 * h)
        assert_allclose(arm.gravity(q), grad, atol=1e-8)


def test_eq16_matches_urdf_gravity_in_the_arm_plane(arm, site, rng):
    """(16) and the URDF agree on rows 1-3 for q4 = 0, up to the unlisted 1 g gimbal rings."""
    P = TABLE[site]
    ring_mass = 0.002  # the two gimbal rings of the URDF, at the wrist point
    bound = ring_mass * 9.81 * (P.l1 + P.l2) + 1e-12
    for _ in range(20):
        q = random_q(arm, rng)
        q[3] = 0.0
        diff = gravity_eq16_urdf(q, P) - arm.gravity(q)
        assert np.all(np.abs(diff[:3]) <= bound), diff
        # The gimbal rows, by hand: in the plane (16)'s row 4 and the yaw gravity are both 0,
        # and row 5's cos q3 cos q5 differs from the exact cos(q3 + q5) by sin q3 sin q5
        # (device angles), to rounding; the roll has no gravity.
        q3, q5 = urdf_to_device(q)[[2, 4]]
        m = P.m3 * P.lc3 * 9.81
        assert_allclose(diff[3:], [0.0, m * np.sin(q3) * np.sin(q5), 0.0], rtol=0, atol=1e-12)
    # Out of the plane rows 1-3 differ: (16) ignores the gimbal yaw.
    q = np.array([0.0, 0.3, 0.2, 1.2, 0.5, 0.0])
    assert abs(gravity_eq16_urdf(q, P)[1] - arm.gravity(q)[1]) > 2 * bound


def test_eq16_hand_value_at_home():
    # q = 0: row 2 = g (m1 lc1 + m2 l1 + m3 l1 + m3 l3), row 3 = g m3 lc3, row 5 = g m3 lc3.
    P = TABLE_I_LOCAL
    g = gravity_eq16_urdf(np.zeros(6), P)
    assert_allclose(g[1], 9.81 * (0.0056 * 0.105 + 0.005 * 0.21 + 0.09 * 0.21 + 0.09 * 0.1))
    assert_allclose(g[2], 9.81 * 0.09 * 0.1)
    assert_allclose(g[4], 9.81 * 0.09 * 0.1)
    assert g[0] == g[3] == g[5] == 0.0


@pytest.mark.parametrize('bad, match', [(np.zeros(5), 'expected 6'), (np.full(6, np.nan), 'finite')])
def test_bad_joint_vector_is_refused(arm, bad, match):
    with pytest.raises(ValueError, match=match):
        arm.pose_jacobian(bad)
    with pytest.raises(ValueError, match=match):
        arm.gravity(bad)


def test_missing_urdf_and_frame(tmp_path):
    with pytest.raises(FileNotFoundError):
        ArmKinematics(tmp_path / 'nope.urdf')
    with pytest.raises(ValueError, match='no frame'):
        ArmKinematics(data_path('urdf', URDFS['local']), ee_frame='no_such_frame')


def test_eq16_row4_is_corrected_to_cancel_the_yaw_gravity(arm, site, rng):
    """Row 4 as printed has the sign opposite to the URDF's yaw gravity; corrected, it agrees
    in sign wherever the yaw gravity is not small, and the error is at most m3 lc3 g."""
    P = TABLE[site]
    bound = P.m3 * P.lc3 * 9.81
    agree = disagree_printed = 0
    for _ in range(200):
        q = random_q(arm, rng)
        exact = arm.gravity(q)[3]
        if abs(exact) < 0.2 * bound:
            continue
        agree += np.sign(gravity_eq16_urdf(q, P)[3]) == np.sign(exact)
        disagree_printed += np.sign(gravity_eq16_urdf(q, P, as_printed=True)[3]) != np.sign(exact)
    assert agree > 20 and disagree_printed == agree
    # Hand value: q3 (absolute) = 0.3, q4 = 0.5, q5 = 0.3: exact -g m3 lc3 sin q3 cos q5 sin q4.
    q = np.array([0.0, 0.2, 0.1, 0.5, 0.3, 0.0])
    assert_allclose(arm.gravity(q)[3], -9.81 * P.m3 * P.lc3 * np.sin(0.3) * np.cos(0.3) * np.sin(0.5),
                    rtol=1e-9)
    assert gravity_eq16_urdf(q, P)[3] == -gravity_eq16_urdf(q, P, as_printed=True)[3] < 0


def test_eq16_bounds_over_the_joint_ranges(arm, site):
    """The bounds the phantom_model docstring states: rows 2-3 within 1.85 m3 lc3 g, rows 4-5
    (row 4 corrected) within m3 lc3 g, row 4 as printed up to 2 m3 lc3 g."""
    P = TABLE[site]
    m = P.m3 * P.lc3 * 9.81
    Q = np.random.default_rng(1).uniform(arm.lower, arm.upper, (3000, 6))
    diff = np.array([np.abs(gravity_eq16_urdf(q, P) - arm.gravity(q)) for q in Q]).max(axis=0)
    printed = max(abs(gravity_eq16_urdf(q, P, as_printed=True)[3] - arm.gravity(q)[3]) for q in Q)
    assert np.all(diff[1:3] <= 1.85 * m) and np.all(diff[1:3] > 1.5 * m)
    assert np.all(diff[3:5] <= m * (1 + 1e-6)) and max(diff[0], diff[5]) < 1e-12
    # the bound is reached (the largest differences are within 3 % of it), and sample by
    # sample the gimbal rows differ by the hand-derived terms (test below), to rounding
    assert np.all(diff[3:5] > 0.97 * m), diff[3:5] / m
    d = np.array([urdf_to_device(q) for q in Q])
    q3, q4, q5 = d[:, 2], d[:, 3], d[:, 4]
    rows = np.array([gravity_eq16_urdf(q, P)[3:5] - arm.gravity(q)[3:5] for q in Q])
    assert_allclose(rows[:, 0], -m * np.cos(q3) * np.sin(q5) * np.sin(q4), rtol=0, atol=1e-12)
    assert_allclose(rows[:, 1], m * np.sin(q3) * np.sin(q5) * np.cos(q4), rtol=0, atol=1e-12)
    assert 1.8 * m < printed <= 2.0 * m * (1 + 1e-6)


def test_urdf_gimbal_gravity_is_the_stylus_potentials_gradient_by_hand(arm, site):
    """Rows 4-6 of the URDF gravity against the hand derivation: the stylus (mass m3, COM
    lc3 along it) has the potential m3 g lc3 (cos q4 cos q5 sin q3 + sin q5 cos q3) in device
    angles, so yaw -m3 g lc3 sin q3 cos q5 sin q4, pitch m3 g lc3 (cos q3 cos q5 - cos q4
    sin q3 sin q5), roll 0 (the gimbal rings sit on the axes). A gravity that left the gimbal
    rows out (or scaled them) fails: they reach m3 lc3 g over the joint ranges."""
    P = TABLE[site]
    m = P.m3 * P.lc3 * 9.81
    Q = np.random.default_rng(2).uniform(arm.lower, arm.upper, (500, 6))
    g = np.array([arm.gravity(q) for q in Q])
    d = np.array([urdf_to_device(q) for q in Q])
    q3, q4, q5 = d[:, 2], d[:, 3], d[:, 4]
    assert_allclose(g[:, 3], -m * np.sin(q3) * np.cos(q5) * np.sin(q4), rtol=0, atol=1e-12)
    assert_allclose(g[:, 4], m * (np.cos(q3) * np.cos(q5) - np.cos(q4) * np.sin(q3) * np.sin(q5)),
                    rtol=0, atol=1e-12)
    assert_allclose(g[:, 5], 0.0, rtol=0, atol=1e-12)
    assert np.abs(g[:, 4]).max() > 0.9 * m and np.abs(g[:, 3]).max() > 0.3 * m
