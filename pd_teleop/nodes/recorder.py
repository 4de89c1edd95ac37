"""``recorder``: record a teleoperation session to one MCAP file (``ros2 run pd_teleop recorder``).

    recorder [-o session.mcap] [TOPIC ...]

Without topics it records everything the two sites publish (``SITE_TOPICS``), subscribing
to each when it appears; with topics it records those and refuses to start if one has no
publisher within ``--discovery-timeout`` seconds. The file is what ``ros2 bag record -s
mcap`` writes (see ``pd_teleop.recording``): raw CDR as received (raw subscriptions, no
decode/encode), complete ``ros2msg`` schemas, ``cdr`` channels with the offered QoS
profiles, log time = reception, publish time = the publisher's source timestamp.

Messages are taken from the subscriptions by a thread of its own (no executor round per
message; the executor only discovers topics and nodes and fetches parameters), with a
transport history of ``DEPTH`` per topic. Each round takes what waits on every
subscription (at most ``MAX_TAKE`` per subscription, so a round always ends and a stop is
honoured within a round even when messages arrive faster than they are taken), holds
them in a reorder buffer and writes, in reception order (rmw's ``received_timestamp``),
those received more than ``REORDER_NS`` before the round began; the file's log times
therefore never decrease. A message that still arrives later than that is written at the
latest log time so far and counted as late. A chunk is closed every ``FLUSH_PERIOD``.
The process's threads (the transport's receive threads too) run at SCHED_FIFO
``--priority`` (default ``PRIORITY``, below the servo loops) where that is permitted, so
busy processes do not starve them; ``--priority 0`` leaves them to normal scheduling.

At the end (SIGINT, SIGTERM) the recording thread takes what is still waiting (at most
``DRAIN_S`` seconds), writes everything it took, the counts and rosbag2's final metadata and
closes the file; then the recorder prints, per topic, the messages received and written,
the late ones and the gaps in the publisher's sequence numbers (messages the recorder
never received: lost in transport or overwritten in its queue of ``DEPTH``;
single-publisher topics), and the ingest latency (publication to the hand-over to the MCAP
writer).

Session metadata: rosbag2's ``rosbag2`` record at the start and the end (see
``pd_teleop.recording.mcap_session``); ``pd_teleop.session`` (start time, package version,
ROS distro, topics, host); one ``pd_teleop.parameters <node>`` record per controller or
sim_device node when it is first seen (all its parameters, and the SHA-256 of its URDF and
MuJoCo model files); at the end ``pd_teleop.parameter_changes`` (time, node, name, old and
new value of every change seen on ``/parameter_events``, which is recorded as a topic too)
and ``pd_teleop.counts`` (``counts()``: per topic received, written, not written, late,
sequence gaps, the most taken in one round; the ingest latency; what the stop took).
The full description of the file is ``docs/recording.md``.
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
from pd_teleop.ros.parameters import from_ros
from pd_teleop.recording.mcap_session import INFINITE, ReorderBuffer, SessionWriter
from pd_teleop.resources import data_path
from pd_teleop.ros.rclpy_api import PolledSubscription
from pd_teleop.defaults import ROLES
from pd_teleop.ros.startup import StartupError, spin, watch_failure

SITES = ROLES
SITE_TOPICS = tuple(f'/{s}/{t}' for s in SITES for t in (
    'pose', 'controller/pose_error', 'controller/velocity_estimate', 'controller/joint_state',
    'controller/energy', 'controller/model', 'link', 'joint_states', 'effort_command',
    'human_wrench')) + (
    '/diagnostics', '/parameter_events')
RECORDED_NODES = tuple(f'/{s}/{n}' for s in SITES for n in ('controller', 'sim_device'))
DEPTH = 1000          #: transport history per topic: 1 s of a 1 kHz topic
MAX_TAKE = 200        #: messages taken from one subscription per round
REORDER_NS = 5_000_000  #: a message is written once the rounds are this far past its reception
POLL_S = 0.001        #: pause of the recording thread when nothing was waiting
FLUSH_PERIOD = 0.5    #: seconds between chunk closes: what a SIGKILL can lose
DRAIN_S = 1.0         #: at most this long taking what still waits at the stop
PRIORITY = 40         #: SCHED_FIFO priority of the recorder's threads: below the servo loops' 50
LATENCY_BIN_NS = 100_000   #: 0.1 ms bins of the ingest latency histogram (up to 10 s)


class RecorderError(StartupError):
    """The recording cannot start or continue; the message says why."""


def message_class(type_name):
    pkg, kind, name = type_name.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError) as exc:
        raise RecorderError(f'message type {type_name} is not installed: {exc}') from exc


def _duration(d):
    """rmw_time_t {sec, nsec} of a Duration, as rosbag2 writes it (infinite: INFINITE)."""
    ns = d.nanoseconds
    return dict(INFINITE) if ns >= 9223372036854775807 else {
        'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def type_hash(infos):
    """rosbag2's ``type_description_hash_for_topic``: the publishers' common RIHS01 hash,
    "" if none has one or they disagree."""
    hashes = {str(i.topic_type_hash) for i in infos
              if getattr(i, 'topic_type_hash', None) is not None and i.topic_type_hash.version > 0}
    if len(hashes) != 1:
        return ''
    (h,) = hashes
    return h if h.startswith('RIHS01_') else ''


def ros_distro():
    """$ROS_DISTRO, else the distro of the installed rclpy wheels (``ros-<distro>-rclpy``)."""
    if os.environ.get('ROS_DISTRO'):
        return os.environ['ROS_DISTRO']
    from importlib.metadata import distributions
    for d in distributions():
        name = (d.metadata['Name'] or '').lower()
        if name.startswith('ros-') and name.endswith('-rclpy') and name.count('-') == 2:
            return name.split('-')[1]
    return ''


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
    def __init__(self, path, topics=None, discovery_timeout=5.0, priority=PRIORITY):
        super().__init__('recorder')
        self.priority, self.scheduling = priority, None
        self.explicit = list(topics or [])
        self.wanted = self.explicit or list(SITE_TOPICS)
        self.error = None
        self.received, self.gaps, self._last_seq = {}, {}, {}
        self.peak = {}                       # topic -> most messages taken in one round
        self.latency = [0] * 100_000         # ingest latency histogram, LATENCY_BIN_NS bins
        self.drain = {}                      # what the stop took and how long it took
        self._subs = {}                      # topic -> subscription (recording thread only)
        self._asked, self._refused = set(), set()
        self._single_publisher = {}
        self._pending = queue.SimpleQueue()  # writer work from the executor thread
        self._params = {}                    # node -> parameters at first sight (None: asked)
        self._values = {}                    # node -> current values (snapshot + events)
        self.changes = []
        if self.explicit:
            self._wait_for_explicit(discovery_timeout)
        distro = ros_distro()
        try:
            self.writer = SessionWriter(path, flush_period=FLUSH_PERIOD, ros_distro=distro)
        except OSError as exc:
            raise RecorderError(str(exc)) from exc
        self._buffer = ReorderBuffer()
        self.writer.metadata('pd_teleop.session', {
            'start_time': time.strftime('%Y-%m-%dT%H:%M:%S%z'), 'start_time_ns': str(time.time_ns()),
            'package_version': _package_version(), 'ros_distro': distro,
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
            self.received[topic], self.gaps[topic], self.peak[topic] = 0, 0, 0
            # taken by the recording thread only: no executor runs it
            sub = PolledSubscription(self, cls, topic, lambda m: None, sub_qos, raw=True)
            # the recording thread registers the channel, then starts taking from it
            self._pending.put(('channel', topic, type_name, text, profiles, type_hash(infos), sub))
            self._asked.add(topic)
            self.get_logger().info(f'recording {topic} [{type_name}]')
        for topic in self._asked:                   # more publishers: sequence gaps mean nothing
            if len(self.get_publishers_info_by_topic(topic)) > 1:
                self._single_publisher[topic] = False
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
        self._set_priority()
        try:
            while not self._stop.is_set():
                self._do_pending()
                round_start = time.time_ns()
                taken, horizon = self._take_round()
                self._write(self._buffer.pop_until(min(horizon, round_start - REORDER_NS)))
                self.writer.maybe_flush()
                if not taken:
                    time.sleep(POLL_S)
            self._stop_taking()
        except OSError as exc:
            self.error = f'write to {self.writer.path} failed: {exc}'
            self.get_logger().error(f'recording stopped: {self.error}')
        except Exception as exc:  # noqa: BLE001 - never stop silently
            self.error = f'recording stopped by an unexpected error: {exc!r}'
            self.get_logger().error(self.error)
        self._close_file()

    def _set_priority(self):
        """SCHED_FIFO at ``priority`` for every thread of the process (the transport's receive
        threads, the executor, this one) if permitted (root or CAP_SYS_NICE)."""
        from pd_teleop.servo import raise_threads
        self.scheduling = 'SCHED_OTHER'
        if self.priority > 0:
            _, refused = raise_threads(lambda name: True, self.priority)
            self.scheduling = (f'SCHED_FIFO {self.priority}' if refused is None else
                               f'SCHED_OTHER (SCHED_FIFO {self.priority} refused: {refused})')
        self.get_logger().info(f'threads: {self.scheduling}')

    def _close_file(self):
        """The parameter changes, the counts, rosbag2's final record; the file closed."""
        try:
            if not self.writer.closed:
                self.writer.metadata('pd_teleop.parameter_changes', {'changes': self.changes})
                self.writer.metadata('pd_teleop.counts', self.counts())
                self.writer.close()
        except OSError as exc:
            self.error = self.error or f'closing {self.writer.path} failed: {exc}'

    def _do_pending(self):
        while True:
            try:
                work = self._pending.get_nowait()
            except queue.Empty:
                return
            if work[0] == 'channel':
                self.writer.add_channel(*work[1:4], work[4], work[5])
                self._subs[work[1]] = work[6]
            else:
                self.writer.metadata(work[1], work[2])

    def _take_round(self, subs=None):
        """Take up to MAX_TAKE messages from each subscription into the reorder buffer.

        Returns (messages taken, horizon): every message received before the horizon has
        been taken (a subscription cut off at MAX_TAKE may hold more after its last one).
        """
        n, horizon = 0, float('inf')
        push = self._buffer.push
        for topic, sub in (subs or self._subs).items():
            k, last = 0, None
            while k < MAX_TAKE:
                taken = sub.take_one()
                if taken is None:
                    break
                data, info = taken
                k += 1
                seq = info.get('publication_sequence_number') or 0
                last = info.get('received_timestamp') or time.time_ns()
                self._count_gap(topic, seq)
                if topic == '/parameter_events':
                    self._parameter_event(data, last)
                push(last, topic, data, info.get('source_timestamp') or last, seq)
            if k:
                if not self.received[topic]:
                    self.get_logger().info(f'first message on {topic}')
                self.received[topic] += k
                self.peak[topic] = max(self.peak[topic], k)
                n += k
                if k == MAX_TAKE:
                    horizon = min(horizon, last)
        return n, horizon

    def _write(self, batch):
        write, hist = self.writer.write, self.latency
        top = len(hist) - 1
        for item in batch:
            write(*item)
        now = time.time_ns()                       # handed over: the ingest latency ends here
        for item in batch:
            i = (now - item[3]) // LATENCY_BIN_NS
            hist[i if 0 <= i < top else (top if i > 0 else 0)] += 1

    def _stop_taking(self):
        """Take what is still waiting (each subscription until it is empty, at most DRAIN_S),
        then write everything taken."""
        start = time.monotonic()
        waiting = dict(self._subs)
        while waiting and time.monotonic() - start < DRAIN_S:
            self._do_pending()
            for topic in list(waiting):
                taken, _ = self._take_round({topic: waiting[topic]})
                if taken < MAX_TAKE:
                    waiting.pop(topic)
        self._write(self._buffer.pop_all())
        self.drain = {'seconds': round(time.monotonic() - start, 3),
                      'still_waiting': sorted(waiting)}

    def _count_gap(self, topic, seq):
        last = self._last_seq.get(topic)
        if self._single_publisher[topic] and last is not None and seq > last + 1:
            self.gaps[topic] += seq - last - 1
        self._last_seq[topic] = seq

    def _parameter_event(self, data, received_ns):
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.serialization import deserialize_message
        ev = deserialize_message(data, ParameterEvent)
        if ev.node not in RECORDED_NODES:
            return
        current = self._values.setdefault(ev.node, {})
        for p in ev.new_parameters:                 # declared (start-up): a value, not a change
            current[p.name] = from_ros(parameter_value_to_python(p.value))
        for p in ev.changed_parameters:
            new = from_ros(parameter_value_to_python(p.value))
            self.changes.append({'time_ns': received_ns, 'node': ev.node,
                                 'name': p.name, 'old': current.get(p.name), 'new': new})
            current[p.name] = new

    def close(self):
        """Stop taking, write the counts and the changes, close the file, print the report."""
        self._finish()
        self.report()
        if self.error:
            print(f'recorder: error: {self.error}', file=sys.stderr)

    def _finish(self):
        """Stop the recording thread, which takes what waits, writes it and closes the file."""
        self._stop.set()
        self._thread.join(DRAIN_S + 4.0)
        if self._thread.is_alive():
            self.error = self.error or 'the recording thread did not stop; the file is left unclosed'
            return

    def counts(self):
        """What was received, written and lost where (the ``pd_teleop.counts`` record)."""
        written = dict(self.writer.written)
        return {
            'received': self.received,                      # taken from the subscriptions
            'written': written,
            'not_written': {t: n - written.get(t, 0) for t, n in self.received.items()},
            'gaps': dict(self.gaps),                        # single-publisher topics only
            'late': dict(self.writer.late), 'max_late_ms': self.writer.max_late_ns * 1e-6,
            'peak_per_round': self.peak,
            'ingest_latency_ms': self.latency_summary(),
            'stop': self.drain,
            'scheduling': {'threads': self.scheduling},
        }

    def latency_summary(self):
        """{messages, median, p99, max} [ms] of publication (source timestamp) to write,
        each the upper edge of its 0.1 ms histogram bin."""
        import numpy as np
        hist = np.asarray(self.latency)
        n = int(hist.sum())
        if not n:
            return {'messages': 0, 'median': None, 'p99': None, 'max': None}
        cum = np.cumsum(hist)

        def edge(i):
            return round((int(i) + 1) * LATENCY_BIN_NS * 1e-6, 3)
        return {'messages': n, 'median': edge(np.searchsorted(cum, 0.5 * n)),
                'p99': edge(np.searchsorted(cum, 0.99 * n)), 'max': edge(np.flatnonzero(hist)[-1])}

    def report(self, stream=sys.stdout):
        print(f'recorded {self.writer.path}:', file=stream)
        for topic in sorted(self.received):
            gaps = self.gaps[topic] if self._single_publisher[topic] else 'n/a'
            print(f'  {topic:<40} received {self.received[topic]:>7}  written '
                  f'{self.writer.written.get(topic, 0):>7}  late {self.writer.late.get(topic, 0):>5}'
                  f'  never received (sequence gaps) {gaps:>5}', file=stream)
        lat = self.latency_summary()
        if lat['messages']:
            print(f"  ingest latency (publication to write): median {lat['median']:.1f} ms, "
                  f"p99 {lat['p99']:.1f} ms, max {lat['max']:.1f} ms", file=stream)
        if self.drain:
            print(f"  stop: took what was waiting in {self.drain['seconds']:.3f} s"
                  + (f"; still arriving on {', '.join(self.drain['still_waiting'])}"
                     if self.drain['still_waiting'] else ''), file=stream)
        print(f'  threads: {self.scheduling}', file=stream)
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
