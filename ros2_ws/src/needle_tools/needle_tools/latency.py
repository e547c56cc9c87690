#!/usr/bin/env python3
"""
Latency figures of a recorded run: frame stamp -> tip estimate, and -> a new decision.

Usage::

    python scripts/latency.py runs/<timestamp>/bag [--tip-topic /tracking/tip]
        [--command-topic /mpc/command]

Definitions (all times from the bag; the recorder stamps each message with its wall-clock
receive time, ``log_time``):

- frame -> tip = receive time of a ``tracking/tip`` - its header stamp (= the stamp of the
  ultrasound frame it was computed from, docs/CONTRACT.md);
- frame -> next decision = receive time of the first ``mpc/command`` received after that tip -
  the frame stamp: what a frame waits until a decision that can have used it (includes the
  wait for the nmpc timer, ``period_s``);
- decision age = receive time of an ``mpc/command`` - the frame stamp of the newest tip
  received before it (the freshest measurement the decision could have used);
- decision compute = the nmpc node's own wall-clock time of each decision (state prediction,
  problem build and solve), published on ``mpc/solve_time`` (absent from older bags).

Stamps in sim time (a ``--rate`` != 1 run, the bag has ``/clock``) are mapped to wall time
through the recorded ``/clock`` messages (sim value -> receive time, interpolated), so the
figures are wall-clock seconds; they are printed also in sim seconds (x the rate: how far the
scenario advanced meanwhile).  Each figure includes the hop to the recorder; the mapping
includes the hop of ``/clock`` to the recorder (about the same hop as to the us_sim node that
stamps the frames).
"""

from __future__ import annotations

import argparse
import bisect
import sys
from typing import Optional, Sequence

import numpy as np

from needle_tools.bag import BagError, BagReader
from needle_tools.rosargs import quiet_pipe


def percentiles(values_s: Sequence[float]) -> Optional[dict[str, float]]:
    """Return n, p50, p95 and max (s) of latencies, or None when empty."""
    if not len(values_s):
        return None
    a = np.asarray(values_s, dtype=float)
    return {'n': int(a.size), 'p50': float(np.percentile(a, 50)),
            'p95': float(np.percentile(a, 95)), 'max': float(a.max())}


