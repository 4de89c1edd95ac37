"""Processes for the recording tests: site stand-ins (``site_publisher.py``), CPU hogs, and
a gain change on a stand-in, seen on ``/parameter_events``.

Each is a subprocess ended by its own pid (``stop``); a hog also ends by itself after its
time bound.
"""
import sys
from pathlib import Path

from ros_helpers import LoggedProcess

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
HOG = 'import time\nend = time.monotonic() + {t}\nwhile time.monotonic() < end:\n    pass\n'


Proc = LoggedProcess      #: a stand-in or hog process logging to a file


def site(domain, log_dir, role, *args):
    """A site stand-in publishing ``role``'s topics (see site_publisher.py for ``args``)."""
    return Proc([sys.executable, str(HERE / 'site_publisher.py'), '--role', role, *args],
                domain, Path(log_dir) / f'{role}_site.log')


def hogs(n, seconds, log_dir):
    """``n`` busy-loop processes (each ends by itself after ``seconds``)."""
    return [Proc([sys.executable, '-c', HOG.format(t=seconds)], 0, Path(log_dir) / f'hog{i}.log')
            for i in range(n)]


def set_gain(client, node, k):
    """Set ``k_p`` of ``node`` and wait until the change is seen on /parameter_events."""
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.parameter import Parameter
    client.subscribe(ParameterEvent, '/parameter_events', keep=True)
    params = client.params(node)
    assert client.call(lambda: params.set_parameters([Parameter('k_p', value=k)])).results[0].successful
    client.wait_for(lambda: any(ev.node == node and ev.changed_parameters
                                for ev in client.history.get('/parameter_events', [])),
                    30, f'the change of k on {node}')
