"""Figures like Figs 5-9 of the paper (and the energy V), from recorded arrays.

Input: a dict with ``t`` (n,), ``p_l``/``p_r`` (n, 3) [m], ``xi_l``/``xi_r`` (n, 4),
``e`` (n, 6), ``twist_l``/``twist_r`` (n, 6) [m/s, rad/s], ``V`` (n,) [J] and ``config``.
Matplotlib runs headless (Agg).
"""
from pathlib import Path

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .defaults import GAINS  # noqa: E402

LOCAL, REMOTE = dict(color='tab:blue', label='local'), dict(color='tab:red', ls='--', label='remote')


def _save(fig, path):
    """Lay out, write and close ``fig``; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _phases(ax, cfg):
    ax.axvline(cfg['t_on'], color='0.4', lw=0.8, ls=':')
    if cfg.get('human', False):
        ax.axvspan(cfg['human_t_on'], cfg['human_t_off'], color='0.9', zorder=0)
    ax.grid(True, lw=0.3)


def _pair(rec, key_l, key_r, cols, labels, title, unit, path):
    t, cfg = rec['t'], rec['config']
    fig, axes = plt.subplots(len(cols), 1, sharex=True, figsize=(7, 1.6 * len(cols) + 0.8))
    for ax, c, lab in zip(axes, cols, labels):
        ax.plot(t, rec[key_l][:, c], lw=1, **LOCAL)
        ax.plot(t, rec[key_r][:, c], lw=1, **REMOTE)
        ax.set_ylabel(f'{lab} [{unit}]' if unit else lab)
        _phases(ax, cfg)
    axes[0].legend(loc='upper right', fontsize=8, ncol=2)
    axes[0].set_title(title)
    axes[-1].set_xlabel('t [s]')
    return _save(fig, path)


def experiment_figures(rec, out):
    """Write the figures to folder ``out``; returns their paths."""
    out = Path(out)
    paths = [
        _pair(rec, 'p_l', 'p_r', range(3), ('x', 'y', 'z'), 'Positions (Fig. 5)', 'm',
              out / 'fig5_positions.png'),
        _pair(rec, 'xi_l', 'xi_r', range(4), ('eta', 'beta_x', 'beta_y', 'beta_z'),
              'Orientations, unit quaternions (Fig. 6)', '', out / 'fig6_orientations.png'),
        _pair(rec, 'twist_l', 'twist_r', range(3), ('v_x', 'v_y', 'v_z'),
              'Linear velocities (Fig. 8)', 'm/s', out / 'fig8_linear_velocities.png'),
        _pair(rec, 'twist_l', 'twist_r', range(3, 6), ('omega_x', 'omega_y', 'omega_z'),
              'Angular velocities (Fig. 9)', 'rad/s', out / 'fig9_angular_velocities.png'),
    ]
    t, cfg, e = rec['t'], rec['config'], rec['e']
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for c, lab in zip(range(3), ('x', 'y', 'z')):
        axes[0].plot(t, e[:, c] * 1e3, lw=1, label=f'p~_{lab}')
        axes[1].plot(t, e[:, 3 + c], lw=1, label=f'beta~_{lab}')
    axes[0].set_ylabel('p_l - p_r [mm]')
    axes[1].set_ylabel('beta~_lr')
    axes[0].set_title('Pose errors e_lr (Fig. 7)')
    for ax in axes:
        _phases(ax, cfg)
        ax.legend(loc='upper right', fontsize=8, ncol=3)
    axes[-1].set_xlabel('t [s]')
    paths.append(_save(fig, out / 'fig7_pose_errors.png'))

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.semilogy(t, np.where(rec['V'] > 0, rec['V'], np.nan), lw=1, color='k')
    ax.set_ylabel('V [J]')
    ax.set_xlabel('t [s]')
    ax.set_title('Energy V = V_l + a V_r + W of the proof (a = k_p,l / k_p,r)')
    _phases(ax, cfg)
    paths.append(_save(fig, out / 'energy_V.png'))
    return paths


def gains_figure(rec, path):
    """The gains per axis and Lambda[0] of both sites over the session, from ``rec['timeline']``."""
    t_end = float(rec['t'][-1])
    fig, axes = plt.subplots(5, 1, sharex=True, figsize=(7, 7.5))
    for ax, name in zip(axes, GAINS + ('Lambda',)):
        for site, style in (('local', LOCAL), ('remote', REMOTE)):
            ts, vs = [], []
            for t, changes in rec['timeline'].get(f'/{site}/controller', []):
                if name in changes:
                    value = changes[name]
                    ts.append(max(t, 0.0))
                    vs.append(float(np.atleast_1d(value)[0]) if value is not None else None)
            if ts:
                ax.step(ts + [t_end], vs + [vs[-1]], where='post', lw=1.2, **style)
        ax.set_ylabel(name if name != 'Lambda' else 'Lambda[0] [1/s]')
        _phases(ax, rec['config'])
    axes[0].legend(loc='upper right', fontsize=8, ncol=2)
    axes[0].set_title('Gains over the session (start values, then each change)')
    axes[-1].set_xlabel('t [s]')
    axes[-1].set_xlim(0, t_end)
    return _save(fig, path)


def timing_figure(rec, path):
    """Servo rate and period p99 / max of the last 1000 periods, from /diagnostics."""
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 4.5))
    for site, style in (('local', LOCAL), ('remote', REMOTE)):
        d = rec['diagnostics'].get(site, {})
        if 'rate_hz' in d:
            axes[0].plot(*d['rate_hz'], marker='.', lw=1, **style)
        for key, ls in (('period_p99_last_1000_ms', '-'), ('period_max_last_1000_ms', ':')):
            if key in d:
                axes[1].plot(*d[key], color=style['color'], ls=ls, marker='.', lw=1,
                             label=f"{site} {'p99' if 'p99' in key else 'max'}")
    axes[0].set_ylabel('servo rate [Hz]')
    axes[1].set_ylabel('period [ms]')
    axes[1].legend(loc='upper right', fontsize=8, ncol=2)
    axes[0].set_title('Servo loop timing (/diagnostics, 1 Hz)')
    axes[-1].set_xlabel('t [s]')
    for ax in axes:
        ax.grid(True, lw=0.3)
    return _save(fig, path)


def arms_figure(moments, path):
    """Both arms as kinematic chains in 3-D at each of ``moments``: [(title, {site: segments
    (k, 2, 3) [m], ``scene.ArmFrames.segments`` in world})], one panel each, same axes."""
    fig = plt.figure(figsize=(3.4 * len(moments), 3.8))
    every = np.concatenate([seg.reshape(-1, 3) for _, chains in moments for seg in chains.values()])
    mid, half = every.mean(axis=0), np.ptp(every, axis=0).max() / 2 + 0.02
    for i, (title, chains) in enumerate(moments):
        ax = fig.add_subplot(1, len(moments), i + 1, projection='3d')
        for site, seg in chains.items():
            style = LOCAL if site == 'local' else REMOTE
            for j, (a, b) in enumerate(seg):
                ax.plot(*zip(a, b), color=style['color'], lw=2.5, label=site if j == 0 else None)
            ax.scatter(*seg[:, 1].T, color=style['color'], s=6)
        for lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid):
            lim(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=20, azim=-150)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel('x [m]', fontsize=7)
        ax.set_ylabel('y [m]', fontsize=7)
        ax.tick_params(labelsize=6)
    fig.axes[0].legend(loc='upper left', fontsize=8)
    fig.suptitle('Both arms (URDF chains, Pinocchio) at the moments of the timeline', fontsize=10)
    return _save(fig, path)
