"""The recorder under load: two sites at 1 kHz, CPU hogs, Ctrl-C and SIGKILL (bounded, < 1 min).

    .venv/bin/python benchmarks/recorder_load.py [--hogs 2] [--runs 3] [--seconds 4]
        [--slow-rate 100] [--json out.json]

Two site processes (``test/interop/site_publisher.py``: pose and joint states at 1 kHz, the
controller's four topics at ``--slow-rate``, diagnostics at 1 Hz; ``--slow-rate 1000``
puts every topic at 1 kHz) and ``--hogs`` busy-loop processes share the machine with the
recorder for the whole benchmark. The recorder is started ``--runs`` times and stopped with
SIGINT (as Ctrl-C), then ``--runs`` times and killed with SIGKILL, each after ``--seconds``
of recording. It prints, per run and in total:

* ingest latency, publication (the publisher's source timestamp) to the hand-over to the
  MCAP writer: median, p99, max (the recorder's own histogram, ``pd_teleop.counts``);
  and the transport part alone, log time - publish time, from the file;
* messages received, written, late (log time raised to keep the order), never received
  (sequence gaps: lost in transport or overwritten in the recorder's queue);
* Ctrl-C: seconds from SIGINT to the recorder's exit, its exit status, ``mcap doctor``
  (if ``PD_TELEOP_MCAP_CLI`` or ``mcap`` on PATH is the official CLI);
* SIGKILL: the seconds of pose data lost (kill time - the last pose publication in the
  file) and the fraction of the poses published in the last second before the kill that
  are not in the file.
"""
import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SITE = ROOT / 'test' / 'interop' / 'site_publisher.py'
HOG = 'import time\nend = time.monotonic() + {t}\nwhile time.monotonic() < end:\n    pass\n'


def mcap_cli():
    """The official MCAP CLI: $PD_TELEOP_MCAP_CLI, else ``mcap`` on PATH (None if neither)."""
    path = os.environ.get('PD_TELEOP_MCAP_CLI') or shutil.which('mcap')
    return path if path and Path(path).is_file() else None


def doctor(path):
    """(status, warnings + errors) of ``mcap doctor --strict-message-order``, or None."""
    cli = mcap_cli()
    if cli is None:
        return None
    out = subprocess.run([cli, 'doctor', '--strict-message-order', str(path)],
                         capture_output=True, text=True, timeout=120)
    lines = [ln for ln in (out.stdout + out.stderr).splitlines() if ln.strip()]
    return out.returncode, lines


