"""A site's real-time process, and the controller's handle on it: typed messages over a pipe.

A servo thread beside the controller's executor shares its interpreter lock, so every
executor wake-up can delay a servo sample: a pair of sites held a period p99 of 1.07 ms in
processes against 2.36 ms in threads (``make bench``, 2 cores; docs/performance.md). The
controller therefore starts ``serve`` in a process of its own (``pd_teleop.child``), which
builds the ``SiteIO`` on a node ``<controller>_servo`` in the same namespace (its executor
serves only its parameter services, which ``ros2 param list`` asks for); its main thread
waits on the pipe. The controller keeps its parameters, services, the guard and
``/diagnostics``.

Messages (frozen dataclasses): to the process ``Configure`` (the whole new snapshot),
``Hold``, ``Release``, ``Wrench`` (applied at the start of the next sample, not answered),
``PinsQuery`` and ``StatusQuery`` (answered within ``ANSWER_TIMEOUT`` by ``Answer``), and
``Close``; from it ``Ready`` or ``Failed`` at start-up, ``Answer`` and ``Closed``, each with
the events the real-time side logged since the last message (at most ``LOG_BACKLOG``; the
controller logs them as its own).

Failure and shutdown. The process leaves zero torque on the device and exits on ``Close``,
a broken pipe (the controller died, even by SIGKILL) or SIGTERM. A controller silent for
``SILENCE_HOLD`` (frozen: no intruder check, no guard) holds the coupling off
(``Cause.CONTROLLER_SILENT``) until ``~/engage``. A shutdown signal stops the coupling
through a flag in shared memory, read each sample; SIGINT is ignored (a Ctrl-C reaches the
whole process group: the controller stops the coupling, then closes the process). A failed
servo loop (zero torque at once) is reported in the next ``Answer``; a process that died or
does not answer is a failed servo loop for the controller, which then exits.
"""
import collections
import contextlib
import os
import signal
import threading
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_for
from typing import Optional

from pd_teleop.child import Child, ChildError
from pd_teleop.params import Table, values_of
from pd_teleop.site import Cause

ANSWER_TIMEOUT = 2.5    #: a query unanswered this long is a failed real-time process [s]
START_TIMEOUT = 60.0    #: the process's start-up (imports, model, device) at most [s]
CLOSE_TIMEOUT = 5.0     #: its zero torque and exit at most, then it is terminated [s]
LOG_BACKLOG = 200       #: events kept between two messages (older ones dropped, counted)
#: no message from the controller for this long holds the coupling off (its diagnostics ask
#: once a second; a frozen controller checks no intruder and no guard) [s]
SILENCE_HOLD = 3.0


@dataclass(frozen=True)
class Start:
    """What the process is started with: the controller's table and snapshot values, where its
    node lives, the controller's process-wide ``--ros-args`` (``startup.process_ros_args``),
    the resolved topic names (``SiteIO``'s) and the URDF paths."""

    table: Table
    values: dict
    node_name: str
    namespace: str
    domain_id: int
    ros_args: tuple
    topics: dict
    urdf: str
    peer_urdf: str


@dataclass(frozen=True)
class Configure:
    values: dict          #: the whole new snapshot's values


@dataclass(frozen=True)
class Hold:
    cause: Cause
    detail: str


@dataclass(frozen=True)
class Release:
    pin: Optional[bytes]        #: the peer poses' sender to pin (None: the next one)
    link_pin: Optional[bytes]   #: the peer link packets'


@dataclass(frozen=True)
class Wrench:
    w: tuple              #: [f; m] at the end-effector, world frame [N, N m]


@dataclass(frozen=True)
class PinsQuery:
    names: dict           #: {gid: node name} of the peer topics' publishers


@dataclass(frozen=True)
class StatusQuery:
    pass


@dataclass(frozen=True)
class Close:
    pass


@dataclass(frozen=True)
class Ready:
    info: dict
    events: tuple


@dataclass(frozen=True)
class Failed:
    text: str
    events: tuple = ()


