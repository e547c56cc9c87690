"""
Bags: message type discovery, a reader for complete and truncated MCAP bags, and recovery.

- Message type discovery without rosidl_runtime_py: ``resolve_msg_class('sensor_msgs/msg/Image')``.
- ``BagReader``: reads complete bags with rosbags' AnyReader and truncated MCAP files (no footer,
  missing metadata.yaml) record by record up to the last complete record, saying so.
- ``recover_bag``: rewrites a truncated bag into a complete one.

Shared by the tools (needle_bringup: ``needle_bag info``, replay, latency, report) and the
tracking CLI (``python -m needle_tracking track``), so every reader recovers the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import importlib
from io import BytesIO
import os
from pathlib import Path
import struct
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
            ti = info.topics.get(topic)
            if ti is None:  # once per topic: parsing the QoS YAML per message took 20 ms each
                name, enc, text = scan.schemas.get(sid, ('', 'ros2msg', ''))
                ti = info.topics[topic] = TopicInfo(
                    msgtype=name, durability=_durability_of(qos), msgdef=text,
                    msgdef_encoding=enc)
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
                if not conns:
                    return  # (rosbags reads every connection when given none)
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

