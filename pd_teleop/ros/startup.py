"""Start-up and shutdown of a node: the Jazzy ``main``, signals, one-line start-up errors.

Signals: on SIGINT or SIGTERM a thread of its own (``SignalThread``) calls the node's
``on_shutdown_signal`` at once (the controller's servo thread then writes zero torque from
its next sample on) and wakes the executor, which otherwise sleeps in its wait set until
its next timer (Python runs a signal handler only between byte codes of the main thread:
up to a second later); the spin ends and ``close`` brings the device to rest. A second
signal during the shutdown is ignored.
"""
import contextlib
import os
import signal
import sys
import threading

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

SHUTDOWN_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def fastdds_reception(name):
    """Fast DDS 2.14's transport reception threads: ``dds.shm.<port>``, ``dds.udp.<port>``."""
    kind, _, port = name.rpartition('.')
    return kind in ('dds.shm', 'dds.udp') and port.isdigit()


def raise_dds_threads(node, priority):
    """SCHED_FIFO ``priority`` for the process's DDS reception threads, logged; a short text
    of the outcome (for /diagnostics). 0 leaves them."""
    from pd_teleop.servo import raise_threads
    if priority <= 0:
        return 'unchanged (dds_priority 0)'
    raised, refused = raise_threads(fastdds_reception, priority)
    if refused is not None:
        node.get_logger().warn(f'DDS reception threads: SCHED_FIFO {priority} refused '
                               f'({refused}) after {len(raised)} of them; message delivery '
                               'waits for the servo thread')
        return f'SCHED_OTHER (SCHED_FIFO {priority} refused: {refused}; {len(raised)} raised)'
    if not raised:
        node.get_logger().warn('DDS reception threads: none found (not Fast DDS?); '
                               'dds_priority has no effect')
        return 'none found'
    node.get_logger().info(f"DDS reception threads at SCHED_FIFO {priority}: {', '.join(sorted(raised))}")
    return f'SCHED_FIFO {priority} ({len(raised)} threads)'


def handle_signals():
    """SIGINT and SIGTERM raise KeyboardInterrupt in the main thread (also when started in
    the background by a shell, which would leave SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)


def ignore_signals():
    """SIGINT and SIGTERM ignored from now on (while a node brings its device to rest)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def watch_failure(node, period=0.5):
    """A timer that ends the spin (SystemExit 1) once ``node.failed`` is set by a loop thread."""
    def check():
        if node.failed:
            raise SystemExit(1)
    return node.create_timer(period, check)


def interrupt(signum, frame):
    """SIGTERM handler: end like Ctrl-C (KeyboardInterrupt), so ``finally`` blocks run."""
    raise KeyboardInterrupt


class SignalThread:
    """Acts on SIGINT/SIGTERM at once, from a thread of its own (module docstring).

    Python's C-level handler writes the signal number to the wakeup fd
    (``signal.set_wakeup_fd``) whichever thread the kernel interrupted: this thread reads it,
    calls the node's ``on_shutdown_signal`` and wakes the executor through a guard condition
    whose callback ends the spin. The Python handlers (``handle_signals``) stay as they were.
    """

    def __init__(self):
        self.node = self.wake = None
        self.received = None              #: the first signal taken (or None)
        self._r, w = os.pipe()
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        self.thread = threading.Thread(target=self._run, name='signals', daemon=True)
        self.thread.start()

    def _run(self):
        while True:
            try:
                data = os.read(self._r, 16)
            except OSError:
                return
            if not data:                                # the write end closed
                return
            if self.received is not None or not any(b in SHUTDOWN_SIGNALS for b in data):
                continue
            self.received = data[0]
            hook = getattr(self.node, 'on_shutdown_signal', None)
            if hook is not None:
                with contextlib.suppress(Exception):    # the shutdown goes on regardless
                    hook()
            if self.wake is not None:
                with contextlib.suppress(Exception):    # already shut down
                    self.wake.trigger()                 # the executor runs _end_spin at once

    def attach(self, node):
        """The node to notify; a guard condition on it ends the spin when a signal came. The
        thread runs one SCHED_FIFO step above the node's executor (``executor_priority``,
        where it has one and real-time permission): on a busy machine the signal reaches the
        servo loop without waiting behind the executor."""
        self.node = node
        priority = getattr(getattr(node, 'params', None), 'snapshot', None)
        priority = getattr(priority, 'executor_priority', 0)
        if priority > 0:
            with contextlib.suppress(PermissionError, OSError):
                os.sched_setscheduler(self.thread.native_id, os.SCHED_FIFO,
                                      os.sched_param(priority + 1))
        self.wake = node.create_guard_condition(self._end_spin)
        if self.received is not None:
            self.wake.trigger()

    def _end_spin(self):
        if self.received is not None:
            raise KeyboardInterrupt


