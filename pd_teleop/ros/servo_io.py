"""The servo thread's own ROS endpoints: a node no executor spins, and taking its messages.

A servo loop publishes its pose and takes its peer's (and, with ``device:=topic``, its joint
states) itself, each sample, so its inputs never wait behind the executor's other work and
the executor never holds the GIL for them.
"""
import rclpy


def servo_node(node):
    """A node for the servo thread's own topics, ``<name>_servo`` in the same namespace.

    No executor spins it: the servo thread publishes on it and takes its subscriptions'
    messages with ``take_latest``. It has no parameter services and no rosout; its topics
    are named by the owner's parameters (command-line remappings do not apply to it).
    """
    return rclpy.create_node(node.get_name() + '_servo', namespace=node.get_namespace(),
                             context=node.context, use_global_arguments=False,
                             start_parameter_services=False, enable_rosout=False)


def take_latest(sub, handle):
    """Take every message waiting on subscription ``sub`` now (non-blocking), each to handle(msg).

    For subscriptions of a node that no executor spins: a servo thread reads its inputs
    itself, so they never wait behind the executor's other work.
    """
    while True:
        with sub.handle:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is None:
            return
        handle(taken[0])
