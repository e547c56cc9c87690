#!/usr/bin/env python3
"""
Inspect the live graph without the ros2 CLI: ``echo``, ``list`` and ``hz``.

Usage::

    python scripts/echo.py echo TOPIC [--once | --count N] [--timeout S] [--truncate N]
    python scripts/echo.py list [-t]
    python scripts/echo.py hz TOPIC [--window N] [--count N]

``echo /diagnostics`` prints each node's status as a block (level, node, message, then its
key/value pairs; ``--node NAME`` keeps one node, ``--raw`` prints the fields instead).
The message type is discovered from the graph (waiting up to ``--timeout`` for the topic to
appear); the subscription QoS adapts to the publishers (best effort unless all are reliable,
transient local if all are), so latched topics print their last value.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Optional

from needle_tools.bag import resolve_msg_class
from needle_tools.rosargs import quiet_pipe, split_ros_args, verb_node


def _is_msg(value: Any) -> bool:
    return hasattr(value, 'get_fields_and_field_types')


def _scalar(value: Any) -> str:
    if isinstance(value, str):
        needs_quotes = (value == '' or value != value.strip() or ':' in value
                        or value[0] in '[{\'"#&*!|>%@`-')
        return repr(value) if needs_quotes else value
    if hasattr(value, 'item') and not isinstance(value, (bool, int, float)):
        value = value.item()  # numpy scalar
    if isinstance(value, bool):
        return str(value).lower()
    return repr(value)


def format_sequence(values: Any, truncate: int) -> str:
    """Format a primitive sequence inline, shortened like ``[1, 2, 3, '...']``."""
    items = list(values[:truncate]) if truncate >= 0 else list(values)
    text = [_scalar(v) for v in items]
    if truncate >= 0 and len(values) > truncate:
        text.append("'...'")
    return '[' + ', '.join(text) + ']'


def format_message(msg: Any, truncate: int = 16, indent: int = 0) -> list[str]:
    """
    Format a message field by field, like ``ros2 topic echo``.

    Parameters
    ----------
    msg : rosidl message
        Any rclpy message instance.
    truncate : int
        Sequences longer than this are shortened (negative: never); strings longer than
        ``max(truncate, 128)`` characters too.
    indent : int
        Indentation (spaces) of the first level.

    Returns
    -------
    list of str
        The output lines.

    """
    pad = ' ' * indent
    lines: list[str] = []
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if _is_msg(value):
            lines.append(f'{pad}{name}:')
            lines.extend(format_message(value, truncate, indent + 2))
        elif isinstance(value, str):
            limit = max(truncate, 128)
            shown = value if truncate < 0 or len(value) <= limit else value[:limit] + '...'
            lines.append(f'{pad}{name}: {_scalar(shown)}')
        elif hasattr(value, '__len__') and not isinstance(value, bytes):
            seq = value
            if len(seq) and _is_msg(seq[0]):
                lines.append(f'{pad}{name}:')
                shown = seq if truncate < 0 else seq[:truncate]
                for item in shown:
                    sub = format_message(item, truncate, indent + 2)
                    if sub:
                        sub[0] = f'{pad}- ' + sub[0][indent + 2:]
                    lines.extend(sub or [f'{pad}- {{}}'])
                if truncate >= 0 and len(seq) > truncate:
                    lines.append(f"{pad}- '...'")
            else:
                lines.append(f'{pad}{name}: {format_sequence(seq, truncate)}')
        else:
            lines.append(f'{pad}{name}: {_scalar(value)}')
    return lines


DIAGNOSTIC_LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}


def format_diagnostics(msg: Any, node: str = '') -> list[str]:
    """
    A ``diagnostic_msgs/DiagnosticArray`` as one readable block per status.

    ``[LEVEL] name: message`` then ``key: value`` lines indented; ``node`` keeps only the
    statuses whose name ends with it (``robot_driver`` or ``/robot_driver``).
    """
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    lines = []
    want = node.strip('/')
    for status in msg.status:
        if want and status.name.strip('/').split('/')[-1] != want:
            continue
        level = status.level[0] if isinstance(status.level, (bytes, bytearray)) else \
            int(status.level)
        lines.append(f'[{DIAGNOSTIC_LEVELS.get(level, level)}] {status.name}: {status.message}'
                     f'  (t {stamp:.3f} s)')
        width = max((len(kv.key) for kv in status.values), default=0)
        lines += [f'    {kv.key.ljust(width)}  {kv.value}' for kv in status.values]
    return lines


def _abs(topic: str) -> str:
    return topic if topic.startswith('/') else '/' + topic


class _Session:
    """rclpy init with a stop event set by SIGINT/SIGTERM (exit 0 without a traceback)."""

    def __init__(self, ros_args: list[str]) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        self.rclpy = rclpy
        rclpy.init(args=['echo'] + ros_args, signal_handler_options=SignalHandlerOptions.NO)
        self.stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
        self.node = verb_node(f'echo_{os.getpid()}')

    def spin_until(self, cond: Callable[[], bool], timeout: float = math.inf) -> bool:
        deadline = time.monotonic() + timeout
        while not self.stop.is_set() and time.monotonic() < deadline:
            if cond():
                return True
            self.rclpy.spin_once(self.node, timeout_sec=0.05)
        return cond()

    def wait_topic(self, topic: str, timeout: float, type_name: Optional[str]) -> Optional[str]:
        """Wait for ``topic`` to have a publisher; return its type (or None on timeout)."""
        found: dict[str, str] = {}

        def present() -> bool:
            if self.node.get_publishers_info_by_topic(topic):
                for name, types in self.node.get_topic_names_and_types():
                    if name == topic and types:
                        found['type'] = types[0]
                        return True
            return False

        if self.spin_until(present, timeout):
            return type_name or found['type']
        return type_name if type_name else None

    def close(self) -> None:
        from needle_common.leave import leave

        leave(self.node)


def cmd_echo(s: _Session, args: argparse.Namespace) -> int:
    topic = _abs(args.topic)
    type_name = s.wait_topic(topic, args.timeout, args.type)
    if type_name is None:
        print(f'echo: topic {topic} did not appear within {args.timeout} s', file=sys.stderr)
        return 1
    cls = resolve_msg_class(type_name)
    if cls is None:
        print(f'echo: type {type_name} of {topic} unknown (module not importable)',
              file=sys.stderr)
        return 1
    limit = 1 if args.once else args.count
    received = [0]
    diagnostics = type_name.endswith('DiagnosticArray') and not args.raw

    def on_msg(msg: Any) -> None:
        if limit and received[0] >= limit:
            return
        if diagnostics:
            text = format_diagnostics(msg, args.node)
            if not text:
                return  # another node's status
        else:
            text = format_message(msg, args.truncate)
        received[0] += 1
        print('\n'.join(text) + '\n---', flush=True)

    from needle_tools.recorder import adaptive_qos

    qos = adaptive_qos(s.node.get_publishers_info_by_topic(topic), depth=10)
    s.node.create_subscription(cls, topic, on_msg, qos)
    s.spin_until(lambda: bool(limit) and received[0] >= limit)
    return 0


def cmd_list(s: _Session, args: argparse.Namespace) -> int:
    if getattr(s, 'discovered', False):
        # the discovery daemon: its graph is complete once steady
        if args.wait_for:
            topic = _abs(args.wait_for)
            s.spin_until(lambda: any(n == topic for n, _ in
                                     s.node.get_topic_names_and_types()), args.spin_time)
        s.wait_quiet(1.0, args.spin_time)
    elif args.wait_for:
        topic = _abs(args.wait_for)
        s.spin_until(lambda: any(n == topic for n, _ in s.node.get_topic_names_and_types()),
                     args.spin_time)
    else:
        s.spin_until(lambda: False, args.spin_time)
    for name, types in sorted(s.node.get_topic_names_and_types()):
        print(f'{name} [{", ".join(types)}]' if args.show_types else name)
    return 0


def hz_stats(arrivals: list[float]) -> Optional[tuple[float, float, float, float]]:
    """Return ``(rate_hz, min_s, max_s, std_s)`` of the periods between arrival times (s)."""
    if len(arrivals) < 2:
        return None
    periods = [b - a for a, b in zip(arrivals[:-1], arrivals[1:])]
    mean = sum(periods) / len(periods)
    std = math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
    return (1.0 / mean if mean > 0 else math.inf), min(periods), max(periods), std


def cmd_hz(s: _Session, args: argparse.Namespace) -> int:
    topic = _abs(args.topic)
    type_name = s.wait_topic(topic, args.timeout, args.type)
    cls = resolve_msg_class(type_name) if type_name else None
    if cls is None:
        what = f'type {type_name} unknown' if type_name else f'did not appear in {args.timeout} s'
        print(f'hz: topic {topic}: {what}', file=sys.stderr)
        return 1
    arrivals: list[float] = []

    def on_msg(_data: bytes) -> None:
        arrivals.append(time.monotonic())
        del arrivals[:-(args.window + 1)]

    from needle_tools.recorder import adaptive_qos

    qos = adaptive_qos(s.node.get_publishers_info_by_topic(topic), depth=100)
    s.node.create_subscription(cls, topic, on_msg, qos, raw=True)
    reports = 0
    next_report = time.monotonic() + 1.0
    while not s.stop.is_set() and (not args.count or reports < args.count):
        s.spin_until(lambda due=next_report: time.monotonic() >= due)
        next_report += 1.0
        stats = hz_stats(arrivals)
        if stats is None:
            print('no new messages', flush=True)
        else:
            rate, lo, hi, std = stats
            print(f'average rate: {rate:.3f}\n\tmin: {lo:.3f}s max: {hi:.3f}s '
                  f'std dev: {std:.5f}s window: {len(arrivals)}', flush=True)
        reports += 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='needle_echo',
                                     description='echo / list / hz of the live graph')
    parser.add_argument('--no-daemon', action='store_true',
                        help='list: a participant of its own instead of asking the discovery '
                        'daemon (needle_tools.daemon)')
    sub = parser.add_subparsers(dest='cmd', required=True)
    e = sub.add_parser('echo', help='print messages field by field')
    e.add_argument('topic')
    e.add_argument('--type', help='message type if the topic is not yet published')
    e.add_argument('--once', action='store_true', help='print one message and exit')
    e.add_argument('--count', type=int, default=0, help='exit after N messages')
    e.add_argument('--timeout', type=float, default=10.0, help='wait for the topic, s')
    e.add_argument('--truncate', type=int, default=16,
                   help='shorten sequences/strings longer than this (-1: never)')
    e.add_argument('--node', default='', help="/diagnostics: only this node's status")
    e.add_argument('--raw', action='store_true',
                   help='/diagnostics: field by field, not the readable block')
    ls = sub.add_parser('list', help='topics of the graph')
    ls.add_argument('-t', '--show-types', action='store_true', help='with their types')
    ls.add_argument('--spin-time', type=float, default=1.5, help='discovery time, s')
    ls.add_argument('--wait-for', metavar='TOPIC',
                    help='list as soon as TOPIC is seen (at most --spin-time)')
    h = sub.add_parser('hz', help='message rate of a topic')
    h.add_argument('topic')
    h.add_argument('--type', help='message type if the topic is not yet published')
    h.add_argument('--window', type=int, default=100, help='periods in the statistics window')
    h.add_argument('--count', type=int, default=0, help='exit after N reports (1 per second)')
    h.add_argument('--timeout', type=float, default=10.0, help='wait for the topic, s')
    return parser


def dispatch(session: Any, args: argparse.Namespace) -> int:
    return {'echo': cmd_echo, 'list': cmd_list, 'hz': cmd_hz}[args.cmd](session, args)


def run_in(session: Any, argv: list[str]) -> int:
    """Run a command line on ``session`` (the discovery daemon's)."""
    return dispatch(session, build_parser().parse_args(argv))


@quiet_pipe
def main(argv: Optional[list[str]] = None) -> int:
    argv, ros_args = split_ros_args(argv, 'echo')
    args = build_parser().parse_args(argv)
    if args.cmd == 'list' and not args.no_daemon and not ros_args:
        from needle_tools import daemon

        code = daemon.relay('echo', argv)
        if code is not None:
            return code
    session = _Session(ros_args)
    try:
        return dispatch(session, args)
    finally:
        session.close()


if __name__ == '__main__':
    sys.exit(main())
