"""
Tier B: stamp faults and second publishers on every subscriber.

Every stamped subscription rejects duplicated, out-of-order and far-future stamps; every node
reports a second publisher on a topic it subscribes to (the robot driver's identity checks:
test_failsafe_driver_identity.py).

Each rejection goes through the node's InputRejector (the reason named, counted, rate-limited
log) and the node keeps accepting good data afterwards.
"""

import array
from typing import Any, Callable

from faults_nodes import make_node, node_with_publisher, record_reasons, rejector_of
from geometry_msgs.msg import PointStamped
from helpers import spin_until, wait_for_subscribers
import pytest
from sensor_msgs.msg import Image, JointState

from needle_common.conversions import ns_to_stamp
from needle_common.guards import InputRejector, StampGuard
from needle_common.qos import STATE_QOS

pytestmark = pytest.mark.node


def _joints(stamp: Any) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = ['insertion', 'rotation', 'probe']
    msg.position = [0.03, 0.0, 0.029]
    msg.velocity = [0.002, 0.0, 0.002]
    return msg


def _tip(stamp: Any) -> PointStamped:
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = 'tissue'
    msg.point.x, msg.point.y = 0.03, 1e-4
    return msg


def _image(stamp: Any) -> Image:
    msg = Image(width=128, height=96, encoding='mono8', step=128)
    msg.header.stamp = stamp
    msg.header.frame_id = 'us_probe'
    msg.data = array.array('B', bytes(128 * 96))
    return msg


CASES: list[tuple[str, str, type, Callable[[Any], Any]]] = [
    ('us_ingest', 'us/image_raw', Image, _image),
    ('tracker', 'us/image', Image, _image),
    ('tracker', 'robot/joint_states', JointState, _joints),
    ('predictor', 'tracking/tip', PointStamped, _tip),
    ('predictor', 'robot/joint_states', JointState, _joints),
    ('nmpc', 'tracking/tip', PointStamped, _tip),
    ('nmpc', 'robot/joint_states', JointState, _joints),
    ('robot_driver', 'tracking/tip', PointStamped, _tip),
    ('plant', 'robot/joint_states', JointState, _joints),
    ('us_sim', 'robot/joint_states', JointState, _joints),
]


def _guard(node: object, topic: str) -> StampGuard:
    found = [v for v in vars(node).values() if isinstance(v, StampGuard) and v.topic == topic]
    assert len(found) == 1, f'{topic}: no stamp guard'
    return found[0]


@pytest.mark.parametrize(('kind', 'topic', 'cls', 'make'), CASES,
                         ids=[f'{c[0]}:{c[1]}' for c in CASES])
def test_stamp_faults_rejected_with_reason_then_good_data_accepted(
        kind: str, topic: str, cls: type, make: Callable, ros_context: object,
        executor: object) -> None:
    node, probe, sub, pub = node_with_publisher(kind, topic, cls, ros_context, executor,
                                                f'stamp_probe_{kind}')
    reasons = record_reasons(node)
    guard = _guard(node, sub.topic_name.lstrip('/'))
    now = node.get_clock().now().nanoseconds

    def send_until(stamp_ns: int, cond: Callable[[], bool]) -> bool:
        def once() -> bool:
            pub.publish(make(ns_to_stamp(stamp_ns)))
            return cond()
        return spin_until(executor, once, timeout=10.0)

    def rejected(word: str) -> Callable[[], bool]:
        return lambda: any(t == topic and word in r for t, r in reasons)

    good = now - 5_000_000_000
    assert send_until(good, lambda: guard.last_ns == good), reasons
    assert send_until(good, rejected('duplicate stamp')), reasons
    assert send_until(good - 1_000_000_000, rejected('out-of-order stamp')), reasons
    assert send_until(now + 30_000_000_000, rejected('ahead of the clock')), reasons
    assert guard.last_ns == good  # none of them was taken
    n = rejector_of(node).counts[topic]
    assert n >= 3
    later = good + 10_000_000
    assert send_until(later, lambda: guard.last_ns == later), reasons  # good data again


