"""``plot_session``: the paper's figures and the experiment's summary from a recording.

    plot_session SESSION.mcap [--out DIR]        (ros2 run pd_teleop plot_session ...)

Reads a recording made by ``recorder``, by ``make demo``, or by ``ros2 bag record -s mcap``
with the same topics (a bag folder or its .mcap file), and writes to DIR (default: next to
the recording, ``<name>_figures/``):

* Figs 5-9: positions, orientations, pose errors, linear and angular velocities — the
  velocities differentiated from the recorded poses (the controllers never measure them);
* ``energy_V.png``: V = V_l + (k_l/k_r) V_r + W from the two sites' ``~/energy``;
* ``gains.png``: k, d and Lambda of both sites over the session (start values from the
  recorder's metadata, changes from ``/parameter_events``);
* ``loop_timing.png``: servo rate and period percentiles from ``/diagnostics``;
* ``arms.png``: both arms as kinematic chains in 3-D (the recorded URDFs, ``~/joint_state``)
  before the coupling, once coupled, under the human and at the end;
* ``summary.json`` with the experiment's keys, plus the parameter changes and the timing.

The time origin is the first sample both sites' poses cover, the coupling time the first
at which both report being coupled; the human's window comes from the local ``human`` /
``human_duration`` parameters. Without a human phase the errors under the human are None
(null in summary.json; "no human phase" in the table). Samples one site does not cover
(NaN, at the ends) give no numpy warning. A recording cut short is read up to its last
complete chunk.
"""
import argparse
import contextlib
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from pd_teleop import quaternion as quat
from pd_teleop.experiment import print_table, summarize
from pd_teleop.defaults import DRIVER_STATUS_PREFIX, GAINS, ROLES
from pd_teleop.recording.session_arrays import experiment_record

SITES = ROLES
#: what plot_session reads (anything else in the recording is skipped, not decoded)
TOPICS = tuple(f'/{s}/{t}' for s in SITES for t in (
    'pose', 'controller/energy', 'controller/joint_state', 'robot_description')) + (
    '/diagnostics', '/parameter_events')
GAIN_NAMES = GAINS + ('Lambda',)
# rcl_interfaces/ParameterValue type codes -> field
_PARAM_FIELDS = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
                 5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
                 8: 'double_array_value', 9: 'string_array_value'}


def parameter_value(v):
    """Python value of a decoded rcl_interfaces/ParameterValue (None if not set)."""
    field = _PARAM_FIELDS.get(v.type)
    if field is None:
        return None
    value = getattr(v, field)
    return list(value) if v.type >= 5 else value


def stamp_seconds(header):
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _event_time(log_ns, ev):
    """A parameter event's time [s]: its stamp, else (no stamp) its log time."""
    return stamp_seconds(ev) if ev.stamp.sec else log_ns * 1e-9


def pose_series(msgs):
    """(t [s], p (n, 3), xi (n, 4)) from [(log, publish, PoseStamped)], by header stamp."""
    t = np.array([stamp_seconds(m.header) for _, _, m in msgs])
    p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, _, m in msgs])
    xi = np.array([[m.pose.orientation.w, m.pose.orientation.x, m.pose.orientation.y,
                    m.pose.orientation.z] for _, _, m in msgs])
    return t, p, xi


def parameter_timeline(messages, metadata):
    """{node: [(t [s], {name: value})]}: start values, then every change, in time order. The
    recorder's snapshot of a node's parameters holds from t = -inf: a change before it was
    taken is in it, and the change's own event repeats the same value."""
    timeline = {}
    for key, rec in metadata.items():
        if key.startswith('pd_teleop.parameters'):
            timeline.setdefault(rec['node'], []).append((-np.inf, json.loads(rec['parameters'])))
    for log_ns, _, ev in messages.get('/parameter_events', []):
        changes = {p.name: parameter_value(p.value)
                   for p in list(ev.new_parameters) + list(ev.changed_parameters)}
        if changes:
            timeline.setdefault(ev.node, []).append((_event_time(log_ns, ev), changes))
    for node in timeline:
        timeline[node].sort(key=lambda x: x[0])
    return timeline


