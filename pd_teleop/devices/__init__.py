"""Device back-ends of a site behind one interface (``pd_teleop.devices.base.Device``).

* ``mujoco_sim.MujocoDevice``: a simulated PHANTOM (MuJoCo), in-process;
* ``openhaptics.PhantomDevice``: the hardware through OpenHaptics (``hd_api`` binding);
* ``pd_teleop.ros.topic_device.TopicDevice``: a driver node in another process (topics).

Only ``base`` is imported here: each back-end pulls its own dependencies (mujoco, rclpy,
libHD.so) when it is chosen.
"""
from .base import Device, DeviceError

__all__ = ['Device', 'DeviceError']
