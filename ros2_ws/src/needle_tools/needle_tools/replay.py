#!/usr/bin/env python3
"""
Publish a bag's messages with their original timing (or a rate factor).

Usage::

    python scripts/replay.py BAG [--rate 2.0] [--topics /us/image ...]
        [--remap /us/image:=/us/image_raw ...] [--wait-for-subscribers 5] [--loop [--keep-stamps]]
        [--clock [HZ]] [--start-offset S] [--duration S] [--no-progress]

``--loop`` plays the bag again and again; each pass shifts the stamps of stamped messages (a
``std_msgs/Header`` first, or a ``Time``: ``/clock``) past every stamp of the pass before
(:class:`LoopStamps`), so nodes that refuse a stamp not newer than the last take the looped
messages (``--keep-stamps``: the recorded stamps, as ``ros2 bag play --loop``).

A progress line (bag seconds played, percent, messages) goes to stderr, refreshed in place on
a terminal and once a second otherwise.

Works on the project's bags and on any rosbag2 MCAP bag written by rosbags; a truncated bag is
recovered up to its last complete chunk (and the tool says so); topics of a type that is not
importable here are skipped with a message naming the type.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import signal
import sys
import threading
import time
from typing import Any, Callable, Optional, Sequence

from needle_common.leave import leave
from needle_tools.bag import BagError, BagReader, resolve_msg_class
from needle_tools.rosargs import quiet_pipe, split_ros_args


def _abs(topic: str) -> str:
    return topic if topic.startswith('/') else '/' + topic


def parse_remaps(remaps: Sequence[str]) -> dict[str, str]:
    """Parse ``from:=to`` pairs into a dict of absolute topic names."""
    out = {}
    for r in remaps:
        if ':=' not in r:
            raise ValueError(f'remap {r!r} is not of the form from:=to')
        src, dst = r.split(':=', 1)
        if not src or not dst:
            raise ValueError(f'remap {r!r} has an empty side')
        out[_abs(src)] = _abs(dst)
    return out


def stamped(cls: Any) -> bool:
    """
    Whether a message class starts with a stamp (a ``std_msgs/Header`` or a ``Time``).

    Its serialized form then holds the stamp right after the CDR encapsulation (sec int32,
    nanosec uint32 at bytes 4-12), which :class:`LoopStamps` rewrites.
    """
    fields = cls.get_fields_and_field_types()
    first = next(iter(fields.values()), '')
    return first in ('std_msgs/Header', 'builtin_interfaces/Time')


class LoopStamps:
    """
    Fresh stamps for ``--loop``: each pass's stamps after every stamp of the pass before.

    A pass shifts the stamp of every stamped message (header stamps, ``/clock``) by
    ``offset_ns``; ``next_pass()`` moves the offset on by the stamps' span in the bag plus
    their mean interval, so the first stamp of a pass follows the last of the previous one by
    about one message interval, and every topic keeps its stamps' relations (a frame and the
    joint sample of its stamp stay paired).  Without it, a node that refuses stamps that are
    not newer than the last (us_ingest, the tracker) refuses every looped message.
    """

    def __init__(self) -> None:
        self.offset_ns = 0
        self.passes = 0
        self._lo: Optional[int] = None
        self._hi: Optional[int] = None
        self._n = 0

    def shift(self, data: bytes) -> bytes:
        """``data`` (CDR of a stamped message) with its stamp moved by ``offset_ns``."""
        import struct

        fmt = '<iI' if data[1] == 1 else '>iI'
        sec, nsec = struct.unpack_from(fmt, data, 4)
        t = sec * 1_000_000_000 + nsec
        self._lo = t if self._lo is None else min(self._lo, t)
        self._hi = t if self._hi is None else max(self._hi, t)
        self._n += 1
        if not self.offset_ns:
            return data
        out = bytearray(data)
        sec, nsec = divmod(t + self.offset_ns, 1_000_000_000)
        struct.pack_into(fmt, out, 4, sec, nsec)
        return bytes(out)

    def next_pass(self) -> None:
        """Move the offset past the stamps seen in this pass (none seen: unchanged)."""
        self.passes += 1
        if self._lo is None or self._hi is None:
            return
        span = self._hi - self._lo
        self.offset_ns += span + max(1_000_000, span // max(1, self._n - 1))
        self._lo = self._hi = None
        self._n = 0


def replay(node: Any, bag: Path, rate: float = 1.0, topics: Optional[Sequence[str]] = None,
           remaps: Optional[dict[str, str]] = None, wait_for_subscribers_s: float = 0.0,
           stop: Optional[threading.Event] = None, log: Any = print,
           publishers: Optional[dict[str, Any]] = None, clock_hz: float = 0.0,
           start_offset_s: float = 0.0, duration_s: float = 0.0,
           progress: Optional[Callable[[float, float, int], None]] = None,
           progress_period_s: float = 1.0,
           loop_stamps: Optional[LoopStamps] = None) -> dict[str, int]:
    """
    Publish the messages of ``bag`` on ``node``.

    Parameters
    ----------
    node : rclpy.node.Node
        Publishers are created on it (the caller need not spin it: publishing needs no spin).
    bag : Path
        Bag directory or .mcap file.
    rate : float
        Time scale: 2.0 plays twice as fast as recorded; must be > 0.
    topics : sequence of str, optional
        Only these topics (names as recorded).
    remaps : dict, optional
        Recorded topic -> published topic.
    wait_for_subscribers_s : float
        Before starting, wait up to this long until every publisher of a topic with messages has
        a matched subscriber.
    stop : threading.Event, optional
        Set it to end the replay early.
    log : callable
        Receives the human-readable notes (truncation, unknown types).
    publishers : dict, optional
        Cache of publishers by published topic, reused across calls (``--loop``).
    clock_hz : float
        Publish the bag's time on ``/clock`` at this rate (wall Hz) while playing (0: never),
        as ``ros2 bag play --clock``: nodes with ``use_sim_time`` run on the bag's time.
    start_offset_s : float
        Start this many seconds (bag time) after the bag's first message.
    duration_s : float
        Play only this many seconds of bag time from the start (0: to the end).
    progress : callable, optional
        Called about every ``progress_period_s`` (wall) with (bag seconds played, bag seconds
        to play, messages published), and once at the end.
    loop_stamps : LoopStamps, optional
        Shift the stamps of stamped messages (and of ``/clock``) by its offset, and note them
        for the next pass (``--loop``: call its ``next_pass()`` between passes).

    Returns
    -------
    dict
        Published message count per (published) topic.

    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not rate > 0:
        raise ValueError(f'rate must be > 0, got {rate}')
    remaps = remaps or {}
    reader = BagReader(bag)
    info = reader.info
    if info.note:
        log(info.note)
    wanted = [_abs(t) for t in topics] if topics else sorted(info.topics)
    missing = [t for t in wanted if t not in info.topics]
    for t in missing:
        log(f'topic {t} is not in the bag (it has: {", ".join(sorted(info.topics))})')
    pubs: dict[str, Any] = {}
    restamp: set[str] = set()
    for topic in wanted:
        if topic in missing:
            continue
        ti = info.topics[topic]
        cls = resolve_msg_class(ti.msgtype)
        if cls is None:
            log(f'type {ti.msgtype} unknown (its Python module is not importable here): '
                f'topic {topic} skipped ({ti.count} messages)')
            continue
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
            durability=(DurabilityPolicy.TRANSIENT_LOCAL if ti.durability == 'transient_local'
                        else DurabilityPolicy.VOLATILE))
        out = remaps.get(topic, topic)
        cache = publishers if publishers is not None else {}
        if out not in cache:
            cache[out] = node.create_publisher(cls, out, qos)
        pubs[topic] = cache[out]
        if loop_stamps is not None and stamped(cls):
            restamp.add(topic)
    counts = {remaps.get(t, t): 0 for t in pubs}
    if not pubs:
        log('nothing to replay')
        return counts
    deadline = time.monotonic() + wait_for_subscribers_s
    while wait_for_subscribers_s > 0 and time.monotonic() < deadline:
        # a topic without messages (a connection only) has nothing to deliver: not waited for
        if all(p.get_subscription_count() > 0 for t, p in pubs.items()
               if info.topics[t].count > 0):
            break
        if stop is not None and stop.is_set():
            return counts
        time.sleep(0.02)
    clock_pub = None
    if clock_hz > 0:
        from rosgraph_msgs.msg import Clock

        clock_pub = node.create_publisher(Clock, '/clock', 10)
    first_ns = info.start_ns + int(start_offset_s * 1e9)
    span_ns = max(0, info.end_ns - first_ns)
    if duration_s > 0:
        span_ns = min(span_ns, int(duration_s * 1e9))
    end_ns = first_ns + span_ns
    t0_wall = time.monotonic()
    t0_bag = first_ns
    sent = 0
    last_progress = -math.inf

    def bag_now_ns() -> int:
        return t0_bag + int((time.monotonic() - t0_wall) * rate * 1e9)

    def tick_clock() -> None:
        if clock_pub is not None:
            from needle_common.conversions import ns_to_stamp

            shift = loop_stamps.offset_ns if loop_stamps is not None else 0
            clock_pub.publish(Clock(clock=ns_to_stamp(bag_now_ns() + shift)))

    def report(force: bool = False) -> None:
        nonlocal last_progress
        now = time.monotonic()
        if progress is not None and (force or now - last_progress >= progress_period_s):
            last_progress = now
            played = min(max(0, bag_now_ns() - first_ns), span_ns) if not force else span_ns
            progress(played * 1e-9, span_ns * 1e-9, sent)

    def wait_until(due: float) -> bool:
        """Sleep until ``due`` (wall), ticking /clock; False when stopped."""
        while True:
            delay = due - time.monotonic()
            if delay <= 0:
                return True
            step = min(delay, 1.0 / clock_hz if clock_pub is not None else delay,
                       progress_period_s if progress is not None else delay)
            if stop is not None:
                if stop.wait(step):
                    return False
            else:
                time.sleep(step)
            tick_clock()
            report()

    tick_clock()
    started = False
    for msg in reader.messages(list(pubs)):
        if stop is not None and stop.is_set():
            break
        if msg.log_time_ns < first_ns:
            continue
        if msg.log_time_ns > end_ns:
            break
        if not started:  # the clock starts at the first message (opening the bag takes time)
            started = True
            t0_wall = time.monotonic() - (msg.log_time_ns - t0_bag) * 1e-9 / rate
        due = t0_wall + (msg.log_time_ns - t0_bag) * 1e-9 / rate
        if not wait_until(due):
            break
        pubs[msg.topic].publish(loop_stamps.shift(msg.data) if msg.topic in restamp
                                else msg.data)
        counts[remaps.get(msg.topic, msg.topic)] += 1
        sent += 1
        report()
    report(force=True)
    return counts


