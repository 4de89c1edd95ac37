"""The replication of Section IV, checked against the theory (Proposition 1)."""
import json

import numpy as np
import pytest

from pd_teleop import experiment as ex

SMALL_OFFSET = dict(q0_l=(0.05, 0.1, 0.05, 0.02, -0.02, 0.02),
                    q0_r=(0.0, 0.12, 0.02, 0.0, 0.0, 0.0))


@pytest.fixture(scope='module')
def default_run():
    rec = ex.run(ex.ExperimentConfig.build())
    return rec, ex.summarize(rec)


def frictionless(dt):
    cfg = ex.ExperimentConfig.build(t_on=0.0, t_end=0.3, human=False, friction=False,
                                    torque_limits=False, dt=dt, physics_dt=dt / 2, **SMALL_OFFSET)
    return ex.run(cfg)


def test_energy_balance_without_friction_converges_with_dt():
    """u_h = u_e = 0, no friction: V_dot = -D (the proof), up to the sampled law's error, first
    order in dt: the energy mismatch and V's rise above its initial value (the hold's energy,
    which an accurate integrator does not hide: RK4, the simulation's) shrink with dt."""
    mismatch, rise = [], []
    for dt in (1e-4, 5e-5):
        rec = frictionless(dt)
        V, D = rec['V'], ex.dissipation(rec)
        assert not rec['at_limit'].any() and not rec['saturated'].any()
        assert V[-1] < 0.5 * V[0]
        mismatch.append(abs((V[-1] - V[0]) + D[:-1].sum() * dt))
        rise.append(max(0.0, V.max() - V[0]))
    # Halving dt at least nearly halves the mismatch: it is discretisation error.
    assert mismatch[1] < 0.6 * mismatch[0], mismatch
    # at 20 kHz the sampled law's error is still 39 % of the energy dissipated (RK4 at dt/2; the
    # numerical damping of implicitfast hid part of it: 19 %)
    assert mismatch[1] < 0.5 * abs(V[-1] - V[0])
    assert rise[1] <= 0.5 * rise[0] + 1e-12 and rise[0] < 0.05 * V[0], rise


def test_default_run_converges_below_1mm_and_1deg(default_run):
    """Every sample of the last second (the arms free since the human let go) within 1 mm
    and 1 deg, not only the final one."""
    rec, s = default_run
    assert s['final_position_error_m'] < 1e-3
    assert np.degrees(s['final_orientation_error_rad']) < 1.0
    last = ex.last_second(rec)
    assert last.sum() == 1000
    assert np.linalg.norm(rec['p_l'][last] - rec['p_r'][last], axis=1).max() < 1e-3
    assert np.degrees(ex.orientation_error(rec)[last].max()) < 1.0


def test_V_falls_and_rises_only_by_the_sampling_residual_under_the_proofs_conditions(default_run):
    """The paper's gains on the continuous plant held by a 1 kHz zero-order hold.

    The proof is continuous-time; sampled, the loop is not exactly passive (docs/stability.md:
    the relative gimbal-roll mode has rho = 1.03 at these gains), so V may rise by a small
    residual between samples under the proof's conditions, here at most 1e-4 of V at
    coupling, while overall it falls by four orders of magnitude (friction stops the cycle).
    """
    rec, s = default_run
    assert 0.0 <= s['lyapunov_max_increase'] < 1e-4 * s['V_at_coupling']
    assert s['V_final'] < 1e-4 * s['V_at_coupling']
    # There are such samples: before the human and in the last 3 s.
    free = rec['coupled'] & ~ex.human_active(rec) & ~rec['saturated']
    assert free.sum() > 3000                   # about 3400 on the continuous plant


def test_error_stays_bounded_under_the_human(default_run):
    rec, s = default_run
    assert 0.005 < s['max_position_error_m'] < 0.1  # the human did move the arms apart
    assert s['max_orientation_error_rad'] < np.radians(10)
    # The remote followed the local arm: the local end-effector travelled far more than the error.
    travel = np.ptp(rec['p_l'][rec['t'] >= 4.0], axis=0).max()
    assert travel > 3 * s['max_position_error_m']


