"""CI smoke of ``make bench``: every part runs briefly and bench.json has every key.

No thresholds: timing figures belong to the benchmark's output (docs/performance.md),
never to a test. Takes about a minute (node processes start and discover each other).
"""
import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

KEYS = ('step_us_median', 'step_us_p99', 'tick_us_median', 'tick_us_p99', 'alone_period_ms_p50',
        'alone_period_ms_p99', 'alone_period_ms_max', 'alone_over_2ms_per_min',
        'alone_missed_per_min', 'pair_period_ms_p99', 'pair_period_ms_max', 'pair_missed_per_min',
        'baseline_timer_period_ms_p99', 'baseline_roundtrip_ms_p99', 'cross_site_latency_ms_p50',
        'cross_site_latency_ms_p99', 'cross_site_latency_ms_max', 'topic_device_period_ms_p99',
        'hd_callback_period_ms_p99', 'lockstep_realtime_factor', 'recorder_msgs_per_s',
        'recorder_dropped', 'tick_physics_us_median', 'step_paced_us_median', 'alone_servo_cpu_share',
        'pair_servo_cpu_share', 'alone_spin_period_ms_p99', 'alone_spin_missed_per_min',
        'viewer_period_ms_p99', 'viewer_missed_per_min', 'viewer_client_tf_per_s')


@pytest.fixture(scope='module')
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp('bench')
    proc = subprocess.run(['make', '-s', 'bench-smoke', f'OUT={out}'], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((out / 'bench.json').read_text()), proc.stdout


def test_every_key_is_present_and_a_number(smoke):
    res, _ = smoke
    assert 'errors' not in res
    missing = [k for k in KEYS if k not in res]
    assert not missing
    for k in KEYS:
        assert isinstance(res[k], (int, float)), (k, res[k])
    assert res['recorder_messages'] > 0 and res['recorder_dropped'] <= res['recorder_messages']
    assert res['lockstep_realtime_factor'] > 0
    assert res['step_us_median'] > 0 and res['alone_period_ms_p50'] > 0


def test_machine_and_commit_are_recorded_and_the_table_printed(smoke):
    res, stdout = smoke
    m = res['machine']
    import os
    assert m['cores'] == os.cpu_count() and len(m['loadavg_before']) == 3 and m['commit']
    assert res['smoke'] is True
    assert 'Step cost' in stdout and 'Cross-site latency' in stdout


def test_a_full_run_writes_the_figures_into_the_pages_and_keeps_their_text(tmp_path):
    """The figures are the run's output, written between the markers of docs/performance.md
    and of the README; the hand-written text around them is kept as it is."""
    import sys
    sys.path.insert(0, str(ROOT / 'benchmarks'))
    import bench
    res = {k: 1.0 for k in KEYS}
    res.update(machine={'commit': 'abc', 'time': 't', 'cores': 2, 'loadavg_before': [0.1, 0.2, 0.3]},
               seconds={'alone': 60.0, 'pair': 60.0})
    doc, readme = tmp_path / 'performance.md', tmp_path / 'README.md'
    doc.write_text(f'# Page\nbefore\n{bench.PAGE_BEGIN}\nold figures\n{bench.BLOCK_END}\nafter\n')
    readme.write_text(f'intro\n{bench.README_BEGIN}\nold\n{bench.BLOCK_END}\nwhy, by hand\n')
    bench.write_pages(res, doc, readme)
    page, front = doc.read_text(), readme.read_text()
    assert page.startswith('# Page\nbefore\n') and page.endswith('\nafter\n')
    assert 'old figures' not in page and front.endswith('why, by hand\n') and 'old' not in front
    for _key, target, op, unit, _ in bench.TARGETS:
        assert f'target {op} {target:g} {unit}' in page
        assert f'{op} {target:g} {unit} |' in front
    assert 'load average before the run 0.10, 0.20, 0.30' in page
    # a part not run (the busy-wait run, --spin 0 by default) has no section, the others do
    assert '150 µs before each deadline' in page
    without = {k: v for k, v in res.items() if not k.startswith('alone_spin_')}
    page = bench.page_block(without)
    assert '150 µs before each deadline' not in page and '### One site alone' in page
