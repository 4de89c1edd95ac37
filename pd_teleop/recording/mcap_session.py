"""Session files: MCAP as rosbag2 writes it (ros2 profile), and a reader that survives a crash.

Writing (``SessionWriter``): one schema per message type (encoding ``ros2msg``, the complete
definition from ``pd_teleop.msgdef``), one channel per topic (message encoding ``cdr``,
metadata ``offered_qos_profiles`` in rosbag2's YAML), messages with log time (reception)
and publish time (the publisher's source timestamp), zstd-compressed chunks. The file is
written unbuffered and a chunk is closed at least every ``flush_period`` seconds, so a
killed writer loses at most that much (plus what the transport still held).

Session metadata are MCAP metadata records, written at once (they survive a crash):
``pd_teleop.session`` (start time, package version, ROS distro, the URDF and model files
with their SHA-256), ``pd_teleop.parameters`` (every parameter of each recorded node at
the start, JSON), and at the end ``pd_teleop.counts`` (received and written per topic).
Parameter changes during the session are the recorded ``/parameter_events`` messages.

Reading (``read_session``): decodes with mcap-ros2-support from the schemas in the file; a
file cut short (no summary, a partial last chunk) is read sequentially up to the last
complete record.
"""
import json
import struct
import time
from pathlib import Path

from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

PROFILE = 'ros2'
INFINITE = {'sec': 9223372036, 'nsec': 854775807}   # rmw's "infinite" duration, as rosbag2


def qos_yaml(profiles):
    """rosbag2's ``offered_qos_profiles`` YAML (metadata version 9) for a list of dicts.

    Each dict: history, depth, reliability, durability, liveliness (lower-case names) and
    deadline, lifespan, liveliness_lease_duration as {sec, nsec}.
    """
    import yaml
    return yaml.safe_dump([dict(p, avoid_ros_namespace_conventions=False) for p in profiles],
                          sort_keys=False).strip()


class SessionWriter:
    """An MCAP file being recorded. Raises OSError (with the path) if it cannot be written."""

    def __init__(self, path, chunk_size=256 * 1024, flush_period=1.0):
        self.path = Path(path)
        try:
            self._file = open(self.path, 'wb')
        except OSError as exc:
            raise OSError(f'cannot write the recording {self.path}: {exc.strerror}') from exc
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library='pd_teleop recorder')
        self._schemas = {}
        self.channels = {}          # topic -> channel id
        self.written = {}           # topic -> messages written
        self.flush_period = flush_period
        self._last_flush = time.monotonic()
        self.closed = False

    def add_channel(self, topic, type_name, definition, qos_profiles):
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding='ros2msg', data=definition.encode())
        self.channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[type_name],
            metadata={'offered_qos_profiles': qos_yaml(qos_profiles)})
        self.written[topic] = 0

    def write(self, topic, data, log_time, publish_time, sequence=0):
        self._writer.add_message(channel_id=self.channels[topic], log_time=log_time, data=data,
                                 publish_time=publish_time, sequence=sequence & 0xFFFFFFFF)
        self.written[topic] += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_period:
            self._writer.flush()
            self._last_flush = now

    def metadata(self, name, values):
        """A metadata record now: {key: str} (other values are stored as JSON)."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v)
                                         for k, v in values.items()})

    def close(self):
        if not self.closed:
            self.closed = True
            try:
                self._writer.finish()
                self._file.flush()
            finally:
                self._file.close()


def read_session(path, topics=None):
    """Read a recording: (messages, metadata, complete).

    messages: {topic: [(log_time_ns, publish_time_ns, decoded message)]} for ``topics``
    (all if None); metadata: {name: {key: value}}; complete: False if the file ended early
    (a crash), in which case everything up to the last complete record is returned.
    Channels that cannot be decoded here (no schema, or an encoding other than ros2msg,
    e.g. rosbag2's ros2idl) and messages that fail to decode are skipped and counted in
    ``metadata['pd_teleop.read']``; they do not end the reading.
    """
    from mcap_ros2.decoder import DecoderFactory
    factory = DecoderFactory()
    schemas, channels, decoders = {}, {}, {}
    messages, metadata = {}, {}
    skipped = {}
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
