"""QoS of the pose exchange, joint states, effort commands and the human wrench.

Best effort, keep last 1, volatile. A servo loop needs the newest sample, never a queue of
old ones: a reliable profile would retransmit a lost pose after newer ones were published
(head-of-line blocking) and a deeper history would deliver stale poses in bursts.
Publishers and subscribers must agree; a ``ros2 topic echo`` or recorder subscribes best
effort too (a reliable subscriber does not match a best-effort publisher).
The site model and the URDF (``~/model``, ``robot_description``) are latched: reliable, the
last one kept for late subscribers.
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: the newest sample only (pose exchange, joint states, effort commands, human wrench)
QOS_LATEST = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                        depth=1, durability=DurabilityPolicy.VOLATILE)
#: reliable, the last message kept for late subscribers (``~/model``, ``robot_description``)
QOS_LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
