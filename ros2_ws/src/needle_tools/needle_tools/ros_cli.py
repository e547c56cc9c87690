#!/usr/bin/env python3
"""
The ``ros2`` verbs a user reaches for first, against the live graph: pub, param, node, topic, bw.

Usage::

    python scripts/ros.py pub TOPIC TYPE [VALUE] [--file F.yaml] [--rate HZ] [--once | --times N]
        [--wait-subscribers N] [--best-effort] [--transient-local]
    python scripts/ros.py param list NODE | get NODE NAME | set NODE NAME VALUE
        | describe NODE NAME | dump NODE
    python scripts/ros.py node list | info NODE
    python scripts/ros.py service list [-t] | type SRV | call SRV [TYPE] [VALUE]
    python scripts/ros.py lifecycle nodes | get NODE | list NODE | set NODE TRANSITION
    python scripts/ros.py topic info TOPIC [-v]
    python scripts/ros.py bw TOPIC [--window N] [--count N]

VALUE is YAML (``'{data: false}'``, ``'data: false'``, ``false`` for a one-field message), as
``ros2 topic pub`` takes it.  ``pub`` publishes at ``--rate`` (1 Hz) until Ctrl-C, as ros2 does;
``--once`` or ``--times N`` publish that many (first waiting until a subscriber has matched
and, for a reliable publisher, until it has acknowledged).  ``service call`` fills the request
from YAML the same way; ``lifecycle set`` takes a transition's label or id.  ``param`` uses
the node's rcl_interfaces services (list_parameters,
get_parameters, set_parameters, describe_parameters); a refused ``set`` prints the node's
reason and exits 1.  Every verb ends quietly on Ctrl-C or a closed pipe.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Optional

import yaml

from needle_tools.bag import resolve_msg_class
from needle_tools.rosargs import quiet_pipe, split_ros_args, verb_node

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
        self.node = verb_node(f'ros_cli_{os.getpid()}')
        self.discovered = False  # True in the discovery daemon: no discovery to wait for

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
        from needle_common.leave import leave

        leave(self.node)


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
    times = 1 if args.once else args.times  # 0: until Ctrl-C
    wait = args.wait_subscribers if args.wait_subscribers is not None else (1 if times else 0)
    if wait > 0 and not s.spin_until(
            lambda: pub.get_subscription_count() >= wait, args.timeout):
        print(f'pub: {pub.get_subscription_count()} of {wait} subscribers of '
              f'{pub.topic_name} matched within {args.timeout:g} s; not published',
              file=sys.stderr)
        return 1
    if not args.rate > 0:
        print(f'pub: --rate must be > 0, got {args.rate:g}', file=sys.stderr)
        return 2
    period = 1.0 / args.rate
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


def _param_client(s: _Session, node_name: str, timeout: float, made: list[Any]) -> Any:
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(s.node, _abs(node_name))
    made.append(client)
    if not s.spin_until(client.services_are_ready, timeout):
        raise TimeoutError(f'node {_abs(node_name)} not found (its parameter services did not '
                           f'appear within {timeout:g} s)')
    return client


def cmd_param(s: _Session, args: argparse.Namespace) -> int:
    made: list[Any] = []
    try:
        return _cmd_param(s, args, made)
    finally:
        # the daemon's node lives on: the parameter client's service clients go with the verb
        if made:
            prefix = _abs(args.node) + '/'
            for c in list(s.node.clients):
                if c.srv_name.startswith(prefix):
                    s.node.destroy_client(c)


def _cmd_param(s: _Session, args: argparse.Namespace, made: list[Any]) -> int:
    from rclpy.parameter import Parameter

    try:
        client = _param_client(s, args.node, args.timeout, made)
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
    if args.action == 'info':
        if not args.name:
            print('node info: give the NODE', file=sys.stderr)
            return 2
        return cmd_node_info(s, args)
    # discovery: until the list has not changed for ``--quiet`` s (at most ``--spin-time``)
    for name in settle(s, lambda: _node_names(s), args.quiet, args.spin_time):
        print(name)
    return 0


def _split_name(full: str) -> tuple[str, str]:
    """``/ns/name`` -> (``name``, ``/ns``); ``name`` -> (``name``, ``/``)."""
    full = _abs(full)
    ns, _, name = full.rpartition('/')
    return name, ns or '/'


def node_info_lines(node: Any, full: str) -> list[str]:
    """``ros2 node info``: the node's subscribers, publishers, service servers and clients."""
    name, ns = _split_name(full)
    lines = [_abs(full)]
    for title, query in (('Subscribers', node.get_subscriber_names_and_types_by_node),
                         ('Publishers', node.get_publisher_names_and_types_by_node),
                         ('Service Servers', node.get_service_names_and_types_by_node),
                         ('Service Clients', node.get_client_names_and_types_by_node)):
        lines.append(f'  {title}:')
        lines += [f'    {t}: {", ".join(types)}' for t, types in sorted(query(name, ns))]
    lines += ['  Action Servers:', '  Action Clients:']
    return lines


