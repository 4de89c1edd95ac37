"""``viewer``: both arms live in Foxglove (``ros2 run pd_teleop viewer``).

Serves the Foxglove WebSocket protocol (``foxglove-sdk``) on ``host``:``port`` (default
``ws://127.0.0.1:8765``: in Foxglove, *Open connection*, *Foxglove WebSocket*, then the layout
``config/foxglove_layout.json``) with the channels a recording has, live:

* ``/<site>/robot_description`` (both URDFs), ``/tf_static``, and ``/tf`` and the peer-pose
  markers from the newest joint state of each site at ``rate_hz`` (``ros.scene.SceneFeed``, as
  the recorder makes them);
* ``/<site>/controller/{pose_error, energy, joint_state, model}`` and ``/diagnostics``: the pose
  error, the coupling state and energy, the torques, the gains and the loop timing.

The markers are published on DDS too (``/<site>/peer_pose_marker``, for RViz; with
robot_state_publisher, ``launch/site.launch.py``, RViz has the transforms).

Each message goes out as the CDR it arrived in, with the schema a recording gives it
(``recording.msgdef``). A timer at ``rate_hz`` takes what waits on the subscriptions (no
callback per message): the joint states and poses keep only the newest, the state topics
what arrived since the last tick. Every subscription but the latched ones (reliable,
transient local) is best effort, so a viewer that falls behind loses samples and never
holds a publisher back; the latched messages are sent again when a client subscribes. A
servo loop does not wait for it (``make bench`` measures the servo periods with a viewer and
a client, and without).
"""
import threading
import time

import foxglove
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from visualization_msgs.msg import Marker

from pd_teleop.defaults import ROLES
from pd_teleop.params import Row, Table
from pd_teleop.recording.msgdef import definition
from pd_teleop.ros.parameters import NodeParameters
from pd_teleop.ros.qos import QOS_LATCHED
from pd_teleop.ros.rclpy_api import PolledSubscription
from pd_teleop.ros.scene import MADE, SceneFeed
from pd_teleop.ros.startup import StartupError, spin

NEWEST = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
#: the state topics' messages kept between two ticks (100 Hz topics, 1 Hz /diagnostics)
QOS_STATE = QoSProfile(depth=20, reliability=ReliabilityPolicy.BEST_EFFORT)
#: per site: (topic in its namespace, type, QoS)
SITE_STREAMS = (('robot_description', String, QOS_LATCHED),
                ('controller/model', String, QOS_LATCHED),
                ('controller/joint_state', JointState, NEWEST), ('pose', PoseStamped, NEWEST),
                ('controller/pose_error', PoseStamped, QOS_STATE),
                ('controller/energy', Float64MultiArray, QOS_STATE))


def viewer_table():
    ro = dict(live=False, consumer='node')
    return Table('ViewerParams', [
        Row('host', '127.0.0.1', 'address the Foxglove WebSocket server listens on (0.0.0.0: '
            'every interface)', **ro),
        Row('port', 8765, 'its TCP port (0: a free one, logged)', lo=0, hi=65535, **ro),
        Row('rate_hz', 60.0, 'transforms and markers sent per second and site; the '
            'subscriptions are taken at this rate', 'Hz', lo=1.0, hi=500.0, **ro),
        Row('sites', ROLES, 'namespaces of the sites shown', **ro),
    ])


class _Subscribed:
    """The server's listener: a client subscribed (the latched messages go out again)."""

    def __init__(self):
        self.event = threading.Event()

    def on_subscribe(self, client, channel):
        self.event.set()


class Viewer(Node):
    def __init__(self, **kwargs):
        super().__init__('viewer', **kwargs)
        self.params = NodeParameters(self, viewer_table())
        self.params.declare()
        p = self.params.start()
        self.scene = SceneFeed(self.get_logger().warn, p.sites)
        self._channels, self._latched, self._types = {}, {}, dict(MADE)
        self._subs = []
        for site in p.sites:
            for name, cls, qos in SITE_STREAMS:
                self._subscribe(f'/{site}/{name}', cls, qos)
        self._subscribe('/diagnostics', DiagnosticArray, QOS_STATE)
        self._listener = _Subscribed()
        try:
            self.server = foxglove.start_server(name='pd_teleop viewer', host=p.host,
                                                port=p.port, server_listener=self._listener)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise StartupError(f'viewer: cannot serve on {p.host}:{p.port}: {exc}') from None
        self.url = f'ws://{p.host}:{self.server.port}'
        self.sent = {}                             # topic -> messages sent
        self._dds = {t: self.create_publisher(Marker, t, 10) for t in MADE if t.endswith('marker')}
        self.create_timer(1.0 / p.rate_hz, self._tick)
        self.get_logger().info(f'serving {self.url} (Foxglove: Open connection, Foxglove '
                               f'WebSocket; layout config/foxglove_layout.json)')

    def _subscribe(self, topic, cls, qos):
        self._types[topic] = f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'
        self._subs.append(PolledSubscription(
            self, cls, topic, lambda data: self._forward(topic, data), qos, raw=True))

    def _tick(self):
        self._now = time.time_ns()
        if self._listener.event.is_set():          # a new subscriber: the latched ones again
            self._listener.event.clear()
            for topic, data in list(self._latched.items()):
                self._send(topic, data)
        for sub in self._subs:
            sub.take()

    def _forward(self, topic, data):
        self._send(topic, data)
        for made, cdr in self.scene.offer(topic, data, self._now):
            self._send(made, cdr)

    def _send(self, topic, data):
        channel = self._channels.get(topic)
        if channel is None:
            name = self._types[topic]
            channel = self._channels[topic] = foxglove.Channel(
                topic, message_encoding='cdr', schema=foxglove.Schema(
                    name=name, encoding='ros2msg', data=definition(name).encode()))
        if topic.endswith(('robot_description', 'model', '/tf_static')):
            self._latched[topic] = data
        channel.log(bytes(data), log_time=self._now)
        if topic in self._dds:
            self._dds[topic].publish(data)
        self.sent[topic] = self.sent.get(topic, 0) + 1

    def close(self):
        self.server.stop()


def main(args=None):
    return spin(Viewer, args)


if __name__ == '__main__':
    raise SystemExit(main())
