"""
The robot driver's cycle: the robot core under the fail-safe policy (ROS-free).

``RobotDriver.cycle`` is what the robot_driver node does at each timer tick, with the messages
already converted and their publishers identified: the start wait, the publisher states of the
inputs, new faults, every stop request in order, the tips and the plans go in; tips pass the
plausibility gates (``plausibility.TipGate``) and plans the plan checks
(``RobotDriverCore.check_plan``) before they count as heartbeats; the robot steps, its events pass
through the ``SafetyPolicy`` (which may latch a halt, release it, or end the run), and the joint
sample, the status text and the events of the cycle come out.  The policy's ``hold`` is
applied to the robot as its stop before and after the step.

Armed from the start: the policy holds the insertion while a required input has never
arrived (``missing``): the clock (under sim time), a tip (``tracking_timeout_s`` > 0; with a
trusted tracker matched the insertion may reach ``first_tip_depth_m`` first, as the needle
shows in the image plane only once it passes it) and a plan (``command_timeout_s`` > 0); with
the watchdog disabled only the clock is required.
"""

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from needle_robot.actuators import JointSample
from needle_robot.events import Event, PlanRefused, TipRefused
from needle_robot.plausibility import TipGate
from needle_robot.robot import RobotDriverCore
from needle_robot.safety import SafetyPolicy

MAX_STEP_S = 1.0  # a longer gap between cycles (a stalled timer) is stepped as 1 s
TIP = 'tracking/tip'
COMMAND = 'mpc/command'
DEPTH_LIMIT = 'mpc/depth_limit'


@dataclass(frozen=True)
class StopRequest:
    """One robot/stop message: ``stop`` and who sent it (``source``, '' unknown)."""

    stop: bool
    source: str = ''


@dataclass(frozen=True)
class Source:
    """
    The publisher state of an input.

    Attributes
    ----------
    trusted : one identified publisher, the trusted one.
    reason : why not trusted (or whom it trusts).
    conflict : a second publisher, or a publisher other than the trusted one: a release is
        refused while so (a conflict halts the driver when it starts: a fault).
    releasable : a single publisher that is not the trusted one: an explicit release would
        accept it.

    """

    trusted: bool
    reason: str = ''
    conflict: bool = False
    releasable: bool = False


@dataclass(frozen=True)
class DriverCycle:
    """One cycle's output: the joint sample, the driver status and the events (oldest first)."""

    sample: JointSample
    status: str
    events: tuple[Event, ...]


