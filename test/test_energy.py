"""The energy argument and the guard where the site core could break them (SiteCore driven with
held devices, no ROS): one orientation hemisphere for the pair, a tank that pays for every
change of the spring it causes, a round trip that cannot be steered, a guard that fails
closed, a plausibility check that a stamp cannot open."""
import math

import numpy as np
import pytest
import test_site

from pd_teleop import quaternion as quat
from pd_teleop.control import coupling_energy
from pd_teleop.defaults import URDF
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.plausibility import PoseCheck
from pd_teleop.resources import data_path
from pd_teleop.site import SiteCore
from pd_teleop.site_params import site_params
from pd_teleop_sim.models import Q0

DT = 1e-3
ROLL = 5                        #: the gimbal roll joint (the stylus axis)


class HeldDevice(test_site.HeldDevice):
    """test_site's held device, at rest: no kinetic energy."""

    kinetic = 0.0


def held_core(role, q, **params):
    kin = ArmKinematics(data_path('urdf', URDF[role]))
    dev = HeldDevice(q)
    return SiteCore(dev, kin, site_params(role, **params)), dev


class Pair:
    """Two cores on held devices in lock step, poses exchanged within the sample."""

    def __init__(self, **params):
        self.l, self.dev_l = held_core('local', Q0['local'], **params)
        self.r, self.dev_r = held_core('remote', Q0['local'], **params)
        self.t = 0.0

    def sample(self):
        self.t += DT
        t, stamp = self.t, int(round(self.t * 1e9))
        pl, pr = self.l.sense(t), self.r.sense(t)
        self.r.offer_peer(pl[0], pl[1], stamp, t)
        self.l.offer_peer(pr[0], pr[1], stamp, t)
        return self.l.act(t), self.r.act(t)


# --- 1. one orientation hemisphere for the pair ---------------------------------------------
def test_the_sites_keep_opposite_orientation_errors_when_one_re_engages_past_180_degrees():
    """A hand turns the two styli apart, 0 to 200 deg of relative roll, while coupled (the
    gimbal torques are easily overpowered); then the local site alone re-engages (an enabled
    toggle). The two errors must stay opposite (e_lr = -e_rl, the proof's antisymmetry): the
    same sign of the relative quaternion at both sites, every sample."""
    pair = Pair(engage_ramp=0.0)
    for _ in range(5):
        pair.sample()
    errors = []
    for i in range(1, 201):                        # 1 deg a sample each way: 200 deg apart
        pair.dev_l.q[ROLL] = Q0['local'][ROLL] + math.radians(0.5 * i)
        pair.dev_r.q[ROLL] = Q0['local'][ROLL] - math.radians(0.5 * i)
        errors.append(pair.sample())
    for core in (pair.l,):                           # the local site alone re-engages
        core.configure(site_params('local', engage_ramp=0.0, enabled=False))
    pair.sample()
    pair.l.configure(site_params('local', engage_ramp=0.0))
    for _ in range(20):
        errors.append(pair.sample())
    worst = max(np.abs(rl.e[3:] + rr.e[3:]).max() for rl, rr in errors if rl.coupled and rr.coupled)
    assert worst < 1e-9, f'e_lr + e_rl up to {worst:.3f}: the sites turn the same way'


# --- 2 and 3. a tank that pays for everything -----------------------------------------------
def applied_spring(core):
    """The spring energy at the stiffness the law applies, to the set-position [J]."""
    tank = core.tank
    p_set, xi_set = tank._set
    p, xi = core.last.p, core.last.xi
    return coupling_energy(tank.stiffness, p, xi, p_set, xi_set)


def pspm_core(**params):
    core, dev = held_core('remote', Q0['remote'], mode='pspm', engage_ramp=0.0, **params)
    return core, dev


def offer(core, p, xi, t):
    core.offer_peer(p, xi, int(round(t * 1e9)), t)


def test_pspm_creates_no_energy_when_the_peer_turns_through_180_degrees():
    """The arm held still, the received peer orientation turned 150 -> 230 deg about z in
    small steps: tank plus spring energy must never rise (was: 19.8 J -> 37.1 J)."""
    core, _ = pspm_core(k=10.0)
    t = 0.0
    p0, xi0 = core.sense(t)
    core.act(t)
    storage = []
    for deg in np.linspace(150.0, 230.0, 801):
        t += DT
        core.sense(t)
        offer(core, p0, quat.product(quat.from_axis_angle([0, 0, 1], math.radians(deg)), xi0), t)
        core.act(t)
        storage.append(core.tank.E + applied_spring(core))
    rise = max(b - a for a, b in zip(storage, storage[1:]))
    assert rise <= 1e-9 and storage[-1] <= storage[0] + 1e-9, (storage[0], storage[-1], rise)


