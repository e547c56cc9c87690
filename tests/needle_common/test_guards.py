"""needle_common.guards: one identified publisher per input, and the clock monitor (in-process)."""

import os

from builtin_interfaces.msg import Time
from conftest import spin_until
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Int32

from needle_common.guards import (
    AMBIGUOUS,
    CHANGED,
    ClockMonitor,
    InputRejector,
    NO_PUBLISHER,
    Pins,
    SourceGuard,
    TRUSTED,
    UNIDENTIFIED,
)
from needle_common.qos import LATCHED_QOS, STATE_QOS

pytestmark = pytest.mark.node


class _Consumer:
    def __init__(self, ctx: object, executor: object, require_release: bool = False,
                 qos: object = STATE_QOS, pins: Pins | None = None) -> None:
        self.node = Node('consumer', context=ctx)
        self.rejector = InputRejector(self.node)
        self.changes: list[tuple[str, str]] = []
        self.got: list[int] = []
        self.guard = SourceGuard(self.node, self.rejector,
                                 on_change=lambda t, s, r: self.changes.append((s, r)),
                                 pins=pins)
        self.sub = self.guard.subscribe(Int32, 'input', lambda m: self.got.append(m.data),
                                        qos, require_release=require_release)
        executor.add_node(self.node)

    def graph_lags(self) -> dict:
        """Make the guard's graph look behind the middleware: it shows ``lag['shown']``."""
        real = self.guard._graph_publishers
        lag: dict = {'shown': None}
        self.guard._graph_publishers = (
            lambda stream: real(stream) if lag['shown'] is None else list(lag['shown']))
        return lag


def _publisher(ctx: object, executor: object, name: str) -> tuple[Node, object]:
    node = Node(name, context=ctx)
    executor.add_node(node)
    return node, node.create_publisher(Int32, 'input', STATE_QOS)


def _send(executor: object, c: _Consumer, pub: object, values: list[int]) -> None:
    before = len(c.got) + c.rejector.total
    for v in values:
        pub.publish(Int32(data=v))
    assert spin_until(executor, lambda: len(c.got) + c.rejector.total >= before + len(values))


def test_single_publisher_trusted_second_refused_at_once_then_trusted_again(
        ros_context: object, executor: object) -> None:
    c = _Consumer(ros_context, executor)
    assert c.guard.state('input')[0] == NO_PUBLISHER
    a_node, a = _publisher(ros_context, executor, 'tracker')
    assert spin_until(executor, lambda: c.guard.trusted('input'))
    assert 'tracker' in c.guard.state('input')[1]
    _send(executor, c, a, [1, 2, 3])
    assert c.got == [1, 2, 3]
    b_node, b = _publisher(ros_context, executor, 'spoofer')
    assert spin_until(executor, lambda: c.guard.state('input')[0] == AMBIGUOUS)
    assert c.changes[-1][0] == AMBIGUOUS and 'spoofer' in c.changes[-1][1]
    _send(executor, c, b, [99])
    _send(executor, c, a, [4])
    assert c.got == [1, 2, 3], 'nothing is admitted while two publishers are matched'
    assert c.rejector.counts['input'] == 2
    assert c.guard.state('input')[1].startswith('2 publishers matched')
    b_node.destroy_publisher(b)
    assert spin_until(executor, lambda: c.guard.trusted('input'))
    _send(executor, c, a, [5])
    assert c.got == [1, 2, 3, 5]


def test_foreign_writer_refused_by_sequence_number_before_its_match_is_handled(
        ros_context: object, executor: object) -> None:
    c = _Consumer(ros_context, executor)
    _, a = _publisher(ros_context, executor, 'tracker')
    assert spin_until(executor, lambda: c.guard.trusted('input'))
    _send(executor, c, a, list(range(10)))
    assert c.got == list(range(10))
    # a message from a new writer (sequence numbers from 1) while the guard still sees one
    # publisher: refused by its sequence number
    assert not c.guard.admit('input', {'publication_sequence_number': 3})
    assert c.guard.admit('input', {'publication_sequence_number': 11})
    assert c.guard.gaps('input') == 0
    assert c.guard.admit('input', {'publication_sequence_number': 14})
    assert c.guard.gaps('input') == 2


def test_a_latched_message_of_a_publisher_the_graph_does_not_name_yet_is_held_not_lost(
        ros_context: object, executor: object) -> None:
    # pinned to this process; the graph lags the match (as discovery can): the one latched
    # message arrives while the publisher is matched but unnamed, and must not be dropped
    c = _Consumer(ros_context, executor, qos=LATCHED_QOS,
                  pins=Pins({'input': [os.getpid()]}))
    lag = c.graph_lags()
    lag['shown'] = []
    p_node = Node('latched_driver', context=ros_context)
    executor.add_node(p_node)
    p = p_node.create_publisher(Int32, 'input', LATCHED_QOS)
    p.publish(Int32(data=7))
    stream = c.guard._streams['input']
    assert spin_until(executor, lambda: bool(stream.held) or c.rejector.total > 0)
    assert c.guard.state('input')[0] == UNIDENTIFIED
    assert c.got == [] and c.rejector.total == 0 and c.guard.held('input') == 1
    lag['shown'] = None  # the graph catches up: the held message is delivered, once
    assert spin_until(executor, lambda: c.got == [7])
    assert c.guard.trusted('input') and c.guard.held('input') == 0
    assert c.rejector.total == 0


