"""The MuJoCo device back-end: one simulated PHANTOM with its physical surroundings.

Used in-process by the ``controller`` node (``device:=mujoco``) and by ``sim_device``. The
physics advances in ``sync(dt)``: lock-step with the loop that drives it. The owner switches
the surroundings at run time:

* the simulated human (``set_human``): a spring-damper hand that grasps the stylus where it
  is and follows a scripted path for ``duration`` seconds (``pd_teleop_sim.human``);
* a stiff wall (``set_wall``) for the remote environment ``u_e``;
* an external wrench (``set_external_wrench``, e.g. from a topic) added to the hand's, held
  until replaced or for ``external_timeout`` s of simulated time (a silent publisher stops).

All wrenches are [f; m] (6,) [N, N m] in the site's world frame, applied at the ``ee`` point.
"""
from dataclasses import replace

import numpy as np

from pd_teleop.defaults import PHYSICS_DT, PHYSICS_INTEGRATOR
from pd_teleop.devices.base import Device, DeviceError

from pd_teleop_sim.arm import MujocoArm
from pd_teleop_sim.human import HandParameters, SimulatedHand, Wall


class MujocoDevice(Device):
    """A simulated arm behind the ``Device`` interface.

    scene: MuJoCo scene file (``pd_teleop_sim.models.LOCAL_SCENE``); q0 (6,) [rad]: initial
    joint positions, at rest; physics_dt [s]: MuJoCo's step (the servo period a multiple of
    it); friction, torque_limits: as ``MujocoArm``'s; external_timeout [s, simulated]: an
    external wrench older than this is dropped.
    """

    def __init__(self, scene, q0, physics_dt=PHYSICS_DT, friction=True, external_timeout=0.1,
                 torque_limits=True, integrator=PHYSICS_INTEGRATOR):
        self.sim = MujocoArm(scene, timestep=physics_dt, friction=friction,
                             torque_limits=torque_limits, integrator=integrator)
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

    @property
    def time(self):
        """Simulated time [s]."""
        return float(self.sim.data.time)

    def start(self):
        self._started = True

    def read_positions(self):
        if not self._started:
            raise DeviceError('MuJoCo device not started')
        return self.sim.read_positions()

    def write_torques(self, tau):
        if not self._started:
            raise DeviceError('MuJoCo device stopped: no torque accepted')
        self.sim.write_torques(tau)                  # validates count and finiteness

    def stop(self):
        self.sim.data.ctrl[:] = 0.0
        self._started = False

    def kinetic_energy(self):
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
        d, s = self.sim.data, self.sim.ee_site
        return d.site_xpos[s].copy(), self.sim.ee_quaternion()

    def sync(self, dt):
        """Apply the surroundings' wrenches for this sample and advance the physics by dt."""
        if not self._started:
            raise DeviceError('MuJoCo device not started')
        t = self.time
        u_h, self.u_e = np.zeros(6), np.zeros(6)
        if self._hand is not None or self._wall is not None:
            p, xi = self.ee_pose()
            twist = self.sim.ee_twist()
            if self._hand is not None:
                u_h += self._hand.wrench(t, p, xi, twist)
            if self._wall is not None:
                self.u_e = self._wall.u_e(p, twist)
        w, t_w = self._external
        if t - t_w <= self.external_timeout:
            u_h += w
        self.u_h = u_h
        self.sim.apply_ee_wrench(u_h - self.u_e)
        self.sim.step(dt)

