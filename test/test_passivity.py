"""The delay-robust mode: passive set-position modulation, the energy exchange, the site path.

The spring energies the tank must pay are written by hand (``spring``), not taken from
``control.coupling_energy``, which the modulator itself calls."""
import numpy as np
import pytest

from pd_teleop.link import LinkPacket
from pd_teleop.passivity import SetPositionModulator, check_mode

K = (20.0, 8.0)           # (K_p [N/m], K_o [N m]): the stiffness per axis
XI0 = np.array([1.0, 0.0, 0.0, 0.0])


def rot_x(theta):
    return np.array([np.cos(theta / 2), np.sin(theta / 2), 0.0, 0.0])


def spring(k, dx=0.0, theta=0.0):
    """The coupling spring's energy by hand [J], k = (k_p, k_o): 1/2 k_p dx^2 for positions dx
    [m] apart, plus 2 k_o (1 - cos(theta / 2)) for orientations theta [rad] apart about one
    axis (eta~ = cos(theta / 2); the law's one-hemisphere potential 2 k_o (1 - eta~) holds
    below 174 deg)."""
    return 0.5 * k[0] * dx ** 2 + 2.0 * k[1] * (1.0 - np.cos(theta / 2))


def engaged(p_peer, **kw):
    """A modulator engaged at the own pose (the origin) whose tank paid exactly for the
    spring to p_peer at stiffness K."""
    m = SetPositionModulator(**kw)
    m.engage(np.zeros(3), XI0)
    m.E = spring(K, np.linalg.norm(p_peer))
    p, _, k = m.set_position(K, np.zeros(3), XI0, p_peer, XI0)
    assert k == K and np.allclose(p, p_peer) and m.E == pytest.approx(0.0, abs=1e-12)
    return m


def test_a_coupling_starts_at_the_own_pose_and_creates_no_energy():
    """Engaged 5 cm and 0.2 rad from the peer with an empty tank: the full stiffness (free at
    the own pose), the set-position stays there, nothing spent."""
    m = SetPositionModulator()
    m.engage(np.zeros(3), XI0)
    p, xi, k = m.set_position(K, np.zeros(3), XI0, [0.05, 0.0, 0.0], rot_x(0.2))
    np.testing.assert_allclose(p, [0.0, 0.0, 0.0], atol=1e-3)
    assert k == K and m.E == 0.0 and m.spent == 0.0 and m.limited == 1


def test_a_stiffness_rise_is_paid_and_stops_where_the_tank_does():
    """Held 2 cm and 0.3 rad from the set-position: raising (K_p, K_o) (20, 8) -> (200, 20)
    costs 180 w_p + 12 w_o, w_* = W per unit stiffness of each axis; a tank of half that takes
    both half way, and a lowering is credited."""
    m = engaged([0.02, 0.0, 0.0])
    m.E = spring(K, theta=0.3)
    m.set_position(K, np.zeros(3), XI0, [0.02, 0.0, 0.0], rot_x(0.3))      # paid: rotated too
    w_p, w_o = spring((1.0, 0.0), 0.02), spring((0.0, 1.0), theta=0.3)    # 2e-4 J/(N/m), 0.0224 J/(N m)
    m.E = 0.5 * (180.0 * w_p + 12.0 * w_o)
    _, _, k = m.set_position((200.0, 20.0), np.zeros(3), XI0, [0.02, 0.0, 0.0], rot_x(0.3))
    assert k == pytest.approx((110.0, 14.0)) and m.E == pytest.approx(0.0, abs=1e-12)
    _, _, k2 = m.set_position(K, np.zeros(3), XI0, [0.02, 0.0, 0.0], rot_x(0.3))
    assert k2 == K and m.E == pytest.approx(90.0 * w_p + 6.0 * w_o)


def test_a_move_the_tank_pays_for_is_taken_whole_and_costs_its_energy():
    m = engaged([0.01, 0.0, 0.0])
    m.E, m.spent = 0.01, 0.0
    own = np.zeros(3)
    p, _, _ = m.set_position(K, own, XI0, [0.02, 0.0, 0.0], XI0)
    dW = spring(K, 0.02) - spring(K, 0.01)                # 3e-3 J: 0.01 -> 0.02 m at 20 N/m
    np.testing.assert_allclose(p, [0.02, 0.0, 0.0])
    assert m.E == pytest.approx(0.01 - dW) and m.spent == pytest.approx(dW) and m.fraction == 1.0


def test_a_short_tank_stops_the_set_position_on_the_way_and_empties():
    m = engaged([0.01, 0.0, 0.0])
    m.E = 0.5 * K[0] * (0.015 ** 2 - 0.01 ** 2)           # pays for 0.01 -> 0.015 m only
    p, _, _ = m.set_position(K, np.zeros(3), XI0, [0.05, 0.0, 0.0], XI0)
    assert 0.0149 < p[0] <= 0.015 + 1e-12 and m.E >= 0.0 and m.E < 1e-5
    assert m.limited == 1 and 0 < m.fraction < 0.2
    assert m.lag == pytest.approx(0.05 - p[0])
    p2, _, _ = m.set_position(K, np.zeros(3), XI0, [0.05, 0.0, 0.0], XI0)   # nothing left
    assert p2[0] == pytest.approx(p[0], abs=1e-4)


def test_a_move_that_relaxes_the_spring_is_free_and_credited():
    m = engaged([0.03, 0.0, 0.0])
    p, _, _ = m.set_position(K, np.zeros(3), XI0, [0.01, 0.0, 0.0], XI0)
    np.testing.assert_allclose(p, [0.01, 0.0, 0.0])
    assert m.E == pytest.approx(0.5 * K[0] * (0.03 ** 2 - 0.01 ** 2))


