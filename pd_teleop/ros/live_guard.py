"""The controller's guard: its site model out, the peer's in, a prediction for every change.

``LiveGuard`` publishes this site's ``guard.SiteModel`` (``~/model``, latched, again on
each accepted change of a gain or Lambda), takes the peer's (``peer_model.PeerModelInput``)
and keeps ``guard.Guard``'s prediction current: the analysis runs in a process of its own
(``guard.AnalysisProcess``: off the servo thread's interpreter lock), waited on by one
worker thread. ``veto``, the on-set check, refuses a change predicted unstable while
``guard_enabled``; ``values`` are its ``/diagnostics`` keys (re-evaluated when the round
trip moved).
"""
from concurrent.futures import ThreadPoolExecutor

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from pd_teleop.defaults import GAINS
from pd_teleop.guard import AnalysisProcess, Guard, SiteModel, urdf_digest
from pd_teleop.ros.peer_model import PeerModelInput
from pd_teleop.ros.qos import QOS_LATCHED
from pd_teleop.servo import lower_this_thread

QOS_MODEL = QOS_LATCHED    #: the site model, latched
#: the peer model's subscription: ten kept between two takes (0.2 s), one history for all
#: publishers (a flooding one pushes others' out: refused at ~/engage, named on /diagnostics)
QOS_PEER_MODEL = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: the parameters the analysis depends on
ANALYSED = GAINS + ('Lambda',)


class LiveGuard:
    """The guard of the controller ``node`` with snapshot ``p``, URDF path ``urdf`` and the
    device's loop lag ``lag`` [samples] (module docstring)."""

    def __init__(self, node, p, urdf, lag, analysis=None):
        self.node, self.mode = node, p.mode
        model = SiteModel(p.role, p.urdf, urdf_digest(urdf), *(getattr(p, g) for g in GAINS),
                          p.Lambda, p.rate_hz, p.mode, lag=lag)
        self.guard = Guard(model, 1.0 / p.rate_hz, enabled=p.guard_enabled,
                           analysis=analysis or AnalysisProcess())
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=f'{p.role}-guard',
                                        initializer=lower_this_thread)
        self.pub_model = node.create_publisher(String, '~/model', QOS_MODEL)
        self.pub_model.publish(String(data=model.to_json()))
        self.peer_model = PeerModelInput(node, p.peer_model_topic, p.role,
                                         lambda peer: self.submit(self.guard.set_peer, peer),
                                         QOS_PEER_MODEL)

    def submit(self, fn, *args):
        """Run a guard update in the worker; warn when its new margin predicts instability."""
        def done(future):
            if future.cancelled():                    # shutting down
                return
            exc = future.exception()
            if exc is not None:
                self.node.get_logger().error(f'guard: {exc!r}')
            elif future.result() is not None and future.result().stable is False:
                self.node.get_logger().warn(
                    f'the guard predicts instability: {future.result().text}'
                    + (' (mode pspm keeps the coupling passive)' if self.mode == 'pspm' else ''))
        self._pool.submit(fn, *args).add_done_callback(done)

    def veto(self, candidate, changes):
        """On-set: why a change of a gain or Lambda, or fixed gains in place of the schedule,
        is refused (None: accepted). With the schedule on, the gain rows only wait."""
        settings = self._settings(candidate, changes)
        if not settings or not candidate.guard_enabled:
            return None
        return self.guard.refusal(**settings)

    @staticmethod
    def _settings(p, changes):
        """The analysed settings a change of ``changes`` puts in use: every row when the
        schedule goes off, none when it comes on (``follow`` then), Lambda alone under it."""
        if 'gain_schedule' in changes:
            return {} if p.gain_schedule else {n: getattr(p, n) for n in ANALYSED}
        return {n: getattr(p, n) for n in (('Lambda',) if p.gain_schedule else ANALYSED)
                if n in changes}

    def follow(self, values):
        """With the gain schedule on: the gains and the mode in use (the real-time side's
        /diagnostics ``values``) become this site's model, to the peer and predicted again."""
        use = {**{g: float(values[g]) for g in GAINS}, 'mode': values['mode']}
        if any(getattr(self.guard.own, n) != v for n, v in use.items()):
            self._publish_own(use)

    def _publish_own(self, settings):
        # the own model is updated here, in the executor, at once (a reference replaced whole):
        # the next change and its check build on it even while the worker is still busy
        # with an earlier evaluation; the worker only re-evaluates
        own = self.guard.own = self.guard.own.with_settings(**settings)
        self.pub_model.publish(String(data=own.to_json()))
        self.submit(self.guard.evaluate)

    def changed(self, snapshot, changes):
        """Accepted changes: the new model to the peer, the margin predicted again."""
        self.guard.enabled = snapshot.guard_enabled
        settings = self._settings(snapshot, changes)
        if settings:
            self._publish_own(settings)

    def values(self, round_trip):
        """Its ``/diagnostics`` values; re-evaluates on a change of the round trip [s]."""
        self.submit(self.guard.set_delay, round_trip)
        m = self.guard.margin
        return {**self.peer_model.diagnostics(), 'predicted_rho': f'{m.rho:.5f}',
                'predicted_margin': f'{m.margin:.5f}', 'prediction': m.text,
                'guard_enabled': str(self.guard.enabled)}

    def close(self):
        self._pool.shutdown(wait=False, cancel_futures=True)
        self.guard.analysis.close()
