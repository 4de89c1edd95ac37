"""The MuJoCo back-end built from the node's parameters, and kept in step with them."""
from geometry_msgs.msg import WrenchStamped

from pd_teleop.ros.conversions import msg_to_wrench
from pd_teleop.ros.qos import QOS_LATEST


class SimulatedSurroundings:
    """Builds the MuJoCo device from the parameters and keeps it in step with them.

    ``apply(values)`` returns a callable applying live changes (human, wall) to the device;
    the owner runs it in the thread that steps the device. The WrenchStamped subscription
    validates each message and drops bad ones with a warning (nothing is applied); good ones
    go through ``pending`` (the owner's queue of work for that thread) too.
    """

    def __init__(self, node, values, period, pending):
        from ..devices.mujoco_sim import MujocoDevice
        ratio = period / values['physics_dt']
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"servo period {period} s is not a multiple of physics_dt "
                             f"{values['physics_dt']} s")
        self.node = node
        self.pending = pending
        self.device = MujocoDevice(values['model'], values['q0'], physics_dt=values['physics_dt'],
                                   friction=values['friction'])
        self.values = dict(values)
        self.apply(values)()
        node.create_subscription(WrenchStamped, values['human_wrench_topic'], self._on_wrench,
                                 QOS_LATEST)
        self.rejected_wrenches = 0

    def apply(self, changes):
        self.values.update(changes)
        v, dev = self.values, self.device

        def run():
            if 'human' in changes or 'human_duration' in changes:
                dev.set_human(v['human'], v['human_duration'])
            if {'wall', 'wall_point', 'wall_normal'} & changes.keys():
                dev.set_wall(v['wall'], v['wall_point'], v['wall_normal'])
        return run

    def _on_wrench(self, msg):
        try:
            w = msg_to_wrench(msg)
        except ValueError as exc:
            self.rejected_wrenches += 1
            self.node.get_logger().warn(f'human wrench ignored: {exc}', throttle_duration_sec=1.0)
            return
        self.pending.put(lambda: self.device.set_external_wrench(w))
