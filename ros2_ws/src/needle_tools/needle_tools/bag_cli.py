"""
``needle_bag``: the record, info, recover and bench verbs on rosbag2 MCAP bags.

    needle_bag record OUT_BAG_DIR [--stats FILE] [--topics T ...] [--exclude REGEX]
        [--compression zstd|lz4|none] [--max-bag-size BYTES] [--max-bag-duration S]
        [--contract] [--ready-file FILE] [--watch S] [--poll S] ...
    needle_bag info BAG
    needle_bag recover BAG OUT_BAG_DIR [--compression zstd|lz4|none]
    needle_bag bench [--frames N]
"""

import argparse
import datetime
import sys
from typing import Optional

from needle_tools.bag import (
    BagError,
    BagReader,
    chunk_compression,
    COMPRESSIONS,
    recover_bag,
    resolve_msg_class,
)
from needle_tools.recorder import bench_main, record_main
from needle_tools.rosargs import quiet_pipe, split_ros_args


def _stamp(ns: int) -> str:
    """UTC date and time of a log time in ns (a sim-time bag starts near 1970)."""
    t = datetime.datetime.fromtimestamp(ns * 1e-9, tz=datetime.timezone.utc)
    return t.strftime('%Y-%m-%d %H:%M:%S.%f')[:-3] + ' UTC'


def _size(n: float) -> str:
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if n < 1024 or unit == 'GiB':
            return f'{n:.0f} {unit}' if unit == 'B' else f'{n:.1f} {unit}'
        n /= 1024
    return f'{n:.1f} GiB'


def info_lines(reader: BagReader) -> list[str]:
    """
    What ``needle_bag info`` prints: files and sizes, storage, compression, times, topics.

    Like ``ros2 bag info``: one line per file (size), the storage id, the chunk compression
    (chunks per compression), start, end and duration, then per topic its type, count and
    mean rate over the bag's duration.
    """
    info = reader.info
    lines = [info.note] if info.note else []
    sizes = [f.stat().st_size for f in info.files]
    span = (info.end_ns - info.start_ns) * 1e-9
    comp = chunk_compression(info.files)
    lines.append(f'Files:             {len(info.files)}, {_size(sum(sizes))} in all')
    lines += [f'                   {f.name}  {_size(n)}' for f, n in zip(info.files, sizes)]
    lines.append(f'Storage id:        {info.storage_id}')
    lines.append('Compression:       ' + (', '.join(f'{k} ({n} chunks)' for k, n in
                                                  sorted(comp.items())) or 'no chunks'))
    lines.append(f'Duration:          {span:.3f} s')
    if info.message_count:
        lines.append(f'Start:             {_stamp(info.start_ns)} ({info.start_ns} ns)')
        lines.append(f'End:               {_stamp(info.end_ns)} ({info.end_ns} ns)')
    lines.append(f'Messages:          {info.message_count}')
    lines.append(f'Topics:            {len(info.topics)}')
    for topic, t in sorted(info.topics.items()):
        known = '' if resolve_msg_class(t.msgtype) else '  (type unknown here)'
        rate = f'{t.count / span:9.2f} Hz' if span > 0 else '        - Hz'
        lines.append(f'  {topic:32s} {t.msgtype:36s} {t.count:7d} {rate}{known}')
    return lines


def info_main(args: argparse.Namespace) -> int:
    try:
        reader = BagReader(args.bag)
    except BagError as exc:
        print(exc, file=sys.stderr)
        return 2
    for line in info_lines(reader):
        print(line)
    return 0


def recover_main(args: argparse.Namespace) -> int:
    try:
        info = recover_bag(args.bag, args.out, compression=args.compression)
    except BagError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(info.note or 'bag was complete')
    print(f'wrote {info.message_count} messages to {args.out}')
    return 0


@quiet_pipe
def main(argv: Optional[list[str]] = None) -> int:
    argv, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(description='Record, inspect and recover rosbag2 MCAP bags.')
    sub = parser.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('record', help='record topics to a rosbag2 MCAP bag')
    rec.add_argument('bag', help='bag directory to create')
    rec.add_argument('--topics', nargs='*', help='only these topics (default: all)')
    rec.add_argument('--exclude', help='regular expression of topics not to record')
    rec.add_argument('--compression', choices=COMPRESSIONS, default='zstd',
                     help='MCAP chunk compression (default zstd, level 1)')
    rec.add_argument('--max-bag-size', type=int, default=0, metavar='BYTES',
                     help='split: start a new file once the current one holds BYTES (0: never)')
    rec.add_argument('--max-bag-duration', type=float, default=0.0, metavar='S',
                     help='split: start a new file every S seconds of recording (0: never)')
    rec.add_argument('--stats', help='JSON statistics file (default: <bag>_recorder.json)')
    rec.add_argument('--poll', type=float, default=0.5,
                     help='period of the full re-check of the publishers of every topic, s')
    rec.add_argument('--watch', type=float, default=0.02,
                     help='graph watch period: topic names and types compared with the last '
                     'look, new topics subscribed at once, s')
    rec.add_argument('--chunk-interval', type=float, default=1.0,
                     help='close and flush the MCAP chunk at least this often, s')
    rec.add_argument('--max-queue', type=int, default=2000, help='writer queue length')
    rec.add_argument('--name', default='recorder', help='node name')
    rec.add_argument('--contract', action='store_true',
                     help='subscribe the docs/CONTRACT.md topics at start (known types, QoS)')
    rec.add_argument('--dedupe-raw', metavar='RAW:NORMALISED',
                     help='record a frame of RAW only where it differs from the NORMALISED '
                     'frame of the same stamp, e.g. /us/image_raw:/us/image')
    rec.add_argument('--namespace', default='',
                     help="with --contract: the namespace of the graph's topics")
    rec.add_argument('--ready-file',
                     help='with --contract: JSON file of the publishers matched per contract '
                     'topic, rewritten when they change (the launcher waits on it)')
    inf = sub.add_parser('info', help='print what a bag holds (recovering a truncated bag)')
    inf.add_argument('bag')
    rcv = sub.add_parser('recover', help='rewrite a truncated bag into a complete one')
    rcv.add_argument('bag')
    rcv.add_argument('out')
    rcv.add_argument('--compression', choices=COMPRESSIONS, default='zstd',
                     help='chunk compression of the rewritten bag')
    bench = sub.add_parser('bench', help='writer throughput vs plain file write')
    bench.add_argument('--frames', type=int, default=1000)
    args = parser.parse_args(argv)
    args.ros_args = ['bagtools'] + ros_args
    cmds = {'record': record_main, 'info': info_main, 'recover': recover_main,
            'bench': bench_main}
    return cmds[args.cmd](args)


if __name__ == '__main__':
    sys.exit(main())