def test_stamp_guard_follows_a_restarted_source(ros_context: object) -> None:
    import rclpy

    node = rclpy.create_node('guard_probe', context=ros_context)
    rej = InputRejector(node)
    guard = StampGuard(node, 'x', rej, rearm_after=5)
    base = node.get_clock().now().nanoseconds - 10_000_000_000
    assert guard.accept(ns_to_stamp(base))
    older = [base - 9_000_000_000 + k for k in range(5)]
    assert [guard.accept(ns_to_stamp(t)) for t in older] == [False] * 4 + [True]
    assert rej.counts['x'] == 4 and guard.last_ns == older[-1]
    node.destroy_node()


# robot_driver: a second publisher halts it: tests/faults/test_failsafe_driver_identity.py
@pytest.mark.parametrize('kind', ['tracker', 'predictor', 'nmpc', 'us_sim', 'plant', 'us_ingest'])
def test_second_publisher_makes_the_input_untrusted_until_it_leaves(
        kind: str, ros_context: object, executor: object) -> None:
    """A second matched publisher: the input's messages are refused (any content), at once."""
    import rclpy

    node = make_node(kind, ros_context)
    executor.add_node(node)
    topic = {'tracker': 'us/image', 'predictor': 'tracking/tip', 'nmpc': 'robot/joint_states',
             'us_sim': 'robot/joint_states',
             'plant': 'robot/joint_states', 'us_ingest': 'us/image_raw'}[kind]
    cls = {'us/image': Image, 'us/image_raw': Image, 'tracking/tip': PointStamped,
           'robot/joint_states': JointState}[topic]
    probes = [rclpy.create_node(f'second_pub_{kind}_{i}', context=ros_context)
              for i in range(2)]
    for p in probes:
        executor.add_node(p)
    reasons = record_reasons(node)

    def untrusted_refusals() -> int:
        return sum(1 for t, r in reasons if t.endswith(topic) and 'publishers matched' in r)

    first = probes[0].create_publisher(cls, topic, STATE_QOS)
    assert wait_for_subscribers(executor, first)
    second = probes[1].create_publisher(cls, topic, STATE_QOS)
    assert wait_for_subscribers(executor, second)

    def refused_once() -> bool:
        first.publish(cls())
        return untrusted_refusals() >= 1
    assert spin_until(executor, refused_once, timeout=10.0), reasons
    assert any('refused: 2 publishers matched' in r and f'second_pub_{kind}_1' in r
               for _, r in reasons), reasons
    probes[1].destroy_publisher(second)
    assert spin_until(executor, lambda: node._sources.trusted(topic), timeout=10.0)
    n = untrusted_refusals()
    total = rejector_of(node).total
    first.publish(cls())  # admitted again (then checked for content like any message)
    assert spin_until(executor, lambda: rejector_of(node).total > total or
                      node._sources._streams[topic].accepted > 0, timeout=10.0)
    assert untrusted_refusals() == n


def test_rejection_log_is_rate_limited_per_kind_of_reason(ros_context: object) -> None:
    import rclpy

    node = rclpy.create_node('rate_probe', context=ros_context)
    rej = InputRejector(node, period_s=60.0)
    guard = StampGuard(node, 'x', rej, rearm_after=10 ** 6)
    base = node.get_clock().now().nanoseconds - 10 ** 9
    assert guard.accept(ns_to_stamp(base))
    for k in range(1, 200):  # each reason carries a different stamp
        assert not guard.accept(ns_to_stamp(base - k * 1_000_000))
    for _ in range(50):
        assert not guard.accept(ns_to_stamp(base))
    rej.reject('x', 'data length 12188 < step * height = 12288')
    rej.reject('x', 'data length 0 < step * height = 12288')
    assert rej.counts['x'] == 199 + 50 + 2
    assert rej.logged == 3  # one per kind: out of order, duplicate, data length
    node.destroy_node()
