import numpy as np
import pytest
from numpy.testing import assert_allclose

from pd_teleop import quaternion as quat
from pd_teleop.control import Psi, SiteController, coupling_torques, law_error, lyapunov_V
from pd_teleop.limits import limit_torques
from conftest import random_unit_quaternion


class PoseArm:
    """A 6-joint 'arm' whose pose is set directly and whose Jacobian is given (math tests)."""

    nq = 6

    def __init__(self, J=None):
        self.J = np.eye(6) if J is None else J
        self.p = np.zeros(3)
        self.xi = np.array([1.0, 0, 0, 0])

    def pose_jacobian(self, q):
        return self.p.copy(), self.xi.copy(), self.J

    def gravity(self, q):
        return np.array([0.0, 0.1, 0.05, 0.0, 0.01, 0.0])


def test_psi_structure():
    xi = np.array([0.5, 0.5, 0.5, 0.5])
    P = Psi(xi)
    assert P.shape == (6, 7)
    assert_allclose(P[:3, :3], np.eye(3))
    assert_allclose(P[:3, 3:], 0)
    assert_allclose(P[3:, :3], 0)
    assert_allclose(P[3:, 3:], 0.5 * quat.U(xi).T)


def test_psi_maps_filter_rate_to_angular_rate(rng):
    # Psi^T [v; omega] = [v; xi_dot]: the identity x_dot^T Psi y_dot = v.y_v + xi_dot.y_w of the proof.
    xi = random_unit_quaternion(rng)
    v, omega, y_dot = rng.normal(size=3), rng.normal(size=3), rng.normal(size=7)
    x_dot = np.concatenate((v, omega))
    xi_dot = 0.5 * quat.U(xi) @ omega
    assert_allclose(x_dot @ Psi(xi) @ y_dot, v @ y_dot[:3] + xi_dot @ y_dot[3:], atol=1e-12)


def test_coupling_torques_hand_value():
    J = np.diag([1.0, 2.0, 3.0, 1.0, 1.0, 1.0])
    e = np.array([0.01, 0, 0, 0, 0, 0.1])
    y_dot = np.array([0.001, 0, 0, 0, 0, 0, 0])
    xi = np.array([1.0, 0, 0, 0])
    g = np.array([0, 0.2, 0, 0, 0, 0])
    tau = coupling_torques(J, e, y_dot, xi, k=20.0, d=7.0) + g
    # u = -k e - d Psi y_dot = [-0.2 - 0.007, 0, 0, 0, 0, -2.0]; tau = J^T u + g.
    assert_allclose(tau, [-0.207, 0.2, 0, 0, 0, -2.0], atol=1e-12)
    # per axis, k = (k_p, k_o) = (20, 5), d = (7, 2): the orientation row -k_o e_z = -0.5
    y_dot[5] = 0.01                                    # Psi's omega_y row: 1/2 eta w_y = 0.005
    tau = coupling_torques(J, e, y_dot, xi, k=(20.0, 5.0), d=(7.0, 2.0))
    assert_allclose(tau, [-0.207, 0, 0, 0, -0.01, -0.5], atol=1e-12)


def test_coupling_pulls_each_site_toward_the_other():
    # Local at x = +1 cm, remote at x = 0: the local force is -x, the remote's +x.
    for role, p_own, p_peer, sign in (('local', 0.01, 0.0, -1), ('remote', 0.0, 0.01, +1)):
        arm = PoseArm()
        arm.p = np.array([p_own, 0, 0])
        c = SiteController(arm, role, k=20.0, d=1.0, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 10.0))
        r = c.step(np.zeros(6), np.array([p_peer, 0, 0]), np.array([1.0, 0, 0, 0]))
        f_x = r.tau[0] - arm.gravity(None)[0]
        assert np.sign(f_x) == sign and abs(f_x) == pytest.approx(0.2)


def test_orientation_torque_restores_alignment():
    # Own frame turned +0.2 rad about z relative to the peer: the moment is about -z.
    arm = PoseArm()
    arm.xi = quat.from_axis_angle([0, 0, 1], 0.2)
    c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 10.0))
    r = c.step(np.zeros(6), np.zeros(3), np.array([1.0, 0, 0, 0]))
    m_z = r.tau[5] - arm.gravity(None)[5]
    assert m_z == pytest.approx(-17.0 * np.sin(0.1))


