"""
robot_driver: the 3-DoF needle robot (insertion, rotation, probe) as a ROS node.

The axes are the ``Actuators`` backend named by the read-only ``actuators`` parameter (default
``needle_sim.stages:SimStages``, the simulated stages; an entry point of the
``needle_robot.actuators`` group or ``module:Class``, ``actuators.load_actuators``); a name that
cannot be loaded is refused at start with a one-line reason.  This package imports no simulator.

Publishes robot/joint_states and robot/status, and the values it owns for the graph (latched):
robot/insertion_speed (the speed it inserts at, which the predictor and the nmpc use) and
robot/flips (the flip depths it executed); executes mpc/command flips, obeys robot/stop, runs
the watchdog on tracking/tip and mpc/command.  The node converts and checks messages,
identifies their publishers and runs ``driver.RobotDriver.cycle`` (robot core
``robot.RobotDriverCore`` under ``safety.SafetyPolicy``, tips through ``plausibility.TipGate``)
on its timer, logs the typed events the cycle returns and publishes its sample and status.

Fail safe by default (docs/faults.md, "Robot driver fail-safe policy"):

- armed from the start: no stage moves until every required input has arrived (a tip, a plan
  when ``command_timeout_s`` > 0, the clock under ``use_sim_time``); the status says what is
  missing (``waiting: no tracking/tip yet (no trusted publisher); no mpc/command yet``);
- one trusted publisher per input: ``tracking/tip`` and ``mpc/command`` through
  ``needle_common.guards.SourceGuard`` (matched events, graph identity, sequence numbers);
  while a second publisher is matched the input is refused and the driver halts at once
  (latched); a changed publisher (a restarted tracker) is accepted only after that halt and an
  explicit release (``robot/stop`` false), never by auto-resume;
- plans are checked before they count (``RobotDriverCore.check_plan``): a refused plan is logged,
  counted, named in robot/status and is no controller heartbeat; tips pass a depth and an
  innovation gate (against a fresh ``model/prediction``), a run of implausible ones halts;
- stops cannot be lost: ``robot/stop`` is reliable and keeps all; each ``true`` holds at least
  ``stop_min_hold_s``; every stop and release is logged with its publisher;
- a watchdog halt latches until ``robot/stop`` false arrives with trusted, fresh inputs, or
  after ``watchdog_hold_timeout_s`` on hold the run ends; ``watchdog_auto_resume:=true``
  resumes on fresh inputs instead, but never after a fault or a refused input;
- ``mpc/depth_limit`` (the controller's obstacle clearance check, ``needle_mpc.clearance``;
  from its trusted publisher): the insertion stops at the newest limit and the run ends there
  (``ended: stopped on the depth limit ...``); ``require_depth_limit`` holds the insertion
  until the first limit arrives; NaN or -inf is refused;
- ``/clock`` jumping back or a second ``/clock`` source (``needle_common.guards.ClockMonitor``)
  halts the driver;
- robot/status is published when it changes plus a 1 Hz heartbeat (driver clock);
- a managed (lifecycle) node: no stage moves until it is configured and activated (the
  launcher does both once the graph has matched).  Unconfigured it runs no control cycle and
  publishes no joint state; inactive (configured, or deactivated) it runs its cycle with the
  stages held (velocity 0), so its inputs stay current; activation is refused, with the reason
  in the log and robot/status, while it cannot succeed: fewer ``robot/joint_states``
  subscribers matched than ``hold_until_subscribers``, a required input
  (``tracking/tip``, ``mpc/command``) without a trusted publisher (unless
  ``activation_requires_inputs`` is false), or the run has ended.  Deactivate halts and holds.

No parameter changes while the driver is configured or active (every one is a safety setting,
issue 25): a set is refused with the reason; they come from the params file at start, or are
set after a cleanup transition and applied (logged) at the next configure.
With ``clock_rate_factor`` > 0 it runs on its backend's simulated clock (the optional
``sim_clock`` hook of ``Actuators``: ``needle_sim.clock.SimClock`` of ``SimStages``), advancing
``clock_rate_factor`` times faster than wall time at each control tick, and publishes it on
/clock (the other nodes then run with ``use_sim_time:=true``; this node must not).  A backend
without the hook (hardware) refuses a rate at start: a real robot runs on wall time.
"""

from collections import deque
from dataclasses import replace
import time
from typing import Any, Optional

from geometry_msgs.msg import PointStamped, PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64, Float64MultiArray, String

from needle_common.contract import MAX_INSERTION_SPEED_MPS
from needle_common.conversions import ns_to_stamp, pose_array_to_path, stamp_to_ns
from needle_common.diagnostics import ERROR, Health, NodeDiagnostics, OK, WARN
from needle_common.executor import drain, poll, RCLError
from needle_common.guards import (
    AMBIGUOUS,
    CHANGED,
    CLOCK_FAULT_TOPIC,
    ClockMonitor,
    IMPOSTOR,
    InputRejector,
    SourceGuard,
    StampGuard,
    TRUSTED,
)
from needle_common.identity import describe, gid_pid, pid_matches, service_callers
from needle_common.node import run_node
from needle_common.parameters import declare, ParameterError
from needle_common.qos import LATCHED_QOS, polled, SENSOR_QOS, STATE_QOS
from needle_robot.actuators import ENTRY_POINTS as ACTUATOR_ENTRY_POINTS
from needle_robot.actuators import load_actuators
from needle_robot.conversions import flips_to_msg, joint_state_to_msg
from needle_robot.driver import COMMAND, DEPTH_LIMIT, RobotDriver, Source, StopRequest, TIP
from needle_robot.events import (
    Event,
    Level,
    PlanRefused,
    PublisherReleased,
    Resumed,
    TipRefused,
)
from needle_robot.plausibility import TipGate, TipGateConfig
from needle_robot.robot import RobotConfig, RobotDriverCore, RPM_300
from needle_robot.safety import SafetyConfig, SafetyPolicy

