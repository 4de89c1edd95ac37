"""Real-rclpy helpers for the node tests: node processes, a client node, waiting on topics.

Every test module gets its own ROS domain id (``domain`` fixture), so its processes do not
see other modules' or other users' nodes.
"""
import bisect
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient

ROOT = Path(__file__).resolve().parents[1]


class LoggedProcess:
    """A subprocess on ROS domain ``domain`` with this checkout on its path; its output goes
    to the file ``log`` and is kept for failure messages."""

    def __init__(self, args, domain, log, preexec_fn=None, env=None):
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1', **(env or {}))
        env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(ROOT), env.get('PYTHONPATH')]))
        self.log = Path(log)
        self._f = open(self.log, 'w')
        self.proc = subprocess.Popen(list(args), stdout=self._f, stderr=subprocess.STDOUT, env=env,
                                     preexec_fn=preexec_fn)

    def output(self):
        if not self._f.closed:
            self._f.flush()
        return self.log.read_text()

    def stop(self, sig=signal.SIGINT, timeout=10):
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._f.close()
        return self.proc.returncode


class NodeProcess(LoggedProcess):
    """A pd_teleop node in its own Python process; output kept for failure messages."""

    def __init__(self, module, domain, log_dir, name, ros_args=(), args=(), preexec_fn=None,
                 prefix=(), env=None):
        """prefix: a command the interpreter runs under (e.g. ``ip netns exec ns``); env: extra
        environment variables."""
        super().__init__([*prefix, sys.executable, '-m', module, *args, '--ros-args', *ros_args],
                         domain, Path(log_dir) / f'{name}.log', preexec_fn=preexec_fn, env=env)


def controller(domain, log_dir, role, *params, name=None, **kw):
    args = ['-r', f'__ns:=/{role}']
    for p in params:
        args += ['-p', p]
    return NodeProcess('pd_teleop.nodes.controller', domain, log_dir, name or f'{role}_controller',
                       args, **kw)


def diagnostics_of(msg, node):
    """{key: value} of the status of ``node`` (e.g. '/local/controller') in a DiagnosticArray
    message, or None if the message is from another node."""
    if msg is None:
        return None
    for st in msg.status:
        if st.name.endswith(node):
            return {kv.key: kv.value for kv in st.values} | {'_message': st.message,
                                                              '_level': st.level}
    return None


def sim_device(domain, log_dir, role, *params):
    args = ['-r', f'__ns:=/{role}']
    for p in params:
        args += ['-p', p]
    return NodeProcess('pd_teleop.nodes.sim_device', domain, log_dir, f'{role}_sim_device', args)


def recorder(domain, log_dir, path, *topics, name='recorder', preexec_fn=None):
    return NodeProcess('pd_teleop.nodes.recorder', domain, log_dir, name,
                       args=['-o', str(path), *topics], preexec_fn=preexec_fn)


