#!/usr/bin/env python3
"""
Bag tooling shared by the launcher, replay, latency and the tests.

- Message type discovery without rosidl_runtime_py: ``resolve_msg_class('sensor_msgs/msg/Image')``.
- ``Recorder``: an rclpy node that subscribes (serialized, ``raw=True``) every topic it
  discovers by polling the graph and writes a rosbag2 MCAP bag (with metadata.yaml) through the
  rosbags Writer.
  Chunks are closed at least every ``chunk_interval_s`` and flushed to disk, so a SIGKILL loses at
  most the last chunk; SIGINT/SIGTERM close the bag properly.  Per-topic counts and drops go to a
  JSON file.
- ``BagReader``: reads complete bags with rosbags' AnyReader and truncated MCAP files (no footer,
  missing metadata.yaml) record by record up to the last complete record, saying so.

Command line::

    python scripts/bagtools.py record OUT_BAG_DIR [--stats FILE] [--exclude REGEX] ...
    python scripts/bagtools.py info BAG
    python scripts/bagtools.py recover BAG OUT_BAG_DIR
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import importlib
from io import BytesIO
import json
import os
from pathlib import Path
import queue
import re
import signal
import struct
import sys
import threading
import time
from typing import Any, Iterator, Optional, Sequence

# ----------------------------------------------------------------------------------------------
# Type discovery
# ----------------------------------------------------------------------------------------------


def normalize_type_name(type_name: str) -> str:
    """Return ``pkg/msg/Type`` for ``pkg/msg/Type`` or ``pkg/Type``."""
    parts = type_name.strip().split('/')
    if len(parts) == 2:
        return f'{parts[0]}/msg/{parts[1]}'
    if len(parts) == 3 and all(parts):
        return type_name.strip()
    raise ValueError(f'type name {type_name!r} is not of the form pkg/msg/Type')


def resolve_msg_class(type_name: str) -> Optional[type]:
    """
    Import the rclpy message class of a ROS type name.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``).

    Returns
    -------
    type or None
        The message class, or None when the package or the type is not importable here.

    """
    try:
        pkg, sub, name = normalize_type_name(type_name).split('/')
    except ValueError:
        return None
    try:
        module = importlib.import_module(f'{pkg}.{sub}')
    except ImportError:
        return None
    cls = getattr(module, name, None)
    return cls if isinstance(cls, type) else None


_TYPESTORE: Any = None


def jazzy_typestore() -> Any:
    """Return rosbags' ROS 2 Jazzy typestore (created once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import get_typestore, Stores

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def type_definition(type_name: str) -> Optional[tuple[str, str]]:
    """Return ``(msgdef, rihs01)`` of a type known to the Jazzy typestore, else None."""
    store = jazzy_typestore()
    name = normalize_type_name(type_name)
    if name not in store.fielddefs:
        return None
    msgdef, _ = store.generate_msgdef(name, ros_version=2)
    return msgdef, store.hash_rihs01(name)


