"""
A real RobotDriverNode in-process with probe nodes around it (the fail-safe driver tests).

``DriverRig`` starts the driver and, as separate nodes (so each has its own graph name): a
``tracker`` publishing tips where the image plane cuts the needle (x = the probe joint), a
``nmpc`` publishing plans (a heartbeat), an ``operator`` publishing robot/stop, and a recorder
of robot/status and robot/joint_states.  Optionally a ``sim_clock`` publishing /clock (the
driver then runs on ``use_sim_time``).  Everything waits on matched counts, never on fixed
sleeps.  Times are the driver's clock (ns), the clock its joint samples are stamped with.

The driver is a lifecycle node: the rig configures and activates it once its probes are matched
(``activate`` False leaves it unconfigured).  Without a tracker or a controller at the start
the rig sets ``activation_requires_inputs`` false (unless given), so the driver is active and
armed and its start wait is what the test sees.
"""

from typing import Any, Callable, Optional

from geometry_msgs.msg import PointStamped
from helpers import activate_driver, spin_until, wait_for_publishers, wait_for_subscribers
import rclpy
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from needle_common.conversions import ns_to_stamp, stamp_to_ns
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_robot.robot_driver_node import RobotDriverNode

CYCLE_S = 0.01  # the driver's control period (publish_rate_hz 100)


