#!/usr/bin/env python3
"""
The ``ros2`` verbs a user reaches for first, against the live graph: pub, param, node, topic, bw.

Usage::

    python scripts/ros.py pub TOPIC TYPE [VALUE] [--file F.yaml] [--rate HZ | --times N]
        [--wait-subscribers N] [--best-effort] [--transient-local]
    python scripts/ros.py param list NODE | get NODE NAME | set NODE NAME VALUE
        | describe NODE NAME | dump NODE
    python scripts/ros.py node list
    python scripts/ros.py topic info TOPIC [-v]
    python scripts/ros.py bw TOPIC [--window N] [--count N]

VALUE is YAML (``'{data: false}'``, ``'data: false'``, ``false`` for a one-field message), as
``ros2 topic pub`` takes it.  ``pub`` publishes once by default (waiting until a subscriber
has matched and, for a reliable publisher, until it has acknowledged), or at ``--rate`` until
Ctrl-C or ``--times``.  ``param`` uses the node's rcl_interfaces services (list_parameters,
get_parameters, set_parameters, describe_parameters); a refused ``set`` prints the node's
reason and exits 1.  Every verb ends quietly on Ctrl-C or a closed pipe.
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

import yaml

from needle_tools.bag import resolve_msg_class
from needle_tools.rosargs import quiet_pipe, split_ros_args

# ----------------------------------------------------------------------------------------------
# Messages from YAML values (ROS-free but for the message classes)
# ----------------------------------------------------------------------------------------------


def fill_message(msg: Any, value: Any, path: str = '') -> Any:
    """
    Set the fields of ``msg`` from ``value`` (a mapping, or a scalar for one-field messages).

    Nested messages take mappings, sequences of messages lists of mappings.  Raises
    ValueError naming the field that does not exist or does not take the value.
    """
    fields = msg.get_fields_and_field_types()
    if not isinstance(value, dict):
        if len(fields) != 1:
            raise ValueError(f'{path or type(msg).__name__}: expected a mapping of '
                             f'{", ".join(fields)}, got {value!r}')
        value = {next(iter(fields)): value}
    for name, v in value.items():
        where = f'{path}.{name}' if path else str(name)
        if name not in fields:
            raise ValueError(f'{where}: no such field (fields: {", ".join(fields)})')
        current = getattr(msg, name)
        if hasattr(current, 'get_fields_and_field_types'):
            fill_message(current, v, where)
            continue
        ftype = fields[name]
        if ftype.startswith('sequence<') and isinstance(v, list) and '/' in ftype:
            cls = resolve_msg_class(ftype[len('sequence<'):-1].split(',')[0])
            v = [fill_message(cls(), item, f'{where}[{k}]') for k, item in enumerate(v)]
        elif ftype in ('double', 'float') and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        elif ftype.startswith(('sequence<double', 'sequence<float')) and isinstance(v, list):
            v = [float(x) for x in v]
        try:
            setattr(msg, name, v)
        except (AssertionError, TypeError, ValueError) as exc:
            raise ValueError(f'{where}: cannot take {v!r} ({ftype}): {exc}') from None
    return msg


def parse_value(text: Optional[str], file: Optional[str]) -> Any:
    """The YAML value of ``pub``: inline text or a file (an empty mapping when neither)."""
    if file:
        with open(file) as f:
            return yaml.safe_load(f) or {}
    if text is None:
        return {}
    return yaml.safe_load(text)


# ----------------------------------------------------------------------------------------------
# Parameters: values, types, descriptors as text
# ----------------------------------------------------------------------------------------------

_TYPES = {0: 'not set', 1: 'bool', 2: 'integer', 3: 'double', 4: 'string', 5: 'byte array',
          6: 'bool array', 7: 'integer array', 8: 'double array', 9: 'string array'}


def value_of(pv: Any) -> Any:
    """The Python value of an rcl_interfaces ParameterValue."""
    from rclpy.parameter import parameter_value_to_python

    v = parameter_value_to_python(pv)
    return list(v) if hasattr(v, '__len__') and not isinstance(v, (str, bytes)) else v


def describe_text(d: Any) -> list[str]:
    """``ros2 param describe``'s lines for one ParameterDescriptor."""
    lines = [f'Parameter name: {d.name}', f'  Type: {_TYPES.get(d.type, d.type)}']
    if d.description:
        lines.append(f'  Description: {d.description}')
    lines.append('  Constraints:')
    if d.read_only:
        lines.append('    Read only: true')
    for r in d.floating_point_range:
        lines += [f'    Min value: {r.from_value:g}', f'    Max value: {r.to_value:g}']
    for r in d.integer_range:
        lines += [f'    Min value: {r.from_value}', f'    Max value: {r.to_value}',
                  f'    Step: {r.step}']
    if d.additional_constraints:
        lines.append(f'    {d.additional_constraints}')
    return lines


