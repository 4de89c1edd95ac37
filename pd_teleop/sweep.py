"""``sweep``: the loop against transport delay and loss, deterministic, with ``experiment``.

    ros2 run pd_teleop sweep --out DIR        or        python -m pd_teleop.sweep --out DIR

For round-trip delays 0, 2, 5, 10, 20, 50, 100 ms (the odd sample local -> remote) and pose
loss 0 and 10 % each way, one ``experiment`` run (the paper's timeline, seed 0) per gain
set: the paper's, the shipped, and any extra one given with ``--site-option`` (a parameter
of both sites: ``--site-option mode=pspm --label pspm``), the shipped ones also scheduled by
the round trip (``schedule``). Per run: stable or not
(``experiment.quiet``: in the last second < 1 % torque-limited and gimbal torque spread
< 5 mN m), the final errors, the largest error under the human, the torque-limited share of
the coupled samples after 0.5 s, and the linear analysis' spectral radius. Writes
``sweep.json``, ``sweep.md`` (the table) and ``sweep.png`` to DIR, one run after another.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .experiment import ExperimentConfig, run, summarize

RTT_MS = (0, 2, 5, 10, 20, 50, 100)   #: round-trip delays of the table [ms]
LOSS = (0.0, 0.1)                      #: pose loss each way


def configurations(extra=None, label='extra'):
    """name -> (ExperimentConfig factory keyword args) of the gain sets to sweep: the paper's
    (its step at engagement), and with the product's 0.5 s engage ramp the shipped gains
    fixed, scheduled by the round trip (``gain_schedule``), and any extra set."""
    ramp = {'engage_ramp': 0.5}
    out = {'paper': {}, 'shipped': {'shipped': True, 'sites': ramp},
           'scheduled': {'shipped': True, 'sites': {**ramp, 'gain_schedule': True}}}
    if extra:
        out[label] = {'shipped': True, 'sites': {**ramp, **dict(extra)}}
    return out


def make_config(spec, rtt_ms, loss, t_end, dt=1e-3):
    """The ExperimentConfig of one sweep cell: rtt split ceil/floor into whole samples."""
    rtt = int(round(rtt_ms * 1e-3 / dt))
    return ExperimentConfig.build('shipped' if spec.get('shipped') else 'paper',
                                  delay=(rtt + 1) // 2, delay_rl=rtt // 2, loss=loss, t_end=t_end,
                                  dt=dt, **spec.get('sites', {}))


def cell(summary):
    """The row of the table of one run's summary."""
    p = summary.get('predicted') or {}
    return {'stable': summary['stable'],
            'final_position_error_mm': summary['final_position_error_m'] * 1e3,
            'final_orientation_error_deg': float(np.degrees(summary['final_orientation_error_rad'])),
            'max_position_error_human_mm': (summary['max_position_error_m'] or float('nan')) * 1e3,
            'max_orientation_error_human_deg': float(np.degrees(summary['max_orientation_error_rad']
                                                                or float('nan'))),
            'torque_limited_fraction': summary['settled_saturated_fraction'],
            'last_second_saturated_fraction': summary['last_second_saturated_fraction'],
            'predicted_rho': p.get('rho'), 'predicted_stable': p.get('stable'),
            'lost_poses': summary.get('lost_poses', 0), 'wall_seconds': summary['wall_seconds']}


def table(results):
    """Markdown table of the sweep."""
    lines = ['| gains | round trip [ms] | loss | stable | predicted rho | final error [mm / deg] '
             '| max error under the human [mm / deg] | torque-limited after 0.5 s |',
             '|---|---|---|---|---|---|---|---|']
    for r in results:
        c = r['cell']
        # the linear analysis models no loss
        rho = '—' if c['predicted_rho'] is None or r['loss'] else f"{c['predicted_rho']:.4f}"
        lines.append(f"| {r['gains']} | {r['rtt_ms']:g} | {r['loss']:.0%} | "
                     f"{'yes' if c['stable'] else '**no**'} | {rho} | "
                     f"{c['final_position_error_mm']:.2f} / {c['final_orientation_error_deg']:.2f} | "
                     f"{c['max_position_error_human_mm']:.1f} / {c['max_orientation_error_human_deg']:.1f} | "
                     f"{c['torque_limited_fraction']:.1%} |")
    return '\n'.join(lines) + '\n'


