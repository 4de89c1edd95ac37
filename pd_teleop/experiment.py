"""Replication of the paper's Section IV in MuJoCo: deterministic, no DDS.

Both PHANTOMs are simulated at the servo rate (1 kHz by default) with the paper's gains.
Timeline (the paper's): gravity compensation only until ``t_on`` = 1.5 s (different initial
poses), then the controllers (12) couple the arms, a simulated human moves the local arm
from 4 s to 22 s, and both are free until 25 s.

Run as ``ros2 run pd_teleop experiment`` or ``python -m pd_teleop.experiment --out DIR``.
Writes ``summary.json`` and the figures (Figs 5-9 of the paper, plus the energy V and the
gimbal torques) to DIR. ``--gains shipped`` runs the package's shipped gains instead.

The plant is continuous: MuJoCo steps it with one RK4 step per 1 ms servo sample
(``PHYSICS_DT``, ``PHYSICS_INTEGRATOR``) under the torque held over the sample, the real
device's zero-order hold: for the linearised loop that is the exact hold to five digits of
its spectral radius (``pd_teleop.stability``), and halving the step changes no reported
figure materially (test/test_experiment.py; the integrators compared: docs/experiment.md).
``implicitfast`` at dt/2, the models' integrator before, shortened the hold and hid the
paper's gains' instability. The summary reports, for the gains run, what the
linear analysis predicts (``predicted``) next to what the run did (``settled_*``).

Transport: each way a delay in samples (``delay``, ``delay_rl``) or in milliseconds
(``delay_ms``, ``delay_rl_ms``), jitter, loss, through two ``Link`` s (seeded).
"""
import argparse
import heapq
import json
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from . import quaternion as quat
from .control import filter_weights, lyapunov_V
from .defaults import PAPER_GAINS, PAPER_LAMBDA, PHYSICS_DT, ROLES, SHIPPED_GAINS, SHIPPED_LAMBDA
from .kinematics import ArmKinematics
from .resources import data_path
from .site import SiteCore, gains, gains_text
from .site_params import per_axis, site_params

#: samples after the coupling's start outside which the torque-limited fraction is counted [s]
SETTLE = 0.5


#: the fields of a run that are not a site's parameters (the rest: ``ExperimentConfig.build``)
RUN_FIELDS = ('t_on', 't_end', 'human', 'human_t_on', 'human_t_off', 'torque_limits', 'delay',
              'delay_rl', 'delay_ms', 'delay_rl_ms', 'jitter', 'loss', 'seed', 'lag_l', 'lag_r')


def _site(role, torque_limits=True, **values):
    """A site's parameters for a run: the controller's snapshot (``site_params``), disabled
    until the timeline's t_on, the paper's step at engagement (engage_ramp 0), and without
    torque limits (bound 1e6 N m) when ``torque_limits`` is false."""
    values = {'enabled': False, 'engage_ramp': 0.0, **values}
    if not torque_limits:
        values.setdefault('tau_max', (1e6,) * 6)
    return site_params(role, None if torque_limits else (1e6,) * 6, **values)