def coerce(value: Any, ptype: int) -> Any:
    """A YAML value for a parameter of type ``ptype``: an int for a double becomes a float."""
    if ptype == 3 and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if ptype == 8 and isinstance(value, list):
        return [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                for v in value]
    return value


# ----------------------------------------------------------------------------------------------
# The live session
# ----------------------------------------------------------------------------------------------


class _Session:
    """rclpy init with a stop event set by SIGINT/SIGTERM; one node for the verbs."""

    def __init__(self, ros_args: list[str]) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        self.rclpy = rclpy
        rclpy.init(args=['ros'] + ros_args, signal_handler_options=SignalHandlerOptions.NO)
        self.stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
        self.node = rclpy.create_node(f'ros_cli_{os.getpid()}')

    def spin_until(self, cond: Callable[[], bool], timeout: float = math.inf) -> bool:
        deadline = time.monotonic() + timeout
        while not self.stop.is_set() and time.monotonic() < deadline:
            if cond():
                return True
            self.rclpy.spin_once(self.node, timeout_sec=0.02)
        return cond()

    def wait_future(self, future: Any, timeout: float) -> Any:
        if not self.spin_until(future.done, timeout):
            raise TimeoutError('no answer')
        return future.result()

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def _abs(name: str) -> str:
    return name if name.startswith('/') else '/' + name


def cmd_pub(s: _Session, args: argparse.Namespace) -> int:
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    cls = resolve_msg_class(args.type)
    if cls is None:
        print(f'pub: type {args.type} unknown (not importable here)', file=sys.stderr)
        return 2
    try:
        msg = fill_message(cls(), parse_value(args.value, args.file))
    except (ValueError, yaml.YAMLError, OSError) as exc:
        print(f'pub: {exc}', file=sys.stderr)
        return 2
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=10,
        reliability=ReliabilityPolicy.BEST_EFFORT if args.best_effort
        else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if args.transient_local
        else DurabilityPolicy.VOLATILE)
    pub = s.node.create_publisher(cls, args.topic, qos)
    if args.wait_subscribers > 0 and not s.spin_until(
            lambda: pub.get_subscription_count() >= args.wait_subscribers, args.timeout):
        print(f'pub: {pub.get_subscription_count()} of {args.wait_subscribers} subscribers of '
              f'{pub.topic_name} matched within {args.timeout:g} s; not published',
              file=sys.stderr)
        return 1
    times = args.times if args.times else (0 if args.rate else 1)
    period = 1.0 / args.rate if args.rate else 0.0
    sent = 0
    due = time.monotonic()
    while not s.stop.is_set() and (not times or sent < times):
        pub.publish(msg)
        sent += 1
        print(f'publishing #{sent}: {type(msg).__name__}({msg_summary(msg)})', flush=True)
        if times and sent >= times:
            break
        due += period
        s.spin_until(lambda d=due: time.monotonic() >= d)
    if not args.best_effort:
        pub.wait_for_all_acked(Duration(seconds=args.timeout))
    return 0


def msg_summary(msg: Any) -> str:
    return ', '.join(f'{k}={getattr(msg, k)!r}' for k in msg.get_fields_and_field_types())[:200]


def _param_client(s: _Session, node_name: str, timeout: float) -> Any:
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(s.node, _abs(node_name))
    if not s.spin_until(client.services_are_ready, timeout):
        raise TimeoutError(f'node {_abs(node_name)} not found (its parameter services did not '
                           f'appear within {timeout:g} s)')
    return client


def cmd_param(s: _Session, args: argparse.Namespace) -> int:
    from rclpy.parameter import Parameter

    try:
        client = _param_client(s, args.node, args.timeout)
        if args.action == 'list':
            names = s.wait_future(client.list_parameters(), args.timeout).result.names
            for name in sorted(names):
                print(f'  {name}')
            return 0
        if args.action == 'dump':
            names = sorted(s.wait_future(client.list_parameters(), args.timeout).result.names)
            values = s.wait_future(client.get_parameters(names), args.timeout).values
            dump = {_abs(args.node): {'ros__parameters': {
                n: value_of(v) for n, v in zip(names, values)}}}
            print(yaml.safe_dump(dump, sort_keys=False), end='')
            return 0
        descs = s.wait_future(client.describe_parameters([args.name]), args.timeout)
        desc = descs.descriptors[0] if descs.descriptors else None
        if desc is None or desc.type == 0:
            print(f'param: node {_abs(args.node)} has no parameter {args.name}',
                  file=sys.stderr)
            return 1
        if args.action == 'describe':
            print('\n'.join(describe_text(desc)))
            return 0
        if args.action == 'get':
            value = s.wait_future(client.get_parameters([args.name]), args.timeout).values[0]
            print(f'{_TYPES.get(value.type, value.type)} value is: {value_of(value)!r}')
            return 0
        value = coerce(yaml.safe_load(args.value), desc.type)
        result = s.wait_future(client.set_parameters([Parameter(args.name, value=value)]),
                               args.timeout).results[0]
    except TimeoutError as exc:
        print(f'param: {exc}', file=sys.stderr)
        return 1
    except (yaml.YAMLError, TypeError) as exc:
        print(f'param: value {args.value!r}: {exc}', file=sys.stderr)
        return 2
    if result.successful:
        print('Set parameter successful')
        return 0
    print(f'Setting parameter failed: {result.reason}', file=sys.stderr)
    return 1


