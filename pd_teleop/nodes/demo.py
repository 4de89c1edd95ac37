"""``demo``: the paper's scenario over DDS, two sites in two processes, in real time.

    make demo [OUT=dir]        or        ros2 run pd_teleop demo [--out dir]

Starts the local controller (MuJoCo arm and simulated human) and the remote controller
(MuJoCo arm) as two processes with ``config/local.yaml`` and ``config/remote.yaml``, both
disengaged; they talk only over DDS. This process records their topics and drives the
paper's timeline through the same interfaces a user has: the ``~/engage`` services at
``t_on`` = 1.5 s, the local ``human`` parameter from 4 s for 18 s, then both arms are free
until 25 s. It ends with the experiment's summary and figures (computed from the recorded
topics) in the run folder, with the two sites' logs. Ctrl-C stops both sites and keeps what
was recorded.
"""
import argparse
import ctypes
import json
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool

from ..experiment import ExperimentConfig, print_table, summarize
from ..resources import data_path
from .common import servo_node, take_latest

SITES = ('local', 'remote')


def _die_with_parent():
    """In the child: receive SIGTERM if the demo process dies (no orphaned sites)."""
    try:
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def start_site(role, out, extra=()):
    """Start one controller process; its output goes to out/<role>.log."""
    cmd = [sys.executable, '-m', 'pd_teleop.nodes.controller', '--ros-args',
           '-r', f'__ns:=/{role}', '--params-file', str(data_path('config', f'{role}.yaml')),
           '-p', 'enabled:=false', *extra]
    log = open(out / f'{role}.log', 'w')
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            preexec_fn=_die_with_parent)


class Demo(Node):
    """Records the two sites' poses, energies and diagnostics; calls their services."""

    def __init__(self):
        super().__init__('demo')
        self.poses = {s: [] for s in SITES}      # raw CDR of PoseStamped
        self.energy = {s: [] for s in SITES}     # (stamp [s], data)
        self.diagnostics = {}
        # 1 kHz from each site: taken in batches by ``drain`` (no executor round per message)
        self.io = servo_node(self)
        best_effort = QoSProfile(depth=500, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.pose_subs = {s: self.io.create_subscription(PoseStamped, f'/{s}/pose', self.poses[s].append,
                                                         best_effort, raw=True) for s in SITES}
        for s in SITES:
            self.create_subscription(Float64MultiArray, f'/{s}/controller/energy',
                                     lambda m, s=s: self.energy[s].append(
                                         (self.get_clock().now().nanoseconds * 1e-9, list(m.data))),
                                     100)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.engage = {s: self.create_client(SetBool, f'/{s}/controller/engage') for s in SITES}
        self.set_params = {s: self.create_client(SetParameters, f'/{s}/controller/set_parameters')
                           for s in SITES}

    def drain(self):
        """Take every pose waiting (raw CDR) into ``poses``."""
        for s, sub in self.pose_subs.items():
            take_latest(sub, self.poses[s].append)

    def _on_diag(self, msg):
        for st in msg.status:
            self.diagnostics[st.hardware_id] = {kv.key: kv.value for kv in st.values}

    def call(self, client, request, timeout=5.0):
        if not client.wait_for_service(timeout_sec=timeout):
            raise RuntimeError(f'service {client.srv_name} not available')
        future = client.call_async(request)
        rclpy.spin_until_future_complete(self, future, timeout_sec=timeout)
        if not future.done():
            raise RuntimeError(f'service {client.srv_name} did not answer')
        return future.result()

    def set_engaged(self, value):
        for s in SITES:
            res = self.call(self.engage[s], SetBool.Request(data=value))
            if not res.success:
                raise RuntimeError(f'{s}: engage refused: {res.message}')

    def set_parameter(self, site, name, value):
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        res = self.call(self.set_params[site], req).results[0]
        if not res.successful:
            raise RuntimeError(f'{site}: {name} refused: {res.reason}')

    def pose_series(self, site, t0):
        msgs = [deserialize_message(m, PoseStamped) for m in self.poses[site]]
        t = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs]) - t0
        p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in msgs])
        xi = np.array([[m.pose.orientation.w, m.pose.orientation.x, m.pose.orientation.y,
                        m.pose.orientation.z] for m in msgs])
        return t, p, xi

    def energy_series(self, site, t0):
        rows = self.energy[site]
        return np.array([r[0] for r in rows]) - t0, np.array([r[1] for r in rows])


def _paper_config(args):
    gains = {s: yaml.safe_load(data_path('config', f'{s}.yaml').read_text())[f'/{s}/controller']
             ['ros__parameters'] for s in SITES}
    return ExperimentConfig(k_l=gains['local']['k'], d_l=gains['local']['d'],
                            k_r=gains['remote']['k'], d_r=gains['remote']['d'],
                            Lambda=gains['local']['Lambda'][0], t_end=args.t_end,
                            human=not args.no_human)


