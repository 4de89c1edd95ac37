"""``demo``: the paper's scenario over DDS, two sites in two processes, in real time.

    make demo [OUT=dir]        or        ros2 run pd_teleop demo [--out dir]

Starts ``recorder`` (to ``<run>/session.mcap``), then the local (MuJoCo arm and simulated
human) and the remote controller as processes with ``config/local.yaml`` and
``config/remote.yaml``, both disengaged, talking only over DDS, and drives the paper's
timeline through a user's interfaces: ``~/engage`` at ``t_on`` = 1.5 s, the local ``human``
from 4 s for 18 s, free until 25 s. It ends with ``plot_session`` on the recording (summary
and figures in the run folder, with the logs). Ctrl-C stops the sites and the recorder and
summarises what was recorded.

``--delay-ms D --jitter-ms J --loss P`` emulate a link at each receiving site (D ms each way,
jitter uniform in [0, J] ms, loss probability P, seed 1: the rows ``emulated_*``;
docs/delay.md); ``--mode pspm`` starts both sites in the delay-robust mode. The ``viewer``
serves both arms live to Foxglove on ``--viewer-port`` (8765); the demo prints the address
to open (a port in use: the reason, and the demo goes on without it).
"""
import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import SetBool

from pd_teleop.child import die_with_parent
from pd_teleop.experiment import ExperimentConfig
from pd_teleop.recording.plot_session import report
from pd_teleop.resources import data_path
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.defaults import DRIVER_STATUS_PREFIX, GAINS, ROLES
from pd_teleop.ros.startup import handle_signals

SITES = ROLES


def start(module, args, log):
    """Start ``python -m module args``; its output goes to the file ``log``."""
    return subprocess.Popen([sys.executable, '-m', module, *args], stdout=open(log, 'w'),
                            stderr=subprocess.STDOUT, start_new_session=True,
                            preexec_fn=lambda: die_with_parent(signal.SIGTERM))


def start_site(role, out, extra=()):
    """Start one controller process, disengaged, with the ``-p name:=value`` parameters
    ``extra``; its output goes to out/<role>.log."""
    params = [a for p in extra for a in ('-p', p)]
    return start('pd_teleop.nodes.controller',
                 ['--ros-args', '-r', f'__ns:=/{role}', '--params-file',
                  str(data_path('config', f'{role}.yaml')), '-p', 'enabled:=false', *params],
                 out / f'{role}.log')


def site_parameters(args):
    """The extra parameters of a site: the mode and the emulated link into it."""
    return [f'mode:={args.mode}', f'emulated_delay_ms:={float(args.delay_ms)}',
            f'emulated_jitter_ms:={float(args.jitter_ms)}', f'emulated_loss:={float(args.loss)}',
            'emulated_seed:=1']


