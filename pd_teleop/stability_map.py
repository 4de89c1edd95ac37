"""``stability_map``: maps and margins of the sampled, delayed loop (``pd_teleop.stability``).

    ros2 run pd_teleop stability_map --out DIR      or      python -m pd_teleop.stability_map

Spectral radius over gain scale and round trip, and over Lambda and round trip, for the
paper's and the shipped gains; writes ``stability_map.json`` and ``stability_map.png``.
"""
import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .control import gain_pair
from .defaults import PAPER_GAINS, PAPER_LAMBDA
from .stability import (LoopConfig, critical_damping, margin, package_plants, spectral_radius,
                        split_round_trip)


def gain_delay_map(cfg, scales, rtts):
    """rho[s, r] over gain scales (k and d times s) and round trips (samples)."""
    cfg = cfg.resolved()
    return np.array([[spectral_radius(cfg.scaled(s).with_delay(*split_round_trip(r)))
                      for r in rtts] for s in scales])


def lambda_delay_map(cfg, lambdas, rtts):
    """rho[i, r] over filter rates Lambda (both sites, every channel) and round trips."""
    cfg = cfg.resolved()
    return np.array([[spectral_radius(replace(cfg, Lambda_l=lam, Lambda_r=lam)
                                      .with_delay(*split_round_trip(r))) for r in rtts]
                     for lam in lambdas])


def report(cfg, rtts=(0, 1, 2, 3, 4, 5, 6, 8, 10)):
    """Summary of one gain set: per round trip, rho, critical gain scale and dominant mode."""
    cfg = cfg.resolved()
    return [{'rtt_samples': int(r), 'rtt_ms': r * cfg.dt * 1e3,
             **margin(cfg.with_delay(*split_round_trip(r))).as_dict()} for r in rtts]


def main(argv=None):
    """``stability_map``: maps and margins of the sampled loop; writes stability_map.json + figure."""
    parser = argparse.ArgumentParser(prog='stability_map', description=main.__doc__)
    parser.add_argument('--out', type=Path, default=Path('.'), help='output folder (default .)')
    parser.add_argument('--max-rtt', type=int, default=10, help='largest round trip [samples]')
    parser.add_argument('--quick', action='store_true', help='coarse maps (for a check)')
    args, _ = parser.parse_known_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    plants = package_plants()
    sets = {'paper': LoopConfig(*PAPER_GAINS['local'], *PAPER_GAINS['remote'], PAPER_LAMBDA,
                                PAPER_LAMBDA, plant_l=plants[0], plant_r=plants[1]),
            'shipped': LoopConfig.shipped(plant_l=plants[0], plant_r=plants[1])}
    rtts = list(range(0, args.max_rtt + 1))
    out = {'dt': 1e-3, 'configuration_q': plants[0].q0.tolist(), 'sets': {}}
    for name, cfg in sets.items():
        rep = report(cfg, rtts)
        crit_D = critical_damping(cfg)
        crit_D1 = critical_damping(cfg.with_delay(1, 1))
        mujoco_half = spectral_radius(replace(cfg, substeps=2))
        out['sets'][name] = {'gains': {'k_l': cfg.k_l, 'd_l': cfg.d_l, 'k_r': cfg.k_r, 'd_r': cfg.d_r,
                                       'Lambda': cfg.Lambda_l},
                             'by_round_trip': rep,
                             'critical_gimbal_damping_no_delay': crit_D,
                             'critical_gimbal_damping_rtt_2': crit_D1,
                             'rho_mujoco_physics_dt_half': mujoco_half}
        print(f'{name}: k_l={cfg.k_l} d_l={cfg.d_l} k_r={cfg.k_r} d_r={cfg.d_r} '
              f'Lambda={cfg.Lambda_l:g}')
        print(f'  critical gimbal damping: {crit_D * 1e3:.2f} mN m s/rad (no delay), '
              f'{crit_D1 * 1e3:.2f} (round trip 2 samples); rho with MuJoCo at dt/2: {mujoco_half:.4f}')
        for row in rep:
            print(f"  rtt {row['rtt_ms']:4.0f} ms  rho {row['rho']:.4f}  gain scale "
                  f"{row['gain_scale']:7.3f}  mode {row['mode_hz']:6.1f} Hz "
                  f"{row['mode_joints'][0][0]} {row['mode_joints'][0][1]}", flush=True)
    scales = np.geomspace(0.05, 4.0, 12 if args.quick else 36)
    lambdas = np.geomspace(20.0, 4000.0, 10 if args.quick else 30)
    base = sets['paper']
    rho_g = gain_delay_map(base, scales, rtts)
    rho_l = lambda_delay_map(base, lambdas, rtts)
    rho_ls = lambda_delay_map(sets['shipped'], lambdas, rtts)
    out['maps'] = {'round_trip_samples': rtts,
                   'gain_scale': scales.tolist(), 'rho_gain_delay_paper': rho_g.tolist(),
                   'Lambda': lambdas.tolist(), 'rho_lambda_delay_paper': rho_l.tolist(),
                   'rho_lambda_delay_shipped': rho_ls.tolist()}
    out['wall_seconds'] = time.perf_counter() - t0
    (args.out / 'stability_map.json').write_text(json.dumps(out, indent=1) + '\n')
    figure = _figure(out, args.out / 'stability_map.png', sets)
    print(f'wrote {args.out / "stability_map.json"} and {figure}')
    return 0


def _figure(out, path, sets):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    m = out['maps']
    rtt_ms = np.array(m['round_trip_samples']) * out['dt'] * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    panels = ((np.array(m['gain_scale']), np.array(m['rho_gain_delay_paper']),
               'gain scale s (k, d of both sites x s; paper = 1)', 'paper gains scaled'),
              (np.array(m['Lambda']), np.array(m['rho_lambda_delay_paper']), 'Lambda [1/s]',
               'paper k, d; Lambda varied'),
              (np.array(m['Lambda']), np.array(m['rho_lambda_delay_shipped']), 'Lambda [1/s]',
               'shipped k, d; Lambda varied'))
    for ax, (y, rho, ylabel, title) in zip(axes, panels):
        im = ax.pcolormesh(rtt_ms, y, np.log10(rho.clip(1e-3)), shading='nearest',
                           cmap='RdYlGn_r', vmin=-0.01, vmax=0.01)
        ax.contour(rtt_ms, y, rho, levels=[1.0], colors='k', linewidths=1.5)
        ax.set_yscale('log')
        ax.set_xlabel('round-trip delay [ms] (1 kHz)')
        ax.set_ylabel(ylabel)
        ax.set_title(f'{title}: rho < 1 green')
    axes[0].axhline(1.0, color='b', ls='--', lw=1, label='paper')
    s_ship = gain_pair('k', sets['shipped'].k_l)[1] / sets['paper'].k_l
    axes[0].axhline(s_ship, color='m', ls=':', lw=1, label='shipped k_o,l / paper k_l')
    axes[0].legend(loc='upper right', fontsize=8)
    axes[1].axhline(sets['paper'].Lambda_l, color='b', ls='--', lw=1)
    axes[2].axhline(sets['shipped'].Lambda_l, color='m', ls=':', lw=1)
    fig.colorbar(im, ax=axes, label='log10 rho (clipped at +-0.01)')
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == '__main__':
    sys.exit(main())