class Procs:
    """Processes started here, each ended by its own pid."""

    def __init__(self, env, tmp):
        self.env, self.tmp, self.procs = env, tmp, []

    def start(self, args, name):
        log = open(self.tmp / f'{name}.log', 'w')
        p = subprocess.Popen(args, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        p.log_path = self.tmp / f'{name}.log'
        self.procs.append(p)
        return p

    def stop_all(self):
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def wait_for(predicate, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise RuntimeError(f'timed out after {timeout} s waiting for {what}')


def record(procs, path, seconds, sig, n_topics, priority):
    """One recorder run: start, wait until it records every topic, record, signal."""
    t_start = time.monotonic()
    rec = procs.start([sys.executable, '-m', 'pd_teleop.nodes.recorder', '-o', str(path),
                       '--priority', str(priority)], path.stem)
    fast = [f'first message on /{r}/{t}' for r in ('local', 'remote') for t in ('pose', 'joint_states')]
    wait_for(lambda: rec.log_path.read_text().count('recording /') >= n_topics
             and all(f in rec.log_path.read_text() for f in fast), 60,
             f'the recorder to subscribe to {n_topics} topics and receive the poses')
    time.sleep(seconds)
    t_sig = time.monotonic()
    t_sig_ns = time.time_ns()
    rec.send_signal(sig)
    status, usage = wait_with_usage(rec, 30)
    return {'exit_s': time.monotonic() - t_sig, 'status': status, 'signal_ns': t_sig_ns,
            'cpu_s': usage.ru_utime + usage.ru_stime, 'wall_s': time.monotonic() - t_start,
            'log': rec.log_path.read_text()}


def wait_with_usage(proc, timeout):
    """(exit status, resource usage) of a child, killed after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return proc.returncode, usage
        if time.monotonic() > end:
            proc.kill()
        time.sleep(0.01)


def analyse(path):
    from pd_teleop.recording.mcap_session import read_session
    messages, metadata, complete = read_session(path, topics=['/local/pose', '/remote/pose'])
    out = {'complete': complete}
    transport = [(lt - pt) * 1e-6 for topic in messages for lt, pt, _ in messages[topic]]
    out['transport_median_ms'] = statistics.median(transport) if transport else None
    out['transport_p99_ms'] = float(np.percentile(transport, 99)) if transport else None
    # the site stand-in writes its tick number n into the pose: x = n * 1e-6
    out['pose_ticks'] = {t: np.array([round(msg.pose.position.x * 1e6) for _, _, msg in m],
                                     dtype=np.int64) for t, m in messages.items()}
    if 'pd_teleop.counts' in metadata:
        out['counts'] = {k: json.loads(v) for k, v in metadata['pd_teleop.counts'].items()}
    return out


def kill_loss(run, published):
    """(seconds of pose data lost, fraction of the last second's poses not in the file)."""
    t_kill = run['signal_ns']
    lost_s, missing = [], []
    for topic, stamps in published.items():           # stamps[n]: publication of tick n
        got = run['analysis']['pose_ticks'].get(topic, np.array([], dtype=np.int64))
        if not got.size:
            raise RuntimeError(f'{run["path"]}: no {topic} message in the file')
        last = stamps[got.max()]
        lost_s.append((t_kill - last) * 1e-9)
        window = np.flatnonzero((stamps <= t_kill) & (stamps > t_kill - 1_000_000_000))
        missing.append(1.0 - np.isin(window, got).sum() / max(1, window.size))
    return max(lost_s), max(missing)


def main(argv=None):
    ap = argparse.ArgumentParser(prog='recorder_load', description=__doc__.splitlines()[0])
    ap.add_argument('--hogs', type=int, default=2)
    ap.add_argument('--runs', type=int, default=3)
    ap.add_argument('--seconds', type=float, default=4.0)
    ap.add_argument('--slow-rate', type=float, default=100.0)
    ap.add_argument('--priority', type=int, default=40,
                    help="the recorder's --priority (SCHED_FIFO of its threads; 0: normal)")
    ap.add_argument('--json', type=Path, default=None)
    args = ap.parse_args(argv)
    args.load_before = round(os.getloadavg()[0], 2)     # other users of the machine
    tmp = Path(tempfile.mkdtemp(prefix='recorder_load_'))
    env = dict(os.environ, ROS_DOMAIN_ID=str(os.environ.get('ROS_DOMAIN_ID') or
                                            60 + os.getpid() % 40),
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])),
               PYTHONUNBUFFERED='1')
    budget = 2 * args.runs * (args.seconds + 10.0) + 30.0     # a bound: all are stopped at the end
    procs = Procs(env, tmp)
    runs, sites = [], {}
    try:
        sites = {role: procs.start([sys.executable, str(SITE), '--role', role, '--duration',
                                    str(budget), '--slow-rate', str(args.slow_rate),
                                    '--stamps', str(tmp / f'{role}.npy')], role)
                 for role in ('local', 'remote')}
        for i in range(args.hogs):
            procs.start([sys.executable, '-c', HOG.format(t=budget)], f'hog{i}')
        n_topics = 2 * 6 + 2                  # six per site, /diagnostics, /parameter_events
        for kind, sig in (('ctrl-c', signal.SIGINT), ('sigkill', signal.SIGKILL)):
            for i in range(args.runs):
                path = tmp / f'{kind}-{i}.mcap'
                run = record(procs, path, args.seconds, sig, n_topics, args.priority)
                run.update(kind=kind, path=path, analysis=analyse(path))
                if kind == 'ctrl-c':
                    run['doctor'] = doctor(path)
                runs.append(run)
                print(f'{kind} run {i}: exit {run["status"]} after {run["exit_s"]:.2f} s',
                      flush=True)
    finally:
        for p in sites.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in sites.values():
            p.wait(10)
        procs.stop_all()
    published = {f'/{role}/pose': np.load(tmp / f'{role}.npy') for role in ('local', 'remote')}
    summary = report(runs, published, args)
    rates = {t: round(float((p.size - 1) / ((p[-1] - p[0]) * 1e-9)), 1) for t, p in published.items()}
    summary['sites_pose_rate_hz'] = rates
    print(f'  sites published poses at {rates} Hz on average (1000 asked)')
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + '\n')
    print(f'recordings and logs in {tmp}')
    return 0