@dataclass
class ExperimentConfig:
    """Everything that defines a run; the defaults are the paper's experiment.

    ``local`` and ``remote`` are the two sites' parameters, snapshots of the controller
    node's own table (``site_params.controller_table``): gains, filter, rate, mode, limits,
    timeouts, and the simulated device (q0, physics_dt, friction, wall), exactly as a
    controller with ``device:=mujoco`` takes them. ``build`` makes one from keywords.
    """

    local: object = field(default_factory=lambda: _site('local', k=PAPER_GAINS['local'][0],
                                                        d=PAPER_GAINS['local'][1],
                                                        Lambda=PAPER_LAMBDA))
    remote: object = field(default_factory=lambda: _site('remote', k=PAPER_GAINS['remote'][0],
                                                         d=PAPER_GAINS['remote'][1],
                                                         Lambda=PAPER_LAMBDA))
    t_on: float = 1.5        #: controllers switched on at [s]
    t_end: float = 25.0      #: end of the run [s]
    human: bool = True       #: simulated human on the local arm (4 s to 22 s)
    human_t_on: float = 4.0
    human_t_off: float = 22.0
    torque_limits: bool = True  #: the devices' torque limits (controller and actuators)
    delay: int = 0           #: transport delay local -> remote (and back, unless delay_rl) [samples]
    delay_rl: int = None     #: transport delay remote -> local [samples] (None: = delay)
    delay_ms: float = None   #: delay local -> remote [ms]; overrides delay (rounded to samples)
    delay_rl_ms: float = None  #: delay remote -> local [ms] (None: = delay_ms)
    jitter: int = 0          #: extra delay, uniform in 0..jitter [servo samples]
    loss: float = 0.0        #: probability that a pose is lost, each way
    seed: int = 0            #: of the link's random jitter and loss (deterministic runs)
    lag_l: int = 0           #: local device lag: its torques drive the arm lag samples late
    lag_r: int = 0           #: remote device lag (a driver node over topics: ``TorqueLag``)

    @classmethod
    def build(cls, gains='paper', **kw):
        """A run from keywords: the run's own fields (``RUN_FIELDS``); a site parameter for
        both sites by its row name (``Lambda=2000.0``, ``mode='pspm'``, ``k_p=200.0``), for one
        site with the suffix _l or _r (``k_l=17.0``, ``wall_r=True``), ``k``/``d`` for both
        axes; ``dt`` [s] for ``rate_hz``; gains: 'paper' or 'shipped' (``defaults``) first."""
        run = {k: kw.pop(k) for k in RUN_FIELDS if k in kw}
        if 'dt' in kw:
            kw['rate_hz'] = 1.0 / kw.pop('dt')
        sites = {}
        for role, suffix in (('local', '_l'), ('remote', '_r')):
            values = (dict(k=PAPER_GAINS[role][0], d=PAPER_GAINS[role][1], Lambda=PAPER_LAMBDA)
                      if gains == 'paper' else dict(SHIPPED_GAINS[role], Lambda=SHIPPED_LAMBDA))
            for part in ({n: v for n, v in kw.items() if not n.endswith(('_l', '_r'))},
                         {n[:-2]: v for n, v in kw.items() if n.endswith(suffix)}):
                values = {**per_axis(values), **per_axis(part)}
            sites[role] = _site(role, run.get('torque_limits', True), **values)
        return cls(local=sites['local'], remote=sites['remote'], **run)

    @classmethod
    def shipped(cls, **kw):
        """The experiment with the package's shipped gains (``defaults.SHIPPED_GAINS``)."""
        return cls.build('shipped', **kw)

    @classmethod
    def from_dict(cls, d):
        """A config from its ``asdict`` form (a run's recorded ``config``)."""
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        for role in ROLES:
            values = dict(d[role])
            d[role] = site_params(role, values.get('tau_max') if not d.get('torque_limits', True)
                                  else None, **values)
        return cls(**d)

    @property
    def dt(self):
        """The servo period [s] (both sites run at the local site's rate)."""
        return 1.0 / self.local.rate_hz

    @property
    def physics_dt(self):
        return self.local.physics_dt


    def link_delays(self):
        """(local -> remote, remote -> local) transport delays [servo samples]."""
        if self.delay_ms is not None:
            back = self.delay_ms if self.delay_rl_ms is None else self.delay_rl_ms
            out = tuple(ms * 1e-3 / self.dt for ms in (self.delay_ms, back))
            out = tuple(int(round(x)) for x in out)
        else:
            out = (self.delay, self.delay if self.delay_rl is None else self.delay_rl)
        for name, v in zip(('local -> remote', 'remote -> local'), out):
            if not (int(v) == v and v >= 0):
                raise ValueError(f'delay {name} must be >= 0 samples, got {v}')
        return int(out[0]), int(out[1])


def config_dict(cfg):
    """A run's config as plain data (``asdict``, the sites' snapshots as dicts, and dt) for its
    record and ``summary.json``."""
    return dict(asdict(cfg), dt=cfg.dt)