class Client:
    """A test node in its own rclpy context and domain, spun on demand."""

    def __init__(self, domain):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node('test_client', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.latest = {}
        self.history = {}

    def subscribe(self, msg_type, topic, qos=10, keep=False, key=None, arrival=False):
        """Keep the newest message in ``latest[key or topic]`` (and all in ``history`` with
        keep; with arrival, as (time.monotonic(), msg))."""
        key = key or topic

        def cb(msg):
            self.latest[key] = msg
            if keep:
                self.history.setdefault(key, []).append((time.monotonic(), msg) if arrival else msg)
        self.node.create_subscription(msg_type, topic, cb, qos)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def wait_for(self, predicate, timeout, what, procs=()):
        """Spin until predicate() is true; AssertionError naming ``what`` (with logs) if not."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)
            if predicate():
                return
            for p in procs:
                assert p.proc.poll() is None, f'{p.log.name} exited:\n{p.output()}'
        logs = '\n'.join(f'--- {p.log.name}\n{p.output()[-3000:]}' for p in procs)
        raise AssertionError(f'timed out after {timeout} s waiting for {what}\n{logs}')

    def call(self, send, timeout=20.0, attempts=4):
        """The response to ``send()`` (a zero-argument callable returning a service future).

        A service can be discovered before its response writer has matched this client's
        reader (DDS discovery is not symmetric), and that first response is lost; the request
        is sent again every ``timeout / attempts`` seconds, and the first response to any of
        them is returned (a slow service is not abandoned). Every request the tests send is
        idempotent."""
        futures, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            if len(futures) < attempts:
                futures.append(send())
            until = min(end, time.monotonic() + timeout / attempts)
            while time.monotonic() < until:
                self.executor.spin_once(timeout_sec=0.01)
                for f in futures:
                    if f.done():
                        return f.result()
        raise AssertionError(f'service call timed out ({len(futures)} requests in {timeout} s)')

    def params(self, node_name):
        client = AsyncParameterClient(self.node, node_name)
        assert client.wait_for_services(timeout_sec=20.0), f'no parameter services on {node_name}'
        return client

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def position_error(msg):
    """|p~| [m] of a ~/pose_error message."""
    p = msg.pose.position
    return float(np.linalg.norm([p.x, p.y, p.z]))


def orientation_error(msg):
    """Angle [rad] of the disparity in a ~/pose_error message."""
    o = msg.pose.orientation
    return 2.0 * float(np.arctan2(np.linalg.norm([o.x, o.y, o.z]), abs(o.w)))


def window(client, key, seconds):
    """(the messages of ``client.history[key]`` that arrived in the last ``seconds``, whether
    that history began before the window) for a history kept with arrival times
    (``subscribe(..., keep=True, arrival=True)``)."""
    h = client.history.get(key, [])
    start = time.monotonic() - seconds
    i = bisect.bisect_right(h, start, key=lambda entry: entry[0])
    return [m for _, m in h[i:]], i > 0


def held(client, key, ok, seconds=2.0, rate=20.0):
    """A property over time, sampled by every message: ok(msg) for every message of ``key``
    that arrived in the last ``seconds``, at least ``rate`` per second of them, and the
    history began before that window."""
    recent, covered = window(client, key, seconds)
    return covered and len(recent) >= rate * seconds and all(ok(m) for m in recent)


def pose_error_within(position, angle):
    """ok(msg) for ``held``: a ~/pose_error message within ``position`` [m] and ``angle`` [rad]."""
    return lambda m: position_error(m) < position and orientation_error(m) < angle


def pose_error_report(client, key, seconds=2.0):
    """For a failure message: how many pose errors came in the last ``seconds`` and the worst."""
    recent, _ = window(client, key, seconds)
    if not recent:
        return f'no pose error in the last {seconds} s'
    return (f'{len(recent)} pose errors in the last {seconds} s, worst '
            f'{max(map(position_error, recent)) * 1e3:.3f} mm, '
            f'{np.degrees(max(map(orientation_error, recent))):.3f} deg')


def wait_held(client, key, ok, timeout, what, procs=(), seconds=2.0, rate=20.0):
    """``client.wait_for`` until ``held``; the timeout only catches a hang, and the failure
    says how the last window looked (for pose errors)."""
    try:
        client.wait_for(lambda: held(client, key, ok, seconds, rate), timeout, what, procs)
    except AssertionError as exc:
        raise AssertionError(f'{exc}\n{pose_error_report(client, key, seconds)}'
                             if key.endswith('pose_error') else str(exc)) from None


def watch_diagnostics(client, depth=50):
    """``client.diag[node]``: the newest /diagnostics values of each node (its name without
    the leading slash, e.g. ``local/controller``), with its ``_message`` and ``_level``."""
    from diagnostic_msgs.msg import DiagnosticArray
    client.diag = {}

    def on_diag(msg):
        for st in msg.status:
            client.diag[st.name.split(': ', 1)[-1].lstrip('/')] = (
                {kv.key: kv.value for kv in st.values} | {'_message': st.message, '_level': st.level})
    client.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, depth)
    return client


def site_coupled(client, site):
    """The newest ~/energy row of ``site`` says coupled (False before the first one)."""
    from pd_teleop.site import ENERGY_COLUMNS
    m = client.latest.get(f'/{site}/controller/energy')
    return m is not None and m.data[ENERGY_COLUMNS.index('coupled')] == 1.0


def engage(client, site, on=True):
    """The response of ``site``'s ~/engage (SetBool ``on``)."""
    from std_srvs.srv import SetBool
    cl = client.node.create_client(SetBool, f'/{site}/controller/engage')
    assert cl.wait_for_service(timeout_sec=10)
    return client.call(lambda: cl.call_async(SetBool.Request(data=on)))


def in_process(executor=True):
    """Parameter overrides of a node built in the test's own process: no real-time scheduling
    of its threads (the pytest process's main thread and DDS threads would keep it);
    executor: the node has ``executor_priority`` (the controller)."""
    from rclpy.parameter import Parameter
    names = ('servo_priority', 'dds_priority') + (('executor_priority',) if executor else ())
    return [Parameter(n, value=0) for n in names]


#: a command prefix under which a process has no CAP_SYS_NICE, so no SCHED_FIFO (even as root,
#: while RLIMIT_RTPRIO is 0); its children inherit the dropped capability
NO_SYS_NICE = ('setpriv', '--inh-caps=-sys_nice', '--bounding-set=-sys_nice',
               '--ambient-caps=-sys_nice')
_PROBE = ('import os, sys\n'
          'try:\n'
          '    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[1])))\n'
          '    print("permitted")\n'
          'except OSError as exc:\n'
          '    print("refused", exc)\n')


def realtime_refusal(priority=1):
    """None if this process may set SCHED_FIFO ``priority`` (root, CAP_SYS_NICE or a high enough
    RLIMIT_RTPRIO), else the refusal's text. Tried on a thread of its own, which then ends:
    the test process's own threads keep their scheduling. Processes the test starts have the
    same permission (unless started under ``NO_SYS_NICE``)."""
    out = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out.append(None)
        except OSError as exc:
            out.append(str(exc))
    t = threading.Thread(target=probe, name='sched-probe')
    t.start()
    t.join()
    return out[0]


def without_realtime():
    """(prefix, None): a command prefix under which a process may not set SCHED_FIFO at any
    priority (``()`` if this process may not already, ``NO_SYS_NICE`` if that works here),
    or (None, why no such process can be started)."""
    if realtime_refusal() is not None:
        return (), None
    if shutil.which('setpriv') is None:
        return None, 'SCHED_FIFO is permitted here and setpriv (util-linux) is missing to drop it'
    probe = subprocess.run([*NO_SYS_NICE, sys.executable, '-c', _PROBE, '1'], capture_output=True,
                           text=True, timeout=120)
    if probe.returncode != 0 or not probe.stdout.startswith('refused'):
        return None, (f'SCHED_FIFO is permitted here, and still under {" ".join(NO_SYS_NICE)} '
                      f'(RLIMIT_RTPRIO?): {probe.stdout.strip()} {probe.stderr.strip()}')
    return NO_SYS_NICE, None