PREDICTION = 'model/prediction'
SPEED = 'robot/insertion_speed'  # the commanded speed, min(insertion_speed_mps, max_speed_mps)
FLIPS = 'robot/flips'  # the executed flip depths, in execution order
DEFAULT_ACTUATORS = 'needle_sim.stages:SimStages'  # the simulated stages (package needle_sim)
# robot/stop: reliable and keep-all, so no stop is overwritten in the reader's history
STOP_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_ALL)
STATUS_HEARTBEAT_S = 1.0
CLOCK_CHECK_S = 0.2  # period of the /clock publisher count (a second clock source)
# a robot/stop publisher that left this recently is still a candidate sender of a message taken
# now (one of its messages may still be queued; stops are taken every control cycle)
STOP_DEPARTED_S = 2.0
# lifecycle_msgs/Transition ids -> names (a change_state request usually has no label)
TRANSITIONS = {1: 'configure', 2: 'cleanup', 3: 'activate', 4: 'deactivate', 5: 'shutdown'}
# run-time parameters -> the field they set
ROBOT_RUNTIME = set(RobotDriverCore.RUNTIME)
SAFETY_RUNTIME = {'watchdog_auto_resume': 'auto_resume',
                  'watchdog_hold_timeout_s': 'hold_timeout_s',
                  'stop_min_hold_s': 'stop_min_hold_s',
                  'first_tip_depth_m': 'first_tip_depth_m',
                  'watchdog_refusal_memory_s': 'refusal_memory_s'}
GATE_RUNTIME = {'tip_x_tol_m': 'x_tol_m', 'tip_latency_s': 'latency_s',
                'tip_innovation_m': 'innovation_m', 'tip_implausible_halt': 'halt_after'}


