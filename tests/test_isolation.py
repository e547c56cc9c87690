"""The test isolation itself: private contexts, own domain id, pub/sub inside one test."""

import os

from helpers import spin_until, wait_for_subscribers
import pytest
from std_msgs.msg import Float64

pytestmark = pytest.mark.node


def test_domain_id_and_discovery_range(ros_domain_id: int) -> None:
    assert 1 <= ros_domain_id <= 101
    assert os.environ['ROS_DOMAIN_ID'] == str(ros_domain_id)
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_private_context_pub_sub(ros_context: object, executor: object) -> None:
    import rclpy

    node = rclpy.create_node('isolation_probe', context=ros_context)
    executor.add_node(node)
    got: list[float] = []
    node.create_subscription(Float64, 'probe', lambda m: got.append(m.data), 10)
    pub = node.create_publisher(Float64, 'probe', 10)
    assert wait_for_subscribers(executor, pub)
    pub.publish(Float64(data=1.5))
    assert spin_until(executor, lambda: bool(got))
    assert got == [1.5]


def _threads() -> int:
    return len(os.listdir('/proc/self/task'))


def test_a_node_whose_init_raised_goes_with_its_context(ros_domain_id: int) -> None:
    """A refused start leaves a half-built node in a reference cycle; close_context ends it."""
    import gc
    import weakref

    from conftest import close_context
    import rclpy
    from rclpy.context import Context
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.parameter import Parameter

    from needle_robot.robot_driver_node import RobotDriverNode

    gc.collect()
    before = _threads()
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    made: list[weakref.ref] = []

    class Probe(RobotDriverNode):
        def __init__(self, **kw: object) -> None:
            made.append(weakref.ref(self))
            super().__init__(**kw)

    gc.disable()  # nothing collects it before close_context does (as between two tests)
    try:
        with pytest.raises(InvalidParameterValueException, match='publish_rate_hz'):
            Probe(context=ctx, parameter_overrides=[Parameter('publish_rate_hz', value=-1.0)])
        assert made and made[0]() is not None  # the half-built lifecycle node lives on
        assert _threads() > before  # and with it the context's DDS participant
        close_context(ctx)
    finally:
        gc.enable()
    assert made[0]() is None
    assert _threads() <= before
