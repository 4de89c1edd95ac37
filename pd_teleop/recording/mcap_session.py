"""Session files: MCAP as rosbag2 Jazzy writes it (ros2 profile), and a reader that survives a crash.

Writing (``SessionWriter``), the records rosbag2's MCAP storage plugin writes
(``rosbag2_storage_mcap/src/mcap_storage.cpp``, Jazzy):

* the header with profile ``ros2``;
* a ``rosbag2`` metadata record with key ``serialized_metadata`` (rosbag2's ``BagMetadata``,
  version 9, as yaml-cpp dumps it) when the file is opened and again when it is closed;
  ``ros2 bag info`` reads the last one (ROS distro, per-topic QoS and type hash);
* one schema per message type (encoding ``ros2msg``, the complete definition from
  ``pd_teleop.recording.msgdef``), one channel per topic (message encoding ``cdr``, metadata
  ``offered_qos_profiles``: rosbag2's YAML of the publishers' QoS, and ``topic_type_hash``:
  the type's ``RIHS01_...`` hash, empty where the publishers do not agree on one);
* messages with log time = reception (rmw's ``received_timestamp``) and publish time = the
  publisher's ``source_timestamp``, as rosbag2 writes them; the sequence field holds the
  publisher's sequence number (the MCAP specification's meaning; rosbag2 writes 0);
* zstd-compressed chunks (as rosbag2's ``zstd_fast`` preset). Each closed chunk and each
  metadata record is flushed at once, and a chunk is closed at least every
  ``flush_period`` seconds (``maybe_flush``), so a killed writer loses at most that much.

Log times never decrease in the file (``mcap doctor`` warns otherwise): messages come in
reception order through a ``ReorderBuffer``; one that would still go back in time is
written at the latest log time so far and counted in ``late``, never dropped. The session
metadata (``pd_teleop.nodes.recorder``) are MCAP metadata records, each written at once.

Reading (``read_session``): decodes with mcap-ros2-support from the schemas in the file; a
file cut short is read sequentially up to the last complete record.
"""
import heapq
import json
import re
import struct
import time
from pathlib import Path

from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

PROFILE = 'ros2'
LIBRARY = 'pd_teleop recorder'
STORAGE_ID = 'mcap'
BAG_METADATA_VERSION = 9                       # rosbag2_storage BagMetadata, Jazzy
INFINITE = {'sec': 9223372036, 'nsec': 854775807}   # rmw's "infinite" duration, as rosbag2
TIME_MAX_NS = 9223372036854775807               # rosbag2's starting time before a message


def qos_yaml(profiles):
    """rosbag2's ``offered_qos_profiles`` YAML (metadata version 9) for a list of dicts of
    history, depth, reliability, durability, liveliness (rmw's lower-case names) and
    deadline, lifespan, liveliness_lease_duration as {sec, nsec}."""
    return yaml_cpp_dump(qos_nodes(profiles))


def qos_nodes(profiles):
    keys = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
            'liveliness', 'liveliness_lease_duration')
    return [dict({k: p[k] for k in keys}, avoid_ros_namespace_conventions=False)
            for p in profiles]


# --- yaml-cpp's block style, for the rosbag2 records ------------------------------------------
_PLAIN = re.compile(r'^[A-Za-z0-9_/.][A-Za-z0-9_/.:\-]*$')
_SPECIAL = re.compile(r'^(~|null|Null|NULL|true|True|TRUE|false|False|FALSE|y|Y|yes|Yes|YES|n|N|'
                      r'no|No|NO|on|On|ON|off|Off|OFF|[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)'
                      r'([eE][-+]?[0-9]+)?|0x[0-9a-fA-F]+|0o[0-7]+)$')


def _scalar(v):
    if v is None:
        return '~'
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, int):
        return str(v)
    s = str(v)
    if _PLAIN.match(s) and not _SPECIAL.match(s):
        return s
    return json.dumps(s)                 # a JSON string is a valid YAML double-quoted scalar


