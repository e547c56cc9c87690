"""Tier B: LeanExecutor (every node process's executor) on a private context."""

import threading
import time
from typing import Any

from helpers import spin_until
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from needle_common.executor import LeanExecutor
from needle_common.guards import InputRejector, SourceGuard
from needle_common.parameters import declare
from needle_common.qos import STATE_QOS

pytestmark = pytest.mark.node


@pytest.fixture
def lean(lean_executor: Any) -> Any:
    return lean_executor


def test_timers_subscriptions_with_info_and_queued_messages_in_order(ros_context: object,
                                                                     lean: Any) -> None:
    node = Node('lean_a', context=ros_context)
    lean.add_node(node)
    got: list[tuple[str, int]] = []
    infos: list[Any] = []
    ticks = [0]
    node.create_timer(0.01, lambda: ticks.__setitem__(0, ticks[0] + 1))
    # depth 50: the 25 messages published at once all stay queued (KEEP_LAST)
    node.create_subscription(String, 'lean/s', lambda m: got.append((m.data, 0)), 50)
    node.create_subscription(String, 'lean/s', lambda m, info: infos.append(info), 50)
    pub = node.create_publisher(String, 'lean/s', 50)
    assert spin_until(lean, lambda: pub.get_subscription_count() == 2)
    for k in range(25):  # more than max_take: queued messages come over several wake-ups
        pub.publish(String(data=str(k)))
    assert spin_until(lean, lambda: len(got) == 25 and len(infos) == 25)
    assert [g[0] for g in got] == [str(k) for k in range(25)]
    seq = [i['publication_sequence_number'] for i in infos]
    assert seq == sorted(seq) and len(set(seq)) == 25
    assert spin_until(lean, lambda: ticks[0] >= 5)
    assert lean.rebuilds >= 1


def test_entities_created_and_destroyed_while_spinning_are_followed(ros_context: object,
                                                                    lean: Any) -> None:
    node = Node('lean_b', context=ros_context)
    lean.add_node(node)
    pub = node.create_publisher(String, 'lean/b', 10)
    spin_until(lean, lambda: False, timeout=0.1)
    before = lean.rebuilds
    got: list[str] = []
    sub = node.create_subscription(String, 'lean/b', lambda m: got.append(m.data), 10)
    assert spin_until(lean, lambda: pub.get_subscription_count() == 1)
    pub.publish(String(data='x'))
    assert spin_until(lean, lambda: got == ['x'])
    assert lean.rebuilds > before
    node.destroy_subscription(sub)
    pub.publish(String(data='y'))
    spin_until(lean, lambda: False, timeout=0.3)
    assert got == ['x']  # destroyed: not called again, and no crash on its handle
    other = Node('lean_b2', context=ros_context)
    hits = [0]
    other.create_timer(0.01, lambda: hits.__setitem__(0, hits[0] + 1))
    lean.add_node(other)
    assert spin_until(lean, lambda: hits[0] >= 3)
    lean.remove_node(other)
    spin_until(lean, lambda: False, timeout=0.1)
    n = hits[0]
    spin_until(lean, lambda: False, timeout=0.2)
    assert hits[0] == n  # removed: its timer no longer runs
    other.destroy_node()


def test_parameter_services_and_a_guard_condition_are_served(ros_context: object,
                                                             lean: Any) -> None:
    node = Node('lean_c', context=ros_context)
    value = declare(node, 'gain', 1.0, 'a gain', lo=0.0, hi=10.0)
    assert value == 1.0
    client_node = Node('lean_c_client', context=ros_context)
    lean.add_node(node)
    lean.add_node(client_node)
    fired = [0]
    gc = node.create_guard_condition(lambda: fired.__setitem__(0, fired[0] + 1))
    gc.trigger()
    assert spin_until(lean, lambda: fired[0] == 1)
    cli = client_node.create_client(SetParameters, '/lean_c/set_parameters')
    assert spin_until(lean, cli.service_is_ready)

    def set_gain(v: float) -> Any:
        req = SetParameters.Request(parameters=[ParameterMsg(
            name='gain', value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                              double_value=v))])
        fut = cli.call_async(req)
        assert spin_until(lean, fut.done)
        return fut.result().results[0]

    assert set_gain(5.0).successful and node.get_parameter('gain').value == 5.0
    refused = set_gain(50.0)
    assert not refused.successful and node.get_parameter('gain').value == 5.0
    node.set_parameters([Parameter('gain', value=2.0)])
    assert node.get_parameter('gain').value == 2.0


