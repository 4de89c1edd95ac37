"""The gain schedule: the committed table is the analysis's, and a site follows its round trip."""
from dataclasses import replace

import numpy as np
import pytest

from pd_teleop import experiment as ex
from pd_teleop import stability as st
from pd_teleop.defaults import Q0, SHIPPED_GAINS
from pd_teleop.schedule import MARGIN, SCALES, GainSchedule

DT = 1e-3


@pytest.fixture(scope='module')
def schedule():
    return GainSchedule.load('local')


@pytest.mark.parametrize('n', [0, 6, 7, 8, 23, 24])
def test_the_committed_schedule_is_the_stiffest_scale_stable_with_margin(schedule, n):
    """Each entry checked against the analysis here: its scale and twice it stable, the next
    stiffer scale of the ladder not (or not with margin); none where even the softest fails."""
    cfg = st.LoopConfig.shipped().resolved().with_delay(*st.split_round_trip(n))

    def ok(s):
        return st.spectral_radius(cfg.scaled(s)) < 1.0 and st.spectral_radius(cfg.scaled(MARGIN * s)) < 1.0
    scale, rho = schedule.steps[n]
    if scale is None:
        assert not any(ok(s) for s in SCALES[-3:]), n
        return
    assert ok(scale) and rho == pytest.approx(st.spectral_radius(cfg.scaled(scale)), rel=1e-9)
    i = SCALES.index(scale)
    assert i == 0 or not ok(SCALES[i - 1]), (n, scale)


def test_a_round_trip_takes_the_softer_entry_of_its_sample_and_the_next(schedule):
    assert schedule.at(0.0) == schedule.steps[0] and schedule.steps[0][0] == 1.0
    s6, s7 = schedule.steps[6][0], schedule.steps[7][0]
    assert s7 < s6 and schedule.at(0.006)[0] == s7            # 6 samples: min(6, 7)
    assert schedule.at(0.060) == (None, None)                 # beyond the table: pspm
    (k_p, k_o), (d_p, d_o) = schedule.gains(0.5)
    base = SHIPPED_GAINS['local']
    assert (k_p, k_o, d_p, d_o) == tuple(0.5 * base[g] for g in ('k_p', 'k_o', 'd_p', 'd_o'))


def test_a_site_follows_its_round_trip_through_slews_and_modes_without_a_torque_step(schedule):
    """Two sites in lock step, the simulated human moving the local arm, the link's delay
    changed every 3 s: round trips of 2, 10, 30 and again 2 ms. Within 1 s of each change
    both sites use that entry's gains (the delay-robust mode at 30 ms, back to P+d at 2 ms).
    Around each switch of mode the torque changes per sample no more than twice as much as
    in the steady stretch before the first change (about 1 mN m), and through each slew
    (from 20 ms after the link's change: there the pose stream itself stops or bursts) no
    more than ten times (a step would be about 200 times)."""
    cfg = ex.ExperimentConfig.shipped(engage_ramp=0.5, gain_schedule=True, q0_r=Q0['local'],
                                      t_on=0.2)
    (dev_l, core_l), (_, core_r) = ex._site_of('local', cfg), ex._site_of('remote', cfg)
    links = {'to_r': ex.Link(1), 'to_l': ex.Link(1)}
    phases = [(0.0, 1), (3.0, 5), (6.0, 15), (9.0, 1)]             # (from t [s], delay each way)
    n = int(12.0 / DT)
    tau, scale, mode = np.zeros((n, 12)), np.full((n, 2), np.nan), np.zeros((n, 2), dtype=object)
    for k in range(n):
        t = k * DT
        for t0, d in phases:
            if t >= t0 - 1e-12:
                links['to_r'].delay = links['to_l'].delay = d
        if k == int(cfg.t_on / DT):
            for core in (core_l, core_r):
                core.configure(replace(core.params, enabled=True))
        if k == int(1.0 / DT):                        # the human moves the local arm throughout
            dev_l.set_human(True, 11.0)
        stamp = int(round(t * 1e9))
        links['to_r'].send(k, (core_l.sense(t), stamp, core_l.link_packet(t)))
        links['to_l'].send(k, (core_r.sense(t), stamp, core_r.link_packet(t)))
        for core, link in ((core_l, links['to_l']), (core_r, links['to_r'])):
            for pose, s, packet in link.deliver(k):
                core.offer_link(packet, t)
                core.offer_peer(pose[0], pose[1], s, t)
        res = core_l.act(t), core_r.act(t)
        tau[k] = np.concatenate([r.tau for r in res])
        for i, core in enumerate((core_l, core_r)):
            scale[k, i] = core.ctrl.k[0] / SHIPPED_GAINS[core.role]['k_p']
            mode[k, i] = core.mode
        core_l.sync()
        core_r.sync()
    t = np.arange(n) * DT
    expected = [schedule.at(2 * d * DT) for _, d in phases]
    for (t0, _), (s, _) in zip(phases, expected):
        window = (t >= t0 + 1.0) & (t < t0 + 3.0)
        if s is None:
            assert (mode[window] == 'pspm').all(), t0
        else:
            assert (mode[window] == 'pd').all(), t0
            assert np.allclose(scale[window], s, rtol=1e-3), (t0, s, scale[window][[0, -1]])
    assert [e[0] for e in expected] == [1.0, min(schedule.steps[10][0], schedule.steps[11][0]),
                                        None, 1.0]
    step = np.abs(np.diff(tau, axis=0)).max(axis=1)            # step[k]: sample k to k + 1
    ts = t[1:]
    steady = step[(ts > cfg.t_on + 1.0) & (ts < 3.0)].max()
    switches = np.flatnonzero((mode[1:] != mode[:-1]).any(axis=1))
    assert len(switches) >= 2                                   # into pspm and out of it
    near = np.any([np.abs(ts - ts[k]) <= 0.005 for k in switches], axis=0)
    slews = np.any([(ts >= t0 + 0.02) & (ts < t0 + 1.0) for t0, _ in phases[1:]], axis=0)
    # a switch changes nothing in the torque; a slew spreads a gain change over GAIN_TAU, 2 % of
    # it a sample at most (the whole change at once would be 50 times the slew's largest step)
    for name, where, bound in (('mode switches', near, 2.0), ('gain slews', slews, 10.0)):
        assert step[where].max() <= bound * steady, (name, steady, step[where].max())
