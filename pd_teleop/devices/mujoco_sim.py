"""The MuJoCo device back-end: one simulated PHANTOM with its physical surroundings.

Used in-process by the ``controller`` node (``device:=mujoco``) and by the ``sim_device``
driver node. The physics advances in ``sync(dt)``, so the simulated time is the number of
servo samples times dt (lock-step with the loop that drives it).

The surroundings are switched by the owner at run time:

* the simulated human (``set_human``): a spring-damper hand that grasps the stylus where it
  is and follows a scripted path for ``duration`` seconds (``pd_teleop_sim.human``);
* a stiff wall (``set_wall``) for the remote environment ``u_e``;
* an external wrench (``set_external_wrench``), e.g. from a ``WrenchStamped`` topic, added
  to the hand's, held until replaced or until ``external_timeout`` seconds of simulated time
  pass without a new one (a silent publisher does not keep pushing).

All wrenches are [f; m] (6,) [N, N m] in the site's world frame, applied at the ``ee`` point.

With ``concurrent=True`` (an option; the nodes leave it off) ``sync`` starts the sample's physics in a thread of
the device's own and returns; the next ``read_positions`` (or ``sync``, ``stop``, or a read of
the simulated state) waits for it. A real arm moves while its controller computes; so does
this one, in the time the servo thread would otherwise sleep (MuJoCo's ``mj_step`` releases
the interpreter lock). The numbers are those of ``concurrent=False``: the same calls on the
same data in the same order, only not in the servo thread. The thread is started by the first
``sync``, from the servo thread, so it inherits that thread's scheduling; under SCHED_FIFO
it then steps one priority below (at priority 1: at 1), so another site's servo thread on
the same core preempts it (its own servo thread is asleep or waiting for it).
"""
import os
import threading
from dataclasses import replace

import numpy as np

from pd_teleop.defaults import PHYSICS_DT
from pd_teleop.devices.base import Device, DeviceError

from pd_teleop_sim.arm import MujocoArm
from pd_teleop_sim.human import HandParameters, SimulatedHand, Wall


class MujocoDevice(Device):
    """A simulated arm behind the ``Device`` interface.

    Parameters
    ----------
    scene : MuJoCo scene file name (``pd_teleop_sim.models.LOCAL_SCENE`` / ``REMOTE_SCENE``).
    q0 : (6,) initial joint positions [rad] (URDF convention), at rest.
    physics_dt : MuJoCo time step [s] (default ``PHYSICS_DT``, the continuous plant); the servo
        period must be a multiple of it.
    friction : keep the devices' damping and Coulomb friction.
    external_timeout : an external wrench older than this (simulated time) is dropped [s].
    torque_limits : keep the actuators' torque ranges (False: unlimited, for analysis).
    concurrent : integrate each sample's physics in a thread of its own (module docstring).
    """

    def __init__(self, scene, q0, physics_dt=PHYSICS_DT, friction=True, external_timeout=0.1,
                 torque_limits=True, concurrent=False):
        self.sim = MujocoArm(scene, timestep=physics_dt, friction=friction,
                             torque_limits=torque_limits)
        self.nq = self.sim.nq
        self.torque_limit = self.sim.torque_limit.copy()
        self.sim.set_positions(q0)
        self.external_timeout = float(external_timeout)
        self._hand = None
        self._wall = None
        self._external = (np.zeros(6), -np.inf)   # (wrench, simulated time received)
        self._started = False
        self.u_h = np.zeros(6)   #: hand + external wrench applied during the last sample
        self.u_e = np.zeros(6)   #: environment wrench u_e of the last sample
        self.concurrent = bool(concurrent)
        self._stepper = None
        self._lock = threading.Lock()     # the stepper's life and _started: sync against stop

    @property
    def time(self):
        """Simulated time [s]."""
        self._settle(raise_error=False)
        return float(self.sim.data.time)

    def _settle(self, raise_error=True):
        """Wait for the physics a concurrent ``sync`` started. What that step raised is raised
        here by the next read, write or sync (``raise_error``; kept until then otherwise)."""
        stepper = self._stepper
        if stepper is not None:
            stepper.wait(raise_error)

    def start(self):
        self._started = True

    def read_positions(self):
        if not self._started:
            raise DeviceError('MuJoCo device not started')
        self._settle()
        return self.sim.read_positions()

    def write_torques(self, tau):
        if not self._started:
            raise DeviceError('MuJoCo device stopped: no torque accepted')
        self._settle()
        with self._lock:                             # never after a stop() of another thread
            if not self._started:
                raise DeviceError('MuJoCo device stopped: no torque accepted')
            self.sim.write_torques(tau)              # validates count and finiteness

    def stop(self):
        """Zero torque and no more samples; waits for a step under way. Any thread, any times."""
        with self._lock:
            self._started = False         # a sync racing this one now refuses to step
            stepper = self._stepper
            if stepper is not None:
                stepper.close()           # waits (bounded) for a step under way; never raises
            self._stepper = None
            self.sim.data.ctrl[:] = 0.0

    def kinetic_energy(self):
        self._settle(raise_error=False)
        return self.sim.kinetic_energy()

    # --- surroundings ---------------------------------------------------------------------
    def set_human(self, active, duration=18.0, params=None):
        """Grasp now and follow the scripted path for ``duration`` s (active), or let go."""
        if not active:
            self._hand = None
            return
        if not (np.isfinite(duration) and duration > 0):
            raise ValueError(f'human duration must be > 0 [s], got {duration}')
        t = self.time
        self._hand = SimulatedHand(replace(params or HandParameters(), t_on=t, t_off=t + duration))

    @property
    def human_active(self):
        return self._hand is not None and self.time < self._hand.P.t_off

    def set_wall(self, active, point=(0.06, 0.0, 0.0), normal=(-1.0, 0.0, 0.0)):
        """Switch the wall on (a plane through ``point`` facing ``normal``) or off."""
        self._wall = Wall(point=tuple(point), normal=tuple(normal)) if active else None

    def set_external_wrench(self, wrench):
        """Push with wrench (6,) [N, N m] from now on (world frame, at ``ee``)."""
        w = np.asarray(wrench, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f'external wrench must be 6 finite values [N, N m], got {wrench!r}')
        self._external = (w, self.time)

    def ee_pose(self):
        """(p (3,) [m], xi (4,)) of the ``ee`` site: the true pose, for the surroundings."""
        self._settle(raise_error=False)
        d, s = self.sim.data, self.sim.ee_site
        return d.site_xpos[s].copy(), self.sim.ee_quaternion()

    def sync(self, dt):
        """Apply the surroundings' wrenches for this sample and advance the physics by dt."""
        if not self._started:
            raise DeviceError('MuJoCo device not started')
        self._settle()
        t = self.time
        u_h = np.zeros(6)
        if self._hand is not None or self._wall is not None:
            p, xi = self.ee_pose()
            twist = self.sim.ee_twist()
            if self._hand is not None:
                u_h += self._hand.wrench(t, p, xi, twist)
            self.u_e = self._wall.u_e(p, twist) if self._wall is not None else np.zeros(6)
        else:
            self.u_e = np.zeros(6)
        w, t_w = self._external
        if t - t_w <= self.external_timeout:
            u_h += w
        self.u_h = u_h
        self.sim.apply_ee_wrench(u_h - self.u_e)
        if not self.concurrent:
            self.sim.step(dt)
            return
        with self._lock:
            if not self._started:         # stopped meanwhile (another thread)
                raise DeviceError('MuJoCo device stopped')
            if self._stepper is None:
                self._stepper = _Stepper(lambda dt: self.sim.step(dt))
            self._stepper.start(dt)


