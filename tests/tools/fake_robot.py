"""
Stand-in robot for launcher tests: publishes robot/joint_states with the insertion advancing.

Run as ``python -m fake_robot --ros-args --params-file ...`` (tests/tools on PYTHONPATH).  Reads
the common scenario parameters ``insertion_speed_mps`` and ``max_depth_m``; flips the bevel
(rotation += pi) every 10 mm so the launcher's rotation count has something to count.  Like
robot_driver, ``hold_until_subscribers`` (set by the launcher when this is its hold node) holds
the insertion at 0 until robot/joint_states has that many subscribers.
"""

import math
import time

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from needle_common.node import run_node
from needle_common.qos import STATE_QOS


class FakeRobot(Node):
    def __init__(self) -> None:
        super().__init__('fake_robot')
        self.speed = self.declare_parameter(
            'insertion_speed_mps', 0.002, ParameterDescriptor(description='m/s')).value
        self.max_depth = self.declare_parameter(
            'max_depth_m', 0.14, ParameterDescriptor(description='m')).value
        self.hold_subs = self.declare_parameter(
            'hold_until_subscribers', 0,
            ParameterDescriptor(description='hold at 0 until this many subscribers')).value
        self.pub = self.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
        self.t0: float | None = None
        self.create_timer(0.02, self.step)

    def step(self) -> None:
        if self.t0 is None and self.pub.get_subscription_count() >= self.hold_subs:
            self.t0 = time.monotonic()
            self.get_logger().info(f'{self.pub.get_subscription_count()} subscribers of '
                                   'robot/joint_states: insertion starts')
        elapsed = 0.0 if self.t0 is None else time.monotonic() - self.t0
        depth = min(self.max_depth, self.speed * elapsed)
        msg = JointState(name=['insertion', 'rotation', 'probe'])
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.position = [depth, math.pi * math.floor(depth / 0.01), depth]
        self.pub.publish(msg)


def main() -> None:
    run_node(FakeRobot)


if __name__ == '__main__':
    main()