@dataclass(frozen=True)
class Answer:
    value: object
    events: tuple


@dataclass(frozen=True)
class Closed:
    events: tuple


class _Events:
    """The real-time side's log lines, appended by any thread, drained into each message."""

    def __init__(self):
        self._q, self._dropped = collections.deque(), collections.deque()

    def log(self, level, text):
        if len(self._q) >= LOG_BACKLOG:
            self._dropped.append(1)
        else:
            self._q.append((level, text))

    def drain(self):
        out = []
        while self._q:
            out.append(self._q.popleft())
        n = 0
        while self._dropped:
            n += self._dropped.popleft()
        if n:
            out.append(('warn', f'real-time process: {n} events dropped (more than '
                                f'{LOG_BACKLOG} between two messages)'))
        return tuple(out)


def serve(conn, start, stop_flag):
    """The process's main: the ``SiteIO`` on a node of its own until told to close (module
    docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # SIGTERM sets a flag and wakes the loop (a self-pipe): an exception raised by a handler
    # could land anywhere, even in the close below, and skip it
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    terminated = []

    def on_sigterm(signum, frame):
        terminated.append(signum)
        with contextlib.suppress(OSError):
            os.write(wake_w, b'x')
    signal.signal(signal.SIGTERM, on_sigterm)
    os.environ['FASTDDS_BUILTIN_TRANSPORTS'] = start.values['servo_transports']
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from pd_teleop.ros.site_io import SiteIO
    from pd_teleop.ros.startup import StartupError
    from pd_teleop.servo import raise_this_thread
    events = _Events()
    rclpy.init(args=['controller_servo', '--ros-args', *start.ros_args] if start.ros_args else [],
               domain_id=start.domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(start.node_name, namespace=start.namespace)
    executor = SingleThreadedExecutor()          # the node's parameter services only
    executor.add_node(node)
    services = threading.Thread(target=executor.spin, name='parameter-services', daemon=True)
    services.start()
    site = None
    try:
        try:
            site = SiteIO(node, start.table, start.table.snapshot(**start.values), start.topics,
                          start.urdf, start.peer_urdf, events.log, stop_flag=stop_flag)
            site.start()
        except StartupError as exc:
            conn.send(Failed(str(exc), events.drain()))
            return
        except Exception as exc:  # noqa: BLE001 - any start-up failure, as one line
            conn.send(Failed(f'real-time process: {type(exc).__name__}: {exc}', events.drain()))
            return
        # this thread answers the controller (its executor waits on it): raised as the
        # controller's executor is (``executor_priority``), below the servo thread
        main = raise_this_thread(start.values['executor_priority'])
        conn.send(Ready(dict(site.info(), main_scheduling=main), events.drain()))
        _serve(conn, site, events, terminated, wake_r)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)   # a second SIGTERM: the close goes on
        if site is not None:
            site.close()                         # zero torque, device stopped
        executor.shutdown(timeout_sec=1.0)
        services.join(1.0)
        clean = not services.is_alive()          # else rclpy is still in use by that thread
        if clean:
            node.destroy_node()
            rclpy.try_shutdown()
        with contextlib.suppress(OSError, ValueError):
            conn.send(Closed(events.drain()))
        if not clean:       # the interpreter's exit would destroy Fast DDS under that thread
            os._exit(0)
        os.close(wake_r)
        os.close(wake_w)


def _serve(conn, site, events, terminated, wake_r):
    """Take the controller's messages until ``Close``, a broken pipe or SIGTERM."""
    silent, heard = False, False             # the watch starts with the first message
    while not terminated:
        try:
            ready = wait_for([conn, wake_r], SILENCE_HOLD if heard else None)
            if terminated:
                return
            if not ready:                    # the controller froze: no checks run
                if not silent:
                    site.hold(Cause.CONTROLLER_SILENT, f'for {SILENCE_HOLD:g} s (frozen?)')
                    events.log('error', f'real-time process: no word from the controller for '
                               f'{SILENCE_HOLD:g} s: coupling held (~/engage re-engages)')
                    silent = True
                continue
            if conn not in ready:
                continue
            silent, heard = False, True
            msg = conn.recv()
        except (EOFError, OSError):          # the controller is gone
            return
        try:
            if isinstance(msg, Configure):
                site.configure(msg.values)
            elif isinstance(msg, Hold):
                site.hold(msg.cause, msg.detail)
            elif isinstance(msg, Release):
                site.release(msg.pin, msg.link_pin)
            elif isinstance(msg, Wrench):
                site.wrench(msg.w)
            elif isinstance(msg, PinsQuery):
                conn.send(Answer(site.pins(msg.names), events.drain()))
            elif isinstance(msg, StatusQuery):
                conn.send(Answer(site.status(), events.drain()))
            elif isinstance(msg, Close):
                return
            else:
                events.log('error', f'real-time process: unknown message {msg!r}')
        except ValueError as exc:
            events.log('error', f'real-time process: {type(msg).__name__} refused: {exc}')


