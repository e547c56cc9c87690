"""
Bags: message type discovery, a reader for complete and truncated MCAP bags, and recovery.

- Message type discovery without rosidl_runtime_py: ``resolve_msg_class('sensor_msgs/msg/Image')``.
- ``BagReader``: reads complete bags with rosbags' AnyReader and truncated MCAP files (no footer,
  missing metadata.yaml) record by record up to the last complete record, saying so.
- ``recover_bag``: rewrites a truncated bag into a complete one.
- ``BagWriter``: writes a rosbag2 MCAP bag with compressed chunks (zstd by default, lz4 or none),
  split by size and by duration like ``ros2 bag record --max-bag-size / --max-bag-duration``
  (every file ``<bag>_<k>.mcap`` complete on its own, all of them listed in metadata.yaml).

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
    files: list[Path] = field(default_factory=list)  # every MCAP file, in split order
    storage_id: str = 'mcap'


class BagError(RuntimeError):
    """Raised when a path is not a readable bag at all."""


# ----------------------------------------------------------------------------------------------
# Writing (compressed, split)
# ----------------------------------------------------------------------------------------------

COMPRESSIONS = ('zstd', 'lz4', 'none')
TESTED_ROSBAGS = '0.11.9'  # the rosbags whose McapWriter fields _mcap_file_writer sets
ZSTD_LEVEL = 1  # 2.2x on the project's chunks at about 950 MB/s (level 3: a few % more, slower)
CHUNK_BYTES = 2**20  # an MCAP chunk is closed when it holds this much (rosbags' choice)


def _compressor(compression: str) -> tuple[str, Any]:
    """MCAP chunk compression name and function of ``zstd``, ``lz4`` or ``none``."""
    if compression == 'zstd':
        import zstandard

        cctx = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        return 'zstd', cctx.compress
    if compression == 'lz4':
        import lz4.frame

        return 'lz4', lz4.frame.compress
    if compression == 'none':
        return '', bytes
    raise ValueError(f'compression {compression!r}: choose one of {", ".join(COMPRESSIONS)}')


def _mcap_file_writer(file: Path, compression: str) -> Any:
    """
    One MCAP file of a bag: rosbags' McapWriter on ``file``, chunks compressed as chosen.

    The one adapter over rosbags' private writer fields (its constructor takes a directory and
    offers no zstd level nor lz4); tests/tools/test_tools_bag_adapter.py pins it to rosbags
    ``TESTED_ROSBAGS``: the same attributes, values and header as ``McapWriter.__init__``.
    """
    from collections import defaultdict
    from importlib.metadata import version

    from rosbags.rosbag2 import storage_mcap as sm

    w = sm.McapWriter.__new__(sm.McapWriter)
    # McapWriter.__init__ (rosbags 0.11) with the file name and the compressor chosen here
    w.path = file
    w.bio = file.open('xb')
    w.bio.write(_MCAP_MAGIC)
    rec = BytesIO()
    sm.write_string(rec, 'ros2')
    sm.write_string(rec, f'rosbags-{version("rosbags")}')
    sm.write_record(w.bio, 0x01, rec)
    w.schemas, w.channels, w.chunks = [], [], []
    w.chunk = sm.PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
    w.compression, w.compressor = _compressor(compression)
    w.message_start_time, w.message_end_time = 2**63 - 1, 0
    w.channel_stats = {}
    return w


@dataclass
class _FileStats:
    path: str
    start_ns: int = 2**63 - 1
    end_ns: int = 0
    count: int = 0


class BagWriter:
    """
    Write a rosbag2 MCAP bag: compressed chunks, split files, one metadata.yaml for them all.

    Parameters
    ----------
    bag_dir : Path
        The bag directory to create (must not exist).
    compression : str
        MCAP chunk compression: ``zstd`` (default, level ``ZSTD_LEVEL``), ``lz4`` or ``none``.
    max_bag_size : int
        Start a new file once the current one holds at least this many bytes (0: never).
    max_bag_duration_s : float
        Start a new file before a message more than this many seconds (log time) after the
        first message of the current file (0: never).

    Files are ``<bag_dir name>_<k>.mcap`` (k = 0, 1, ...), as rosbag2 names them; each is a
    complete MCAP file (schemas, channels, summary, footer) once closed, so every split is
    readable on its own.  ``flush()`` closes the pending chunk and flushes the file: a killed
    writer loses at most the messages since the last flush.
    """

    def __init__(self, bag_dir: Path, compression: str = 'zstd', max_bag_size: int = 0,
                 max_bag_duration_s: float = 0.0) -> None:
        _compressor(compression)  # refuse an unknown name before creating anything
        if max_bag_size < 0 or max_bag_duration_s < 0:
            raise ValueError('max_bag_size and max_bag_duration_s must be >= 0')
        self.bag_dir = Path(bag_dir)
        self.compression = compression
        self.max_bag_size = int(max_bag_size)
        self.max_bag_duration_ns = int(max_bag_duration_s * 1e9)
        self.connections: list[Any] = []
        self._qos_text: dict[int, str] = {}
        self.counts: dict[int, int] = {}
        self.files: list[_FileStats] = []
        self._storage: Any = None
        self.chunks_closed = 0

    # -- files -------------------------------------------------------------------------------
    def open(self) -> None:
        self.bag_dir.mkdir(parents=True, exist_ok=False)
        self._open_file()

    def _open_file(self) -> None:
        name = f'{self.bag_dir.name}_{len(self.files)}.mcap'
        self._storage = _mcap_file_writer(self.bag_dir / name, self.compression)
        self.files.append(_FileStats(name))
        added: set[str] = set()
        for conn in self.connections:
            if conn.msgtype not in added:
                self._storage.add_msgtype(conn)
                added.add(conn.msgtype)
            self._storage.add_connection(conn, self._qos_text[conn.id])

    def _close_file(self) -> None:
        storage, self._storage = self._storage, None
        if storage.chunk.msgs:
            self.chunks_closed += 1
        storage.close(8, self._metadata_text(files=[self.files[-1]]))

    def split(self) -> None:
        """Close the current file (complete MCAP) and continue in a new one."""
        self._close_file()
        self._open_file()

    # -- writing -----------------------------------------------------------------------------
    def add_connection(self, topic: str, msgtype: str, *, msgdef: str, rihs01: str,
                       offered_qos_profiles: Sequence[Any] = ()) -> Any:
        """Add a topic (as rosbags' ``Writer.add_connection``); return its Connection."""
        from rosbags.interfaces import (
            Connection,
            ConnectionExtRosbag2,
            MessageDefinition,
            MessageDefinitionFormat,
        )
        from rosbags.rosbag2.metadata import dump_qos_v8

        fmt = (MessageDefinitionFormat.IDL if msgdef.startswith('=' * 80 + '\nIDL: ')
               else MessageDefinitionFormat.MSG)
        conn = Connection(id=len(self.connections) + 1, topic=topic, msgtype=msgtype,
                          msgdef=MessageDefinition(fmt, msgdef), digest=rihs01, msgcount=0,
                          ext=ConnectionExtRosbag2('cdr', list(offered_qos_profiles)),
                          owner=self)
        self._qos_text[conn.id] = dump_qos_v8(list(offered_qos_profiles))
        if all(c.msgtype != msgtype for c in self.connections):
            self._storage.add_msgtype(conn)
        self._storage.add_connection(conn, self._qos_text[conn.id])
        self.connections.append(conn)
        self.counts[conn.id] = 0
        return conn

    def write(self, conn: Any, t_ns: int, data: bytes) -> None:
        """Write one serialized message (``t_ns``: log time), splitting first when due."""
        cur = self.files[-1]
        if cur.count and (
                (self.max_bag_duration_ns and t_ns - cur.start_ns >= self.max_bag_duration_ns)
                or (self.max_bag_size and self._storage.bio.tell() >= self.max_bag_size)):
            self.split()
            cur = self.files[-1]
        storage = self._storage
        before = len(storage.chunks)
        storage.write(conn, t_ns, data)
        self.chunks_closed += len(storage.chunks) - before
        self.counts[conn.id] += 1
        cur.count += 1
        cur.start_ns = min(cur.start_ns, t_ns)
        cur.end_ns = max(cur.end_ns, t_ns)

    def flush(self) -> bool:
        """Close the pending chunk (if it holds messages) and flush the file; True if closed."""
        storage = self._storage
        closed = bool(storage.chunk.msgs)
        if closed:
            storage.close_chunk()
            self.chunks_closed += 1
        storage.bio.flush()
        return closed

    def close(self) -> None:
        """Close the last file and write metadata.yaml (every file, per-topic counts)."""
        if self._storage is None:
            return
        self._close_file()
        tmp = self.bag_dir / 'metadata.yaml.tmp'
        tmp.write_text(self._metadata_text(wrap=True))
        os.replace(tmp, self.bag_dir / 'metadata.yaml')

    def _metadata_text(self, files: Optional[list[_FileStats]] = None, wrap: bool = False) -> str:
        from rosbags.interfaces import ConnectionExtRosbag2
        import yaml

        files = self.files if files is None else files
        used = [f for f in files if f.count]
        start = min((f.start_ns for f in used), default=0)
        end = max((f.end_ns for f in used), default=0)
        info = {
            'version': 8,
            'storage_identifier': 'mcap',
            'relative_file_paths': [f.path for f in files],
            'duration': {'nanoseconds': max(0, end - start)},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(f.count for f in files),
            'topics_with_message_count': [
                {'topic_metadata': {
                    'name': c.topic, 'type': c.msgtype,
                    'serialization_format': c.ext.serialization_format,
                    'offered_qos_profiles': self._qos_text[c.id],
                    'type_description_hash': c.digest},
                 'message_count': self.counts[c.id] if wrap else 0}
                for c in self.connections if isinstance(c.ext, ConnectionExtRosbag2)],
            # chunk compression lives in the MCAP storage (rosbag2's mcap storage preset), not
            # in rosbag2's file/message compression: these stay empty, as rosbag2 writes them
            'compression_format': '',
            'compression_mode': '',
            'files': [{'path': f.path,
                       'starting_time': {'nanoseconds_since_epoch': f.start_ns if f.count else 0},
                       'duration': {'nanoseconds': max(0, f.end_ns - f.start_ns)},
                       'message_count': f.count} for f in files],
            'custom_data': {'chunk_compression': self.compression},
            'ros_distro': 'rosbags',
        }
        if wrap:
            return yaml.safe_dump({'rosbag2_bagfile_information': info}, sort_keys=False)
        return yaml.safe_dump(info, sort_keys=False).strip()


_MCAP_MAGIC = b'\x89MCAP0\r\n'
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER = (
    0x03, 0x04, 0x05, 0x06, 0x0F, 0x02)


def _split_index(file: Path) -> tuple[int, str]:
    """Sort key of a bag's files: ``<name>_<k>.mcap`` by k, other names after, by name."""
    stem = file.stem
    head, _, k = stem.rpartition('_')
    return (int(k), '') if head and k.isdigit() else (2**31, stem)


def mcap_files(path: Path) -> list[Path]:
    """The MCAP files of a bag (a directory: every ``*.mcap`` in split order; or one file)."""
    if path.is_file():
        return [path]
    files = sorted(path.glob('*.mcap'), key=_split_index)
    if not files:
        raise BagError(f'{path}: no .mcap file found (this tool reads MCAP bags)')
    return files


def _find_mcap(path: Path) -> Path:
    return mcap_files(path)[0]


def chunk_compression(files: Sequence[Path]) -> dict[str, int]:
    """
    Count the chunks of complete MCAP files by compression (``none`` for uncompressed).

    Reads each file's summary (chunk indexes); a file without one (truncated) is scanned.
    """
    from mcap.reader import make_reader

    out: dict[str, int] = {}
    for file in files:
        if file.suffix != '.mcap':
            continue  # (sqlite3 storage has no chunks)
        chunks: list[str] = []
        try:
            with file.open('rb') as f:
                summary = make_reader(f).get_summary()
            if summary is not None:
                chunks = [c.compression for c in summary.chunk_indexes]
        except Exception:  # noqa: BLE001 - truncated: no summary
            summary = None
        if summary is None:
            scan = _McapScan(file)
            for opcode, body in scan.records():
                if opcode == _OP_CHUNK:
                    n = struct.unpack_from('<I', body, 28)[0]
                    chunks.append(body[32:32 + n].decode('utf-8', 'replace'))
        for c in chunks:
            out[c or 'none'] = out.get(c or 'none', 0) + 1
    return out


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
            import yaml

            meta = yaml.safe_load((self.path / 'metadata.yaml').read_text()) or {}
            meta = meta.get('rosbag2_bagfile_information', {})
            info.storage_id = str(meta.get('storage_identifier', 'mcap'))
            names = meta.get('relative_file_paths') or []
            info.files = [self.path / Path(n).name for n in names
                          if (self.path / Path(n).name).exists()]
            info.storage_file = info.files[0] if info.files else None

    # -- truncated / metadata-less MCAP ------------------------------------------------------
    def _info_scan(self, why: str) -> None:
        files = mcap_files(self.path)
        info = self.info
        info.files = files
        info.storage_file = files[0]
        start, end, n = None, 0, 0
        complete: list[_McapScan] = []
        for scan in map(_McapScan, files):
            for cid, t_ns, _ in scan.messages():
                topic, sid, qos = scan.channels.get(cid, (None, 0, ''))
                if topic is None:
                    continue
                ti = info.topics.get(topic)
                if ti is None:  # once per topic: parsing the QoS YAML per message took 20 ms
                    name, enc, text = scan.schemas.get(sid, ('', 'ros2msg', ''))
                    ti = info.topics[topic] = TopicInfo(
                        msgtype=name, durability=_durability_of(qos), msgdef=text,
                        msgdef_encoding=enc)
                ti.count += 1
                n += 1
                start = t_ns if start is None else min(start, t_ns)
                end = max(end, t_ns)
            complete.append(scan)
        info.message_count = n
        info.start_ns = start or 0
        info.end_ns = end
        cut = [s for s in complete if not s.complete]
        info.truncated = bool(cut)
        rel = (end - start) * 1e-9 if start is not None else 0.0
        names = ', '.join(f.name for f in files)
        if cut:
            last = cut[0]
            info.note = (f'bag truncated: recovered {n} messages up to t={rel:.3f} s '
                         f'({last.file.name}: last complete record ends at byte '
                         f'{last.good_bytes} of {last.size}; {last.stop_reason}; {why}; '
                         f'files {names})')
        else:
            info.note = f'{why}: read {n} messages from {names} (MCAP files complete)'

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
        for file in mcap_files(self.path):
            scan = _McapScan(file)
            for cid, t_ns, data in scan.messages():
                topic, sid, _ = scan.channels.get(cid, (None, 0, ''))
                if topic is None or (wanted is not None and topic not in wanted):
                    continue
                yield BagMessage(topic, scan.schemas.get(sid, ('',))[0], t_ns, data)


def recover_bag(src: str | os.PathLike[str], dst: str | os.PathLike[str],
                compression: str = 'zstd') -> BagInfo:
    """Rewrite what is readable of ``src`` into a complete new bag ``dst`` (with metadata.yaml)."""
    from rosbags.typesys import get_types_from_msg

    reader = BagReader(src)
    writer = BagWriter(Path(dst), compression=compression)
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

