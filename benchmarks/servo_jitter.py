"""Servo loop period jitter at 1 kHz next to a plain rclpy timer, measured in the same run.

    .venv/bin/python benchmarks/servo_jitter.py [--seconds 20] [--priority 50]

Starts the two controllers (MuJoCo arms, coupled over DDS, as in the demo) and, in this
process, a plain rclpy node with a 1 kHz ``create_timer`` spun by a SingleThreadedExecutor,
which receives the two sites' 1 kHz poses (the load a node doing the servo work in the
executor would have). Prints p50 / p99 / max of the period for the plain timer and for each
controller's servo thread (its whole-run histogram, from /diagnostics), and the overruns.
``make bench`` (benchmarks/bench.py) measures the same and more, with the figures kept.
"""
import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pd_teleop.ros.qos import QOS_LATEST  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--priority', type=int, default=50, help='servo_priority of the controllers')
    args = ap.parse_args()
    domain = 100 + os.getpid() % 100
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(ROOT), env.get('PYTHONPATH')]))
    procs = [subprocess.Popen([sys.executable, '-m', 'pd_teleop.nodes.controller', '--ros-args',
                               '-r', f'__ns:=/{s}', '-p', f'servo_priority:={args.priority}'],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for s in ('local', 'remote')]
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node('plain_timer', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    diag, stamps, poses = {}, [], [0]
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diag.update(
        {st.hardware_id: {kv.key: kv.value for kv in st.values} for st in m.status}), 10)
    for s in ('local', 'remote'):
        node.create_subscription(PoseStamped, f'/{s}/pose',
                                 lambda m: poses.__setitem__(0, poses[0] + 1), QOS_LATEST)
    try:
        end = time.monotonic() + 60
        while len(diag) < 2 and time.monotonic() < end:       # both controllers up
            ex.spin_once(timeout_sec=0.05)
        node.create_timer(0.001, lambda: stamps.append(time.monotonic_ns()))
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            p.wait(10)
    per = np.diff(stamps) * 1e-6
    print(f'{args.seconds:.0f} s at 1 kHz on {os.cpu_count()} cores; controllers with '
          f'servo_priority={args.priority}')
    print(f"{'loop':<34}{'p50 [ms]':>10}{'p99 [ms]':>10}{'max [ms]':>10}{'rate [Hz]':>11}  overruns")
    print(f"{'plain rclpy timer (executor)':<34}{np.percentile(per, 50):>10.3f}"
          f"{np.percentile(per, 99):>10.3f}{per.max():>10.3f}{1e3 / per.mean():>11.1f}  "
          f"{int(np.sum(per > 2.0))} periods > 2 ms")
    for s in ('local', 'remote'):
        d = diag.get(s, {})
        print(f"{s + ' servo thread (' + d.get('scheduling', '?').split(' (')[0] + ')':<34}"
              f"{d.get('period_p50_ms', '?'):>10}{d.get('period_p99_ms', '?'):>10}"
              f"{d.get('period_max_ms', '?'):>10}{d.get('rate_hz', '?'):>11}  "
              f"{d.get('overruns', '?')} ({d.get('missed_deadlines', '?')} deadlines missed; "
              f"{d.get('periods_over_2ms', '?')} periods > 2 ms; "
              f"max of the last 1000 periods {d.get('period_max_last_1000_ms', '?')} ms; "
              f"peer pose age p99 {d.get('peer_latency_p99_ms', '?')} ms)")
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


if __name__ == '__main__':
    main()
