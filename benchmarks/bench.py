"""``make bench``: the servo loop's cost and steadiness, against baselines, in one run.

    .venv/bin/python benchmarks/bench.py [--smoke] [--out DIR] [--doc docs/performance.md]

Parts, in this order (every figure of a part comes from the same run):

step      ``SiteController.sense`` + ``act`` (kinematics, filter, law, limits) on a smooth
          trajectory, median/p99 [µs]; beside it the reference law (the readable functions
          ``pose_jacobian``, ``pose_error``, ``coupling_torques``, ``limit_torques``) and the
          step as it was before it was made fast (``BASELINE_COMMIT``, from git). tick: the
          controller's servo tick with the MuJoCo device (``SiteCore`` read + step +
          PoseStamped publish), without and with the simulator's physics (``sync``).
alone     one controller (``config/local.yaml``, MuJoCo, its servo side in a process of its
          own: ``servo_process``, the default) pinned to core 0, its peer replayed at 1 kHz
          by ``peer_replay.py`` pinned to core 1; period figures from its ``/diagnostics``.
thread    the same, the servo loop in a thread beside the executor (``servo_process:=false``,
          the design before); spin: that with ``servo_spin_us:=150.0``.
pair      both controllers and the recorder, as in the demo; in this process, in the same
          run, a plain rclpy 1 kHz timer (SingleThreadedExecutor) that also sends a
          PoseStamped to ``echo.py`` and back (the round-trip baseline) and receives both
          sites' 1 kHz poses (the publication -> reception latency in a third process).
          Cross-site latency: each controller's peer pose stamp (the publisher's clock at
          sensing) to the servo sample that takes it (``peer_latency_*`` in /diagnostics).
          Recorder: messages written per second and messages lost (transport gaps plus
          received-but-not-written), from the MCAP's counts. pair_thread: the same with
          ``servo_process:=false``.
topic     ``device:=topic``: a ``sim_device`` node and the controller in two processes.
hd        the HD servo callback on the libHD.so test double (``hd_callback_jitter.py``).
lockstep  ``pd_teleop.experiment`` (two sites, lock step): simulated seconds per wall second.

Writes ``bench.json`` (to --out), appends it to ``benchmarks/history.jsonl`` and writes the
Markdown page ``docs/performance.md`` (not with --smoke, which runs every part briefly and
writes bench.json only). Timing depends on what else runs on the machine: the load average
before the run is recorded with the figures.
"""
import argparse
import gc
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'benchmarks'))

PERIOD_MS = 1.0
#: the code base before the servo step was made fast (the issue's starting point): its
#: step is measured beside today's in the same run, from git (n/a without the history)
BASELINE_COMMIT = 'dbd7f18'
BASELINE_MODULES = ('control', 'kinematics', 'filter', 'quaternion', 'defaults')

#: (key, target, comparison, unit, what) of the issue's targets, for the table and the page
TARGETS = (
    ('step_us_median', 20.0, '<=', 'µs', 'step median'),
    ('step_us_p99', 50.0, '<=', 'µs', 'step p99'),
    ('alone_period_ms_p99', 1.05, '<=', 'ms', 'one site alone: period p99'),
    ('alone_period_ms_max', 2.0, '<', 'ms', 'one site alone: period max'),
    ('alone_missed_per_min', 1.0, '<=', '/min', 'one site alone: missed deadlines'),
    ('pair_period_ms_p99', 1.1, '<=', 'ms', 'both sites + recorder: period p99'),
    ('pair_missed_per_min', 10.0, '<=', '/min', 'both sites + recorder: missed deadlines'),
    ('cross_site_latency_ms_p99', 1.0, '<=', 'ms', 'cross-site latency p99 (one way)'),
    ('lockstep_realtime_factor', 20.0, '>=', '×', 'lockstep experiment speed'),
)


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float('nan')


# --- in-process parts ----------------------------------------------------------------------------
def trajectory(n, dt=1e-3):
    """Joint positions (n, 6) [rad]: 0.2 rad, 0.4 Hz motions about the local start pose."""
    from pd_teleop_sim.models import Q0
    t = np.arange(n)[:, None] * dt
    return np.asarray(Q0['local']) + 0.2 * np.sin(2 * np.pi * 0.4 * t + np.arange(6))


def baseline_package(tmp):
    """The step's modules at ``BASELINE_COMMIT`` as the package ``pd_teleop_baseline``."""
    import importlib
    pkg = Path(tmp) / 'pd_teleop_baseline'
    pkg.mkdir()
    (pkg / '__init__.py').write_text('')
    for name in BASELINE_MODULES:
        src = subprocess.run(['git', 'show', f'{BASELINE_COMMIT}:pd_teleop/{name}.py'], cwd=ROOT,
                             capture_output=True, text=True, timeout=30)
        if src.returncode != 0:
            return None
        (pkg / f'{name}.py').write_text(src.stdout)
    sys.path.insert(0, str(tmp))
    try:
        importlib.import_module('pd_teleop_baseline.kinematics')
        return importlib.import_module('pd_teleop_baseline.control')
    finally:
        sys.path.remove(str(tmp))


