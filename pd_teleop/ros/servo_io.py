"""The servo thread's own subscriptions: on the node, but never run by its executor.

A servo loop takes its peer's pose (and, with ``device:=topic``, its joint states) itself,
each sample, so its inputs never wait behind the executor's other work, and the executor
is never woken at 1 kHz for them (a woken executor holds the GIL the servo thread needs).

``servo_subscription`` puts a subscription in a ``ServoThreadGroup``: a callback group whose
``can_execute`` is always false, so every rclpy executor leaves it out of its wait set
(``Executor._wait_for_ready_callbacks`` filters entities by their group's ``can_execute``).
The servo thread then takes the waiting messages with ``take_latest``. The endpoints stay on
the node itself: one node per site in the ROS graph, with its parameter services, and
command-line remappings apply to these topics as to the others.

``take_latest`` takes with the subscription handle's ``take_message``, the call rclpy's own
executors make to take a message (``Executor._take_subscription``): rclpy has no public
non-blocking take. The public alternative, a dedicated executor's ``spin_once(timeout_sec=0)``,
costs about four times as much per sample (measured here: 121 µs against 30 µs median for
one PoseStamped), a tenth of the servo period. ``servo_subscription`` checks at start-up
that the call exists, so an rclpy without it fails at once with a clear error, never in
the loop.
"""
import rclpy
from rclpy.callback_groups import CallbackGroup


class ServoThreadGroup(CallbackGroup):
    """A callback group no executor runs: its entities are served by the servo thread."""

    def can_execute(self, entity):
        return False

    def beginning_execution(self, entity):
        return False

    def ending_execution(self, entity):
        pass


def servo_subscription(node, msg_type, topic, callback, qos, raw=False):
    """A subscription of ``node`` that only ``take_latest`` (the servo thread) takes from."""
    group = getattr(node, '_servo_thread_group', None)
    if group is None:
        group = node._servo_thread_group = ServoThreadGroup()
    sub = node.create_subscription(msg_type, topic, callback, qos, callback_group=group, raw=raw)
    if not callable(getattr(sub.handle, 'take_message', None)):
        raise RuntimeError('this rclpy has no Subscription.handle.take_message (the take of '
                           "rclpy's executors); pd_teleop needs rclpy 7 (ROS 2 Jazzy)")
    return sub


def take_latest(sub, handle=None):
    """Take every message waiting on ``sub`` now (non-blocking), each to handle(msg) (default:
    the subscription's callback), in arrival order. Returns how many were taken."""
    handle = handle or sub.callback
    n = 0
    while True:
        with sub.handle:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is None:
            return n
        handle(taken[0])
        n += 1




def servo_node(node):
    """A second node, ``<name>_servo``, that no executor spins (the recorder's raw takes).

    Superseded by ``servo_subscription`` for the servo loops; kept for the recorder until it
    moves to it.
    """
    return rclpy.create_node(node.get_name() + '_servo', namespace=node.get_namespace(),
                             context=node.context, use_global_arguments=False,
                             start_parameter_services=False, enable_rosout=False)
