"""Device back-ends of a site behind one interface (``pd_teleop.devices.base.Device``).

* ``mujoco_sim.MujocoDevice``: a simulated PHANTOM (MuJoCo), in-process;
* ``topic.TopicDevice``: a driver node in another process (JointState topics);
* ``openhaptics.PhantomDevice``: the hardware through OpenHaptics (``hd_api`` binding).

Only ``base`` is imported here: each back-end pulls its own dependencies (mujoco, rclpy,
libHD.so) when it is chosen.
"""
from .base import Device, DeviceError, check_torques

__all__ = ['Device', 'DeviceError', 'check_torques']