def bench_step(n):
    """sense + act of SiteController, and the reference law, per sample [µs]."""
    from pd_teleop import quaternion as quat
    from pd_teleop.control import SiteController, coupling_torques, limit_torques
    from pd_teleop.filter import VelocityFilter
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.resources import data_path
    from pd_teleop.servo import prepare_interpreter
    kin = ArmKinematics(data_path('urdf', 'phantom_premium_1_5.urdf'))
    qs = trajectory(n)
    peers = [kin.pose(q) for q in np.roll(qs, 20, axis=0)]      # the peer 20 ms behind
    ctrl = SiteController(kin, 'local', 17.0, 1.5, 1000.0, 1e-3, kin.effort_limit)
    f = VelocityFilter(1000.0, 1e-3)
    prev = [None, None]

    def reference(q, p_peer, xi_peer):
        p, xi, J = kin.pose_jacobian(q)
        xi = xi if prev[0] is None else quat.continuous(xi, prev[0])
        y_dot = f.update(np.concatenate((p, xi)))
        xi_peer = quat.continuous(quat.check_unit(xi_peer), xi if prev[1] is None else prev[1])
        prev[:] = xi, xi_peer
        e = quat.pose_error(p, xi, np.asarray(p_peer, dtype=float), xi_peer)
        return limit_torques(coupling_torques(J, e, y_dot, xi, 17.0, 1.5), kin.gravity(q),
                             kin.effort_limit)
    with tempfile.TemporaryDirectory() as tmp:
        old = baseline_package(tmp)
        old_ctrl = None
        if old is not None:
            old_kin = sys.modules['pd_teleop_baseline.kinematics'].ArmKinematics(
                data_path('urdf', 'phantom_premium_1_5.urdf'))
            old_ctrl = old.SiteController(old_kin, 'local', 17.0, 1.5, 1000.0, 1e-3, kin.effort_limit)
    prepare_interpreter()
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    fast, ref, fast_cpu, ref_cpu = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    before = np.full(n, np.nan)
    saturated = 0
    for i in range(n):                       # the three, interleaved: the same conditions
        if old_ctrl is not None:
            t0 = clock()
            old_ctrl.sense(qs[i])
            old_ctrl.act(*peers[i], 1.0)
            before[i] = clock() - t0
        p_peer, xi_peer = peers[i]
        c0, t0 = cpu(), clock()
        ctrl.sense(qs[i])
        res = ctrl.act(p_peer, xi_peer, 1.0)
        t1, c1 = clock(), cpu()
        reference(qs[i], p_peer, xi_peer)
        t2, c2 = clock(), cpu()
        fast[i], ref[i], fast_cpu[i], ref_cpu[i] = t1 - t0, t2 - t1, c1 - c0, c2 - c1
        saturated += res.alpha < 1.0
    paced = np.empty(min(n // 4, 3000))           # as the servo thread: one sample per 1 ms sleep
    deadline = time.monotonic_ns()
    for i in range(paced.size):
        deadline += 1_000_000
        wait = deadline - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait * 1e-9)
        t0 = clock()
        ctrl.sense(qs[i])
        ctrl.act(*peers[i], 1.0)
        paced[i] = clock() - t0
    skip = min(200, n // 10)                 # the first samples (caches, allocator)
    paced = paced[min(200, paced.size // 10):] * 1e-3
    fast, ref = fast[skip:] * 1e-3, ref[skip:] * 1e-3
    fast_cpu, ref_cpu = fast_cpu[skip:] * 1e-3, ref_cpu[skip:] * 1e-3
    before = before[skip:] * 1e-3
    return {'step_us_median': pct(fast, 50), 'step_us_p99': pct(fast, 99),
            'step_cpu_us_median': pct(fast_cpu, 50), 'step_cpu_us_p99': pct(fast_cpu, 99),
            'step_paced_us_median': pct(paced, 50), 'step_paced_us_p99': pct(paced, 99),
            'reference_step_cpu_us_median': pct(ref_cpu, 50),
            'before_step_us_median': pct(before, 50), 'before_step_us_p99': pct(before, 99),
            'step_period_share': pct(fast, 50) * 1e-3 / PERIOD_MS,
            'reference_step_us_median': pct(ref, 50), 'reference_step_us_p99': pct(ref, 99),
            'step_samples': int(fast.size), 'step_saturated_fraction': saturated / n}


def bench_tick(n, domain):
    """The controller's own servo tick, ``SiteServo._tick`` [µs], hot and paced.

    The node is built in this process with its servo thread stopped, and its tick is called
    here (as ``test/test_controller_node.py`` does): drain, sense, the pose published, the
    peer's taken (a second node of this process publishes one each sample), act, the state
    messages, then ``device.sync`` (the physics, ``MujocoArm.step``, timed apart). Hot: ticks
    back to back. Paced: at 1 kHz, sleeping to each deadline as the servo thread does; that
    is what the live loop pays (a core that slept runs the same tick slower: caches, the
    hypervisor).
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.parameter import Parameter
    from pd_teleop.defaults import URDF
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.nodes.controller import Controller
    from pd_teleop.resources import data_path
    from pd_teleop.ros.conversions import PoseCdr
    from pd_teleop.ros.qos import QOS_LATEST
    from pd_teleop_sim.models import Q0
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Controller(namespace='/local', context=ctx,
                      parameter_overrides=[Parameter('servo_priority', value=0),
                                           Parameter('servo_process', value=False)])
    try:
        node.site.servo.stop()
        peer = rclpy.create_node('peer_replay', namespace='/remote', context=ctx)
        pub = peer.create_publisher(PoseStamped, '/remote/pose', QOS_LATEST)
        cdr = PoseCdr('world')
        p_peer, xi_peer = ArmKinematics(data_path('urdf', URDF['remote'])).pose(Q0['remote'])
        clock = time.perf_counter_ns
        dev, physics = node.site.device, [0]
        real_step = dev.sim.step

        def timed_step(dt):
            t0 = clock()
            real_step(dt)
            physics[0] = clock() - t0
        dev.sim.step = timed_step

        def run(count, paced):
            """(tick, physics) [µs] per sample, the physics stepped in the tick as in the
            nodes (tick - physics is the Python part); paced: one sample per 1 ms sleep."""
            tick, phys = np.empty(count), np.empty(count)
            deadline = time.monotonic_ns()
            for i in range(count):
                pub.publish(cdr.pack(p_peer, xi_peer, time.time_ns()))
                deadline += 1_000_000
                if paced:
                    wait = deadline - time.monotonic_ns()
                    if wait > 0:
                        time.sleep(wait * 1e-9)
                t0 = clock()
                node.site._tick(i, time.monotonic_ns())
                tick[i], phys[i] = clock() - t0, physics[0]
            skip = min(200, count // 10)
            return tick[skip:] * 1e-3, phys[skip:] * 1e-3
        run(min(n, 1000), False)                              # couple (engage ramp) and warm up
        coupled = bool(node.site.core.coupled)
        hot, hot_phys = run(n, False)
        paced, paced_phys = run(n, True)
        return {'tick_us_median': pct(paced - paced_phys, 50),
                'tick_us_p99': pct(paced - paced_phys, 99),
                'tick_period_share': pct(paced - paced_phys, 50) * 1e-3 / PERIOD_MS,
                'tick_with_physics_us_median': pct(paced, 50),
                'tick_with_physics_us_p99': pct(paced, 99),
                'tick_physics_us_median': pct(paced_phys, 50),
                'tick_hot_us_median': pct(hot - hot_phys, 50),
                'tick_hot_with_physics_us_median': pct(hot, 50),
                'tick_hot_physics_us_median': pct(hot_phys, 50),
                'tick_coupled': coupled}
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def bench_hd(seconds):
    """HD servo callback on the libHD.so double, nothing else running in the interpreter."""
    import ctypes

    from hd_callback_jitter import build, measure
    from pd_teleop.devices import hd_api as hd
    path = build()
    hd.load(str(path)).hdDoubleMaxPeriod.restype = ctypes.c_double
    p50, p99, mx, long, cmax = measure(path, seconds, 'idle', 1e-4)
    return {'hd_callback_period_ms_p50': p50 * 1e3, 'hd_callback_period_ms_p99': p99 * 1e3,
            'hd_callback_period_ms_max': mx * 1e3, 'hd_callback_over_2ms': long,
            'hd_scheduler_max_ms': cmax * 1e3}


def bench_lockstep(t_end):
    """The experiment's lock-step loop (two sites, MuJoCo, human): simulated s per wall s."""
    from pd_teleop.experiment import ExperimentConfig, run
    cfg = ExperimentConfig(t_end=t_end, t_on=0.2 * t_end, human_t_on=0.3 * t_end,
                           human_t_off=0.9 * t_end)
    rec = run(cfg)
    # the physics alone: both arms' MuJoCo steps per servo sample, nothing else
    from pd_teleop_sim.arm import MujocoArm
    from pd_teleop.defaults import SCENE
    arms = [MujocoArm(SCENE[r], timestep=cfg.physics_dt) for r in ('local', 'remote')]
    n = int(round(min(t_end, 2.0) / cfg.dt))
    t0 = time.perf_counter()
    for _ in range(n):
        for arm in arms:
            arm.step(cfg.dt)
    physics = (time.perf_counter() - t0) / n
    return {'lockstep_realtime_factor': t_end / rec['wall_seconds'],
            'lockstep_sim_seconds': t_end,
            'lockstep_physics_us_per_sample': physics * 1e6,
            'lockstep_physics_only_factor': cfg.dt / physics}


# --- process parts -------------------------------------------------------------------------------
class Processes:
    """Child processes on a private ROS domain, logs in ``log_dir``; stopped with SIGINT."""

    def __init__(self, domain, log_dir):
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
        self.env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(ROOT), self.env.get('PYTHONPATH')]))
        self.log_dir = Path(log_dir)
        self.procs = []

    def start(self, name, argv, cpu=None):
        def pin():
            if cpu is not None and hasattr(os, 'sched_setaffinity') and cpu < os.cpu_count():
                os.sched_setaffinity(0, {cpu})
        log = open(self.log_dir / f'{name}.log', 'w')
        proc = subprocess.Popen([sys.executable, *argv], env=self.env, cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT, preexec_fn=pin)
        self.procs.append((name, proc))
        return proc

    def controller(self, role, *params, cpu=None, name=None):
        args = ['-m', 'pd_teleop.nodes.controller', '--ros-args', '-r', f'__ns:=/{role}',
                '--params-file', str(ROOT / 'config' / f'{role}.yaml')]
        for p in params:
            args += ['-p', p]
        return self.start(name or role, args, cpu)

    def stop(self, proc, timeout=15.0):
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def stop_all(self):
        for _, proc in reversed(self.procs):
            self.stop(proc)

    def check_alive(self):
        for name, proc in self.procs:
            if proc.poll() is not None:
                log = (self.log_dir / f'{name}.log').read_text()[-2000:]
                raise RuntimeError(f'{name} exited with {proc.returncode}:\n{log}')


class Watcher:
    """This process's rclpy node: /diagnostics of the controllers, optional baselines."""

    def __init__(self, domain, baselines=False):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from pd_teleop.ros.qos import QOS_LATEST
        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('bench', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.diag, self.history = {}, []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.timer_ns, self.rtt_ns, self.pose_latency_ns = [], [], []
        self.baselines = baselines
        if baselines:
            self._msg = PoseStamped()
            self.ping = self.node.create_publisher(PoseStamped, '/bench/ping', QOS_LATEST)
            self.node.create_subscription(PoseStamped, '/bench/pong', self._on_pong, QOS_LATEST)
            for s in ('local', 'remote'):
                self.node.create_subscription(PoseStamped, f'/{s}/pose', self._on_pose, QOS_LATEST)
            self._timer = None

    def _on_diag(self, msg):
        for st in msg.status:
            from pd_teleop.defaults import DRIVER_STATUS_PREFIX
            if st.name.startswith(DRIVER_STATUS_PREFIX):   # a driver node's (sim_device)
                continue
            d = {kv.key: kv.value for kv in st.values}
            d['_time'] = time.monotonic()
            self.diag[st.hardware_id] = d
            self.history.append((st.hardware_id, d))

    def _on_pose(self, msg):
        self.pose_latency_ns.append(time.time_ns() - (msg.header.stamp.sec * 1_000_000_000
                                                      + msg.header.stamp.nanosec))

    def _on_pong(self, msg):
        self.rtt_ns.append(time.monotonic_ns() - (msg.header.stamp.sec * 1_000_000_000
                                                  + msg.header.stamp.nanosec))

    def _on_timer(self):
        now = time.monotonic_ns()
        self.timer_ns.append(now)
        self._msg.header.stamp.sec, self._msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        self.ping.publish(self._msg)

    def start_baselines(self):
        self.timer_ns.clear(), self.rtt_ns.clear(), self.pose_latency_ns.clear()
        self._timer = self.node.create_timer(1e-3, self._on_timer)

    def stop_baselines(self):
        if self._timer is not None:
            self.node.destroy_timer(self._timer)
            self._timer = None

    def spin_until(self, predicate, timeout, what, procs):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.02)
            procs.check_alive()
            if predicate():
                return
        raise RuntimeError(f'timed out after {timeout:.0f} s waiting for {what}')

    def spin_for(self, seconds, procs):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)
        procs.check_alive()

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