def test_own_quaternion_sign_flip_changes_nothing(rng):
    arm_a, arm_b = PoseArm(), PoseArm()
    mk = lambda arm: SiteController(arm, 'remote', k=20.0, d=7.0, Lambda=1000.0, dt=1e-3,
                                    tau_max=np.full(6, 10.0))
    ca, cb = mk(arm_a), mk(arm_b)
    xi_peer = quat.from_axis_angle([1, 2, 3], 0.3)
    for k in range(40):
        xi = quat.from_axis_angle([0, 1, 0], 0.01 * k)
        arm_a.xi = xi
        arm_b.xi = -xi if k % 3 == 1 else xi  # the measurement flips sign now and then
        arm_a.p = arm_b.p = np.array([0.001 * k, 0, 0])
        ra = ca.step(np.zeros(6), np.zeros(3), xi_peer)
        rb = cb.step(np.zeros(6), np.zeros(3), -xi_peer if k % 4 == 2 else xi_peer)
        assert_allclose(rb.tau, ra.tau, atol=1e-12)
        assert_allclose(rb.y_dot, ra.y_dot, atol=1e-12)


def test_first_peer_sample_takes_the_short_way_round():
    arm = PoseArm()
    c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 10.0))
    xi_peer = -quat.from_axis_angle([0, 0, 1], 0.2)  # eta < 0: same rotation as +0.2 rad
    r = c.step(np.zeros(6), np.zeros(3), xi_peer)
    assert quat.disparity(r.xi, r.xi_peer)[0] > 0
    assert_allclose(r.e[3:], [0, 0, -np.sin(0.1)], atol=1e-12)


def test_torque_limits_scale_the_coupling_and_keep_its_direction():
    arm = PoseArm()
    arm.p = np.array([1.0, 0, 0])  # 1 m error: 17 N
    tau_max = np.array([0.38, 0.32, 0.32, 0.188, 0.188, 0.048])
    c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=tau_max)
    r = c.step(np.zeros(6), np.zeros(3), quat.from_axis_angle([0, 0, 1], 1.0))
    g = arm.gravity(None)
    assert r.saturated and 0 < r.alpha < 1
    assert np.all(np.abs(r.tau) <= tau_max + 1e-15)
    # tau - g is parallel to the unlimited coupling torque, scaled by alpha.
    assert_allclose(r.tau - g, r.alpha * (r.tau_raw - g), atol=1e-12)
    # ... and alpha is the largest such scale: some joint sits at its limit.
    assert np.any(np.isclose(np.abs(r.tau), tau_max))


def test_limit_torques_hand_values():
    tau_max = np.array([1.0, 1.0])
    tau, alpha = limit_torques(np.array([2.0, 0.5]), np.array([0.5, 0.0]), tau_max)
    assert alpha == pytest.approx(0.25)   # 0.5 + 0.25 * 2 = 1
    assert_allclose(tau, [1.0, 0.125])
    tau, alpha = limit_torques(np.array([0.1, -0.2]), np.array([0.1, 0.0]), tau_max)
    assert alpha == 1.0
    assert_allclose(tau, [0.2, -0.2])
    # Gravity alone above a limit: no coupling, that joint clipped.
    tau, alpha = limit_torques(np.array([0.3, 0.0]), np.array([1.5, 0.2]), tau_max)
    assert alpha == 0.0
    assert_allclose(tau, [1.0, 0.2])


def test_decoupled_step_is_gravity_only_and_filter_keeps_running():
    arm = PoseArm()
    c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 10.0))
    for k in range(5):
        arm.p = np.array([0.01 * k, 0, 0])
        r = c.step(np.zeros(6))
        assert not r.coupled
        assert_allclose(r.tau, arm.gravity(None))
    assert r.y_dot[0] > 0  # the filter followed the motion


@pytest.mark.parametrize('p_peer, xi_peer, match', [
    ([np.nan, 0, 0], [1, 0, 0, 0], 'peer position'),
    ([0, 0], [1, 0, 0, 0], 'peer position'),
    ([0, 0, 0], [1, 0.5, 0, 0], 'not a unit'),
    ([0, 0, 0], [1, 0, 0], 'must have 4'),
])
def test_bad_peer_pose_is_refused(p_peer, xi_peer, match):
    c = SiteController(PoseArm(), 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3,
                       tau_max=np.full(6, 1.0))
    with pytest.raises(ValueError, match=match):
        c.step(np.zeros(6), p_peer, xi_peer)


@pytest.mark.parametrize('kwargs', [dict(k=0.0), dict(d=-1.0), dict(k=np.nan), dict(k=(1.0, 0.0)),
                                    dict(d=(1.0, 2.0, 3.0)), dict(Lambda=[1.0] * 3),
                                    dict(Lambda=-5.0)])
