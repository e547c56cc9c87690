"""
robot_driver: the simulated 3-DoF needle robot (insertion, rotation, probe) as a ROS node.

Publishes robot/joint_states and robot/status, executes mpc/command flips, obeys robot/stop,
runs the watchdog on tracking/tip and mpc/command.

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
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from needle_common.conversions import ns_to_stamp
from needle_common.guards import InputRejector, PublisherGuard, StampGuard
from needle_common.node import run_node
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_robot_sim.conversions import joint_state_to_msg, plan_from_msg
from needle_robot_sim.robot import RobotConfig, RobotSim, RPM_300


def _rng(lo: float, hi: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


class RobotDriverNode(Node):

    def __init__(self, **kwargs: object) -> None:
        super().__init__('robot_driver', **kwargs)
        d = RobotConfig()

        def p(name: str, default: object, desc: str, lo: Optional[float] = None,
              hi: Optional[float] = None) -> object:
            descriptor = ParameterDescriptor(description=desc)
            if lo is not None:
                descriptor.floating_point_range = _rng(lo, hi)
            return self.declare_parameter(name, default, descriptor).value

        cfg = RobotConfig(
            insertion_speed_mps=p('insertion_speed_mps', d.insertion_speed_mps,
                                  'insertion speed (m/s), clamped to max_speed_mps', 0.0, 0.05),
            max_depth_m=p('max_depth_m', d.max_depth_m, 'insertion stops at this depth (m)',
                          1e-3, 0.2),
            max_speed_mps=p('max_speed_mps', d.max_speed_mps, 'insertion speed limit (m/s)',
                            1e-4, 0.05),
            max_accel_mps2=p('max_accel_mps2', d.max_accel_mps2,
                             'insertion acceleration limit (m/s^2)', 1e-3, 1.0),
            max_rotation_rate_rad_s=p('max_rotation_rate_rad_s', d.max_rotation_rate_rad_s,
                                      'rotation speed limit (rad/s), <= 300 rpm', 0.1, RPM_300),
            probe_offset_m=p('probe_offset_m', d.probe_offset_m,
                             'image plane this far behind the tip (m)', 0.0, 0.02),
            flip_late_tol_m=p('flip_late_tol_m', d.flip_late_tol_m,
                              'a planned flip passed by less than this runs at once (m)',
                              0.0, 0.01),
            flip_same_tol_m=p('flip_same_tol_m', d.flip_same_tol_m,
                              'a planned flip this close to an executed one is that one (m)',
                              0.0, 0.01),
            tracking_timeout_s=p('tracking_timeout_s', d.tracking_timeout_s,
                                 'halt when tracking/tip is older than this (s); 0 = off',
                                 0.0, 60.0),
            command_timeout_s=p('command_timeout_s', d.command_timeout_s,
                                'halt when mpc/command is older than this (s); 0 = off',
                                0.0, 600.0),
            # the core always reports freshness; this node latches the halt unless auto-resume
            watchdog_auto_resume=True,
        )
        self._auto_resume = bool(p('watchdog_auto_resume', False,
                                   'true: resume as soon as both inputs are fresh again; false: '
                                   'hold until robot/stop false arrives with fresh inputs'))
        self._hold_timeout_s = float(p('watchdog_hold_timeout_s', 0.0,
                                       'after a watchdog halt held this long (sim s) the run '
                                       'ends; 0: hold indefinitely', 0.0, 3600.0))
        self._rate_hz = p('publish_rate_hz', 100.0, 'joint_states rate (Hz, sim time)',
                          1.0, 1000.0)
        self._rate_factor = p('clock_rate_factor', 0.0,
                              '> 0: publish /clock running this many times faster than wall '
                              'time; 0: follow the node clock', 0.0, 100.0)
        watchdog = p('watchdog_enabled', True, 'watchdog on tracking/tip and mpc/command')
        self._hold_subs = int(self.declare_parameter('hold_until_subscribers', 0,
                              ParameterDescriptor(
            description='hold the insertion at 0 until robot/joint_states has this many '
                        'subscribers (the launcher sets it so no node misses the start); 0: off',
            integer_range=[IntegerRange(from_value=0, to_value=1000, step=1)])).value)
        self._sim = RobotSim(cfg)
        self._sim.set_watchdog_enabled(bool(watchdog))
        self._holding = self._hold_subs > 0
        if self._holding:
            self._sim.set_stop(True)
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
        self._operator_stop = False
        self._wd_reason = ''  # the core watchdog's current reason ('' = both streams fresh)
        self._latched = ''  # a watchdog halt held until told (and safe) to resume
        self._latched_at = 0.0
        self._ended = ''
        self._resume_refused = ''
        self._applied_stop: Optional[bool] = None
        self._tip_seen = False
        self._last_status = ''
        self._last_status_pub = -1e9
        self._n_messages = 0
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
        return self._sim

    @property
    def rejected(self) -> int:
        return self._rejector.total

    @property
    def latched(self) -> str:
        """The watchdog reason the insertion is held for ('' when not latched)."""
        return self._latched

    @property
    def ended(self) -> str:
        return self._ended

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
        sim = self._sim
        if self._holding and self._joint_pub.get_subscription_count() >= self._hold_subs:
            self._holding = False
            self.get_logger().info(f'{self._hold_subs} subscribers of robot/joint_states: '
                                   'insertion starts')
        if self._stop is not None:
            self._operator_stop = self._stop
            if not self._stop:
                self._request_resume()
            self._stop = None
        if self._tip_seen:
            sim.note_tracking()
            self._tip_seen = False
        for plan in self._plans:
            for warning in sim.set_plan(plan):
                self.get_logger().warning(warning)
        self._plans.clear()
        self._apply_stop()
        sample = sim.step(min(dt, 1.0))
        msgs = sim.messages
        for text in msgs[self._n_messages:]:
            self.get_logger().warning(text) if 'halted' in text else self.get_logger().info(text)
            if text.startswith('watchdog: ') and text.endswith('insertion halted'):
                self._wd_reason = text[len('watchdog: '):-len('; insertion halted')]
                if not self._auto_resume and not self._latched and not self._ended:
                    self._latched = self._wd_reason
                    self._latched_at = self._sim_ns * 1e-9
                    self._resume_refused = ''
            elif text.startswith('watchdog: inputs fresh again'):
                self._wd_reason = ''
        self._n_messages = len(msgs)
        if (self._latched and self._hold_timeout_s > 0.0
                and self._sim_ns * 1e-9 - self._latched_at >= self._hold_timeout_s):
            self._ended = (f'held {self._hold_timeout_s:g} s after {self._latched}; '
                           'run ended (watchdog_hold_timeout_s)')
            self._latched = ''
            self.get_logger().error(f'watchdog: {self._ended}')
        self._apply_stop()
        stamp = ns_to_stamp(self._sim_ns)
        self._joint_pub.publish(joint_state_to_msg(sample, stamp))
        status = sim.status
        if self._ended:
            status = f'ended: {self._ended}'
        elif self._latched:
            fresh = ('inputs fresh, send robot/stop false to resume' if not self._wd_reason
                     else f'still {self._wd_reason}')
            status = (f'halted: {self._latched}; holding until robot/stop false with fresh '
                      f'inputs ({fresh}){self._resume_refused}')
            if self._operator_stop:
                status += '; stop requested'
        if self._holding:
            status = (f'waiting: {self._joint_pub.get_subscription_count()} of '
                      f'{self._hold_subs} joint-state subscribers matched')
        t = self._sim_ns * 1e-9
        if status != self._last_status or t - self._last_status_pub >= 1.0:
            self._status_pub.publish(String(data=status))
            self._last_status = status
            self._last_status_pub = t


    def _request_resume(self) -> None:
        """robot/stop false: unlatch a watchdog halt if both streams are fresh, else refuse."""
        if self._ended:
            self.get_logger().warning(f'resume refused: {self._ended}')
            return
        if not self._latched:
            return
        if self._wd_reason:
            self._resume_refused = f'; resume refused: {self._wd_reason}'
            self.get_logger().warning(f'resume refused: {self._wd_reason}')
            return
        self.get_logger().info(f'resumed by robot/stop false after {self._latched}')
        self._latched = ''
        self._resume_refused = ''

    def _apply_stop(self) -> None:
        stop = bool(self._holding or self._operator_stop or self._latched or self._ended)
        if stop != self._applied_stop:
            self._sim.set_stop(stop)
            self._applied_stop = stop


def main(args: Optional[list[str]] = None) -> None:
    run_node(RobotDriverNode, args)


if __name__ == '__main__':
    main()