class DriverRig:
    """
    The driver and its probes.

    Parameters
    ----------
    ctx, ex : the test's rclpy context and executor.
    tracker, controller : start the tip / plan publishers.
    sim_clock : publish /clock (the driver gets ``use_sim_time``), starting at 100 s.
    params : driver parameter overrides.

    """

    def __init__(self, ctx: Any, ex: Any, tracker: bool = True, controller: bool = True,
                 sim_clock: bool = False, activate: bool = True, **params: Any) -> None:
        self.ctx = ctx
        self.ex = ex
        if not (tracker and controller):
            params.setdefault('activation_requires_inputs', False)
        over = [Parameter(k, value=v) for k, v in params.items()]
        if sim_clock:
            over.append(Parameter('use_sim_time', value=True))
        self.clock_ns = 100 * 10 ** 9
        self.clock_pub = None
        if sim_clock:
            self.clock_node = self._node('sim_clock')
            self.clock_pub = self.clock_node.create_publisher(Clock, '/clock', 10)
        self.driver = RobotDriverNode(context=ctx, parameter_overrides=over)
        ex.add_node(self.driver)
        self.rec = self._node('recorder_probe')
        self.status: list[tuple[int, str]] = []  # (driver ns at receipt, text)
        self.joints: list[JointState] = []
        s1 = self.rec.create_subscription(
            String, 'robot/status',
            lambda m: self.status.append((self.now_ns(), m.data)), STATE_QOS)
        s2 = self.rec.create_subscription(JointState, 'robot/joint_states', self.joints.append,
                                          STATE_QOS)
        self.operator = self._node('operator')
        self.stop_pub = self.operator.create_publisher(Bool, 'robot/stop', STATE_QOS)
        self.tip_pub = self.cmd_pub = None
        self.tracker_node = self.nmpc_node = None
        if tracker:
            self.start_tracker()
        if controller:
            self.start_controller()
        self.plan: list[float] = []
        self.tip_y = 0.0
        self.tip_dx = 0.0
        self.feed_tips = tracker
        self.feed_plans = controller
        self.last_tip_ns = 0
        self.last_plan_ns = 0
        self._plan_every_ns = 100_000_000
        if sim_clock:
            assert wait_for_subscribers(ex, self.clock_pub)
            self.tick_clock()
        assert wait_for_publishers(ex, s1) and wait_for_publishers(ex, s2)
        assert wait_for_subscribers(ex, self.stop_pub)
        if activate:
            self.activate()

    def activate(self) -> None:
        """
        Configure and activate the driver once its input probes are trusted.

        The statuses of the unconfigured driver are dropped: the first one published once
        active is waited for (one writer delivers in order, so none older comes after it).
        """
        d = self.driver
        for topic, pub in (('tracking/tip', self.tip_pub), ('mpc/command', self.cmd_pub)):
            if pub is not None:
                assert spin_until(self.ex, lambda t=topic: d.guard.state(t)[0] == 'trusted')
        activate_driver(d)

        def active_status() -> bool:
            self.tick_clock()
            return any(not s.startswith(('unconfigured', 'inactive')) for _, s in self.status)
        assert spin_until(self.ex, active_status, step=0.01)
        first = next(i for i, (_, s) in enumerate(self.status)
                     if not s.startswith(('unconfigured', 'inactive')))
        del self.status[:first]

    def now_ns(self) -> int:
        """The driver clock (ns)."""
        # (the code before issue 16 had no public now_ns: the before/after check runs these
        # tests against it too)
        return getattr(self.driver, 'now_ns', self.driver._stamp_clock_ns)()

    def _node(self, name: str) -> Any:
        node = rclpy.create_node(name, context=self.ctx)
        self.ex.add_node(node)
        return node

    # -- probes ---------------------------------------------------------------------------------
    def start_tracker(self, name: str = 'tracker') -> Any:
        self.tracker_node = self._node(name)
        self.tip_pub = self.tracker_node.create_publisher(PointStamped, 'tracking/tip',
                                                          SENSOR_QOS)
        assert wait_for_subscribers(self.ex, self.tip_pub)
        self.feed_tips = True
        return self.tip_pub

    def stop_tracker(self) -> None:
        self.tracker_node.destroy_publisher(self.tip_pub)
        self.tip_pub = None
        self.feed_tips = False
        sub = next(s for s in self.driver.subscriptions if s.topic_name == '/tracking/tip')
        assert spin_until(self.ex, lambda: sub.get_publisher_count() == 0)

    def start_controller(self) -> None:
        self.nmpc_node = self._node('nmpc')
        self.cmd_pub = self.nmpc_node.create_publisher(Float64MultiArray, 'mpc/command',
                                                       STATE_QOS)
        assert wait_for_subscribers(self.ex, self.cmd_pub)
        self.feed_plans = True

    def tick_clock(self, step_ns: int = 10_000_000) -> None:
        if self.clock_pub is not None:
            self.clock_ns += step_ns
            self.clock_pub.publish(Clock(clock=ns_to_stamp(self.clock_ns)))

    def tip_msg(self, x: Optional[float] = None, y: Optional[float] = None) -> PointStamped:
        msg = PointStamped()
        msg.header.stamp = ns_to_stamp(self.now_ns())
        msg.header.frame_id = 'tissue'
        msg.point.x = self.probe_x() + self.tip_dx if x is None else x
        msg.point.y = self.tip_y if y is None else y
        return msg

    def feed(self) -> None:
        """One step of the probes: /clock, a tip, a plan (every 0.1 s of driver clock)."""
        self.tick_clock()
        now = self.now_ns()
        if self.feed_tips and self.tip_pub is not None:
            self.tip_pub.publish(self.tip_msg())
            self.last_tip_ns = now
        if self.feed_plans and self.cmd_pub is not None and \
                now - self.last_plan_ns >= self._plan_every_ns:
            self.cmd_pub.publish(Float64MultiArray(data=list(self.plan)))
            self.last_plan_ns = now

    def spin(self, cond: Callable[[], bool], timeout: float = 15.0) -> bool:
        def step() -> bool:
            self.feed()
            return cond()
        return spin_until(self.ex, step, timeout=timeout, step=0.01)

    def spin_for(self, seconds: float, timeout: float = 30.0) -> None:
        """Spin (feeding) until ``seconds`` of driver clock have passed."""
        t_end = self.now_ns() + int(seconds * 1e9)
        assert self.spin(lambda: self.now_ns() >= t_end, timeout=timeout)

    # -- readings -------------------------------------------------------------------------------
    def depth(self) -> float:
        return self.joints[-1].position[0] if self.joints else 0.0

    def probe_x(self) -> float:
        return self.joints[-1].position[2] if self.joints else -1e-3

    def last_status(self) -> str:
        return self.status[-1][1] if self.status else ''

    def running(self, depth_m: float = 0.0) -> bool:
        return self.last_status() == 'running' and self.depth() > depth_m

    def stop(self, value: bool) -> None:
        self.stop_pub.publish(Bool(data=value))

    def first_zero_after(self, t_ns: int) -> Optional[JointState]:
        """The first joint sample stamped at or after ``t_ns`` with insertion velocity 0."""
        for m in self.joints:
            if stamp_to_ns(m.header.stamp) >= t_ns and m.velocity[0] == 0.0:
                return m
        return None

    def samples_after(self, t_ns: int) -> list[JointState]:
        return [m for m in self.joints if stamp_to_ns(m.header.stamp) >= t_ns]


def stamp_ns(msg: JointState) -> int:
    return stamp_to_ns(msg.header.stamp)