def coupled(watcher, roles, since=0.0):
    """Every role's diagnostics, newer than ``since``, say coupled with a period count."""
    return all(watcher.diag.get(r, {}).get('coupled') == 'True'
               and watcher.diag[r]['_time'] > since for r in roles)


def fields(d):
    """The numeric diagnostics values of one report (text values, e.g. the mode, left out)."""
    out = {}
    for k, v in d.items():
        if k.startswith('_'):
            continue
        try:
            out[k] = float(v)
        except ValueError:
            pass
    return out


def window(watcher, role, t0, t1):
    """Period figures of ``role`` between two diagnostics snapshots (times t0 < t1).

    Counts (periods, missed deadlines, periods > 1.5 / 2 ms) are the differences of the
    whole-run counters, so start-up is excluded; the max is the largest max of the last 1000
    periods over the window (each 1 s report covers the second before it); p50/p99 are
    the controller's whole-run histogram (start-up included, a few % of the periods).
    """
    rows = [fields(d) for r, d in watcher.history if r == role and t0 <= d['_time'] <= t1]
    if len(rows) < 2:
        raise RuntimeError(f'{role}: fewer than two diagnostics in the measurement window')
    a, b = rows[0], rows[-1]
    periods = b['periods'] - a['periods']
    minutes = periods * PERIOD_MS / 60e3
    return {'periods': int(periods), 'rate_hz': b['rate_hz'],
            'period_ms_p50': b['period_p50_ms'], 'period_ms_p99': b['period_p99_ms'],
            'period_ms_max': max(r['period_max_last_1000_ms'] for r in rows[1:]),
            'over_1_5ms_per_min': (b['periods_over_1_5ms'] - a['periods_over_1_5ms']) / minutes,
            'over_2ms_per_min': (b['periods_over_2ms'] - a['periods_over_2ms']) / minutes,
            'missed_per_min': (b['missed_deadlines'] - a['missed_deadlines']) / minutes,
            'overruns_per_min': (b['overruns'] - a['overruns']) / minutes,
            'peer_latency_ms_p50': b['peer_latency_p50_ms'],
            'peer_latency_ms_p99': b['peer_latency_p99_ms'],
            # the max over the window, as the period's (the whole run's includes start-up)
            'peer_latency_ms_max': max((r['peer_latency_max_last_s_ms'] for r in rows[1:]
                                        if 'peer_latency_max_last_s_ms' in r), default=float('nan')),
            'peer_latency_ms_max_run': b['peer_latency_max_ms'],
            'servo_cpu_share': float(np.nanmean([r.get('servo_cpu_share', np.nan) for r in rows[1:]]))}


def measure_sites(watcher, procs, roles, seconds, startup=90.0):
    watcher.spin_until(lambda: coupled(watcher, roles), startup, f'{"+".join(roles)} coupled', procs)
    t0 = time.monotonic()
    watcher.spin_until(lambda: coupled(watcher, roles, since=t0), 20.0, 'a fresh report', procs)
    t0 = time.monotonic()
    watcher.spin_for(seconds, procs)
    watcher.spin_until(lambda: all(watcher.diag[r]['_time'] > t0 + seconds for r in roles),
                       20.0, 'the last report', procs)
    return {r: window(watcher, r, t0 - 1.5, time.monotonic()) for r in roles}


def bench_alone(domain, seconds, log_dir, device_topic=False, params=()):
    procs = Processes(domain, log_dir)
    watcher = Watcher(domain)
    try:
        if device_topic:
            procs.start('sim_device', ['-m', 'pd_teleop.nodes.sim_device', '--ros-args',
                                       '-r', '__ns:=/local', '-p', 'role:=local'], cpu=1)
        procs.controller('local', *(['device:=topic'] if device_topic else []), *params, cpu=0)
        procs.start('peer', [str(ROOT / 'benchmarks' / 'peer_replay.py'), '--role', 'remote'], cpu=1)
        return measure_sites(watcher, procs, ('local',), seconds)['local']
    finally:
        procs.stop_all()
        watcher.close()


