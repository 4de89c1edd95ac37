"""``recorder``: record a teleoperation session to one MCAP file (``ros2 run pd_teleop recorder``).

    recorder [-o session.mcap] [TOPIC ...]

Without topics it records everything the two sites publish (``SITE_TOPICS``), subscribing
to each when it appears; with topics it records those and refuses to start if one has no
publisher within ``--discovery-timeout`` seconds. The file is what ``ros2 bag record -s
mcap`` writes (``pd_teleop.recording``): raw CDR as received, complete ``ros2msg`` schemas,
``cdr`` channels with the offered QoS profiles, log time = reception, publish time = the
publisher's source timestamp.

A thread of its own takes the messages (``ros.recording.RecordingThread``: at most
``MAX_TAKE`` per subscription and round, so a stop is honoured within a round; a transport
history of ``DEPTH`` per topic) and writes them in reception order once the rounds are
``REORDER_NS`` past them, so log times never decrease (a later one is written at the
latest log time so far and counted as late); the executor only discovers topics and nodes
and fetches parameters. The process's threads run at SCHED_FIFO ``--priority`` where
permitted (below the servo loops; 0: normal scheduling).

At the end (SIGINT, SIGTERM) it takes what still waits (at most ``DRAIN_S``), writes it,
the counts and rosbag2's final metadata, closes the file and prints per topic the messages
received, written, late and never received (sequence gaps, single-publisher topics), and
the ingest latency (publication to the hand-over to the MCAP writer).

Session metadata: ``rosbag2`` at the start and the end; ``pd_teleop.session`` (start time,
package version, ROS distro, topics, host); ``pd_teleop.parameters <node>`` per controller
or sim_device when first seen (its parameters, the SHA-256 of its URDF and MuJoCo model);
at the end ``pd_teleop.parameter_changes`` (every change on ``/parameter_events``) and
``pd_teleop.counts`` (``RecordingThread.counts``). Made from the sites' descriptions, joint
states and poses (``ros.scene``): ``/tf``, ``/tf_static`` and ``/<site>/peer_pose_marker``, so
that the file opens as a 3-D scene. The full description: ``docs/recording.md``.
"""
import argparse
import os
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python

from pd_teleop.defaults import ROLES
from pd_teleop.recording.mcap_session import SessionWriter
from pd_teleop.recording.msgdef import DefinitionNotFound, definition
from pd_teleop.ros.parameters import from_ros
from pd_teleop.ros.rclpy_api import PolledSubscription
from pd_teleop.ros.scene import MADE
from pd_teleop.ros.recording import (FLUSH_PERIOD, PRIORITY, RecorderError, RecordingThread,
                                     file_identity, message_class, offered_qos, ros_distro,
                                     type_hash)
from pd_teleop.ros.startup import spin, watch_failure

SITES = ROLES
SITE_TOPICS = tuple(f'/{s}/{t}' for s in SITES for t in (
    'pose', 'controller/pose_error', 'controller/velocity_estimate', 'controller/joint_state',
    'controller/energy', 'controller/model', 'link', 'joint_states', 'effort_command',
    'human_wrench', 'robot_description')) + ('/diagnostics', '/parameter_events')
RECORDED_NODES = tuple(f'/{s}/{n}' for s in SITES for n in ('controller', 'sim_device'))


