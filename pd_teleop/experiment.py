"""Replication of the paper's Section IV in MuJoCo: deterministic, no DDS.

Both PHANTOMs are simulated at the servo rate (1 kHz by default) with the paper's gains.
Timeline (the paper's): gravity compensation only until ``t_on`` = 1.5 s (different initial
poses), then the controllers (12) couple the arms, a simulated human moves the local arm
from 4 s to 22 s, and both are free until 25 s.

Run as ``ros2 run pd_teleop experiment`` or ``python -m pd_teleop.experiment --out DIR``.
Writes ``summary.json`` and the figures (Figs 5-9 of the paper, plus the energy V) to DIR.
"""
import argparse
import json
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import quaternion as quat
from .control import SiteController, lyapunov_V
from .kinematics import ArmKinematics
from .phantom import TABLE_I_LOCAL, TABLE_I_REMOTE, gravity_eq16_urdf
from pd_teleop_sim.models import Q0

@dataclass
class ExperimentConfig:
    """Everything that defines a run; the defaults are the paper's experiment."""

    k_l: float = 17.0        #: local stiffness gain [N/m, N m]
    d_l: float = 1.5         #: local damping gain
    k_r: float = 20.0        #: remote stiffness gain
    d_r: float = 7.0         #: remote damping gain
    Lambda: float = 1000.0   #: filter rates, both sites [1/s]
    dt: float = 1e-3         #: servo period [s]
    physics_dt: float = 5e-4  #: MuJoCo time step [s] (dt must be a multiple)
    t_on: float = 1.5        #: controllers switched on at [s]
    t_end: float = 25.0      #: end of the run [s]
    human: bool = True       #: simulated human on the local arm (4 s to 22 s)
    human_t_on: float = 4.0
    human_t_off: float = 22.0
    wall: bool = False       #: stiff wall in the remote environment
    wall_point: tuple = (0.06, 0.0, 0.0)   #: a point of the wall plane [m] (as drawn)
    wall_normal: tuple = (-1.0, 0.0, 0.0)  #: its normal, toward the free side
    friction: bool = True    #: joint damping and Coulomb friction of the devices
    torque_limits: bool = True  #: the devices' torque limits (controller and actuators)
    gravity: str = 'urdf'    #: gravity compensation: 'urdf' (Pinocchio) or 'paper' (16)
    delay: int = 0           #: transport delay of the pose exchange, in servo samples
    q0_local: list = field(default_factory=lambda: list(Q0['local']))
    q0_remote: list = field(default_factory=lambda: list(Q0['remote']))


def _site(role, cfg):
    from pd_teleop_sim.arm import MujocoArm
    from pd_teleop_sim.models import LOCAL_SCENE, LOCAL_URDF, REMOTE_SCENE, REMOTE_URDF, urdf_path
    scene, urdf, table = ((LOCAL_SCENE, LOCAL_URDF, TABLE_I_LOCAL) if role == 'local'
                          else (REMOTE_SCENE, REMOTE_URDF, TABLE_I_REMOTE))
    sim = MujocoArm(scene, timestep=cfg.physics_dt, friction=cfg.friction,
                    torque_limits=cfg.torque_limits)
    kin = ArmKinematics(urdf_path(urdf))
    if cfg.gravity == 'urdf':
        gravity = kin.gravity
    elif cfg.gravity == 'paper':
        def gravity(q, table=table):
            return gravity_eq16_urdf(q, table)
    else:
        raise ValueError(f"gravity must be 'urdf' or 'paper', got {cfg.gravity!r}")
    k, d = (cfg.k_l, cfg.d_l) if role == 'local' else (cfg.k_r, cfg.d_r)
    tau_max = sim.torque_limit if cfg.torque_limits else np.full(6, 1e6)
    ctrl = SiteController(kin, role, k=k, d=d, Lambda=cfg.Lambda, dt=cfg.dt, tau_max=tau_max,
                          gravity=gravity)
    q0 = np.asarray(cfg.q0_local if role == 'local' else cfg.q0_remote, dtype=float)
    sim.set_positions(q0)
    return sim, kin, ctrl