def recorder_counts(path):
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        counts = next((m.metadata for m in reader.iter_metadata() if m.name == 'pd_teleop.counts'), None)
    if counts is None:
        raise RuntimeError(f'{path}: no pd_teleop.counts metadata (recorder did not close)')
    received = json.loads(counts['received'])
    written = json.loads(counts['written'])
    gaps = json.loads(counts['gaps'])
    seconds = (stats.message_end_time - stats.message_start_time) * 1e-9
    lost = sum(gaps.values()) + sum(received[t] - written.get(t, 0) for t in received)
    return {'recorder_msgs_per_s': stats.message_count / seconds if seconds > 0 else float('nan'),
            'recorder_messages': int(stats.message_count), 'recorder_dropped': int(lost)}


def bench_pair(domain, seconds, log_dir, params=()):
    procs = Processes(domain, log_dir)
    watcher = Watcher(domain, baselines=True)
    session = Path(log_dir) / 'session.mcap'
    try:
        recorder = procs.start('recorder', ['-m', 'pd_teleop.nodes.recorder', '-o', str(session)])
        procs.start('echo', [str(ROOT / 'benchmarks' / 'echo.py')])
        for role in ('local', 'remote'):
            procs.controller(role, *params)
        watcher.spin_until(lambda: coupled(watcher, ('local', 'remote')), 90.0, 'both sites', procs)
        watcher.start_baselines()
        sites = measure_sites(watcher, procs, ('local', 'remote'), seconds)
        watcher.stop_baselines()
        procs.stop(recorder)                   # while the sites still publish
        rec = recorder_counts(session)
    finally:
        procs.stop_all()
        watcher.close()
    timer = np.diff(watcher.timer_ns) * 1e-6
    rtt = np.array(watcher.rtt_ns) * 1e-6
    proxy = np.array(watcher.pose_latency_ns) * 1e-6
    worst = lambda key, f=max: f(sites[r][key] for r in sites)  # noqa: E731
    out = {'pair_period_ms_p50': worst('period_ms_p50'), 'pair_period_ms_p99': worst('period_ms_p99'),
           'pair_period_ms_max': worst('period_ms_max'),
           'pair_over_2ms_per_min': worst('over_2ms_per_min'),
           'pair_missed_per_min': worst('missed_per_min'),
           'pair_servo_cpu_share': worst('servo_cpu_share'),
           'baseline_timer_period_ms_p50': pct(timer, 50),
           'baseline_timer_period_ms_p99': pct(timer, 99),
           'baseline_timer_period_ms_max': float(timer.max()) if timer.size else float('nan'),
           'baseline_timer_rate_hz': 1e3 / timer.mean() if timer.size else float('nan'),
           'baseline_roundtrip_ms_p50': pct(rtt, 50), 'baseline_roundtrip_ms_p99': pct(rtt, 99),
           'baseline_roundtrip_replies': int(rtt.size),
           'cross_site_latency_ms_p50': worst('peer_latency_ms_p50'),
           'cross_site_latency_ms_p99': worst('peer_latency_ms_p99'),
           'cross_site_latency_ms_max': worst('peer_latency_ms_max'),
           'cross_site_latency_ms_max_run': worst('peer_latency_ms_max_run'),
           'pose_reception_latency_ms_p50': pct(proxy, 50),
           'pose_reception_latency_ms_p99': pct(proxy, 99),
           'pose_reception_latency_ms_max': float(proxy.max()) if proxy.size else float('nan')}
    out.update(rec)
    out['pair_sites'] = sites
    return out