def main(argv=None):
    parser = argparse.ArgumentParser(prog='demo', description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=None,
                        help='run folder (default: a new folder under runs/)')
    parser.add_argument('--t-end', type=float, default=25.0, help='duration [s] (default 25)')
    parser.add_argument('--no-human', action='store_true', help='no simulated human')
    parser.add_argument('--startup-timeout', type=float, default=60.0,
                        help='seconds to wait for both sites to publish (default 60)')
    args, _ = parser.parse_known_args(argv)
    cfg = _paper_config(args)
    out = args.out or Path('runs') / time.strftime('demo-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=True)
    print(f'demo: two sites over DDS, {cfg.t_end:.0f} s in real time; logs in {out}/', flush=True)
    procs = {s: start_site(s, out) for s in SITES}
    rclpy.init(args=None, signal_handler_options=SignalHandlerOptions.NO)
    node = Demo()
    t0 = None
    status = 0
    try:
        t0 = _wait_for_sites(node, procs, args.startup_timeout)
        _run_timeline(node, procs, cfg, t0)
    except KeyboardInterrupt:
        print('\ndemo: interrupted, stopping both sites', flush=True)
        status = 130
    except RuntimeError as exc:
        print(f'demo: error: {exc}', file=sys.stderr, flush=True)
        status = 1
    finally:
        _stop(procs)
    try:
        if t0 is not None:
            _report(node, cfg, t0, out)
    except ValueError as exc:
        print(f'demo: nothing to summarise: {exc}', file=sys.stderr)
        status = status or 1
    finally:
        node.io.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()
    return status


def _wait_for_sites(node, procs, timeout):
    print('  starting the local and remote controllers (MuJoCo arms, gravity compensation only)',
          flush=True)
    deadline = time.monotonic() + timeout
    while not all(node.poses[s] and node.engage[s].service_is_ready() for s in SITES):
        for s, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f'the {s} controller exited with status {p.returncode}; '
                                   f'see its log')
        if time.monotonic() > deadline:
            raise RuntimeError(f'the sites did not start publishing within {timeout:.0f} s')
        rclpy.spin_once(node, timeout_sec=0.05)
        node.drain()
    for s in SITES:
        node.poses[s].clear()
        node.energy[s].clear()
    print('  both sites are up and publishing their poses', flush=True)
    return node.get_clock().now().nanoseconds * 1e-9


def _run_timeline(node, procs, cfg, t0):
    events = [(cfg.t_on, 'engaging the coupling (both ~/engage services)',
               lambda: node.set_engaged(True))]
    if cfg.human:
        events.append((cfg.human_t_on, f'the simulated human grasps the local stylus for '
                       f'{cfg.human_t_off - cfg.human_t_on:.0f} s',
                       lambda: (node.set_parameter('local', 'human_duration',
                                                   cfg.human_t_off - cfg.human_t_on),
                                node.set_parameter('local', 'human', True))))
    next_report = 0.0
    while True:
        t = node.get_clock().now().nanoseconds * 1e-9 - t0
        if t >= cfg.t_end:
            break
        while events and t >= events[0][0]:
            _, text, action = events.pop(0)
            print(f'  t = {t:5.2f} s  {text}', flush=True)
            action()
        if t >= next_report:
            line = _status_line(node)
            if line:
                print(f'  t = {t:5.2f} s  {line}', flush=True)
            next_report += 5.0
        for s, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f'the {s} controller exited with status {p.returncode}')
        rclpy.spin_once(node, timeout_sec=0.02)
        node.drain()


def _status_line(node):
    parts = []
    if node.poses['local'] and node.poses['remote']:
        pl = deserialize_message(node.poses['local'][-1], PoseStamped).pose.position
        pr = deserialize_message(node.poses['remote'][-1], PoseStamped).pose.position
        err = np.linalg.norm([pl.x - pr.x, pl.y - pr.y, pl.z - pr.z])
        parts.append(f'|p_l - p_r| = {err * 1e3:7.2f} mm')
    for s in SITES:
        d = node.diagnostics.get(s)
        if d:
            parts.append(f"{s}: {'coupled' if d['coupled'] == 'True' else 'decoupled'}, "
                         f"{d['rate_hz']} Hz")
    return '; '.join(parts)


def _stop(procs):
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for s, p in procs.items():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            print(f'demo: the {s} controller did not stop on SIGINT; killing it', file=sys.stderr)
            p.kill()
            p.wait()


def _report(node, cfg, t0, out):
    from ..figures import experiment_figures
    from ..session import record

    def external(t):
        return (t >= cfg.human_t_on) & (t < cfg.human_t_off) if cfg.human else np.zeros(t.size, bool)
    rec = record(node.pose_series('local', t0), node.pose_series('remote', t0),
                 node.energy_series('local', t0), node.energy_series('remote', t0),
                 asdict(cfg), cfg.dt, external)
    rec['wall_seconds'] = float(rec['t'][-1] - rec['t'][0])
    summary = summarize(rec)
    summary['transport'] = 'DDS, one process per site, real time'
    summary['poses_received'] = {s: len(node.poses[s]) for s in SITES}
    summary['servo_timing'] = node.diagnostics
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    figures = experiment_figures(rec, out)
    print_table(summary)
    for s in SITES:
        d = node.diagnostics.get(s)
        if d:
            print(f"  {s} servo loop: {d['rate_hz']} Hz, period p50 {d['period_p50_ms']} ms, "
                  f"p99 {d['period_p99_ms']} ms, max {d['period_max_ms']} ms, "
                  f"{d['overruns']} overruns")
    print(f'wrote {out / "summary.json"} and {len(figures)} figures to {out}/', flush=True)

if __name__ == '__main__':
    raise SystemExit(main())
