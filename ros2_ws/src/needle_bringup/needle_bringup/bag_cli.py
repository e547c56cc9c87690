"""
``needle_bag``: the record, info, recover and bench verbs on rosbag2 MCAP bags.

    needle_bag record OUT_BAG_DIR [--stats FILE] [--exclude REGEX] [--contract]
        [--ready-file FILE] [--watch S] [--poll S] ...
    needle_bag info BAG
    needle_bag recover BAG OUT_BAG_DIR
    needle_bag bench [--frames N]
"""

import argparse
import sys
from typing import Optional

from needle_bringup.recorder import bench_main, record_main
from needle_bringup.rosargs import split_ros_args
from needle_common.bag import BagError, BagReader, recover_bag, resolve_msg_class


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


def main(argv: Optional[list[str]] = None) -> int:
    argv, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(description='Record, inspect and recover rosbag2 MCAP bags.')
    sub = parser.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('record', help='record topics to a rosbag2 MCAP bag')
    rec.add_argument('bag', help='bag directory to create')
    rec.add_argument('--topics', nargs='*', help='only these topics (default: all)')
    rec.add_argument('--exclude', help='regular expression of topics not to record')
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
    rec.add_argument('--ready-file',
                     help='with --contract: JSON file of the publishers matched per contract '
                     'topic, rewritten when they change (the launcher waits on it)')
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
