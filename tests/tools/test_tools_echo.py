"""needle_tools.echo: field-by-field formatting, echo/list of a live topic, hz statistics."""

import os
import subprocess
import sys

from geometry_msgs.msg import PointStamped, Pose, PoseArray
from helpers import spin_until
import pytest
from sensor_msgs.msg import JointState

from needle_common.qos import SENSOR_QOS
from needle_tools.echo import format_message, format_sequence, hz_stats

pytestmark = pytest.mark.graph


def test_format_message_nested_and_shortened():
    msg = JointState(name=['insertion', 'rotation'], position=[0.5, 1.0, 2.0, 3.0, 4.0])
    msg.header.frame_id = 'tissue'
    lines = format_message(msg, truncate=3)
    assert lines[:5] == ['header:', '  stamp:', '    sec: 0', '    nanosec: 0',
                         '  frame_id: tissue']
    assert "position: [0.5, 1.0, 2.0, '...']" in lines
    assert 'velocity: []' in lines
    assert format_sequence(list(range(10)), 3) == "[0, 1, 2, '...']"
    poses = PoseArray()
    poses.poses = [Pose(), Pose()]
    poses.poses[1].position.x = 0.25
    text = '\n'.join(format_message(poses))
    assert '- position:\n    x: 0.0' in text
    assert '    x: 0.25' in text


def test_hz_stats():
    rate, lo, hi, std = hz_stats([0.0, 0.1, 0.2, 0.35])
    assert rate == pytest.approx(1 / (0.35 / 3))
    assert (lo, hi) == pytest.approx((0.1, 0.15))
    assert std > 0
    assert hz_stats([1.0]) is None


def _run_while_publishing(executor, pub, msg, cmd):
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.echo'] + cmd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ)
    try:
        # publish at ~20 Hz until the echo process has what it needs and exits
        def done() -> bool:
            pub.publish(msg)
            return proc.poll() is not None
        assert spin_until(executor, done, timeout=60.0, step=0.05)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return out


def test_echo_list_and_hz_of_live_topic(ros_context, executor, ros_domain_id):
    import rclpy

    assert os.environ['ROS_DOMAIN_ID'] == str(ros_domain_id)
    node = rclpy.create_node('echo_source', context=ros_context)
    executor.add_node(node)
    pub = node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    msg = PointStamped()
    msg.header.frame_id = 'tissue'
    msg.point.x = 0.0125
    msg.point.y = -0.0003
    out = _run_while_publishing(executor, pub, msg, ['echo', 'tracking/tip', '--count', '2'])
    assert out.count('---') == 2
    assert '  frame_id: tissue\npoint:\n  x: 0.0125\n  y: -0.0003\n  z: 0.0\n---' in out
    out = _run_while_publishing(executor, pub, msg, ['list', '-t', '--spin-time', '30',
                                                     '--wait-for', 'tracking/tip'])
    assert '/tracking/tip [geometry_msgs/msg/PointStamped]' in out.splitlines()
    out = _run_while_publishing(executor, pub, msg, ['hz', '/tracking/tip', '--count', '2'])
    assert 'average rate:' in out and 'std dev:' in out


def test_echo_times_out_on_missing_topic(ros_domain_id):
    out = subprocess.run([sys.executable, '-m', 'needle_tools.echo', 'echo', '/no/such/topic',
                          '--timeout', '0.5'], capture_output=True, text=True, timeout=60,
                         env=os.environ)
    assert out.returncode == 1
    assert 'topic /no/such/topic did not appear within 0.5 s' in out.stderr