def _node_endpoints(node: Any, full: str) -> Optional[tuple[int, ...]]:
    """How many endpoints of each kind the graph has for ``full`` (None: not in the graph)."""
    name, ns = _split_name(full)
    if (name, ns) not in set(node.get_node_names_and_namespaces()):
        return None
    try:
        return tuple(len(q(name, ns)) for q in (
            node.get_subscriber_names_and_types_by_node,
            node.get_publisher_names_and_types_by_node,
            node.get_service_names_and_types_by_node,
            node.get_client_names_and_types_by_node))
    except Exception:  # noqa: BLE001 - the node left the graph meanwhile
        return None


def settle(s: '_Session', look: Callable[[], Any], quiet_s: float, limit_s: float,
           always: bool = False) -> Any:
    """
    Spin until ``look()`` gave one (truthy) answer for ``quiet_s``; return the last answer.

    At most ``limit_s``.
    Discovery of a fresh participant is what is waited for; a session of the discovery daemon
    (``s.discovered``: its participant has long been in the graph) answers at once.
    """
    if s.discovered and not always:
        s.wait_quiet(quiet_s, limit_s)
        return look()
    seen = {'v': look(), 'since': time.monotonic()}

    def settled() -> bool:
        now = look()
        if now != seen['v']:
            seen.update(v=now, since=time.monotonic())
        return bool(now) and time.monotonic() - seen['since'] >= quiet_s

    s.spin_until(settled, limit_s)
    return seen['v']


def cmd_node_info(s: '_Session', args: argparse.Namespace) -> int:
    full = _abs(args.name)
    # the node's own endpoints, until unchanged for --quiet, in the daemon too: its name can be
    # known before all its endpoints are discovered (a node just started)
    ends = settle(s, lambda: _node_endpoints(s.node, full), args.quiet, args.spin_time,
                  always=True)
    if ends is None:
        print(f'node: {full} not in the graph (nodes: {", ".join(_node_names(s)) or "none"})',
              file=sys.stderr)
        return 1
    name, ns = _split_name(full)
    same = list(s.node.get_node_names_and_namespaces()).count((name, ns))
    if same > 1:  # as ros2 node info says it
        print(f'There are {same} nodes in the graph with the exact name "{full}". You are '
              'seeing information about only one of them.', file=sys.stderr)
    print('\n'.join(node_info_lines(s.node, full)))
    return 0


def _node_names(s: '_Session') -> list[str]:
    """The graph's node names, without this one and hidden ones (``_name``, as ros2)."""
    return sorted(f'{ns.rstrip("/")}/{n}' for n, ns in s.node.get_node_names_and_namespaces()
                  if n != s.node.get_name() and not n.startswith('_'))


# -- services ---------------------------------------------------------------------------------


def resolve_srv_class(type_name: str) -> Optional[type]:
    """The rclpy service class of ``pkg/srv/Type`` (or ``pkg/Type``); None if not importable."""
    import importlib

    parts = type_name.strip().split('/')
    if len(parts) == 2:
        parts = [parts[0], 'srv', parts[1]]
    if len(parts) != 3 or not all(parts):
        return None
    try:
        cls = getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2], None)
    except ImportError:
        return None
    return cls if isinstance(cls, type) and hasattr(cls, 'Request') else None


def _services(s: '_Session') -> list[tuple[str, list[str]]]:
    mine = {n for n, _ in s.node.get_service_names_and_types_by_node(
        s.node.get_name(), s.node.get_namespace())}
    return sorted((n, t) for n, t in s.node.get_service_names_and_types() if n not in mine)


def cmd_service(s: '_Session', args: argparse.Namespace) -> int:
    if args.action == 'list':
        for name, types in settle(s, lambda: _services(s), args.quiet, args.spin_time):
            print(f'{name} [{", ".join(types)}]' if args.show_types else name)
        return 0
    name = _abs(args.service)

    def types() -> list[str]:
        return dict(s.node.get_service_names_and_types()).get(name, [])

    if args.action == 'type':
        found = types() or (s.spin_until(lambda: bool(types()), args.timeout) and types())
        if not found:
            print(f'service: {name} not in the graph within {args.timeout:g} s',
                  file=sys.stderr)
            return 1
        print('\n'.join(found))
        return 0
    type_name = args.type or next(iter(types() or (
        s.spin_until(lambda: bool(types()), args.timeout) and types()) or []), None)
    if not type_name:
        print(f'service: {name} not in the graph within {args.timeout:g} s (give its type to '
              'wait for it)', file=sys.stderr)
        return 1
    cls = resolve_srv_class(type_name)
    if cls is None:
        print(f'service: type {type_name} unknown (not importable here)', file=sys.stderr)
        return 2
    try:
        request = fill_message(cls.Request(), parse_value(args.value, None))
    except (ValueError, yaml.YAMLError) as exc:
        print(f'service: {exc}', file=sys.stderr)
        return 2
    try:
        response = call_service(s, cls, name, request, args.timeout)
    except TimeoutError as exc:
        print(f'service: {exc}', file=sys.stderr)
        return 1
    print(f'requester: making request: {request!r}\n\nresponse:\n{response!r}')
    return 0