def test_bad_gains_are_refused_and_change_nothing(kwargs):
    c = SiteController(PoseArm(), 'local', k=(17.0, 5.0), d=1.5, Lambda=1000.0, dt=1e-3,
                       tau_max=np.full(6, 1.0))
    with pytest.raises(ValueError):
        c.set_gains(**kwargs)
    assert (c.k, c.d) == ((17.0, 5.0), (1.5, 1.5))
    assert_allclose(c.filter.Lambda, 1000.0)


def test_lambda_change_does_not_jump_the_torque():
    arm = PoseArm()
    ca = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 10.0))
    arm2 = PoseArm()
    cb = SiteController(arm2, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 10.0))
    for k in range(20):
        arm.p = arm2.p = np.array([0.002 * k, 0, 0])
        ra = ca.step(np.zeros(6), np.zeros(3), [1, 0, 0, 0])
        cb.step(np.zeros(6), np.zeros(3), [1, 0, 0, 0])
    cb.set_gains(Lambda=200.0)
    # Same (held) pose: the first torque after the change equals the unchanged controller's.
    ra = ca.step(np.zeros(6), np.zeros(3), [1, 0, 0, 0])
    rb = cb.step(np.zeros(6), np.zeros(3), [1, 0, 0, 0])
    assert_allclose(rb.tau, ra.tau, atol=1e-12)


def test_storage_rate_cancels_the_coupling_power(rng):
    """dW/dt = k_p,l p~^T (v_l - v_r) + k_o,l beta~^T (omega_l - omega_r): the identity behind
    V_dot <= 0, with gains per axis proportional between the sites (a = 1/2); V is NaN when
    they are not (no single a)."""
    k_l, k_r = (17.0, 4.0), (34.0, 8.0)
    assert np.isnan(lyapunov_V(k_l, (34.0, 9.0), 1.0, 1.0, 0.0, 0.0, np.zeros(7), np.zeros(7),
                               np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                               np.array([1.0, 0, 0, 0])))
    for _ in range(10):
        xi_l0, xi_r0 = random_unit_quaternion(rng), random_unit_quaternion(rng)
        p_l0, p_r0 = rng.normal(size=3), rng.normal(size=3)
        v_l, v_r, w_l, w_r = (rng.normal(size=3) for _ in range(4))

        def V_at(t):
            xi_l = quat.product(quat.from_axis_angle(w_l, np.linalg.norm(w_l) * t), xi_l0)
            xi_r = quat.product(quat.from_axis_angle(w_r, np.linalg.norm(w_r) * t), xi_r0)
            return lyapunov_V(k_l, k_r, 1.0, 1.0, 0.0, 0.0, np.zeros(7), np.zeros(7),
                              p_l0 + v_l * t, xi_l, p_r0 + v_r * t, xi_r)
        h = 1e-6
        dW = (V_at(h) - V_at(-h)) / (2 * h)
        e = law_error(p_l0, xi_l0, p_r0, xi_r0)     # (10) in one hemisphere: g(eta~) beta~
        assert_allclose(dW, k_l[0] * e[:3] @ (v_l - v_r) + k_l[1] * e[3:] @ (w_l - w_r),
                        rtol=1e-6, atol=1e-8)


def test_role_is_checked():
    with pytest.raises(ValueError, match='role'):
        SiteController(PoseArm(), 'master', k=1.0, d=1.0, Lambda=1.0, dt=1e-3, tau_max=np.ones(6))


def test_coupling_scale_multiplies_the_coupling_torque_only():
    def run(scale):
        arm = PoseArm()
        c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3,
                           tau_max=np.full(6, 10.0))
        return c.step(np.zeros(6), [0.01, 0.0, 0.0], [1.0, 0, 0, 0], scale=scale).tau
    g = PoseArm().gravity(None)
    full = run(1.0)
    assert_allclose(run(0.0), g)                       # engaging starts at gravity only
    assert_allclose(run(0.3) - g, 0.3 * (full - g))
    with pytest.raises(ValueError, match='scale'):
        run(1.5)