def _lines(node, indent):
    pad = ' ' * indent
    if isinstance(node, dict):
        out = []
        for k, v in node.items():
            if isinstance(v, (dict, list)) and v:
                out.append(f'{pad}{k}:')
                out += _lines(v, indent + 2)
            elif isinstance(v, list):             # empty sequence: "[]" on its own line
                out += [f'{pad}{k}:', f'{pad}  []']
            elif isinstance(v, dict):             # empty map: a null node
                out.append(f'{pad}{k}: ~')
            else:
                out.append(f'{pad}{k}: {_scalar(v)}')
        return out
    out = []
    for item in node:
        if isinstance(item, (dict, list)) and item:
            inner = _lines(item, indent + 2)
            out.append(f'{pad}- {inner[0][indent + 2:]}')
            out += inner[1:]
        else:
            out.append(f'{pad}- {_scalar(item) if not isinstance(item, (dict, list)) else "[]"}')
    return out


def yaml_cpp_dump(node):
    """YAML text as yaml-cpp's ``YAML::Dump`` writes rosbag2's records (block style, maps in
    insertion order, sequences indented under their key, no final newline)."""
    return '\n'.join(_lines(node, 0))


def bag_metadata(file_name, ros_distro, topics, start_ns=None, end_ns=None):
    """rosbag2's ``BagMetadata`` (version 9) as a dict in yaml-cpp's key order; topics:
    [{name, type, offered_qos_profiles (dicts), type_description_hash, message_count}];
    start_ns/end_ns: first and last log time (None before any message)."""
    count = sum(t['message_count'] for t in topics)
    start = TIME_MAX_NS if start_ns is None else start_ns
    duration = 0 if start_ns is None else end_ns - start_ns
    return {
        'version': BAG_METADATA_VERSION,
        'storage_identifier': STORAGE_ID,
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [{
            'topic_metadata': {
                'name': t['name'], 'type': t['type'], 'serialization_format': 'cdr',
                'offered_qos_profiles': qos_nodes(t['offered_qos_profiles']),
                'type_description_hash': t['type_description_hash']},
            'message_count': t['message_count']} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [file_name],
        'files': [{'path': file_name, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': {},
        'ros_distro': ros_distro,
    }


class ReorderBuffer:
    """Messages held back until no earlier one can still come: released in log-time order.

    ``push`` (log_time, topic, data, publish_time, sequence); ``pop_until(t)`` returns those
    with log_time <= t, oldest first (ties in the order pushed); ``pop_all`` the rest.
    """

    def __init__(self):
        self._heap, self._n = [], 0

    def __len__(self):
        return len(self._heap)

    def push(self, log_time, topic, data, publish_time, sequence=0):
        heapq.heappush(self._heap, (log_time, self._n, topic, data, publish_time, sequence))
        self._n += 1

    def pop_until(self, t):
        heap, out = self._heap, []
        while heap and heap[0][0] <= t:
            log_time, _, topic, data, publish_time, sequence = heapq.heappop(heap)
            out.append((topic, data, log_time, publish_time, sequence))
        return out

    def pop_all(self):
        return self.pop_until(float('inf'))


class SessionWriter:
    """An MCAP file being recorded (OSError with the path if it cannot be written); ros_distro
    goes to the rosbag2 record (rosbag2 writes ``$ROS_DISTRO``, "" if unset)."""

    def __init__(self, path, chunk_size=256 * 1024, flush_period=0.5, ros_distro=''):
        self.path = Path(path)
        try:
            self._file = open(self.path, 'wb')
        except OSError as exc:
            raise OSError(f'cannot write the recording {self.path}: {exc.strerror}') from exc
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self.ros_distro = ros_distro
        self._schemas = {}
        self._topics = {}           # topic -> rosbag2 topic metadata (without the count)
        self.channels = {}          # topic -> channel id
        self.written = {}           # topic -> messages written
        self.late = {}              # topic -> messages whose log time was raised to keep order
        self.max_late_ns = 0        # the largest such correction
        self.first_ns = self.last_ns = None
        self.flush_period = flush_period
        self._last_flush = time.monotonic()
        self.closed = False
        self._rosbag2_metadata()

    def add_channel(self, topic, type_name, definition, qos_profiles, type_hash=''):
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding='ros2msg', data=definition.encode())
        self.channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[type_name],
            metadata={'offered_qos_profiles': qos_yaml(qos_profiles),
                      'topic_type_hash': type_hash})
        self._topics[topic] = {'name': topic, 'type': type_name,
                               'offered_qos_profiles': list(qos_profiles),
                               'type_description_hash': type_hash}
        self.written[topic] = self.late[topic] = 0

    def write(self, topic, data, log_time, publish_time, sequence=0):
        """One message; its log time is raised to the latest written if it is earlier."""
        last = self.last_ns
        if last is None:
            self.first_ns = log_time
        elif log_time < last:
            self.late[topic] += 1
            self.max_late_ns = max(self.max_late_ns, last - log_time)
            log_time = last
        self._writer.add_message(channel_id=self.channels[topic], log_time=log_time, data=data,
                                 publish_time=publish_time, sequence=sequence & 0xFFFFFFFF)
        self.last_ns = log_time
        self.written[topic] += 1
        if self.flush_period <= 0:
            self.maybe_flush()

    def maybe_flush(self, now=None):
        """Close the chunk in progress if ``flush_period`` has passed since the last one."""
        now = time.monotonic() if now is None else now
        if now - self._last_flush >= self.flush_period:
            self._writer.flush()
            self._last_flush = now

    def metadata(self, name, values):
        """A metadata record now: {key: str} (other values are stored as JSON)."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v)
                                         for k, v in values.items()})
        self._file.flush()

    def _rosbag2_metadata(self):
        topics = [dict(t, message_count=self.written[name]) for name, t in self._topics.items()]
        record = bag_metadata(self.path.name, self.ros_distro, topics, self.first_ns, self.last_ns)
        self._writer.add_metadata('rosbag2', {'serialized_metadata': yaml_cpp_dump(record)})
        self._file.flush()

    def close(self):
        if not self.closed:
            self.closed = True
            try:
                self._writer.flush()               # the last chunk before the final record
                self._rosbag2_metadata()
                self._writer.finish()
            finally:
                self._file.close()


def read_session(path, topics=None):
    """Read a recording: (messages, metadata, complete).

    messages: {topic: [(log_time_ns, publish_time_ns, decoded message)]} for ``topics``
    (all if None); metadata: {name: {key: value}} (the last record of each name);
    complete: False if the file ended early (a crash): what came before is returned.
    Channels that cannot be decoded here (no schema, or not ros2msg, e.g. rosbag2's ros2idl)
    and messages that fail to decode are skipped, counted in ``metadata['pd_teleop.read']``.
    """
    from mcap_ros2.decoder import DecoderFactory
    factory = DecoderFactory()
    schemas, channels, decoders = {}, {}, {}
    messages, metadata, skipped = {}, {}, {}
    complete = False
    with open(path, 'rb') as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None or (topics is not None and ch.topic not in topics):
                        continue
                    if ch.id not in decoders:
                        schema = schemas.get(ch.schema_id)
                        decoders[ch.id] = (factory.decoder_for(ch.message_encoding, schema)
                                           if schema is not None else None)
                    decode = decoders[ch.id]
                    try:
                        if decode is None:
                            raise ValueError('no ros2msg schema')
                        msg = decode(record.data)
                    except Exception:  # noqa: BLE001 - one bad message does not end the file
                        skipped[ch.topic] = skipped.get(ch.topic, 0) + 1
                        continue
                    messages.setdefault(ch.topic, []).append(
                        (record.log_time, record.publish_time, msg))
            complete = True
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
            metadata.setdefault('pd_teleop.read', {})['stopped_at'] = repr(exc)
    if skipped:
        metadata.setdefault('pd_teleop.read', {})['skipped'] = json.dumps(skipped)
    return messages, metadata, complete