RETRY_S = 2.0  # a service call unanswered this long is sent again (until its timeout)


def call_service(s: '_Session', cls: type, name: str, request: Any, timeout: float) -> Any:
    """Call service ``name`` once; its response (TimeoutError naming what did not come)."""
    client = s.node.create_client(cls, name)
    deadline = time.monotonic() + timeout
    try:
        if not s.spin_until(client.service_is_ready, timeout):
            raise TimeoutError(f'{name} not available within {timeout:g} s')
        # asked again every RETRY_S: a server matched first can be a namesake that has left
        # (its participant not yet dropped from the graph) while the live one is discovered
        while True:
            future = client.call_async(request)
            left = deadline - time.monotonic()
            if s.spin_until(future.done, max(0.0, min(RETRY_S, left))):
                return future.result()
            client.remove_pending_request(future)
            if time.monotonic() >= deadline or s.stop.is_set():
                raise TimeoutError(f'no response from {name} within {timeout:g} s')
    finally:
        s.node.destroy_client(client)


# -- lifecycle --------------------------------------------------------------------------------


def _lifecycle_nodes(s: '_Session') -> list[str]:
    return sorted(n[:-len('/get_state')] for n, t in s.node.get_service_names_and_types()
                  if n.endswith('/get_state') and 'lifecycle_msgs/srv/GetState' in t)


def transition_lines(transitions: Any) -> list[str]:
    """``ros2 lifecycle list``: each available transition with its start and goal state."""
    lines = []
    for d in transitions:
        lines += [f'- {d.transition.label} [{d.transition.id}]',
                  f'\tStart: {d.start_state.label}', f'\tGoal: {d.goal_state.label}']
    return lines


def cmd_lifecycle(s: '_Session', args: argparse.Namespace) -> int:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState

    if args.action == 'nodes':
        for name in settle(s, lambda: _lifecycle_nodes(s), args.quiet, args.spin_time):
            print(name)
        return 0
    if not args.node:
        print(f'lifecycle {args.action}: give the NODE', file=sys.stderr)
        return 2
    node = _abs(args.node)
    try:
        if args.action == 'get':
            st = call_service(s, GetState, f'{node}/get_state', GetState.Request(),
                              args.timeout).current_state
            print(f'{st.label} [{st.id}]')
            return 0
        available = call_service(s, GetAvailableTransitions,
                                 f'{node}/get_available_transitions',
                                 GetAvailableTransitions.Request(),
                                 args.timeout).available_transitions
        if args.action == 'list':
            print('\n'.join(transition_lines(available)))
            return 0
        want = str(args.transition or '')
        match = [d.transition for d in available
                 if want in (d.transition.label, str(d.transition.id))]
        if not match:
            names = ', '.join(d.transition.label for d in available) or 'none'
            print(f'lifecycle set: transition {want!r} not available now (available: {names})',
                  file=sys.stderr)
            return 1
        res = call_service(s, ChangeState, f'{node}/change_state',
                           ChangeState.Request(transition=Transition(id=match[0].id)),
                           args.timeout)
    except TimeoutError as exc:
        print(f'lifecycle: {exc}', file=sys.stderr)
        return 1
    if res.success:
        print('Transitioning successful')
        return 0
    print('Transitioning failed', file=sys.stderr)
    return 1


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
    if not s.discovered:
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


def _discovery_options(p: argparse.ArgumentParser) -> None:
    p.add_argument('--spin-time', type=float, default=5.0, help='longest discovery time, s')
    p.add_argument('--quiet', type=float, default=1.0,
                   help='answer once the graph has not changed for this long, s')