def figure(results, path):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    names = sorted({r['gains'] for r in results}, key=[r['gains'] for r in results].index)
    for name in names:
        for loss, ls in ((0.0, '-'), (0.1, '--')):
            rows = [r for r in results if r['gains'] == name and r['loss'] == loss]
            if not rows:
                continue
            x = [max(r['rtt_ms'], 0.5) for r in rows]
            lab = f'{name}, loss {loss:.0%}'
            for ax, key, scale in ((axes[0], 'torque_limited_fraction', 100),
                                   (axes[1], 'max_position_error_human_mm', 1),
                                   (axes[2], 'final_orientation_error_deg', 1)):
                ax.plot(x, [float('nan') if r['cell'][key] is None else r['cell'][key] * scale
                            for r in rows], ls, marker='o', label=lab)
    for ax, title in zip(axes, ('torque-limited coupled samples after 0.5 s [%]',
                                'max position error under the human [mm]',
                                'final orientation error [deg]')):
        ax.set_xscale('log')
        ax.set_xlabel('round-trip delay [ms] (0 drawn at 0.5)')
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(prog='sweep', description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=None, help='output folder (default under runs/)')
    parser.add_argument('--rtt-ms', type=float, nargs='+', default=list(RTT_MS),
                        help='round-trip delays [ms]')
    parser.add_argument('--loss', type=float, nargs='+', default=list(LOSS), help='loss each way')
    parser.add_argument('--gains', nargs='+', default=None,
                        help='gain sets to run (default: all of paper, shipped and the extra one)')
    parser.add_argument('--t-end', type=float, default=25.0, help='duration of each run [s]')
    parser.add_argument('--site-option', action='append', default=[], metavar='KEY=VALUE',
                        help='a SiteCore keyword of an extra configuration (shipped gains)')
    parser.add_argument('--label', default='extra', help='name of the extra configuration')
    args, _ = parser.parse_known_args(argv)
    extra = {}
    for item in args.site_option:
        key, sep, value = item.partition('=')
        if not sep:
            parser.error(f'--site-option needs KEY=VALUE, got {item!r}')
        try:
            extra[key] = json.loads(value)
        except json.JSONDecodeError:
            extra[key] = value
    specs = configurations(extra, args.label)
    if args.gains:
        unknown = set(args.gains) - set(specs)
        if unknown:
            parser.error(f'unknown gain sets {sorted(unknown)}; known: {sorted(specs)}')
        specs = {k: v for k, v in specs.items() if k in args.gains}
    out = args.out or Path('runs') / time.strftime('sweep-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for name, spec in specs.items():
        for loss in args.loss:
            for rtt in args.rtt_ms:
                cfg = make_config(spec, rtt, loss, args.t_end)
                s = summarize(run(cfg))
                results.append({'gains': name, 'rtt_ms': rtt, 'loss': loss,
                                'delays_samples': list(cfg.link_delays()), 'cell': cell(s),
                                'config': s['config']})
                c = results[-1]['cell']
                print(f"{name:8s} rtt {rtt:5g} ms loss {loss:4.0%}: stable {c['stable']!s:5s} "
                      f"torque-limited {c['torque_limited_fraction']:6.1%} max err (human) "
                      f"{c['max_position_error_human_mm']:6.1f} mm final "
                      f"{c['final_position_error_mm']:6.2f} mm {c['final_orientation_error_deg']:6.2f} deg "
                      f"rho {c['predicted_rho'] if c['predicted_rho'] is not None else float('nan'):.4f} "
                      f"({c['wall_seconds']:.0f} s)", flush=True)
    (out / 'sweep.json').write_text(json.dumps(results, indent=1, default=float) + '\n')
    (out / 'sweep.md').write_text(table(results))
    figure(results, out / 'sweep.png')
    print(f'wrote {out / "sweep.json"}, {out / "sweep.md"} and {out / "sweep.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
