#!/usr/bin/env python3
"""
Publish a bag's messages with their original timing (or a rate factor).

Usage::

    python scripts/replay.py BAG [--rate 2.0] [--topics /us/image ...]
        [--remap /us/image:=/us/image_raw ...] [--wait-for-subscribers 5] [--loop]

Works on the project's bags and on any rosbag2 MCAP bag written by rosbags; a truncated bag is
recovered up to its last complete chunk (and the tool says so); topics of a type that is not
importable here are skipped with a message naming the type.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import signal
import sys
import threading
import time
from typing import Any, Optional, Sequence

from needle_bringup.rosargs import split_ros_args
from needle_common.bag import BagError, BagReader, resolve_msg_class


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


def replay(node: Any, bag: Path, rate: float = 1.0, topics: Optional[Sequence[str]] = None,
           remaps: Optional[dict[str, str]] = None, wait_for_subscribers_s: float = 0.0,
           stop: Optional[threading.Event] = None, log: Any = print,
           publishers: Optional[dict[str, Any]] = None) -> dict[str, int]:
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
        Before starting, wait up to this long until every publisher has a matched subscriber.
    stop : threading.Event, optional
        Set it to end the replay early.
    log : callable
        Receives the human-readable notes (truncation, unknown types).
    publishers : dict, optional
        Cache of publishers by published topic, reused across calls (``--loop``).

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
    counts = {remaps.get(t, t): 0 for t in pubs}
    if not pubs:
        log('nothing to replay')
        return counts
    deadline = time.monotonic() + wait_for_subscribers_s
    while wait_for_subscribers_s > 0 and time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in pubs.values()):
            break
        if stop is not None and stop.is_set():
            return counts
        time.sleep(0.02)
    t0_wall: Optional[float] = None
    t0_bag = 0
    for msg in reader.messages(list(pubs)):
        if stop is not None and stop.is_set():
            break
        if t0_wall is None:
            t0_wall, t0_bag = time.monotonic(), msg.log_time_ns
        due = t0_wall + (msg.log_time_ns - t0_bag) * 1e-9 / rate
        delay = due - time.monotonic()
        if delay > 0:
            if stop is not None:
                if stop.wait(delay):
                    break
            else:
                time.sleep(delay)
        pubs[msg.topic].publish(msg.data)
        counts[remaps.get(msg.topic, msg.topic)] += 1
    return counts


def main(argv: Optional[list[str]] = None) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    argv, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(description='Publish a bag with its original timing.')
    parser.add_argument('bag', help='bag directory or .mcap file')
    parser.add_argument('--rate', type=float, default=1.0, help='time scale (2 = twice as fast)')
    parser.add_argument('--topics', nargs='*', help='only these topics (as recorded)')
    parser.add_argument('--remap', nargs='*', default=[], help='from:=to topic remaps')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                        help='wait up to S seconds for every topic to have a subscriber')
    parser.add_argument('--loop', action='store_true', help='play again and again')
    args = parser.parse_args(argv)
    try:
        remaps = parse_remaps(args.remap)
        if not args.rate > 0:
            raise ValueError(f'--rate must be > 0, got {args.rate}')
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
    try:
        while True:
            counts = replay(node, Path(args.bag), args.rate, args.topics, remaps,
                            args.wait_for_subscribers, stop, log=lambda s: print(s, flush=True),
                            publishers=cache)
            print('replayed ' + ', '.join(f'{t}: {n}' for t, n in counts.items()), flush=True)
            if not args.loop or stop.is_set():
                break
        # Give reliable subscribers a moment to receive the last messages before leaving.
        time.sleep(0.2)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