class Link:
    """One direction of the pose exchange, counted in servo samples: delay, jitter, loss.

    ``send(k, item)`` at sample k; ``deliver(k)`` returns the items that arrive by sample k,
    in arrival order (a jittered item can overtake an older one: the receiving site sees
    it reordered). Deterministic for a given ``rng``.
    """

    def __init__(self, delay=0, jitter=0, loss=0.0, rng=None):
        if delay < 0 or jitter < 0 or not 0.0 <= loss < 1.0:
            raise ValueError(f'link needs delay >= 0 and jitter >= 0 samples and loss in [0, 1), '
                             f'got {delay}, {jitter}, {loss}')
        self.delay, self.jitter, self.loss = int(delay), int(jitter), float(loss)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._queue = []
        self._n = 0
        self.lost = 0

    def send(self, k, item):
        if self.loss and self.rng.random() < self.loss:
            self.lost += 1
            return
        extra = int(self.rng.integers(0, self.jitter + 1)) if self.jitter else 0
        heapq.heappush(self._queue, (k + self.delay + extra, self._n, item))
        self._n += 1

    def deliver(self, k):
        out = []
        while self._queue and self._queue[0][0] <= k:
            out.append(heapq.heappop(self._queue)[2])
        return out


class TorqueLag:
    """A device whose torques drive the arm ``lag`` samples after they are written.

    What a driver node over topics does to the loop (``stability.LoopConfig.lag_l``): the
    torque written in sample k is applied over sample k + lag (zero before the first).
    Everything else is the wrapped device's.
    """

    def __init__(self, device, lag):
        if int(lag) != lag or lag < 0:
            raise ValueError(f'device lag must be a whole number of samples >= 0, got {lag}')
        self._device = device
        self._queue = deque([np.zeros(device.nq)] * int(lag))
        self.loop_lag = int(lag)

    def write_torques(self, tau):
        self._queue.append(self._device.check_torques(tau))
        self._device.write_torques(self._queue.popleft())

    def __getattr__(self, name):
        return getattr(self._device, name)


def _site_of(role, cfg):
    """(device, core) of one site: the MuJoCo device and the node's ``SiteCore``."""
    from .devices.mujoco_sim import MujocoDevice
    p = cfg.local if role == 'local' else cfg.remote
    device = MujocoDevice(p.model, p.q0, physics_dt=p.physics_dt, integrator=p.physics_integrator,
                          friction=p.friction, torque_limits=cfg.torque_limits)
    if p.wall:
        device.set_wall(True, p.wall_point, p.wall_normal)
    lag = cfg.lag_l if role == 'local' else cfg.lag_r
    if lag:
        device = TorqueLag(device, lag)
    core = SiteCore(device, ArmKinematics(data_path('urdf', p.urdf)), p)
    device.start()
    return device, core