def cmd_node(s: _Session, args: argparse.Namespace) -> int:
    def names() -> list[str]:
        return sorted(f'{ns.rstrip("/")}/{n}' for n, ns in
                      s.node.get_node_names_and_namespaces() if n != s.node.get_name())

    # discovery: until the list has not changed for ``--quiet`` s (at most ``--spin-time``)
    seen = {'names': names(), 'since': time.monotonic()}

    def settled() -> bool:
        now = names()
        if now != seen['names']:
            seen.update(names=now, since=time.monotonic())
        return bool(now) and time.monotonic() - seen['since'] >= args.quiet

    s.spin_until(settled, args.spin_time)
    for name in seen['names']:
        print(name)
    return 0


def _qos_text(q: Any) -> list[str]:
    def policy(v: Any) -> str:
        return getattr(v, 'name', str(v))

    return ['  QoS profile:', f'    Reliability: {policy(q.reliability)}',
            f'    History (Depth): {policy(q.history)} ({q.depth})',
            f'    Durability: {policy(q.durability)}',
            f'    Lifespan: {q.lifespan.nanoseconds} ns',
            f'    Deadline: {q.deadline.nanoseconds} ns',
            f'    Liveliness: {policy(q.liveliness)}']


def topic_info_lines(node: Any, topic: str, verbose: bool) -> list[str]:
    """``ros2 topic info [-v]``: type, publisher and subscription counts (and each endpoint)."""
    types = dict(node.get_topic_names_and_types()).get(topic, [])
    pubs = node.get_publishers_info_by_topic(topic)
    subs = [i for i in node.get_subscriptions_info_by_topic(topic)
            if i.node_name != node.get_name()]
    lines = [f'Type: {", ".join(types) or "unknown"}', '', f'Publisher count: {len(pubs)}']
    for kind, infos in (('publisher', pubs), ('subscription', subs)):
        if kind == 'subscription':
            lines += ['', f'Subscription count: {len(subs)}']
        if not verbose:
            continue
        for i in infos:
            ns = i.node_namespace.rstrip('/')
            lines += ['', f'Node name: {i.node_name}', f'Node namespace: {i.node_namespace}',
                      f'Topic type: {i.topic_type}', f'Endpoint type: {kind.upper()}',
                      f'GID: {bytes(i.endpoint_gid).hex(".")}', f'Full name: {ns}/{i.node_name}']
            lines += _qos_text(i.qos_profile)
    return lines


def cmd_topic(s: _Session, args: argparse.Namespace) -> int:
    topic = _abs(args.topic)
    if not s.spin_until(lambda: any(n == topic for n, _ in s.node.get_topic_names_and_types()),
                        args.timeout):
        print(f'topic: {topic} not in the graph within {args.timeout:g} s', file=sys.stderr)
        return 1
    s.spin_until(lambda: False, args.spin_time)  # the rest of its endpoints
    print('\n'.join(topic_info_lines(s.node, topic, args.verbose)))
    return 0


def bw_text(sizes: list[tuple[float, int]]) -> Optional[str]:
    """``ros2 topic bw``'s line for (arrival time s, bytes) samples; None for fewer than 2."""
    if len(sizes) < 2:
        return None
    span = sizes[-1][0] - sizes[0][0]
    total = sum(n for _, n in sizes[1:])
    rate = total / span if span > 0 else math.inf
    n = [b for _, b in sizes]

    def unit(b: float) -> str:
        for u, k in (('MB', 1e6), ('KB', 1e3)):
            if b >= k:
                return f'{b / k:.2f} {u}'
        return f'{b:.0f} B'

    return (f'{unit(rate)}/s from {len(sizes)} messages\n\tMessage size mean: '
            f'{unit(sum(n) / len(n))} min: {unit(min(n))} max: {unit(max(n))}')