def report(runs, published, args):
    print(f'\nrecorder under load: 2 sites (pose, joint states at 1 kHz, 4 topics at '
          f'{args.slow_rate:g} Hz, diagnostics 1 Hz), {args.hogs} CPU hogs, {os.cpu_count()} cores, '
          f'{args.seconds:g} s per run, recorder --priority {args.priority}, load average before '
          f'{args.load_before}')
    summary = {'hogs': args.hogs, 'slow_rate_hz': args.slow_rate, 'cores': os.cpu_count(),
               'priority': args.priority, 'load_average_before': args.load_before,
               'ctrl_c': [], 'sigkill': []}
    for run in runs:
        a = run['analysis']
        if run['kind'] == 'ctrl-c':
            c = a.get('counts', {})
            lat = c.get('ingest_latency_ms', {})
            received, written = sum(c.get('received', {}).values()), sum(c.get('written', {}).values())
            row = {'exit_s': round(run['exit_s'], 3), 'status': run['status'],
                   'cpu_fraction': round(run['cpu_s'] / run['wall_s'], 3),
                   'complete': a['complete'], 'received': received, 'written': written,
                   'not_written': received - written, 'late': sum(c.get('late', {}).values()),
                   'gaps': sum(c.get('gaps', {}).values()),
                   'latency_median_ms': lat.get('median'), 'latency_p99_ms': lat.get('p99'),
                   'latency_max_ms': lat.get('max'),
                   'transport_median_ms': a['transport_median_ms'],
                   'transport_p99_ms': a['transport_p99_ms'],
                   'doctor': None if run['doctor'] is None else
                   {'status': run['doctor'][0], 'messages': len(run['doctor'][1]),
                    'first': run['doctor'][1][:3]}}
            summary['ctrl_c'].append(row)
            d = row['doctor']
            print(f"  Ctrl-C: closed in {row['exit_s']:.2f} s (exit {row['status']}, complete "
                  f"{row['complete']}); received {received}, written {written}, late {row['late']}, "
                  f"never received {row['gaps']}; ingest latency median "
                  f"{row['latency_median_ms']:.1f} ms, p99 {row['latency_p99_ms']:.1f} ms, max "
                  f"{row['latency_max_ms']:.1f} ms (transport alone: median "
                  f"{row['transport_median_ms']:.2f} ms, p99 {row['transport_p99_ms']:.1f} ms); "
                  f"recorder CPU {100 * row['cpu_fraction']:.0f} % "
                  f"of a core (start-up included); mcap doctor: "
                  + ('not available' if d is None else
                     f"exit {d['status']}, {d['messages']} warnings/errors"))
        else:
            lost_s, missing = kill_loss(run, published)
            row = {'lost_s': round(lost_s, 3), 'missing_last_second': round(missing, 4),
                   'complete': a['complete']}
            summary['sigkill'].append(row)
            print(f"  SIGKILL: {lost_s:.3f} s of pose data lost; {100 * missing:.1f} % of the "
                  f"last second's poses not in the file")
    cc, sk = summary['ctrl_c'], summary['sigkill']
    if cc:
        print(f"  all Ctrl-C runs: close {max(r['exit_s'] for r in cc):.2f} s at most; median "
              f"ingest latency {max(r['latency_median_ms'] or 0 for r in cc):.1f} ms at most, "
              f"p99 {max(r['latency_p99_ms'] or 0 for r in cc):.1f} ms at most")
    if sk:
        print(f"  all SIGKILL runs: {max(r['lost_s'] for r in sk):.3f} s lost at most, "
              f"{100 * max(r['missing_last_second'] for r in sk):.1f} % of the last second's "
              f"poses missing at most")
    return summary


if __name__ == '__main__':
    raise SystemExit(main())