def test_servo_path_equals_the_reference_law_on_a_real_arm(rng):
    """sense/act (scalar error, no Psi built, in-place kinematics) against the readable
    reference: kinematics' pose_jacobian and gravity, quat.pose_error, coupling_torques,
    limit_torques; unlimited and torque-limited samples, both quaternion signs."""
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.resources import data_path
    from pd_teleop.filter import VelocityFilter
    arm = ArmKinematics(data_path('urdf', 'phantom_premium_1_5.urdf'))
    ref_arm = ArmKinematics(data_path('urdf', 'phantom_premium_1_5.urdf'))
    c = SiteController(arm, 'remote', k=(20.0, 3.0), d=(7.0, 0.5), Lambda=300.0, dt=1e-3,
                       tau_max=arm.effort_limit)
    f = VelocityFilter(300.0, 1e-3)
    q0 = rng.uniform(0.3 * arm.lower, 0.3 * arm.upper)
    limited = 0
    for n in range(200):
        q = q0 + 0.05 * np.sin(0.03 * n + np.arange(6))
        p_peer = ref_arm.pose(q)[0] + rng.normal(scale=0.02 if n % 2 else 0.2, size=3)
        xi_peer = random_unit_quaternion(rng) * (1 if n % 3 else -1)
        scale = rng.uniform()
        r = c.step(q, p_peer, xi_peer, scale)
        p, xi, J = ref_arm.pose_jacobian(q)
        xi = r.xi if n else xi
        assert_allclose(r.p, p, atol=1e-15)
        assert_allclose(np.abs(r.xi @ ref_arm.pose(q)[1]), 1.0, atol=1e-12)   # same rotation
        y_dot = f.update(np.concatenate((p, r.xi)))
        assert_allclose(r.y_dot, y_dot, atol=1e-9)
        e = law_error(p, r.xi, p_peer, r.xi_peer)
        assert_allclose(r.e, e, atol=1e-14)
        tau_c = scale * coupling_torques(J, e, y_dot, r.xi, (20.0, 3.0), (7.0, 0.5))
        tau, alpha = limit_torques(tau_c, ref_arm.gravity(q), arm.effort_limit)
        assert_allclose(r.tau, tau, atol=1e-9)
        assert r.alpha == pytest.approx(alpha, abs=1e-9)
        limited += r.alpha < 1.0
    assert 0 < limited < 200            # both branches of the limits were exercised


def test_a_sample_never_changes_the_arrays_of_an_earlier_one():
    """The servo path keeps per-sample state (the last orientations, the filter state);
    what a StepResult holds must stay as returned (other threads read the last result while
    the next sample runs)."""
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.resources import data_path
    arm = ArmKinematics(data_path('urdf', 'phantom_premium_1_5.urdf'))
    c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=arm.effort_limit)
    r1 = c.step(np.full(6, 0.1), [0.01, 0.0, 0.0], [1.0, 0, 0, 0])
    kept = {name: np.array(getattr(r1, name)) for name in ('tau', 'tau_raw', 'p', 'xi', 'xi_peer', 'e', 'y_dot')}
    c.step(np.full(6, 0.2), [0.02, 0.0, 0.0], [0.0, 1.0, 0, 0])
    c.step(np.full(6, 0.3))
    for name, value in kept.items():
        assert_allclose(getattr(r1, name), value, err_msg=name)


def test_non_finite_gravity_is_refused_not_limited():
    arm = PoseArm()
    c = SiteController(arm, 'local', k=17.0, d=1.5, Lambda=1000.0, dt=1e-3, tau_max=np.full(6, 1.0),
                       gravity=lambda q: np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(FloatingPointError, match='non-finite'):
        c.step(np.zeros(6), np.zeros(3), [1.0, 0, 0, 0])


def test_the_laws_orientation_error_is_one_for_both_signs_and_the_papers_below_174_degrees(rng):
    """g(eta~) beta~ (quaternion.hemisphere): (10) exactly while eta~ >= 0.05; the same for
    xi_j and -xi_j; e_ij = -e_ji; continuous through 180 deg (g = eta~ / 0.05 inside)."""
    for _ in range(200):
        a, b = random_unit_quaternion(rng), random_unit_quaternion(rng)
        p_a, p_b = rng.normal(size=3), rng.normal(size=3)
        e = law_error(p_a, a, p_b, b)
        assert_allclose(e, law_error(p_a, a, p_b, -b), atol=1e-15)
        assert_allclose(e, -law_error(p_b, b, p_a, a), atol=1e-15)
        eta = float(a @ b)
        plain = quat.pose_error(p_a, a, p_b, b)
        if eta >= 0.05:
            assert_allclose(e, plain, atol=1e-15)
        assert_allclose(e[3:], min(1.0, max(-1.0, eta / 0.05)) * plain[3:], atol=1e-15)
    z = [0.0, 0.0, 1.0]
    errors = [law_error(np.zeros(3), quat.from_axis_angle(z, np.radians(deg)), np.zeros(3),
                        [1.0, 0.0, 0.0, 0.0])[5] for deg in np.linspace(170.0, 190.0, 2001)]
    assert np.abs(np.diff(errors)).max() < 0.01                # no step through 180 deg
    assert errors[0] > 0 > errors[-1]                          # it pulls the short way each side
