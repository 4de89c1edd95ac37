"""The device back-end interface of a site: read joint positions, write joint torques.

A controller owns one back-end (``mujoco`` in-process, ``topic`` for a separate driver
node, ``phantom`` for the hardware) and calls, from its servo thread only:

    start()                 once, before the first sample
    read_positions()        -> q (n,) [rad], URDF convention (pd_teleop.phantom_model)
    write_torques(tau)      tau (n,) [N m], within ``torque_limit``
    sync(dt)                end of a servo sample of dt seconds (a simulator advances)
    stop()                  zero torque, release the device; safe to call twice

and declares what it can do beyond that (defaults here, overridden where it can):

    servo_loop(period, tick, ...)  the loop that calls tick each sample: a ``ServoLoop``
                            thread, or the device's own (the PHANTOM's HD servo callback)
    kinetic_energy()        1/2 q_dot^T M q_dot [J] (a simulator knows it), else NaN
    reference_position()    the device's own end-effector point [m], world axes, to check
                            the URDF kinematics against (the PHANTOM's HD transform), else None
    loop_lag                samples from a reading to the first sample its torque drives (0:
                            in-process; 1: a driver over topics; ``stability.LoopConfig.lag_l``)

``read_positions`` raises ``DeviceError`` when the device cannot give a valid reading
(not started, no data, stale data, a fault); the controller then commands zero torque and
stops publishing its pose, so the peer decouples.
"""
from pd_teleop.limits import check_torques


class DeviceError(RuntimeError):
    """The device cannot be read or driven (missing, stale, faulted)."""


class Device:
    """Base class of the back-ends; see the module docstring for the call sequence."""

    nq = 6
    #: (n,) joint torque limits of the actuators [N m]
    torque_limit = None

    def start(self):
        pass

    def read_positions(self):
        raise NotImplementedError

    def write_torques(self, tau):
        raise NotImplementedError

    def sync(self, dt):
        pass

    def stop(self):
        pass

    def servo_loop(self, period, tick, name='servo', on_error=None, priority=0, spin=0.0):
        """The loop that calls ``tick(n, t_ns)`` every ``period`` seconds (not started);
        ``spin`` [s]: ``ServoLoop``'s busy wait before each deadline."""
        from pd_teleop.servo import ServoLoop
        return ServoLoop(period, tick, name=name, on_error=on_error, priority=priority, spin=spin)

    def kinetic_energy(self):
        """1/2 q_dot^T M q_dot [J] where the back-end knows it (a simulator), else NaN."""
        return float('nan')

    def reference_position(self):
        """The device's own measurement of the end-effector point (3,) [m], or None."""
        return None

    loop_lag = 0

    def check_torques(self, tau):
        """tau as a float (nq,) array; ValueError on a wrong count or a non-finite value."""
        return check_torques(tau, self.nq)

