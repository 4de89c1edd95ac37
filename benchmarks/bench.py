"""``make bench``: the servo loop's cost and steadiness, against baselines, in one run.

    .venv/bin/python benchmarks/bench.py [--smoke] [--out DIR] [--doc docs/performance.md]

Parts, in this order (every figure of a part comes from the same run):

step      ``SiteController.sense`` + ``act`` (kinematics, filter, law, limits) on a smooth
          trajectory, median/p99 [µs]; beside it the reference law (the readable functions
          ``pose_jacobian``, ``pose_error``, ``coupling_torques``, ``limit_torques``) and the
          step as it was before it was made fast (``BASELINE_COMMIT``, from git). tick: the
          real-time side's tick with the MuJoCo device (``SiteIO._tick``: ``SiteCore`` read +
          step + PoseStamped publish), without and with the simulator's physics (``sync``).
alone     one controller (``config/local.yaml``, MuJoCo, its real-time process) pinned to
          core 0, its peer replayed at 1 kHz by ``peer_replay.py`` pinned to core 1; period
          figures from its ``/diagnostics``. spin (only with ``--spin SECONDS``): the same with
          ``servo_spin_us:=150.0``.
viewer    the same site for ``--viewer`` seconds (20) with a ``viewer`` (on core 1) and a
          Foxglove WebSocket client in this process subscribed to all it serves: the servo
          periods against ``alone``'s, and what the client received per second.
pair      both controllers and the recorder, as in the demo; in this process, in the same
          run, a plain rclpy 1 kHz timer (SingleThreadedExecutor) that also sends a
          PoseStamped to ``echo.py`` and back (the round-trip baseline) and receives both
          sites' 1 kHz poses (the publication -> reception latency in a third process).
          Cross-site latency: each controller's peer pose stamp (the publisher's clock at
          sensing) to the servo sample that takes it (``peer_latency_*`` in /diagnostics).
          Recorder: messages written per second and messages lost (transport gaps plus
          received-but-not-written), from the MCAP's counts.
topic     ``device:=topic``: a ``sim_device`` node and the controller in two processes.
hd        the HD servo callback on the libHD.so test double (``hd_callback_jitter.py``).
lockstep  ``pd_teleop.experiment`` (two sites, lock step): simulated seconds per wall second.

Writes ``bench.json`` (to --out), appends it to ``benchmarks/history.jsonl`` and writes the
figures into the generated blocks of ``docs/performance.md`` and of the README (not with
--smoke, which runs every part briefly and writes bench.json only); the prose around them
is the page's own. Timing depends on what else runs on the machine: the load average
before the run is recorded with the figures.
"""
import argparse
import asyncio
import gc
import json
import os
import re
import signal
import struct
import subprocess
import sys
import tempfile
import threading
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
    """The real-time side's own servo tick, ``SiteIO._tick`` [µs], hot and paced.

    The ``SiteIO`` is built in this process on a node of its own, its servo loop not started,
    and its tick is called here (as ``test/test_site_io.py`` does): the pending work, sense,
    the pose published, the peer's taken (a second node of this process publishes one each
    sample), act, the state messages, then ``device.sync`` (the physics, ``MujocoArm.step``,
    timed apart). Hot: ticks back to back. Paced: at 1 kHz, sleeping to each deadline as the
    servo thread does; that is what the live loop pays (a core that slept runs the same tick
    slower: caches, the hypervisor).
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from pd_teleop.defaults import URDF
    from pd_teleop.kinematics import ArmKinematics
    from pd_teleop.resources import data_path
    from pd_teleop.ros.conversions import PoseCdr
    from pd_teleop.ros.qos import QOS_LATEST
    from pd_teleop.ros.site_io import SiteIO
    from pd_teleop.site_params import controller_table
    from pd_teleop_sim.models import Q0
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    urdf = str(data_path('urdf', URDF['local']))
    table = controller_table('local', ArmKinematics(urdf).effort_limit)
    node = rclpy.create_node('controller_servo', namespace='/local', context=ctx)
    topics = {'pose': '/local/pose', 'peer_pose': '/remote/pose', 'error': '/local/e',
              'twist': '/local/v', 'joint': '/local/j', 'energy': '/local/energy',
              'link': '/local/link', 'peer_link': '/remote/link', 'joint_states': '/j',
              'effort_command': '/c'}
    site = SiteIO(node, table, table.snapshot(servo_priority=0), topics, urdf,
                  str(data_path('urdf', URDF['remote'])), lambda level, text: None)
    try:
        site.device.start()
        peer = rclpy.create_node('peer_replay', namespace='/remote', context=ctx)
        pub = peer.create_publisher(PoseStamped, '/remote/pose', QOS_LATEST)
        cdr = PoseCdr('world')
        p_peer, xi_peer = ArmKinematics(data_path('urdf', URDF['remote'])).pose(Q0['remote'])
        clock = time.perf_counter_ns
        dev, physics = site.device, [0]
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
                site._tick(i, time.monotonic_ns())
                tick[i], phys[i] = clock() - t0, physics[0]
            skip = min(200, count // 10)
            return tick[skip:] * 1e-3, phys[skip:] * 1e-3
        run(min(n, 1000), False)                              # couple (engage ramp) and warm up
        coupled = bool(site.core.coupled)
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
        site.close()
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
    scene = {'local': cfg.local.model, 'remote': cfg.remote.model}
    rec = run(cfg)
    # the physics alone: both arms' MuJoCo steps per servo sample, nothing else
    from pd_teleop_sim.arm import MujocoArm
    arms = [MujocoArm(scene[r], timestep=cfg.physics_dt) for r in ('local', 'remote')]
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


def bench_alone(domain, seconds, log_dir, device_topic=False, params=(), viewer=False):
    """One site with its peer replayed; ``viewer``: with a viewer and a WebSocket client
    subscribed to all it serves (``viewer_client``), their counts added."""
    procs = Processes(domain, log_dir)
    watcher = Watcher(domain)
    client = None
    try:
        if device_topic:
            procs.start('sim_device', ['-m', 'pd_teleop.nodes.sim_device', '--ros-args',
                                       '-r', '__ns:=/local', '-p', 'role:=local'], cpu=1)
        procs.controller('local', *(['device:=topic'] if device_topic else []), *params, cpu=0)
        procs.start('peer', [str(ROOT / 'benchmarks' / 'peer_replay.py'), '--role', 'remote'], cpu=1)
        if viewer:
            procs.start('viewer', ['-m', 'pd_teleop.nodes.viewer', '--ros-args', '-p', 'port:=0'],
                        cpu=1)
            client = ViewerClient(Path(log_dir) / 'viewer.log')
        out = measure_sites(watcher, procs, ('local',), seconds)['local']
        if client is not None:
            out.update(client.counts())
        return out
    finally:
        if client is not None:
            client.stop()
        procs.stop_all()
        watcher.close()


class ViewerClient:
    """A Foxglove WebSocket client of the viewer (its address from the viewer's log) in a
    thread: subscribes to every channel, counts what arrives per second."""

    def __init__(self, log, timeout=60.0):
        end = time.monotonic() + timeout
        while not re.search(r'serving (ws://\S+)', log.read_text()):
            if time.monotonic() > end:
                raise RuntimeError(f'the viewer did not serve within {timeout:.0f} s: {log.read_text()[-500:]}')
            time.sleep(0.1)
        self.url = re.search(r'serving (ws://\S+)', log.read_text()).group(1)
        self.messages, self.tf, self._stop, self._t0 = 0, 0, threading.Event(), None
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.thread.start()

    async def _run(self):
        import websockets
        async with websockets.connect(self.url, subprotocols=['foxglove.sdk.v1'], max_size=None) as ws:
            tf = set()
            while not self._stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg['op'] == 'advertise':
                        tf |= {c['id'] for c in msg['channels'] if c['topic'] == '/tf'}
                        await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                            {'id': c['id'], 'channelId': c['id']} for c in msg['channels']]}))
                    continue
                self._t0 = self._t0 or time.monotonic()
                self.messages += 1
                self.tf += struct.unpack_from('<I', frame, 1)[0] in tf

    def counts(self):
        seconds = time.monotonic() - (self._t0 or time.monotonic())
        return {'viewer_client_msgs_per_s': self.messages / seconds if seconds else float('nan'),
                'viewer_client_tf_per_s': self.tf / seconds if seconds else float('nan')}

    def stop(self):
        self._stop.set()
        self.thread.join(5.0)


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
    ('tick', 'SiteIO._tick without the physics, paced at 1 kHz, median', 'tick_us_median', 'µs'),
    ('tick', 'SiteIO._tick without the physics, paced, p99', 'tick_us_p99', 'µs'),
    ('tick', "the sample's MuJoCo physics (device.sync, 20 steps), paced, median", 'tick_physics_us_median',
     'µs'),
    ('tick', 'SiteIO._tick with the physics, paced, median', 'tick_with_physics_us_median', 'µs'),
    ('tick', 'SiteIO._tick with the physics, paced, p99', 'tick_with_physics_us_p99', 'µs'),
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
    ('viewer', 'period p99', 'viewer_period_ms_p99', 'ms'),
    ('viewer', 'period max (window)', 'viewer_period_ms_max', 'ms'),
    ('viewer', 'missed deadlines', 'viewer_missed_per_min', '/min'),
    ('viewer', 'messages the client received per second', 'viewer_client_msgs_per_s', '1/s'),
    ('viewer', '/tf messages the client received per second', 'viewer_client_tf_per_s', '1/s'),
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
            'tick': "The real-time side's servo tick (in-process, SiteIO._tick)",
            'alone': 'One site alone (peer replayed on the other core)',
            'spin': 'One site alone, the last 150 µs before each deadline waited busy '
                    '(servo_spin_us:=150.0)',
            'viewer': 'One site alone, with a viewer and a Foxglove WebSocket client subscribed '
                      'to all it serves (viewer and peer on the other core)',
            'pair': 'Both sites and the recorder (as the demo), baselines in the same run',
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


PAGE_BEGIN = '<!-- bench:begin (the figures of one `make bench` run; the text around is the page\'s) -->'
README_BEGIN = '<!-- bench:begin (written by `make bench`) -->'
BLOCK_END = '<!-- bench:end -->'


def page_block(res):
    """The figures of one run, for docs/performance.md's generated block."""
    m = res['machine']
    out = [PAGE_BEGIN,
           f"Measured by `make bench` at commit `{m['commit'][:12]}` on {m['time']}: "
           f"{m['cores']} cores, load average before the run "
           f"{', '.join(f'{x:.2f}' for x in m['loadavg_before'])} (1, 5, 15 min); "
           f"{res['seconds']['alone']:.0f} s alone, {res['seconds']['pair']:.0f} s for the pair. "
           'Every figure below comes from that one run; `benchmarks/history.jsonl` keeps every '
           'run. Timing figures depend on what else the machine runs: compare runs by their '
           'load average.', '']
    for sec in sections_run(res):
        out += [f'### {SECTIONS[sec]}', '', '| figure | value | unit | target |',
                '|---|---:|---|---|']
        for s, label, key, unit in ROWS:
            if s == sec:
                out.append(f'| {label} | {fmt(key, res.get(key))} | {unit} | {verdict(key, res.get(key))} |')
        out.append('')
    return '\n'.join(out + [BLOCK_END])


def readme_block(res):
    """The README's generated block: the targets of one run, measured."""
    m = res['machine']
    out = [README_BEGIN,
           f"`make bench` at commit `{m['commit'][:12]}`, {m['time'][:10]}, {m['cores']} cores, "
           f"load average {m['loadavg_before'][0]:.2f} before the run; all figures and the "
           'reasons: [docs/performance.md](docs/performance.md).', '',
           '| target | measured | |', '|---|---:|---|']
    for key, target, op, unit, what in TARGETS:
        out.append(f"| {what} {op} {target:g} {unit} | {fmt(key, res.get(key))} {unit} | "
                   f"{verdict(key, res.get(key)).split(' (')[0]} |")
    return '\n'.join(out + [BLOCK_END])


def write_block(path, begin, block):
    """Replace the block of ``path`` from the line ``begin`` to ``BLOCK_END`` with ``block``."""
    text = path.read_text()
    a, b = text.index(begin), text.index(BLOCK_END, text.index(begin)) + len(BLOCK_END)
    path.write_text(text[:a] + block + text[b:])


def write_pages(res, doc, readme=ROOT / 'README.md'):
    write_block(doc, PAGE_BEGIN, page_block(res))
    write_block(readme, README_BEGIN, readme_block(res))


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
    ap.add_argument('--viewer', type=float, default=20.0,
                    help='seconds of the one-site run with a viewer and a Foxglove client')
    ap.add_argument('--spin', type=float, default=0.0,
                    help='seconds of the one-site run with servo_spin_us:=150.0 (a busy wait; '
                    'default 0: not run)')
    ap.add_argument('--page-from', type=Path, default=None,
                    help='only write the page (--doc) from an existing bench.json')
    args = ap.parse_args(argv)
    if args.page_from is not None:
        res = json.loads(args.page_from.read_text())
        print(table(res))
        write_pages(res, args.doc)
        print(f'\nwrote the figures of {args.doc} and the README from {args.page_from}')
        return 0
    smoke = args.smoke
    seconds = {'alone': 2.0 if smoke else args.alone, 'pair': 2.0 if smoke else args.pair,
               'topic': 2.0 if smoke else args.topic, 'hd': 1.0 if smoke else 5.0,
               'lockstep': 0.5 if smoke else 5.0, 'spin': 2.0 if smoke else args.spin,
               'viewer': 2.0 if smoke else args.viewer}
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
            r = bench_alone(domain, seconds['spin'], tmp, params=['servo_spin_us:=150.0'])
            return {f'alone_spin_{k}': r[k] for k in ('period_ms_p99', 'period_ms_max',
                                                     'over_2ms_per_min', 'missed_per_min',
                                                     'servo_cpu_share')}
        def viewer():
            r = bench_alone(domain, seconds['viewer'], tmp, viewer=True)
            return {'viewer_period_ms_p99': r['period_ms_p99'], 'viewer_period_ms_max': r['period_ms_max'],
                    'viewer_missed_per_min': r['missed_per_min'],
                    **{k: v for k, v in r.items() if k.startswith('viewer_client')}}
        run_part(res, 'alone', alone)
        run_part(res, 'viewer', viewer)
        if seconds['spin'] > 0:
            run_part(res, 'spin', spin)
        run_part(res, 'pair', bench_pair, domain, seconds['pair'], tmp)
        run_part(res, 'topic', topic)
    res['wall_seconds'] = round(time.monotonic() - t_start, 1)
    print(table(res))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / 'bench.json').write_text(json.dumps(res, indent=2) + '\n')
    if not smoke:
        with open(args.history, 'a') as f:
            f.write(json.dumps(res) + '\n')
        write_pages(res, args.doc)
        print(f'\nwrote {args.out / "bench.json"}, the figures of {args.doc} and the README; '
              f'appended to {args.history}')
    else:
        print(f'\nwrote {args.out / "bench.json"} (smoke: no history, no page)')
    return 1 if res.get('errors') else 0


if __name__ == '__main__':
    sys.exit(main())