def progress_line(played_s: float, total_s: float, sent: int) -> str:
    """The replay's progress: bag seconds played of the total, percent, messages published."""
    pct = 100.0 * played_s / total_s if total_s > 0 else 100.0
    return f'replay: {played_s:8.2f} / {total_s:.2f} s ({pct:5.1f} %), {sent} messages'


@quiet_pipe
def main(argv: Optional[list[str]] = None) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    argv, ros_args = split_ros_args(argv, 'replay')
    parser = argparse.ArgumentParser(description='Publish a bag with its original timing.')
    parser.add_argument('bag', help='bag directory or .mcap file')
    parser.add_argument('--rate', type=float, default=1.0, help='time scale (2 = twice as fast)')
    parser.add_argument('--topics', nargs='*', help='only these topics (as recorded)')
    parser.add_argument('--remap', nargs='*', default=[], help='from:=to topic remaps')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                        help='wait up to S seconds for every topic with messages to have a '
                        'subscriber')
    parser.add_argument('--loop', action='store_true',
                        help='play again and again, each pass with fresh stamps (after every '
                        'stamp of the pass before)')
    parser.add_argument('--keep-stamps', action='store_true',
                        help='with --loop: publish the recorded stamps in every pass')
    parser.add_argument('--clock', type=float, nargs='?', const=40.0, default=0.0,
                        metavar='HZ', help='publish the bag time on /clock (default 40 Hz)')
    parser.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                        help='start S seconds after the first message of the bag')
    parser.add_argument('--duration', type=float, default=0.0, metavar='S',
                        help='play S seconds of the bag (0: to the end)')
    parser.add_argument('--no-progress', action='store_true', help='no progress line')
    args = parser.parse_args(argv)
    try:
        remaps = parse_remaps(args.remap)
        if not args.rate > 0:
            raise ValueError(f'--rate must be > 0, got {args.rate}')
        if args.start_offset < 0 or args.duration < 0 or args.clock < 0:
            raise ValueError('--start-offset, --duration and --clock must be >= 0')
        BagReader(args.bag)  # fail early on a path that is no bag
    except (ValueError, BagError) as exc:
        print(f'replay: {exc}', file=sys.stderr)
        return 2
    rclpy.init(args=['replay'] + ros_args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    node = rclpy.create_node('replay')
    cache: dict[str, Any] = {}
    tty = sys.stderr.isatty()
    loop_stamps = LoopStamps() if args.loop and not args.keep_stamps else None

    def show(played: float, total: float, sent: int) -> None:
        line = progress_line(played, total, sent)
        print(('\r' + line) if tty else line, end='' if tty else '\n', file=sys.stderr,
              flush=True)

    try:
        while True:
            counts = replay(node, Path(args.bag), args.rate, args.topics, remaps,
                            args.wait_for_subscribers, stop, log=lambda s: print(s, flush=True),
                            publishers=cache, clock_hz=args.clock,
                            start_offset_s=args.start_offset, duration_s=args.duration,
                            progress=None if args.no_progress else show,
                            loop_stamps=loop_stamps)
            if tty and not args.no_progress:
                print(file=sys.stderr)
            print('replayed ' + ', '.join(f'{t}: {n}' for t, n in counts.items()), flush=True)
            if not args.loop or stop.is_set():
                break
            if loop_stamps is not None:
                loop_stamps.next_pass()
        # Give reliable subscribers a moment to receive the last messages before leaving.
        time.sleep(0.2)
    finally:
        leave(node)
    return 0


if __name__ == '__main__':
    sys.exit(main())
