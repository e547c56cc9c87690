"""
Stand-in tracker for launcher tests: joint_states in, tracking/tip out (y = 1 mm).

Publishing only after it has received joint states shows that a graph spanning two launcher
processes works.  ``best_effort_status:=true`` adds a BEST_EFFORT publisher on robot/status,
one the recorder's RELIABLE contract subscription cannot match.
"""

from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from needle_common.node import run_node
from needle_common.qos import SENSOR_QOS, STATE_QOS


class FakeTracker(Node):
    def __init__(self) -> None:
        super().__init__('fake_tracker')
        self.pub = self.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
        if self.declare_parameter('best_effort_status', False, ParameterDescriptor(
                description='also publish robot/status BEST_EFFORT')).value:
            self.status_pub = self.create_publisher(String, 'robot/status', SENSOR_QOS)
        self.create_subscription(JointState, 'robot/joint_states', self.on_joints, STATE_QOS)

    def on_joints(self, msg: JointState) -> None:
        pos = dict(zip(msg.name, msg.position))
        out = PointStamped()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = 'tissue'
        out.point.x = float(pos.get('insertion', 0.0))
        out.point.y = 0.001
        self.pub.publish(out)


def main() -> None:
    run_node(FakeTracker)


if __name__ == '__main__':
    main()
