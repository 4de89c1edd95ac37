"""One simulated PHANTOM in MuJoCo: the device back-end of the simulation.

The arm is driven like the real device: read joint positions, write joint torques.
Velocities, the mass matrix and the end-effector twist are available for analysis only
(the energy of the proof, figures); the controller never reads them.

MuJoCo quaternions are (w, x, y, z), the package's order; positions are metres in the
site's world frame (the URDF's ``base_link``).
"""
import mujoco
import numpy as np

from pd_teleop.limits import check_torques
from pd_teleop.phantom_model import JOINT_NAMES

from .models import model_path


class SimulationWarning(RuntimeError):
    """MuJoCo raised a warning (instability, constraint overflow, bad values)."""


class MujocoArm:
    """A MuJoCo scene holding one 6-DoF arm with motor actuators and an ``ee`` site.

    scene: file name under the package's models (``scene_local.xml``); timestep [s]: the
    model's if None; integrator: MuJoCo's ('RK4', 'implicitfast', ...; None: the model's);
    friction: keep the joint damping and Coulomb friction; torque_limits: keep the actuators'
    torque ranges (False: unlimited, for analysis).
    """

    def __init__(self, scene, timestep=None, friction=True, torque_limits=True, integrator=None):
        self.model = mujoco.MjModel.from_xml_path(str(model_path(scene)))
        if integrator is not None:
            self.model.opt.integrator = getattr(mujoco.mjtIntegrator, 'mjINT_' + integrator.upper())
        self._wrench_applied = True        # qfrc_applied may hold a wrench (cleared on first use)
        if timestep is not None:
            if not (np.isfinite(timestep) and timestep > 0):
                raise ValueError(f'timestep must be > 0 [s], got {timestep}')
            self.model.opt.timestep = timestep
        if not friction:
            self.model.dof_damping[:] = 0.0
            self.model.dof_frictionloss[:] = 0.0
        if not torque_limits:
            self.model.actuator_ctrllimited[:] = 0
            self.model.jnt_actfrclimited[:] = 0
        if not (self.model.geom_contype.any() and self.model.geom_conaffinity.any()):
            # no geom pair can ever collide: skip the collision pipeline (same dynamics)
            self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        self.data = mujoco.MjData(self.model)
        names = tuple(mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_JOINT, i)
                      for i in range(self.model.njnt))
        if names != JOINT_NAMES:
            raise ValueError(f'{scene}: joints {names}, expected {JOINT_NAMES}')
        self.nq = self.model.nq
        self.ee_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, 'ee')
        self.ee_body = self.model.site_bodyid[self.ee_site]
        self.torque_limit = self.model.actuator_ctrlrange[:, 1].copy()
        self._M = np.zeros((self.nq, self.nq))
        self._jac = np.zeros((6, self.nq))        # [jacp; jacr] of the ee site
        self._jacp, self._jacr = self._jac[:3], self._jac[3:]
        self._quat = np.zeros(4)
        mujoco.mj_forward(self.model, self.data)

    def set_positions(self, q):
        """Place the arm at q (6,) [rad] at rest and recompute the kinematics."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f'expected {self.nq} finite joint positions, got {q!r}')
        self.data.qpos[:] = q
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def read_positions(self):
        """Joint positions q (6,) [rad] (what the encoders give)."""
        return self.data.qpos.copy()

    def write_torques(self, tau):
        """Command joint torques tau (6,) [N m]; refused (ValueError) unless finite."""
        self.data.ctrl[:] = check_torques(tau, self.nq)

    def apply_ee_wrench(self, wrench):
        """Apply an external wrench [f; m] (6,) [N, N m], world frame, at the ``ee`` point,
        until the next call replaces it."""
        if not any(wrench):                           # none (the usual case): nothing to apply
            if self._wrench_applied:
                self.data.qfrc_applied[:] = 0.0
                self._wrench_applied = False
            return
        self._wrench_applied = True
        self.data.qfrc_applied[:] = 0.0
        mujoco.mj_applyFT(self.model, self.data, np.asarray(wrench[:3], dtype=float),
                          np.asarray(wrench[3:], dtype=float), self.data.site_xpos[self.ee_site],
                          self.ee_body, self.data.qfrc_applied)

    def step(self, duration):
        """Advance the physics by ``duration`` seconds (a whole number of time steps)."""
        n = int(round(duration / self.model.opt.timestep))
        if n < 1 or abs(n * self.model.opt.timestep - duration) > 1e-9:
            raise ValueError(f'duration {duration} s is not a multiple of the time step '
                             f'{self.model.opt.timestep} s')
        mujoco.mj_step(self.model, self.data, n)
        # mj_step leaves site poses and M of the previous state: the position stage of
        # mj_forward brings them to the new one for the analysis reads
        mujoco.mj_fwdPosition(self.model, self.data)
        self.check_warnings()

    def check_warnings(self):
        """Raise SimulationWarning if MuJoCo has recorded any warning."""
        counts = self.data.warning.number
        if counts.any():
            i = int(np.flatnonzero(counts)[0])
            raise SimulationWarning(f'MuJoCo warning {mujoco.mjtWarning(i).name} '
                                    f'(count {counts[i]}) at t = {self.data.time:.4f} s')

    # --- analysis only (never used by the controller) -----------------------------------
    def at_joint_limit(self):
        """True if a joint is at or beyond its range (MuJoCo's limit constraint is active)."""
        q, r = self.data.qpos, self.model.jnt_range
        return bool(np.any((q <= r[:, 0]) | (q >= r[:, 1])))

    def kinetic_energy(self):
        """1/2 q_dot^T M(q) q_dot [J], with M including the rotor inertias (armature)."""
        mujoco.mj_fullM(self.model, self.data, self._M)
        v = self.data.qvel
        return 0.5 * v @ self._M @ v

    def ee_twist(self):
        """[v; omega] (6,) of the ``ee`` site in world coordinates [m/s, rad/s]."""
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.ee_site)
        return self._jac @ self.data.qvel

    def ee_quaternion(self):
        """Orientation xi (4,) [eta, beta], eta >= 0, of the ``ee`` site (a new array)."""
        mujoco.mju_mat2Quat(self._quat, self.data.site_xmat[self.ee_site])
        return -self._quat if self._quat[0] < 0.0 else self._quat.copy()