class _Stepper:
    """A thread that runs ``step(dt)`` when started; ``wait`` for it to finish.

    One step at a time: ``start`` after ``wait``. An exception of the step is kept and raised
    by the next ``wait`` that asks for it (so by the device call after it), as a synchronous
    step would have raised it one call earlier. A step that does not end within ``timeout``
    seconds makes ``wait`` raise DeviceError (the loop then fails, and the torque is zeroed)
    instead of blocking the servo thread for ever.
    """

    timeout = 2.0   #: longest wait for one sample's physics [s], in slices of SLICE
    SLICE = 0.05

    def __init__(self, step):
        self._step = step
        self._go = threading.Lock()
        self._go.acquire()                # released by start()
        self._idle = threading.Event()
        self._idle.set()
        self._dt = None
        self._error = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name='mujoco-physics', daemon=True)
        self._thread.start()

    def start(self, dt):
        self.wait()
        self._dt = dt
        self._idle.clear()
        self._go.release()

    def wait(self, raise_error=True):
        # in slices: a process stopped and continued (SIGSTOP, a debugger) expires one slice,
        # not the whole timeout, while the step it interrupted still ends by itself
        for _ in range(int(self.timeout / self.SLICE)):
            if self._idle.wait(self.SLICE):
                break
        else:
            raise DeviceError(f'MuJoCo physics step did not end within {self.timeout:g} s')
        if raise_error and self._error is not None:
            exc, self._error = self._error, None
            raise exc

    def close(self):
        self._idle.wait(self.timeout)
        self._error = None
        self._closed = True
        try:
            self._go.release()            # the idle thread waits in acquire: it now exits
        except RuntimeError:              # released by a start it has not taken up yet
            pass
        self._thread.join(1.0)

    def _run(self):
        try:                              # one below the servo thread it inherited SCHED_FIFO from
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                priority = os.sched_getparam(0).sched_priority
                if priority > 1:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority - 1))
        except (OSError, AttributeError):
            pass
        while True:
            self._go.acquire()
            if self._closed:
                return
            try:
                self._step(self._dt)
            except Exception as exc:  # noqa: BLE001 - handed to the device's caller
                self._error = exc
            finally:
                self._idle.set()