def parameter_changes(messages, timeline):
    """[(t [s], node, name, old, new)] of the changes (not declarations) on /parameter_events."""
    out = []
    for log_ns, _, ev in messages.get('/parameter_events', []):
        t = _event_time(log_ns, ev)
        out += [(t, ev.node, p.name, value_at(timeline, ev.node, p.name, np.nextafter(t, -np.inf)),
                 parameter_value(p.value)) for p in ev.changed_parameters]
    return sorted(out, key=lambda c: c[0])


def value_at(timeline, node, name, t, default=None):
    value = default
    for ti, changes in timeline.get(node, []):
        if ti > t:
            break
        value = changes.get(name, value)
    return value


def human_windows(timeline, node='/local/controller'):
    """[(t_on, t_off)] [s] of the simulated human from the ``human`` parameter changes."""
    windows, duration = [], 18.0
    for t, changes in timeline.get(node, []):
        duration = changes.get('human_duration', duration)
        if changes.get('human') is True:
            windows.append([t, t + duration])
        elif changes.get('human') is False and windows and windows[-1][1] > t:
            windows[-1][1] = t
    return [tuple(w) for w in windows]


def load(path):
    """Read a recording into (messages, metadata, complete)."""
    from pd_teleop.recording.mcap_session import read_session
    path = Path(path)
    if path.is_dir():                                   # a rosbag2 folder
        files = sorted(path.glob('*.mcap'))
        if not files:
            raise FileNotFoundError(f'no .mcap file in {path}')
        path = files[0]
    if not path.is_file():
        raise FileNotFoundError(f'recording not found: {path}')
    return read_session(path, topics=TOPICS)


def session_record(messages, metadata, dt=1e-3):
    """The experiment's record dict (and extras) from a decoded recording."""
    for s in SITES:
        if not messages.get(f'/{s}/pose'):
            raise ValueError(f'the recording has no /{s}/pose messages')
    pose = {s: pose_series(messages[f'/{s}/pose']) for s in SITES}
    energy = {}
    for s in SITES:
        msgs = messages.get(f'/{s}/controller/energy', [])
        energy[s] = (np.array([pub * 1e-9 for _, pub, _ in msgs]),
                     np.array([list(m.data) for _, _, m in msgs]).reshape(-1, 5))
    timeline = parameter_timeline(messages, metadata)
    t0 = max(pose['local'][0][0], pose['remote'][0][0])
    def gains_at(t):
        return {s: {g: value_at(timeline, f'/{s}/controller', g, t) for g in GAIN_NAMES}
                for s in SITES}
    gains, start = gains_at(np.inf), gains_at(t0)
    if any(start[s][g] is None for s in SITES for g in GAINS):
        print('plot_session: the recording does not say the gains (no recorder metadata and '
              'no /parameter_events); V is not computed', file=sys.stderr)
    windows = [(a - t0, b - t0) for a, b in human_windows(timeline)]
    def site(role):                                  # the gains V needs, as a run's config
        g = start[role]
        lam = g['Lambda']
        return {**{n: g[n] or float('nan') for n in GAINS},
                'Lambda': tuple(np.atleast_1d(lam)) if lam is not None else (float('nan'),) * 7}
    cfg = {'local': site('local'), 'remote': site('remote'), 'human': bool(windows),
           'human_t_on': windows[0][0] if windows else 0.0,
           'human_t_off': windows[0][1] if windows else 0.0, 't_on': 0.0}

    def external(t):
        mask = np.zeros(t.size, dtype=bool)
        for a, b in windows:
            mask |= (t >= a) & (t < b)
        return mask
    def shift(series):                               # time origin: the first common pose
        return (series[0] - t0,) + tuple(series[1:])
    rec = experiment_record(shift(pose['local']), shift(pose['remote']), shift(energy['local']),
                 shift(energy['remote']), cfg, dt, external)
    if rec['coupled'].any():
        rec['config']['t_on'] = float(rec['t'][np.argmax(rec['coupled'])])
    rec['wall_seconds'] = float(rec['t'][-1] - rec['t'][0])
    rec['timeline'] = {node: [(t - t0, ch) for t, ch in items] for node, items in timeline.items()}
    rec['changes'] = [(t - t0, node, name, old, new)
                      for t, node, name, old, new in parameter_changes(messages, timeline)]
    rec['gains_final'] = gains
    rec['diagnostics'] = diagnostics_series(messages.get('/diagnostics', []), t0)
    rec['arms'] = arm_moments(messages, rec, t0)
    return rec