def run(cfg=None, progress=None):
    """Run the experiment; returns a dict of recorded arrays (one row per servo sample).

    Two ``SiteCore`` s (the controller node's code path) on two MuJoCo devices, in lock
    step on simulated time, exchanging poses through two ``Link`` s. ``progress``:
    callable(t_sim) called about every simulated second (or None).
    """
    cfg = cfg or ExperimentConfig()
    if not cfg.t_end > 0:
        raise ValueError(f't_end must be > 0, got {cfg.t_end}')
    if cfg.local.rate_hz != cfg.remote.rate_hz:
        raise ValueError(f'both sites must run at one rate, got {cfg.local.rate_hz} and '
                         f'{cfg.remote.rate_hz} Hz')
    delay_lr, delay_rl = cfg.link_delays()
    dev_l, core_l = _site_of('local', cfg)
    dev_r, core_r = _site_of('remote', cfg)
    rng = np.random.default_rng(cfg.seed)
    to_r, to_l = (Link(d, cfg.jitter, cfg.loss, rng) for d in (delay_lr, delay_rl))

    n = int(round(cfg.t_end / cfg.dt))
    rec = {name: np.full((n, width), np.nan) for name, width in (
        ('p_l', 3), ('xi_l', 4), ('p_r', 3), ('xi_r', 4), ('e', 6), ('twist_l', 6), ('twist_r', 6),
        ('y_dot_l', 7), ('y_dot_r', 7), ('tau_l', 6), ('tau_r', 6), ('u_h', 6), ('u_e', 6))}
    rec['t'] = np.arange(n) * cfg.dt
    rec['V'] = np.full(n, np.nan)
    for flag in ('coupled', 'saturated', 'at_limit', 'ramping'):
        rec[flag] = np.zeros(n, dtype=bool)
    wall_t0 = time.perf_counter()
    next_report = 0.0
    human_on = False
    for k in range(n):
        t = k * cfg.dt
        if t >= cfg.t_on - 1e-12 and not core_l.params.enabled:
            for core in (core_l, core_r):
                core.configure(replace(core.params, enabled=True))
        if cfg.human and not human_on and t >= cfg.human_t_on - 1e-12:
            dev_l.set_human(True, cfg.human_t_off - cfg.human_t_on)
            human_on = True
        stamp = int(round(t * 1e9))
        to_r.send(k, (core_l.sense(t), stamp, core_l.link_packet(t)))
        to_l.send(k, (core_r.sense(t), stamp, core_r.link_packet(t)))
        for core, link in ((core_l, to_l), (core_r, to_r)):
            for pose, s, packet in link.deliver(k):
                core.offer_link(packet, t)
                if pose is not None:
                    core.offer_peer(pose[0], pose[1], s, t)
        res_l, res_r = core_l.act(t), core_r.act(t)
        tw_l, tw_r = dev_l.sim.ee_twist(), dev_r.sim.ee_twist()
        coupled = res_l.coupled and res_r.coupled
        if coupled:
            rec['V'][k] = lyapunov_V(core_l.ctrl.k, core_r.ctrl.k, core_l.ctrl.d, core_r.ctrl.d,
                                     dev_l.kinetic_energy(), dev_r.kinetic_energy(),
                                     res_l.y_dot, res_r.y_dot, res_l.p, res_l.xi,
                                     res_r.p, res_l.xi_peer)
        # The pose error e_lr as the local controller sees it; decoupled, the same error on
        # the short way round.
        rec['e'][k] = res_l.e if res_l.coupled else quat.pose_error(
            res_l.p, res_l.xi, res_r.p, quat.continuous(res_r.xi, res_l.xi))
        rec['coupled'][k] = coupled
        rec['saturated'][k] = res_l.saturated or res_r.saturated
        rec['ramping'][k] = core_l.ramping or core_r.ramping or core_l.slewing or core_r.slewing
        rec['at_limit'][k] = dev_l.sim.at_joint_limit() or dev_r.sim.at_joint_limit()
        core_l.sync()
        core_r.sync()
        for name, value in (('p_l', res_l.p), ('xi_l', res_l.xi), ('p_r', res_r.p),
                            ('xi_r', res_r.xi), ('twist_l', tw_l), ('twist_r', tw_r),
                            ('y_dot_l', res_l.y_dot), ('y_dot_r', res_r.y_dot),
                            ('tau_l', res_l.tau), ('tau_r', res_r.tau),
                            ('u_h', dev_l.u_h), ('u_e', dev_r.u_e)):
            rec[name][k] = value
        if progress is not None and t >= next_report:
            progress(t)
            next_report += 1.0
    rec['wall_seconds'] = time.perf_counter() - wall_t0
    rec['config'] = config_dict(cfg)
    rec['lost_poses'] = to_l.lost + to_r.lost
    return rec


def human_active(rec):
    """Samples where the human or the environment exerts a wrench.

    From ``rec['external']`` when the recording says it directly (the demo, which knows when
    it let its simulated human act), else from the recorded wrenches ``u_h`` and ``u_e``.
    """
    if 'external' in rec:
        return rec['external']
    return (np.abs(rec['u_h']).sum(axis=1) > 0) | (np.abs(rec['u_e']).sum(axis=1) > 0)


def proof_conditions(rec, include_saturated=False):
    """Mask of samples where Proposition 1's conditions hold, so V must not increase.

    Coupled, u_h = u_e = 0, the law (12) applied as written (not torque-limited unless
    ``include_saturated``, not inside an engage ramp or a gain slew, when recorded) and no
    joint at its range limit (the limit constraint stores energy that V does not count); V
    defined (the stiffnesses proportional, ``control.proof_ratio``).
    """
    ok = rec['coupled'] & ~human_active(rec) & ~rec['at_limit'] & np.isfinite(rec['V'])
    if 'ramping' in rec:
        ok &= ~rec['ramping']
    if not include_saturated:
        ok &= ~rec['saturated']
    return ok