def test_gravity_compensation_holds_the_arms_before_coupling(default_run):
    rec, _ = default_run
    before = rec['t'] < 1.5
    for key in ('p_l', 'p_r'):
        assert np.ptp(rec[key][before], axis=0).max() < 1e-5


def test_paper_gravity_model_leaves_a_residual():
    """With (16) instead of the URDF gravity the local arm moves while 'held' (see README)."""
    rec = ex.run(ex.ExperimentConfig.build(t_end=1.4, human=False, gravity='paper'))
    assert np.ptp(rec['p_l'], axis=0).max() > 1e-4


def test_runs_are_deterministic():
    a = ex.run(ex.ExperimentConfig.build(t_end=2.0, human=False))
    b = ex.run(ex.ExperimentConfig.build(t_end=2.0, human=False))
    np.testing.assert_array_equal(a['p_l'], b['p_l'])
    np.testing.assert_array_equal(a['tau_r'], b['tau_r'])


def test_wall_pushes_back_and_only_when_touched():
    # A wall x = -0.02 m facing +x, in the way of the human's path but clear of the start poses.
    cfg = ex.ExperimentConfig.build(t_end=12.0, wall_r=True, wall_point_r=(-0.02, 0.0, 0.0),
                                    wall_normal_r=(1.0, 0.0, 0.0))
    rec = ex.run(cfg)
    inside = rec['p_r'][:, 0] < -0.02
    assert inside.sum() > 100
    assert np.all(rec['u_e'][~inside] == 0)
    # u_e is the force on the wall: along -x, never pulling.
    assert np.all(rec['u_e'][inside, 0] <= 0) and rec['u_e'][inside, 0].min() < -0.05
    # The wall stops the remote while the local arm goes on: penetration stays small and the
    # operator feels the contact as a pose error along x (4.0 mm with RK4 at dt and at dt/10;
    # implicitfast at dt/20, the simulation's integrator before, said 6.5 mm)
    assert -0.02 - rec['p_r'][:, 0].min() < 0.003
    assert rec['p_l'][:, 0].min() < rec['p_r'][:, 0].min() - 0.003


def test_main_writes_summary_and_figures(tmp_path, capsys):
    assert ex.main(['--out', str(tmp_path), '--t-end', '2', '--no-human']) == 0
    s = json.loads((tmp_path / 'summary.json').read_text())
    for key in ('final_position_error_m', 'final_orientation_error_rad',
                'lyapunov_max_increase', 'sim_seconds', 'wall_seconds'):
        assert isinstance(s[key], float)
    # no human phase: no error "under the human" (not 0 mm); the proof's samples are counted
    assert s['max_position_error_m'] is None and s['max_orientation_error_rad'] is None
    assert s['lyapunov_samples'] > 0 and 0 < s['lyapunov_fraction'] < 1
    assert s['sim_seconds'] == pytest.approx(2.0)
    names = sorted(p.name for p in tmp_path.glob('*.png'))
    assert names == ['energy_V.png', 'fig5_positions.png', 'fig6_orientations.png',
                     'fig7_pose_errors.png', 'fig8_linear_velocities.png',
                     'fig9_angular_velocities.png', 'gimbal_torques.png']
    assert s['predicted']['stable'] is False
    # 'stable' is the documented verdict (docs/stability.md), from the summary's own figures:
    # in the last second fewer than 1 % of the samples torque-limited and every gimbal
    # torque's spread below 5 mN m
    assert s['stable'] is (s['last_second_saturated_fraction'] < 0.01
                           and max(s['last_second_gimbal_torque_std_Nm']) < 5e-3), s
    assert 'final position error' in capsys.readouterr().out


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match='multiple'):
        ex.run(ex.ExperimentConfig.build(dt=1e-3, physics_dt=3e-4, t_end=0.01))
    with pytest.raises(ValueError, match='gravity'):
        ex.run(ex.ExperimentConfig.build(gravity='none', t_end=0.01))


