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
from std_msgs.msg import Float64MultiArray

from needle_common.conversions import ns_to_stamp
from needle_common.guards import InputRejector, StampGuard
from needle_common.qos import STATE_QOS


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


# robot_driver: one identified publisher per input (SourceGuard), a second one halts it:
# tests/faults/test_failsafe_driver_identity.py
@pytest.mark.parametrize('kind', ['tracker', 'nmpc', 'us_sim'])
def test_second_publisher_reported_and_counted(kind: str, ros_context: object,
                                               executor: object) -> None:
    import rclpy

    node = make_node(kind, ros_context)
    executor.add_node(node)
    topic = {'tracker': 'us/image', 'nmpc': 'tracking/tip', 'robot_driver': 'mpc/command',
             'us_sim': 'robot/joint_states'}[kind]
    cls = {'us/image': Image, 'tracking/tip': PointStamped, 'mpc/command': Float64MultiArray,
           'robot/joint_states': JointState}[topic]
    probes = [rclpy.create_node(f'second_pub_{kind}_{i}', context=ros_context)
              for i in range(2)]
    for p in probes:
        executor.add_node(p)
    pubs = [p.create_publisher(cls, topic, STATE_QOS) for p in probes]
    reasons = record_reasons(node)
    assert all(wait_for_subscribers(executor, p) for p in pubs)
    assert spin_until(executor, lambda: any(
        t.endswith(topic) and '2 publishers, expected at most 1' in r for t, r in reasons),
        timeout=10.0), reasons
    assert rejector_of(node).total >= 1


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