def test_pspm_a_gain_raise_and_an_engagement_are_paid_by_the_tank():
    """Held 2 cm and 5 deg from the peer: engaging creates no spring energy (the set-position
    starts at the site's own pose), and raising k 10 -> 100 -> 10,000 does not raise tank plus
    spring energy (was: 0.021 -> 0.21 -> 21 J with the tank at 0)."""
    core, _ = pspm_core(k=10.0)
    t = 0.0
    p0, xi0 = core.sense(t)
    core.act(t)
    p_peer = p0 + np.array([0.02, 0.0, 0.0])
    xi_peer = quat.product(quat.from_axis_angle([0, 0, 1], math.radians(5.0)), xi0)
    storage = []
    for k in (10.0, 100.0, 10000.0):
        core.configure(site_params('remote', mode='pspm', engage_ramp=0.0, k=k))
        for _ in range(300):
            t += DT
            core.sense(t)
            offer(core, p_peer, xi_peer, t)
            core.act(t)
            storage.append(core.tank.E + applied_spring(core))
    assert storage[0] <= 1e-9                      # engaged at its own pose: no spring yet
    assert max(storage) <= 1e-9, max(storage)       # and nothing paid it since


# --- 4. a round trip that cannot be steered, a guard that fails closed ------------------------
def test_an_inflated_hold_or_a_replayed_echo_cannot_steer_the_round_trip():
    from pd_teleop.link import DelayEstimator, LinkPacket
    a = DelayEstimator()
    true_rtt = 0.0405
    sends = [a.outgoing(k * 0.005) for k in range(20)]          # 200 Hz
    t = sends[-1].t_send + true_rtt
    honest = a.incoming(LinkPacket(7.0, 1.0, sends[-1].t_send, 0.0, 0.0), t)
    assert honest == pytest.approx(true_rtt)
    # the peer says it held our echo 40 ms (longer than we send: it cannot have)
    assert a.incoming(LinkPacket(7.0, 2.0, sends[-1].t_send, 0.040, 0.0), t) is None
    # an old echo of ours replayed after a newer one was echoed (inflates the round trip)
    assert a.incoming(LinkPacket(7.0, 3.0, sends[2].t_send, 0.0, 0.0), t + 2.9) is None
    assert a.rejected == 2 and a.round_trip(t) == pytest.approx(true_rtt)
    assert a.round_trip(t + 10.0) is None           # stale: no estimate after the time-out


def test_the_guard_refuses_a_gain_raise_it_cannot_predict():
    from test_guard import model
    from pd_teleop.guard import MAX_ANALYSED_RTT, Guard
    g = Guard(model('local'), DT)
    g.set_peer(model('remote'))
    g.set_delay(MAX_ANALYSED_RTT * 1.2)                # a genuine 60 ms link in mode pd
    reason = g.refusal(k_p=500.0)
    assert reason is not None and 'cannot be predicted' in reason and 'beyond' in reason
    assert g.refusal(k_o=5.0) is None                    # lowering is accepted
    g2 = Guard(model('local'), DT)
    assert 'cannot be predicted' in g2.refusal(k_p=500.0)   # no peer model yet
    g2.set_peer(model('remote', mode='pspm'))
    assert 'mixed modes' in (g2.refusal(k_p=500.0) or '')


