"""The verbs' ROS-free parts: messages from YAML values, bandwidth text, descriptor text."""

from geometry_msgs.msg import PointStamped, PoseArray
import pytest
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray

from needle_tools.ros_cli import bw_text, coerce, describe_text, fill_message, parse_value

pytestmark = pytest.mark.core


def test_messages_of_every_type_the_project_publishes_fill_from_yaml() -> None:
    assert fill_message(Bool(), parse_value('{data: false}', None)).data is False
    assert fill_message(Bool(), parse_value('true', None)).data is True  # one-field message
    cmd = fill_message(Float64MultiArray(), parse_value('{data: [0.05, 1]}', None))
    assert list(cmd.data) == [0.05, 1.0]
    js = fill_message(JointState(), parse_value(
        '{name: [insertion, rotation], position: [0.01, 3], velocity: [0.002, 0]}', None))
    assert list(js.name) == ['insertion', 'rotation'] and list(js.position) == [0.01, 3.0]
    tip = fill_message(PointStamped(), parse_value(
        '{header: {frame_id: tissue, stamp: {sec: 3, nanosec: 5}}, point: {x: 0.05, y: 1}}',
        None))
    assert (tip.header.frame_id, tip.header.stamp.sec, tip.point.y) == ('tissue', 3, 1.0)
    poses = fill_message(PoseArray(), parse_value(
        '{header: {frame_id: tissue}, poses: [{position: {x: 0.01}}, {position: {x: 0.02}}]}',
        None))
    assert [p.position.x for p in poses.poses] == [0.01, 0.02]


@pytest.mark.parametrize('cls, text, message', [
    (Bool, '{dta: false}', 'dta: no such field (fields: data)'),
    (PointStamped, '{point: {w: 1}}', 'point.w: no such field (fields: x, y, z)'),
    (PointStamped, '3', 'PointStamped: expected a mapping of header, point, got 3'),
])
def test_a_value_the_type_does_not_take_is_named(cls, text, message) -> None:
    with pytest.raises(ValueError) as exc:
        fill_message(cls(), parse_value(text, None))
    assert str(exc.value) == message


def test_bandwidth_and_descriptor_text() -> None:
    assert bw_text([(0.0, 100)]) is None
    assert bw_text([(0.0, 1000), (1.0, 2000), (2.0, 3000)]) == (
        '2.50 KB/s from 3 messages\n\tMessage size mean: 2.00 KB min: 1.00 KB max: 3.00 KB')
    d = ParameterDescriptor(name='period_s', type=3, description='solve period [s]',
                            read_only=True, floating_point_range=[
                                FloatingPointRange(from_value=0.01, to_value=30.0)])
    assert describe_text(d) == ['Parameter name: period_s', '  Type: double',
                                '  Description: solve period [s]', '  Constraints:',
                                '    Read only: true', '    Min value: 0.01',
                                '    Max value: 30']
    assert coerce(2, 3) == 2.0 and isinstance(coerce(2, 3), float)
    assert coerce(2, 2) == 2 and coerce([1, 2.5], 8) == [1.0, 2.5]
