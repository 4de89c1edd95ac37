"""Gains scheduled by the measured round trip: the stiffest of a family predicted stable with margin.

The family is a site's shipped gains per axis (``defaults.SHIPPED_GAINS``, both sites alike)
times a scale s from the ladder ``SCALES``. For each round trip of n servo samples, 0 to
``MAX_SAMPLES``, the schedule holds the largest s whose loop is predicted stable by the
linearised analysis (``stability.spectral_radius``, the round trip split as the guard splits
it) at s and at ``MARGIN`` times s (a gain margin of 6 dB), with its spectral radius; where
no s qualifies, none: the site runs the delay-robust mode there (``pd_teleop.passivity``),
whose tank keeps the coupling passive where no P+d gains are stable. Between entries a site
moves through the core's gain slew (``site.GAIN_TAU``), never a torque step.

``python -m pd_teleop.schedule`` computes it (about a minute) into
``config/gain_schedule.json``; a site looks its round trip up in ``GainSchedule.at``.
"""
import argparse
import json
import sys
from pathlib import Path

from .defaults import GAINS, ROLES, SHIPPED_GAINS, SHIPPED_LAMBDA

SCALES = (1.0, 0.8, 0.6, 0.45, 0.35, 0.25, 0.18, 0.12, 0.08, 0.05)   #: the ladder of s
MARGIN = 2.0           #: the gain margin each entry keeps (s * MARGIN predicted stable too)
MAX_SAMPLES = 50       #: longest round trip scheduled [samples] (the guard's 50 ms at 1 kHz)
FILE = 'gain_schedule.json'


def compute(dt=1e-3, progress=None):
    """The schedule as plain data: {'dt', 'margin', 'base': {role: gains}, 'Lambda',
    'by_round_trip': [[scale or None, rho or None] for n = 0 .. MAX_SAMPLES]}."""
    from . import stability as st
    base = st.LoopConfig.shipped(dt=dt).resolved()
    rows = []
    for n in range(MAX_SAMPLES + 1):
        cfg = base.with_delay(*st.split_round_trip(n))
        entry = [None, None]
        for s in SCALES:
            rho = st.spectral_radius(cfg.scaled(s))
            if rho < 1.0 and st.spectral_radius(cfg.scaled(MARGIN * s)) < 1.0:
                entry = [s, rho]
                break
        rows.append(entry)
        if progress:
            progress(n, entry)
    return {'dt': dt, 'margin': MARGIN, 'Lambda': SHIPPED_LAMBDA,
            'base': {r: dict(SHIPPED_GAINS[r]) for r in ROLES}, 'by_round_trip': rows}


class GainSchedule:
    """A computed schedule (``compute``'s data) for one site's ``role``.

    ``at(rtt)``: (scale, rho) for a round trip rtt [s], or (None, None) where only the
    delay-robust mode is (beyond ``MAX_SAMPLES`` too); the smaller scale of n and n + 1
    samples, so a round trip at the edge of an entry does not flap between two.
    ``gains(scale)``: ((k_p, k_o), (d_p, d_o)) of the family.
    """

    def __init__(self, data, role):
        self.dt, self.margin = float(data['dt']), float(data['margin'])
        self.base = {g: float(data['base'][role][g]) for g in GAINS}
        self.steps = [tuple(e) for e in data['by_round_trip']]

    @classmethod
    def load(cls, role, path=None):
        from .resources import data_path
        return cls(json.loads(Path(path or data_path('config', FILE)).read_text()), role)

    def at(self, rtt):
        from .guard import delay_samples
        n = delay_samples(rtt, self.dt)
        pair = [self.steps[m] if m < len(self.steps) else (None, None) for m in (n, n + 1)]
        return min(pair, key=lambda e: -1.0 if e[0] is None else e[0])

    def gains(self, scale):
        b = self.base
        return (scale * b['k_p'], scale * b['k_o']), (scale * b['d_p'], scale * b['d_o'])


def main(argv=None):
    """``schedule``: compute the gain schedule of the shipped gains into --out."""
    parser = argparse.ArgumentParser(prog='schedule', description=main.__doc__)
    parser.add_argument('--out', type=Path, default=Path('config') / FILE)
    args, _ = parser.parse_known_args(argv)

    def show(n, entry):
        print(f'  {n:3d} samples: ' + ('delay-robust mode' if entry[0] is None else
                                      f'scale {entry[0]:g}, rho {entry[1]:.4f}'), flush=True)
    data = compute(progress=show)
    args.out.write_text(json.dumps(data, indent=1) + '\n')
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
