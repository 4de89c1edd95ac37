"""``recorder``: record a teleoperation session to one MCAP file (``ros2 run pd_teleop recorder``).

    recorder [-o session.mcap] [TOPIC ...]

Without topics it records everything the two sites publish (``SITE_TOPICS``), subscribing
to each when it appears; with topics it records those and refuses to start if one has no
publisher within ``--discovery-timeout`` seconds. The file is what ``ros2 bag record -s
mcap`` writes (see ``pd_teleop.recording``): raw CDR as received (raw subscriptions, no
decode/encode), complete ``ros2msg`` schemas, ``cdr`` channels with the offered QoS
profiles, log time = reception, publish time = the publisher's source timestamp.

Messages are taken from the subscriptions in batches by a thread of its own (no executor
round per message) with a transport history of ``DEPTH``; the executor only discovers
topics and nodes and fetches parameters. At the end (SIGINT, SIGTERM) it prints, per topic,
the messages received and written and the gaps in the publisher's sequence numbers
(messages the transport lost before they reached the recorder; single-publisher topics).

Session metadata: ``pd_teleop.session`` (start time, package version, ROS distro), one
``pd_teleop.parameters`` record per controller or sim_device node when it is first seen
(all its parameters, and the SHA-256 of its URDF and MuJoCo model files), and
``pd_teleop.parameter_changes`` at the end (time, node, name, old and new value of every
change seen on ``/parameter_events``, which is recorded as a topic too).
"""
import argparse
import hashlib
import importlib
import os
import queue
import sys
import threading
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from pd_teleop.recording.msgdef import DefinitionNotFound, definition
from pd_teleop.ros.parameters import plain
from pd_teleop.recording.mcap_session import INFINITE, SessionWriter
from pd_teleop.resources import data_path
from pd_teleop.ros.servo_io import servo_node
from pd_teleop.ros.startup import StartupError, spin, watch_failure

SITES = ('local', 'remote')
SITE_TOPICS = tuple(f'/{s}/{t}' for s in SITES for t in (
    'pose', 'controller/pose_error', 'controller/velocity_estimate', 'controller/joint_state',
    'controller/energy', 'joint_states', 'effort_command', 'human_wrench')) + (
    '/diagnostics', '/parameter_events')
RECORDED_NODES = tuple(f'/{s}/{n}' for s in SITES for n in ('controller', 'sim_device'))
DEPTH = 1000      #: transport history per topic: ~0.5 s of a 1 kHz topic between batches


class RecorderError(StartupError):
    """The recording cannot start or continue; the message says why."""


def message_class(type_name):
    pkg, kind, name = type_name.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError) as exc:
        raise RecorderError(f'message type {type_name} is not installed: {exc}') from exc