# --- report --------------------------------------------------------------------------------------
def machine():
    def git(*args):
        try:
            return subprocess.run(['git', *args], cwd=ROOT, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ''
    commit = git('rev-parse', 'HEAD') or 'unknown'
    if git('status', '--porcelain', '--untracked-files=no'):
        commit += '+dirty'
    return {'cores': os.cpu_count(), 'loadavg_before': list(os.getloadavg()),
            'commit': commit, 'python': sys.version.split()[0],
            'time': time.strftime('%Y-%m-%dT%H:%M:%S%z')}


ROWS = (  # (section, label, key, unit)
    ('step', 'SiteController sense+act, median', 'step_us_median', 'µs'),
    ('step', 'SiteController sense+act, p99', 'step_us_p99', 'µs'),
    ('step', 'share of the 1 ms period (median)', 'step_period_share', '%'),
    ('step', 'sense+act thread CPU time, median (load-independent)', 'step_cpu_us_median', 'µs'),
    ('step', 'sense+act thread CPU time, p99', 'step_cpu_us_p99', 'µs'),
    ('step', 'reference law, thread CPU time median', 'reference_step_cpu_us_median', 'µs'),
    ('step', f'before (the step at {BASELINE_COMMIT}), median', 'before_step_us_median', 'µs'),
    ('step', f'before (the step at {BASELINE_COMMIT}), p99', 'before_step_us_p99', 'µs'),
    ('step', 'reference law (readable functions), median', 'reference_step_us_median', 'µs'),
    ('step', 'reference law (readable functions), p99', 'reference_step_us_p99', 'µs'),
    ('step', 'servo step, paced at 1 kHz (sleeping between samples), median', 'step_paced_us_median', 'µs'),
    ('tick', 'SiteServo._tick without the physics, paced at 1 kHz, median', 'tick_us_median', 'µs'),
    ('tick', 'SiteServo._tick without the physics, paced, p99', 'tick_us_p99', 'µs'),
    ('tick', "the sample's MuJoCo physics (device.sync, 20 steps), paced, median", 'tick_physics_us_median',
     'µs'),
    ('tick', 'SiteServo._tick with the physics, paced, median', 'tick_with_physics_us_median', 'µs'),
    ('tick', 'SiteServo._tick with the physics, paced, p99', 'tick_with_physics_us_p99', 'µs'),
    ('tick', 'hot (back to back): the tick without the physics, median', 'tick_hot_us_median', 'µs'),
    ('tick', 'hot: the physics, median', 'tick_hot_physics_us_median', 'µs'),
    ('tick', 'hot: the tick with the physics, median', 'tick_hot_with_physics_us_median', 'µs'),
    ('alone', 'rate', 'alone_rate_hz', 'Hz'),
    ('alone', 'period p50', 'alone_period_ms_p50', 'ms'),
    ('alone', 'period p99', 'alone_period_ms_p99', 'ms'),
    ('alone', 'period max (window)', 'alone_period_ms_max', 'ms'),
    ('alone', 'periods > 1.5 ms', 'alone_over_1_5ms_per_min', '/min'),
    ('alone', 'periods > 2 ms', 'alone_over_2ms_per_min', '/min'),
    ('alone', 'missed deadlines', 'alone_missed_per_min', '/min'),
    ('alone', "servo thread's CPU time per wall time", 'alone_servo_cpu_share', '%'),
    ('spin', 'period p99', 'alone_spin_period_ms_p99', 'ms'),
    ('spin', 'period max', 'alone_spin_period_ms_max', 'ms'),
    ('spin', 'periods > 2 ms', 'alone_spin_over_2ms_per_min', '/min'),
    ('spin', 'missed deadlines', 'alone_spin_missed_per_min', '/min'),
    ('spin', "servo thread's CPU time per wall time", 'alone_spin_servo_cpu_share', '%'),
    ('thread', 'period p99', 'alone_thread_period_ms_p99', 'ms'),
    ('thread', 'period max', 'alone_thread_period_ms_max', 'ms'),
    ('thread', 'periods > 2 ms', 'alone_thread_over_2ms_per_min', '/min'),
    ('thread', 'missed deadlines', 'alone_thread_missed_per_min', '/min'),
    ('thread', "servo thread's CPU time per wall time", 'alone_thread_servo_cpu_share', '%'),
    ('thread', 'peer pose stamp -> used by the servo, p99', 'alone_thread_peer_latency_ms_p99', 'ms'),
    ('pair', 'servo period p50 (worse site)', 'pair_period_ms_p50', 'ms'),
    ('pair', 'servo period p99 (worse site)', 'pair_period_ms_p99', 'ms'),
    ('pair', 'servo period max (worse site, window)', 'pair_period_ms_max', 'ms'),
    ('pair', 'periods > 2 ms (worse site)', 'pair_over_2ms_per_min', '/min'),
    ('pair', 'missed deadlines (worse site)', 'pair_missed_per_min', '/min'),
    ('pair', "servo thread's CPU time per wall time (busier site)", 'pair_servo_cpu_share', '%'),
    ('pair', 'plain rclpy 1 kHz timer: period p99', 'baseline_timer_period_ms_p99', 'ms'),
    ('pair', 'plain rclpy 1 kHz timer: rate', 'baseline_timer_rate_hz', 'Hz'),
    ('pair', 'plain rclpy PoseStamped round trip p50', 'baseline_roundtrip_ms_p50', 'ms'),
    ('pair', 'plain rclpy PoseStamped round trip p99', 'baseline_roundtrip_ms_p99', 'ms'),
    ('pair_thread', 'servo period p99 (worse site)', 'pair_thread_period_ms_p99', 'ms'),
    ('pair_thread', 'servo period max (worse site, window)', 'pair_thread_period_ms_max', 'ms'),
    ('pair_thread', 'periods > 2 ms (worse site)', 'pair_thread_over_2ms_per_min', '/min'),
    ('pair_thread', 'missed deadlines (worse site)', 'pair_thread_missed_per_min', '/min'),
    ('pair_thread', "servo thread's CPU time per wall time (busier site)",
     'pair_thread_servo_cpu_share', '%'),
    ('pair_thread', 'cross-site latency p99', 'pair_thread_cross_site_latency_ms_p99', 'ms'),
    ('pair_thread', 'cross-site latency max (window)', 'pair_thread_cross_site_latency_ms_max', 'ms'),
    ('pair_thread', 'plain rclpy 1 kHz timer: period p99', 'pair_thread_baseline_timer_period_ms_p99',
     'ms'),
    ('pair_thread', 'recorder: messages lost', 'pair_thread_recorder_dropped', ''),
    ('latency', 'peer pose stamp -> used by the servo, p50', 'cross_site_latency_ms_p50', 'ms'),
    ('latency', 'peer pose stamp -> used by the servo, p99', 'cross_site_latency_ms_p99', 'ms'),
    ('latency', 'peer pose stamp -> used by the servo, max', 'cross_site_latency_ms_max', 'ms'),
    ('latency', 'the same, max since the controllers started (start-up included)',
     'cross_site_latency_ms_max_run', 'ms'),
    ('latency', 'pose stamp -> received by a third process, p99', 'pose_reception_latency_ms_p99', 'ms'),
    ('topic', 'device:=topic: controller period p99', 'topic_device_period_ms_p99', 'ms'),
    ('topic', 'device:=topic: missed deadlines', 'topic_device_missed_per_min', '/min'),
    ('hd', 'HD callback (libHD double): period p99', 'hd_callback_period_ms_p99', 'ms'),
    ('hd', 'HD callback: period max', 'hd_callback_period_ms_max', 'ms'),
    ('lockstep', 'experiment: simulated s per wall s', 'lockstep_realtime_factor', '×'),
    ('lockstep', 'both arms\' MuJoCo physics alone, per sample', 'lockstep_physics_us_per_sample', 'µs'),
    ('lockstep', 'the physics alone: simulated s per wall s', 'lockstep_physics_only_factor', '×'),
    ('recorder', 'recorder: messages written per second', 'recorder_msgs_per_s', '1/s'),
    ('recorder', 'recorder: messages lost', 'recorder_dropped', ''),
)
SECTIONS = {'step': 'Step cost (in-process)',
            'tick': "The controller's servo tick (in-process, the node's own SiteServo._tick)",
            'alone': 'One site alone (peer replayed on the other core; the servo side in a process '
                     'of its own, the default)',
            'spin': 'One site alone, thread design, the last 150 µs before each deadline waited busy '
                    '(servo_process:=false servo_spin_us:=150.0)',
            'thread': 'One site alone, its servo loop in a thread beside the executor (servo_process:=false)',
            'pair': 'Both sites and the recorder (as the demo, the default design), baselines in the same run',
            'pair_thread': 'Both sites and the recorder, each servo loop in a thread beside its '
                           'executor (servo_process:=false), in the same run',
            'latency': 'Cross-site latency (same clock, loopback)', 'topic': 'device:=topic',
            'hd': 'HD servo callback', 'lockstep': 'Lock-step experiment', 'recorder': 'Recorder'}


def fmt(key, value):
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return 'n/a'
    if key.endswith('share'):
        return f'{value * 100:.1f}'
    if isinstance(value, int) or key.endswith('recorder_dropped'):
        return f'{int(value)}'
    return f'{value:.3f}' if abs(value) < 10 else f'{value:.1f}'


def verdict(key, value):
    for k, target, op, unit, _ in TARGETS:
        if k == key:
            if value is None or not np.isfinite(value):
                return 'n/a'
            ok = {'<=': value <= target, '<': value < target, '>=': value >= target}[op]
            return f"{'met' if ok else 'not met'} (target {op} {target:g} {unit})"
    return ''


def sections_run(res):
    """The sections with at least one figure in ``res`` (a part not run, e.g. ``--spin 0``,
    has none: its section is left out)."""
    return [sec for sec in SECTIONS if any(s == sec and key in res for s, _, key, _ in ROWS)]


def table(res):
    lines = []
    for sec in sections_run(res):
        lines.append(f'\n{SECTIONS[sec]}')
        for s, label, key, unit in ROWS:
            if s == sec:
                lines.append(f'  {label:<48}{fmt(key, res.get(key)):>10} {unit:<5} {verdict(key, res.get(key))}')
    return '\n'.join(lines)


def markdown(res):
    m = res['machine']
    out = ['<!-- Written by `make bench` (benchmarks/bench.py); edit the text there. -->',
           '# Performance', '',
           f"Measured by `make bench` at commit `{m['commit'][:12]}` on {m['time']}: "
           f"{m['cores']} cores, load average before the run "
           f"{', '.join(f'{x:.2f}' for x in m['loadavg_before'])} (1, 5, 15 min); "
           f"{res['seconds']['alone']:.0f} s alone, {res['seconds']['pair']:.0f} s for the pair. "
           'Every figure below comes from that one run; `benchmarks/history.jsonl` keeps every '
           'run. Timing figures depend on what else the machine runs: compare runs by their '
           'load average.', '']
    for sec in sections_run(res):
        out += [f'## {SECTIONS[sec]}', '', '| figure | value | unit | target |', '|---|---:|---|---|']
        for s, label, key, unit in ROWS:
            if s == sec:
                out.append(f'| {label} | {fmt(key, res.get(key))} | {unit} | {verdict(key, res.get(key))} |')
        out.append('')
    out += [NOTES]
    return '\n'.join(out) + '\n'


NOTES = """## How far each target is, and why

- **Step** (target median <= 20 µs, p99 <= 50 µs, measured back to back). The step is
  Pinocchio's in-place calls (about 1 µs each: joint Jacobians with the forward
  kinematics, the `ee` placement, the frame Jacobian, the gravity), one pose conversion,
  the filter advanced in place, then Python floats for the rest: the peer pose's checks
  (finite, unit) and sign continuity, the pose error, Psi y_dot, the torque limits; numpy
  only for the product with J (a numpy call on a 6-vector costs 0.3-0.8 µs, the same
  arithmetic on floats a tenth of that). What remains is CPython's cost of the dozen
  numpy and Pinocchio calls and the attribute look-ups. Compare a run's step with its
  "before" row: the machine's speed varies by up to 2× over hours (the same "before"
  took 91 µs in one run and 142 µs in another). "Before" is the step of the code base before this work,
  loaded from git and run on the same samples in the same run; the reference law is
  today's readable functions (which build U, S and Psi per sample), the arithmetic the
  servo path is tested against. "Paced" is the same step once per 1 ms sleep, as the servo
  thread runs it: on these virtual cores a thread that slept runs the same code two to
  three times slower (measured: ten `struct.pack` calls take 5 µs back to back and 17 µs
  right after a 1 ms sleep, and only a core kept busy through the whole period stays
  fast), so the paced figures are the ones the loop's period budget has to hold.
- **The tick** is the node's own `SiteServo._tick`, called in this process with the
  servo thread stopped: drain, sense and act of `SiteCore`, the pose published as CDR
  bytes, the peer's taken with its sender's GID, decoded and checked, the link packet, one
  of the four state messages (these and the link packets packed as CDR bytes too,
  `conversions.CdrTemplate`: 2-3 µs against 20-70 µs for building and converting the
  message objects), and `device.sync`, the simulated arm's physics (20 MuJoCo
  steps of 0.05 ms, the continuous plant of [stability.md](stability.md)), timed apart.
  Together they take most of the 1 ms period when paced.
- **One site alone / both sites** (p99 <= 1.05 / 1.1 ms, max < 2 ms, <= 1 / 10 missed
  deadlines per minute). The servo thread sleeps to absolute deadlines at SCHED_FIFO where
  permitted; the sleep itself is precise (the HD callback rows: the same kind of loop with
  a light tick). A missed deadline is a sample that started more than a period late: the
  tick ran past the next deadline, or the thread was kept from running (the other site's
  servo thread, of the same priority, on its core; the interpreter lock held by the
  executor; a page fault). The "servo thread's CPU time" rows are the share of a core the
  servo thread used over the run (its `servo_cpu_share` in /diagnostics). Two sites, the
  recorder (about 3,000 messages a second) and the bench's own baselines (a 1 kHz timer, a
  round trip and both 1 kHz pose streams in one more Python process) need about all of these 2 cores; the plain rclpy
  timer beside them shows what every other process is left with. On the hardware each
  site runs on its own computer and has no physics to integrate (the PHANTOM's HD callback
  reads encoders and writes currents). Runs vary with the machine: the same step took
  24 µs in one run and 50 µs in another an hour apart, so compare figures within a run.
- **Thread or process** (`servo_process`, true by default). In a thread, the servo loop
  shares the interpreter lock with the node's executor: every executor wake-up (parameter
  services, diagnostics, the graph check, discovery, the guard's callbacks) can hold it
  when a sample is due. In a process of its own (`pd_teleop/ros/servo_child.py`) the servo
  thread shares its interpreter only with a main thread that waits on the controller's
  pipe and answers a query ten times a second (the graph check) and once a second
  (diagnostics); the controller keeps its parameters, services, the guard and
  `/diagnostics`, and hands every change over the pipe, applied at the start of the next
  sample as in the thread design. Both designs run the same code (`SiteServo`). The
  "thread" rows are the same site with `servo_process:=false`, in the same run. Alternated
  A/B runs of the pair (30 s each, thread, process, process, thread): missed deadlines
  1,344 and 1,613 per minute in threads against 143 and 997 in processes, period p99 2.35
  and 2.29 ms against 1.21 and 1.86 ms. For one site alone the machine's swings were larger
  than the difference (alternated 20 s runs: 340 and 8.6 missed deadlines per minute in a
  thread, 57 and 43 in a process). What it costs: one more process per site (its start-up
  about 2 s), a second node in the graph (`controller_servo` in the site's namespace, which
  publishes the pose, link and state topics and is the peer's pinned publisher), and the
  servo side's log lines reach the controller's log with its next query (up to 0.1 s).
- **Stalls of a third of a second: where they come from** (`servo_transports`). The
  whole-run latency maxima of 334-338 ms of earlier runs came back inside the measurement
  window with servo processes: in 8 of 13 loaded pair runs a servo thread had a period of
  334-675 ms, often both sites' in the same second. A probe reading each servo thread's
  `/proc/<pid>/task/<tid>/{schedstat,syscall,stat}` every 2 ms during those runs found the
  thread not runnable for 330-900 ms, asleep in a futex of a Fast DDS mutex (its stack in
  `librmw_fastrtps`, `libfastrtps`, from rclpy's publish) or of a shared-memory port
  (`/dev/shm/fastrtps_port*`), not waiting for a core: with shared memory a writer locks the
  reader's port, and a reader's thread at normal scheduling, waiting for a core behind the
  real-time threads that fill both, keeps every writer to that port waiting. With the
  servo processes' Fast DDS on UDPv4 only (`servo_transports:=UDPv4`; loopback on one
  computer, a full socket buffer drops instead of blocking) none of 5 loaded pair runs had
  one (longest periods 14-60 ms). It is not the default: in the suite runs with it, a
  reliable state sample was once missing from a recording (a slow reader loses samples over
  UDP; the state topics now keep 10 s of history, beyond Fast DDS's 3 s heartbeat, so it can
  be sent again), and the demo once coupled its sites far apart; neither was seen with
  shared memory. (A controller's graph that missed the peer's servo publisher, first seen
  with UDPv4, came back with shared memory: the controller's own DDS threads, at normal
  scheduling, fell behind with discovery; they are raised now.) The same probe once found
  a servo thread asleep 1.05 s to a deadline that one clock reading had moved ahead
  (through the overrun catch-up); the loop now cuts a wait of more than two periods short
  (`deadline_resets` on /diagnostics).
- **Tried, measured, not kept** (A/B pair runs of 25 s, alternated): the controller's
  executor thread at SCHED_FIFO 1 (so that a GIL it holds is never starved behind normal
  threads): the cross-site latency p99 went from 3.7-5.5 ms to 540-710 ms, because the DDS
  threads, at normal priority, then starve; the lock-step
  experiment's two arms stepped in two threads: slower (2.3 against 1.6-1.9× real time).
  Kept: the guard's stability analysis in a process of its own (`guard.AnalysisProcess`);
  in a low-priority thread of the node it was preempted while holding the GIL, and both
  sites' servo threads stalled 330-380 ms in some pair runs. Tried and not kept either: the
  simulated arm's physics in a thread of its own beside the servo thread (`mj_step` releases
  the GIL; the same numbers, sample by sample). One site alone missed fewer deadlines (9.8 ->
  2.9 per minute, runs an hour apart), but in `make demo` the executors' answers to ~/engage
  slowed, up to 240 ms, so the two sites coupled that far apart. No measurable difference
  either (one site alone, three alternated runs of 30 s each): the executor's callbacks run
  only between two servo ticks (a gate on the servo's idle time), and the interpreter's
  switch interval at 20 µs instead of 100 µs; the runs' spread (7-184 missed deadlines per
  minute) was larger than any effect.
- **Optional: a busy wait before each deadline** (`servo_spin_us`, off by default). A thread
  woken from a sleep starts up to 0.1-0.2 ms late on these virtual cores (p99 of the wake-up
  of a bare SCHED_FIFO loop: 95-233 µs), and the tick after a sleep runs two to three times
  slower than back to back. Sleeping to 150 µs before the deadline and waiting the rest busy
  starts each tick on time for up to 15 % of a core. Alternated A/B runs of 30 s (every servo loop
  of the run with it, then without): one site alone, missed deadlines 19.4 and 16.9 per
  minute without against 3.8 and 0.0 with, period max 11.0 and 2.2 ms against 2.0 and 1.9 ms;
  both sites and the recorder, missed deadlines 1,288 and 813 against 289 and 580 per
  minute, cross-site latency p99 1.08 and 1.07 ms against 0.89 and 0.93 ms. At 300 µs the
  pair overloaded (3,766 missed deadlines a minute, the plain timer's p99 578 ms): the busy
  wait is CPU the other processes lack, and the node's own executor too: with 150 µs on
  every loop, `make demo`'s two sites (engaged together by two service calls) coupled far
  enough apart that the energy V at coupling fell from about 2.8 J to 0.2 J in a suite run,
  and, with a variant that leaves the interpreter lock to others while it waits
  (`time.sleep(0)` in the wait), in one of three runs; in none of three without. That is
  why it is off by default. `make bench` measures it only when asked (`benchmarks/bench.py
  --spin 15`): the "150 µs waited busy" rows are then the controller with
  `servo_process:=false servo_spin_us:=150.0` in the same run (the figures above were all
  measured in the thread design).
- **The controller's executor above normal threads** (`executor_priority`, SCHED_FIFO 10,
  with `servo_process`; also the servo process's main thread, which answers the executor's
  queries). At normal scheduling the executor waits for a core behind the real-time threads,
  and two sites engaged together by two `~/engage` calls (as `make demo` does) coupled up to
  0.2 s (a loaded suite run: 0.7 s) apart; the site that coupled first pulled its arm toward
  the other meanwhile (`make demo` reports the engagement). A/B, 40 engage pairs each, both
  sites and the recorder beside two busy loops, alternated: the difference between the two
  sites' answers was p90 37 and 25 ms, max 55 and 97 ms with it, against p90 102 and 46 ms,
  max 165 and 170 ms without. It narrows the gap, it does not close it: the two calls are
  still served by two processes. Processes it starts begin at normal scheduling
  (`SCHED_RESET_ON_FORK`; the guard's analysis stays at nice 19), and the guard's worker
  thread is lowered again.
- **Kept: Fast DDS's reception threads above the servo thread** (`dds_priority`, SCHED_FIFO
  60 against the servo's 50). At normal scheduling they wait while the real-time servo
  threads fill both cores, and a message is delivered when a servo thread next sleeps.
  A/B pair runs of 30 s, alternated (`dds_priority:=0`, then 60, twice): the cross-site
  latency p99 went from 3.88 and 2.76 ms to 1.25 and 1.13 ms, its max from 80.8 and
  10.6 ms to 5.7 and 7.5 ms. The servo periods got a little worse: p99 2.76 and 2.27 ms
  against 3.08 and 2.52 ms, missed deadlines 2,701 and 1,308 against 3,046 and 1,862 per
  minute. With `device:=topic` the loop lag (how many samples old the reading behind a
  sample's torque is; [stability.md](stability.md#a-device-over-topics-the-loop-lag)) was 2
  or more in 90 % of the driver's samples before, and in about a third after. What a
  flooding node can then do is in [safety.md](safety.md#a-flooding-node).
- **Cross-site latency** (p99 <= 1 ms one way). Measured from the peer's stamp (its clock
  at sensing) to the servo sample that takes the pose, for poses taken while coupled. The
  p50 and p99 are over the whole run; the max is over the measurement window, as the
  periods' (the controller's `peer_latency_max_last_s_ms`), and the next row is the whole
  run's, start-up included: three runs had a max of 334-338 ms there while the periods'
  window max stayed at 6-11 ms. Two
  free-running loops drift in phase, so a pose would wait anything up to one period for
  the receiver's next sample (transport plus 0-1 ms). The remote site therefore locks its
  phase half a period after the local's stamps (`pd_teleop.servo.PhaseLock`, at most 20 µs
  of deadline shift per sample): each pose is then about 0.5 ms old when used, in both
  directions, and the p99 is 0.5 ms plus the transport's and the loops' jitter. This holds
  while the transport takes less than half a period; on an overloaded machine (the pair
  rows) the transport itself is late: the "third process" row is the transport
  (publication to reception) alone, taken by the bench's own executor, which also runs
  the plain timer (a pessimistic figure).
- **Lock step** (>= 20× real time: at most 50 µs of wall time per servo sample for both
  sites together). Per sample: two SiteCores, both arms' physics at `PHYSICS_DT` (20 MuJoCo
  steps each, the continuous plant the stability conclusions need), the simulated hand,
  the energy V and the experiment's record of every sample. The "physics alone" rows bound
  the speed from above: both arms' 40 MuJoCo steps alone take several times the 50 µs
  budget, so the target is out of reach on a continuous plant; a coarser physics step
  would meet it only by changing the plant the results are about.
- **Recorder**: messages written per second of the whole session (both sites' 1 kHz
  poses, the 100 Hz state topics, diagnostics) and the messages lost: transport gaps in
  the publishers' sequence numbers plus received-but-not-written. Losses appear when the
  machine is overloaded (the publishers' best-effort samples are dropped before they
  reach the recorder).
"""


README_BEGIN = '<!-- bench:begin (written by `make bench`, benchmarks/bench.py: edit the text there) -->'
README_END = '<!-- bench:end -->'


def readme_section(res):
    """The README's performance section: the targets of one run, measured, and why in brief."""
    m = res['machine']
    out = [README_BEGIN,
           f"`make bench` (under 5 minutes) at commit `{m['commit'][:12]}`, {m['time'][:10]}, "
           f"{m['cores']} cores, load average {m['loadavg_before'][0]:.2f} before the run; "
           'all figures and the reasons: [docs/performance.md](docs/performance.md).', '',
           '| target | measured | |', '|---|---:|---|']
    for key, target, op, unit, what in TARGETS:
        out.append(f"| {what} {op} {target:g} {unit} | {fmt(key, res.get(key))} {unit} | "
                   f"{verdict(key, res.get(key)).split(' (')[0]} |")
    out += ['', README_WHY.format(
        tick=fmt('tick_us_median', res.get('tick_us_median')),
        physics=fmt('tick_physics_us_median', res.get('tick_physics_us_median')),
        hot=fmt('tick_hot_us_median', res.get('tick_hot_us_median')),
        share=fmt('pair_servo_cpu_share', res.get('pair_servo_cpu_share')),
        pair_missed=fmt('pair_missed_per_min', res.get('pair_missed_per_min')),
        pair_thread_missed=fmt('pair_thread_missed_per_min', res.get('pair_thread_missed_per_min')),
        thread_missed=fmt('alone_thread_missed_per_min', res.get('alone_thread_missed_per_min')),
        missed=fmt('alone_missed_per_min', res.get('alone_missed_per_min'))), README_END]
    return '\n'.join(out)


README_WHY = """Why, in brief: the servo tick, paced at 1 kHz as the loop runs it, costs {tick} µs
of Python (the same tick back to back: {hot} µs; a core that slept between samples runs it
slower) plus {physics} µs of the simulated arm's physics (20 MuJoCo steps per sample, the
continuous plant). Each site's servo thread then uses {share} % of a core, so two sites, the
recorder and the baselines overload these 2 cores. On the hardware each site has its own
computer and no physics to integrate. A peer pose reaches the other site's servo about half
a period after it was sensed (the phase lock), plus what the transport adds; Fast DDS's
reception threads run above the servo threads (`dds_priority`), so that it adds little.
Each site's servo side runs in a process of its own (`servo_process`, the default), which no
executor shares: in this run the pair missed {pair_missed} deadlines a minute, against
{pair_thread_missed} with each servo loop in a thread beside its executor
(`servo_process:=false`); one site alone {missed} against {thread_missed}."""


def write_readme(res, path=ROOT / 'README.md'):
    """Replace the README's section between the bench markers with ``readme_section(res)``."""
    text = path.read_text()
    a, b = text.index(README_BEGIN), text.index(README_END) + len(README_END)
    path.write_text(text[:a] + readme_section(res) + text[b:])


def run_part(res, name, fn, *args):
    t0 = time.monotonic()
    print(f'bench: {name} ...', flush=True)
    try:
        res.update(fn(*args))
    except Exception as exc:  # noqa: BLE001 - a part that fails is reported, the others run
        res.setdefault('errors', {})[name] = f'{type(exc).__name__}: {exc}'
        print(f'bench: {name} failed: {exc}', file=sys.stderr, flush=True)
    res.setdefault('part_seconds', {})[name] = round(time.monotonic() - t0, 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--smoke', action='store_true',
                    help='every part briefly (CI): bench.json only, no history, no page')
    ap.add_argument('--out', type=Path, default=ROOT, help='folder of bench.json (default: repo)')
    ap.add_argument('--doc', type=Path, default=ROOT / 'docs' / 'performance.md')
    ap.add_argument('--history', type=Path, default=ROOT / 'benchmarks' / 'history.jsonl')
    ap.add_argument('--alone', type=float, default=60.0, help='seconds of the one-site run')
    ap.add_argument('--pair', type=float, default=45.0, help='seconds of the two-site run')
    ap.add_argument('--topic', type=float, default=5.0, help='seconds of the device:=topic run')
    ap.add_argument('--spin', type=float, default=0.0,
                    help='seconds of the one-site run with servo_spin_us:=150.0 (a busy wait; '
                    'default 0: not run)')
    ap.add_argument('--thread', type=float, default=10.0,
                    help='seconds of the one-site run with servo_process:=false')
    ap.add_argument('--pair-thread', type=float, default=12.0,
                    help='seconds of the two-site run with servo_process:=false')
    ap.add_argument('--page-from', type=Path, default=None,
                    help='only write the page (--doc) from an existing bench.json')
    args = ap.parse_args(argv)
    if args.page_from is not None:
        res = json.loads(args.page_from.read_text())
        print(table(res))
        args.doc.write_text(markdown(res))
        write_readme(res)
        print(f'\nwrote {args.doc} and the README section from {args.page_from}')
        return 0
    smoke = args.smoke
    seconds = {'alone': 2.0 if smoke else args.alone, 'pair': 2.0 if smoke else args.pair,
               'topic': 2.0 if smoke else args.topic, 'hd': 1.0 if smoke else 5.0,
               'lockstep': 0.5 if smoke else 5.0, 'spin': 2.0 if smoke else args.spin,
               'thread': 2.0 if smoke else args.thread,
               'pair_thread': 2.0 if smoke else args.pair_thread}
    res = {'machine': machine(), 'smoke': smoke, 'seconds': seconds}
    domain = 150 + os.getpid() % 80
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix='pd_teleop_bench_') as tmp:
        run_part(res, 'step', bench_step, 2000 if smoke else 20000)
        run_part(res, 'tick', bench_tick, 1000 if smoke else 10000, domain)
        run_part(res, 'hd', bench_hd, seconds['hd'])
        run_part(res, 'lockstep', bench_lockstep, seconds['lockstep'])
        gc.collect()

        def alone():
            return {f'alone_{k}': v for k, v in bench_alone(domain, seconds['alone'], tmp).items()}

        def topic():
            r = bench_alone(domain, seconds['topic'], tmp, device_topic=True)
            return {'topic_device_period_ms_p50': r['period_ms_p50'],
                    'topic_device_period_ms_p99': r['period_ms_p99'],
                    'topic_device_period_ms_max': r['period_ms_max'],
                    'topic_device_missed_per_min': r['missed_per_min']}
        def spin():
            r = bench_alone(domain, seconds['spin'], tmp, params=['servo_spin_us:=150.0',
                                                                'servo_process:=false'])
            return {f'alone_spin_{k}': r[k] for k in ('period_ms_p99', 'period_ms_max',
                                                     'over_2ms_per_min', 'missed_per_min',
                                                     'servo_cpu_share')}
        def thread():
            r = bench_alone(domain, seconds['thread'], tmp, params=['servo_process:=false'])
            return {f'alone_thread_{k}': r[k] for k in ('period_ms_p99', 'period_ms_max',
                                                       'over_2ms_per_min', 'missed_per_min',
                                                       'servo_cpu_share', 'peer_latency_ms_p99')}

        def pair_thread():
            r = bench_pair(domain, seconds['pair_thread'], tmp, params=['servo_process:=false'])
            keys = ('pair_period_ms_p99', 'pair_period_ms_max', 'pair_over_2ms_per_min',
                    'pair_missed_per_min', 'pair_servo_cpu_share', 'cross_site_latency_ms_p99',
                    'cross_site_latency_ms_max', 'baseline_timer_period_ms_p99', 'recorder_dropped')
            out = {'pair_thread_' + k.removeprefix('pair_'): r[k] for k in keys}
            out['pair_thread_sites'] = r['pair_sites']
            return out
        run_part(res, 'alone', alone)
        run_part(res, 'thread', thread)
        if seconds['spin'] > 0:
            run_part(res, 'spin', spin)
        run_part(res, 'pair', bench_pair, domain, seconds['pair'], tmp)
        run_part(res, 'pair_thread', pair_thread)
        run_part(res, 'topic', topic)
    res['wall_seconds'] = round(time.monotonic() - t_start, 1)
    print(table(res))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / 'bench.json').write_text(json.dumps(res, indent=2) + '\n')
    if not smoke:
        with open(args.history, 'a') as f:
            f.write(json.dumps(res) + '\n')
        args.doc.write_text(markdown(res))
        write_readme(res)
        print(f'\nwrote {args.out / "bench.json"}, {args.doc}, the README section; appended to '
              f'{args.history}')
    else:
        print(f'\nwrote {args.out / "bench.json"} (smoke: no history, no page)')
    return 1 if res.get('errors') else 0


if __name__ == '__main__':
    sys.exit(main())