class RobotDriver:
    """
    The robot core (``RobotDriverCore``, any actuators) driven under a ``SafetyPolicy``.

    Parameters
    ----------
    robot : the robot core (its watchdog enabled or not as wanted).
    policy : the fail-safe policy; while it holds (e.g. waiting for inputs) the robot is
        stopped from the start.
    gate : the tip plausibility gates (default bounds when None).
    require_depth_limit : the insertion waits for the controller's first ``mpc/depth_limit``
        (an obstacle scenario: the clearance check must be running before anything moves).

    """

    def __init__(self, robot: RobotDriverCore, policy: SafetyPolicy,
                 gate: Optional[TipGate] = None, require_depth_limit: bool = False) -> None:
        self.robot = robot
        self.policy = policy
        self.gate = gate if gate is not None else TipGate()
        self.require_depth_limit = bool(require_depth_limit)
        self.seen_depth_limit = False
        self.plans_refused = 0
        self.plan_refusal = ''  # the reason of the last refused plan, until one is accepted
        self.seen_tip = False
        self.seen_plan = False
        # the driver clock (s) the watchdog dates the last tip / plan that counted at: the
        # start of the step of the cycle that took it (the previous cycle's time)
        self.last_tip_s: Optional[float] = None
        self.last_plan_s: Optional[float] = None
        self._applied_stop: Optional[bool] = None
        # a hold from outside the policy (the node's lifecycle: not active); '' = none
        self.held = ''
        robot.set_stop(True)  # held until the first cycle says otherwise

    def set_held(self, reason: str) -> None:
        """
        Hold the stages for ``reason`` whatever the policy says ('' releases this hold).

        Applied at once (the robot core's stop), and at every cycle until released; the policy
        keeps taking the inputs meanwhile, so its state (heartbeats, latches) stays current.
        """
        self.held = reason
        self._apply_stop()

    def missing(self, sources: Optional[Mapping[str, Source]] = None,
                clock_ok: bool = True) -> str:
        """The required inputs that have never arrived ('' when none), as status text."""
        robot = self.robot
        cfg = robot.config
        items = []
        if not clock_ok:
            items.append('no /clock yet')
        armed = robot.watchdog_enabled
        if armed and cfg.tracking_timeout_s > 0.0 and not self.seen_tip:
            src = (sources or {}).get(TIP)
            first = self.policy.config.first_tip_depth_m
            if src is not None and not src.trusted:
                items.append('no tracking/tip yet (no trusted publisher)')
            elif robot.sample.insertion >= first:
                items.append(f'no tracking/tip yet (held at {first * 1e3:.1f} mm until the '
                             'first tip)')
        if armed and cfg.command_timeout_s > 0.0 and not self.seen_plan:
            items.append('no mpc/command yet')
        if self.require_depth_limit and not self.seen_depth_limit:
            items.append(f'no {DEPTH_LIMIT} yet')
        return '; '.join(items)

    def cycle(self, dt_s: float, now_s: float, *, subscribers: int = 0,
              stop: Optional[bool] = None, tracking: bool = False,
              plans: Sequence[Sequence[float]] = (), stops: Sequence[StopRequest] = (),
              tips: Sequence[tuple[float, float]] = (),
              prediction: Optional[tuple[np.ndarray, np.ndarray]] = None,
              faults: Sequence[str] = (), sources: Optional[Mapping[str, Source]] = None,
              faults_active: Sequence[str] = (), refused: int = 0,
              clock_ok: bool = True,
              depth_limits: Sequence[tuple[float, str]] = ()) -> DriverCycle:
        """
        Run one driver cycle.

        Parameters
        ----------
        dt_s : time since the last cycle (s); stepped as at most ``MAX_STEP_S``.
        now_s : the driver clock (s), for holds and the hold timeout.
        subscribers : joint-state subscribers matched now (for the start wait).
        stop : a robot/stop request of unknown origin (None: none); after ``stops``.
        tracking : a tracker heartbeat whose position needs no check (e.g. a test).
        plans : the plans (flip depths, m) received since the last cycle, oldest first.
        stops : the robot/stop messages since the last cycle, oldest first.
        tips : the tips (x, y in m) accepted by the node's checks (trusted publisher, stamp).
        prediction : a fresh model prediction (depths, y; m) for the innovation gate, or None.
        faults : faults noticed since the last cycle (each halts and latches).
        sources : the publisher state of the inputs (keys ``TIP``, ``COMMAND``).
        faults_active : faults still present (a release is refused while any).
        refused : inputs the node refused since the last cycle (auto-resume stops applying).
        clock_ok : the node's clock runs (False: sim time and no /clock yet).
        depth_limits : the controller's depth limits since the last cycle (m, inf: none; with
            the reason), oldest first, from its trusted publisher; the newest applies.

        """
        policy = self.policy
        robot = self.robot
        events: list[Event] = []
        events += policy.note_subscribers(subscribers)
        sources = sources or {}
        policy.note_sources({t: s.reason for t, s in sources.items() if s.conflict},
                            [t for t, s in sources.items() if s.releasable], faults_active)
        for reason in faults:
            events += policy.fault(reason, now_s)
        requests = list(stops) + ([StopRequest(bool(stop))] if stop is not None else [])
        for req in requests:
            events += policy.request_stop(req.stop, now_s, req.source)
        n_refused = refused
        if tracking:
            robot.note_tracking()
            self.seen_tip = True
        depth = robot.sample.insertion
        for x, y in tips:
            why = self.gate.check(x, y, depth, robot.config.probe_offset_m, robot.speed_mps,
                                  prediction)
            if why:
                n_refused += 1
                events.append(TipRefused(why))
                if self.gate.halting:
                    n = self.gate.in_row
                    self.gate.in_row = 0
                    events += policy.fault(f'{n} implausible tips in a row (last: {why})', now_s)
                continue
            robot.note_tracking()
            self.seen_tip = True
            self.last_tip_s = now_s - dt_s
        for plan in plans:
            why = robot.check_plan(plan)
            if why:
                n_refused += 1
                self.plans_refused += 1
                self.plan_refusal = why
                events.append(PlanRefused(why))
                continue
            robot.set_plan(plan)
            self.seen_plan = True
            self.last_plan_s = now_s - dt_s
            self.plan_refusal = ''
        for limit, reason in depth_limits:
            robot.set_depth_limit(limit, reason)
            self.seen_depth_limit = True
        events += policy.note_refused(n_refused, now_s)
        events += policy.note_missing(self.missing(sources, clock_ok))
        self._apply_stop()
        sample = robot.step(min(dt_s, MAX_STEP_S))
        for event in robot.take_events():
            events += policy.on_robot_event(event, now_s)
        events += policy.check_hold(now_s)
        self._apply_stop()
        status = policy.status(robot.status, subscribers)
        if self.held and not policy.ended:
            status = f'inactive: {self.held}'
        if self.plan_refusal and not policy.ended:
            status += f'; plan refused: {self.plan_refusal}'
        return DriverCycle(sample, status, tuple(events))

    def _apply_stop(self) -> None:
        hold = self.policy.hold or bool(self.held)
        if hold != self._applied_stop:
            self.robot.set_stop(hold)
            self._applied_stop = hold
