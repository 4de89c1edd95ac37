"""``device:=topic``: the controller drives a separate driver node over two topics.

    <joint_states_topic>     sensor_msgs/JointState in   positions [rad], URDF convention
    <effort_command_topic>   sensor_msgs/JointState out  effort [N m], names in model order

Both best effort, keep last 1 (``QOS_LATEST``). The servo thread takes the newest joint
state itself in ``read_positions`` (by name, ``conversions.joint_values``; a malformed one
is dropped, warned and counted), which raises ``DeviceError`` until a first state arrives
and when the newest is older than ``timeout`` s (this computer's monotonic clock).

Flapping: once lost, the device is back only after joint states without a gap longer than
``timeout`` for ``recovery`` seconds (a driver delivering in bursts under load is not
declared back and lost again every few samples). ``gaps``: the longest delivery gap, and
counts above 10, 20, 50 and 100 ms.

Loop lag (``loop_lag`` = 1, as the stability analysis models): each effort command's header
stamp is that of the joint state it answers, so the driver counts the lag of every sample
it drives (``servo.LoopLag``, on its ``/diagnostics``; ``docs/stability.md``).

Pinning: the first sender of joint states is pinned (``pd_teleop.pinning.SenderPin``); any
other's are refused (``rejected``, by cause) and, while they come, the device reads as lost;
only ``release`` (an explicit ``~/engage``) pins the publisher the graph then shows alone.
"""
import time

import numpy as np
from sensor_msgs.msg import JointState

from pd_teleop.devices.base import Device, DeviceError
from pd_teleop.pinning import SenderPin, gid_label
from pd_teleop.ros.conversions import joint_state_cdr, joint_values, stamp_ns
from pd_teleop.ros.graph import publishers_by_gid, sole_publisher
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rclpy_api import PolledSubscription


class TopicDevice(Device):
    GAP_BINS = (0.01, 0.02, 0.05, 0.1)   #: delivery gaps counted above these [s]
    loop_lag = 1

    def __init__(self, node, joint_names, torque_limit, joint_states_topic, effort_command_topic,
                 timeout, recovery=0.05):
        self.node = node
        self.joint_names = tuple(joint_names)
        self.nq = len(self.joint_names)
        self.torque_limit = np.asarray(torque_limit, dtype=float)
        self.timeout, self.recovery = float(timeout), float(recovery)
        self.rejected = {'malformed': 0, 'publisher': 0}   #: refused joint states, by cause
        self.gaps = {'max_s': 0.0, **{b: 0 for b in self.GAP_BINS}}
        self.losses = 0              #: times the device was declared lost after reading
        self._latest = None          # (q, monotonic receive time)
        self._stamp = 0              # header stamp of the newest state [ns] (echoed in commands)
        self._lost = False           # lost and not yet back (hysteresis)
        self._run_start = None       # reception time of the first state of the current run
        self._intruder = None        # GID of the newest refused sender
        self._states_topic = joint_states_topic
        self._pub = node.create_publisher(JointState, effort_command_topic, QOS_LATEST)
        # taken by the servo thread in read_positions (the executor never runs it)
        self._sub = PolledSubscription(node, JointState, joint_states_topic, self._on_state,
                                       QOS_LATEST, sender=True)
        self.pin = SenderPin()
        self.names = {}              #: publishers of the joint states at the last ``look``
        self._cmd = joint_state_cdr(self.joint_names, ('effort',))   # CDR bytes

    def _reject(self, cause, why):
        self.rejected[cause] += 1
        self.node.get_logger().warn(f'joint state on {self._states_topic} dropped: {why}',
                                    throttle_duration_sec=1.0)

    def _on_state(self, msg, info=None):
        gid = None if info is None else info['publisher_gid']
        if not self.pin.take(gid):
            self._intruder = gid
            return self._reject('publisher', f'from {self.name(gid)}, not the pinned '
                                f'{self.name(self.pin.pinned)} (~/engage pins the sole '
                                'publisher)')
        try:
            q = joint_values(msg, 'position', self.joint_names)
        except ValueError as exc:
            return self._reject('malformed', str(exc))
        if msg.header.stamp.nanosec >= 1_000_000_000:     # echoed in the effort command
            return self._reject('malformed', f'stamp nanosec {msg.header.stamp.nanosec} is not '
                                'below 1e9')
        now = time.monotonic()
        if self._latest is not None:
            gap = now - self._latest[1]
            self.gaps['max_s'] = max(self.gaps['max_s'], gap)
            for b in self.GAP_BINS:
                if gap > b:
                    self.gaps[b] += 1
            if gap > self.timeout:
                self._run_start = now
        if self._run_start is None:
            self._run_start = now
        self._latest = (q, now)
        self._stamp = stamp_ns(msg.header.stamp)

    def name(self, gid):
        """'node (gid ..)' of a sender, from the last ``look``."""
        return gid_label(gid, self.names)

    def look(self):
        """The publishers of the joint states now ({gid: node}, kept for names); not in the
        servo thread."""
        self.names = publishers_by_gid(self.node, self._sub.topic_name)
        return self.names

    def publisher_warning(self):
        """A line naming the joint states' publishers when there are several, else None."""
        graph = self.look()
        if len(graph) <= 1:
            return None
        return (f'{len(graph)} publishers of joint states on {self._sub.topic_name}: '
                + ', '.join(graph.values()) + f'; pinned {self.name(self.pin.pinned)}')

    def release(self):
        """Explicit engage: pin the publisher the graph shows alone (None: the next sender)."""
        self.pin.release(sole_publisher(self.node, self._sub.topic_name))
        self._intruder = None

    def read_positions(self):
        self._sub.take()
        latest = self._latest
        if latest is None:
            if self._intruder is not None:
                raise DeviceError(f'joint states on {self._states_topic} only from an unpinned '
                                  f'publisher {self.name(self._intruder)}')
            raise DeviceError(f'no joint state received yet on {self._states_topic}')
        now = time.monotonic()
        age = now - latest[1]
        if age > self.timeout:
            if not self._lost:
                self.losses += 1
            self._lost = True
            intruder = ('' if self._intruder is None else
                        f'; states from the unpinned {self.name(self._intruder)} refused '
                        '(~/engage pins the sole publisher)')
            raise DeviceError(f'joint states on {self._states_topic} stale ({age:.3f} s old, '
                              f'timeout {self.timeout:g} s){intruder}')
        if self._lost:
            run = now - self._run_start
            if run < self.recovery:
                raise DeviceError(f'joint states on {self._states_topic} back for {run:.3f} s, '
                                  f'waiting {self.recovery:g} s without a gap')
            self._lost = False
        return latest[0].copy()

    def write_torques(self, tau):
        tau = self.check_torques(tau)
        # stamped as the joint state this torque answers (0 before the first one)
        self._pub.publish(self._cmd.pack(tau, self._stamp))

    def stop(self):
        """Publish a zero effort command (five times over 20 ms: the topic is best effort, and
        a reader starved for a moment still finds one after the last torque)."""
        for _ in range(5):
            try:
                self.write_torques(np.zeros(self.nq))
            except Exception:  # noqa: BLE001 - the context may already be shut down
                return
            time.sleep(0.004)
