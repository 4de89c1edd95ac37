"""Session arrays from recorded topics: unwrapping, resampling, velocities, V."""
import numpy as np
import pytest

from pd_teleop import quaternion as quat
from pd_teleop.recording.session_arrays import experiment_record, resample, twist, unwrap


def rotation_series(t, omega):
    """xi(t) for a constant world angular velocity omega from identity."""
    w = np.linalg.norm(omega)
    return np.array([quat.from_axis_angle(omega / w, w * ti) for ti in t])


def test_unwrap_removes_sign_flips():
    xi = rotation_series(np.linspace(0, 1, 50), np.array([0.0, 0.0, 2.0]))
    flipped = xi.copy()
    flipped[10:30] *= -1
    flipped[40:] *= -1
    np.testing.assert_allclose(unwrap(flipped), xi)


def test_twist_from_poses_matches_the_motion():
    t = np.linspace(0, 1, 1001)
    omega = np.array([0.3, -1.2, 0.7])
    v = np.array([0.01, 0.02, -0.03])
    p = t[:, None] * v
    xi = rotation_series(t, omega)
    xi[::7] *= -1                                   # signs as a sender might give them
    tw = twist(t, p, xi)
    np.testing.assert_allclose(tw[:, :3], np.tile(v, (t.size, 1)), atol=1e-9)
    np.testing.assert_allclose(tw[5:-5, 3:], np.tile(omega, (t.size - 10, 1)), atol=1e-5)


def test_resample_interpolates_and_does_not_extrapolate():
    t = np.array([0.0, 1.0, 2.0])
    p = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    xi = rotation_series(t, np.array([0.0, 0.0, 0.5]))
    pg, xg = resample(t, p, xi, np.array([-0.5, 0.5, 1.5, 2.5]))
    assert np.isnan(pg[0]).all() and np.isnan(pg[3]).all()
    np.testing.assert_allclose(pg[1:3, 0], [0.5, 1.5])
    np.testing.assert_allclose(np.linalg.norm(xg[1:3], axis=1), 1.0)
    assert quat.angle(xg[1]) == pytest.approx(0.25, abs=1e-3)


def test_record_builds_the_experiments_arrays():
    t = np.arange(0, 2.0, 1e-3)
    p_l = np.tile([0.01, 0.0, 0.0], (t.size, 1))
    p_r = np.zeros((t.size, 3))
    xi = np.tile([1.0, 0, 0, 0], (t.size, 1))
    te = np.arange(0, 2.0, 1e-2)
    # [kinetic, filter, W, coupled, saturated]; coupled from 1 s on
    rows_l = np.column_stack([np.full(te.size, 0.1), np.full(te.size, 0.2), np.full(te.size, 0.5),
                              te >= 1.0, np.zeros(te.size)])
    rows_r = np.column_stack([np.full(te.size, 0.3), np.full(te.size, 0.4), np.full(te.size, 0.5),
                              te >= 1.0, np.zeros(te.size)])
    cfg = dict(local={'k_p': 10.0, 'k_o': 5.0}, remote={'k_p': 20.0, 'k_o': 10.0}, t_on=1.0, human=False,
               human_t_on=4.0, human_t_off=22.0)
    rec = experiment_record((t, p_l, xi), (t + 5e-4, p_r, xi), (te, rows_l), (te, rows_r), cfg, 1e-3)
    assert rec['t'][0] == pytest.approx(5e-4) and rec['p_l'].shape == (rec['t'].size, 3)
    np.testing.assert_allclose(rec['e'][:, 0], 0.01)
    assert not rec['coupled'][rec['t'] < 0.99].any() and rec['coupled'][rec['t'] > 1.01].all()
    V = rec['V'][rec['coupled']]
    np.testing.assert_allclose(V, 0.1 + 0.2 + 0.5 * (0.3 + 0.4) + 0.5)   # a = k_p,l / k_p,r
    assert np.isnan(rec['V'][~rec['coupled']]).all()
    cfg['remote']['k_o'] = 20.0                     # not proportional: V is not the proof's
    rec = experiment_record((t, p_l, xi), (t + 5e-4, p_r, xi), (te, rows_l), (te, rows_r), cfg, 1e-3)
    assert np.isnan(rec['V']).all()


def test_the_engagement_is_timed_per_site_with_the_offset_it_started_from():
    """The local site couples at 1.0 s, the remote at 1.2 s; the arms 10 mm and a 0.4 rad yaw
    apart until 1.1 s, then together: the skew 0.2 s, the offset at the first coupling."""
    from pd_teleop.recording.plot_session import engagement
    t = np.arange(0, 2.0, 1e-3)
    p_l = np.where((t < 1.1)[:, None], [0.01, 0.0, 0.0], 0.0)
    xi_l = np.where((t < 1.1)[:, None], quat.from_axis_angle(np.array([0.0, 0, 1]), 0.4),
                    [1.0, 0, 0, 0])
    xi_r = np.tile([1.0, 0, 0, 0], (t.size, 1))
    te = np.arange(0, 2.0, 1e-2)

    def rows(t_on):
        return np.column_stack([np.zeros(te.size), np.zeros(te.size), np.zeros(te.size),
                                te >= t_on - 1e-9, np.zeros(te.size)])
    cfg = dict(local={'k_p': 10.0, 'k_o': 10.0}, remote={'k_p': 10.0, 'k_o': 10.0}, t_on=1.0, human=False,
               human_t_on=4.0, human_t_off=22.0)
    rec = experiment_record((t, p_l, xi_l), (t, np.zeros((t.size, 3)), xi_r), (te, rows(1.0)),
                            (te, rows(1.2)), cfg, 1e-3)
    e = engagement(rec)
    assert e['first_coupled_local_s'] == pytest.approx(1.0) and e['first_coupled_remote_s'] == pytest.approx(1.2)
    assert e['engage_skew_s'] == pytest.approx(0.2)
    assert e['position_error_at_engage_m'] == pytest.approx(0.01)
    assert e['orientation_error_at_engage_rad'] == pytest.approx(0.4)
    rec['coupled_r'][:] = False                                  # the remote never coupled
    assert engagement(rec)['engage_skew_s'] is None and engagement(rec)['first_coupled_remote_s'] is None


def test_record_refuses_recordings_that_do_not_overlap():
    t = np.arange(0, 1.0, 1e-3)
    xi = np.tile([1.0, 0, 0, 0], (t.size, 1))
    pose = (t, np.zeros((t.size, 3)), xi)
    late = (t + 5.0, np.zeros((t.size, 3)), xi)
    e = (np.zeros(0), np.zeros((0, 5)))
    with pytest.raises(ValueError, match='overlap'):
        experiment_record(pose, late, e, e, dict(local={'k': 1.0}, remote={'k': 1.0}), 1e-3)