def lyapunov_max_increase(rec, include_saturated=False):
    """Largest one-sample increase of V [J] over consecutive samples under ``proof_conditions``.

    NaN when no pair of consecutive samples qualifies (nothing was checked); 0 when V never
    rose where it was checked.
    """
    ok = proof_conditions(rec, include_saturated)
    both = ok[1:] & ok[:-1]
    dV = np.diff(rec['V'])[both]
    return float(max(0.0, dV.max())) if dV.size else float('nan')


def dissipation(rec):
    """The proof's dissipation rate y_l'^T D'_l Lambda y_l' + a y_r'^T D'_r Lambda y_r' [W],
    a = k_p,l / k_p,r (``control.lyapunov_V``)."""
    loc, rem = rec['config']['local'], rec['config']['remote']
    (k_l, _), d_l = gains(loc)
    (k_r, _), d_r = gains(rem)
    return sum(w * np.sum(filter_weights(d) * np.asarray(site['Lambda']) * rec[key] ** 2, axis=1)
               for w, d, site, key in ((1.0, d_l, loc, 'y_dot_l'), (k_l / k_r, d_r, rem, 'y_dot_r')))


def orientation_error(rec):
    """Angle of the disparity xi_l (x) xi_r* per sample [rad]."""
    return np.array([quat.angle(quat.disparity(a, b)) for a, b in zip(rec['xi_l'], rec['xi_r'])])


def settled(rec):
    """Coupled samples outside the first ``SETTLE`` seconds after the coupling started."""
    c = rec['config']
    return rec['coupled'] & (rec['t'] >= c['t_on'] + SETTLE - 1e-12)


def last_second(rec):
    """Mask of the run's last second (the arms free since the human let go, by default)."""
    return rec['t'] >= rec['t'][-1] + rec['config']['dt'] - 1.0 - 1e-12


#: gimbal coupling-torque spread above which a run counts as not quiet [N m]
QUIET_TORQUE_STD = 5e-3


def quiet(summary):
    """The run's verdict 'stable' (True) or not: in its last second, fewer than 1 % of the
    samples torque-limited and every gimbal torque's spread below ``QUIET_TORQUE_STD``."""
    return bool(summary['last_second_saturated_fraction'] < 0.01
                and max(summary['last_second_gimbal_torque_std_Nm']) < QUIET_TORQUE_STD)


def predicted(cfg):
    """The linear analysis of this run's loop (``stability.margin``) as a dict, or None when
    a site runs a mode the analysis does not model (``pspm``); with the gain schedule, its
    entry at the run's round trip (None where that is the delay-robust mode)."""
    loc, rem = cfg['local'], cfg['remote']
    if loc['mode'] != 'pd' or rem['mode'] != 'pd':
        return None
    lr = ExperimentConfig.from_dict(cfg).link_delays()
    if loc.get('gain_schedule'):
        from .schedule import GainSchedule
        scale, rho = GainSchedule.load('local').at(sum(lr) * cfg['dt'])
        return None if scale is None else {'rho': rho, 'stable': rho < 1.0, 'gain_scale': None,
                                           'mode': f'the schedule: {scale:g} x the shipped gains'}
    from . import stability
    plants = stability.package_plants(q_l=loc['q0'], q_r=loc['q0'])
    loop = stability.LoopConfig(*gains(loc), *gains(rem), list(loc['Lambda']),
                                list(rem['Lambda']), cfg['dt'], lr[0], lr[1], plants[0], plants[1],
                                lag_l=cfg.get('lag_l', 0), lag_r=cfg.get('lag_r', 0))
    mode = stability.dominant_mode(loop)
    # the critical gain scale (a bisection) only where the pose history is short
    scale = stability.critical_gain_scale(loop) if sum(lr) <= 10 else None
    return {'rho': mode.rho, 'stable': mode.rho < 1.0, 'gain_scale': scale,
            'mode': mode.describe()}