class RobotDriverNode(LifecycleNode):

    def __init__(self, **kwargs: object) -> None:
        super().__init__('robot_driver', **kwargs)
        d = RobotConfig()
        ds = SafetyConfig()
        dg = TipGateConfig()

        def p(name: str, default: object, desc: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '', read_only: bool = False) -> Any:
            return declare(self, name, default, desc, lo=lo, hi=hi, units=units,
                           read_only=read_only)

        # applied at run time (the callback below): limits, timeouts, plan and tip checks
        cfg = RobotConfig(
            insertion_speed_mps=p('insertion_speed_mps', d.insertion_speed_mps,
                                  'insertion speed, clamped to max_speed_mps', 0.0,
                                  MAX_INSERTION_SPEED_MPS, 'm/s'),
            max_depth_m=p('max_depth_m', d.max_depth_m, 'insertion stops at this depth',
                          1e-3, 0.2, 'm'),
            max_speed_mps=p('max_speed_mps', d.max_speed_mps, 'insertion speed limit',
                            1e-4, MAX_INSERTION_SPEED_MPS, 'm/s'),
            max_accel_mps2=p('max_accel_mps2', d.max_accel_mps2,
                             'insertion acceleration limit', 1e-3, 1.0, 'm/s^2'),
            flip_same_tol_m=p('flip_same_tol_m', d.flip_same_tol_m,
                              'a planned flip this close to an executed or pending one is '
                              'that one', 0.0, 0.01, 'm'),
            flip_time_s=p('flip_time_s', d.flip_time_s,
                          'a 180-degree flip takes this long: a new flip must be planned more '
                          'than speed x this ahead, flips at least that far apart', 0.0, 5.0,
                          's'),
            max_plan_flips=p('max_plan_flips', d.max_plan_flips,
                             'a plan with more flips is refused', 1, 10000),
            tracking_timeout_s=p('tracking_timeout_s', d.tracking_timeout_s,
                                 'halt when tracking/tip is older than this; 0 = off',
                                 0.0, 60.0, 's'),
            command_timeout_s=p('command_timeout_s', d.command_timeout_s,
                                'halt when mpc/command is older than this; 0 = off',
                                0.0, 600.0, 's'),
            # fixed at start: the stages and the image-plane geometry
            max_rotation_rate_rad_s=p('max_rotation_rate_rad_s', d.max_rotation_rate_rad_s,
                                      'rotation speed limit, <= 300 rpm', 0.1, RPM_300,
                                      'rad/s', read_only=True),
            probe_offset_m=p('probe_offset_m', d.probe_offset_m,
                             'image plane this far behind the tip', 0.0, 0.02, 'm',
                             read_only=True),
            # the core's watchdog resumes by itself; the SafetyPolicy latches unless auto-resume
            watchdog_auto_resume=True,
        )
        safety = SafetyConfig(
            auto_resume=bool(p('watchdog_auto_resume', ds.auto_resume,
                               'true: resume as soon as the inputs are fresh again, unless a '
                               'fault or a refused input came first; false: hold until '
                               'robot/stop false arrives with fresh inputs')),
            hold_timeout_s=float(p('watchdog_hold_timeout_s', ds.hold_timeout_s,
                                   'after a halt held this long (driver clock) the run ends; '
                                   '0: hold indefinitely', 0.0, 3600.0, 's')),
            hold_until_subscribers=int(p(
                'hold_until_subscribers', ds.hold_until_subscribers,
                'hold the insertion at 0 until robot/joint_states has this many subscribers '
                '(the launcher sets it so no node misses the start); 0: off', 0, 1000,
                read_only=True)),
            stop_min_hold_s=float(p('stop_min_hold_s', ds.stop_min_hold_s,
                                    'every stop (and halt) holds at least this long before a '
                                    'release takes effect', 0.0, 60.0, 's')),
            first_tip_depth_m=float(p('first_tip_depth_m', ds.first_tip_depth_m,
                                      'with a trusted tracker matched, insert at most this '
                                      'deep before its first tip (the needle shows once it '
                                      'passes the image plane, probe_offset_m behind the tip)',
                                      0.0, 0.02, 'm')),
            refusal_memory_s=float(p('watchdog_refusal_memory_s', ds.refusal_memory_s,
                                     'with watchdog_auto_resume, a halt this soon after a '
                                     'refused input (or with one during it) latches',
                                     0.0, 3600.0, 's')),
        )
        gate = TipGateConfig(
            x_tol_m=p('tip_x_tol_m', dg.x_tol_m, 'depth gate tolerance: tip x in [depth - '
                      'probe_offset_m - speed x tip_latency_s - this, depth + this]',
                      0.0, 0.05, 'm'),
            latency_s=p('tip_latency_s', dg.latency_s, 'oldest frame a tip may come from '
                        '(depth gate)', 0.0, 10.0, 's'),
            innovation_m=p('tip_innovation_m', dg.innovation_m,
                           'largest |tip y - predicted y| with a fresh model/prediction',
                           0.0, 0.05, 'm'),
            halt_after=p('tip_implausible_halt', dg.halt_after,
                         'this many implausible tips in a row halt the driver', 1, 1000),
        )
        self._prediction_timeout_s = float(p(
            'prediction_timeout_s', 1.0, 'a model/prediction older than this (stamp, driver '
            'clock) is not used by the innovation gate', 0.0, 60.0, 's'))
        self._requires_inputs = bool(p(
            'activation_requires_inputs', True, 'refuse activation while a required input '
            '(tracking/tip, mpc/command, whatever the watchdog settings) has no trusted '
            'publisher; false: activate and wait armed, the status naming what is missing',
            read_only=True))
        self._hold_subscribers = safety.hold_until_subscribers
        self._rate_hz = p('publish_rate_hz', 100.0, 'joint_states rate (sim time)', 1.0, 1000.0,
                          'Hz', read_only=True)
        self._rate_factor = p('clock_rate_factor', 0.0,
                              "> 0: run on the actuators' simulated clock (SimStages.sim_clock) "
                              'this many times faster than wall time and publish it on /clock '
                              '(refused by a backend without one); 0: follow the node clock',
                              0.0, 100.0, read_only=True)
        clock_hz = p('clock_publish_rate_hz', 10.0, 'rate of /clock (sim time) when this node '
                     'publishes the simulated clock: every node of the graph wakes for each '
                     '/clock message; the fastest sim-time timers of the graph are 10 Hz '
                     '(plant and us_sim run on joint samples, not timers)', 1.0, 1000.0, 'Hz',
                     read_only=True)
        watchdog = p('watchdog_enabled', True, 'watchdog on tracking/tip and mpc/command; '
                     'false: no input is required to move (bench use)')
        require_limit = bool(p('require_depth_limit', False,
                               "hold the insertion until the controller's first "
                               'mpc/depth_limit (the obstacle clearance check) arrives',
                               read_only=True))
        spec = p('actuators', DEFAULT_ACTUATORS, 'the axes: an Actuators backend, entry point '
                 f'of {ACTUATOR_ENTRY_POINTS} or module:Class, called with the driver config',
                 read_only=True)
        try:
            backend = load_actuators(str(spec))
        except ValueError as exc:
            raise ParameterError(f'{self.get_name()}: parameter {"actuators"!r} refused: '
                                 f'{exc}') from None
        stages = backend(cfg)
        # the simulated clock is the backend's (needle_sim), asked for only off wall time
        self._sim_clock: Any = None
        if self._rate_factor > 0.0:
            hook = getattr(stages, 'sim_clock', None)
            if not callable(hook):
                raise ParameterError(
                    f'{self.get_name()}: parameter clock_rate_factor {self._rate_factor} '
                    f'refused: the actuators {str(spec)!r} have no simulated clock (no '
                    "'sim_clock'); a hardware backend runs on wall time (0)")
            self._sim_clock = hook(self._rate_factor, clock_hz, self._rate_hz)
        sim = RobotDriverCore(cfg, stages)
        self._actuators = str(spec)
        sim.set_watchdog_enabled(bool(watchdog))
        self._driver = RobotDriver(sim, SafetyPolicy(safety), TipGate(gate),
                                   require_depth_limit=require_limit)
        # lifecycle: 'unconfigured' | 'inactive' | 'active' | 'finalized', and why it holds
        self._lifecycle = 'unconfigured'
        self._lifecycle_note = 'waiting for configure and activate'
        self._driver.set_held(self._lifecycle_note)
        self._use_sim_time = (self._rate_factor == 0.0
                              and bool(self.get_parameter('use_sim_time').value))
        self._rejector = InputRejector(self)
        self._guard = SourceGuard(self, self._rejector, on_change=self._on_source_change)
        self._tip_stamps = StampGuard(self, 'tracking/tip', self._rejector,
                                      now_ns=self._stamp_clock_ns)
        self._joint_pub = self.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
        self._status_pub = self.create_publisher(String, 'robot/status', STATE_QOS)
        # the values this node owns for the graph (latched): the insertion speed it runs at
        # (the predictor's and the nmpc's) and the flips it executed (recorded; the report)
        self._speed_pub = self.create_publisher(Float64, SPEED, LATCHED_QOS)
        self._flips_pub = self.create_publisher(Float64MultiArray, FLIPS, LATCHED_QOS)
        self._speed_sent: Optional[float] = None
        self._flips_sent = -1  # published at start (no flips yet), then on each flip
        self._clock_pub = (self.create_publisher(ClockMsg, '/clock', 10)
                           if self._sim_clock is not None else None)
        # per-cycle inputs, in arrival order (callbacks store, the timer computes)
        self._plans: list[Any] = []
        self._stops: list[StopRequest] = []
        self._tips: list[tuple[float, float]] = []
        self._faults: list[str] = []
        self._prediction: Optional[tuple[int, Any, Any]] = None
        self._limits: list[tuple[float, str]] = []
        self._refused_seen = 0
        self.log_lines: deque[str] = deque(maxlen=2000)  # what was logged (tests, audit)
        self.stop_log: list[tuple[int, bool, str]] = []  # (driver ns, stop, publisher)
        self.fault_log: list[tuple[int, str]] = []  # (driver ns, fault)
        self._guard.subscribe(Float64MultiArray, COMMAND, self._on_command, STATE_QOS,
                              require_release=True)
        # the two fast inputs are polled: taken at the start of each control cycle
        poll(self._guard.subscribe(PointStamped, TIP, self._on_tip, polled(SENSOR_QOS),
                                   require_release=True))
        poll(self._guard.subscribe(PoseArray, PREDICTION, self._on_prediction,
                                   polled(LATCHED_QOS, 10)))
        self._guard.subscribe(Float64, DEPTH_LIMIT, self._on_depth_limit, STATE_QOS,
                              require_release=True)
        self._stop_seen: dict[bytes, tuple[str, float]] = {}  # gid -> (name, last seen, mono)
        self._stop_total = 0  # publishers the robot/stop reader has matched so far
        self._stop_issuers: set[bytes] = set()  # GIDs whose stops hold (b'': unattributed)
        ops = str(declare(self, 'operator_pids', '', 'pids of the processes that may release '
                          'any robot/stop (comma-separated); a stop is otherwise released '
                          'only by the publisher that sent it', read_only=True))
        try:
            self._operator_pids = [int(v) for v in ops.split(',') if v.strip()]
        except ValueError:
            raise ParameterError(f'operator_pids: {ops!r} is not a comma-separated list of '
                                 'pids') from None
        self._stop_sub = self.create_subscription(
            Bool, 'robot/stop', self._on_stop, STOP_QOS,
            event_callbacks=SubscriptionEventCallbacks(matched=self._on_stop_matched))
        self._clock_mon = ClockMonitor(self, on_fault=self._on_clock_fault,
                                       check_period_s=CLOCK_CHECK_S, report=False)
        # a clock fault any sim-time node saw (its ClockMonitor reports it): halt and hold.
        # Anyone may report one: a report only ever halts (like a stop), and names its sender
        self._clock_reports = self.create_subscription(
            String, CLOCK_FAULT_TOPIC, self._on_clock_report,
            QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_ALL),
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self._last_status = ''
        self._last_status_pub = -1e18
        self._diag = NodeDiagnostics(
            self, self._health, self._rejector,
            inputs={TIP: cfg.tracking_timeout_s, COMMAND: cfg.command_timeout_s,
                    PREDICTION: self._prediction_timeout_s, 'robot/stop': 0.0,
                    DEPTH_LIMIT: 0.0},
            now_ns=self._stamp_clock_ns)
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        if self._sim_clock is not None:
            self._timer = self.create_timer(self._sim_clock.tick_period_s, self._on_timer,
                                            clock=wall)
        else:
            self._timer = self.create_timer(1.0 / self._rate_hz, self._on_timer)
        self._last_cycle_wall = -1e18
        self._cycles = 0
        self._heartbeat = self.create_timer(STATUS_HEARTBEAT_S, self._on_heartbeat, clock=wall)
        self._t_node: Optional[int] = None
        self._sim_ns = 0
        # safety settings: from the params file; changed only through the lifecycle
        self._settable = False  # True only while cleaned up (after a cleanup transition)
        self._pending: dict[str, Any] = {}
        self.add_on_set_parameters_callback(self._on_set)
        self._publish_owned()
        if safety.first_tip_depth_m <= cfg.probe_offset_m:
            self.get_logger().warning(
                f'first_tip_depth_m {safety.first_tip_depth_m * 1e3:.1f} mm <= probe_offset_m '
                f'{cfg.probe_offset_m * 1e3:.1f} mm: the needle cannot reach the image plane '
                'before the first tip is required')
        self.get_logger().info(
            f'robot_driver: {cfg.insertion_speed_mps * 1e3:.2f} mm/s to '
            f'{cfg.max_depth_m * 1e3:.1f} mm, actuators {self._actuators}, '
            f'clock_rate_factor {self._rate_factor}; '
            'unconfigured: no stage moves until configured and activated')

    @property
    def sim(self) -> RobotDriverCore:
        return self._driver.robot

    @property
    def driver(self) -> RobotDriver:
        return self._driver

    @property
    def guard(self) -> SourceGuard:
        return self._guard

    @property
    def clock_monitor(self) -> ClockMonitor:
        return self._clock_mon

    @property
    def rejected(self) -> int:
        return self._rejector.total

    @property
    def latched(self) -> str:
        """The reason the insertion is held for ('' when not latched)."""
        return self._driver.policy.latched

    @property
    def ended(self) -> str:
        return self._driver.policy.ended

    @property
    def lifecycle_state(self) -> str:
        """``unconfigured``, ``inactive``, ``active`` or ``finalized``."""
        return self._lifecycle

    @property
    def lifecycle_note(self) -> str:
        """Why the stages are held by the lifecycle ('' when active), e.g. a refusal."""
        return self._lifecycle_note

    # -- diagnostics --------------------------------------------------------------------------
    def halt_reason(self) -> str:
        """Why the stages are held now ('' while they may move), for /diagnostics."""
        policy = self._driver.policy
        robot = self._driver.robot
        if policy.ended:
            return f'ended: {policy.ended}'
        if self._lifecycle != 'active':
            return f'{self._lifecycle}: {self._lifecycle_note}'
        if policy.latched:
            return policy.latched
        if policy.missing or policy.waiting:
            return f'waiting: {policy.missing or "joint-state subscribers"}'
        if policy.operator_stop:
            return 'stop requested'
        return robot.status[len('halted: '):] if robot.halted else ''

    def _health(self) -> Health:
        robot = self._driver.robot
        cfg = robot.config
        halt = self.halt_reason()
        if self._driver.policy.ended or self._driver.policy.latched:
            level = ERROR
        elif halt:
            level = WARN
        else:
            level = OK
        sample = robot.sample
        return Health(
            state=f'{self._lifecycle}: {self._last_status or self._lifecycle_note}',
            level=level,
            values={'lifecycle': self._lifecycle, 'halt reason': halt,
                    'activation': self.activation_blocker() if self._lifecycle == 'inactive'
                    else '',
                    'insertion [m]': float(sample.insertion),
                    'rotation [rad]': float(sample.rotation),
                    'probe [m]': float(sample.probe),
                    'flips executed': len(robot.executed_flips),
                    'flips pending': len(robot.pending_flips),
                    'plans refused': self._driver.plans_refused,
                    'limit insertion_speed_mps': cfg.insertion_speed_mps,
                    'limit max_speed_mps': cfg.max_speed_mps,
                    'limit max_accel_mps2': cfg.max_accel_mps2,
                    'limit max_depth_m': cfg.max_depth_m,
                    'limit max_rotation_rate_rad_s': cfg.max_rotation_rate_rad_s,
                    'limit max_plan_flips': cfg.max_plan_flips,
                    'watchdog': robot.watchdog_enabled},
            timeouts={TIP: cfg.tracking_timeout_s, COMMAND: cfg.command_timeout_s,
                      PREDICTION: self._prediction_timeout_s})

    # -- lifecycle ----------------------------------------------------------------------------
    def _hold(self, state: str, note: str) -> None:
        self._lifecycle = state
        self._lifecycle_note = note
        self._driver.set_held(note)

    def activation_blocker(self) -> str:
        """Why an activation cannot succeed now ('' when it can)."""
        if self.ended:
            return f'the run has ended ({self.ended})'
        need = self._hold_subscribers
        have = self._joint_pub.get_subscription_count()
        if need and have < need:
            return (f'graph not matched: {have} of {need} robot/joint_states subscribers '
                    '(hold_until_subscribers)')
        # the input check depends on no setting that can change after start: every required
        # input needs its trusted publisher, whatever the watchdog and its timeouts say
        if not self._requires_inputs:
            return ''
        missing = []
        for topic in (TIP, COMMAND):
            state, reason = self._guard.state(topic)
            if state != TRUSTED:
                missing.append(f'{topic}: {reason or state}')
        return ('no trusted publisher of a required input (' + '; '.join(missing) + ')'
                if missing else '')

    def _LifecycleNodeMixin__on_change_state(self, req: Any, resp: Any) -> Any:  # noqa: N802
        # rclpy's change_state service raises on a transition the current state does not have
        # (activate while unconfigured, configure twice): that exception would end the
        # process, stages and all.  Refused instead, with the reason.
        label = req.transition.label or TRANSITIONS.get(req.transition.id, req.transition.id)
        self.get_logger().warning(
            f'lifecycle transition {label!r} requested by '
            f'{service_callers(self, "change_state")} in state {self._lifecycle}')
        try:
            return super()._LifecycleNodeMixin__on_change_state(req, resp)
        except RCLError:
            current = self._state_machine.current_state[1]
            self.get_logger().error(
                f'transition {req.transition.id} {req.transition.label!r} refused: not '
                f'available in state {current}')
            resp.success = False
            return resp

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        # every parameter, publisher and subscription exists from construction (the guards
        # watch the inputs from the start); configuring lets the held control cycle run
        self._settable = False
        self._apply_pending()
        self._hold('inactive', 'configured, waiting for activation')
        self.get_logger().info('configured: the control cycle runs with the stages held')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        why = self.activation_blocker()
        if why:
            self._hold('inactive', f'activation refused: {why}')
            self.get_logger().error(f'activation refused: {why}')
            return TransitionCallbackReturn.FAILURE
        self._lifecycle = 'active'
        self._lifecycle_note = ''
        self._driver.set_held('')
        self.get_logger().info('activated: the stages follow the fail-safe policy')
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        depth = self._driver.robot.sample.insertion
        self._hold('inactive', f'deactivated at {depth * 1e3:.2f} mm: halted, holding')
        self.get_logger().warning(f'deactivated: halted at {depth * 1e3:.2f} mm and holding')
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._hold('unconfigured', 'cleaned up, waiting for configure and activate')
        self._settable = True
        self.get_logger().warning('cleaned up: safety settings may be set until the next '
                                  'configure')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._hold('finalized', 'shut down')
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._hold('unconfigured', 'lifecycle error, waiting for configure and activate')
        return TransitionCallbackReturn.SUCCESS

    def now_ns(self) -> int:
        """The driver clock (ns): the backend's simulated clock it publishes, or the node clock."""
        return self._stamp_clock_ns()

    def _stamp_clock_ns(self) -> int:
        # stamps of the graph are on the simulated clock this node publishes (rate != 1)
        if self._sim_clock is not None:
            return self._sim_clock.now_ns if self._sim_clock.started else 0
        return self.get_clock().now().nanoseconds

    # -- parameters ---------------------------------------------------------------------------
    def _on_set(self, params: list) -> SetParametersResult:
        """
        Safety settings are not run-time parameters: a set is refused while configured/active.

        Every setting of this node bounds motion or decides when to halt (issue 25).  They
        come from the params file at start; to change one, take the driver through the
        lifecycle: deactivate, cleanup, set it (accepted only while cleaned up), configure
        (applied and logged there), activate.  A set before the first configure is refused
        too, so the values the launcher configures are the params file's.
        """
        names = ', '.join(f'{prm.name}={prm.value!r}' for prm in params)
        if not self._settable:
            state = ('unconfigured (not yet configured with the start-up values)'
                     if self._lifecycle == 'unconfigured' else self._lifecycle)
            reason = (f'{", ".join(prm.name for prm in params)}: safety settings are '
                      f'read-only while the driver is {state}; change them through the '
                      'lifecycle (deactivate, cleanup, set, configure)')
            self.get_logger().error(f'parameter set refused: {names}, from '
                                    f'{service_callers(self, "set_parameters")}: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        why = self._check_params(params)
        if why:
            return SetParametersResult(successful=False, reason=why)
        for prm in params:
            self._pending[prm.name] = prm
        self.get_logger().warning(f'safety settings set while cleaned up: {names}, by '
                                  f'{service_callers(self, "set_parameters")} (applied at the '
                                  'next configure)')
        return SetParametersResult(successful=True)

    @staticmethod
    def _split(params: list) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any],
                                      dict[str, Any]]:
        robot_ch: dict[str, Any] = {}
        safety_ch: dict[str, Any] = {}
        gate_ch: dict[str, Any] = {}
        other: dict[str, Any] = {}
        for prm in params:
            if prm.name in ROBOT_RUNTIME:
                robot_ch[prm.name] = prm.value
            elif prm.name in SAFETY_RUNTIME:
                safety_ch[SAFETY_RUNTIME[prm.name]] = prm.value
            elif prm.name in GATE_RUNTIME:
                gate_ch[GATE_RUNTIME[prm.name]] = prm.value
            else:
                other[prm.name] = prm.value
        return robot_ch, safety_ch, gate_ch, other

    def _check_params(self, params: list) -> str:
        """Why the set breaks the config ('' when it does not): validated as a whole."""
        robot_ch, safety_ch, gate_ch, other = self._split(list(self._pending.values())
                                                          + list(params))
        driver = self._driver
        try:
            replace(driver.robot.config, **robot_ch)
            replace(driver.policy.config, **safety_ch)
            replace(driver.gate.config, **gate_ch)
        except (ValueError, TypeError) as exc:
            return str(exc)
        unknown = sorted(set(other) - {'watchdog_enabled', 'prediction_timeout_s'})
        if unknown:
            return f'{", ".join(unknown)}: cannot be changed after start'
        return ''

    def _apply_pending(self) -> None:
        """Apply the settings set while cleaned up (at configure), and log them."""
        if not self._pending:
            return
        params = list(self._pending.values())
        self._pending = {}
        robot_ch, safety_ch, gate_ch, other = self._split(params)
        driver = self._driver
        if robot_ch:
            driver.robot.reconfigure(**robot_ch)
        if safety_ch:
            for event in driver.policy.reconfigure(replace(driver.policy.config, **safety_ch),
                                                   self.now_ns() * 1e-9):
                self._log(event)
        driver.gate.config = replace(driver.gate.config, **gate_ch)
        if 'watchdog_enabled' in other:
            driver.robot.set_watchdog_enabled(bool(other['watchdog_enabled']))
        if 'prediction_timeout_s' in other:
            self._prediction_timeout_s = float(other['prediction_timeout_s'])
        self._publish_owned()
        names = ', '.join(f'{prm.name}={prm.value!r}' for prm in params)
        self.get_logger().warning(f'configured with changed safety settings: {names}')

    # -- callbacks store ----------------------------------------------------------------------
    def _on_source_change(self, topic: str, state: str, reason: str) -> None:
        if topic not in (TIP, COMMAND, DEPTH_LIMIT) or state not in (AMBIGUOUS, CHANGED,
                                                                      IMPOSTOR):
            return
        fault = f'{topic} untrusted: {reason}'
        self._faults.append(fault)
        self.fault_log.append((self.now_ns(), fault))
        self._rejector.reject(topic, f'untrusted input: {reason}')

    def _on_clock_fault(self, reason: str) -> None:
        fault = f'clock: {reason}'
        self._faults.append(fault)
        self.fault_log.append((self.now_ns(), fault))

    def _on_clock_report(self, msg: String) -> None:
        infos = self.get_publishers_info_by_topic(self._clock_reports.topic_name)
        who = '; '.join(describe(f'{i.node_namespace.rstrip("/")}/{i.node_name}',
                                 bytes(i.endpoint_gid)) for i in infos) or 'unknown'
        text = str(msg.data)[:300]
        reporter = (who if len(infos) == 1
                    else f'an unattributed reporter (candidates: {who})')
        self._on_clock_fault(f'{text} (reported by {reporter})')

    def _on_command(self, msg: Float64MultiArray) -> None:
        self._diag.touch(COMMAND)
        self._plans.append(msg.data)  # checked (size first) by the driver cycle

    def _on_depth_limit(self, msg: Float64) -> None:
        self._diag.touch(DEPTH_LIMIT)
        value = float(msg.data)
        if value != value or value == float('-inf'):
            self._rejector.reject(DEPTH_LIMIT, f'depth limit must be a depth or inf, got '
                                               f'{value}')
            return
        self._limits.append((value, 'the controller: no plan keeps the obstacle clearance'))

    def _publisher_names(self, topic: str) -> list[str]:
        infos = self.get_publishers_info_by_topic(topic)
        return sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in infos)

    # -- robot/stop: who sent it ------------------------------------------------------------------
    def _stop_matched_status(self) -> Any:
        """The robot/stop reader's matched status, read now (not when the executor gets to it)."""
        from rclpy.event_handler import QoSSubscriptionEventType

        for handler in self._stop_sub.event_handlers:
            if handler.event_type == QoSSubscriptionEventType.RCL_SUBSCRIPTION_MATCHED:
                event = handler._EventHandler__event  # noqa: SLF001 - rclpy keeps it private
                with event:
                    return event.take_event()
        return None

    def _stop_candidates(self) -> list[tuple[str, bytes]]:
        """
        Every publisher a robot/stop message taken now may come from, (name, GID) each.

        MessageInfo carries no publisher GID, so a message is attributed from what the graph
        shows: the publishers matched now, those that left within ``STOP_DEPARTED_S`` (a
        message of theirs may still be queued), and one unnamed candidate per publisher the
        reader matched (cumulative count, read now) that the graph never showed.
        """
        now = time.monotonic()
        for info in self.get_publishers_info_by_topic(self._stop_sub.topic_name):
            name = f'{info.node_namespace.rstrip("/")}/{info.node_name}'
            gid = bytes(info.endpoint_gid)
            old = self._stop_seen.get(gid)
            # a name learnt later (discovery gives the GID before the node name) replaces it
            keep = name if old is None or '_UNKNOWN_' in old[0] else old[0]
            self._stop_seen[gid] = (keep, now)
        status = self._stop_matched_status()
        if status is not None:
            self._stop_total = max(self._stop_total, int(status.total_count))
        out = [(name, gid) for gid, (name, seen) in sorted(self._stop_seen.items())
               if now - seen <= STOP_DEPARTED_S]
        unseen = self._stop_total - len(self._stop_seen)
        out += [('an unidentified publisher (matched and left before the graph named it)',
                 b'')] * max(unseen, 0)
        return out

    def _is_operator(self, gid: bytes) -> bool:
        return any(pid_matches(gid, p) for p in self._operator_pids)

    def _on_stop_matched(self, event: Any) -> None:
        cands = self._stop_candidates()
        self.get_logger().info(f'robot/stop: {event.current_count} publisher(s) matched ('
                               + ('; '.join(describe(n, g) for n, g in cands) or 'none') + ')')

    def _on_stop(self, msg: Bool) -> None:
        self._diag.touch('robot/stop')
        stop = bool(msg.data)
        cands = self._stop_candidates()
        one = cands[0] if len(cands) == 1 and cands[0][1] else None
        named = '; '.join(describe(n, g) for n, g in cands) or 'none in the graph'
        source = (describe(*one) if one is not None
                  else f'an unattributed publisher (candidates: {named})')
        if stop:
            # a stop from anyone is honoured; its issuer (if known) may release it
            self._stop_issuers.add(one[1] if one is not None else b'')
            self._stops.append(StopRequest(True, source))
            self.stop_log.append((self.now_ns(), True, source))
            return
        if one is None and cands and all(g and self._is_operator(g) for _, g in cands) \
                and len({gid_pid(g) for _, g in cands}) == 1:
            # several endpoints, one process, and that process is an operator identity: the
            # release is that process's (the identity is the process, not the endpoint)
            source = f'the operator identity pid {gid_pid(cands[0][1])} (endpoints: {named})'
            one = cands[0]
        why = self._release_refusal(one)
        if why:
            self.stop_log.append((self.now_ns(), False, f'REFUSED {source}: {why}'))
            line = f'release refused: robot/stop false from {source}: {why}'
            self.log_lines.append(line)
            self._rejector.reject('robot/stop', line)
            return
        if one is not None and self._is_operator(one[1]):
            self._stop_issuers.clear()
        elif one is not None:
            self._stop_issuers.discard(one[1])
        if self._stop_issuers:
            left = '; '.join(describe(self._stop_seen.get(g, ('?', 0.0))[0], g) if g else
                             'an unattributed publisher' for g in sorted(self._stop_issuers))
            line = (f'release by {source} accepted for its own stop; still held by the stop '
                    f'of {left}')
            self.log_lines.append(line)
            self.get_logger().warning(line)
            self.stop_log.append((self.now_ns(), False, f'PARTIAL {source}'))
            return
        self._stops.append(StopRequest(False, source))
        self.stop_log.append((self.now_ns(), False, source))

    def _release_refusal(self, one: Optional[tuple[str, bytes]]) -> str:
        """Why a robot/stop false cannot release ('' when it can)."""
        if one is None:
            return ("a release must be attributed to one publisher, the stop's issuer or an "
                    f'operator identity (a publisher that left within {STOP_DEPARTED_S:g} s is '
                    'still a candidate)')
        gid = one[1]
        if self._is_operator(gid) or not self._stop_issuers or gid in self._stop_issuers:
            return ''
        issuers = '; '.join(describe(self._stop_seen.get(g, ('?', 0.0))[0], g) if g else
                            'an unattributed publisher' for g in sorted(self._stop_issuers))
        ops = (f'operator pids {", ".join(map(str, self._operator_pids))}'
               if self._operator_pids else 'no operator identity (operator_pids) is set')
        return f'not the issuer of the stop ({issuers}) nor an operator identity ({ops})'

    def _on_tip(self, msg: PointStamped) -> None:
        self._diag.touch(TIP)
        pt = msg.point
        if not all(map(lambda v: v == v and abs(v) != float('inf'), (pt.x, pt.y, pt.z))):
            self._rejector.reject(TIP, 'point contains NaN/inf')
            return
        if not self._tip_stamps.accept(msg.header.stamp):
            return
        self._tips.append((float(pt.x), float(pt.y)))

    def _on_prediction(self, msg: PoseArray) -> None:
        self._diag.touch(PREDICTION)
        try:
            depths, ys = pose_array_to_path(msg)
        except ValueError as exc:
            self._rejector.reject(PREDICTION, str(exc))
            return
        self._prediction = (stamp_to_ns(msg.header.stamp), depths, ys)

    # -- timer computes -----------------------------------------------------------------------
    def _advance(self) -> float:
        """Sim seconds elapsed since the last tick (and /clock publication)."""
        clk = self._sim_clock
        if clk is not None:
            dt = clk.advance(time.monotonic())
            self._sim_ns = clk.now_ns
            if clk.publish_due():
                self._clock_pub.publish(ClockMsg(clock=ns_to_stamp(clk.now_ns)))
            return dt
        now_ns = self.get_clock().now().nanoseconds
        dt = 0.0 if self._t_node is None else max(now_ns - self._t_node, 0) * 1e-9
        self._t_node = now_ns
        self._sim_ns = now_ns
        return dt

    def sources(self) -> dict[str, Source]:
        """The publisher state of tracking/tip and mpc/command, for the driver cycle."""
        out = {}
        for topic in (TIP, COMMAND):
            state, reason = self._guard.state(topic)
            out[topic] = Source(trusted=state == TRUSTED, reason=reason,
                                conflict=state in (AMBIGUOUS, CHANGED, IMPOSTOR),
                                releasable=state == CHANGED)
        return out

    def _fresh_prediction(self) -> Optional[tuple[Any, Any]]:
        if self._prediction is None:
            return None
        stamp_ns, depths, ys = self._prediction
        age_s = (self._sim_ns - stamp_ns) * 1e-9
        if -1.0 <= age_s <= self._prediction_timeout_s:
            return depths, ys
        return None

    def _on_timer(self) -> None:
        drain(self)
        dt = self._advance()
        driver = self._driver
        if self._lifecycle in ('unconfigured', 'finalized'):
            # no control cycle: the stages stay held; stops and faults wait for the first
            # cycle (none is lost), tips are dropped (stale by then), the newest plan is kept
            self._tips, self._plans = [], self._plans[-1:]
            self._limits = self._limits[-1:]
            self._publish_status(f'{self._lifecycle}: {self._lifecycle_note}',
                                 self._sim_ns * 1e-9)
            return
        subscribers = (self._joint_pub.get_subscription_count()
                       if driver.policy.waiting else 0)
        refused = self._rejector.total - self._refused_seen
        active = ([f'{self._clock_mon.sources} publishers on /clock']
                  if self._clock_mon.sources > 1 else [])
        out = driver.cycle(dt, self._sim_ns * 1e-9, subscribers=subscribers,
                           stops=self._stops, tips=self._tips, plans=self._plans,
                           prediction=self._fresh_prediction(), faults=self._faults,
                           sources=self.sources(), faults_active=active, refused=refused,
                           depth_limits=self._limits)
        self._stops, self._tips, self._plans, self._faults = [], [], [], []
        self._limits = []
        for event in out.events:
            self._handle(event)
        self._refused_seen = self._rejector.total
        self._joint_pub.publish(joint_state_to_msg(out.sample, ns_to_stamp(self._sim_ns)))
        if len(driver.robot.executed_flips) != self._flips_sent:
            self._publish_owned()
        self._cycles += 1
        self._last_cycle_wall = time.monotonic()
        self._publish_status(out.status, self._sim_ns * 1e-9)

    def _publish_owned(self) -> None:
        """robot/insertion_speed and robot/flips, when they changed (both latched)."""
        core = self._driver.robot
        speed = min(core.config.insertion_speed_mps, core.config.max_speed_mps)
        if speed != self._speed_sent:
            self._speed_pub.publish(Float64(data=float(speed)))
            self._speed_sent = speed
        flips = core.executed_flips
        if len(flips) != self._flips_sent:
            self._flips_pub.publish(flips_to_msg(flips))
            self._flips_sent = len(flips)

    def _publish_status(self, status: str, t: float) -> None:
        since = t - self._last_status_pub
        if status != self._last_status or since >= STATUS_HEARTBEAT_S or since < 0.0:
            self._status_pub.publish(String(data=status))
            self._last_status = status
            self._last_status_pub = t

    def _on_heartbeat(self) -> None:
        # no control cycle for a second of wall time: sim time without a (running) /clock
        if not self._use_sim_time or time.monotonic() - self._last_cycle_wall < 1.0:
            return
        if self._lifecycle != 'active':
            status = f'{self._lifecycle}: {self._lifecycle_note}; no /clock yet'
        elif self._cycles == 0:
            missing = self._driver.missing(self.sources(), clock_ok=False)
            status = f'waiting: {missing}'
        else:
            status = 'stalled: /clock stopped (no control cycle for more than 1 s)'
        self._status_pub.publish(String(data=status))
        self._last_status = status

    def _handle(self, event: Event) -> None:
        if isinstance(event, PublisherReleased):
            self._guard.release(event.topic)
        elif isinstance(event, Resumed):
            self._clock_mon.clear()
        if isinstance(event, (TipRefused, PlanRefused)):
            # counted and logged (rate-limited per kind of reason) by the rejector
            self.log_lines.append(str(event))
            self._rejector.reject(TIP if isinstance(event, TipRefused) else COMMAND,
                                  str(event))
            return
        self._log(event)

    def _log(self, event: Event) -> None:
        # one call site per severity: rclpy refuses a severity change at the same call site
        text = str(event)
        self.log_lines.append(text)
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