def run(cfg=None, progress=None):
    """Run the experiment; returns a dict of recorded arrays (one row per servo sample).

    ``progress``: callable(t_sim) called about every simulated second (or None).
    """
    from pd_teleop_sim.human import HandParameters, SimulatedHand, Wall
    cfg = cfg or ExperimentConfig()
    if not (cfg.t_end > 0 and cfg.dt > 0 and cfg.physics_dt > 0):
        raise ValueError(f't_end, dt and physics_dt must be > 0, got {cfg.t_end}, {cfg.dt}, {cfg.physics_dt}')
    ratio = cfg.dt / cfg.physics_dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError(f'dt={cfg.dt} must be a multiple of physics_dt={cfg.physics_dt}')
    sim_l, kin_l, ctrl_l = _site('local', cfg)
    sim_r, kin_r, ctrl_r = _site('remote', cfg)
    hand = SimulatedHand(HandParameters(t_on=cfg.human_t_on, t_off=cfg.human_t_off)) if cfg.human else None
    wall = Wall(point=cfg.wall_point, normal=cfg.wall_normal) if cfg.wall else None

    n = int(round(cfg.t_end / cfg.dt))
    rec = {name: np.full((n, width), np.nan) for name, width in (
        ('p_l', 3), ('xi_l', 4), ('p_r', 3), ('xi_r', 4), ('e', 6), ('twist_l', 6), ('twist_r', 6),
        ('y_dot_l', 7), ('y_dot_r', 7), ('tau_l', 6), ('tau_r', 6), ('u_h', 6), ('u_e', 6))}
    rec['t'] = np.arange(n) * cfg.dt
    rec['V'] = np.full(n, np.nan)
    rec['coupled'] = np.zeros(n, dtype=bool)
    rec['saturated'] = np.zeros(n, dtype=bool)
    rec['at_limit'] = np.zeros(n, dtype=bool)
    if cfg.delay < 0:
        raise ValueError(f'delay must be >= 0 samples, got {cfg.delay}')
    sent = deque(maxlen=cfg.delay + 1)      # (pose_l, pose_r) in flight, oldest first
    wall_t0 = time.perf_counter()
    next_report = 0.0
    for k in range(n):
        t = k * cfg.dt
        q_l, q_r = sim_l.read_positions(), sim_r.read_positions()
        coupled = t >= cfg.t_on - 1e-12
        sent.append((kin_l.pose(q_l), kin_r.pose(q_r)))
        (p_l, xi_l), (p_r, xi_r) = sent[0]   # what arrives now: sent ``delay`` samples ago
        res_l = ctrl_l.step(q_l, p_r, xi_r) if coupled else ctrl_l.step(q_l)
        res_r = ctrl_r.step(q_r, p_l, xi_l) if coupled else ctrl_r.step(q_r)
        sim_l.write_torques(res_l.tau)
        sim_r.write_torques(res_r.tau)
        tw_l, tw_r = sim_l.ee_twist(), sim_r.ee_twist()
        u_h = hand.wrench(t, res_l.p, res_l.xi, tw_l) if hand else np.zeros(6)
        u_e = wall.u_e(res_r.p, tw_r) if wall else np.zeros(6)
        sim_l.apply_ee_wrench(u_h)
        sim_r.apply_ee_wrench(-u_e)
        if coupled:
            rec['V'][k] = lyapunov_V(cfg.k_l, cfg.k_r, cfg.d_l, cfg.d_r,
                                     sim_l.kinetic_energy(), sim_r.kinetic_energy(),
                                     res_l.y_dot, res_r.y_dot, res_l.p, res_l.xi,
                                     res_r.p, res_l.xi_peer)
        for name, value in (('p_l', res_l.p), ('xi_l', res_l.xi), ('p_r', res_r.p),
                            ('xi_r', res_r.xi), ('twist_l', tw_l), ('twist_r', tw_r),
                            ('y_dot_l', res_l.y_dot), ('y_dot_r', res_r.y_dot),
                            ('tau_l', res_l.tau), ('tau_r', res_r.tau), ('u_h', u_h), ('u_e', u_e)):
            rec[name][k] = value
        # The pose error e_lr as the local controller sees it; before coupling, the same
        # error on the short way round.
        rec['e'][k] = res_l.e if coupled else quat.pose_error(
            res_l.p, res_l.xi, res_r.p, quat.continuous(res_r.xi, res_l.xi))
        rec['coupled'][k] = coupled
        rec['saturated'][k] = res_l.saturated or res_r.saturated
        rec['at_limit'][k] = sim_l.at_joint_limit() or sim_r.at_joint_limit()
        sim_l.step(cfg.dt)
        sim_r.step(cfg.dt)
        if progress is not None and t >= next_report:
            progress(t)
            next_report += 1.0
    rec['wall_seconds'] = time.perf_counter() - wall_t0
    rec['config'] = asdict(cfg)
    rec['arms'] = (kin_l, kin_r, sim_l, sim_r)
    return rec


def human_active(rec):
    """Samples where the human or the environment exerts a wrench.

    From ``rec['external']`` when the recording says it directly (the demo, which knows when
    it let its simulated human act), else from the recorded wrenches ``u_h`` and ``u_e``.
    """
    if 'external' in rec:
        return rec['external']
    return (np.abs(rec['u_h']).sum(axis=1) > 0) | (np.abs(rec['u_e']).sum(axis=1) > 0)