# the verbs the discovery daemon answers (graph queries and service calls: no data stream)
DAEMON_VERBS = ('node', 'topic', 'service', 'lifecycle', 'param')


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='needle_ros', description='pub / param / node / '
                                     'topic info / bw / service / lifecycle / daemon')
    parser.add_argument('--no-daemon', action='store_true',
                        help='a participant of its own instead of asking the discovery daemon')
    sub = parser.add_subparsers(dest='cmd', required=True)
    p = sub.add_parser('pub', help='publish a message once or at a rate')
    p.add_argument('topic')
    p.add_argument('type', help='message type, e.g. std_msgs/msg/Bool')
    p.add_argument('value', nargs='?', help="YAML value, e.g. '{data: false}'")
    p.add_argument('--file', help='YAML file of the value')
    p.add_argument('-r', '--rate', type=float, default=1.0,
                   help='publish at this rate, Hz (default 1, as ros2 topic pub)')
    p.add_argument('-1', '--once', action='store_true', help='publish one message and exit')
    p.add_argument('-t', '--times', type=int, default=0,
                   help='publish N times and exit (default: until Ctrl-C)')
    p.add_argument('-w', '--wait-subscribers', type=int, default=None, metavar='N',
                   help='publish once N subscribers have matched (default 1 with --once or '
                   '--times, else 0, as ros2)')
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
    n.add_argument('action', choices=('list', 'info'))
    n.add_argument('name', nargs='?', help='info: the node')
    _discovery_options(n)
    sv = sub.add_parser('service', help='services of the graph: list, type, call')
    sv.add_argument('action', choices=('list', 'type', 'call'))
    sv.add_argument('service', nargs='?')
    sv.add_argument('type', nargs='?', help='call: service type, e.g. std_srvs/srv/Trigger '
                    '(default: from the graph)')
    sv.add_argument('value', nargs='?', help="call: YAML request, e.g. '{data: true}'")
    sv.add_argument('-t', '--show-types', action='store_true', help='list: with their types')
    sv.add_argument('--timeout', type=float, default=10.0, help='for the service, s')
    _discovery_options(sv)
    lc = sub.add_parser('lifecycle', help='lifecycle nodes: nodes, get, list, set')
    lc.add_argument('action', choices=('nodes', 'get', 'list', 'set'))
    lc.add_argument('node', nargs='?')
    lc.add_argument('transition', nargs='?', help='set: configure, activate, ... (or its id)')
    lc.add_argument('--timeout', type=float, default=10.0, help='for the node, s')
    _discovery_options(lc)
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
    d = sub.add_parser('daemon', help='the discovery daemon the verbs ask: start, stop, status')
    d.add_argument('action', choices=('start', 'stop', 'status'))
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """The verb's arguments, checked (parser.error on a wrong combination)."""
    args = parser.parse_args(argv)
    if args.cmd == 'service' and args.action != 'list' and not args.service:
        parser.error(f'service {args.action} takes SERVICE')
    if args.cmd == 'lifecycle' and args.action == 'set' and not args.transition:
        parser.error('lifecycle set takes NODE TRANSITION')
    if args.cmd == 'param':
        need = {'list': 0, 'dump': 0, 'get': 1, 'describe': 1, 'set': 2}[args.action]
        given = (args.name is not None) + (args.value is not None)
        if given != need:
            parser.error(f'param {args.action} takes NODE' + (' NAME' if need else '')
                         + (' VALUE' if need == 2 else ''))
    return args


def dispatch(session: Any, args: argparse.Namespace) -> int:
    return {'pub': cmd_pub, 'param': cmd_param, 'node': cmd_node, 'topic': cmd_topic,
            'bw': cmd_bw, 'service': cmd_service,
            'lifecycle': cmd_lifecycle}[args.cmd](session, args)


def run_in(session: Any, argv: list[str]) -> int:
    """Run a verb's command line on ``session`` (the discovery daemon's)."""
    return dispatch(session, parse(build_parser(), argv))


def cmd_daemon(action: str) -> int:
    from needle_tools import daemon

    if action == 'start':
        if not daemon.start():
            print('daemon: did not start', file=sys.stderr)
            return 1
        print(f'daemon running: {json.dumps(daemon.status())}')
        return 0
    if action == 'stop':
        print('daemon stopped' if daemon.stop() else 'daemon: none running')
        return 0
    st = daemon.status()
    print(f'daemon running: {json.dumps(st)}' if st else 'daemon: none running')
    return 0 if st else 1


@quiet_pipe
def main(argv: Optional[list[str]] = None) -> int:
    argv, ros_args = split_ros_args(argv, 'ros')
    args = parse(build_parser(), argv)
    if args.cmd == 'daemon':
        return cmd_daemon(args.action)
    if args.cmd in DAEMON_VERBS and not args.no_daemon and not ros_args:
        from needle_tools import daemon

        code = daemon.relay('ros', argv)
        if code is not None:
            return code
    session = _Session(ros_args)
    try:
        return dispatch(session, args)
    finally:
        session.close()


if __name__ == '__main__':
    sys.exit(main())
