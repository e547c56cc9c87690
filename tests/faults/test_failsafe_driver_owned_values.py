"""
Tier B: the values the driver owns reach the nodes that use them (issue 24).

The driver publishes its insertion speed (``robot/insertion_speed``, latched, again after a
change through the lifecycle) and the flips it executed (``robot/flips``, latched); the
predictor and the nmpc declare no speed of their own and take the driver's, a change included.
"""

from typing import Any

from driver_rig import DriverRig
from faults_nodes import make_node, record_reasons
from helpers import spin_until, wait_for_subscribers
import pytest
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_msgs.msg import Float64, Float64MultiArray

from needle_common.qos import LATCHED_QOS

pytestmark = pytest.mark.node

SPEED = 'robot/insertion_speed'
OK = TransitionCallbackReturn.SUCCESS


def test_the_driver_publishes_its_speed_and_its_executed_flips(ros_context: Any,
                                                               executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    listener = r._node('owned_probe')
    speeds: list[float] = []
    flips: list[list[float]] = []
    listener.create_subscription(Float64, SPEED, lambda m: speeds.append(m.data), LATCHED_QOS)
    listener.create_subscription(Float64MultiArray, 'robot/flips',
                                 lambda m: flips.append(list(m.data)), LATCHED_QOS)
    assert r.spin(lambda: bool(speeds and flips))  # latched: a late joiner gets both
    assert speeds[-1] == pytest.approx(0.002) and flips[-1] == []
    # a safety setting changes only through the lifecycle (issue 25): the speed is published
    # again at the configure that applies it, clamped to max_speed_mps (the speed it really
    # inserts at)
    for name, value, published in (('insertion_speed_mps', 0.003, 0.003),
                                   ('max_speed_mps', 0.0025, 0.0025)):
        d = r.driver
        assert d.trigger_deactivate() == OK and d.trigger_cleanup() == OK
        assert d.set_parameters([Parameter(name, value=value)])[0].successful
        r.activate()
        assert r.spin(lambda p=published: speeds[-1] == pytest.approx(p))
    # a flip the driver executes is published, at the depth it was executed for
    assert r.spin(lambda: r.running(1e-3))
    r.plan = [r.depth() + 1.5e-3]
    assert r.spin(lambda: len(r.driver.sim.executed_flips) == 1)
    assert r.spin(lambda: flips[-1] == list(r.driver.sim.executed_flips))
    assert flips[-1] == pytest.approx(r.plan)


@pytest.mark.parametrize('kind', ['nmpc', 'predictor'])
def test_the_predictor_and_the_nmpc_take_the_drivers_speed(kind: str, ros_context: Any,
                                                           executor: Any) -> None:
    node = make_node(kind, ros_context)
    executor.add_node(node)
    assert not node.has_parameter('insertion_speed_mps')  # one owner: the driver
    reasons = record_reasons(node)
    from rclpy.node import Node

    driver = Node('robot_driver', context=ros_context)  # stands in for the driver's publisher
    executor.add_node(driver)
    pub = driver.create_publisher(Float64, SPEED, LATCHED_QOS)
    assert wait_for_subscribers(executor, pub)

    def speed() -> float:
        if kind == 'predictor':
            return node._speed
        return node.controller.config.problem.speed_mps  # applied by the solver thread's step
    assert speed() == pytest.approx(0.002)  # nominal until the driver's arrives
    pub.publish(Float64(data=0.0035))
    assert spin_until(executor, lambda: speed() == pytest.approx(0.0035))
    pub.publish(Float64(data=0.0))  # stopped: not a speed to plan with, kept and said
    assert spin_until(executor, lambda: any(t == SPEED for t, _ in reasons))
    assert speed() == pytest.approx(0.0035)
    # faster than the driver can command (its max_speed_mps range): refused, the speed kept
    n = sum(t == SPEED for t, _ in reasons)
    pub.publish(Float64(data=0.088))
    assert spin_until(executor, lambda: sum(t == SPEED for t, _ in reasons) > n)
    assert '0.05' in [r for t, r in reasons if t == SPEED][-1]
    assert speed() == pytest.approx(0.0035)