def clock_map(reader: BagReader) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Recorded /clock as (sim ns, receive ns) sorted by sim time, or None if absent."""
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    if '/clock' not in reader.info.topics:
        return None
    sim, recv = [], []
    for m in reader.messages(['/clock']):
        c = deserialize_message(m.data, Clock).clock
        sim.append(c.sec * 1_000_000_000 + c.nanosec)
        recv.append(m.log_time_ns)
    if len(sim) < 2:
        return None
    order = np.argsort(sim, kind='stable')
    return np.asarray(sim, dtype=np.int64)[order], np.asarray(recv, dtype=np.int64)[order]


def bag_latencies(bag: str, tip_topic: str = '/tracking/tip',
                  command_topic: str = '/mpc/command') -> dict[str, object]:
    """
    Compute the latencies of a bag.

    Returns
    -------
    dict
        ``tip_s``, ``next_decision_s``, ``decision_age_s``, ``solve_s`` (lists of wall-clock
        seconds),
        ``rate`` (sim s per wall s, 1 without /clock), ``note`` (non-empty when the bag was
        truncated or the stamps could not be mapped).

    """
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64

    reader = BagReader(bag)
    solve_s = [float(deserialize_message(m.data, Float64).data)
               for m in reader.messages(['/mpc/solve_time'])] \
        if '/mpc/solve_time' in reader.info.topics else []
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
    # times relative to the first receive time (ns, exact integers) before going to float
    base = min(tips_recv + cmds_recv) if tips_recv or cmds_recv else 0
    recv = (np.asarray(tips_recv, dtype=np.int64) - base)[order].astype(float)
    stamp = (np.asarray(tips_stamp, dtype=np.int64) - base)[order].astype(float)
    rate = 1.0
    cm = clock_map(reader)
    if cm is not None and recv.size:
        sim, wall = cm
        s0 = int(sim[0])  # sim-time origin, for exact float math
        stamp = (np.asarray(tips_stamp, dtype=np.int64)[order] - s0).astype(float)
        sim, wall = sim - s0, wall - base
        rate = float((sim[-1] - sim[0]) / max(wall[-1] - wall[0], 1))
        sim, wall = sim.astype(float), wall.astype(float)
        inside = (stamp >= sim[0]) & (stamp <= sim[-1])
        if not inside.all():
            notes.append(f'{int((~inside).sum())} tips stamped outside the recorded /clock '
                         'span: left out')
        recv, stamp = recv[inside], np.interp(stamp[inside], sim, wall)
    tip_lat = list((recv - stamp) * 1e-9)
    if tip_lat and abs(float(np.median(tip_lat))) > 10.0:
        notes.append('tip stamps are neither wall-clock time nor mapped by a recorded /clock: '
                     'no latency figures')
        return {'tip_s': [], 'next_decision_s': [], 'decision_age_s': [], 'solve_s': solve_s,
                'rate': rate, 'note': '; '.join(notes)}
    cmds = np.sort(np.asarray(cmds_recv, dtype=np.int64) - base).astype(float)
    nxt = []
    for r, st in zip(recv, stamp):
        j = int(np.searchsorted(cmds, r, side='right'))
        if j < cmds.size:
            nxt.append((cmds[j] - st) * 1e-9)
    age = []
    for c in cmds:
        i = bisect.bisect_right(list(recv), c) - 1 if recv.size else -1
        if i >= 0:
            age.append((c - stamp[i]) * 1e-9)
    return {'tip_s': tip_lat, 'next_decision_s': nxt, 'decision_age_s': age,
            'solve_s': solve_s, 'rate': rate, 'note': '; '.join(notes)}


@quiet_pipe
def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description='Latency figures of a recorded run.')
    parser.add_argument('bag')
    parser.add_argument('--tip-topic', default='/tracking/tip')
    parser.add_argument('--command-topic', default='/mpc/command')
    parser.add_argument('--rates', action='store_true',
                        help='also print the delivered message rates (per sim second)')
    args = parser.parse_args(argv)
    try:
        res = bag_latencies(args.bag, args.tip_topic, args.command_topic)
    except BagError as exc:
        print(f'latency: {exc}', file=sys.stderr)
        return 2
    if res['note']:
        print(res['note'])
    rate = float(res['rate'])
    print(f'{args.bag}: sim/wall rate {rate:.2f}'
          + (' (stamps mapped to wall time through /clock)' if rate != 1.0 else ''))
    for label, key in (('frame stamp -> tip estimate', 'tip_s'),
                       ('frame stamp -> next decision', 'next_decision_s'),
                       ('decision age (newest tip)', 'decision_age_s')):
        p = percentiles(res[key])
        if p is None:
            print(f'{label}: no samples')
            continue
        line = (f"{label}: n {p['n']}, p50 {p['p50'] * 1e3:.1f} ms, "
                f"p95 {p['p95'] * 1e3:.1f} ms, max {p['max'] * 1e3:.1f} ms wall")
        if rate != 1.0:
            line += (f" (sim: p50 {p['p50'] * rate * 1e3:.1f} ms, "
                     f"p95 {p['p95'] * rate * 1e3:.1f} ms)")
        print(line)
    p = percentiles(res['solve_s'])
    if p is not None:  # the node's own clock: wall seconds at any rate
        print(f"decision compute (mpc/solve_time): n {p['n']}, p50 {p['p50'] * 1e3:.1f} ms, "
              f"p95 {p['p95'] * 1e3:.1f} ms, max {p['max'] * 1e3:.1f} ms wall")
    if args.rates:
        reader = BagReader(args.bag)
        cm = clock_map(reader)
        if cm is not None:
            span_s = (cm[0][-1] - cm[0][0]) * 1e-9
        else:  # real time: the receive-time span of the joint states
            t = [m.log_time_ns for m in reader.messages(['/robot/joint_states'])]
            span_s = (max(t) - min(t)) * 1e-9 if len(t) > 1 else None
        if span_s:
            print(f'delivered rates over {span_s:.1f} s of '
                  f"{'sim' if cm is not None else 'bag'} time (messages / s):")
            for topic in ('/us/image_raw', '/us/image', '/tracking/tip', '/robot/joint_states',
                          '/sim/tip_truth', '/sim/needle_shape', '/tracking/cutting_path',
                          '/model/prediction', '/mpc/command'):
                t = reader.info.topics.get(topic)
                if t is not None:
                    print(f'  {topic:24s} {t.count / span_s:7.1f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