def summarize(rec):
    cfg = rec['config']
    ok = settled(rec)
    last = last_second(rec)
    # a recording (plot_session) holds no commanded torques nor the experiment's config
    gimbal = ([float(rec[key][last][:, 3:].std(axis=0).max()) for key in ('tau_l', 'tau_r')]
              if 'tau_l' in rec else None)
    pos_err = np.linalg.norm(rec['p_l'] - rec['p_r'], axis=1)
    ori_err = orientation_error(rec)
    t = rec['t']
    human = (t >= cfg['human_t_on']) & (t < cfg['human_t_off']) if cfg['human'] else np.zeros_like(t, bool)
    qualifying = proof_conditions(rec)
    out = {
        'final_position_error_m': float(pos_err[-1]),
        'final_orientation_error_rad': float(ori_err[-1]),
        'max_position_error_m': float(pos_err[human].max()) if human.any() else None,
        'max_orientation_error_rad': float(ori_err[human].max()) if human.any() else None,
        'lyapunov_max_increase': lyapunov_max_increase(rec),
        'lyapunov_samples': int(qualifying.sum()),
        'lyapunov_fraction': float(qualifying.mean()),
        'lyapunov_max_increase_with_saturation': lyapunov_max_increase(rec, include_saturated=True),
        'V_at_coupling': float(rec['V'][rec['coupled']][0]) if rec['coupled'].any() else None,
        'V_final': float(rec['V'][-1]) if rec['coupled'].any() else None,
        'saturated_fraction': float(rec['saturated'].mean()),
        'settled_saturated_fraction': float(rec['saturated'][ok].mean()) if ok.any() else None,
        'last_second_saturated_fraction': float(rec['saturated'][last].mean()),
        'last_second_gimbal_torque_std_Nm': gimbal,
        'lost_poses': int(rec.get('lost_poses', 0)),
        'joint_limit_fraction': float(rec['at_limit'].mean()),
        'sim_seconds': float(t[-1] + cfg['dt']),
        'wall_seconds': float(rec['wall_seconds']),
        'config': cfg,
    }
    out['stable'] = quiet(out) if gimbal is not None else None
    out['predicted'] = predicted(cfg) if 'lag_l' in cfg else None
    return out


def _percent(x):
    return 'n/a' if x is None else f'{x:.2%}'


def print_table(summary, stream=None):
    stream = stream or sys.stdout

    def scaled(key, factor):
        value = summary.get(key)
        return 'no human phase' if value is None else value * factor
    checked = summary.get('lyapunov_samples')
    rows = [('final position error', summary['final_position_error_m'] * 1e3, 'mm'),
            ('final orientation error', np.degrees(summary['final_orientation_error_rad']), 'deg'),
            ('max position error (human)', scaled('max_position_error_m', 1e3), 'mm'),
            ('max orientation error (human)', scaled('max_orientation_error_rad', 180 / np.pi), 'deg'),
            ('largest step increase of V (free)', summary['lyapunov_max_increase'], 'J'),
            ('  ... samples under the proof\'s conditions',
             f"{checked} ({summary['lyapunov_fraction']:.1%})" if checked is not None else 'n/a', ''),
            ('  ... including torque-limited steps', summary['lyapunov_max_increase_with_saturation'], 'J'),
            ('torque-limited, coupled, after 0.5 s', _percent(summary.get('settled_saturated_fraction')), ''),
            ('torque-limited in the last second', _percent(summary.get('last_second_saturated_fraction')), ''),
            ('gimbal torque spread, last second', ' / '.join(f'{v * 1e3:.3g}' for v in
             summary.get('last_second_gimbal_torque_std_Nm') or []) or 'n/a', 'mN m (local / remote)'),
            ('quiet at the end (stable)', str(summary.get('stable')), ''),
            ('V at coupling -> final', f"{summary['V_at_coupling']:.4g} -> {summary['V_final']:.4g}"
             if summary['V_at_coupling'] is not None else 'not coupled', 'J'),
            ('simulated / wall time', f"{summary['sim_seconds']:.1f} / {summary['wall_seconds']:.1f}", 's')]
    for name, value, unit in rows:
        v = f'{value:.4g}' if isinstance(value, float) else value
        unit = '' if value == 'no human phase' else unit
        print(f'  {name:<36} {v:>18} {unit}', file=stream)
    p = summary.get('predicted')
    if p is not None:
        verdict = 'stable' if p['stable'] else 'UNSTABLE'
        scale = 'n/a' if p['gain_scale'] is None else f"{p['gain_scale']:.3g}"
        print(f"  predicted by the linear analysis: {verdict}, rho = {p['rho']:.4f}, critical gain "
              f"scale {scale}; least stable mode {p['mode']}", file=stream)