@pytest.mark.parametrize('theta', [0.5, 3.0])
def test_orientation_moves_are_paid_too(theta):
    """A rotation of the received pose by theta about x: 2 K_o (1 - cos(theta / 2)), 0.50 J at
    0.5 rad and 14.9 J at 3 rad (172 deg, still on the law's hemisphere)."""
    m = engaged([0.0, 0.0, 0.0], tank_max=100.0)
    _, xi, _ = m.set_position(K, np.zeros(3), XI0, np.zeros(3), rot_x(theta))
    assert np.allclose(xi, XI0, atol=1e-3)                # an empty tank: no rotation
    m.E = 50.0
    _, xi, _ = m.set_position(K, np.zeros(3), XI0, np.zeros(3), rot_x(theta))
    np.testing.assert_allclose(xi, rot_x(theta))
    assert m.E == pytest.approx(50.0 - 2.0 * K[1] * (1.0 - np.cos(theta / 2)), rel=1e-12)
    assert m.spent == pytest.approx(spring(K, theta=theta), rel=1e-12)


def test_the_filter_dissipation_is_credited_in_part_and_the_tank_is_capped():
    m = SetPositionModulator(tank_max=0.01, credit=0.5)
    y_dot = np.full(7, 0.01)
    m.dissipated((2.0, 3.0), np.full(7, 1000.0), y_dot, 1e-3)    # d_p on 3 rows, d_o on 4
    assert m.E == pytest.approx(0.5 * (3 * 2.0 + 4 * 3.0) * 1000.0 * 1e-4 * 1e-3)
    for _ in range(10000):
        m.dissipated(2.0, np.full(7, 1000.0), np.ones(7), 1e-3)
    assert m.E == 0.01 and m.discarded > 0


def test_energy_packets_are_cumulative_lost_ones_lose_nothing_old_ones_add_nothing():
    a, b = SetPositionModulator(), SetPositionModulator()
    a.E = 0.1
    totals = [a.send() for _ in range(5)]
    assert a.E == pytest.approx(0.1 * (1 - a.share) ** 5)
    assert b.receive(9.0, 0.0) == 0.0                     # first packet of a session: baseline
    assert b.receive(9.0, totals[4]) == pytest.approx(totals[4])   # 1..3 lost: all arrive
    assert b.receive(9.0, totals[2]) == 0.0               # reordered
    assert b.receive(9.0, totals[4]) == 0.0               # repeated
    assert a.E + b.E == pytest.approx(0.1)                # nothing created, nothing lost
    assert b.receive(10.0, 50.0) == 0.0                   # a restarted peer: a new baseline
    before = b.E
    assert b.receive(10.0, 1e9) == pytest.approx(b.tank_max - before)
    assert b.E == b.tank_max                              # a forged total fills at most the cap
    with pytest.raises(ValueError, match='finite'):
        b.receive(10.0, float('nan'))
    c = SetPositionModulator(share=0.1)
    c.E = 1.0
    assert c.send(5) == pytest.approx(1.0 - 0.9 ** 5)     # five samples' share in one packet


def test_link_packets_and_modes_are_checked():
    assert LinkPacket.from_list(LinkPacket(1.0, 2.0, 3.0, 0.5, 0.1).as_list()) == \
        LinkPacket(1.0, 2.0, 3.0, 0.5, 0.1)
    for values, word in (([1, 2, 3], 'needs 5'), ([1, float('inf'), 3, 0, 0], 't_send'),
                         ([1, 2, 3, -1, 0], '>= 0'), ([1, 2, 3, 0, -1], '>= 0')):
        with pytest.raises(ValueError, match=word):
            LinkPacket.from_list(values)
    assert check_mode('pspm') == 'pspm'
    with pytest.raises(ValueError, match='mode'):
        check_mode('tdpa')
    for kw in ({'tank_max': 0.0}, {'share': 1.5}, {'credit': -0.1}):
        with pytest.raises(ValueError):
            SetPositionModulator(**kw)


def _run(mode, **kw):
    """The experiment with both arms started at one pose (aligned: a pspm engagement creates
    no spring energy, so from afar its tank has nothing to pull the arms together with)."""
    from pd_teleop.defaults import Q0
    from pd_teleop.experiment import ExperimentConfig, quiet, run, summarize
    cfg = ExperimentConfig.build(t_end=6.0, human_t_on=2.5, human_t_off=4.0, delay=50, loss=0.1,
                                 seed=3, mode=mode, q0_r=tuple(Q0['local']), **kw)
    rec = run(cfg)
    return rec, summarize(rec), quiet


def test_pspm_keeps_the_paper_gains_stable_at_100_ms_round_trip_and_10_percent_loss():
    """On the experiment (continuous plant, the node's SiteCore): the arms couple, follow the
    human, and are quiet and together in the last second after the human let go."""
    rec, s, quiet = _run('pspm')
    assert rec['lost_poses'] > 0.08 * 2 * len(rec['t'])
    assert quiet(s), s['last_second_gimbal_torque_std_Nm']
    assert s['final_position_error_m'] < 0.002 and s['final_orientation_error_rad'] < 0.01
    t = rec['t']
    twist = np.linalg.norm(rec['twist_r'], axis=1)
    assert twist[t >= 5.0].max() < 0.05                   # at rest: no oscillation left
    assert np.nanmax(rec['V'][t >= 5.0]) < np.nanmax(rec['V'][(t >= 2.0) & (t < 5.0)])