def _duration(d):
    ns = d.nanoseconds
    return dict(INFINITE) if ns <= 0 or ns >= 9223372036854775807 else {
        'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def offered_qos(infos):
    """rosbag2-style QoS dicts of the publishers, and the profile to subscribe with."""
    profiles = []
    for info in infos:
        q = info.qos_profile
        profiles.append({
            'history': q.history.name.lower(), 'depth': q.depth,
            'reliability': q.reliability.name.lower(), 'durability': q.durability.name.lower(),
            'deadline': _duration(q.deadline), 'lifespan': _duration(q.lifespan),
            'liveliness': q.liveliness.name.lower(),
            'liveliness_lease_duration': _duration(q.liveliness_lease_duration)})
    reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = infos and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                            for i in infos)
    sub = QoSProfile(depth=DEPTH, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
    return profiles, sub


def file_identity(kind, name):
    """{name, path, sha256} of a package data file (or the error if it cannot be found)."""
    try:
        path = Path(name) if name.startswith('/') else data_path(kind, name)
        return {'name': name, 'path': str(path), 'sha256': hashlib.sha256(path.read_bytes()).hexdigest()}
    except (FileNotFoundError, OSError, ValueError) as exc:
        return {'name': name, 'error': str(exc)}


class Recorder(Node):
    def __init__(self, path, topics=None, discovery_timeout=5.0):
        super().__init__('recorder')
        self.explicit = list(topics or [])
        self.wanted = self.explicit or list(SITE_TOPICS)
        self.io = servo_node(self)
        self.error = None
        self.received, self.gaps, self._last_seq = {}, {}, {}
        self._subs = {}                      # topic -> subscription (recording thread only)
        self._asked, self._refused = set(), set()
        self._single_publisher = {}
        self._pending = queue.SimpleQueue()  # writer work from the executor thread
        self._params = {}                    # node -> parameters at first sight (None: asked)
        self._values = {}                    # node -> current values (snapshot + events)
        self.changes = []
        if self.explicit:
            self._wait_for_explicit(discovery_timeout)
        try:
            self.writer = SessionWriter(path)
        except OSError as exc:
            raise RecorderError(str(exc)) from exc
        self.writer.metadata('pd_teleop.session', {
            'start_time': time.strftime('%Y-%m-%dT%H:%M:%S%z'), 'start_time_ns': str(time.time_ns()),
            'package_version': _package_version(), 'ros_distro': os.environ.get('ROS_DISTRO', 'jazzy'),
            'topics': self.wanted, 'host': os.uname().nodename})
        self._discover()
        self.create_timer(0.5, self._discover)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._record, name='recorder', daemon=True)
        self._thread.start()
        watch_failure(self, 0.1)

    @property
    def failed(self):
        """The recording stopped (a write failed); ``spin`` then ends with status 1."""
        return self.error is not None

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
            self._single_publisher[topic] = len(infos) == 1
            self.received[topic], self.gaps[topic] = 0, 0
            sub = self.io.create_subscription(cls, topic, lambda m: None, sub_qos, raw=True)
            # the recording thread registers the channel, then starts taking from it
            self._pending.put(('channel', topic, type_name, text, profiles, sub))
            self._asked.add(topic)
            self.get_logger().info(f'recording {topic} [{type_name}]')
        for topic in self._asked:                   # more publishers: sequence gaps mean nothing
            self._single_publisher[topic] = len(self.get_publishers_info_by_topic(topic)) == 1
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
            values = {n: plain(parameter_value_to_python(v))
                      for n, v in zip(names, future.result().values)}
            self._params[node] = values
            self._values[node] = dict(values, **self._values.get(node, {}))
            files = {}
            if 'urdf' in values:
                files['urdf'] = file_identity('urdf', values['urdf'])
            if 'model' in values:
                files['model'] = file_identity('models', values['model'])
            self._pending.put(('metadata', f'pd_teleop.parameters {node}',
                               {'node': node, 'time_ns': str(time.time_ns()),
                                'parameters': values, 'files': files}))
            self.get_logger().info(f'parameters of {node} recorded ({len(values)})')

        def got_names(future):
            names = list(future.result().result.names)
            getter.call_async(GetParameters.Request(names=names)).add_done_callback(
                lambda f: got_values(names, f))
        lister.call_async(ListParameters.Request()).add_done_callback(got_names)

    # --- recording thread --------------------------------------------------------------------
    def _record(self):
        try:
            while not self._stop.is_set():
                if not self._take_all():
                    time.sleep(0.0005)
            self._take_all()
        except OSError as exc:
            self.error = f'write to {self.writer.path} failed: {exc}'
            self.get_logger().error(f'recording stopped: {self.error}')
        except Exception as exc:  # noqa: BLE001 - never stop silently
            self.error = f'recording stopped by an unexpected error: {exc!r}'
            self.get_logger().error(self.error)

    def _take_all(self):
        while True:
            try:
                work = self._pending.get_nowait()
            except queue.Empty:
                break
            if work[0] == 'channel':
                self.writer.add_channel(*work[1:5])
                self._subs[work[1]] = work[5]
            else:
                self.writer.metadata(work[1], work[2])
        n = 0
        for topic, sub in self._subs.items():
            while True:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, True)
                if taken is None:
                    break
                data, info = taken
                self.received[topic] += 1
                seq = info.get('publication_sequence_number') or 0
                self._count_gap(topic, seq)
                if topic == '/parameter_events':
                    self._parameter_event(data, info)
                self.writer.write(topic, data, info['received_timestamp'],
                                  info['source_timestamp'] or info['received_timestamp'], seq)
                n += 1
        return n

    def _count_gap(self, topic, seq):
        last = self._last_seq.get(topic)
        if self._single_publisher[topic] and last is not None and seq > last + 1:
            self.gaps[topic] += seq - last - 1
        self._last_seq[topic] = seq

    def _parameter_event(self, data, info):
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.serialization import deserialize_message
        ev = deserialize_message(data, ParameterEvent)
        if ev.node not in RECORDED_NODES:
            return
        current = self._values.setdefault(ev.node, {})
        for p in ev.new_parameters:                 # declared (start-up): a value, not a change
            current[p.name] = plain(parameter_value_to_python(p.value))
        for p in ev.changed_parameters:
            new = plain(parameter_value_to_python(p.value))
            self.changes.append({'time_ns': info['received_timestamp'], 'node': ev.node,
                                 'name': p.name, 'old': current.get(p.name), 'new': new})
            current[p.name] = new

    def close(self):
        """Stop taking, write the counts and the changes, close the file, print the report."""
        self._finish()
        self.report()
        if self.error:
            print(f'recorder: error: {self.error}', file=sys.stderr)

    def _finish(self):
        self._stop.set()
        self._thread.join(5.0)
        if self._thread.is_alive():
            self.error = self.error or 'the recording thread did not stop; the file is left unclosed'
            return
        try:
            if not self.writer.closed:
                self.writer.metadata('pd_teleop.parameter_changes', {'changes': self.changes})
                self.writer.metadata('pd_teleop.counts', {
                    'received': self.received, 'written': self.writer.written, 'gaps': self.gaps})
                self.writer.close()
        except OSError as exc:
            self.error = self.error or f'closing {self.writer.path} failed: {exc}'
        self.io.destroy_node()

    def report(self, stream=sys.stdout):
        print(f'recorded {self.writer.path}:', file=stream)
        for topic in sorted(self.received):
            print(f'  {topic:<40} received {self.received[topic]:>7}  written '
                  f'{self.writer.written.get(topic, 0):>7}  lost in transport '
                  f'{self.gaps[topic] if self._single_publisher[topic] else "n/a":>5}', file=stream)
        if self.changes:
            print(f'  {len(self.changes)} parameter changes', file=stream)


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
    args, ros_args = ap.parse_known_args(argv if argv is not None else sys.argv[1:])
    path = args.output or Path(time.strftime('session-%Y%m%d-%H%M%S.mcap'))
    return spin(lambda: Recorder(path, args.topics, args.discovery_timeout),
                ['recorder', *ros_args])


if __name__ == '__main__':
    raise SystemExit(main())
