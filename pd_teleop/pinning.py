"""One sender per input: the pin of every input taken from the network. No ROS.

Every input a site or a driver takes (the peer's poses and link packets, the peer's site
model, the joint states of ``device:=topic``, a driver's effort commands) comes with its
sender's GID (the DDS publisher's, ``pd_teleop.ros.rclpy_api``). A ``SenderPin`` holds the
one sender whose messages are used: the first acceptable one is pinned (``pin``), a message
from any other is refused (``accepts`` false; counted in ``refused``); only ``release``
changes the pin (an explicit ~/engage, or a driver's graph rule in
``pd_teleop.ros.graph``). A sender of None (not known) is accepted and pins nobody.
"""


class SenderPin:
    """The pinned sender of one input (module docstring)."""

    def __init__(self):
        self.pinned = None        #: GID (bytes) whose messages are accepted, None: the next one
        self.refused = 0          #: messages refused as from another sender

    def accepts(self, gid):
        """True if a message from ``gid`` may be used; a refusal is counted."""
        if gid is None or self.pinned is None or gid == self.pinned:
            return True
        self.refused += 1
        return False

    def pin(self, gid):
        """Pin ``gid`` if nobody is pinned (after its message proved acceptable)."""
        if gid is not None and self.pinned is None:
            self.pinned = gid

    def take(self, gid):
        """``accepts`` then ``pin``: the rule of an input that needs no other check first."""
        ok = self.accepts(gid)
        if ok:
            self.pin(gid)
        return ok

    def release(self, gid=None):
        """Pin ``gid`` (None: the next sender)."""
        self.pinned = gid


def gid_label(gid, names):
    """'node (gid 01..)' of a sender by ``names`` ({gid: node name}); 'none' for None."""
    if gid is None:
        return 'none'
    if not isinstance(gid, (bytes, bytearray)):
        return str(gid)
    return f"{names.get(bytes(gid), 'a node not in the graph')} (gid {bytes(gid).hex()})"
