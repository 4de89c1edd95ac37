"""What a 3-D view needs from the sites' topics: TF and the peer-pose markers (recorder, viewer).

``SceneFeed.offer(topic, data, now_ns)`` takes a site topic's raw CDR and returns the messages
it makes, [(topic, CDR)]:

* ``/<site>/robot_description`` (``std_msgs/String``): the site's ``scene.ArmFrames`` (frames
  ``<site>/<link>``, its base at ``defaults.BASE_IN_WORLD``), and ``/tf_static`` with the
  static transforms of every site seen so far (world -> base, the fixed joints), as tf2's
  static broadcaster latches them, stamped ``now_ns``;
* ``/<site>/controller/joint_state``: ``/tf`` with the site's moving joints at its positions,
  stamped as the joint state, and ``/<site>/peer_pose_marker`` (``visualization_msgs/Marker``,
  an arrow in ``<site>/base_link``) at the newest peer pose the site subscribes to
  (``/<peer>/pose``, kept from its messages): the pose the site is pulled toward, at the joint
  states' rate;
* nothing for any other topic.

A message that cannot be read (a description Pinocchio cannot parse, a joint state without a
joint of the URDF) gives nothing; ``refused`` counts them per topic, the first of each topic
is logged with its reason.
"""
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from pd_teleop.defaults import BASE_IN_WORLD, ROLES, peer_of
from pd_teleop.ros.conversions import (arrow_marker_cdr, joint_values, pose_from_cdr, stamp_ns,
                                       tf_message_cdr, tf_values)
from pd_teleop.scene import ArmFrames

TF_TYPE = 'tf2_msgs/msg/TFMessage'
#: the topics a ``SceneFeed`` makes, and their types
MADE = {'/tf': TF_TYPE, '/tf_static': TF_TYPE,
        **{f'/{s}/peer_pose_marker': 'visualization_msgs/msg/Marker' for s in ROLES}}
#: a site's marker colour (r, g, b, a)
COLOUR = {'local': (0.2, 0.5, 1.0, 1.0), 'remote': (1.0, 0.55, 0.1, 1.0)}


class SceneFeed:
    """The derived messages of the sites ``sites`` (module docstring); log(text) its warnings."""

    def __init__(self, log, sites=ROLES):
        self.log, self.frames, self.refused = log, {}, {}
        self._tf, self._peer, self._static = {}, {}, {}
        self._routes = {}
        for s in sites:
            self._routes[f'/{s}/robot_description'] = (self._description, s)
            self._routes[f'/{s}/controller/joint_state'] = (self._joints, s)
            self._routes[f'/{peer_of(s)}/pose'] = (self._peer_pose, s)

    @property
    def inputs(self):
        """The topics this feed reads."""
        return tuple(self._routes)

    def offer(self, topic, data, now_ns):
        route = self._routes.get(topic)
        if route is None:
            return []
        try:
            return route[0](route[1], data, now_ns)
        except (ValueError, RuntimeError) as exc:      # rclpy: RuntimeError on bad CDR
            self.refused[topic] = self.refused.get(topic, 0) + 1
            if self.refused[topic] == 1:
                self.log(f'no scene from {topic}: {exc}')
            return []

    def _description(self, site, data, now_ns):
        frames = ArmFrames(deserialize_message(data, String).data, f'{site}/', BASE_IN_WORLD[site])
        self.frames[site], self._tf[site] = frames, tf_message_cdr(frames.moving_pairs)
        self._static.update({t[1]: t for t in frames.static})
        static = list(self._static.values())
        cdr = tf_message_cdr([t[:2] for t in static]).pack(tf_values(static), now_ns)
        return [('/tf_static', cdr)]

    def _joints(self, site, data, now_ns):
        frames = self.frames.get(site)
        if frames is None:
            return []
        msg = deserialize_message(data, JointState)
        q = joint_values(msg, 'position', frames.joint_names)
        out = [('/tf', self._tf[site].pack(tf_values(frames.moving(q)), stamp_ns(msg.header.stamp)))]
        peer = self._peer.get(site)
        if peer is not None:
            out.append((f'/{site}/peer_pose_marker', arrow_marker_cdr(
                peer[2], peer[3], peer[0], frames.static[0][1], 'peer_pose', COLOUR[site])))
        return out

    def _peer_pose(self, site, data, now_ns):
        self._peer[site] = pose_from_cdr(data)
        return []
