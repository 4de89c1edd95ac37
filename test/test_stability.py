"""The linear analysis of the sampled, delayed loop (pd_teleop.stability), checked against
closed forms, MuJoCo and nonlinear ``experiment`` runs on both sides of its boundary."""
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from numpy.testing import assert_allclose

from pd_teleop import experiment as ex
from pd_teleop import stability as st
from pd_teleop import stability_map
from pd_teleop_sim.models import model_path


@pytest.fixture(scope='module')
def plants():
    return st.package_plants()


@pytest.fixture(scope='module')
def paper(plants):
    return st.LoopConfig(plant_l=plants[0], plant_r=plants[1])


@pytest.fixture(scope='module')
def shipped(plants):
    return st.LoopConfig.shipped(plant_l=plants[0], plant_r=plants[1])


def test_expm_matches_closed_forms():
    t = 0.7
    assert_allclose(st.expm([[0, -t], [t, 0]]), [[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]],
                    atol=1e-14)
    assert_allclose(st.expm(np.diag([-30.0, 2.0, 0.0])), np.diag(np.exp([-30.0, 2.0, 0.0])), rtol=1e-13)
    N = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]) * 40.0   # nilpotent, large norm
    assert_allclose(st.expm(N), np.eye(3) + N + N @ N / 2, rtol=1e-12)
    A = np.random.default_rng(0).normal(size=(6, 6))
    assert_allclose(st.expm(A) @ st.expm(-A), np.eye(6), atol=1e-10)


def test_plant_matches_mujoco_mass_matrix_and_damping(plants):
    """The linear plant is MuJoCo's: mass matrix with armature, joint damping."""
    for plant, scene in zip(plants, ('scene_local.xml', 'scene_remote.xml')):
        m = mujoco.MjModel.from_xml_path(str(model_path(scene)))
        d = mujoco.MjData(m)
        d.qpos[:] = plant.q0
        mujoco.mj_forward(m, d)
        M = np.zeros((6, 6))
        mujoco.mj_fullM(m, d, M)
        assert_allclose(plant.M, M, rtol=1e-9, atol=1e-12)
        assert_allclose(plant.D, m.dof_damping)
        assert_allclose(st.mjcf_armature(model_path(scene.replace('scene_', '')
                        .replace('local', 'phantom_premium_1_5')
                        .replace('remote', 'phantom_premium_1_5_high_force'))), m.dof_armature)


def test_zoh_is_the_limit_of_mujoco_substeps(paper):
    p = paper.plant_l
    Phi, Gam = p.discretise(1e-3)
    errs = []
    for n in (20, 40):
        P2, G2 = p.discretise(1e-3, substeps=n)
        errs.append(np.abs(P2 - Phi).max() + np.abs(G2 - Gam).max() / np.abs(Gam).max())
    assert errs[1] < 0.6 * errs[0]           # first order in the substep


def test_the_simulations_rk4_step_is_the_exact_hold_to_five_digits_and_is_mujocos(paper):
    """The experiment steps each arm with one MuJoCo RK4 step per servo sample: the analysis of
    that plant ('rk4') gives the exact zero-order hold's spectral radius to 1e-5, with and
    without delay (implicitfast at dt/20 under-states it by 0.004); and one MuJoCo RK4 step of
    the arm near rest (no gravity, no Coulomb friction: the linear plant's terms) moves it as
    the 'rk4' map does, to the linearisation's error."""
    for rtt in (0, 2):
        cfg = paper.with_delay(*st.split_round_trip(rtt))
        exact = st.spectral_radius(cfg)
        assert abs(st.spectral_radius(replace(cfg, substeps='rk4')) - exact) < 1e-5
        assert exact - st.spectral_radius(replace(cfg, substeps=20)) > 3e-3
    plant = paper.plant_l
    Phi, Gam = plant.discretise(1e-3, 'rk4')
    m = mujoco.MjModel.from_xml_path(str(model_path('scene_local.xml')))
    m.opt.gravity[:] = 0.0
    m.dof_frictionloss[:] = 0.0
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and m.opt.timestep == 1e-3
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    dq, dv, tau = rng.normal(0, 1e-4, 6), rng.normal(0, 1e-3, 6), rng.normal(0, 1e-3, 6)
    d.qpos[:], d.qvel[:], d.ctrl[:] = plant.q0 + dq, dv, tau
    mujoco.mj_step(m, d)
    want = Phi @ np.concatenate((dq, dv)) + Gam @ tau
    got = np.concatenate((d.qpos - plant.q0, d.qvel))
    assert_allclose(got, want, rtol=1e-3, atol=1e-9)


