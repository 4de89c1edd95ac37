"""Processes for the recording tests: site stand-ins (``site_publisher.py``), CPU hogs, and
a gain change on a stand-in, seen on ``/parameter_events``.

Each is a subprocess ended by its own pid (``stop``); a hog also ends by itself after its
time bound.
"""
import os
import signal
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
HOG = 'import time\nend = time.monotonic() + {t}\nwhile time.monotonic() < end:\n    pass\n'


class Proc:
    def __init__(self, args, domain, log):
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
        env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(ROOT), env.get('PYTHONPATH')]))
        self.log = Path(log)
        self._f = open(self.log, 'w')
        self.proc = subprocess.Popen(args, stdout=self._f, stderr=subprocess.STDOUT, env=env)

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


def site(domain, log_dir, role, *args):
    """A site stand-in publishing ``role``'s topics (see site_publisher.py for ``args``)."""
    return Proc([sys.executable, str(HERE / 'site_publisher.py'), '--role', role, *args],
                domain, Path(log_dir) / f'{role}_site.log')


def hogs(n, seconds, log_dir):
    """``n`` busy-loop processes (each ends by itself after ``seconds``)."""
    return [Proc([sys.executable, '-c', HOG.format(t=seconds)], 0, Path(log_dir) / f'hog{i}.log')
            for i in range(n)]


def set_gain(client, node, k):
    """Set ``k`` of ``node`` and wait until the change is seen on /parameter_events."""
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.parameter import Parameter
    client.subscribe(ParameterEvent, '/parameter_events', keep=True)
    params = client.params(node)
    assert client.call(params.set_parameters([Parameter('k', value=k)])).results[0].successful
    client.wait_for(lambda: any(ev.node == node and ev.changed_parameters
                                for ev in client.history.get('/parameter_events', [])),
                    30, f'the change of k on {node}')