# --- 5. a stamp that cannot open the checks ---------------------------------------------------
def test_a_future_stamp_within_the_tolerance_opens_neither_the_speed_nor_the_order_check():
    xi = np.array([1.0, 0.0, 0.0, 0.0])
    now = 10 ** 18
    c = PoseCheck(frame_id='world', future_tolerance=0.1)
    for i in range(100):                                # a genuine 1 kHz stream, 2 ms old
        t, stamp = 1.0 + i * DT, now + i * 1_000_000
        assert c.check([0.0, 0.0, 1e-5 * i], xi, stamp, t, 'world', stamp + 2_000_000) is None
    t, stamp = 1.1, now + 100 * 1_000_000
    # a 0.30 m jump 1 ms after the last pose, stamped 99 ms ahead: refused
    assert c.check([0.30, 0.0, 0.0], xi, stamp + 99_000_000, t, 'world', stamp) is not None
    genuine = 0
    for i in range(101, 1101):                          # + a 50 Hz stream stamped +99 ms
        t, stamp = 1.0 + i * DT, now + i * 1_000_000
        if i % 20 == 0:
            c.check([0.0, 0.0, 0.001 * i], xi, stamp + 99_000_000, t, 'world', stamp + 2_000_000)
        genuine += c.check([0.0, 0.0, 1e-5 * i], xi, stamp, t, 'world', stamp + 2_000_000) is None
    assert genuine >= 990, f'{1000 - genuine} of 1000 genuine poses refused'


# --- smaller ones -----------------------------------------------------------------------------
def run_samples(core, t, n):
    """n samples of ``core`` from time t [s]; the time after them."""
    for _ in range(n):
        t += DT
        core.sense(t)
        core.act(t)
    return t


def test_a_device_outage_restarts_the_filter():
    """The device fails for 50 samples while the arm moves 3 cm; back, the filter restarts
    from the pose it reads: no estimate of the whole displacement over one sample."""
    core, dev = held_core('local', Q0['local'])
    t = run_samples(core, 0.0, 20)
    dev.fail = True
    for _ in range(50):
        t += DT
        assert core.sense(t) is None
        core.act(t)
    dev.fail = False
    dev.q[0] += 0.15                                    # about 3 cm at the wrist
    t += DT
    core.sense(t)
    res = core.act(t)
    assert np.abs(res.y_dot).max() < 1e-9, res.y_dot


def test_a_read_that_cannot_be_measured_restarts_the_filter_too():
    """The device returns non-finite angles for 50 samples (a glitch, not a DeviceError) while
    the arm moves: back, the filter restarts from the pose it reads (no damping kick)."""
    core, dev = held_core('local', Q0['local'])
    t = run_samples(core, 0.0, 20)
    good = dev.q.copy()
    dev.q[:] = np.nan
    for _ in range(50):
        t += DT
        assert core.sense(t) is None
        core.act(t)
    dev.q = good
    dev.q[0] += 0.15
    t += DT
    core.sense(t)
    res = core.act(t)
    assert np.abs(res.y_dot).max() < 1e-9, res.y_dot


# --- the ledger -------------------------------------------------------------------------------
class Channel:
    """One direction of the exchange in samples: random delay 0..4, loss, duplicates (so also
    reordering), seeded."""

    def __init__(self, rng, loss=0.1, duplicate=0.05):
        self.rng, self.loss, self.duplicate, self.queue = rng, loss, duplicate, []

    def send(self, k, item):
        for _ in range(2 if self.rng.random() < self.duplicate else 1):
            if self.rng.random() >= self.loss:
                self.queue.append((k + int(self.rng.integers(0, 5)), item))

    def deliver(self, k):
        out = [item for due, item in self.queue if due <= k]
        self.queue = [(due, item) for due, item in self.queue if due > k]
        return out


def spring(core, p=None, xi=None):
    """The spring energy [J] the site's coupling holds (0 when decoupled), of its own pose
    (p, xi) (default: the last sensed) to the set-position, at the stiffness paid for."""
    tank = core.tank
    if not core.coupled or tank._set is None or core.last is None:
        return 0.0
    if p is None:
        p, xi = core.last.p, core.last.xi
    return coupling_energy(tank.stiffness, p, xi, *tank._set)