class Demo(Node):
    """Watches the two sites (diagnostics, pose error) and calls their services."""

    def __init__(self):
        super().__init__('demo')
        self.diagnostics = {}
        self.pose_error = None
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.create_subscription(PoseStamped, '/local/controller/pose_error',
                                 lambda m: setattr(self, 'pose_error', m), 10)
        self.poses = {s: 0 for s in SITES}     # until both sites are up (then unsubscribed)
        self._pose_subs = [self.create_subscription(
            PoseStamped, f'/{s}/pose', lambda m, s=s: self.poses.__setitem__(s, self.poses[s] + 1),
            QOS_LATEST) for s in SITES]
        self.engage = {s: self.create_client(SetBool, f'/{s}/controller/engage') for s in SITES}
        self.set_params = {s: self.create_client(SetParameters, f'/{s}/controller/set_parameters')
                           for s in SITES}

    def sites_up(self):
        """Both sites publish their poses and offer ~/engage; then stop taking 2 kHz of poses."""
        up = all(self.poses[s] and self.engage[s].service_is_ready() for s in SITES)
        if up:
            for sub in self._pose_subs:
                self.destroy_subscription(sub)
            self._pose_subs = []
        return up

    #: the topics the summary needs from the start of the coupling (session_arrays)
    RECORDED = tuple(f'/{s}/{t}' for s in SITES for t in ('pose', 'controller/energy'))

    def recorder_ready(self):
        """The recorder subscribes to every topic of ``RECORDED`` (so the recording holds the
        engagement: a recorder that discovers the topics late would miss its start)."""
        return all(any(i.node_name == 'recorder' for i in self.get_subscriptions_info_by_topic(t))
                   for t in self.RECORDED)

    def _on_diag(self, msg):
        for st in msg.status:
            if not st.name.startswith(DRIVER_STATUS_PREFIX):   # not a driver node's
                self.diagnostics[st.hardware_id] = {kv.key: kv.value for kv in st.values}

    def call(self, client, request, timeout=5.0):
        if not client.wait_for_service(timeout_sec=timeout):
            raise RuntimeError(f'service {client.srv_name} not available')
        future = client.call_async(request)
        rclpy.spin_until_future_complete(self, future, timeout_sec=timeout)
        if not future.done():
            raise RuntimeError(f'service {client.srv_name} did not answer')
        return future.result()

    def set_engaged(self, value, timeout=5.0):
        """Both sites' ~/engage at once (requests sent together, then both answers awaited),
        so the two couple within a servo sample or two of each other, not a round trip apart."""
        for s in SITES:
            if not self.engage[s].wait_for_service(timeout_sec=timeout):
                raise RuntimeError(f'service {self.engage[s].srv_name} not available')
        futures = {s: self.engage[s].call_async(SetBool.Request(data=value)) for s in SITES}
        deadline = time.monotonic() + timeout
        while not all(f.done() for f in futures.values()):
            if time.monotonic() > deadline:
                raise RuntimeError('~/engage did not answer: ' + ', '.join(
                    s for s, f in futures.items() if not f.done()))
            rclpy.spin_once(self, timeout_sec=0.01)
        for s, f in futures.items():
            res = f.result()
            if not res.success:
                raise RuntimeError(f'{s}: engage refused: {res.message}')

    def set_parameter(self, site, name, value):
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        res = self.call(self.set_params[site], req).results[0]
        if not res.successful:
            raise RuntimeError(f'{site}: {name} refused: {res.reason}')


def _paper_config(args):
    gains = {s: yaml.safe_load(data_path('config', f'{s}.yaml').read_text())[f'/{s}/controller']
             ['ros__parameters'] for s in SITES}
    return ExperimentConfig.build(**{f'{n}_{s[0]}': tuple(v) if n == 'Lambda' else v
                                     for s in SITES for n, v in gains[s].items()
                                     if n in GAINS + ('Lambda',)}, t_end=args.t_end,
                                  human=not args.no_human)


