#!/usr/bin/env python3
"""
Latency figures of a recorded run: frame stamp -> tip estimate, and -> a new decision.

Usage::

    python scripts/latency.py runs/<timestamp>/bag [--tip-topic /tracking/tip]
        [--command-topic /mpc/command]

Definitions (all times from the bag; the recorder stamps each message when it receives it):

- tip latency = receive time of a ``tracking/tip`` message - its header stamp (= the stamp of
  the ultrasound frame it was computed from, per docs/CONTRACT.md);
- decision latency = receive time of an ``mpc/command`` message - the frame stamp of the newest
  tip estimate received before it.

Both include the hop to the recorder.  They are meaningful only for runs at ``--rate 1``
(stamps in wall-clock time); with sim time the script says so instead of printing numbers.
"""

from __future__ import annotations

import argparse
import bisect
import os
import sys
from typing import Optional, Sequence

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bagtools import BagError, BagReader  # noqa: E402


def percentiles(values_s: Sequence[float]) -> Optional[dict[str, float]]:
    """Return n, p50, p95 and max (s) of latencies, or None when empty."""
    if not len(values_s):
        return None
    a = np.asarray(values_s, dtype=float)
    return {'n': int(a.size), 'p50': float(np.percentile(a, 50)),
            'p95': float(np.percentile(a, 95)), 'max': float(a.max())}


def bag_latencies(bag: str, tip_topic: str = '/tracking/tip',
                  command_topic: str = '/mpc/command') -> tuple[list[float], list[float], str]:
    """
    Compute the latencies of a bag.

    Returns
    -------
    tuple
        ``(tip_latencies_s, decision_latencies_s, note)``; note is non-empty when the bag was
        truncated or the stamps are not wall-clock time.

    """
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message

    reader = BagReader(bag)
    notes = [reader.info.note] if reader.info.note else []
    tips_recv: list[int] = []
    tips_stamp: list[int] = []
    cmds_recv: list[int] = []
    for m in reader.messages([tip_topic, command_topic]):
        if m.topic == tip_topic:
            msg = deserialize_message(m.data, PointStamped)
            tips_recv.append(m.log_time_ns)
            tips_stamp.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        else:
            cmds_recv.append(m.log_time_ns)
    order = np.argsort(tips_recv, kind='stable')
    tips_recv = [tips_recv[i] for i in order]
    tips_stamp = [tips_stamp[i] for i in order]
    tip_lat = [(r - s) * 1e-9 for r, s in zip(tips_recv, tips_stamp)]
    if tip_lat and abs(float(np.median(tip_lat))) > 10.0:
        notes.append('tip stamps are not wall-clock time (sim time?): run with --rate 1 '
                     'to measure latency')
        return [], [], '; '.join(notes)
    dec_lat = []
    for c in cmds_recv:
        i = bisect.bisect_right(tips_recv, c) - 1
        if i >= 0:
            dec_lat.append((c - tips_stamp[i]) * 1e-9)
    return tip_lat, dec_lat, '; '.join(notes)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description='Latency figures of a recorded run.')
    parser.add_argument('bag')
    parser.add_argument('--tip-topic', default='/tracking/tip')
    parser.add_argument('--command-topic', default='/mpc/command')
    args = parser.parse_args(argv)
    try:
        tip, dec, note = bag_latencies(args.bag, args.tip_topic, args.command_topic)
    except BagError as exc:
        print(f'latency: {exc}', file=sys.stderr)
        return 2
    if note:
        print(note)
    for label, values in (('frame stamp -> tip estimate', tip),
                          ('frame stamp -> new decision', dec)):
        p = percentiles(values)
        if p is None:
            print(f'{label}: no samples')
        else:
            print(f"{label}: n {p['n']}, p50 {p['p50'] * 1e3:.1f} ms, "
                  f"p95 {p['p95'] * 1e3:.1f} ms, max {p['max'] * 1e3:.1f} ms")
    return 0


if __name__ == '__main__':
    sys.exit(main())
