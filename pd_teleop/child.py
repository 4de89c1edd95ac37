"""A child process that serves its parent over a pipe: the one helper of every child process.

The site's real-time process (``pd_teleop.ros.site_process``) and the guard's analysis
(``pd_teleop.guard.AnalysisProcess``) both run as a ``Child``: spawned (``multiprocessing``
'spawn': a fork of a process with DDS threads is not safe), ``main(conn, *args)`` in the
child with the child's end of a ``multiprocessing`` pipe, typed messages (frozen
dataclasses) both ways. The child dies with its parent, even a SIGKILLed one
(``die_with_parent``: Linux's PR_SET_PDEATHSIG), so no child outlives its site.

``send`` is one way; ``receive(timeout)`` waits for the child's next message, in short steps
so that ``abort()`` (another thread's shutdown) ends the wait. ``close`` sends the closing
message and waits; a child that does not answer (stopped, stuck) gets SIGTERM and SIGCONT
(a stopped child runs its handler), then SIGKILL. No ROS here.
"""
import ctypes
import multiprocessing
import os
import signal
import time

PR_SET_PDEATHSIG = 1


def die_with_parent(sig=signal.SIGKILL):
    """In a child: the kernel sends ``sig`` when the parent thread that started it ends
    (also a ``subprocess.Popen`` preexec_fn). Best effort off Linux."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        pass


class ChildError(RuntimeError):
    """The child died, closed its pipe, or did not answer in time."""


def _bootstrap(main, conn, args, death_signal):
    die_with_parent(death_signal)
    main(conn, *args)


class Child:
    """``main(conn, *args)`` in a spawned process of its own (module docstring).

    name: the process's name (in ``ps``); death_signal: what the child gets when its parent
    dies (SIGTERM lets it run its own shutdown, SIGKILL does not wait).
    """

    def __init__(self, main, args=(), name='pd_teleop-child', death_signal=signal.SIGKILL):
        ctx = multiprocessing.get_context('spawn')
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_bootstrap, args=(main, child, tuple(args), death_signal),
                                name=name, daemon=True)
        self.proc.start()
        child.close()
        self.ended = None   #: how ``close`` ended it: 'closed', 'terminated' or 'killed'

    @property
    def pid(self):
        return self.proc.pid

    def _gone(self, what):
        code = self.proc.exitcode
        return ChildError(f'{what} (pid {self.proc.pid}'
                          + (')' if code is None else f', exit code {code})'))

    def send(self, msg):
        """One message to the child; ChildError if it is gone."""
        try:
            self._conn.send(msg)
        except (OSError, ValueError) as exc:
            raise self._gone('the child process is gone') from exc

    def receive(self, timeout, abort=None):
        """The child's next message within ``timeout`` [s]; ChildError if none came, the pipe
        closed, or ``abort()`` became true meanwhile."""
        end = time.monotonic() + timeout
        while not self._conn.poll(min(0.1, max(0.0, end - time.monotonic()))):
            if abort is not None and abort():
                raise ChildError('aborted')
            if time.monotonic() >= end:
                raise self._gone(f'no answer from the child process in {timeout:g} s'
                                 + ('' if self.proc.is_alive() else '; it exited'))
        try:
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._gone('the child process closed its pipe') from exc

    def close(self, message=None, timeout=5.0, done=lambda msg: True):
        """Send ``message`` (None: none), take the child's messages until ``done(msg)`` or
        ``timeout``; then SIGTERM (and SIGCONT), then SIGKILL. Returns the messages taken."""
        taken = []
        if message is not None and self.proc.is_alive():
            try:
                self.send(message)
                while True:
                    msg = self.receive(timeout)
                    taken.append(msg)
                    if done(msg):
                        break
            except ChildError:
                pass
        self.proc.join(1.0 if message is not None else 0.0)
        self.ended = 'closed'
        if self.proc.is_alive():
            self.ended = 'terminated'
            self.proc.terminate()
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            self.proc.join(timeout)
        if self.proc.is_alive():
            self.ended = 'killed'
            self.proc.kill()
            self.proc.join(2.0)
        self._conn.close()
        return taken