def lyapunov_max_increase(rec, include_saturated=False):
    """Largest one-sample increase of V [J] under the proof's conditions.

    Counted over consecutive samples that are coupled, with u_h = u_e = 0, with the law (12)
    applied as written (no torque limit scaling it, unless ``include_saturated``) and no
    joint at its range limit (the limit constraint stores energy that V does not count).
    """
    ok = rec['coupled'] & ~human_active(rec) & ~rec['at_limit']
    if not include_saturated:
        ok &= ~rec['saturated']
    both = ok[1:] & ok[:-1]
    dV = np.diff(rec['V'])[both]
    return float(max(0.0, dV.max())) if dV.size else 0.0


def dissipation(rec):
    """The proof's dissipation rate d_l y_l'^T Lambda y_l' + (k_l/k_r) d_r y_r'^T Lambda y_r' [W]."""
    c = rec['config']
    return (c['d_l'] * c['Lambda'] * np.sum(rec['y_dot_l'] ** 2, axis=1)
            + c['k_l'] / c['k_r'] * c['d_r'] * c['Lambda'] * np.sum(rec['y_dot_r'] ** 2, axis=1))


def orientation_error(rec):
    """Angle of the disparity xi_l (x) xi_r* per sample [rad]."""
    return np.array([quat.angle(quat.disparity(a, b)) for a, b in zip(rec['xi_l'], rec['xi_r'])])


def summarize(rec):
    cfg = rec['config']
    pos_err = np.linalg.norm(rec['p_l'] - rec['p_r'], axis=1)
    ori_err = orientation_error(rec)
    t = rec['t']
    human = (t >= cfg['human_t_on']) & (t < cfg['human_t_off']) if cfg['human'] else np.zeros_like(t, bool)
    return {
        'final_position_error_m': float(pos_err[-1]),
        'final_orientation_error_rad': float(ori_err[-1]),
        'max_position_error_m': float(pos_err[human].max()) if human.any() else 0.0,
        'max_orientation_error_rad': float(ori_err[human].max()) if human.any() else 0.0,
        'lyapunov_max_increase': lyapunov_max_increase(rec),
        'lyapunov_max_increase_with_saturation': lyapunov_max_increase(rec, include_saturated=True),
        'V_at_coupling': float(rec['V'][rec['coupled']][0]) if rec['coupled'].any() else None,
        'V_final': float(rec['V'][-1]) if rec['coupled'].any() else None,
        'saturated_fraction': float(rec['saturated'].mean()),
        'joint_limit_fraction': float(rec['at_limit'].mean()),
        'sim_seconds': float(t[-1] + cfg['dt']),
        'wall_seconds': float(rec['wall_seconds']),
        'config': cfg,
    }


def print_table(summary, stream=None):
    stream = stream or sys.stdout
    rows = [('final position error', summary['final_position_error_m'] * 1e3, 'mm'),
            ('final orientation error', np.degrees(summary['final_orientation_error_rad']), 'deg'),
            ('max position error (human)', summary['max_position_error_m'] * 1e3, 'mm'),
            ('max orientation error (human)', np.degrees(summary['max_orientation_error_rad']), 'deg'),
            ('largest step increase of V (free)', summary['lyapunov_max_increase'], 'J'),
            ('  ... including torque-limited steps', summary['lyapunov_max_increase_with_saturation'], 'J'),
            ('V at coupling -> final', f"{summary['V_at_coupling']:.4g} -> {summary['V_final']:.4g}"
             if summary['V_at_coupling'] is not None else 'not coupled', 'J'),
            ('simulated / wall time', f"{summary['sim_seconds']:.1f} / {summary['wall_seconds']:.1f}", 's')]
    for name, value, unit in rows:
        v = f'{value:.4g}' if isinstance(value, float) else value
        print(f'  {name:<36} {v:>18} {unit}', file=stream)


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
    parser.add_argument('--delay', type=int, default=0,
                        help='transport delay of the pose exchange [servo samples] (default 0)')
    args, _ = parser.parse_known_args(argv)  # ignore --ros-args when started by ros2 run
    cfg = ExperimentConfig(gravity=args.gravity, wall=args.wall, human=not args.no_human,
                           friction=not args.no_friction, t_end=args.t_end, delay=args.delay)
    out = args.out or Path('runs') / time.strftime('experiment-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=True)
    print(f'experiment: {cfg.t_end:.0f} s of simulated teleoperation at {1 / cfg.dt:.0f} Hz '
          f'(k_l={cfg.k_l}, d_l={cfg.d_l}, k_r={cfg.k_r}, d_r={cfg.d_r}, Lambda={cfg.Lambda})',
          flush=True)

    def progress(t):
        if t > 0 and abs(t % 5.0) < cfg.dt / 2:
            print(f'  t = {t:4.1f} s', flush=True)
    rec = run(cfg, progress)
    summary = summarize(rec)
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    from .figures import experiment_figures
    figures = experiment_figures(rec, out)
    print_table(summary)
    print(f'wrote {out / "summary.json"} and {len(figures)} figures to {out}/')
    return 0


if __name__ == '__main__':
    sys.exit(main())