# ----------------------------------------------------------------------------------------------
# Reading (complete and truncated bags)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BagMessage:
    """One serialized message of a bag: topic, type, log (receive) time in ns, CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclass
class TopicInfo:
    msgtype: str
    count: int = 0
    durability: str = 'volatile'  # of the first offered QoS profile: 'volatile'|'transient_local'
    msgdef: str = ''
    msgdef_encoding: str = 'ros2msg'


@dataclass
class BagInfo:
    """What a bag holds; ``truncated`` and ``note`` say whether it had to be recovered."""

    path: Path
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    message_count: int = 0
    truncated: bool = False
    note: str = ''
    storage_file: Optional[Path] = None


class BagError(RuntimeError):
    """Raised when a path is not a readable bag at all."""


_MCAP_MAGIC = b'\x89MCAP0\r\n'
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER = (
    0x03, 0x04, 0x05, 0x06, 0x0F, 0x02)


def _find_mcap(path: Path) -> Path:
    if path.is_file():
        return path
    files = sorted(path.glob('*.mcap'))
    if not files:
        raise BagError(f'{path}: no .mcap file found (this tool reads MCAP bags)')
    return files[0]


def _durability_of(qos_text: str) -> str:
    """Parse rosbag2 offered_qos_profiles YAML (v8 text) -> 'transient_local' or 'volatile'."""
    if not qos_text:
        return 'volatile'
    try:
        import yaml

        profiles = yaml.safe_load(qos_text)
        first = profiles[0] if isinstance(profiles, list) and profiles else {}
        dur = first.get('durability') if isinstance(first, dict) else None
    except Exception:  # noqa: BLE001 - any unparsable text means unknown
        return 'volatile'
    return 'transient_local' if dur in (1, 'transient_local') else 'volatile'


class _McapScan:
    """
    Walk an MCAP file record by record, stopping at the first incomplete record.

    Only complete records are parsed: a chunk cut in the middle is dropped whole, so every message
    returned comes from a complete chunk (or a complete top-level message record).
    """

    def __init__(self, file: Path) -> None:
        self.file = file
        self.size = file.stat().st_size
        self.schemas: dict[int, tuple[str, str, str]] = {}  # id -> (name, encoding, text)
        self.channels: dict[int, tuple[str, int, str]] = {}  # id -> (topic, schema_id, qos text)
        self.complete = False  # footer reached
        self.good_bytes = 0  # bytes up to the end of the last complete record
        self.stop_reason = ''

    def records(self) -> Iterator[tuple[int, bytes]]:
        """Yield ``(opcode, body)`` of top-level records; chunk bodies are yielded whole."""
        with self.file.open('rb') as f:
            magic = f.read(8)
            if magic != _MCAP_MAGIC:
                raise BagError(f'{self.file}: not an MCAP file (bad magic {magic[:8]!r})')
            self.good_bytes = 8
            while True:
                head = f.read(9)
                if len(head) < 9:
                    self.stop_reason = 'file ends inside a record header' if head else 'no footer'
                    return
                opcode, length = struct.unpack('<BQ', head)
                if length > self.size - f.tell():
                    self.stop_reason = f'record (opcode 0x{opcode:02x}) cut at byte {self.size}'
                    return
                body = f.read(length)
                self.good_bytes = f.tell()
                yield opcode, body
                if opcode == _OP_FOOTER:
                    self.complete = True
                    return

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """Yield ``(channel_id, log_time_ns, data)`` of every message of complete records."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import breakup_chunk

        def handle(rec: Any) -> Optional[tuple[int, int, bytes]]:
            if isinstance(rec, Schema):
                text = rec.data.decode('utf-8', 'replace')
                self.schemas[rec.id] = (rec.name, rec.encoding, text)
            elif isinstance(rec, Channel):
                qos = rec.metadata.get('offered_qos_profiles', '')
                self.channels[rec.id] = (rec.topic, rec.schema_id, qos)
            elif isinstance(rec, Message):
                return rec.channel_id, rec.log_time, bytes(rec.data)
            return None

        for opcode, body in self.records():
            stream = ReadDataStream(BytesIO(body))
            try:
                if opcode == _OP_CHUNK:
                    chunk = Chunk.read(stream)
                    inner = breakup_chunk(chunk, validate_crc=chunk.uncompressed_crc != 0)
                elif opcode == _OP_SCHEMA:
                    inner = [Schema.read(stream)]
                elif opcode == _OP_CHANNEL:
                    inner = [Channel.read(stream)]
                elif opcode == _OP_MESSAGE:
                    inner = [Message.read(stream, len(body))]
                else:
                    continue
            except Exception as exc:  # noqa: BLE001 - a corrupt record ends the recovery
                self.stop_reason = f'corrupt record (opcode 0x{opcode:02x}): {exc}'
                self.complete = False
                return
            for rec in inner:
                out = handle(rec)
                if out is not None:
                    yield out