def ledger_run(seed, samples=120):
    """One random sequence of events on a pspm pair; returns (largest excess of storage over
    initial storage + operator work + credited dissipation, over the allowance of 1e-6 J an
    event [J], that largest excess itself [J], events)."""
    rng = np.random.default_rng(seed)
    params = dict(mode='pspm', engage_ramp=float(rng.choice([0.0, 0.02])), tank_share=0.05)
    cores = {}
    for role in ('local', 'remote'):
        core, dev = held_core(role, Q0[role], **params)
        cores[role] = (core, dev, ArmKinematics(data_path('urdf', URDF[role])))
    to = {'local': Channel(rng), 'remote': Channel(rng)}         # to[role]: what role receives
    supplied, worst, raw, events = 0.0, -math.inf, -math.inf, 0
    for k in range(samples):
        t = (k + 1) * DT
        for role, (core, dev, kin) in cores.items():
            before = spring(core)
            r = rng.random()
            if r < 0.02:                                          # engage or disengage
                core.configure(site_params(role, **params, enabled=not core.params.enabled))
                events += 1
            elif r < 0.04:                                        # new stiffnesses (slewed)
                core.configure(site_params(role, **params, enabled=core.params.enabled,
                                           k_p=float(rng.uniform(1.0, 200.0)),
                                           k_o=float(rng.uniform(1.0, 50.0))))
                events += 1
            elif r < 0.05:                                        # a new Lambda
                core.configure(site_params(role, **params, enabled=core.params.enabled,
                                           k_p=core.params.k_p, k_o=core.params.k_o,
                                           Lambda=float(rng.uniform(200, 3000))))
                events += 1
            elif r < 0.06:                                        # an outage starts or ends
                dev.fail = not dev.fail
                events += 1
            # the operator: a wander, and now and then a turn of the roll through 180 deg
            step = rng.normal(0.0, 0.004, 6)
            if rng.random() < 0.01 or getattr(dev, 'turning', 0):
                dev.turning = getattr(dev, 'turning', 0) or 90
                step[ROLL] += math.radians(4.0)
                dev.turning -= 1
            dev.q = np.clip(dev.q + step, kin.lower, kin.upper)
            p_new, xi_new = kin.pose(dev.q)
            supplied += spring(core, p_new, xi_new) - before     # the operator's work
        poses = {role: cores[role][0].sense(t) for role in cores}
        for role, (core, _, _) in cores.items():
            peer = 'remote' if role == 'local' else 'local'
            to[peer].send(k, (poses[role], int(round(t * 1e9)), core.link_packet(t)))
        for role, (core, _, _) in cores.items():
            for pose, stamp, packet in to[role].deliver(k):
                core.offer_link(packet, t)
                if pose is not None:
                    core.offer_peer(pose[0], pose[1], stamp, t)
            core.act(t)
        tanks = [cores[r][0].tank for r in ('local', 'remote')]
        in_flight = (tanks[0].sent - tanks[1].received) + (tanks[1].sent - tanks[0].received)
        storage = sum(tk.E for tk in tanks) + sum(spring(c) for c, _, _ in cores.values()) + in_flight
        credit = sum(tk.from_dissipation for tk in tanks)
        excess = storage - (supplied + credit)
        raw = max(raw, excess)
        worst = max(worst, excess - 1e-6 * events - 1e-12)
    return worst, raw, events


def test_the_energy_ledger_holds_over_random_sequences_of_events():
    """Over 1000 random sequences on a pair in mode pspm (engage and disengage, k and Lambda
    changes, outages, turns through 180 deg, link packets and poses delayed, duplicated,
    reordered and lost, the operator moving both arms), the storage (tanks + springs + the
    energy in flight) never exceeds the initial storage (0) plus what the operator supplied
    and the filters' dissipation credited, plus 1e-6 J per event (1e-12 J of rounding when
    a sequence has none)."""
    results = [ledger_run(seed) for seed in range(1000)]
    events = sum(e for *_, e in results)
    print(f'\nenergy ledger: 1000 sequences, {events} events, largest excess of the storage '
          f'over its sources {max(r for _, r, _ in results):.3g} J')
    assert max(w for w, _, _ in results) <= 0.0, max(results)


def test_the_hold_bound_is_the_longest_of_the_recent_send_intervals():
    """``max_hold`` (kept in O(1) a packet) equals the longest of the last 64 intervals between
    own sends plus the slack, computed by brute force, on irregular send times."""
    import random
    from pd_teleop.link import HOLD_SLACK, SEND_WINDOW, DelayEstimator
    rng, a, times, t = random.Random(1), DelayEstimator(), [], 0.0
    assert a.max_hold() == math.inf
    for _ in range(2000):
        t += rng.choice([0.005, 0.005, 0.005, 0.001, 0.02, 0.003])
        a.outgoing(t)
        times.append(t)
        w = times[-SEND_WINDOW - 1:]
        if len(w) > 1:
            assert a.max_hold() == pytest.approx(max(b - x for x, b in zip(w, w[1:])) + HOLD_SLACK,
                                                 abs=1e-12)