#: rcl's options that apply to a whole process, not to one node: {flag: takes a value}
PROCESS_ROS_ARGS = {
    '--log-level': True, '--log-config-file': True, '--enclave': True, '-e': True,
    '--enable-rosout-logs': False, '--disable-rosout-logs': False,
    '--enable-stdout-logs': False, '--disable-stdout-logs': False,
    '--enable-external-lib-logs': False, '--disable-external-lib-logs': False,
}
#: rcl's node options that take a value (skipped with it: a value is never read as a flag)
NODE_ROS_ARGS_WITH_VALUE = ('-r', '--remap', '-p', '--param', '--params-file')

#: the command line ``spin`` started the process with (``command_line``)
_argv = None


def command_line():
    """The arguments ``spin`` gave ``rclpy.init`` (``sys.argv`` before, or without, ``spin``)."""
    return list(sys.argv if _argv is None else _argv)


def process_ros_args(argv):
    """The options of argv's ``--ros-args`` sections that apply to a whole process
    (``PROCESS_ROS_ARGS``: logging, the security enclave), in order, for another process's
    ``--ros-args``; not the node's remappings and parameters (the controller resolves its
    names itself), nor ``--log-file-name`` (two processes would write one file)."""
    out, inside, i = [], False, 0
    argv = list(argv)
    while i < len(argv):
        a = argv[i]
        if a == '--ros-args':
            inside = True
        elif a == '--':
            inside = False
        elif inside and a in PROCESS_ROS_ARGS:
            if PROCESS_ROS_ARGS[a]:
                if i + 1 < len(argv):
                    out += [a, argv[i + 1]]
                i += 1
            else:
                out.append(a)
        elif inside and a in NODE_ROS_ARGS_WITH_VALUE + ('--log-file-name',):
            i += 1
        i += 1
    return out


def check_params_files(args):
    """Each ``--params-file`` of the command line exists and is YAML; StartupError (one
    line, with the installed file of the same name if there is one) otherwise."""
    import yaml
    argv = list(sys.argv if args is None else args)
    for i, a in enumerate(argv[:-1]):
        if a != '--params-file':
            continue
        path = argv[i + 1]
        if not os.path.isfile(path):
            hint = ''
            with contextlib.suppress(FileNotFoundError, ValueError):
                from pd_teleop.resources import data_path
                hint = f'; the installed one is {data_path("config", os.path.basename(path))}'
            raise StartupError(f'params file {path} not found (relative to {os.getcwd()}){hint}')
        try:
            with open(path) as f:
                content = yaml.safe_load(f)
        except (OSError, yaml.YAMLError) as exc:
            first = ' '.join(str(exc).split())
            raise StartupError(f'params file {path} is not YAML: {first}') from exc
        if not isinstance(content, dict) or not all(
                isinstance(v, dict) and isinstance(v.get('ros__parameters'), dict)
                for v in content.values()):
            raise StartupError(f'params file {path} is YAML but not a parameters file: expected '
                               '{node name: {ros__parameters: {name: value}}}')


def refuse_unknown(node):
    """StartupError naming a parameter given to ``node`` (``-p``, ``--params-file``) that it
    does not declare, with the nearest declared name."""
    from pd_teleop.ros.rclpy_api import parameter_overrides
    from pd_teleop.ros.parameters import unknown_text
    unknown = sorted(n for n in parameter_overrides(node) if not node.has_parameter(n))
    if unknown:
        raise StartupError(unknown_text(node, unknown))


def spin(node_factory, args=None):
    """Jazzy entry point: init, build the node, spin, then close the node and shut down.

    A start-up error (bad parameter, params file, missing model or library) is one printed
    line and exit status 2, not a traceback. SIGINT and SIGTERM end the spin with the context
    still valid, so ``close`` can still publish (a zero effort command) before the shutdown.
    """
    global _argv
    _argv = list(sys.argv if args is None else args)
    handle_signals()
    signals = SignalThread()
    node = None
    status = 0
    try:
        check_params_files(args)
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except RuntimeError as exc:                      # rclpy's RCLError (a bad --ros-args)
            raise StartupError(' '.join(str(exc).split(', at ')[0].split())) from exc
        node = node_factory()
        signals.attach(node)
        refuse_unknown(node)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (StartupError, InvalidParameterValueException, InvalidParameterTypeException) as exc:
        print(f'error: {exc}', file=sys.stderr)
        status = 2
    finally:
        ignore_signals()                                 # a second Ctrl-C must not skip close()
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status if node is None or not getattr(node, 'failed', False) else 1


class StartupError(RuntimeError):
    """A node cannot start (bad parameter value, missing file or library)."""
