"""
The recorder: an rclpy node that writes every topic of the graph to a rosbag2 MCAP bag.

``Recorder`` subscribes (serialized, ``raw=True``) every topic it discovers in the graph and
writes a rosbag2 MCAP bag (with metadata.yaml) through the rosbags Writer.  Chunks are closed
at least every ``chunk_interval_s`` and flushed to disk, so a SIGKILL loses at most the last
chunk; SIGINT/SIGTERM close the bag properly.  Per-topic counts and drops go to a JSON file.

New topics: rclpy 7.1 has no graph-change callback (the rcl graph guard condition is not
exposed, ros2/rclpy#929), so a watch thread asks the graph its cheapest question, the topic names
and types (about 0.1 ms), every ``watch_s`` (0.02 s), and only when the answer changed wakes the
executor (a guard condition) for the per-topic work: publisher QoS, subscribing.  The watch
stays off the executor, whose every wake-up walks all its entities (0.4 ms measured), and
subscriptions carry no event handler but ``message_lost`` (each is one more entity per wait).
A full re-check runs every ``poll_s`` (0.5 s) as before, for QoS changes on known topics.

Messages it could not have seen: every subscription callback takes the MessageInfo and its
``publication_sequence_number``; :class:`needle_tools.sequence.SequenceTracker` counts per topic
the messages published before the first one received and the gaps (``unseen``, distinct from
``dropped_queue`` and ``lost_in_transport``), and says when several publishers make it a lower
bound.

With ``contract``, the recorder also says when it is ready: whenever the publishers matched by
its contract subscriptions change, it prints ``recorder: ready: matched N/M contract topics
(TOPIC matched/in-graph, ...)`` (``matching`` instead of ``ready`` while a publisher in the graph
is not matched yet) and rewrites the ``--ready-file`` (JSON, replaced atomically).  The launcher
waits for it before it releases the insertion: a publisher that the recorder's subscription has
not matched yet is one whose messages are not recorded.

Command line: ``needle_bag record OUT_BAG_DIR [--stats FILE] [--topics T ...] [--exclude REGEX]
[--compression zstd|lz4|none] [--max-bag-size BYTES] [--max-bag-duration S] [--contract]
[--ready-file FILE] [--watch S] [--poll S]``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
import os
from pathlib import Path
import queue
import re
import signal
import sys
import threading
import time
from typing import Any, Callable, Optional, Sequence

from needle_common.contract import CONTRACT_TOPICS, resolve_topic
from needle_common.executor import drain as drain_subscriptions
from needle_common.executor import poll
from needle_common.leave import leave
from needle_tools.bag import BagWriter, resolve_msg_class, type_definition
from needle_tools.sequence import SequenceTracker

# Subscription depths: a reliable stream's messages must not be overwritten in the recorder's
# queue by a burst (204 robot/stop messages published at once overflowed a depth of 100: the
# 104 oldest were gone, seen only as a sequence gap); images are large and best effort.
SENSOR_DEPTH = 100
STATE_DEPTH = 1000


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
    # published but never received, from sequence numbers (SequenceTracker): before the first
    # one received from a publisher, and gaps; a lower bound unless unseen_exact
    unseen: int = 0
    unseen_exact: bool = True
    unseen_note: str = ''
    # raw frames not written because the normalised frame of the same stamp was identical
    deduplicated: int = 0
    # frames not written by an archive bag's --image-every N (received, deliberately left out)
    thinned: int = 0
    # most publishers seen at a graph poll: matched by the recorder's subscription / in the
    # graph (a difference that stays says the middleware did not match an existing publisher)
    publishers_matched: int = 0
    publishers_in_graph: int = 0


def image_content(data: bytes) -> Optional[tuple[Any, ...]]:
    """
    ``(height, width, encoding, is_bigendian, step, pixels)`` of a CDR sensor_msgs/Image.

    Parsed from the serialized bytes (little-endian XCDR1, as Fast DDS writes it), without the
    header and the padding bytes (which rclpy leaves unset); None when it does not parse.
    """
    import struct

    try:
        if data[1] != 1:  # not little-endian CDR
            return None
        pos = 4 + 8  # encapsulation, stamp

        def align(p: int, n: int) -> int:
            return p + (-(p - 4)) % n

        def string(p: int) -> tuple[bytes, int]:
            p = align(p, 4)
            n = struct.unpack_from('<I', data, p)[0]
            return data[p + 4:p + 4 + n], p + 4 + n

        _, pos = string(pos)  # frame_id
        pos = align(pos, 4)
        height, width = struct.unpack_from('<II', data, pos)
        encoding, pos = string(pos + 8)
        bigendian = data[pos]
        pos = align(pos + 1, 4)
        step, n = struct.unpack_from('<II', data, pos)
        pixels = data[pos + 8:pos + 8 + n]
        if len(pixels) != n:
            return None
        return height, width, encoding, bigendian, step, pixels
    except (IndexError, struct.error):
        return None


class RawImageDedupe:
    """
    Keep a raw frame only where it differs from the normalised frame of the same stamp.

    ``raw()`` holds each raw frame (by its header stamp) until the normalised frame of that
    stamp arrives: ``normalised()`` drops it when height, width, encoding, step and pixels are
    the same (a mono8 source), else returns it to be written (another encoding).  A raw frame
    whose normalised one does not come within ``hold_ns`` (or past ``max_pending`` frames) is
    written; raw frames are returned in their arrival order.
    """

    def __init__(self, hold_ns: int = 1_000_000_000, max_pending: int = 64) -> None:
        self.hold_ns = hold_ns
        self.max_pending = max_pending
        self._pending: dict[bytes, tuple[int, bytes]] = {}  # stamp -> (receive ns, data)
        self.deduplicated = 0

    def raw(self, t_ns: int, data: bytes) -> list[tuple[int, bytes]]:
        """Hold a raw frame; return the held frames now due (expired or too many)."""
        self._pending[bytes(data[4:12])] = (t_ns, data)
        due = []
        for key, (t, d) in list(self._pending.items()):
            if t_ns - t < self.hold_ns and len(self._pending) <= self.max_pending:
                break
            del self._pending[key]
            due.append((t, d))
        return due

    def normalised(self, data: bytes) -> list[tuple[int, bytes]]:
        """The raw frames to write now that this normalised frame arrived (maybe none)."""
        key = bytes(data[4:12])
        if key not in self._pending:
            return []
        due = []
        for k in list(self._pending):  # older raw frames first: their normalised one is lost
            t, d = self._pending.pop(k)
            if k != key:
                due.append((t, d))
                continue
            content = image_content(d)
            if content is not None and content == image_content(data):
                self.deduplicated += 1
            else:
                due.append((t, d))
            break
        return due

    def flush(self) -> list[tuple[int, bytes]]:
        """Every held raw frame (at close)."""
        due = list(self._pending.values())
        self._pending.clear()
        return due


class _BagWriterThread(threading.Thread):
    """
    Own the bag writer: connections and messages arrive on a queue, chunks close on time.

    An MCAP chunk closes at 1 MiB; this thread also closes it every ``chunk_interval_s`` and
    flushes the file, so the bag on disk is at most one chunk behind.  The writer compresses
    the chunks (``compression``) and splits the bag (``max_bag_size`` bytes,
    ``max_bag_duration_s``), see :class:`needle_tools.bag.BagWriter`.
    """

    def __init__(self, bag_dir: Path, chunk_interval_s: float, max_queue: int,
                 compression: str = 'zstd', max_bag_size: int = 0,
                 max_bag_duration_s: float = 0.0, namespace: str = '',
                 dedupe_raw: Optional[tuple[str, str]] = None) -> None:
        super().__init__(name='bag_writer', daemon=True)
        self.queue: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=max_queue)
        self.writer = BagWriter(bag_dir, compression=compression, max_bag_size=max_bag_size,
                                max_bag_duration_s=max_bag_duration_s)
        self.writer.open()
        self.chunk_interval_s = chunk_interval_s
        self.error: Optional[BaseException] = None
        self.incremental = True
        self.chunks_flushed = 0
        self.image_format = ('', 0)  # (png|jpeg, quality): frames as CompressedImage
        self.frames_compressed = 0
        self.frames_uncompressible = 0  # another encoding: stored as it came
        self.compress_s = 0.0
        self._qos: dict[str, Any] = {}
        self._raw_conns: dict[str, Any] = {}

    def _write_frame(self, conns: dict[str, Any], topic: str, t_ns: int, data: bytes) -> None:
        """Compress one frame into the topic's CompressedImage connection (or store it)."""
        from needle_tools.image_archive import compress_image_cdr

        t = time.thread_time()  # CPU, not wall: the machine may be busy
        packed = compress_image_cdr(data, *self.image_format)
        self.compress_s += time.thread_time() - t
        if packed is not None:
            self.frames_compressed += 1
            self.writer.write(conns[topic], t_ns, packed)
            return
        self.frames_uncompressible += 1
        conn = self._raw_conns.get(topic)
        if conn is None:
            msgdef, digest = type_definition('sensor_msgs/msg/Image')
            conn = self._raw_conns[topic] = self.writer.add_connection(
                topic, 'sensor_msgs/msg/Image', msgdef=msgdef, rihs01=digest,
                offered_qos_profiles=self._qos.get(topic, []))
        self.writer.write(conn, t_ns, data)

    def _flush_chunk(self) -> None:
        self.chunks_flushed += self.writer.flush()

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
                    elif item[0] == 'img':
                        self._write_frame(conns, *item[1:])
                    elif item[0] == 'conn':
                        _, topic, msgtype, msgdef, digest, qos = item[:6]
                        stored = item[6] if len(item) > 6 else topic
                        self._qos[topic] = qos
                        conns[topic] = self.writer.add_connection(
                            stored, msgtype, msgdef=msgdef, rihs01=digest,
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


class _GraphWatch(threading.Thread):
    """
    Ask the graph for its topic names and types every ``period_s``; on a change, trigger.

    Also counts the publishers of the ``pending`` topics (in the graph, no publisher yet): a
    publisher appearing on a known topic does not change the names.  Runs outside the executor
    and only reads the graph; ``trigger`` (a guard condition's) wakes the executor.
    """

    def __init__(self, node: Any, period_s: float, pending: Callable[[], Sequence[str]],
                 trigger: Callable[[], None]) -> None:
        super().__init__(name='graph_watch', daemon=True)
        self._node = node
        self._period_s = period_s
        self._pending = pending
        self._trigger = trigger
        self._stopping = threading.Event()
        self._last: Any = None
        self.looks = 0
        self.changes = 0

    def run(self) -> None:
        while not self._stopping.wait(self._period_s):
            try:
                pending = tuple(self._pending())
                look = (self._node.get_topic_names_and_types(), pending,
                        [self._node.count_publishers(t) for t in pending])
            except Exception:  # noqa: BLE001 - the node or its context is gone
                return
            self.looks += 1
            if look != self._last:  # the first look too: the graph may have changed since
                self.changes += self._last is not None
                self._last = look
                self._trigger()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping.set()
        self.join(timeout_s)


def contract_qos(kind: str, depth: Optional[int] = None) -> Any:
    """
    Subscriber QoS for a contract topic subscribed before its publishers exist.

    'sensor': BEST_EFFORT (matches every publisher), depth SENSOR_DEPTH; 'state': RELIABLE
    VOLATILE (matches the reliable STATE_QOS and the transient-local LATCHED_QOS publishers, and
    keeps their delivery guarantee), depth STATE_DEPTH.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if depth is None:
        depth = SENSOR_DEPTH if kind == 'sensor' else STATE_DEPTH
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
        Period of the full re-check of every topic's publishers (QoS, counts), s.
    chunk_interval_s : float
        The longest time a message stays in an unwritten chunk, s.
    max_queue : int
        Messages waiting for the writer thread before new ones are dropped (and counted).
    contract : bool
        Subscribe the topics of docs/CONTRACT.md at once, with their known types and QoS, so
        no message is missed while the graph is discovered (other topics are still discovered).
    on_matches : callable, optional
        With ``contract``: called with :meth:`contract_matches` at start and whenever it
        changes (checked every ``match_period_s``).
    match_period_s : float
        How often the contract matches are checked, s.
    watch_s : float
        Period of the graph watch (the topic names and types compared with the last answer,
        in a thread; a new topic is subscribed as soon as the watch sees it), s.
    compression : str
        MCAP chunk compression: ``zstd`` (default), ``lz4`` or ``none``.
    max_bag_size : int
        Split the bag into a new file once the current one holds this many bytes (0: never).
    max_bag_duration_s : float
        Split the bag into a new file every this many seconds of log time (0: never).
    namespace : str
        The graph's namespace: relative names (``topics``, ``dedupe_raw``, the contract's
        relative topics) are resolved in it as ROS resolves a node's names; absolute ones
        (``/diagnostics``, ``/clock``) stay.
    dedupe_raw : (str, str), optional
        ``(raw_topic, normalised_topic)``: record a raw frame only where it differs from the
        normalised frame of the same stamp (:class:`RawImageDedupe`).

    """

    def __init__(self, node: Any, bag_dir: Path, topics: Optional[Sequence[str]] = None,
                 exclude: Optional[str] = None, poll_s: float = 0.5,
                 chunk_interval_s: float = 1.0, max_queue: int = 2000,
                 contract: bool = False,
                 on_matches: Optional[Callable[[dict[str, tuple[int, int]]], None]] = None,
                 match_period_s: float = 0.1, watch_s: float = 0.02,
                 compression: str = 'zstd', max_bag_size: int = 0,
                 max_bag_duration_s: float = 0.0, namespace: str = '',
                 dedupe_raw: Optional[tuple[str, str]] = None,
                 drain_s: float = 0.05, image_format: str = '',
                 image_every: int = 1) -> None:
        if (drain_s <= 0 or poll_s <= 0 or chunk_interval_s <= 0 or max_queue < 1
                or match_period_s <= 0 or watch_s <= 0):
            raise ValueError('drain_s, poll_s, chunk_interval_s, match_period_s and watch_s '
                             'must be > 0 and max_queue >= 1')
        if image_every < 1:
            raise ValueError(f'image_every must be >= 1, got {image_every}')
        from needle_tools.image_archive import parse_image_format

        self._image_format = parse_image_format(image_format) if image_format else ('', 0)
        self._image_every = int(image_every)
        self._archive: dict[str, dict[str, Any]] = {}  # stored topic -> entry (metadata)
        self.node = node
        self.bag_dir = Path(bag_dir)
        self._namespace = namespace
        self._only = {self._resolve(t) for t in topics} if topics else None
        self._exclude = re.compile(exclude) if exclude else None
        self._thread = _BagWriterThread(self.bag_dir, chunk_interval_s, max_queue, compression,
                                        max_bag_size, max_bag_duration_s)
        self._thread.image_format = self._image_format
        self._thread.start()
        self._subs: dict[str, tuple[Any, tuple[int, int]]] = {}
        self.stats: dict[str, TopicStats] = {}
        self._trackers: dict[str, SequenceTracker] = {}
        self.skipped: dict[str, str] = {}
        self.received = 0  # messages taken from the subscriptions (recorded or dropped)
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._closed = False
        self._fixed: set[str] = set()
        self._pending: list[str] = []  # topics in the graph without a publisher yet
        self._on_matches = on_matches
        self._dedupe_topics = (tuple(self._resolve(t) for t in dedupe_raw) if dedupe_raw
                               else None)
        self._dedupe = RawImageDedupe()
        self._frames: dict[str, int] = {}  # archived image topic -> frames received
        self._last_matches: Optional[dict[str, tuple[int, int]]] = None
        if contract:
            for topic, (msgtype, kind) in CONTRACT_TOPICS.items():
                topic = resolve_topic(topic, namespace)  # /diagnostics, /clock stay absolute
                if self._only is not None and topic not in self._only:
                    continue
                if self._exclude is not None and self._exclude.search(topic):
                    continue
                if self._add_topic(topic, msgtype, [], contract_qos(kind)):
                    self._fixed.add(topic)
                    self._subscribe(topic, msgtype, contract_qos(kind), (-1, -1))
        self._timer = node.create_timer(poll_s, self.poll)
        self._drain_timer = node.create_timer(drain_s, self.drain_polled)
        self.poll()
        self._graph_changed = node.create_guard_condition(self.poll)
        self._watcher = _GraphWatch(node, watch_s, lambda: self._pending,
                                    self._graph_changed.trigger)
        self._watcher.start()
        self._match_timer = None
        if on_matches is not None and self._fixed:
            self._match_timer = node.create_timer(match_period_s, self._check_matches)
            self._check_matches()

    def drain_polled(self) -> int:
        """Record what the (polled) subscriptions hold, oldest reception first."""
        return drain_subscriptions(self.node)

    def contract_matches(self) -> dict[str, tuple[int, int]]:
        """
        Publishers of each contract topic: ``(matched, in_graph)``.

        ``matched`` is the number of publishers the recorder's subscription has matched,
        ``in_graph`` the number this node sees in the graph; every contract topic the recorder
        subscribes is listed (not those ``topics`` or ``exclude`` leave out).  A topic is
        covered when ``matched >= in_graph``.
        """
        return {topic: (self._subs[topic][0].get_publisher_count(),
                        self.node.count_publishers(topic))
                for topic in sorted(self._fixed) if topic in self._subs}

    def _check_matches(self) -> None:
        if self._closed or self._on_matches is None:
            return
        matches = self.contract_matches()
        if matches != self._last_matches:
            self._last_matches = matches
            self._on_matches(matches)

    def _resolve(self, topic: str) -> str:
        """A topic name as ROS resolves it for nodes in the namespace: relative ones go in it."""
        if topic.startswith('/'):
            return topic
        ns = self._namespace.strip().strip('/')
        return f'/{ns}/{topic}' if ns else '/' + topic

    def _choose_qos(self, topic: str) -> Optional[tuple[Any, list[Any]]]:
        from rclpy.qos import ReliabilityPolicy

        infos = self.node.get_publishers_info_by_topic(topic)
        if not infos:
            return None
        qos = adaptive_qos(infos, depth=SENSOR_DEPTH)
        if qos.reliability == ReliabilityPolicy.RELIABLE:
            qos.depth = STATE_DEPTH
        return qos, infos

    def poll(self) -> None:
        """Subscribe topics that appeared (or whose publishers' QoS changed)."""
        if self._closed:
            return
        for topic, (sub, _) in self._subs.items():
            st = self.stats[topic]
            st.publishers_matched = max(st.publishers_matched, sub.get_publisher_count())
            st.publishers_in_graph = max(st.publishers_in_graph,
                                         self.node.count_publishers(topic))
        pending = []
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
                if topic not in self._subs:
                    pending.append(topic)
                continue
            qos, infos = chosen
            key = (int(qos.reliability), int(qos.durability))
            if topic in self._subs:
                sub, old_key = self._subs[topic]
                if old_key == key:
                    continue
                self.node.destroy_subscription(sub)
                self._trackers[topic].resubscribed()
                self.node.get_logger().warning(
                    f'publishers of {topic} changed QoS; resubscribed '
                    f'(reliability {key[0]}, durability {key[1]})')
            else:
                if not self._add_topic(topic, msgtype, infos):
                    continue
            self._subscribe(topic, msgtype, qos, key)
        self._pending = pending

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
        self._trackers[topic] = SequenceTracker()
        qos = [_qos_to_rosbags(i.qos_profile) for i in infos[:1]]
        if not qos and offered is not None:
            qos = [_qos_to_rosbags(offered)]
        if msgtype == 'sensor_msgs/msg/Image' and (self._image_format[0]
                                                   or self._image_every > 1):
            self._add_archived(topic, qos)
            return True
        self._thread.queue.put(('conn', topic, msgtype, definition[0], definition[1], qos))
        return True

    def _add_archived(self, topic: str, qos: list[Any]) -> None:
        """An image topic of an archive bag: its connection and its entry in the metadata."""
        from needle_tools.image_archive import (
            archive_metadata,
            COMPRESSED_TYPE,
            METADATA_KEY,
            stored_topic,
        )

        fmt, quality = self._image_format
        stored, msgtype = (stored_topic(topic), COMPRESSED_TYPE) if fmt else (
            topic, 'sensor_msgs/msg/Image')
        msgdef, digest = type_definition(msgtype)
        self._archive[stored] = {'topic': topic, 'format': fmt or 'raw',
                                 **({'quality': quality} if fmt == 'jpeg' else {}),
                                 'every': self._image_every}
        self._frames[topic] = 0
        self._thread.writer.custom_data[METADATA_KEY] = archive_metadata(self._archive)
        self._thread.queue.put(('conn', topic, msgtype, msgdef, digest, qos, stored))

    def _put(self, topic: str, t_ns: int, data: bytes, stats: TopicStats) -> None:
        """Queue one message for the writer: a frame of an archived topic thinned or packed."""
        if topic in self._frames:
            k = self._frames[topic]
            self._frames[topic] = k + 1
            if k % self._image_every:
                stats.thinned += 1
                return
            item: tuple[Any, ...] = (('img' if self._image_format[0] else 'msg'), topic, t_ns,
                                     data)
        else:
            item = ('msg', topic, t_ns, data)
        try:
            self._thread.queue.put_nowait(item)
            stats.count += 1
        except queue.Full:
            stats.dropped_queue += 1

    def _matched(self, topic: str) -> int:
        """Publishers the topic's subscription has matched now (no graph query)."""
        sub = self._subs.get(topic)
        return sub[0].get_publisher_count() if sub is not None else 0

    def _gids(self, topic: str) -> frozenset[bytes]:
        """GIDs of the topic's publishers in the graph now (a graph query)."""
        return frozenset(bytes(i.endpoint_gid)
                         for i in self.node.get_publishers_info_by_topic(topic))

    def _subscribe(self, topic: str, msgtype: str, qos: Any, key: tuple[int, int]) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks

        stats = self.stats[topic]
        tracker = self._trackers[topic]
        put = self._put
        clock = self.node.get_clock()

        roles = dict(zip(self._dedupe_topics or (), ('raw', 'normalised')))
        role = roles.get(topic, '')

        def matched() -> int:
            return self._matched(topic)

        def gids() -> frozenset[bytes]:
            return self._gids(topic)

        def on_msg(data: bytes, info: dict[str, Any]) -> None:
            # the per-message path: no graph query unless the sequence number is not the next
            seq = info['publication_sequence_number']
            if seq == tracker.expected:
                tracker.expected = seq + 1
            else:
                tracker.on_message(seq, matched, gids)
            self.received += 1
            # the middleware's reception time (system clock, as the recorder's own clock): the
            # subscriptions are polled (below), so the callback runs up to drain_s later
            t_ns = int(info.get('received_timestamp', 0)) or clock.now().nanoseconds
            if role == 'raw':
                self._write_raw(self._dedupe.raw(t_ns, data))
                return
            put(topic, t_ns, data, stats)
            if role == 'normalised':
                self._write_raw(self._dedupe.normalised(data))

        def on_lost(info: Any) -> None:
            stats.lost_in_transport += int(info.total_count_change)

        # message_lost only: every event handler is one more entity in each executor wait
        events = SubscriptionEventCallbacks(message_lost=on_lost, use_default_callbacks=False)
        try:
            sub = self.node.create_subscription(
                resolve_msg_class(msgtype), topic, on_msg, qos, raw=True, event_callbacks=events)
        except Exception:  # noqa: BLE001 - message_lost unsupported by this rmw
            sub = self.node.create_subscription(
                resolve_msg_class(msgtype), topic, on_msg, qos, raw=True)
        poll(sub)  # taken by drain_polled, not one process wake-up per message
        self._subs[topic] = (sub, key)

    def _write_raw(self, frames: list[tuple[int, bytes]]) -> None:
        """Queue raw frames the de-duplication let through (counted on the raw topic)."""
        raw = self._dedupe_topics[0]
        stats = self.stats.get(raw)
        if stats is None:
            return
        stats.deduplicated = self._dedupe.deduplicated
        for t_ns, data in frames:
            self._put(raw, t_ns, data, stats)

    def close(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Stop subscribing, write what is queued, finalise the bag; return the statistics."""
        if not self._closed:
            self._closed = True
            self._watcher.stop()
            self._timer.cancel()
            self.node.destroy_guard_condition(self._graph_changed)
            if self._match_timer is not None:
                self._match_timer.cancel()
            for sub, _ in self._subs.values():
                self.node.destroy_subscription(sub)
            self._subs.clear()
            if self._dedupe_topics is not None:
                self._write_raw(self._dedupe.flush())
            self._thread.queue.put(('stop',))
            self._thread.join(timeout_s)
        return self.summary()

    def summary(self) -> dict[str, Any]:
        for topic, tracker in self._trackers.items():
            st = self.stats[topic]
            st.unseen, st.unseen_exact, st.unseen_note = (tracker.unseen, tracker.exact,
                                                          tracker.note)
            if st.count + st.dropped_queue == 0 and max(st.publishers_matched,
                                                        st.publishers_in_graph) > 0:
                st.unseen_exact = False
                st.unseen_note = 'nothing received: what its publishers sent is unknown'
        topics = {t: vars(s).copy() for t, s in sorted(self.stats.items())}
        return {
            'bag': str(self.bag_dir),
            'duration_s': round(time.monotonic() - self._started, 3),
            'messages': sum(s.count for s in self.stats.values()),
            'dropped_queue': sum(s.dropped_queue for s in self.stats.values()),
            'lost_in_transport': sum(s.lost_in_transport for s in self.stats.values()),
            'unseen': sum(s.unseen for s in self.stats.values()),
            'unseen_exact': all(s.unseen_exact for s in self.stats.values()),
            'topics': topics,
            'skipped_topics': dict(self.skipped),
            'chunks_flushed_on_time': self._thread.chunks_flushed,
            'compression': self._thread.writer.compression,
            'files': [f.path for f in self._thread.writer.files],
            'cpu_s': round(_cpu_s(), 3),
            'incremental_chunks': self._thread.incremental,
            'archive': {'image_format': self._image_format[0] or None,
                        'jpeg_quality': self._image_format[1] or None,
                        'image_every': self._image_every,
                        'stored': dict(self._archive),
                        'frames_compressed': self._thread.frames_compressed,
                        'frames_uncompressible': self._thread.frames_uncompressible,
                        'compress_cpu_s': round(self._thread.compress_s, 3)}
            if self._archive else None,
            'writer_error': repr(self._thread.error) if self._thread.error else None,
        }


def _cpu_s() -> float:
    """CPU time of this process so far (user + system), s."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _unseen_text(unseen: int, exact: bool) -> str:
    if exact:
        return f'unseen {unseen}'
    return f'unseen >= {unseen}' if unseen else 'unseen unknown'


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"recorder: {summary['messages']} messages on {len(summary['topics'])} topics "
             f"in {summary['duration_s']:.1f} s -> {summary['bag']}",
             f"recorder: dropped {summary['dropped_queue']} (writer queue full), "
             f"lost in transport {summary['lost_in_transport']}, "
             + _unseen_text(summary.get('unseen', 0), summary.get('unseen_exact', True))
             + ' (published, never received: before the first one received from a '
             'publisher, or gaps in its sequence numbers)']
    for topic, s in summary['topics'].items():
        line = (f"  {topic:32s} {s['msgtype']:36s} {s['count']:7d} "
                f"dropped {s['dropped_queue']} lost {s['lost_in_transport']}")
        if s.get('deduplicated'):
            line += f" deduplicated {s['deduplicated']}"
        if s.get('thinned'):
            line += f" thinned {s['thinned']}"
        if 'unseen' in s:
            line += ' ' + _unseen_text(s['unseen'], s['unseen_exact'])
        if 'publishers_in_graph' in s:
            line += (f" publishers matched {s['publishers_matched']} of "
                     f"{s['publishers_in_graph']}")
        if s.get('unseen_note'):
            line += f" ({s['unseen_note']})"
        lines.append(line)
    for topic, reason in summary['skipped_topics'].items():
        lines.append(f'  {topic:32s} NOT RECORDED: {reason}')
    if summary['writer_error']:
        lines.append(f"recorder: WRITER ERROR {summary['writer_error']}")
    return '\n'.join(lines)


def format_matches(matches: dict[str, tuple[int, int]]) -> str:
    """
    The readiness line: ``recorder: ready: matched N/M contract topics (TOPIC m/g, ...)``.

    M counts the contract topics with a publisher, N those whose every publisher in the graph
    is matched; ``matching`` replaces ``ready`` while N < M.
    """
    offered = {t: mg for t, mg in matches.items() if mg[0] or mg[1]}
    n = sum(m >= g for m, g in offered.values())
    state = 'ready' if n == len(offered) else 'matching'
    detail = ', '.join(f'{t} {m}/{g}' for t, (m, g) in offered.items())
    return (f'recorder: {state}: matched {n}/{len(offered)} contract topics'
            + (f' ({detail})' if detail else ''))


def write_ready_file(path: Path, matches: dict[str, tuple[int, int]]) -> None:
    """
    Replace ``path`` (atomically) by the contract matches as JSON.

    ``{"ready": bool, "topics": {topic: {"matched": m, "in_graph": g}}}``, every contract
    topic the recorder subscribes.
    """
    data = {'ready': all(m >= g for m, g in matches.values()),
            'topics': {t: {'matched': m, 'in_graph': g} for t, (m, g) in matches.items()}}
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def drain(executor: Any, recorder: Recorder, idle_s: float = 0.5, max_s: float = 5.0) -> int:
    """
    Take what the subscriptions still hold before the recorder closes; return how many.

    Spins until no message came for ``idle_s`` (or ``max_s`` passed): messages the middleware
    has delivered but the executor has not taken yet would otherwise be neither recorded nor
    counted anywhere.  (With 50 ms, a loaded machine's recorder stopped with 191 of 204
    acknowledged robot/stop messages still untaken: the executor had other work ready first.)
    """
    start = recorder.received
    deadline = time.monotonic() + max_s
    idle_since = time.monotonic()
    last = recorder.received
    while time.monotonic() < deadline and time.monotonic() - idle_since < idle_s:
        executor.spin_once(timeout_sec=idle_s / 5)
        recorder.drain_polled()
        if recorder.received != last:
            last = recorder.received
            idle_since = time.monotonic()
    return recorder.received - start


def record_main(args: argparse.Namespace) -> int:
    """Run the recorder process until SIGINT/SIGTERM; finalise the bag; exit 0."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from needle_common.executor import make_executor

    bag = Path(args.bag)
    rclpy.init(args=args.ros_args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = rclpy.create_node(args.name)
    executor = make_executor()
    executor.add_node(node)
    ready_file = Path(args.ready_file) if getattr(args, 'ready_file', None) else None

    def on_matches(matches: dict[str, tuple[int, int]]) -> None:
        print(format_matches(matches), flush=True)
        if ready_file is not None:
            write_ready_file(ready_file, matches)

    try:
        recorder = Recorder(node, bag, topics=args.topics or None, exclude=args.exclude,
                            poll_s=args.poll, chunk_interval_s=args.chunk_interval,
                            max_queue=args.max_queue, contract=args.contract,
                            on_matches=on_matches if args.contract else None,
                            watch_s=args.watch, compression=args.compression,
                            max_bag_size=args.max_bag_size,
                            max_bag_duration_s=args.max_bag_duration,
                            namespace=args.namespace,
                            dedupe_raw=tuple(args.dedupe_raw.split(':', 1))
                            if args.dedupe_raw else None,
                            image_format=args.image_format or '',
                            image_every=args.image_every)
    except Exception as exc:  # noqa: BLE001 - e.g. the bag exists
        print(f'recorder: cannot record to {bag}: {exc}', file=sys.stderr)
        leave(node)
        return 2
    print(f'recorder: recording to {bag}', flush=True)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        drain(executor, recorder)
    finally:
        summary = recorder.close()
        executor.shutdown()
        leave(node)
    stats_path = Path(args.stats) if args.stats else bag.parent / f'{bag.name}_recorder.json'
    stats_path.write_text(json.dumps(summary, indent=2))
    print(format_summary(summary), flush=True)
    return 1 if summary['writer_error'] else 0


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