def test_a_new_writers_message_before_the_graph_shows_it_is_held_then_judged(
        ros_context: object, executor: object) -> None:
    c = _Consumer(ros_context, executor, qos=LATCHED_QOS)
    a_node = Node('driver', context=ros_context)
    executor.add_node(a_node)
    a = a_node.create_publisher(Int32, 'input', LATCHED_QOS)
    assert spin_until(executor, lambda: c.guard.trusted('input'))
    for v in range(1, 6):
        _send(executor, c, a, [v])  # (one at a time: the latched depth is 1)
    assert c.got == [1, 2, 3, 4, 5]
    lag = c.graph_lags()
    lag['shown'] = c.guard.publishers('input')  # still the old writer
    # the successor's first message (sequence number 1) taken before the graph shows it
    # (and before the matched events are handled): held, not refused
    c.sub.callback(Int32(data=42), {'publication_sequence_number': 1})
    assert c.got == [1, 2, 3, 4, 5] and c.guard.held('input') == 1 and c.rejector.total == 0
    a_node.destroy_publisher(a)
    b_node = Node('driver_restarted', context=ros_context)
    executor.add_node(b_node)
    b = b_node.create_publisher(Int32, 'input', LATCHED_QOS)
    assert spin_until(executor, lambda: b.get_subscription_count() == 1)
    lag['shown'] = None  # the graph shows the successor: it is trusted, its message delivered
    assert spin_until(executor, lambda: 42 in c.got)
    assert c.got[:6] == [1, 2, 3, 4, 5, 42] and c.rejector.total == 0
    assert 'driver_restarted' in c.guard.state('input')[1]
    # a foreign writer's message (its sequence number not the trusted stream's) that came and
    # went: held until the matched event shows it gone, then refused (never delivered)
    n = len(c.got)
    c.sub.callback(Int32(data=99), {'publication_sequence_number': 1})
    assert c.guard.held('input') == 1
    stream = c.guard._streams['input']
    c.guard._on_matched(stream, 1, 1, 0)  # one matched and left; the trusted one stayed
    assert c.guard.held('input') == 0 and 99 not in c.got and len(c.got) == n
    assert c.rejector.total == 1
    assert 'not the trusted stream' in list(c.rejector.by_reason)[-1]


def test_a_replaced_writer_is_no_short_lived_second_publisher(ros_context: object,
                                                               executor: object) -> None:
    # the old writer's unmatched and the new one's matched event handled as one event
    c = _Consumer(ros_context, executor)
    a_node, a = _publisher(ros_context, executor, 'tracker')
    assert spin_until(executor, lambda: c.guard.trusted('input'))
    lag = c.graph_lags()
    a_node.destroy_publisher(a)
    b_node, b = _publisher(ros_context, executor, 'tracker_restarted')
    # the graph shows the new writer only (not spun: its events not handled)
    lag['shown'] = [(f'/{i.node_name}', bytes(i.endpoint_gid))
                    for i in c.node.get_publishers_info_by_topic('/input')
                    if i.node_name == 'tracker_restarted']
    assert len(lag['shown']) == 1
    c.guard._on_matched(c.guard._streams['input'], 1, 1, 0)
    assert c.guard.trusted('input') and 'tracker_restarted' in c.guard.state('input')[1]
    assert c.guard._streams['input'].transients == 0
    assert not any(s == AMBIGUOUS for s, _ in c.changes)


def test_changed_publisher_needs_an_explicit_release(ros_context: object,
                                                     executor: object) -> None:
    c = _Consumer(ros_context, executor, require_release=True)
    a_node, a = _publisher(ros_context, executor, 'tracker')
    assert spin_until(executor, lambda: c.guard.trusted('input'))
    _send(executor, c, a, [1])
    a_node.destroy_publisher(a)
    assert spin_until(executor, lambda: c.guard.state('input')[0] == NO_PUBLISHER)
    _, a2 = _publisher(ros_context, executor, 'tracker_restarted')
    assert spin_until(executor, lambda: c.guard.state('input')[0] == CHANGED)
    assert 'tracker_restarted' in c.guard.state('input')[1]
    _send(executor, c, a2, [2])
    assert c.got == [1], 'a changed publisher is refused until released'
    assert c.guard.release('input')
    assert c.guard.state('input')[0] == TRUSTED
    _send(executor, c, a2, [3])
    assert c.got == [1, 3]


def _stamp(sec: int) -> Clock:
    return Clock(clock=Time(sec=sec, nanosec=0))


def test_clock_jump_back_and_second_clock_source_are_reported(ros_context: object,
                                                             executor: object) -> None:
    node = Node('watcher', context=ros_context,
                parameter_overrides=[Parameter('use_sim_time', value=True)])
    faults: list[str] = []
    mon = ClockMonitor(node, on_fault=faults.append, check_period_s=0.1)
    executor.add_node(node)
    src = Node('clock_source', context=ros_context)
    executor.add_node(src)
    pub = src.create_publisher(Clock, '/clock', 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() >= 1)
    pub.publish(_stamp(10))
    assert spin_until(executor, lambda: node.get_clock().now().nanoseconds == 10_000_000_000)
    pub.publish(_stamp(12))
    assert spin_until(executor, lambda: node.get_clock().now().nanoseconds == 12_000_000_000)
    assert faults == []
    pub.publish(_stamp(2))
    assert spin_until(executor, lambda: bool(faults))
    assert 'jumped back 10.000 s' in faults[0] and mon.jumps == 1
    src2 = Node('second_clock', context=ros_context)
    executor.add_node(src2)
    src2.create_publisher(Clock, '/clock', 10)
    assert spin_until(executor, lambda: any('2 publishers on /clock' in f for f in faults))
    assert 'second_clock' in faults[-1]