class BagReader:
    """
    Read a rosbag2 bag (directory or .mcap file), recovering truncated MCAP files.

    ``BagReader(path).info`` describes the bag; ``messages(topics)`` yields ``BagMessage`` in
    log-time order of the file.  A complete bag (metadata.yaml present, MCAP footer intact) is read
    with rosbags' AnyReader; otherwise the MCAP file is scanned record by record up to the last
    complete record and ``info.truncated`` / ``info.note`` say what was recovered.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f'{self.path}: no such bag')
        self._use_anyreader = False
        self.info = BagInfo(path=self.path)
        if self.path.is_dir() and (self.path / 'metadata.yaml').exists():
            try:
                self._info_anyreader()
                self._use_anyreader = True
                return
            except Exception as exc:  # noqa: BLE001 - fall back to the record scan
                fallback = f'complete-bag reader failed ({type(exc).__name__}: {exc})'
        else:
            fallback = 'metadata.yaml missing'
        self._info_scan(fallback)

    # -- complete bags -----------------------------------------------------------------------
    def _info_anyreader(self) -> None:
        from rosbags.highlevel import AnyReader

        with AnyReader([self.path], default_typestore=jazzy_typestore()) as reader:
            info = self.info
            info.start_ns, info.end_ns = reader.start_time, reader.end_time
            info.message_count = reader.message_count
            for conn in reader.connections:
                qos = getattr(conn.ext, 'offered_qos_profiles', [])
                dur = 'volatile'
                if qos and getattr(qos[0].durability, 'name', '') == 'TRANSIENT_LOCAL':
                    dur = 'transient_local'
                t = info.topics.setdefault(conn.topic, TopicInfo(
                    msgtype=conn.msgtype, durability=dur, msgdef=conn.msgdef.data,
                    msgdef_encoding='ros2msg' if conn.msgdef.format.name == 'MSG' else 'ros2idl'))
                t.count += conn.msgcount
            files = sorted(self.path.glob('*.mcap'))
            info.storage_file = files[0] if files else None

    # -- truncated / metadata-less MCAP ------------------------------------------------------
    def _info_scan(self, why: str) -> None:
        file = _find_mcap(self.path)
        scan = _McapScan(file)
        info = self.info
        info.storage_file = file
        start, end, n = None, 0, 0
        for cid, t_ns, _ in scan.messages():
            topic, sid, qos = scan.channels.get(cid, (None, 0, ''))
            if topic is None:
                continue
            name, enc, text = scan.schemas.get(sid, ('', 'ros2msg', ''))
            ti = info.topics.setdefault(topic, TopicInfo(
                msgtype=name, durability=_durability_of(qos), msgdef=text, msgdef_encoding=enc))
            ti.count += 1
            n += 1
            start = t_ns if start is None else min(start, t_ns)
            end = max(end, t_ns)
        info.message_count = n
        info.start_ns = start or 0
        info.end_ns = end
        info.truncated = not scan.complete
        rel = (end - start) * 1e-9 if start is not None else 0.0
        if info.truncated:
            info.note = (f'bag truncated: recovered {n} messages up to t={rel:.3f} s '
                         f'(last complete record ends at byte {scan.good_bytes} of {scan.size}; '
                         f'{scan.stop_reason}; {why})')
        else:
            info.note = f'{why}: read {n} messages from {file.name} (MCAP file complete)'

    def messages(self, topics: Optional[Sequence[str]] = None) -> Iterator[BagMessage]:
        """Yield the bag's messages (only ``topics`` if given) as serialized ``BagMessage``."""
        wanted = set(topics) if topics else None
        if self._use_anyreader:
            from rosbags.highlevel import AnyReader

            with AnyReader([self.path], default_typestore=jazzy_typestore()) as reader:
                conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
                for conn, t_ns, raw in reader.messages(connections=conns):
                    yield BagMessage(conn.topic, conn.msgtype, t_ns, bytes(raw))
            return
        scan = _McapScan(_find_mcap(self.path))
        for cid, t_ns, data in scan.messages():
            topic, sid, _ = scan.channels.get(cid, (None, 0, ''))
            if topic is None or (wanted is not None and topic not in wanted):
                continue
            yield BagMessage(topic, scan.schemas.get(sid, ('',))[0], t_ns, data)


