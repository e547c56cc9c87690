"""
robot_driver: the simulated 3-DoF needle robot (insertion, rotation, probe) as a ROS node.

Publishes robot/joint_states and robot/status, executes mpc/command flips, obeys robot/stop,
runs the watchdog on tracking/tip and mpc/command.  The node converts and checks messages and
runs ``driver.RobotDriver.cycle`` (robot core ``robot.RobotSim`` under ``safety.SafetyPolicy``)
on its timer, logs the typed events the cycle returns and publishes its sample and status.

Fail-safe policy: a watchdog halt (tracking lost longer than ``tracking_timeout_s``, controller
silent longer than ``command_timeout_s``) latches: the insertion holds until ``robot/stop``
false arrives while both streams are fresh (a resume request with a stale stream is refused
and said so on robot/status), or, after ``watchdog_hold_timeout_s`` of holding, the run ends
(``ended: ...``; the insertion never resumes).  ``watchdog_auto_resume:=true`` restores the
old behaviour (resume as soon as both streams are fresh).  Tips with duplicated, out-of-order
or future stamps do not feed the watchdog; while a second publisher is matched on
``mpc/command`` or ``tracking/tip`` its messages are refused (so the watchdog halts).

With ``clock_rate_factor`` > 0 it is the sim clock: it publishes /clock advancing
``clock_rate_factor`` times faster than wall time (the other nodes
then run with ``use_sim_time:=true``; this node must not).
"""

import time
from typing import Optional

from geometry_msgs.msg import PointStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from needle_common.conversions import ns_to_stamp
from needle_common.guards import InputRejector, PublisherGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_robot_sim.conversions import joint_state_to_msg, plan_from_msg
from needle_robot_sim.driver import RobotDriver
from needle_robot_sim.events import Event, Level
from needle_robot_sim.robot import RobotConfig, RobotSim, RPM_300
from needle_robot_sim.safety import SafetyConfig, SafetyPolicy


