"""Start-up and shutdown of a node: the Jazzy ``main``, signals, one-line start-up errors."""
import signal
import sys

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions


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


def spin(node_factory, args=None):
    """Jazzy entry point: init, build the node, spin, then close the node and shut down.

    A start-up error (bad parameter, missing model or library) is printed as one line and
    the process exits with status 2, so a wrong ``--ros-args`` is not a traceback.
    SIGINT and SIGTERM end the spin with the context still valid, so ``close`` can still
    publish (a zero effort command) before the shutdown.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    handle_signals()
    node = None
    status = 0
    try:
        node = node_factory()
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