def recover_bag(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> BagInfo:
    """Rewrite what is readable of ``src`` into a complete new bag ``dst`` (with metadata.yaml)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_types_from_msg

    reader = BagReader(src)
    writer = Writer(Path(dst), version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, ti in reader.info.topics.items():
        known = type_definition(ti.msgtype)
        if known is not None:
            msgdef, digest = known
        else:
            from rosbags.typesys import get_typestore, Stores

            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_msg(ti.msgdef, ti.msgtype))
            msgdef, digest = ti.msgdef, store.hash_rihs01(ti.msgtype)
        conns[topic] = writer.add_connection(topic, ti.msgtype, msgdef=msgdef, rihs01=digest)
    for m in reader.messages():
        writer.write(conns[m.topic], m.log_time_ns, m.data)
    writer.close()
    return reader.info


# ----------------------------------------------------------------------------------------------
# Recording
# ----------------------------------------------------------------------------------------------


def _qos_to_rosbags(profile: Any) -> Any:
    """Convert an rclpy QoSProfile to a rosbags Qos (both use the rmw enum values)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    def t(d: Any) -> Any:
        ns = int(getattr(d, 'nanoseconds', 0))
        if ns <= 0 or ns >= 2**62:
            return QosTime(0, 0) if ns <= 0 else QosTime(2147483647, 4294967295)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    def enum(cls: Any, value: Any) -> Any:
        try:
            return cls(int(value))
        except ValueError:
            return cls.UNKNOWN

    return Qos(enum(QosHistory, profile.history), int(profile.depth),
               enum(QosReliability, profile.reliability), enum(QosDurability, profile.durability),
               t(profile.deadline), t(profile.lifespan), enum(QosLiveliness, profile.liveliness),
               t(profile.liveliness_lease_duration), bool(profile.avoid_ros_namespace_conventions))


def adaptive_qos(publisher_infos: Sequence[Any], depth: int = 100) -> Any:
    """
    Return a subscriber QoS compatible with every publisher of a topic.

    BEST_EFFORT unless every publisher is RELIABLE (a best-effort reader matches both);
    TRANSIENT_LOCAL only if every publisher is (a transient-local reader does not match a
    volatile writer), so latched topics still deliver their last value to a late joiner.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    infos = list(publisher_infos)
    reliable = bool(infos) and all(
        i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


@dataclass
class TopicStats:
    msgtype: str
    count: int = 0
    dropped_queue: int = 0  # the writer fell behind (queue full)
    lost_in_transport: int = 0  # reported by the middleware (message_lost events)
    # most publishers seen at a graph poll: matched by the recorder's subscription / in the
    # graph (a difference that stays says the middleware did not match an existing publisher)
    publishers_matched: int = 0
    publishers_in_graph: int = 0


class _BagWriterThread(threading.Thread):
    """
    Own the rosbags Writer: connections and messages arrive on a queue, chunks close on time.

    rosbags closes an MCAP chunk every 1 MiB; this thread also closes it every
    ``chunk_interval_s`` and flushes the file, so the bag on disk is at most one chunk behind.
    """

    def __init__(self, bag_dir: Path, chunk_interval_s: float, max_queue: int) -> None:
        super().__init__(name='bag_writer', daemon=True)
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.queue: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=max_queue)
        self.writer = Writer(bag_dir, version=8, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.chunk_interval_s = chunk_interval_s
        self.error: Optional[BaseException] = None
        self.incremental = hasattr(self.writer.storage, 'close_chunk')
        self.chunks_flushed = 0

    def _flush_chunk(self) -> None:
        storage = self.writer.storage
        if not self.incremental or storage is None:
            return
        if storage.chunk.msgs:
            storage.close_chunk()
            self.chunks_flushed += 1
        storage.bio.flush()

    def run(self) -> None:
        conns: dict[str, Any] = {}
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    item = self.queue.get(timeout=min(0.1, self.chunk_interval_s))
                except queue.Empty:
                    item = None
                if item is not None:
                    if item[0] == 'msg':
                        _, topic, t_ns, data = item
                        self.writer.write(conns[topic], t_ns, data)
                    elif item[0] == 'conn':
                        _, topic, msgtype, msgdef, digest, qos = item
                        conns[topic] = self.writer.add_connection(
                            topic, msgtype, msgdef=msgdef, rihs01=digest,
                            offered_qos_profiles=qos)
                    elif item[0] == 'stop':
                        break
                if time.monotonic() - last_flush >= self.chunk_interval_s:
                    self._flush_chunk()
                    last_flush = time.monotonic()
        except BaseException as exc:  # noqa: BLE001 - reported by the recorder
            self.error = exc
        finally:
            try:
                self.writer.close()
            except BaseException as exc:  # noqa: BLE001
                self.error = self.error or exc


# docs/CONTRACT.md: topic -> (type, 'sensor' | 'state'); 'sensor' streams are best effort.
CONTRACT_TOPICS: dict[str, tuple[str, str]] = {
    '/us/image_raw': ('sensor_msgs/msg/Image', 'sensor'),
    '/us/image': ('sensor_msgs/msg/Image', 'sensor'),
    '/robot/joint_states': ('sensor_msgs/msg/JointState', 'state'),
    '/tracking/tip': ('geometry_msgs/msg/PointStamped', 'sensor'),
    '/tracking/cutting_path': ('geometry_msgs/msg/PoseArray', 'state'),
    '/model/prediction': ('geometry_msgs/msg/PoseArray', 'state'),
    '/mpc/command': ('std_msgs/msg/Float64MultiArray', 'state'),
    '/robot/stop': ('std_msgs/msg/Bool', 'state'),
    '/robot/status': ('std_msgs/msg/String', 'state'),
    '/sim/tip_truth': ('geometry_msgs/msg/PointStamped', 'sensor'),
    '/sim/needle_shape': ('geometry_msgs/msg/PoseArray', 'state'),
    '/sim/us_truth': ('geometry_msgs/msg/PointStamped', 'sensor'),
    '/clock': ('rosgraph_msgs/msg/Clock', 'state'),
}


def contract_qos(kind: str, depth: int = 100) -> Any:
    """
    Subscriber QoS for a contract topic subscribed before its publishers exist.

    'sensor': BEST_EFFORT (matches every publisher); 'state': RELIABLE VOLATILE (matches the
    reliable STATE_QOS and the transient-local LATCHED_QOS publishers, and keeps their
    delivery guarantee).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if kind == 'sensor'
                     else ReliabilityPolicy.RELIABLE),
        durability=DurabilityPolicy.VOLATILE)