def main(argv=None):
    parser = argparse.ArgumentParser(prog='demo', description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=None,
                        help='run folder (default: a new folder under runs/)')
    parser.add_argument('--t-end', type=float, default=25.0, help='duration [s] (default 25)')
    parser.add_argument('--no-human', action='store_true', help='no simulated human')
    parser.add_argument('--startup-timeout', type=float, default=60.0,
                        help='seconds to wait for both sites to publish (default 60)')
    for option, what in (('--delay-ms', 'delay each way [ms]'), ('--loss', 'loss probability'),
                         ('--jitter-ms', 'jitter, uniform in [0, J] [ms]')):
        parser.add_argument(option, type=float, default=0.0, help=f'emulated {what} (default 0)')
    parser.add_argument('--viewer-port', type=int, default=8765,
                        help='the viewer\'s Foxglove WebSocket port (default 8765; 0: a free one)')
    parser.add_argument('--mode', choices=('pd', 'pspm'), default='pd',
                        help="coupling mode of both sites (default pd, the paper's law)")
    args, _ = parser.parse_known_args(argv)
    if not (args.delay_ms >= 0 and args.jitter_ms >= 0 and 0 <= args.loss <= 1):
        parser.error('--delay-ms and --jitter-ms must be >= 0 and --loss in [0, 1]')
    cfg = _paper_config(args)
    out = args.out or Path('runs') / time.strftime('demo-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=True)
    session = out / 'session.mcap'
    print(f'demo: two sites over DDS, {cfg.t_end:.0f} s in real time; recording to {session}, '
          f'logs in {out}/', flush=True)
    recorder = start('pd_teleop.nodes.recorder', ['-o', str(session)], out / 'recorder.log')
    viewer = start('pd_teleop.nodes.viewer', ['--ros-args', '-p', f'port:={args.viewer_port}'],
                   out / 'viewer.log')
    procs = {s: start_site(s, out, site_parameters(args)) for s in SITES}
    print(f'  mode {args.mode}; emulated link: {args.delay_ms:g} ms each way, jitter '
          f'{args.jitter_ms:g} ms, loss {args.loss:g}', flush=True)
    rclpy.init(args=None, signal_handler_options=SignalHandlerOptions.NO)
    handle_signals()
    node = Demo()
    status = 0
    try:
        t0 = _wait_for_sites(node, {**procs, 'recorder': recorder}, args.startup_timeout)
        _print_viewer(viewer, out / 'viewer.log')
        _run_timeline(node, procs, cfg, t0)
    except KeyboardInterrupt:
        print('\ndemo: interrupted, stopping the sites and the recorder', flush=True)
        status = 130
    except RuntimeError as exc:
        print(f'demo: error: {exc}', file=sys.stderr, flush=True)
        status = 1
    finally:
        _stop({'recorder': recorder})          # the sites are still publishing: nothing cut
        _stop(procs)
        _stop({'viewer': viewer})
        diagnostics = dict(node.diagnostics)
        node.destroy_node()
        rclpy.try_shutdown()
    try:
        report(session, out, diagnostics)
    except (FileNotFoundError, ValueError, IndexError) as exc:
        print(f'demo: nothing to summarise: {exc}', file=sys.stderr)
        status = status or 1
    return status


def _wait_for_sites(node, procs, timeout):
    print('  starting the local and remote controllers (MuJoCo arms, gravity compensation only)',
          flush=True)
    deadline = time.monotonic() + timeout
    while not (node.sites_up() and node.recorder_ready()):
        for s, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f'{s} exited with status {p.returncode}; see its log')
        if time.monotonic() > deadline:
            what = 'start publishing' if not node.sites_up() else 'be recorded'
            raise RuntimeError(f'the sites did not {what} within {timeout:.0f} s')
        rclpy.spin_once(node, timeout_sec=0.05)
    print('  both sites are up and publishing their poses, and recorded', flush=True)
    return node.get_clock().now().nanoseconds * 1e-9


def _print_viewer(viewer, log, timeout=10.0):
    """The viewer's address to open in Foxglove, or why it is not serving."""
    end = time.monotonic() + timeout
    while 'serving ws://' not in log.read_text() and viewer.poll() is None and time.monotonic() < end:
        time.sleep(0.1)
    text = log.read_text()
    if 'serving ws://' in text:
        url = text.split('serving ')[1].split()[0]
        print(f'  viewer: open {url} in Foxglove (Open connection, Foxglove WebSocket), layout '
              'config/foxglove_layout.json', flush=True)
    else:
        print(f'  viewer: not serving ({(text.strip().splitlines() or ["no output"])[-1]}); '
              f'see {log}', flush=True)


def _run_timeline(node, procs, cfg, t0):
    events = [(cfg.t_on, 'engaging the coupling (both ~/engage services)',
               lambda: node.set_engaged(True))]
    if cfg.human:
        events.append((cfg.human_t_on, f'the simulated human grasps the local stylus for '
                       f'{cfg.human_t_off - cfg.human_t_on:.0f} s',
                       lambda: (node.set_parameter('local', 'human_duration',
                                                   cfg.human_t_off - cfg.human_t_on),
                                node.set_parameter('local', 'human', True))))
    next_report = 5.0
    while True:
        t = node.get_clock().now().nanoseconds * 1e-9 - t0
        if t >= cfg.t_end:
            break
        while events and t >= events[0][0]:
            _, text, action = events.pop(0)
            print(f'  t = {t:5.2f} s  {text}', flush=True)
            action()
        if t >= next_report:
            print(f'  t = {t:5.2f} s  {_status_line(node)}', flush=True)
            next_report += 5.0
        for s, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f'the {s} controller exited with status {p.returncode}')
        rclpy.spin_once(node, timeout_sec=0.02)


def _status_line(node):
    parts = []
    if node.pose_error is not None:
        p = node.pose_error.pose.position
        parts.append(f'|p_l - p_r| = {np.linalg.norm([p.x, p.y, p.z]) * 1e3:7.2f} mm')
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
            print(f'demo: the {s} process did not stop on SIGINT; killing it', file=sys.stderr)
            p.kill()
            p.wait()


if __name__ == '__main__':
    raise SystemExit(main())
