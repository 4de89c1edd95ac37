"""The servo side in a process of its own (``servo_process:=true``), and the handle on it.

A servo loop in a thread beside the controller's executor (``servo_process:=false``) shares
one interpreter lock with it, so every executor wake-up (parameter services, diagnostics,
the graph check, discovery) can delay a servo sample. With ``servo_process:=true`` (the
default) the node starts ``serve`` in a process of its own instead (``multiprocessing``, spawned: a fork of a
process with DDS threads is not safe). That process builds the ``SiteServo`` (device,
``SiteCore``, pose and link exchange, state topics) on a node of its own,
``<controller>_servo`` in the same namespace, whose executor serves only its parameter
services (no parameters of its own but ``use_sim_time``; ``ros2 param list`` asks every
node): its main thread waits on the pipe from the controller. The controller keeps its
parameters, services, the guard and ``/diagnostics``, and talks to it through
``ServoChild``, which has ``SiteServo``'s calls:

    command(name, *args)   sent, not answered (applied at the start of the next sample)
    snapshot(), graph_view(names)   answered within ``ANSWER_TIMEOUT`` or ServoProcessError

with the events the servo side logged since the last answer (at most ``LOG_BACKLOG``;
the controller logs them as its own).

Failure and shutdown. The child leaves zero torque on the device and exits when:
the controller says ``close``; the pipe breaks (the controller died, even by SIGKILL);
SIGTERM (``multiprocessing`` terminating it). A controller that says nothing for
``SILENCE_HOLD`` (frozen: no intruder check, no guard) holds the coupling off until
``~/engage``. A shutdown signal stops the coupling through a flag in shared memory, read
each sample. SIGINT is ignored: a Ctrl-C reaches the
whole process group, and the controller, which also gets it, stops the coupling first
(``stop``) and then closes the child. A failed servo loop (zero torque at once) is reported
in the next snapshot; a child that died or does not answer is a failed servo loop for the
controller, which then exits.
"""
import collections
import multiprocessing
import os
import signal
import threading
from multiprocessing.connection import wait as wait_for

ANSWER_TIMEOUT = 2.0    #: a query unanswered this long is a failed servo process [s]
START_TIMEOUT = 60.0    #: the child's start-up (imports, model, device) at most [s]
STALL_GRACE = 0.5      #: the wait after that timeout, for an answer delayed by a stall [s]
CLOSE_TIMEOUT = 5.0     #: the child's zero torque and exit at most, then it is killed [s]
LOG_BACKLOG = 200       #: events kept between two answers (older ones dropped, counted)
#: no message from the controller for this long holds the coupling off (its diagnostics ask
#: once a second; a frozen controller checks no intruder and no guard) [s]
SILENCE_HOLD = 3.0


class ServoProcessError(RuntimeError):
    """The servo process died, did not answer in time, or failed to start."""