def gimbal_torque_figure(rec, path):
    """Figure of the gimbal joint torques of both sites against time, the limits dashed."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from .phantom_model import JOINT_NAMES
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, constrained_layout=True)
    c = rec['config']
    loc, rem = c['local'], c['remote']
    for ax, key, site in zip(axes, ('tau_l', 'tau_r'), ROLES):
        for j in (3, 4, 5):
            ax.plot(rec['t'], rec[key][:, j] * 1e3, lw=0.6, label=JOINT_NAMES[j])
        ax.set_ylabel(f'{site} torque [mN m]')
        ax.grid(alpha=0.3)
    axes[0].legend(loc='upper right', fontsize=8, ncol=3)
    axes[1].set_xlabel('t [s]')
    axes[0].set_title(f"gimbal torques: local {gains_text(loc)}; remote {gains_text(rem)}; "
                      f"Lambda={loc['Lambda'][0]:g}, delays "
                      f"{ExperimentConfig.from_dict(c).link_delays()} samples, "
                      f"physics_dt={loc['physics_dt'] * 1e3:g} ms")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(prog='experiment', description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=None,
                        help='output folder (default: a new folder under runs/)')
    parser.add_argument('--gravity', choices=('urdf', 'paper'), default='urdf',
                        help='gravity compensation model (default: urdf)')
    parser.add_argument('--wall', action='store_true', help='add the stiff wall at the remote site')
    parser.add_argument('--no-human', action='store_true', help='no simulated human')
    parser.add_argument('--no-friction', action='store_true', help='frictionless devices')
    parser.add_argument('--t-end', type=float, default=25.0, help='duration [s] (default 25)')
    parser.add_argument('--gains', choices=('paper', 'shipped'), default='paper',
                        help="the paper's gains (the replication, default) or the shipped ones")
    parser.add_argument('--delay', type=int, default=0,
                        help='transport delay of the pose exchange, each way [servo samples] (default 0)')
    parser.add_argument('--delay-ms', type=float, default=None,
                        help='transport delay each way [ms] (overrides --delay; rounded to samples)')
    parser.add_argument('--jitter', type=int, default=0, help='extra delay, uniform 0..J samples')
    parser.add_argument('--loss', type=float, default=0.0, help='probability a pose is lost, each way')
    parser.add_argument('--seed', type=int, default=0, help='seed of jitter and loss')
    parser.add_argument('--physics-dt', type=float, default=PHYSICS_DT,
                        help=f'MuJoCo time step [s] (default {PHYSICS_DT:g}: one RK4 step a sample)')
    args, _ = parser.parse_known_args(argv)  # ignore --ros-args when started by ros2 run
    cfg = ExperimentConfig.build(args.gains, gravity=args.gravity, wall_r=args.wall,
                                 human=not args.no_human, friction=not args.no_friction,
                                 t_end=args.t_end, delay=args.delay, delay_ms=args.delay_ms,
                                 jitter=args.jitter, loss=args.loss, seed=args.seed,
                                 physics_dt=args.physics_dt)
    out = args.out or Path('runs') / time.strftime('experiment-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=True)
    print(f'experiment: {cfg.t_end:.0f} s of simulated teleoperation at {1 / cfg.dt:.0f} Hz '
          f'(local {gains_text(cfg.local)}; remote {gains_text(cfg.remote)}; '
          f'Lambda={cfg.local.Lambda[0]:g})', flush=True)

    def progress(t):
        if t > 0 and abs(t % 5.0) < cfg.dt / 2:
            print(f'  t = {t:4.1f} s', flush=True)
    rec = run(cfg, progress)
    summary = summarize(rec)
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    from .figures import experiment_figures
    figures = experiment_figures(rec, out) + [gimbal_torque_figure(rec, out / 'gimbal_torques.png')]
    print_table(summary)
    print(f'wrote {out / "summary.json"} and {len(figures)} figures to {out}/')
    return 0


if __name__ == '__main__':
    sys.exit(main())
