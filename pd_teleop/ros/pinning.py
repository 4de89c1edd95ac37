"""One publisher per input: the sender pin of joint states and effort commands.

A servo input (the joint states of ``device:=topic``, the effort commands of ``sim_device``
and ``phantom_device``) is taken with its sender's GID (``take_latest(with_info=True)``).
``SenderPin`` pins the first sender; a message from any other GID is refused and counted.
The peer pose of a site is pinned the same way inside ``pd_teleop.site.SiteCore``.

How a pin is lifted differs by who may decide:
* the controller's topic device: only an explicit ``~/engage`` (``release``); a driver that
  restarted, or anything publishing after it died, stays refused until then;
* a driver node (no operator at hand): when the pinned publisher has left the graph, the
  next sole publisher is pinned (``follow_graph``): a restarted controller drives the arm
  again; a second publisher next to the pinned one never does.

Names for logs come from the graph (``Node.get_publishers_info_by_topic``), looked up on the
executor side (``follow_graph``), never in the servo thread.
"""


NOBODY = b'-'     #: a pin no GID matches (refuse all until the graph has one publisher)


def publishers_by_gid(node, topic):
    """{gid (bytes): node name} of the publishers on ``topic`` in ``node``'s graph now."""
    return {bytes(i.endpoint_gid): i.node_namespace.rstrip('/') + '/' + i.node_name
            for i in node.get_publishers_info_by_topic(topic)}


def gid_label(gid, graph):
    """'node (gid 01..)' of a publisher GID by ``graph`` ({gid: node name}); 'none' for None."""
    if gid is None:
        return 'none'
    return f"{graph.get(gid, 'a node not in the graph')} (gid {gid.hex()})"


class SenderPin:
    """The pinned sender of one topic of ``node``; ``accept(gid)`` in the servo thread."""

    def __init__(self, node, topic):
        self.node = node
        self.topic = topic
        self.pinned = None        #: GID (bytes) whose messages are accepted, None: the next one
        self.refused = 0          #: messages refused as from another sender
        self.last_refused = None  #: GID of the newest refused sender
        self.graph = {}           #: publishers of the topic at the last look: {gid: node name}

    def accept(self, gid):
        """True if a message from ``gid`` may be used (pins the first sender)."""
        if gid is None:
            return True
        if self.pinned is None:
            self.pinned = gid
            return True
        if gid == self.pinned:
            return True
        self.refused += 1
        self.last_refused = gid
        return False

    def release(self, pin=None):
        """Pin ``pin`` (None: the next sender)."""
        self.pinned = pin

    def name(self, gid):
        """'node (gid ..)' from the last graph look."""
        return gid_label(gid, self.graph)

    def look(self):
        """Refresh ``graph`` (executor side); returns it."""
        self.graph = publishers_by_gid(self.node, self.topic)
        return self.graph

    def follow_graph(self):
        """Driver rule: once the pinned sender left the graph, the next sole publisher is pinned.

        Returns a line for the log when the pin changed, else None."""
        graph = self.look()
        if self.pinned is not None and self.pinned not in graph:
            old = self.pinned
            self.pinned = next(iter(graph)) if len(graph) == 1 else NOBODY
            if self.pinned == NOBODY:
                return None if old == NOBODY else (
                    f'{self.topic}: pinned publisher gid {old.hex()} left; waiting for a '
                    'single publisher')
            return (f'{self.topic}: pinned publisher gid {old.hex()} left; now pinned: '
                    f'{self.name(self.pinned)}')
        return None

    def sole_publisher(self):
        """The GID of the only publisher of the topic now, None if there is none or several."""
        graph = self.look()
        return next(iter(graph)) if len(graph) == 1 else None


def pinned_efforts(pin, msg, info, names):
    """A driver's effort command (n,) [N m] in the order ``names``, from ``pin``'s sender only.

    ValueError with the reason when another publisher sent it or the message is malformed
    (``conversions.joint_values``).
    """
    from pd_teleop.ros.conversions import joint_values
    gid = None if info is None else info['publisher_gid']
    if not pin.accept(gid):
        raise ValueError(f'from {pin.name(gid)}, not the pinned {pin.name(pin.pinned)}')
    return joint_values(msg, 'effort', names)


def follow_graph_timer(node, pin, period=0.5):
    """A timer of ``node`` applying the driver rule (``SenderPin.follow_graph``), logged."""
    def follow():
        change = pin.follow_graph()
        if change is not None:
            node.get_logger().info(change)
    return node.create_timer(period, follow)