def roll_chatter(**kw):
    """Spread of the remote gimbal-roll torque over the last second of a free run [N m]."""
    rec = ex.run(ex.ExperimentConfig.build(human=False, t_end=3.0, **kw))
    return rec['tau_r'][-1000:, 5].std(), rec


def test_halving_the_physics_step_changes_no_reported_figure_materially():
    """The plant is continuous at PHYSICS_DT (one RK4 step a sample): at PHYSICS_DT / 2 the
    paper's gains chatter the same (torque-limited fraction, roll torque spread) and the shipped
    gains stay quiet; implicitfast at dt / 2 (the models' integrator before) shortens the hold
    and the paper's gains look quiet."""
    figures = []
    for physics_dt in (ex.PHYSICS_DT, ex.PHYSICS_DT / 2):
        spread, rec = roll_chatter(physics_dt=physics_dt)
        s = ex.summarize(rec)
        figures.append((spread, s['settled_saturated_fraction']))
        assert not s['stable'] and s['settled_saturated_fraction'] > 0.5
    (a, fa), (b, fb) = figures
    assert abs(a - b) < 0.25 * a and abs(fa - fb) < 0.05
    half, _ = roll_chatter(physics_dt=5e-4, physics_integrator='implicitfast')
    assert half < 1e-3                                    # what hid the instability
    # The shipped gains at PHYSICS_DT / 2, the arms starting at one pose (from 119 mm apart
    # their stiff first pull is torque-limited for a while): no torque-limited sample once
    # coupled and no roll chatter.
    rec = ex.run(ex.ExperimentConfig.shipped(human=False, t_end=3.0, physics_dt=ex.PHYSICS_DT / 2,
                                             q0_r=ex.ExperimentConfig().local.q0))
    s = ex.summarize(rec)
    assert s['settled_saturated_fraction'] < 0.01
    assert max(rec[key][-1000:, 5].std() for key in ('tau_l', 'tau_r')) < 1e-3 < 0.05 < a


def test_delay_in_ms_and_each_way():
    assert ex.ExperimentConfig.build(delay_ms=2.5).link_delays() == (2, 2)      # rounded half-even
    assert ex.ExperimentConfig.build(delay_ms=3.0, delay_rl_ms=1.0).link_delays() == (3, 1)
    assert ex.ExperimentConfig.build(delay=3, delay_rl=2).link_delays() == (3, 2)
    with pytest.raises(ValueError, match='delay'):
        ex.ExperimentConfig.build(delay_ms=-1.0).link_delays()


def test_delay_must_not_be_negative():
    with pytest.raises(ValueError, match='delay'):
        ex.run(ex.ExperimentConfig.build(delay=-1, t_end=0.01))


def test_lyapunov_check_is_nan_when_no_sample_qualifies():
    """Every coupled sample torque-limited: nothing was checked, so no '0 J' (NaN, count 0)."""
    rec = ex.run(ex.ExperimentConfig.build(human=False, t_end=1.6))
    rec['saturated'][:] = True
    s = ex.summarize(rec)
    assert np.isnan(s['lyapunov_max_increase']) and s['lyapunov_samples'] == 0


def test_link_delays_drops_and_reorders_deterministically():
    rng = np.random.default_rng(1)
    link = ex.Link(delay=2, jitter=3, loss=0.2, rng=rng)
    got = []
    for k in range(2000):
        link.send(k, k)
        got += [(k, item) for item in link.deliver(k)]
    arrived = [item for _, item in got]
    assert all(k - item >= 2 and k - item <= 5 for k, item in got)      # delay + jitter
    assert 0.15 < link.lost / 2000 < 0.25 and len(arrived) + link.lost <= 2000
    assert any(b < a for a, b in zip(arrived, arrived[1:]))              # jitter reorders
    again = ex.Link(delay=2, jitter=3, loss=0.2, rng=np.random.default_rng(1))
    assert [again.send(k, k) or again.deliver(k) for k in range(50)] == \
        [[item for kk, item in got if kk == k] for k in range(50)]