class RobotDriverNode(Node):

    def __init__(self, **kwargs: object) -> None:
        super().__init__('robot_driver', **kwargs)
        d = RobotConfig()

        def p(name: str, default: object, desc: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '') -> object:
            # every parameter is read once here: none is applied at run time
            return declare(self, name, default, desc, lo=lo, hi=hi, units=units,
                           read_only=True)

        cfg = RobotConfig(
            insertion_speed_mps=p('insertion_speed_mps', d.insertion_speed_mps,
                                  'insertion speed, clamped to max_speed_mps', 0.0, 0.05, 'm/s'),
            max_depth_m=p('max_depth_m', d.max_depth_m, 'insertion stops at this depth',
                          1e-3, 0.2, 'm'),
            max_speed_mps=p('max_speed_mps', d.max_speed_mps, 'insertion speed limit',
                            1e-4, 0.05, 'm/s'),
            max_accel_mps2=p('max_accel_mps2', d.max_accel_mps2,
                             'insertion acceleration limit', 1e-3, 1.0, 'm/s^2'),
            max_rotation_rate_rad_s=p('max_rotation_rate_rad_s', d.max_rotation_rate_rad_s,
                                      'rotation speed limit, <= 300 rpm', 0.1, RPM_300, 'rad/s'),
            probe_offset_m=p('probe_offset_m', d.probe_offset_m,
                             'image plane this far behind the tip', 0.0, 0.02, 'm'),
            flip_late_tol_m=p('flip_late_tol_m', d.flip_late_tol_m,
                              'a planned flip passed by less than this runs at once',
                              0.0, 0.01, 'm'),
            flip_same_tol_m=p('flip_same_tol_m', d.flip_same_tol_m,
                              'a planned flip this close to an executed one is that one',
                              0.0, 0.01, 'm'),
            tracking_timeout_s=p('tracking_timeout_s', d.tracking_timeout_s,
                                 'halt when tracking/tip is older than this; 0 = off',
                                 0.0, 60.0, 's'),
            command_timeout_s=p('command_timeout_s', d.command_timeout_s,
                                'halt when mpc/command is older than this; 0 = off',
                                0.0, 600.0, 's'),
            # the core's watchdog resumes by itself; the SafetyPolicy latches unless auto-resume
            watchdog_auto_resume=True,
        )
        safety = SafetyConfig(
            auto_resume=bool(p('watchdog_auto_resume', False,
                               'true: resume as soon as both inputs are fresh again; false: '
                               'hold until robot/stop false arrives with fresh inputs')),
            hold_timeout_s=float(p('watchdog_hold_timeout_s', 0.0,
                                   'after a watchdog halt held this long (sim time) the '
                                   'run ends; 0: hold indefinitely', 0.0, 3600.0, 's')),
            hold_until_subscribers=int(p(
                'hold_until_subscribers', 0,
                'hold the insertion at 0 until robot/joint_states has this many subscribers '
                '(the launcher sets it so no node misses the start); 0: off', 0, 1000)),
        )
        self._rate_hz = p('publish_rate_hz', 100.0, 'joint_states rate (sim time)', 1.0, 1000.0,
                          'Hz')
        self._rate_factor = p('clock_rate_factor', 0.0,
                              '> 0: publish /clock running this many times faster than wall '
                              'time; 0: follow the node clock', 0.0, 100.0)
        watchdog = p('watchdog_enabled', True, 'watchdog on tracking/tip and mpc/command')
        sim = RobotSim(cfg)
        sim.set_watchdog_enabled(bool(watchdog))
        self._driver = RobotDriver(sim, SafetyPolicy(safety))
        self._rejector = InputRejector(self)
        self._tip_stamps = StampGuard(self, 'tracking/tip', self._rejector,
                                      now_ns=self._stamp_clock_ns)
        self._pub_guard = PublisherGuard(self, self._rejector)
        self._joint_pub = self.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
        self._status_pub = self.create_publisher(String, 'robot/status', STATE_QOS)
        self._clock_pub = (self.create_publisher(ClockMsg, '/clock', 10)
                           if self._rate_factor > 0.0 else None)
        self._pub_guard.watch(self.create_subscription(
            Float64MultiArray, 'mpc/command', self._on_command, STATE_QOS))
        self.create_subscription(Bool, 'robot/stop', self._on_stop, STATE_QOS)
        self._pub_guard.watch(self.create_subscription(
            PointStamped, 'tracking/tip', self._on_tip, SENSOR_QOS))
        self._plans: list[list[float]] = []
        self._stop: Optional[bool] = None
        self._tip_seen = False
        self._last_status = ''
        self._last_status_pub = -1e9
        if self._clock_pub is not None:
            wall = Clock(clock_type=ClockType.STEADY_TIME)
            period = 1.0 / min(self._rate_hz * self._rate_factor, 500.0)
            self._timer = self.create_timer(period, self._on_timer, clock=wall)
        else:
            self._timer = self.create_timer(1.0 / self._rate_hz, self._on_timer)
        self._t_wall: Optional[float] = None
        self._t_node: Optional[int] = None
        self._sim_ns = 0
        self.get_logger().info(
            f'robot_driver: {cfg.insertion_speed_mps * 1e3:.2f} mm/s to '
            f'{cfg.max_depth_m * 1e3:.1f} mm, clock_rate_factor {self._rate_factor}')

    @property
    def sim(self) -> RobotSim:
        return self._driver.robot

    @property
    def rejected(self) -> int:
        return self._rejector.total

    @property
    def latched(self) -> str:
        """The watchdog reason the insertion is held for ('' when not latched)."""
        return self._driver.policy.latched

    @property
    def ended(self) -> str:
        return self._driver.policy.ended

    def _stamp_clock_ns(self) -> int:
        # stamps of the graph are on the sim clock this node publishes (if it owns /clock)
        if self._rate_factor > 0.0:
            return self._sim_ns if self._t_wall is not None else 0
        return self.get_clock().now().nanoseconds

    # -- callbacks store ----------------------------------------------------------------------
    def _on_command(self, msg: Float64MultiArray) -> None:
        if self._pub_guard.extra('mpc/command'):
            self._rejector.reject('mpc/command', 'refused: more than one publisher on '
                                  'mpc/command (ambiguous plan)')
            return
        try:
            self._plans.append(plan_from_msg(msg.data))
        except ValueError as exc:
            self._rejector.reject('mpc/command', str(exc))

    def _on_stop(self, msg: Bool) -> None:
        self._stop = bool(msg.data)

    def _on_tip(self, msg: PointStamped) -> None:
        pt = msg.point
        if not all(map(lambda v: v == v and abs(v) != float('inf'), (pt.x, pt.y, pt.z))):
            self._rejector.reject('tracking/tip', 'point contains NaN/inf')
            return
        if self._pub_guard.extra('tracking/tip'):
            self._rejector.reject('tracking/tip', 'refused: more than one publisher on '
                                  'tracking/tip')
            return
        if not self._tip_stamps.accept(msg.header.stamp):
            return
        self._tip_seen = True

    # -- timer computes -----------------------------------------------------------------------
    def _advance(self) -> float:
        """Sim seconds elapsed since the last tick (and /clock publication)."""
        if self._clock_pub is not None:
            now = time.monotonic()
            dt = 0.0 if self._t_wall is None else (now - self._t_wall) * self._rate_factor
            self._t_wall = now
            self._sim_ns += int(dt * 1e9)
            self._clock_pub.publish(ClockMsg(clock=ns_to_stamp(self._sim_ns)))
            return dt
        now_ns = self.get_clock().now().nanoseconds
        dt = 0.0 if self._t_node is None else max(now_ns - self._t_node, 0) * 1e-9
        self._t_node = now_ns
        self._sim_ns = now_ns
        return dt

    def _on_timer(self) -> None:
        dt = self._advance()
        subscribers = (self._joint_pub.get_subscription_count()
                       if self._driver.policy.waiting else 0)
        out = self._driver.cycle(dt, self._sim_ns * 1e-9, subscribers=subscribers,
                                 stop=self._stop, tracking=self._tip_seen, plans=self._plans)
        self._stop = None
        self._tip_seen = False
        self._plans.clear()
        for event in out.events:
            self._log(event)
        self._joint_pub.publish(joint_state_to_msg(out.sample, ns_to_stamp(self._sim_ns)))
        t = self._sim_ns * 1e-9
        if out.status != self._last_status or t - self._last_status_pub >= 1.0:
            self._status_pub.publish(String(data=out.status))
            self._last_status = out.status
            self._last_status_pub = t

    def _log(self, event: Event) -> None:
        # one call site per severity: rclpy refuses a severity change at the same call site
        text = str(event)
        if event.level is Level.ERROR:
            self.get_logger().error(text)
        elif event.level is Level.WARNING:
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)


def main(args: Optional[list[str]] = None) -> None:
    run_node(RobotDriverNode, args)


if __name__ == '__main__':
    main()
