"""Tier B: the three nodes in-process on a private context."""

import math

from geometry_msgs.msg import PointStamped, PoseArray
from helpers import activate_driver, spin_until, wait_for_publishers, wait_for_subscribers
import pytest
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_robot.robot_driver_node import RobotDriverNode
from needle_sim.conversions import image_from_msg
from needle_sim.plant_node import PlantNode
from needle_sim.us_sim_node import UsSimNode

pytestmark = pytest.mark.node


def test_driver_publishes_joints_obeys_stop_and_rejects_nan(ros_context, executor) -> None:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    # no watchdog: the driver moves without a tracker and a controller (bench use)
    driver = RobotDriverNode(context=ros_context, parameter_overrides=[
        Parameter('watchdog_enabled', value=False)])
    activate_driver(driver)  # a lifecycle node
    probe = Node('probe_driver', context=ros_context)
    executor.add_node(driver)
    executor.add_node(probe)
    joints, status = [], []
    sub = probe.create_subscription(JointState, 'robot/joint_states', joints.append, STATE_QOS)
    probe.create_subscription(String, 'robot/status', lambda m: status.append(m.data),
                              STATE_QOS)
    stop_pub = probe.create_publisher(Bool, 'robot/stop', STATE_QOS)
    cmd_pub = probe.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
    assert wait_for_publishers(executor, sub)
    assert spin_until(executor, lambda: len(joints) > 20 and joints[-1].position[0] > 0.0)
    assert list(joints[-1].name) == ['insertion', 'rotation', 'probe']
    assert wait_for_subscribers(executor, stop_pub) and wait_for_subscribers(executor, cmd_pub)
    cmd_pub.publish(Float64MultiArray(data=[math.nan]))
    assert spin_until(executor, lambda: driver.rejected == 1)
    stop_pub.publish(Bool(data=True))
    # (the status also names the refused plan: '...; plan refused: flip 1 of 1 is not finite')
    assert spin_until(executor, lambda: bool(status)
                      and status[-1].startswith('halted: stop requested'))
    n = len(joints)
    assert spin_until(executor, lambda: len(joints) > n + 10)
    held = [m.position[0] for m in joints[n + 2:]]
    assert max(held) == min(held)


def test_watchdog_halts_driver_when_controller_silent(ros_context, executor) -> None:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    driver = RobotDriverNode(context=ros_context, parameter_overrides=[
        Parameter('command_timeout_s', value=0.3),
        Parameter('activation_requires_inputs', value=False)])
    activate_driver(driver)  # a lifecycle node, armed: no tracker here
    probe = Node('probe_wd', context=ros_context)
    executor.add_node(driver)
    executor.add_node(probe)
    status = []
    probe.create_subscription(String, 'robot/status', lambda m: status.append(m.data),
                              STATE_QOS)
    cmd_pub = probe.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
    assert wait_for_subscribers(executor, cmd_pub)
    cmd_pub.publish(Float64MultiArray(data=[]))  # arms the watchdog, then silence
    assert spin_until(executor, lambda: bool(status) and 'controller silent' in status[-1])
    assert driver.sim.halted


def test_plant_and_us_sim_chain_publish_truth_and_frames(ros_context, executor) -> None:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    driver = RobotDriverNode(context=ros_context, parameter_overrides=[
        Parameter('watchdog_enabled', value=False)])
    activate_driver(driver)  # a lifecycle node
    plant = PlantNode(context=ros_context)
    us = UsSimNode(context=ros_context)
    probe = Node('probe_chain', context=ros_context)
    for node in (driver, plant, us, probe):
        executor.add_node(node)
    tips, shapes, images, truths = [], [], [], []
    probe.create_subscription(PointStamped, 'sim/tip_truth', tips.append, SENSOR_QOS)
    probe.create_subscription(PoseArray, 'sim/needle_shape', shapes.append, STATE_QOS)
    probe.create_subscription(Image, 'us/image_raw', images.append, SENSOR_QOS)
    probe.create_subscription(PointStamped, 'sim/us_truth', truths.append, SENSOR_QOS)
    assert spin_until(executor, lambda: len(tips) > 5 and len(shapes) > 2, timeout=20.0)
    assert tips[-1].point.x > 0.0 and tips[-1].header.frame_id == 'tissue'
    assert spin_until(executor, lambda: len(images) > 3 and len(truths) > 3, timeout=20.0)
    img = image_from_msg(images[-1])
    assert img.shape == (480, 640) and images[-1].header.frame_id == 'us_probe'
    stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in images}
    assert any((t.header.stamp.sec, t.header.stamp.nanosec) in stamps for t in truths)
    # the probe plane starts 1 mm behind the entry point: the needle shows after ~0.5 s
    assert spin_until(executor, lambda: any(math.isfinite(t.point.x) for t in truths),
                      timeout=20.0)
    visible = [t for t in truths if math.isfinite(t.point.x)]
    assert abs(visible[-1].point.y - 240.0) < 1.0
    bad = JointState(name=['insertion'], position=[math.inf])
    pub = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_subscribers(executor, pub, count=2)
    pub.publish(bad)
    assert spin_until(executor, lambda: plant.rejected >= 1 and us.rejected >= 1)