def serve(conn, cfg, stop_flag=None):
    """The child's main: the servo side on a node of its own until told to close (module
    docstring). cfg: ``SiteServo``'s, plus node_name, namespace, domain_id and transports
    (Fast DDS's ``FASTDDS_BUILTIN_TRANSPORTS`` for this process: ``servo_transports``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # SIGTERM sets a flag and wakes the loop (a self-pipe): an exception raised by a handler
    # could land anywhere, even in the close below, and skip it (Fast DDS then destroyed at
    # the interpreter's exit: std::terminate)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    terminated = []

    def on_sigterm(signum, frame):
        terminated.append(signum)
        try:
            os.write(wake_w, b'x')
        except OSError:
            pass
    signal.signal(signal.SIGTERM, on_sigterm)
    os.environ['FASTDDS_BUILTIN_TRANSPORTS'] = cfg['transports']   # read by the participant
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from pd_teleop.ros.site_servo import SiteServo
    from pd_teleop.servo import raise_this_thread
    from pd_teleop.ros.startup import StartupError

    events = collections.deque()        # appended by the servo thread, drained by this one
    dropped = collections.deque()       # one entry per event refused for a full backlog

    def log(level, text):
        if len(events) >= LOG_BACKLOG:
            dropped.append(1)
        else:
            events.append((level, text))

    def drain():
        out = []
        while True:
            try:
                out.append(events.popleft())
            except IndexError:
                break
        n = 0
        while True:
            try:
                n += dropped.popleft()
            except IndexError:
                break
        if n:
            out.append(('warn', f'servo process: {n} events dropped (more than {LOG_BACKLOG} '
                        'between two queries)'))
        return out

    def answer(kind, result=None):
        conn.send((kind, result, drain()))

    # the controller's process-wide --ros-args (log level, enclave: ``process_ros_args``)
    rclpy.init(args=['controller_servo', '--ros-args', *cfg['ros_args']] if cfg['ros_args'] else [],
               domain_id=cfg['domain_id'],
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(cfg['node_name'], namespace=cfg['namespace'])
    # an executor for the node's parameter services only (``ros2 param list`` asks every node;
    # the servo-thread subscriptions are in a group no executor runs): it sleeps in its wait
    # set, the interpreter lock released, unless a tool calls them
    from rclpy.executors import SingleThreadedExecutor
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    services = threading.Thread(target=executor.spin, name='parameter-services', daemon=True)
    services.start()
    side = None
    try:
        try:
            side = SiteServo(node, cfg, log,
                             on_error=lambda exc: log('fatal', f'servo loop failed: {exc}; '
                                                      'zero torque, stopping'),
                             stop_flag=stop_flag)
            side.start()
        except StartupError as exc:
            conn.send(('error', str(exc), []))
            return
        except Exception as exc:  # noqa: BLE001 - any start-up failure, as one line
            conn.send(('error', f'servo process: {type(exc).__name__}: {exc}', []))
            return
        # this thread answers the controller's queries (its executor waits on them): raised
        # as the controller's executor is (``executor_priority``), below the servo thread
        scheduling = raise_this_thread(cfg['executor_priority'])
        answer('ready', dict(side.info(), main_scheduling=scheduling))
        silent, heard = False, False             # the watch starts with the first query
        while not terminated:
            try:
                ready = wait_for([conn, wake_r], SILENCE_HOLD if heard else None)
                if terminated:
                    break
                if not ready:                    # the controller froze: no checks run
                    if not silent:
                        side.command('hold', f'no word from the controller for '
                                             f'{SILENCE_HOLD:g} s (frozen?)')
                        log('error', 'servo process: no word from the controller for '
                            f'{SILENCE_HOLD:g} s: coupling held (~/engage re-engages)')
                        silent = True
                    continue
                if conn not in ready:
                    continue
                silent, heard = False, True
                msg = conn.recv()
            except (EOFError, OSError):          # the controller is gone
                break
            if msg[0] == 'command':
                try:
                    side.command(msg[1], *msg[2], **msg[3])
                except ValueError as exc:
                    log('error', f'servo process: {exc}')
            elif msg[0] == 'query':
                answer('ok', getattr(side, msg[1])(*msg[2]))
            elif msg[0] == 'close':
                break
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)   # a second SIGTERM: the close goes on
        if side is not None:
            side.close()                         # zero torque, device stopped
        executor.shutdown(timeout_sec=1.0)
        services.join(1.0)
        clean = not services.is_alive()          # else rclpy is still in use by that thread
        if clean:
            node.destroy_node()
            rclpy.try_shutdown()
        try:
            conn.send(('closed', None, drain()))
        except (OSError, ValueError):
            pass
        if not clean:       # the interpreter's exit would destroy Fast DDS under that thread
            os._exit(0)
        os.close(wake_r)
        os.close(wake_w)


class ServoChild:
    """The controller's handle on its servo side in a process of its own (module docstring).

    cfg: as ``serve``'s; log(level, text): where the child's events go. StartupError (its
    one line) if the child does not start.
    """

    def __init__(self, cfg, log):
        from pd_teleop.ros.startup import StartupError
        self.log = log
        ctx = multiprocessing.get_context('spawn')
        self._conn, child = ctx.Pipe()
        self._lock = threading.Lock()          # the executor's queries and commands
        #: set by a shutdown signal, read by the servo thread each sample (no pipe, no lock)
        self._stop = ctx.RawValue('b', 0)
        self.proc = ctx.Process(target=serve, args=(child, cfg, self._stop), daemon=True,
                                name=f"{cfg['role']}-servo-process")
        self.proc.start()
        child.close()
        try:
            kind, result = self._answer(START_TIMEOUT)
        except ServoProcessError as exc:
            self.close()
            raise StartupError(f'servo process: {exc}') from exc
        except BaseException:                  # Ctrl-C while it starts
            self.close()
            raise
        if kind != 'ready':
            self.close()
            raise StartupError(result)
        self._info = result

    def info(self):
        return dict(self._info, pid=self.proc.pid)

    def _answer(self, timeout):
        # a second, short wait: after a stall of the whole machine (both processes stopped
        # while this one waited) the timeout has run out before the child could answer
        if not self._conn.poll(timeout) and not self._conn.poll(STALL_GRACE):
            raise ServoProcessError(f'no answer from the servo process (pid {self.proc.pid}) '
                                    f'in {timeout:g} s'
                                    + ('' if self.proc.is_alive() else
                                       f'; it exited with {self.proc.exitcode}'))
        try:
            kind, result, events = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise ServoProcessError(f'the servo process (pid {self.proc.pid}) closed its pipe '
                                    f'(exit code {self.proc.exitcode})') from exc
        for level, text in events:
            self.log(level, text)
        return kind, result

    def _send(self, msg):
        try:
            self._conn.send(msg)
        except (OSError, ValueError) as exc:
            raise ServoProcessError(f'the servo process (pid {self.proc.pid}) is gone '
                                    f'(exit code {self.proc.exitcode})') from exc

    def command(self, name, *args, **kwargs):
        with self._lock:
            self._send(('command', name, args, kwargs))

    def _query(self, name, *args):
        with self._lock:
            self._send(('query', name, args))
            kind, result = self._answer(ANSWER_TIMEOUT)
        if kind != 'ok':
            raise ServoProcessError(f'the servo process answered {kind!r} to {name}')
        return result

    def snapshot(self):
        return self._query('snapshot')

    def graph_view(self, names=None):
        return self._query('graph_view', names)

    def stop_coupling(self):
        """Shutdown signalled (signal thread): zero torque from the next sample on (a flag in
        shared memory: never waits behind a query)."""
        self._stop.value = 1

    def close(self):
        """Zero torque and the child's exit (at most ``CLOSE_TIMEOUT``); a child that does not
        answer (stopped, stuck) gets SIGTERM and SIGCONT, which run its zero-torque path,
        and is killed if even that does not end it."""
        self._stop.value = 1
        if self.proc.is_alive():
            try:
                with self._lock:
                    self._send(('close',))
                    while self._conn.poll(CLOSE_TIMEOUT):
                        kind, _, events = self._conn.recv()
                        for level, text in events:
                            self.log(level, text)
                        if kind == 'closed':
                            break
            except (ServoProcessError, EOFError, OSError, ValueError):
                pass
            self.proc.join(1.0)
        if self.proc.is_alive():
            self.log('error', f'servo process (pid {self.proc.pid}) did not close in '
                     f'{CLOSE_TIMEOUT:g} s; SIGTERM')
            self.proc.terminate()
            try:
                os.kill(self.proc.pid, signal.SIGCONT)   # a stopped child runs its SIGTERM
            except ProcessLookupError:
                pass
            self.proc.join(CLOSE_TIMEOUT)
            if self.proc.is_alive():
                self.log('error', f'servo process (pid {self.proc.pid}) killed')
                self.proc.kill()
                self.proc.join(2.0)
            else:
                self.log('warn', f'servo process (pid {self.proc.pid}) closed after SIGTERM, '
                         f'exit code {self.proc.exitcode}')
        self._conn.close()
