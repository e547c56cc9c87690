"""
Tier B, issue 16 line 1: the driver is armed from the start.

No stage moves until every required input has arrived: with no tracker and no controller the
insertion stays at 0 and robot/status names both; a late controller means waiting at 0; a
late first tip means waiting at ``first_tip_depth_m`` (the needle must pass the image plane,
``probe_offset_m`` behind the tip, to be seen); under ``use_sim_time`` no /clock means no
cycle and the status says so.  Real RobotDriverNode in-process, probe nodes around it.
"""

from typing import Any

from driver_rig import DriverRig
from helpers import activate_driver, spin_until
import pytest

pytestmark = pytest.mark.node

NOBODY = 'waiting: no tracking/tip yet (no trusted publisher); no mpc/command yet'


def test_no_tracker_and_no_controller_no_motion_and_the_status_names_them(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracker=False, controller=False)
    assert r.spin(lambda: len(r.joints) >= 150)  # 1.5 s of driver cycles
    assert all(m.position[0] == 0.0 and m.velocity[0] == 0.0 for m in r.joints)
    assert r.last_status() == NOBODY
    assert {s for _, s in r.status} == {NOBODY}
    assert any(line.startswith('waiting: no tracking/tip yet') for line in r.driver.log_lines)


def test_a_late_controller_means_waiting_at_zero_then_the_insertion_starts(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracker=True, controller=False)
    r.spin_for(1.5)  # tips arrive, no plan: 1.5 s (driver clock), command_timeout_s 2
    assert all(m.position[0] == 0.0 for m in r.joints) and r.joints
    assert r.last_status() == 'waiting: no mpc/command yet'
    r.start_controller()
    assert r.spin(lambda: r.running(1e-4))
    assert any('every required input has arrived' in s for s in r.driver.log_lines)


def test_a_late_first_tip_means_waiting_at_the_first_tip_depth(ros_context: Any,
                                                                executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracker=True, controller=True)
    r.feed_tips = False  # a tracker is matched (trusted) but sees no needle yet
    first = 2e-3  # first_tip_depth_m (default)
    held = 'waiting: no tracking/tip yet (held at 2.0 mm until the first tip)'
    assert r.spin(lambda: r.last_status() == held)
    n = len(r.joints)
    r.spin_for(1.0)
    # at most one control step of travel past the limit (2 mm/s x 10 ms), then held
    assert max(m.position[0] for m in r.joints) <= first + 2e-3 * 0.01 + 1e-12
    assert all(m.velocity[0] == 0.0 for m in r.joints[n + 1:])
    r.feed_tips = True
    assert r.spin(lambda: r.running(first + 1e-4))


def test_under_sim_time_no_clock_means_no_cycle_and_the_status_says_so(
        ros_context: Any, executor: Any) -> None:
    import rclpy
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from needle_common.qos import STATE_QOS
    from needle_robot.robot_driver_node import RobotDriverNode

    driver = RobotDriverNode(context=ros_context, parameter_overrides=[
        Parameter('use_sim_time', value=True),
        Parameter('activation_requires_inputs', value=False)])
    activate_driver(driver)  # a lifecycle node: active and armed, no input yet
    probe = rclpy.create_node('status_probe', context=ros_context)
    executor.add_node(driver)
    executor.add_node(probe)
    got: list[str] = []
    joints: list[JointState] = []
    probe.create_subscription(String, 'robot/status', lambda m: got.append(m.data), STATE_QOS)
    probe.create_subscription(JointState, 'robot/joint_states', joints.append, STATE_QOS)
    want = 'waiting: no /clock yet; ' + NOBODY[len('waiting: '):]
    assert spin_until(executor, lambda: len(got) >= 2, timeout=10.0)  # the 1 Hz heartbeat
    assert set(got) == {want}
    assert driver.sim.time_s == 0.0 and driver.sim.sample.insertion == 0.0 and not joints