def arm_moments(messages, rec, t0):
    """``figures.arms_figure``'s moments: the joint state of each site nearest 1 s before the
    coupling, 1 s after it, the middle of the human's grasp and the end, drawn with the
    recorded URDFs ([] without a description or joint states of both sites)."""
    from pd_teleop.defaults import BASE_IN_WORLD
    from pd_teleop.scene import ArmFrames
    series = {}
    for s in SITES:
        desc, states = (messages.get(f'/{s}/{t}') for t in ('robot_description', 'controller/joint_state'))
        if not desc or not states:
            return []
        frames = ArmFrames(desc[-1][2].data, f'{s}/', BASE_IN_WORLD[s])
        t = np.array([stamp_seconds(m.header) for _, _, m in states]) - t0
        q = [[dict(zip(m.name, m.position))[n] for n in frames.joint_names] for _, _, m in states]
        series[s] = frames, t, q
    cfg = rec['config']
    times = [('apart', cfg['t_on'] - 1.0), ('coupled', cfg['t_on'] + 1.0)] + (
        [('under the human', 0.5 * (cfg['human_t_on'] + cfg['human_t_off']))] if cfg['human'] else []) + [
        ('end', float(rec['t'][-1]))]
    return [(f'{name}, t = {when:.1f} s', {s: f.segments(q[int(np.argmin(abs(t - when)))])
                                            for s, (f, t, q) in series.items()})
            for name, when in times]


