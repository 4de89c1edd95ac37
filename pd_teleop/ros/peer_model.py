"""The peer's site model (the other controller's ``~/model``), for the guard: one sender.

A site model (``pd_teleop.guard.SiteModel``, JSON in a ``std_msgs/String``, latched) tells
the guard the peer's gains, filter, rate, URDF and device lag. It is pinned as the peer's
poses are (a ``pd_teleop.pinning.SenderPin``):

* the first sender of a valid model is pinned (a malformed one, or one with our own role,
  is refused and pins nobody);
* a model from another publisher is refused, counted (``rejected``) and named in the log;
  the newest of each such publisher still in the graph is kept (``KEPT_SENDERS`` at most);
* ``engage`` (``~/engage``, refused by the caller while the topic has several publishers)
  pins the sole publisher and applies its kept model; with none, the next valid sender.

A restarted peer controller is a new publisher: its model waits for ``~/engage``, as its
poses do. A timer takes the subscription (``rclpy_api.PolledSubscription``) every
``period`` with each message's publisher GID, which rclpy's callbacks do not give.
"""
import time

from std_msgs.msg import String

from pd_teleop.guard import SiteModel
from pd_teleop.pinning import SenderPin, gid_label
from pd_teleop.site import gains_text
from pd_teleop.ros.graph import publishers_by_gid
from pd_teleop.ros.rclpy_api import PolledSubscription

#: how many refused publishers' newest models are kept for ``engage``
KEPT_SENDERS = 4
#: a flood of refused models reads the graph (milliseconds under load) at most this often [s]
LOOK_PERIOD = 1.0


class PeerModelInput:
    """The peer model of ``node`` on ``topic`` (QoS ``qos``), pinned; each accepted
    ``SiteModel`` goes to ``apply`` (on the executor). ``role``: this site's role."""

    def __init__(self, node, topic, role, apply, qos, period=0.2):
        self.node, self.topic, self.role, self.apply = node, topic, role, apply
        self.pin = SenderPin()
        self.graph = {}            #: the model topic's publishers at the last look {gid: node}
        self.rejected = 0          #: models refused: other sender, malformed, our own role
        self._kept = {}            # gid -> the newest refused model (String) of that publisher
        self._looked = -LOOK_PERIOD   # when _keep last read the graph [s, monotonic]
        self._log = node.get_logger()
        self.sub = PolledSubscription(node, String, topic, self.offer, qos, sender=True)
        self.timer = node.create_timer(period, self.take)

    def take(self):
        """Every model waiting now, with its sender (the timer). A take that fails (an rcl
        error, bytes that are no String) is counted and logged, never raised into the spin."""
        try:
            self.sub.take()
        except Exception as exc:  # noqa: BLE001 - network input: reported, the node goes on
            self.rejected += 1
            self._log.warn(f'peer model not taken: {type(exc).__name__}: {exc}',
                           throttle_duration_sec=1.0)

    def offer(self, msg, info=None):
        """One model with its message info (``publisher_gid``; None: sender not known)."""
        gid = None if info is None else info['publisher_gid']
        if not self.pin.accepts(gid):
            self.rejected += 1
            self._keep(gid, msg)
            self._log.warn(f'peer model refused: from {self.name(gid)}, pinned '
                           f'{self.name(self.pin.pinned)} (~/engage pins the sole publisher)',
                           throttle_duration_sec=1.0)
            return
        try:
            peer = SiteModel.from_json(msg.data)
            if peer.role == self.role:
                raise ValueError(f'peer model has our own role {peer.role!r}')
        except (ValueError, TypeError) as exc:
            self.rejected += 1
            self._log.warn(f'peer model ignored: {exc}', throttle_duration_sec=1.0)
            return
        self.pin.pin(gid)                    # the first valid sender is pinned
        self._log.info(f'peer model: {peer.role} {peer.urdf}, {gains_text(vars(peer))}, '
                       f'mode {peer.mode}, device lag {peer.lag}')
        self.apply(peer)

    def _keep(self, gid, msg):
        """The newest refused model of ``gid``; only publishers in the graph (read at most
        every ``LOOK_PERIOD``: a flood of models costs no graph query each) and ``gid``, which
        discovery may not list yet, keep theirs, ``KEPT_SENDERS`` at most."""
        now = time.monotonic()
        if now - self._looked >= LOOK_PERIOD:
            self.publishers()
            self._looked = now
        kept = {g: m for g, m in self._kept.items() if g in self.graph and g != gid}
        kept[gid] = msg
        while len(kept) > KEPT_SENDERS:                        # the oldest out
            kept.pop(next(iter(kept)))
        self._kept = kept

    def name(self, gid):
        return gid_label(gid, self.graph)

    def publishers(self):
        """{gid: node name} of the model topic's publishers now (kept for names)."""
        self.graph = publishers_by_gid(self.node, self.topic)
        return self.graph

    def engage(self):
        """``~/engage`` (the caller checked there is at most one publisher): the sole one
        pinned and its kept model applied; none: the next valid sender is pinned."""
        graph = self.publishers()
        if len(graph) != 1:
            self.pin.release(None)
            return
        sole = next(iter(graph))
        if sole == self.pin.pinned:
            return
        self.pin.release(sole)
        kept = self._kept.pop(sole, None)
        if kept is None:
            self._log.warn(f'peer model: now pinned {self.name(sole)}, which has sent none '
                           'that was kept: the guard keeps analysing the previous model until '
                           'it publishes one')
            return
        self._log.info(f'peer model: now pinned {self.name(sole)}')
        self.offer(kept, {'publisher_gid': sole})

    def diagnostics(self):
        """Its ``/diagnostics`` values."""
        graph = self.publishers()
        return {'rejected_peer_models': str(self.rejected),
                'peer_model_publisher': self.name(self.pin.pinned),
                'peer_model_publishers': ', '.join(graph.values()) or 'none'}