def cmd_bw(s: _Session, args: argparse.Namespace) -> int:
    from needle_tools.recorder import adaptive_qos

    topic = _abs(args.topic)
    found: dict[str, str] = {}

    def present() -> bool:
        for name, types in s.node.get_topic_names_and_types():
            if name == topic and types and s.node.get_publishers_info_by_topic(topic):
                found['type'] = types[0]
                return True
        return False

    if not s.spin_until(present, args.timeout):
        print(f'bw: topic {topic} has no publisher within {args.timeout:g} s', file=sys.stderr)
        return 1
    cls = resolve_msg_class(found['type'])
    if cls is None:
        print(f'bw: type {found["type"]} unknown (not importable here)', file=sys.stderr)
        return 1
    sizes: list[tuple[float, int]] = []

    def on_msg(data: bytes) -> None:
        sizes.append((time.monotonic(), len(data)))
        del sizes[:-args.window]

    qos = adaptive_qos(s.node.get_publishers_info_by_topic(topic), depth=100)
    s.node.create_subscription(cls, topic, on_msg, qos, raw=True)
    print(f'Subscribed to [{topic}]', flush=True)
    reports = 0
    next_report = time.monotonic() + 1.0
    while not s.stop.is_set() and (not args.count or reports < args.count):
        s.spin_until(lambda due=next_report: time.monotonic() >= due)
        next_report += 1.0
        print(bw_text(sizes) or 'no new messages', flush=True)
        reports += 1
    return 0


@quiet_pipe
def main(argv: Optional[list[str]] = None) -> int:
    argv, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(description='pub / param / node / topic info / bw')
    sub = parser.add_subparsers(dest='cmd', required=True)
    p = sub.add_parser('pub', help='publish a message once or at a rate')
    p.add_argument('topic')
    p.add_argument('type', help='message type, e.g. std_msgs/msg/Bool')
    p.add_argument('value', nargs='?', help="YAML value, e.g. '{data: false}'")
    p.add_argument('--file', help='YAML file of the value')
    p.add_argument('--rate', type=float, default=0.0, help='publish at this rate, Hz')
    p.add_argument('--times', type=int, default=0, help='publish N times (default 1, or '
                   'until Ctrl-C with --rate)')
    p.add_argument('--wait-subscribers', type=int, default=1, metavar='N',
                   help='publish once N subscribers have matched (default 1; 0: at once)')
    p.add_argument('--timeout', type=float, default=10.0, help='for the subscribers, s')
    p.add_argument('--best-effort', action='store_true', help='BEST_EFFORT (default RELIABLE)')
    p.add_argument('--transient-local', action='store_true', help='TRANSIENT_LOCAL durability')
    pa = sub.add_parser('param', help='parameters of a running node')
    pa.add_argument('action', choices=('list', 'get', 'set', 'describe', 'dump'))
    pa.add_argument('node')
    pa.add_argument('name', nargs='?')
    pa.add_argument('value', nargs='?', help='YAML value (set)')
    pa.add_argument('--timeout', type=float, default=10.0, help='for the node, s')
    n = sub.add_parser('node', help='nodes of the graph')
    n.add_argument('action', choices=('list',))
    n.add_argument('--spin-time', type=float, default=5.0, help='longest discovery time, s')
    n.add_argument('--quiet', type=float, default=1.0,
                   help='list once the names have not changed for this long, s')
    t = sub.add_parser('topic', help='publishers, subscriptions and QoS of a topic')
    t.add_argument('action', choices=('info',))
    t.add_argument('topic')
    t.add_argument('-v', '--verbose', action='store_true', help='every endpoint with its QoS')
    t.add_argument('--timeout', type=float, default=10.0, help='wait for the topic, s')
    t.add_argument('--spin-time', type=float, default=0.5,
                   help='discovery time after the topic appeared, s')
    b = sub.add_parser('bw', help='bandwidth of a topic')
    b.add_argument('topic')
    b.add_argument('--window', type=int, default=100, help='messages in the window')
    b.add_argument('--count', type=int, default=0, help='exit after N reports (1 per second)')
    b.add_argument('--timeout', type=float, default=10.0, help='wait for the topic, s')
    args = parser.parse_args(argv)
    if args.cmd == 'param':
        need = {'list': 0, 'dump': 0, 'get': 1, 'describe': 1, 'set': 2}[args.action]
        given = (args.name is not None) + (args.value is not None)
        if given != need:
            parser.error(f'param {args.action} takes NODE' + (' NAME' if need else '')
                         + (' VALUE' if need == 2 else ''))
    session = _Session(ros_args)
    try:
        return {'pub': cmd_pub, 'param': cmd_param, 'node': cmd_node, 'topic': cmd_topic,
                'bw': cmd_bw}[args.cmd](session, args)
    finally:
        session.close()


if __name__ == '__main__':
    sys.exit(main())