def diagnostics_series(msgs, t0):
    """{site: {key: (t (n,), values (n,))}} of the numeric diagnostics values."""
    out = {}
    for _, _, arr in msgs:
        t = stamp_seconds(arr.header) - t0
        for st in arr.status:
            if st.name.startswith(DRIVER_STATUS_PREFIX):   # a driver node's (sim_device)
                continue
            site = out.setdefault(st.hardware_id, {})
            for kv in st.values:
                try:
                    v = float(kv.value)
                except ValueError:
                    continue
                site.setdefault(kv.key, ([], []))
                site[kv.key][0].append(t)
                site[kv.key][1].append(v)
    return {s: {k: (np.array(a), np.array(b)) for k, (a, b) in d.items()} for s, d in out.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(prog='plot_session', description=__doc__.splitlines()[0])
    ap.add_argument('recording', type=Path, help='the .mcap file (or a rosbag2 folder)')
    ap.add_argument('--out', type=Path, default=None, help='output folder')
    args, _ = ap.parse_known_args(argv)
    with quiet_numpy():
        try:
            messages, metadata, complete = load(args.recording)
            rec = session_record(messages, metadata)
        except (FileNotFoundError, ValueError) as exc:
            print(f'plot_session: error: {exc}', file=sys.stderr)
            return 2
        if not complete:
            print(f'plot_session: {args.recording} ends early (the recorder was killed?); using '
                  f'what was written: {metadata["pd_teleop.read"]["stopped_at"]}', file=sys.stderr)
        out = args.out or args.recording.with_name(args.recording.stem + '_figures')
        out.mkdir(parents=True, exist_ok=True)
        summary = write_results(rec, out, metadata, complete)
    print_table(summary)
    print_engagement(summary)
    print(f'wrote {out / "summary.json"} and the figures to {out}/')
    return 0


@contextlib.contextmanager
def quiet_numpy():
    """No numpy floating-point warnings (NaN where a site has no sample is expected) and no
    matplotlib warning for a legend with nothing to label."""
    with np.errstate(all='ignore'), warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        warnings.filterwarnings('ignore', message='No artists with labels found')
        yield


def engagement(rec):
    """How the coupling began: each site's first coupled sample [s, session time] (None: it
    never coupled), the time between the two, and the offset the coupling started from at
    the first of them: |p_l - p_r| [m] and the angle of xi_l (x) xi_r* [rad]. V at coupling
    (``summarize``) needs both sites coupled: it is smaller when one site coupled earlier and
    pulled its arm toward the other."""
    first = {}
    for site in ('l', 'r'):
        flags = rec.get(f'coupled_{site}')
        first[site] = (int(np.argmax(flags)) if flags is not None and flags.any() else None)
    out = {f'first_coupled_{name}_s': float(rec['t'][i]) if i is not None else None
           for name, i in (('local', first['l']), ('remote', first['r']))}
    if first['l'] is None or first['r'] is None:
        return dict(out, engage_skew_s=None, position_error_at_engage_m=None,
                    orientation_error_at_engage_rad=None)
    i = min(first['l'], first['r'])
    angle = quat.angle(quat.disparity(rec['xi_l'][i], rec['xi_r'][i]))
    return dict(out, engage_skew_s=abs(float(rec['t'][first['l']] - rec['t'][first['r']])),
                position_error_at_engage_m=float(np.linalg.norm(rec['p_l'][i] - rec['p_r'][i])),
                orientation_error_at_engage_rad=float(angle))


def print_engagement(summary):
    """One line: when each site coupled and the offset the coupling started from."""
    if summary.get('engage_skew_s') is None:
        print('  engagement: the two sites were never both coupled')
        return
    print(f"  engagement: local at {summary['first_coupled_local_s']:.3f} s, remote at "
          f"{summary['first_coupled_remote_s']:.3f} s ({summary['engage_skew_s'] * 1e3:.0f} ms "
          f"apart), from {summary['position_error_at_engage_m'] * 1e3:.1f} mm and "
          f"{summary['orientation_error_at_engage_rad']:.3f} rad")


def write_results(rec, out, metadata, complete=True):
    """summary.json and every figure of a session record into ``out``; returns the summary."""
    from pd_teleop.figures import arms_figure, experiment_figures, gains_figure, timing_figure
    summary = summarize(rec)
    summary['recording_complete'] = complete
    summary['parameter_changes'] = [
        {'t': t, 'node': node, 'name': name, 'old': old, 'new': new}
        for t, node, name, old, new in rec['changes']
        if node.rsplit('/', 1)[-1] in ('controller', 'sim_device')]
    summary['gains_final'] = rec['gains_final']
    summary['servo_timing'] = {
        site: {k: float(v[1][-1]) for k, v in d.items() if v[1].size}
        for site, d in rec['diagnostics'].items()}
    summary.update(engagement(rec))
    if 'pd_teleop.counts' in metadata:
        summary['recorder_counts'] = {k: json.loads(v) for k, v in metadata['pd_teleop.counts'].items()}
    (out / 'summary.json').write_text(json.dumps(_finite(summary), indent=2, allow_nan=False)
                                      + '\n')
    experiment_figures(rec, out)
    gains_figure(rec, out / 'gains.png')
    timing_figure(rec, out / 'loop_timing.png')
    if rec['arms']:
        arms_figure(rec['arms'], out / 'arms.png')
    return summary


def _finite(x):
    """The summary as JSON values: numpy as Python, NaN and infinities as null (strict JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _finite(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def report(session, out, diagnostics):
    """The demo's end: this program on the recording, and the two sites' last servo timing
    (``diagnostics``: {site: the last /diagnostics values})."""
    messages, metadata, complete = load(session)
    rec = session_record(messages, metadata)
    summary = write_results(rec, out, metadata, complete)
    print_table(summary)
    print_engagement(summary)
    for s in ROLES:
        d = diagnostics.get(s)
        if d:
            print(f"  {s} servo loop: {d['rate_hz']} Hz, period p50 {d['period_p50_ms']} ms, "
                  f"p99 {d['period_p99_ms']} ms, max {d['period_max_ms']} ms, "
                  f"{d['overruns']} overruns")
        if d and 'delivered_delay_p50_ms' in d:      # the emulated link into this site
            print(f"  delay delivered {SITES[1 - SITES.index(s)]} -> {s}: p50 "
                  f"{d['delivered_delay_p50_ms']}, p99 {d['delivered_delay_p99_ms']}, max "
                  f"{d['delivered_delay_max_ms']} ms (min {d['delivered_delay_min_ms']}; set "
                  f"{d['emulated_delay_ms']}, error p99 {d['delivered_error_p99_ms']} ms; "
                  f"{d['delivered_poses']} poses, {d['delivered_late']} late, "
                  f"{d['emulated_lost_poses']} lost)")
    counts = summary.get('recorder_counts', {})
    if counts:
        print(f"  recorder: {sum(counts['received'].values())} messages received, "
              f"{sum(counts['written'].values())} written, "
              f"{sum(counts['gaps'].values())} lost in transport")
    print(f'wrote {out / "summary.json"} and the figures to {out}/ '
          f'(again: plot_session {session} --out {out})', flush=True)


if __name__ == '__main__':
    raise SystemExit(main())