def _hidden(topic: str) -> bool:
    return any(part.startswith('_') for part in topic.split('/') if part)


class Recorder:
    """
    Record every discovered topic of the graph into a rosbag2 MCAP bag.

    Parameters
    ----------
    node : rclpy.node.Node
        The node used for graph queries and subscriptions (spun by the caller).
    bag_dir : Path
        The bag directory to create (must not exist).
    topics : sequence of str, optional
        Record only these topics (default: every topic discovered).
    exclude : str, optional
        Regular expression of topics not to record.
    poll_s : float
        Graph polling period, s.
    chunk_interval_s : float
        The longest time a message stays in an unwritten chunk, s.
    max_queue : int
        Messages waiting for the writer thread before new ones are dropped (and counted).
    contract : bool
        Subscribe the topics of docs/CONTRACT.md at once, with their known types and QoS, so
        no message is missed while the graph is polled (other topics are still discovered).

    """

    def __init__(self, node: Any, bag_dir: Path, topics: Optional[Sequence[str]] = None,
                 exclude: Optional[str] = None, poll_s: float = 0.5,
                 chunk_interval_s: float = 1.0, max_queue: int = 2000,
                 contract: bool = False) -> None:
        if poll_s <= 0 or chunk_interval_s <= 0 or max_queue < 1:
            raise ValueError('poll_s and chunk_interval_s must be > 0 and max_queue >= 1')
        self.node = node
        self.bag_dir = Path(bag_dir)
        self._only = {self._resolve(t) for t in topics} if topics else None
        self._exclude = re.compile(exclude) if exclude else None
        self._thread = _BagWriterThread(self.bag_dir, chunk_interval_s, max_queue)
        self._thread.start()
        self._subs: dict[str, tuple[Any, tuple[int, int]]] = {}
        self.stats: dict[str, TopicStats] = {}
        self.skipped: dict[str, str] = {}
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._closed = False
        self._fixed: set[str] = set()
        if contract:
            for topic, (msgtype, kind) in CONTRACT_TOPICS.items():
                if self._only is not None and topic not in self._only:
                    continue
                if self._exclude is not None and self._exclude.search(topic):
                    continue
                if self._add_topic(topic, msgtype, [], contract_qos(kind)):
                    self._subscribe(topic, msgtype, contract_qos(kind), (-1, -1))
                    self._fixed.add(topic)
        self._timer = node.create_timer(poll_s, self.poll)
        self.poll()

    def _resolve(self, topic: str) -> str:
        return topic if topic.startswith('/') else '/' + topic

    def _choose_qos(self, topic: str) -> Optional[tuple[Any, list[Any]]]:
        infos = self.node.get_publishers_info_by_topic(topic)
        return (adaptive_qos(infos), infos) if infos else None

    def poll(self) -> None:
        """Subscribe topics that appeared (or whose publishers' QoS changed)."""
        if self._closed:
            return
        for topic, (sub, _) in self._subs.items():
            st = self.stats[topic]
            st.publishers_matched = max(st.publishers_matched, sub.get_publisher_count())
            st.publishers_in_graph = max(st.publishers_in_graph,
                                         self.node.count_publishers(topic))
        for topic, types in self.node.get_topic_names_and_types():
            if _hidden(topic) or (self._only is not None and topic not in self._only):
                continue
            if self._exclude is not None and self._exclude.search(topic):
                continue
            if topic in self.skipped or topic in self._fixed:
                continue
            if len(types) != 1:
                self._skip(topic, f'several types on the topic ({", ".join(types)})')
                continue
            msgtype = types[0]
            chosen = self._choose_qos(topic)
            if chosen is None:
                continue
            qos, infos = chosen
            key = (int(qos.reliability), int(qos.durability))
            if topic in self._subs:
                sub, old_key = self._subs[topic]
                if old_key == key:
                    continue
                self.node.destroy_subscription(sub)
                self.node.get_logger().warning(
                    f'publishers of {topic} changed QoS; resubscribed '
                    f'(reliability {key[0]}, durability {key[1]})')
            else:
                if not self._add_topic(topic, msgtype, infos):
                    continue
            self._subscribe(topic, msgtype, qos, key)

    def _skip(self, topic: str, reason: str) -> None:
        self.skipped[topic] = reason
        self.node.get_logger().warning(f'not recording {topic}: {reason}')

    def _add_topic(self, topic: str, msgtype: str, infos: Sequence[Any],
                   offered: Any = None) -> bool:
        if resolve_msg_class(msgtype) is None:
            self._skip(topic, f'type {msgtype} unknown (its Python module is not importable)')
            return False
        definition = type_definition(msgtype)
        if definition is None:
            self._skip(topic, f'type {msgtype} has no message definition in the Jazzy typestore')
            return False
        self.stats[topic] = TopicStats(msgtype)
        qos = [_qos_to_rosbags(i.qos_profile) for i in infos[:1]]
        if not qos and offered is not None:
            qos = [_qos_to_rosbags(offered)]
        self._thread.queue.put(('conn', topic, msgtype, definition[0], definition[1], qos))
        return True

    def _subscribe(self, topic: str, msgtype: str, qos: Any, key: tuple[int, int]) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks

        stats = self.stats[topic]
        q = self._thread.queue
        clock = self.node.get_clock()

        def on_msg(data: bytes) -> None:
            try:
                q.put_nowait(('msg', topic, clock.now().nanoseconds, data))
                stats.count += 1
            except queue.Full:
                stats.dropped_queue += 1

        def on_lost(info: Any) -> None:
            stats.lost_in_transport += int(info.total_count_change)

        events = SubscriptionEventCallbacks(message_lost=on_lost, use_default_callbacks=False)
        try:
            sub = self.node.create_subscription(
                resolve_msg_class(msgtype), topic, on_msg, qos, raw=True, event_callbacks=events)
        except Exception:  # noqa: BLE001 - message_lost unsupported by this rmw
            sub = self.node.create_subscription(
                resolve_msg_class(msgtype), topic, on_msg, qos, raw=True)
        self._subs[topic] = (sub, key)

    def close(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Stop subscribing, write what is queued, finalise the bag; return the statistics."""
        if not self._closed:
            self._closed = True
            self._timer.cancel()
            for sub, _ in self._subs.values():
                self.node.destroy_subscription(sub)
            self._subs.clear()
            self._thread.queue.put(('stop',))
            self._thread.join(timeout_s)
        return self.summary()

    def summary(self) -> dict[str, Any]:
        topics = {t: vars(s).copy() for t, s in sorted(self.stats.items())}
        return {
            'bag': str(self.bag_dir),
            'duration_s': round(time.monotonic() - self._started, 3),
            'messages': sum(s.count for s in self.stats.values()),
            'dropped_queue': sum(s.dropped_queue for s in self.stats.values()),
            'lost_in_transport': sum(s.lost_in_transport for s in self.stats.values()),
            'topics': topics,
            'skipped_topics': dict(self.skipped),
            'chunks_flushed_on_time': self._thread.chunks_flushed,
            'incremental_chunks': self._thread.incremental,
            'writer_error': repr(self._thread.error) if self._thread.error else None,
        }


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"recorder: {summary['messages']} messages on {len(summary['topics'])} topics "
             f"in {summary['duration_s']:.1f} s -> {summary['bag']}",
             f"recorder: dropped {summary['dropped_queue']} (writer queue full), "
             f"lost in transport {summary['lost_in_transport']}"]
    for topic, s in summary['topics'].items():
        line = (f"  {topic:32s} {s['msgtype']:36s} {s['count']:7d} "
                f"dropped {s['dropped_queue']} lost {s['lost_in_transport']}")
        if 'publishers_in_graph' in s:
            line += (f" publishers matched {s['publishers_matched']} of "
                     f"{s['publishers_in_graph']}")
        lines.append(line)
    for topic, reason in summary['skipped_topics'].items():
        lines.append(f'  {topic:32s} NOT RECORDED: {reason}')
    if summary['writer_error']:
        lines.append(f"recorder: WRITER ERROR {summary['writer_error']}")
    return '\n'.join(lines)


def record_main(args: argparse.Namespace) -> int:
    """Run the recorder process until SIGINT/SIGTERM; finalise the bag; exit 0."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    bag = Path(args.bag)
    rclpy.init(args=args.ros_args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = rclpy.create_node(args.name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        recorder = Recorder(node, bag, topics=args.topics or None, exclude=args.exclude,
                            poll_s=args.poll, chunk_interval_s=args.chunk_interval,
                            max_queue=args.max_queue, contract=args.contract)
    except Exception as exc:  # noqa: BLE001 - e.g. the bag exists
        print(f'recorder: cannot record to {bag}: {exc}', file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    print(f'recorder: recording to {bag}', flush=True)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        summary = recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    stats_path = Path(args.stats) if args.stats else bag.parent / f'{bag.name}_recorder.json'
    stats_path.write_text(json.dumps(summary, indent=2))
    print(format_summary(summary), flush=True)
    return 1 if summary['writer_error'] else 0


def info_main(args: argparse.Namespace) -> int:
    try:
        reader = BagReader(args.bag)
    except BagError as exc:
        print(exc, file=sys.stderr)
        return 2
    info = reader.info
    if info.note:
        print(info.note)
    span = (info.end_ns - info.start_ns) * 1e-9
    print(f'{info.path}: {info.message_count} messages, {span:.3f} s')
    for topic, t in sorted(info.topics.items()):
        known = '' if resolve_msg_class(t.msgtype) else '  (type unknown here)'
        print(f'  {topic:32s} {t.msgtype:36s} {t.count:7d}{known}')
    return 0


def recover_main(args: argparse.Namespace) -> int:
    try:
        info = recover_bag(args.bag, args.out)
    except BagError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(info.note or 'bag was complete')
    print(f'wrote {info.message_count} messages to {args.out}')
    return 0


def bench_main(args: argparse.Namespace) -> int:
    """Frames/s of the recorder's writer path vs a plain file write of the same bytes."""
    import array
    import tempfile

    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    img = Image(height=480, width=640, encoding='mono8', step=640)
    img.data = array.array('B', bytes(640 * 480))
    data = serialize_message(img)
    n = args.frames
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        with open(os.path.join(tmp, 'raw.bin'), 'wb') as f:
            for _ in range(n):
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        raw_s = time.perf_counter() - t
        t = time.perf_counter()
        thread = _BagWriterThread(Path(tmp) / 'bag', chunk_interval_s=1.0, max_queue=n + 2)
        msgdef, digest = type_definition('sensor_msgs/msg/Image')
        thread.queue.put(('conn', '/us/image', 'sensor_msgs/msg/Image', msgdef, digest, []))
        for k in range(n):
            thread.queue.put(('msg', '/us/image', k, data))
        thread.queue.put(('stop',))
        thread.run()
        bag_s = time.perf_counter() - t
    mb = len(data) / 1e6
    print(f'{n} frames of 640x480 mono8 ({mb:.2f} MB each)')
    print(f'baseline plain file write: {n / raw_s:8.0f} frames/s')
    print(f'recorder writer (rosbags MCAP, chunked): {n / bag_s:8.0f} frames/s')
    return 0


def split_ros_args(argv: Optional[list[str]]) -> tuple[list[str], list[str]]:
    """Split a command line (default sys.argv[1:]) at ``--ros-args``: (ours, ROS's)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        return argv[:i], argv[i:]
    return argv, []


def main(argv: Optional[list[str]] = None) -> int:
    argv, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    sub = parser.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('record', help='record topics to a rosbag2 MCAP bag')
    rec.add_argument('bag', help='bag directory to create')
    rec.add_argument('--topics', nargs='*', help='only these topics (default: all)')
    rec.add_argument('--exclude', help='regular expression of topics not to record')
    rec.add_argument('--stats', help='JSON statistics file (default: <bag>_recorder.json)')
    rec.add_argument('--poll', type=float, default=0.5, help='graph polling period, s')
    rec.add_argument('--chunk-interval', type=float, default=1.0,
                     help='close and flush the MCAP chunk at least this often, s')
    rec.add_argument('--max-queue', type=int, default=2000, help='writer queue length')
    rec.add_argument('--name', default='recorder', help='node name')
    rec.add_argument('--contract', action='store_true',
                     help='subscribe the docs/CONTRACT.md topics at start (known types, QoS)')
    inf = sub.add_parser('info', help='print what a bag holds (recovering a truncated bag)')
    inf.add_argument('bag')
    rcv = sub.add_parser('recover', help='rewrite a truncated bag into a complete one')
    rcv.add_argument('bag')
    rcv.add_argument('out')
    bench = sub.add_parser('bench', help='writer throughput vs plain file write')
    bench.add_argument('--frames', type=int, default=1000)
    args = parser.parse_args(argv)
    args.ros_args = ['bagtools'] + ros_args
    cmds = {'record': record_main, 'info': info_main, 'recover': recover_main,
            'bench': bench_main}
    return cmds[args.cmd](args)


if __name__ == '__main__':
    sys.exit(main())