class SiteProcessError(RuntimeError):
    """The real-time process died, did not answer in time, or failed to start."""


class SiteProcess:
    """The controller's handle on its real-time process (module docstring): start, the
    ``Start``; log(level, text), its events. StartupError (one line) if it does not start."""

    def __init__(self, start, log):
        import multiprocessing

        from pd_teleop.ros.startup import StartupError
        self.log = log
        self._lock = threading.Lock()          # the executor's queries and messages
        #: set by a shutdown signal, read by the servo thread each sample (no pipe, no lock)
        self._stop = multiprocessing.get_context('spawn').RawValue('b', 0)
        self.child = Child(serve, (start, self._stop), name=f'{start.values["role"]}-realtime',
                           death_signal=signal.SIGTERM)
        try:
            reply = self._receive(START_TIMEOUT)
        except SiteProcessError as exc:
            self.close()
            raise StartupError(f'real-time process: {exc}') from exc
        except BaseException:                  # Ctrl-C while it starts
            self.close()
            raise
        if not isinstance(reply, Ready):
            self.close()
            raise StartupError(reply.text)
        self.info = dict(reply.info, pid=self.child.pid)

    def _receive(self, timeout):
        try:
            reply = self.child.receive(timeout)
        except ChildError as exc:
            raise SiteProcessError(str(exc)) from exc
        for level, text in reply.events:
            self.log(level, text)
        return reply

    def _send(self, msg):
        try:
            self.child.send(msg)
        except ChildError as exc:
            raise SiteProcessError(str(exc)) from exc

    def send(self, msg):
        """A one-way message (``Configure``, ``Hold``, ``Release``, ``Wrench``)."""
        with self._lock:
            self._send(msg)

    def configure(self, snapshot):
        self.send(Configure(values_of(snapshot)))

    def query(self, msg):
        """The answer to a ``PinsQuery`` or ``StatusQuery``."""
        with self._lock:
            self._send(msg)
            reply = self._receive(ANSWER_TIMEOUT)
        if not isinstance(reply, Answer):
            raise SiteProcessError(f'the real-time process answered {reply!r}')
        return reply.value

    def stop_coupling(self):
        """Shutdown signalled (signal thread): zero torque from the next sample on (a flag in
        shared memory: never waits behind a query)."""
        self._stop.value = 1

    def close(self):
        """Zero torque and the process's exit (at most ``CLOSE_TIMEOUT``), else SIGTERM."""
        self._stop.value = 1
        with self._lock:
            taken = self.child.close(Close(), CLOSE_TIMEOUT, done=lambda m: isinstance(m, Closed))
        for msg in taken:
            for level, text in getattr(msg, 'events', ()):
                self.log(level, text)
        if self.child.ended != 'closed':
            self.log('warn' if self.child.ended == 'terminated' else 'error',
                     f'real-time process (pid {self.child.pid}) did not close in '
                     f'{CLOSE_TIMEOUT:g} s: {self.child.ended}, exit code '
                     f'{self.child.proc.exitcode}')