class Recorder(Node):
    def __init__(self, path, topics=None, discovery_timeout=5.0, priority=PRIORITY):
        super().__init__('recorder')
        self.explicit = list(topics or [])
        self.wanted = self.explicit or list(SITE_TOPICS)
        if set(self.explicit) & set(MADE):
            raise RecorderError(f'{sorted(set(self.explicit) & set(MADE))}: the recorder makes '
                                'these from the sites\' topics itself; leave them out')
        self._asked, self._refused = set(), set()
        self._params = {}                    # node -> parameters at first sight (None: asked)
        if self.explicit:
            self._wait_for_explicit(discovery_timeout)
        distro = ros_distro()
        try:
            writer = SessionWriter(path, flush_period=FLUSH_PERIOD, ros_distro=distro)
        except OSError as exc:
            raise RecorderError(str(exc)) from exc
        writer.metadata('pd_teleop.session', {
            'start_time': time.strftime('%Y-%m-%dT%H:%M:%S%z'), 'start_time_ns': str(time.time_ns()),
            'package_version': _package_version(), 'ros_distro': distro,
            'topics': self.wanted, 'host': os.uname().nodename})
        self.recording = RecordingThread(writer, RECORDED_NODES, self.get_logger(), priority)
        self._discover()
        self.create_timer(0.5, self._discover)
        watch_failure(self, 0.1)

    @property
    def failed(self):
        """The recording stopped (a write failed); ``spin`` then ends with status 1."""
        return self.recording.error is not None

    # --- executor thread: discovery, parameters --------------------------------------------
    def _wait_for_explicit(self, timeout):
        end = time.monotonic() + timeout
        while True:
            known = dict(self.get_topic_names_and_types())
            missing = [t for t in self.explicit if t not in known]
            if not missing:
                for t in self.explicit:             # every type must be recordable
                    try:
                        definition(known[t][0])
                        message_class(known[t][0])
                    except DefinitionNotFound as exc:
                        raise RecorderError(f'{t}: {exc}') from exc
                return
            if time.monotonic() > end:
                raise RecorderError(f'no publisher of {missing} after {timeout:.0f} s; '
                                    f'topics seen: {sorted(known)}')
            time.sleep(0.1)

    def _discover(self):
        known = dict(self.get_topic_names_and_types())
        for topic in self.wanted:
            if topic in self._asked or topic in self._refused or topic not in known:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            type_name = known[topic][0]
            try:
                text = definition(type_name)
                cls = message_class(type_name)
            except (DefinitionNotFound, RecorderError) as exc:
                self._refused.add(topic)
                self.get_logger().error(f'not recording {topic}: {exc}')
                continue
            profiles, sub_qos = offered_qos(infos)
            self.recording.add_topic(topic, len(infos) == 1)
            # taken by the recording thread only: no executor runs it
            sub = PolledSubscription(self, cls, topic, lambda m: None, sub_qos, raw=True)
            # the recording thread registers the channel, then starts taking from it
            self.recording.pending.put(('channel', topic, type_name, text, profiles, type_hash(infos), sub))
            self._asked.add(topic)
            self.get_logger().info(f'recording {topic} [{type_name}]')
        for topic in self._asked:                   # more publishers: sequence gaps mean nothing
            if len(self.get_publishers_info_by_topic(topic)) > 1:
                self.recording.single_publisher[topic] = False
        names = {f"{ns.rstrip('/')}/{n}" for n, ns in self.get_node_names_and_namespaces()}
        for node in RECORDED_NODES:
            if node in names and node not in self._params:
                self._params[node] = None          # fetch once
                self._fetch_parameters(node)

    def _fetch_parameters(self, node):
        """Ask ``node`` for all its parameters (non-blocking; retried while it has no services)."""
        lister = self.create_client(ListParameters, f'{node}/list_parameters')
        getter = self.create_client(GetParameters, f'{node}/get_parameters')
        if not (lister.service_is_ready() and getter.service_is_ready()):
            self.destroy_client(lister)
            self.destroy_client(getter)
            self._params.pop(node)                 # again at the next discovery (0.5 s)
            return

        def got_values(names, future):
            values = {n: from_ros(parameter_value_to_python(v))
                      for n, v in zip(names, future.result().values)}
            self._params[node] = values
            rec = self.recording
            rec.values[node] = dict(values, **rec.values.get(node, {}))
            files = {name: file_identity(kind, values[name])
                     for name, kind in (('urdf', 'urdf'), ('model', 'models')) if name in values}
            rec.pending.put(('metadata', f'pd_teleop.parameters {node}',
                             {'node': node, 'time_ns': str(time.time_ns()), 'parameters': values,
                              'files': files}))
            self.get_logger().info(f'parameters of {node} recorded ({len(values)})')

        def got_names(future):
            names = list(future.result().result.names)
            getter.call_async(GetParameters.Request(names=names)).add_done_callback(
                lambda f: got_values(names, f))
        lister.call_async(ListParameters.Request()).add_done_callback(got_names)

    def close(self):
        """Stop taking, write the counts and the changes, close the file, print the report."""
        self.recording.stop()
        self.recording.report()
        if self.recording.error:
            print(f'recorder: error: {self.recording.error}', file=sys.stderr)


def _package_version():
    try:
        return version('pd_teleop')
    except PackageNotFoundError:
        return 'unknown (source tree)'


def main(argv=None):
    ap = argparse.ArgumentParser(prog='recorder', description=__doc__.splitlines()[0])
    ap.add_argument('topics', nargs='*', help='topics to record (default: the two sites\')')
    ap.add_argument('-o', '--output', type=Path, default=None,
                    help='the .mcap file (default: session-<time>.mcap here)')
    ap.add_argument('--discovery-timeout', type=float, default=5.0,
                    help='seconds to wait for the publishers of explicit topics (default 5)')
    ap.add_argument('--priority', type=int, default=PRIORITY,
                    help=f'SCHED_FIFO priority of the recorder\'s threads, below the servo loops\' '
                         f'(default {PRIORITY}; 0: normal scheduling; needs root or CAP_SYS_NICE, '
                         f'else normal scheduling)')
    args, ros_args = ap.parse_known_args(argv if argv is not None else sys.argv[1:])
    if not 0 <= args.priority <= 99:
        ap.error(f'--priority must be in [0, 99], got {args.priority}')
    path = args.output or Path(time.strftime('session-%Y%m%d-%H%M%S.mcap'))
    return spin(lambda: Recorder(path, args.topics, args.discovery_timeout, args.priority),
                ['recorder', *ros_args])


if __name__ == '__main__':
    raise SystemExit(main())