def test_common_pose_is_an_equilibrium_and_is_factored_out(paper):
    """The reduced matrix drops exactly the six unit eigenvalues of the common poses: its
    spectrum is the full transition matrix's less those (``nontrivial_radius`` takes them off
    the full matrix's eigenvalues, without the equilibrium basis)."""
    cfg = paper.with_delay(2, 1)
    Q, A = st.equilibrium_basis(cfg)
    assert_allclose(A @ Q, Q, atol=1e-10)
    full = np.sort(np.abs(np.linalg.eigvals(A)))[::-1]
    reduced = np.sort(np.abs(np.linalg.eigvals(st.reduced_matrix(cfg))))[::-1]
    assert full.size - reduced.size == 6
    assert st.spectral_radius(cfg) == pytest.approx(nontrivial_radius(A), rel=1e-9)


def growth_rate(A, Q, steps=20000, seed=3):
    """The loop's growth rate per sample by iterating it: z[k+1] = A z[k] from a random state,
    its component along the common poses Q (which A keeps) taken out each sample, normalised;
    the mean log growth over the second half. It converges to the largest |eigenvalue| apart
    from the equilibria's, at the rate of its gap to the next (a few 1e-5 after 20000 samples).
    Without the projection, rounding feeds the kept common-pose component back in, and a loop
    decaying faster than about 1e-16 over the run (0.996 a sample) reads 1."""
    w = np.random.default_rng(seed).normal(size=A.shape[0])
    logs = np.empty(steps)
    for k in range(steps):
        w = A @ w
        w -= Q @ (Q.T @ w)
        logs[k] = np.log(np.linalg.norm(w))
        w /= np.exp(logs[k])
    return float(np.exp(logs[steps // 2:].mean()))


@pytest.mark.parametrize('which', ['paper', 'paper 2+1', 'paper x 0.45', 'shipped', 'shipped 1+1',
                                   'shipped lag 2'])
def test_spectral_radius_is_the_growth_rate_of_the_iterated_loop(paper, shipped, which):
    """rho, independently of the eigenvalue route: the growth per sample of the iterated loop
    (``growth_rate``), on both sides of 1 (the paper's gains 1.030 and 1.111 with a 3-sample
    round trip, 0.9994 at 0.45 of them; the shipped ones 0.9962 and 0.9972 with a 2-sample
    round trip, and 1.043 with two samples of device lag)."""
    cfg = {'paper': paper, 'paper 2+1': paper.with_delay(2, 1), 'paper x 0.45': paper.scaled(0.45),
           'shipped': shipped, 'shipped 1+1': shipped.with_delay(1, 1),
           'shipped lag 2': replace(shipped, lag_l=2)}[which]
    rho = st.spectral_radius(cfg)
    Q, A = st.equilibrium_basis(cfg)
    assert rho == pytest.approx(growth_rate(A, Q), rel=1e-4)


def test_papers_gains_relative_roll_mode_unstable_on_exact_zoh_stable_at_mujoco_half_step(paper):
    mode = st.dominant_mode(paper)
    assert mode.rho > 1.01 and 80 < mode.frequency_hz < 110
    top = {(site, name) for site, name, _ in mode.joints[:2]}
    assert top == {('local', 'gimbal_roll'), ('remote', 'gimbal_roll')}
    assert st.spectral_radius(replace(paper, substeps=2)) < 1.0   # what hid it at dt/2
    assert st.spectral_radius(replace(paper, substeps=20)) > 1.0
    # the independent estimate: about 8 mN m s/rad of gimbal damping needed
    assert 0.006 < st.critical_damping(paper) < 0.010
    # delay makes it worse; no gain scale >= 1 is stable
    for rtt in (2, 4):
        assert st.critical_gain_scale(paper.with_delay(*st.split_round_trip(rtt))) < 0.5


def test_shipped_gains_stable_with_margin_up_to_4ms_round_trip(shipped):
    for rtt in range(0, 5):
        cfg = shipped.with_delay(*st.split_round_trip(rtt))
        m = st.margin(cfg)
        assert m.stable and m.gain_scale >= 2.0, (rtt, m)


def predicted_and_measured(cfg_loop, **kw):
    rho = st.spectral_radius(cfg_loop)
    rec = ex.run(ex.ExperimentConfig.build(human=False, t_end=3.5, **kw))
    return rho, ex.summarize(rec)


@pytest.mark.parametrize('scale, rtt', [(0.45, 0), (0.8, 0), (0.25, 2), (0.45, 2)])
def test_boundary_agrees_with_nonlinear_runs(paper, scale, rtt):
    """On both sides of the predicted boundary (gain scale of the paper's gains, round trip in
    samples), the nonlinear experiment on the continuous plant is quiet exactly when rho < 1."""
    lr = st.split_round_trip(rtt)
    loop = paper.scaled(scale).with_delay(*lr)
    s_crit = st.critical_gain_scale(paper.with_delay(*lr))
    rho, s = predicted_and_measured(loop, k_l=17 * scale, d_l=1.5 * scale, k_r=20 * scale,
                                    d_r=7 * scale, delay=lr[0], delay_rl=lr[1])
    assert abs(scale / s_crit - 1) > 0.15              # each point clearly on one side
    assert s['stable'] == (rho < 1.0), (scale, rtt, rho, s['last_second_saturated_fraction'],
                                        s['last_second_gimbal_torque_std_Nm'])


def with_torque_lag(cfg, lag, site=0):
    """Independent construction of one site's device lag (0 local, 1 remote): the lag-free
    A's torque rows recovered through the plant's input matrix (A_x = Phi + Gam T, Gam of
    full column rank), then fed through ``lag`` torque slots of our own."""
    cfg = cfg.resolved()
    A = st.transition_matrix(cfg)
    plant = (cfg.plant_l, cfg.plant_r)[site]
    N, n = A.shape[0], plant.n
    Phi, Gam = plant.discretise(cfg.dt)
    o = 0 if site == 0 else 2 * cfg.plant_l.n
    rows = slice(o, o + 2 * n)
    plant_part = np.zeros((2 * n, N))
    plant_part[:, o:o + 2 * n] = Phi
    T = np.linalg.lstsq(Gam, A[rows] - plant_part, rcond=None)[0]
    B = np.zeros((N + lag * n, N + lag * n))
    B[:N, :N] = A
    B[rows, :N] = plant_part
    B[N:N + n, :N] = T
    for m in range(1, lag):
        B[N + m * n:N + (m + 1) * n, N + (m - 1) * n:N + m * n] = np.eye(n)
    B[rows, N + (lag - 1) * n:N + lag * n] = Gam
    return B


def nontrivial_radius(A, n_equilibria=6):
    """Largest |eigenvalue| apart from the equilibria's (the n eigenvalues nearest 1, which
    are exactly 1)."""
    ev = np.linalg.eigvals(A)
    ones = np.argsort(np.abs(ev - 1.0))[:n_equilibria]
    assert_allclose(ev[ones], 1.0, atol=1e-7)
    return np.abs(np.delete(ev, ones)).max()


@pytest.mark.parametrize('lag, rtt, site', [(1, 0, 0), (2, 2, 0), (3, 1, 0), (1, 0, 1), (2, 3, 1)])
def test_device_lag_matches_an_independent_construction(shipped, lag, rtt, site):
    cfg = shipped.with_delay(*st.split_round_trip(rtt))
    lagged = replace(cfg, **{('lag_l', 'lag_r')[site]: lag})
    A = st.transition_matrix(lagged)
    B = with_torque_lag(cfg, lag, site)
    assert A.shape == B.shape == (st.transition_matrix(cfg).shape[0] + lag * 6,) * 2
    assert_allclose(A, B, atol=1e-9 * np.abs(B).max())
    assert st.spectral_radius(lagged) == pytest.approx(nontrivial_radius(B), abs=1e-9)


@pytest.mark.parametrize('lag', [1, 2])
def test_shipped_gains_tolerate_one_sample_of_device_lag_not_two(shipped, lag):
    """device:=topic (a driver node) delays the torque by a sample or more: the shipped gains
    are predicted stable with one and unstable with two (the gimbal roll), and the nonlinear
    experiment on the continuous plant, its torques held back as many samples, agrees (quiet
    in its last second, 6 s after the stiff pull from 119 mm apart, or not)."""
    cfg = replace(shipped, lag_l=lag)
    m = st.dominant_mode(cfg)
    assert (m.rho < 1.0) == (lag == 1), m.describe()
    if lag == 2:
        assert m.joints[0][1] == 'gimbal_roll', m.describe()
    rec = ex.run(ex.ExperimentConfig.shipped(human=False, t_end=6.0, lag_l=lag))
    s = ex.summarize(rec)
    assert s['stable'] == (lag == 1), (s['last_second_saturated_fraction'],
                                       s['last_second_gimbal_torque_std_Nm'])


def test_loop_config_is_validated(paper):
    with pytest.raises(ValueError, match='lag_l'):
        st.spectral_radius(replace(paper, lag_l=-1))
    with pytest.raises(ValueError, match='delay_lr'):
        st.spectral_radius(replace(paper, delay_lr=-1))
    with pytest.raises(ValueError, match='k_l'):
        st.spectral_radius(replace(paper, k_l=float('nan')))


def test_stability_map_writes_json_and_figure(tmp_path):
    import json
    assert stability_map.main(['--out', str(tmp_path), '--quick', '--max-rtt', '2']) == 0
    out = json.loads((tmp_path / 'stability_map.json').read_text())
    assert out['sets']['paper']['by_round_trip'][0]['rho'] > 1.0
    assert out['sets']['shipped']['by_round_trip'][0]['rho'] < 1.0
    assert (tmp_path / 'stability_map.png').stat().st_size > 10000