def test_matched_events_reach_the_source_guard(ros_context: object, lean: Any) -> None:
    node = Node('lean_d', context=ros_context)
    rejector = InputRejector(node)
    guard = SourceGuard(node, rejector)
    got: list[Any] = []
    guard.subscribe(JointState, 'lean/js', got.append, STATE_QOS)
    feeder = Node('lean_d_feeder', context=ros_context)
    lean.add_node(node)
    lean.add_node(feeder)
    pub = feeder.create_publisher(JointState, 'lean/js', STATE_QOS)
    assert spin_until(lean, lambda: pub.get_subscription_count() == 1)
    pub.publish(JointState(name=['probe'], position=[0.01]))
    assert spin_until(lean, lambda: len(got) == 1)
    assert spin_until(lean, lambda: guard.state('lean/js')[0] == 'trusted')


def test_shutdown_from_another_thread_stops_spin(ros_context: object) -> None:
    ex = LeanExecutor(context=ros_context)
    node = Node('lean_e', context=ros_context)
    ex.add_node(node)
    node.create_timer(0.5, lambda: None)
    spinner = threading.Thread(target=ex.spin)
    spinner.start()
    time.sleep(0.05)  # let it block in its wait (nothing here depends on the timing)
    assert ex.shutdown(timeout_sec=5.0)
    spinner.join(timeout=5.0)
    assert not spinner.is_alive()
    ex.spin_once(timeout_sec=0.0)  # after shutdown: returns at once
    node.destroy_node()


def test_a_coroutine_callback_runs_to_completion(ros_context: object, lean: Any) -> None:
    node = Node('lean_f', context=ros_context)
    lean.add_node(node)
    done: list[str] = []

    async def cb(msg: String) -> None:
        done.append(msg.data)

    node.create_subscription(String, 'lean/f', cb, 10)
    pub = node.create_publisher(String, 'lean/f', 10)
    assert spin_until(lean, lambda: pub.get_subscription_count() == 1)
    pub.publish(String(data='co'))
    assert spin_until(lean, lambda: done == ['co'])


def test_an_exception_in_a_callback_propagates(ros_context: object, lean: Any) -> None:
    node = Node('lean_g', context=ros_context)
    lean.add_node(node)

    def boom() -> None:
        raise RuntimeError('callback failed')

    node.create_timer(0.01, boom)
    with pytest.raises(RuntimeError, match='callback failed'):
        spin_until(lean, lambda: False, timeout=2.0)


def test_polled_subscriptions_wait_for_drain_in_reception_order_without_wake_ups(
        ros_context: object, lean: Any) -> None:
    from needle_common.executor import drain, poll
    from needle_common.qos import polled

    node = Node('lean_poll', context=ros_context)
    lean.add_node(node)
    got: list[str] = []
    sources = SourceGuard(node, InputRejector(node))
    # one guarded (it has a matched-event handler) and one plain polled subscription
    poll(sources.subscribe(String, 'lean/p1', lambda m: got.append('1:' + m.data),
                           polled(STATE_QOS)))
    poll(node.create_subscription(String, 'lean/p2', lambda m: got.append('2:' + m.data),
                                  polled(STATE_QOS)))
    pub1 = node.create_publisher(String, 'lean/p1', STATE_QOS)
    pub2 = node.create_publisher(String, 'lean/p2', STATE_QOS)
    assert spin_until(lean, lambda: pub1.get_subscription_count() == 1
                      and pub2.get_subscription_count() == 1)
    spin_until(lean, lambda: sources.state('lean/p1')[0] == 'trusted', timeout=2.0)
    sent = []
    for k in range(20):  # interleaved across the two topics
        (pub1 if k % 2 == 0 else pub2).publish(String(data=str(k)))
        sent.append(('1:' if k % 2 == 0 else '2:') + str(k))
        time.sleep(0.002)  # distinct reception times
    wakeups = lean.wakeups
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        lean.spin_once(timeout_sec=0.5)
    assert got == []  # not taken by the executor
    # the waiting messages do not wake the process: only the 0.1 s polls of the slow set
    assert lean.wakeups - wakeups <= 10
    assert drain(node) == 20
    assert got == sent  # reception order across the subscriptions
    assert drain(node) == 0


def test_polled_subscription_under_rclpy_executor_is_an_ordinary_one(ros_context: object,
                                                                      executor: Any) -> None:
    from needle_common.executor import drain, poll

    node = Node('rclpy_poll', context=ros_context)
    executor.add_node(node)
    got: list[str] = []
    poll(node.create_subscription(String, 'rclpy/p', lambda m: got.append(m.data), 10))
    pub = node.create_publisher(String, 'rclpy/p', 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() == 1)
    pub.publish(String(data='a'))
    assert spin_until(executor, lambda: got == ['a'])
    assert drain(node) == 0
