"""
Tier B: the robot driver's fail-safe hold/resume policy after a watchdog halt.

Default (``watchdog_auto_resume`` false): a tracking loss halts the insertion and latches; the
driver resumes only on ``robot/stop`` false while the inputs are fresh (a request with a stale
input is refused and said so on robot/status); with ``watchdog_hold_timeout_s`` the run ends
after that long on hold.  ``watchdog_auto_resume:=true`` resumes once the inputs are fresh.
"""

from typing import Any

from geometry_msgs.msg import PointStamped
from helpers import activate_driver, spin_until, wait_for_publishers, wait_for_subscribers
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String

from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_robot.robot_driver_node import RobotDriverNode

pytestmark = pytest.mark.node


class Rig:
    """A driver with a probe publishing tips and stop, recording status and joint states."""

    def __init__(self, ctx: Any, ex: Any, **params: Any) -> None:
        import rclpy

        over = [Parameter('tracking_timeout_s', value=0.3),
                Parameter('command_timeout_s', value=0.0)]
        over += [Parameter(k, value=v) for k, v in params.items()]
        self.driver = RobotDriverNode(context=ctx, parameter_overrides=over)
        self.probe = rclpy.create_node('policy_probe', context=ctx)
        self.ex = ex
        ex.add_node(self.driver)
        ex.add_node(self.probe)
        self.status: list[str] = []
        self.joints: list[JointState] = []
        s1 = self.probe.create_subscription(String, 'robot/status',
                                            lambda m: self.status.append(m.data), STATE_QOS)
        s2 = self.probe.create_subscription(JointState, 'robot/joint_states', self.joints.append,
                                            STATE_QOS)
        self.tip = self.probe.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
        self.stop = self.probe.create_publisher(Bool, 'robot/stop', STATE_QOS)
        assert wait_for_publishers(ex, s1) and wait_for_publishers(ex, s2)
        assert wait_for_subscribers(ex, self.tip) and wait_for_subscribers(ex, self.stop)
        # a lifecycle node: activated once its tip publisher (the probe) is trusted
        assert spin_until(ex, lambda: self.driver.guard.trusted('tracking/tip'))
        activate_driver(self.driver)

    def depth(self) -> float:
        return self.joints[-1].position[0] if self.joints else 0.0

    def spin(self, cond: Any, tips: bool, timeout: float = 10.0) -> bool:
        def step() -> bool:
            if tips:
                msg = PointStamped()
                msg.header.stamp = self.driver.get_clock().now().to_msg()
                self.last_tip_ns = self.driver.get_clock().now().nanoseconds
                msg.point.x = self.depth()
                self.tip.publish(msg)
            return cond()
        return spin_until(self.ex, step, timeout=timeout)

    def held_depth(self, tips: bool) -> float:
        """Depth once a few more joint states arrived (status and joints may cross)."""
        n = len(self.joints)
        assert self.spin(lambda: len(self.joints) > n + 5, tips=tips)
        return self.depth()

    def last(self, text: str) -> bool:
        return bool(self.status) and text in self.status[-1]


def test_tracking_loss_latches_until_told_and_safe(ros_context: Any, executor: Any) -> None:
    r = Rig(ros_context, executor)
    assert r.spin(lambda: r.last('running') and len(r.joints) > 20 and r.depth() > 0.0,
                  tips=True)
    # tracking lost: halted, holding, says why
    n_moving = len(r.joints)
    assert r.spin(lambda: r.last('halted: tracking lost'), tips=False)
    assert 'holding until robot/stop false' in r.status[-1]
    assert r.driver.latched.startswith('tracking lost')
    held = r.held_depth(tips=False)
    stopped = next(m for m in r.joints[n_moving:] if m.velocity[0] == 0.0)
    t_stop = stopped.header.stamp.sec * 10 ** 9 + stopped.header.stamp.nanosec
    print(f'\nlast tip -> zero insertion velocity {(t_stop - r.last_tip_ns) * 1e-9:.3f} s '
          '(tracking_timeout_s 0.3, driver clock)')
    # a resume request while the tracker is still silent is refused, and said so
    r.stop.publish(Bool(data=False))
    assert r.spin(lambda: r.last('resume refused: tracking lost'), tips=False)
    # tracking back: still held (no automatic resume), the status says it may resume now
    assert r.spin(lambda: r.last('inputs fresh, send robot/stop false'), tips=True)
    n = len(r.joints)
    assert r.spin(lambda: len(r.joints) > n + 20, tips=True)
    assert all(m.position[0] == held for m in r.joints[n:])
    assert all(m.velocity[0] == 0.0 for m in r.joints[n:])
    # told and safe: resumes
    r.stop.publish(Bool(data=False))
    assert r.spin(lambda: r.last('running') and r.depth() > held, tips=True)
    assert r.driver.latched == ''


def test_hold_timeout_ends_the_run(ros_context: Any, executor: Any) -> None:
    r = Rig(ros_context, executor, watchdog_hold_timeout_s=0.5)
    assert r.spin(lambda: r.last('running') and r.depth() > 0.0, tips=True)
    assert r.spin(lambda: r.last('ended: held 0.5 s after tracking lost'), tips=False)
    held = r.held_depth(tips=False)
    # fresh inputs and a resume request: the run stays ended
    assert r.spin(lambda: len(r.joints) > 0 and r.driver.sim.time_s > 0, tips=True)
    r.stop.publish(Bool(data=False))
    n = len(r.joints)
    assert r.spin(lambda: len(r.joints) > n + 30, tips=True)
    assert r.last('ended: ')
    assert all(m.position[0] == held for m in r.joints[n:])


def test_auto_resume_option_resumes_on_fresh_inputs(ros_context: Any, executor: Any) -> None:
    r = Rig(ros_context, executor, watchdog_auto_resume=True)
    assert r.spin(lambda: r.last('running') and r.depth() > 0.0, tips=True)
    assert r.spin(lambda: r.last('halted: tracking lost'), tips=False)
    assert 'holding' not in r.status[-1]
    held = r.held_depth(tips=False)
    assert r.spin(lambda: r.last('running') and r.depth() > held, tips=True)


def test_operator_stop_holds_without_watchdog(ros_context: Any, executor: Any) -> None:
    r = Rig(ros_context, executor)
    assert r.spin(lambda: r.last('running') and r.depth() > 0.0, tips=True)
    r.stop.publish(Bool(data=True))
    assert r.spin(lambda: r.last('halted: stop requested'), tips=True)
    held = r.held_depth(tips=True)
    r.stop.publish(Bool(data=False))
    assert r.spin(lambda: r.last('running') and r.depth() > held, tips=True)
