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
