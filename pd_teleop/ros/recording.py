"""The recorder's recording thread, and what rosbag2 records of a topic (QoS, type hash, distro).

``RecordingThread`` takes the recorder's subscriptions (``rclpy_api.PolledSubscription``)
through a reorder buffer to the MCAP writer in reception order (``pd_teleop.nodes.recorder``),
counts what it received, wrote and never received, the most taken in a round and the ingest
latency, and keeps the changes seen on ``/parameter_events``. The executor hands it new
channels and metadata records through ``pending`` (the writer is the thread's only). What the
sites' topics make for a 3-D view (``ros.scene.SceneFeed``: ``/tf``, ``/tf_static``, the
peer-pose markers) is written beside the message it came from, at its log time.
"""
import hashlib
import importlib
import os
import queue
import sys
import threading
import time
from pathlib import Path

from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from pd_teleop.recording.mcap_session import INFINITE, ReorderBuffer
from pd_teleop.resources import data_path
from pd_teleop.recording.msgdef import definition, type_hash as hash_of
from pd_teleop.ros.parameters import from_ros
from pd_teleop.ros.scene import MADE, SceneFeed
from pd_teleop.ros.startup import StartupError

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
    profiles = [{
        'history': q.history.name.lower(), 'depth': q.depth,
        'reliability': q.reliability.name.lower(), 'durability': q.durability.name.lower(),
        'deadline': _duration(q.deadline), 'lifespan': _duration(q.lifespan),
        'liveliness': q.liveliness.name.lower(),
        'liveliness_lease_duration': _duration(q.liveliness_lease_duration)}
        for q in (i.qos_profile for i in infos)]
    reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = infos and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                            for i in infos)
    sub = QoSProfile(depth=DEPTH, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
    return profiles, sub


def made_qos(topic):
    """The offered QoS recorded for a topic the recorder makes: tf2's (``/tf_static`` latched)."""
    static = topic == '/tf_static'
    return [{'history': 'keep_last', 'depth': 1 if static else 100, 'reliability': 'reliable',
             'durability': 'transient_local' if static else 'volatile',
             'deadline': dict(INFINITE), 'lifespan': dict(INFINITE), 'liveliness': 'automatic',
             'liveliness_lease_duration': dict(INFINITE)}]


def file_identity(kind, name):
    """{name, path, sha256} of a package data file (or the error if it cannot be found)."""
    try:
        path = Path(name) if name.startswith('/') else data_path(kind, name)
        return {'name': name, 'path': str(path), 'sha256': hashlib.sha256(path.read_bytes()).hexdigest()}
    except (FileNotFoundError, OSError, ValueError) as exc:
        return {'name': name, 'error': str(exc)}


class RecordingThread:
    """The recording thread of ``writer`` (module docstring); ``recorded_nodes``: the nodes
    whose parameter changes are kept; ``log``: a logger; ``priority``: SCHED_FIFO of the
    process's threads where permitted (0: normal scheduling)."""

    def __init__(self, writer, recorded_nodes, log, priority):
        self.writer, self.recorded_nodes, self.log, self.priority = writer, recorded_nodes, log, priority
        self.scheduling, self.error = None, None
        self.received, self.gaps, self._last_seq = {}, {}, {}
        self.peak = {}                       # topic -> most messages taken in one round
        self.latency = [0] * 100_000         # ingest latency histogram, LATENCY_BIN_NS bins
        self.drain = {}                      # what the stop took and how long it took
        self.single_publisher = {}           # topic -> one publisher (sequence gaps mean something)
        self._subs = {}                      # topic -> subscription (this thread only)
        self.pending = queue.SimpleQueue()   # writer work from the executor thread
        self.values = {}                     # node -> current parameter values
        self.changes = []
        self._buffer = ReorderBuffer()
        self.scene = SceneFeed(log.warn)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._record, name='recorder', daemon=True)
        self._thread.start()

    def add_topic(self, topic, single_publisher):
        self.received[topic], self.gaps[topic], self.peak[topic] = 0, 0, 0
        self.single_publisher[topic] = single_publisher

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
            self.log.error(f'recording stopped: {self.error}')
        except Exception as exc:  # noqa: BLE001 - never stop silently
            self.error = f'recording stopped by an unexpected error: {exc!r}'
            self.log.error(self.error)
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
        self.log.info(f'threads: {self.scheduling}')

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
                work = self.pending.get_nowait()
            except queue.Empty:
                return
            if work[0] == 'channel':
                self.writer.add_channel(*work[1:4], work[4], work[5])
                self._subs[work[1]] = work[6]
            else:
                self.writer.metadata(work[1], work[2])

    def _take_round(self, subs=None):
        """Take up to MAX_TAKE messages from each subscription into the reorder buffer:
        (messages taken, horizon), every message received before the horizon taken (one cut
        off at MAX_TAKE may hold more after its last one)."""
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
                for made, cdr in self.scene.offer(topic, data, last):
                    if made not in self.writer.channels:
                        self.writer.add_channel(made, MADE[made], definition(MADE[made]),
                                                made_qos(made), hash_of(MADE[made]))
                    push(last, made, cdr, last, 0)
            if k:
                if not self.received[topic]:
                    self.log.info(f'first message on {topic}')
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
        if self.single_publisher[topic] and last is not None and seq > last + 1:
            self.gaps[topic] += seq - last - 1
        self._last_seq[topic] = seq

    def _parameter_event(self, data, received_ns):
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.serialization import deserialize_message
        ev = deserialize_message(data, ParameterEvent)
        if ev.node not in self.recorded_nodes:
            return
        current = self.values.setdefault(ev.node, {})
        for p in ev.new_parameters:                 # declared (start-up): a value, not a change
            current[p.name] = from_ros(parameter_value_to_python(p.value))
        for p in ev.changed_parameters:
            new = from_ros(parameter_value_to_python(p.value))
            self.changes.append({'time_ns': received_ns, 'node': ev.node,
                                 'name': p.name, 'old': current.get(p.name), 'new': new})
            current[p.name] = new

    def stop(self):
        """Stop the thread, which takes what waits, writes it and closes the file."""
        self._stop.set()
        self._thread.join(DRAIN_S + 4.0)
        if self._thread.is_alive():
            self.error = self.error or 'the recording thread did not stop; the file is left unclosed'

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
            gaps = self.gaps[topic] if self.single_publisher[topic] else 'n/a'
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
