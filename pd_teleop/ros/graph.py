"""Who publishes what, from the ROS graph: names for pinned senders, the intrusion policy.

Every pinned input (``pd_teleop.pinning.SenderPin``) is refused message by message where it
is taken; the graph (read on an executor, never in a servo thread) adds what a message
cannot say: a second publisher that has sent nothing yet, the node names behind GIDs, and
who may take over once a pinned publisher left.

How a pin is lifted differs by who may decide:

* a site (the peer's poses, link packets and model, the joint states of ``device:=topic``):
  only an explicit ``~/engage``; a publisher that restarted, or anything publishing after
  it died, stays refused until then (``intrusion``: the reason the coupling is held);
* a driver node (effort commands; no operator at hand): once the pinned publisher left the
  graph, the next sole publisher is pinned (``follow_graph``); a second one beside it never.
"""
from pd_teleop.pinning import gid_label

NOBODY = b'-'     #: a pin no GID matches (refuse all until the graph has one publisher)


def publishers_by_gid(node, topic):
    """{gid (bytes): node name} of the publishers on ``topic`` in ``node``'s graph now."""
    return {bytes(i.endpoint_gid): i.node_namespace.rstrip('/') + '/' + i.node_name
            for i in node.get_publishers_info_by_topic(topic)}


def listing(graph):
    """'node (gid ..), ...' of a graph {gid: node name}."""
    return ', '.join(f'{n} (gid {g.hex()})' for g, n in graph.items())


def intrusion(topic, graph, pinned):
    """Why the publishers ``graph`` ({gid: node}) on ``topic`` hold a site's coupling off, or
    None: a second one, or a new one in place of the ``pinned`` GID."""
    if len(graph) > 1:
        others = {g: n for g, n in graph.items() if g != pinned}
        return (f'{len(graph)} publishers on {topic}: pinned {gid_label(pinned, graph)}, '
                f'other: {listing(others)}')
    if pinned is not None and graph and pinned not in graph:
        return (f'the publisher on {topic} changed: {listing(graph)} in place of the pinned '
                f'gid {pinned.hex()}')
    return None


def sole_publisher(node, topic):
    """The GID of the only publisher of ``topic`` now, None if there is none or several."""
    graph = publishers_by_gid(node, topic)
    return next(iter(graph)) if len(graph) == 1 else None


def follow_graph(pin, graph, topic):
    """The driver rule on ``pin`` for the publishers ``graph`` of ``topic``: once the pinned
    sender left, the next sole publisher is pinned. A line for the log when it changed."""
    if pin.pinned is None or pin.pinned in graph:
        return None
    old = pin.pinned
    pin.release(next(iter(graph)) if len(graph) == 1 else NOBODY)
    if pin.pinned == NOBODY:
        return None if old == NOBODY else (f'{topic}: pinned publisher gid {old.hex()} left; '
                                           'waiting for a single publisher')
    return f'{topic}: pinned publisher gid {old.hex()} left; now pinned: {gid_label(pin.pinned, graph)}'


def follow_graph_timer(node, pin, topic, period=0.5):
    """A timer of ``node`` applying the driver rule to ``pin`` of ``topic``, logged; the last
    graph seen is kept in ``names`` for the log's names."""
    names = {}

    def follow():
        names.clear()
        names.update(publishers_by_gid(node, topic))
        change = follow_graph(pin, names, topic)
        if change is not None:
            node.get_logger().info(change)
    node.create_timer(period, follow)
    return names
