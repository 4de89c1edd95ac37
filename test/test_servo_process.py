"""pd_teleop.servo_process: a site's servo loop in a process of its own (no executor)."""
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_runs_without_a_peer_and_reports_its_periods_on_sigint(tmp_path):
    stats = tmp_path / 'stats.json'
    env = dict(os.environ, ROS_DOMAIN_ID=str(200 + os.getpid() % 30))
    proc = subprocess.Popen([sys.executable, '-m', 'pd_teleop.servo_process', '--role', 'local',
                             '--warmup', '0.5', '--stats', str(stats)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end, line = time.monotonic() + 60, ''
        while 'running' not in line and time.monotonic() < end and proc.poll() is None:
            if select.select([proc.stdout], [], [], 0.5)[0]:
                line = proc.stdout.readline()
        assert 'running' in line, 'the servo loop did not start within 60 s'
        time.sleep(1.5)                       # past the 0.5 s warm-up: periods to report
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    st = json.loads(stats.read_text())
    assert st['periods'] > 100 and st['error'] is None
    assert st['coupled'] is False and st['peer_latency_n'] == 0     # nobody to couple to
    for key in ('p50_s', 'p99_s', 'max_s', 'missed', 'over_1_5ms', 'over_2ms'):
        assert key in st
