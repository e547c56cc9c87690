"""
Tier A: the robot driver's fail-safe policy as typed events (SafetyPolicy, RobotDriver).

Pure: the policy alone and the driver cycle over the simulated robot, on a scripted driver
clock (no ROS, no wall time): latch / resume / hold timeout / auto-resume, the operator stop
and its minimum hold, the start wait for every required input, faults, plan checks and tip
gates.
"""

from dataclasses import replace
import math
from typing import Any, Optional

import numpy as np
import pytest

from needle_robot.driver import (
    COMMAND,
    DriverCycle,
    MAX_STEP_S,
    RobotDriver,
    Source,
    StopRequest,
    TIP,
)
from needle_robot.events import (
    AutoResumeOff,
    FaultHalt,
    InputsArrived,
    InputsFresh,
    Latched,
    Level,
    PlanRefused,
    PublisherReleased,
    ReleaseByOther,
    ReleasePending,
    Resumed,
    ResumeRefused,
    RunEnded,
    StopChanged,
    StopRepeated,
    TipRefused,
    WaitEnded,
    Waiting,
    WatchdogHalt,
)
from needle_robot.flip_plan import FlipPlan, PlanLimits
from needle_robot.plausibility import TipGate, TipGateConfig
from needle_robot.robot import RobotConfig, RobotDriverCore
from needle_robot.safety import SafetyConfig, SafetyPolicy, Watchdog
from needle_sim.stages import SimStages

pytestmark = pytest.mark.core

DT = 0.01  # driver cycle (s), the node's 100 Hz


class Rig:
    """
    A RobotDriver on a scripted clock: tracking 0.3 s timeout, controller check off.

    No minimum stop hold unless asked (``stop_min_hold_s``), so a release acts at once.
    """

    def __init__(self, robot: Optional[dict] = None, **safety: Any) -> None:
        safety.setdefault('stop_min_hold_s', 0.0)
        cfg = dict(tracking_timeout_s=0.3, command_timeout_s=0.0)
        cfg.update(robot or {})
        robot_cfg = RobotConfig(**cfg)
        robot_sim = RobotDriverCore(robot_cfg, SimStages(robot_cfg))
        self.driver = RobotDriver(robot_sim, SafetyPolicy(SafetyConfig(**safety)))
        self.k = 0
        self.events: list = []
        self.last: Optional[DriverCycle] = None

    @property
    def now_s(self) -> float:
        return self.k * DT

    def run(self, cycles: int, tracking: bool, stop: Optional[bool] = None,
            subscribers: int = 0, **first: Any) -> DriverCycle:
        """``cycles`` driver cycles; ``stop`` and ``first`` go to the first; returns the last."""
        for i in range(cycles):
            self.k += 1
            extra = first if i == 0 else {}
            self.last = self.driver.cycle(DT, self.now_s, subscribers=subscribers,
                                          stop=stop if i == 0 else None, tracking=tracking,
                                          **extra)
            self.events += [(self.now_s, e) for e in self.last.events]
        assert self.last is not None
        return self.last

    def of(self, kind: type) -> list:
        return [e for _, e in self.events if isinstance(e, kind)]

    def depth(self) -> float:
        return self.driver.robot.sample.insertion


def test_watchdog_halt_latches_refuses_a_stale_resume_and_resumes_when_told_and_fresh() -> None:
    r = Rig()
    assert r.run(100, tracking=True).status == 'running'
    moving = r.depth()
    assert moving > 0.0
    # tracking lost: the core halts, the policy latches and says why
    out = r.run(50, tracking=False)
    (halt,) = r.of(WatchdogHalt)
    assert halt.reason.startswith('tracking lost for 0.3')
    assert r.of(Latched) == [Latched(halt.reason)]
    assert r.driver.policy.latched == halt.reason and r.driver.policy.hold
    assert out.status == (f'halted: {halt.reason}; holding until robot/stop false with fresh '
                          f'inputs (still {halt.reason})')
    held = r.depth()
    assert held < moving + 0.31 * 2e-3 + 1e-9
    # a resume request while still stale: refused, with the reason, in the status too
    out = r.run(1, tracking=False, stop=False)
    assert out.events == (ResumeRefused(halt.reason),)
    assert out.status.endswith(f'; resume refused: {halt.reason}')
    # tracking back: fresh, still held (no automatic resume), the status says it may resume
    out = r.run(1, tracking=True)
    assert out.events == (InputsFresh(resumed=False),)
    assert str(out.events[0]) == 'watchdog: inputs fresh again; insertion still held'
    out = r.run(50, tracking=True)
    assert '(inputs fresh, send robot/stop false to resume)' in out.status
    assert r.depth() == held and out.sample.insertion_vel == 0.0
    # told and fresh: resumed
    out = r.run(1, tracking=True, stop=False)
    assert out.events == (Resumed(halt.reason),)
    assert r.driver.policy.latched == '' and not r.driver.policy.hold
    out = r.run(20, tracking=True)
    assert out.status == 'running' and r.depth() > held


def test_hold_timeout_ends_the_run_and_nothing_resumes_it() -> None:
    r = Rig(hold_timeout_s=0.5)
    r.run(100, tracking=True)
    r.run(100, tracking=False)
    (t_latch, _), = [(t, e) for t, e in r.events if isinstance(e, Latched)]
    (t_end, ended), = [(t, e) for t, e in r.events if isinstance(e, RunEnded)]
    assert 0.5 <= t_end - t_latch < 0.5 + DT + 1e-9  # first cycle 0.5 s (driver clock) later
    assert ended.level is Level.ERROR
    assert ended.reason.startswith('held 0.5 s after tracking lost for 0.3')
    assert r.last is not None and r.last.status == f'ended: {ended.reason}'
    assert r.driver.policy.ended == ended.reason and r.driver.policy.latched == ''
    held = r.depth()
    r.run(10, tracking=True)
    out = r.run(1, tracking=True, stop=False)
    assert ResumeRefused(ended.reason) in out.events
    out = r.run(50, tracking=True)
    assert out.status.startswith('ended: ') and r.depth() == held


def test_hold_timeout_zero_holds_indefinitely() -> None:
    r = Rig(hold_timeout_s=0.0)
    r.run(100, tracking=True)
    out = r.run(int(30.0 / DT), tracking=False)
    assert not r.of(RunEnded)
    assert out.status.startswith('halted: tracking lost') and r.driver.policy.latched


def test_auto_resume_resumes_on_fresh_inputs_without_a_request() -> None:
    r = Rig(auto_resume=True)
    r.run(100, tracking=True)
    out = r.run(50, tracking=False)
    assert len(r.of(WatchdogHalt)) == 1 and not r.of(Latched)
    assert out.status.startswith('halted: tracking lost for') and 'holding' not in out.status
    held = r.depth()
    out = r.run(1, tracking=True)
    assert out.events == (InputsFresh(resumed=True),)
    out = r.run(20, tracking=True)
    assert out.status == 'running' and r.depth() > held
    assert not r.of(Resumed)


def test_operator_stop_holds_and_releases_without_the_watchdog() -> None:
    r = Rig()
    r.run(50, tracking=True)
    out = r.run(1, tracking=True, stop=True)
    assert out.events == (StopChanged(True),)
    assert out.sample.insertion_vel == 0.0
    held = r.depth()
    out = r.run(30, tracking=True)
    assert out.status == 'halted: stop requested' and r.depth() == held
    out = r.run(1, tracking=True, stop=True)  # repeated: logged, the hold starts again
    assert out.events == (StopRepeated(),)
    out = r.run(1, tracking=True, stop=False)
    assert out.events == (StopChanged(False),)  # nothing latched: nothing to resume
    r.run(20, tracking=True)
    assert r.depth() > held


def test_operator_stop_while_latched_is_in_the_status_and_release_is_a_resume_request() -> None:
    r = Rig()
    r.run(100, tracking=True)
    r.run(50, tracking=False)
    r.run(10, tracking=True)
    out = r.run(1, tracking=True, stop=True)
    assert out.status.endswith('; stop requested') and 'holding until' in out.status
    out = r.run(1, tracking=True, stop=False)
    assert out.events[0] == StopChanged(False) and isinstance(out.events[1], Resumed)


def test_hold_until_subscribers_waits_at_zero_then_starts() -> None:
    r = Rig(hold_until_subscribers=2)
    out = r.run(50, tracking=True, subscribers=1)
    assert out.status == 'waiting: 1 of 2 joint-state subscribers matched'
    assert r.depth() == 0.0 and r.driver.policy.waiting
    out = r.run(1, tracking=True, subscribers=2)
    assert out.events == (WaitEnded(2),)
    assert str(out.events[0]) == '2 subscribers of robot/joint_states: insertion starts'
    out = r.run(20, tracking=True, subscribers=2)
    assert out.status == 'running' and r.depth() > 0.0


def test_policy_alone_latches_once_and_ignores_halts_after_the_run_ended() -> None:
    p = SafetyPolicy(SafetyConfig(hold_timeout_s=1.0))
    assert not p.hold and p.status('running') == 'running'
    assert p.on_robot_event(WatchdogHalt('controller silent for 2.01 s'), 5.0) == [
        WatchdogHalt('controller silent for 2.01 s'), Latched('controller silent for 2.01 s')]
    # a second halt (the first stream fresh, the other stale) keeps the first latch
    assert p.on_robot_event(WatchdogHalt('tracking lost for 0.51 s'), 5.5) == [
        WatchdogHalt('tracking lost for 0.51 s')]
    assert p.latched == 'controller silent for 2.01 s'
    assert p.check_hold(5.99) == []
    (ended,) = p.check_hold(6.0)
    assert isinstance(ended, RunEnded) and p.ended and p.hold
    assert p.on_robot_event(WatchdogHalt('tracking lost for 0.51 s'), 7.0) == [
        WatchdogHalt('tracking lost for 0.51 s')]
    assert not p.latched
    assert p.request_stop(False) == [ResumeRefused(p.ended)]


def test_watchdog_arms_per_stream_and_reports_transitions() -> None:
    w = Watchdog(tracking_timeout_s=0.5, command_timeout_s=2.0, auto_resume=True)
    assert w.update(100.0) is None  # nothing seen: not armed
    w.note_tracking(0.0)
    assert w.update(0.5) is None
    event = w.update(0.52)
    assert event == WatchdogHalt('tracking lost for 0.52 s')
    # the reason keeps the age at the halt: the status does not change every tick
    assert w.update(0.6) is None and w.halt_reason == 'tracking lost for 0.52 s'
    w.note_tracking(0.6)
    assert w.update(0.61) == InputsFresh()
    w.note_command(0.61)
    w.note_tracking(3.0)
    assert w.update(3.0) == WatchdogHalt('controller silent for 2.39 s')
    latching = Watchdog(0.5, 0.0, auto_resume=False)
    latching.note_tracking(0.0)
    assert isinstance(latching.update(1.0), WatchdogHalt)
    latching.note_tracking(1.0)
    assert latching.update(1.01) is None and latching.halt_reason == 'tracking lost for 1.00 s'
    w.set_timeouts(5.0, 0.0)  # at run time
    w.note_tracking(3.0)
    assert w.update(7.9) == InputsFresh()  # the controller check is off now
    assert w.reason(8.1) == 'tracking lost for 5.10 s'


def test_a_stalled_cycle_steps_at_most_max_step() -> None:
    r = Rig()
    out = r.driver.cycle(5.0, 5.0)
    assert out.sample.t == pytest.approx(MAX_STEP_S)


@pytest.mark.parametrize('bad', [dict(hold_timeout_s=-1.0), dict(hold_timeout_s=float('nan')),
                                 dict(hold_until_subscribers=-1), dict(stop_min_hold_s=-0.1),
                                 dict(first_tip_depth_m=math.inf)])
def test_safety_config_refuses_bad_values(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        SafetyConfig(**bad)


# -- armed from the start ---------------------------------------------------------------------
def _cycle(r: Rig, **kw: Any) -> DriverCycle:
    r.k += 1
    r.last = r.driver.cycle(DT, r.now_s, **kw)
    r.events += [(r.now_s, e) for e in r.last.events]
    return r.last


def test_no_stage_moves_until_every_required_input_arrived_and_the_status_names_them() -> None:
    r = Rig(robot=dict(command_timeout_s=2.0))
    nobody = {TIP: Source(False, 'no publisher matched'), COMMAND: Source(False, 'none')}
    out = _cycle(r, sources=nobody, clock_ok=False)
    assert out.status == ('waiting: no /clock yet; no tracking/tip yet (no trusted publisher); '
                          'no mpc/command yet')
    assert out.events == (Waiting(out.status[len('waiting: '):]),)
    for _ in range(100):
        out = _cycle(r, sources=nobody)
    assert r.depth() == 0.0 and out.sample.insertion_vel == 0.0
    assert out.status == 'waiting: no tracking/tip yet (no trusted publisher); no mpc/command yet'
    # a trusted tracker matched and a plan: the needle may reach the image plane blind, no
    # deeper than first_tip_depth_m (2 mm), then waits for the first tip
    trusted = {TIP: Source(True, 'trusting /tracker'), COMMAND: Source(True, 'trusting /nmpc')}
    _cycle(r, sources=trusted, plans=[[]])
    assert r.of(InputsArrived)
    for k in range(200):
        out = _cycle(r, sources=trusted, plans=[[]] if k % 50 == 0 else ())
    assert out.status == 'waiting: no tracking/tip yet (held at 2.0 mm until the first tip)'
    assert 2e-3 <= r.depth() < 2e-3 + 2e-3 * DT + 1e-9 and out.sample.insertion_vel == 0.0
    out = _cycle(r, sources=trusted, tips=[(r.depth() - 1e-3, 0.0)])
    assert isinstance(out.events[-1], InputsArrived)
    for _ in range(10):
        out = _cycle(r, sources=trusted, tips=[(r.depth() - 1e-3, 0.0)])
    assert out.status == 'running' and out.sample.insertion_vel > 0.0


def test_without_the_watchdog_only_the_clock_is_required() -> None:
    r = Rig(robot=dict(command_timeout_s=2.0))
    r.driver.robot.set_watchdog_enabled(False)
    assert _cycle(r, clock_ok=False).status == 'waiting: no /clock yet'
    for _ in range(20):
        out = _cycle(r)
    assert out.status == 'running' and r.depth() > 0.0


# -- plan checks ------------------------------------------------------------------------------
LIMITS = PlanLimits(max_depth_m=0.14, max_flips=20, lead_m=0.4e-3, spacing_m=0.4e-3,
                    speed_mps=2e-3)


@pytest.mark.parametrize(('plan', 'words'), [
    (list(0.02 + 1e-6 * np.arange(100000)), '100000 flips, more than max_plan_flips = 20'),
    ([0.02, math.nan], 'flip 2 of 2 is not finite'),
    ([0.03, 0.02], 'flips not ascending: 20.000 mm after 30.000 mm'),
    ([0.02, 0.020001], '0.001 mm apart, less than a flip takes (0.400 mm at 2.00 mm/s)'),
    ([0.0095], 'new flip at 9.500 mm is behind the insertion at 10.000 mm'),
    ([0.0103], 'new flip at 10.300 mm is within the lead of the insertion at 10.000 mm: a flip '
               'needs 0.400 mm at 2.00 mm/s'),
    ([0.02, 0.15], 'flip at 150.000 mm beyond the maximum depth 140.000 mm'),
])
def test_a_plan_breaking_any_check_is_refused_as_a_whole_with_its_reason(
        plan: list, words: str) -> None:
    fp = FlipPlan(same_tol_m=5e-4)
    why = fp.check(plan, 0.010, LIMITS)
    assert words in why, why


def test_re_sent_executed_and_pending_flips_are_not_new_and_stay_valid() -> None:
    fp = FlipPlan(same_tol_m=5e-4)
    assert fp.check([0.004, 0.010], 0.0, LIMITS) == ''
    fp.set([0.004, 0.010], 0.0)
    fp.advance(0.004)
    # the controller re-sends its committed flips: 0.004 executed, 0.010 pending and about
    # to be made (inside the lead now): the plan stays valid, nothing repeats
    assert fp.check([0.004, 0.010, 0.014], 0.0099, LIMITS) == ''
    assert fp.set([0.004, 0.010, 0.014], 0.0099) == []
    assert fp.pending == (0.010, 0.014) and fp.executed == (0.004,)
    # a flip 0.1 mm from the pending one is that flip (same_tol_m), not a new one; one
    # 0.6 mm from it is new, and inside a 1 mm lead
    assert fp.check([0.0101], 0.0099, LIMITS) == ''
    assert 'within the lead' in fp.check([0.0106], 0.0099, replace(LIMITS, lead_m=1e-3))


def test_a_refused_plan_is_no_heartbeat_and_the_status_says_why() -> None:
    r = Rig(robot=dict(command_timeout_s=0.5))
    _cycle(r, tracking=True, plans=[[0.05]])
    assert r.driver.robot.pending_flips == (0.05,)
    bad = list(0.02 + 1e-6 * np.arange(100000))
    for _ in range(70):
        out = _cycle(r, tracking=True, plans=[bad])
    assert r.driver.plans_refused == 70 and r.driver.robot.pending_flips == (0.05,)
    (refused, *_) = r.of(PlanRefused)
    assert refused.reason == '100000 flips, more than max_plan_flips = 20'
    assert str(refused).endswith('(not executed, not a controller heartbeat)')
    (halt,) = r.of(WatchdogHalt)
    assert halt.reason.startswith('controller silent for 0.5')
    assert out.status.endswith('; plan refused: 100000 flips, more than max_plan_flips = 20')
    assert out.status.startswith('halted: controller silent for 0.5')


# -- tip gates --------------------------------------------------------------------------------
def test_tip_gates_depth_and_innovation() -> None:
    gate = TipGate(TipGateConfig(x_tol_m=5e-4, latency_s=1.0, innovation_m=1e-3, halt_after=3))
    lo, hi = gate.x_window(0.020, 1e-3, 2e-3)
    assert lo == pytest.approx(0.020 - 1e-3 - 2e-3 - 5e-4) and hi == pytest.approx(0.0205)
    assert gate.check(0.019, 0.0, 0.020, 1e-3, 2e-3) == ''
    assert 'tip x 22.500 mm outside [16.500 mm, 20.500 mm]' in gate.check(
        0.0225, 0.0, 0.020, 1e-3, 2e-3)
    pred = (np.array([0.018, 0.030]), np.array([0.0, 1.2e-3]))
    assert gate.check(0.019, 1e-4, 0.020, 1e-3, 2e-3, pred) == ''
    why = gate.check(0.019, 2.6e-3, 0.020, 1e-3, 2e-3, pred)
    assert 'is 2.500 mm from the prediction 0.100 mm at x 19.000 mm (bound 1.000 mm)' in why
    assert gate.refused == 2 and gate.in_row == 1
    # an open-loop prediction (from the entry point, before any tip) is not used
    open_loop = (np.array([0.0, 0.030]), np.array([0.0, 0.0]))
    assert gate.check(0.019, 2.6e-3, 0.020, 1e-3, 2e-3, open_loop) == ''


def test_implausible_tips_are_no_heartbeat_and_a_run_of_them_halts() -> None:
    r = Rig(robot=dict(insertion_speed_mps=2e-3))
    r.driver.gate.config = TipGateConfig(halt_after=5)
    for _ in range(50):
        _cycle(r, tips=[(r.depth() - 1e-3, 0.0)])
    assert r.last is not None and r.last.status == 'running'
    for _ in range(4):
        out = _cycle(r, tips=[(r.depth() + 2.5e-3, 0.0)])
    assert len(r.of(TipRefused)) == 4 and not r.of(FaultHalt)
    out = _cycle(r, tips=[(r.depth() + 2.5e-3, 0.0)])
    (fault,) = r.of(FaultHalt)
    assert fault.reason.startswith('5 implausible tips in a row (last: tip x ')
    assert out.sample.insertion_vel == 0.0 and r.driver.policy.latched == fault.reason


# -- faults, auto-resume, release -------------------------------------------------------------
def test_a_fault_latches_at_once_even_with_auto_resume_and_a_release_needs_trusted_inputs(
        ) -> None:
    r = Rig(auto_resume=True, stop_min_hold_s=0.2)
    ok = {TIP: Source(True, 'trusting /tracker')}
    for _ in range(20):
        _cycle(r, tracking=True, sources=ok)
    changed = {TIP: Source(False, 'publisher changed from /tracker to /spoofer', conflict=True,
                           releasable=True)}
    out = _cycle(r, tracking=True, sources=changed,
                 faults=['tracking/tip untrusted: publisher changed'])
    assert out.sample.insertion_vel == 0.0  # in the same cycle
    assert r.of(AutoResumeOff) and r.of(FaultHalt)
    held = r.depth()
    for _ in range(50):
        out = _cycle(r, tracking=True, sources=changed)
    assert r.depth() == held, 'auto-resume never applies after a fault'
    assert 'still tracking/tip untrusted (publisher changed from /tracker to /spoofer)' \
        in out.status
    # the explicit release accepts the changed publisher, and waits a minimum hold
    out = _cycle(r, tracking=True, sources=changed, stops=[StopRequest(False, '/operator')])
    assert PublisherReleased(TIP, '/operator') in out.events
    assert isinstance(out.events[-1], ReleasePending)
    t_release = r.now_s
    while not r.of(Resumed):
        out = _cycle(r, tracking=True, sources=ok)
    assert r.now_s - t_release >= 0.2 - 1e-9
    (resumed,) = r.of(Resumed)
    assert resumed.source == '/operator'
    for _ in range(10):
        out = _cycle(r, tracking=True, sources=ok)
    assert out.status == 'running' and r.depth() > held


def test_a_refused_input_keeps_auto_resume_off_for_the_refusal_memory() -> None:
    r = Rig(auto_resume=True, refusal_memory_s=5.0)
    r.run(50, tracking=True)
    out = _cycle(r, tracking=True, refused=1)
    assert out.events == (AutoResumeOff('1 refused input(s): a halt within 5 s latches'),)
    assert not r.driver.policy.auto_resume_applies(r.now_s)
    r.run(50, tracking=False)
    assert r.of(Latched), 'a halt within the refusal memory latches'
    out = r.run(20, tracking=True)
    assert out.sample.insertion_vel == 0.0 and 'holding until robot/stop false' in out.status
    r.run(1, tracking=True, stop=False)
    assert r.of(Resumed)
    # clean for longer than the memory: a halt resumes by itself again
    r.run(600, tracking=True)
    assert r.driver.policy.auto_resume_applies(r.now_s)
    n_latched = len(r.of(Latched))
    r.run(50, tracking=False)
    out = r.run(20, tracking=True)
    assert len(r.of(Latched)) == n_latched and out.status == 'running'
    # a refused input during an automatic halt latches it
    r.run(50, tracking=False)
    out = _cycle(r, tracking=False, refused=1)
    assert isinstance(out.events[-1], Latched) or any(isinstance(e, Latched)
                                                      for e in out.events)
    out = r.run(20, tracking=True)
    assert 'holding until robot/stop false' in out.status


def test_stop_holds_at_least_the_minimum_hold_and_a_release_by_another_is_said() -> None:
    r = Rig(stop_min_hold_s=0.5)
    r.run(50, tracking=True)
    # stop then release in one cycle: held for the minimum hold all the same
    out = _cycle(r, tracking=True, stops=[StopRequest(True, '/a'), StopRequest(False, '/b')])
    assert out.events[0] == StopChanged(True, '/a', 0.5)
    assert out.events[1] == ReleaseByOther('/b', '/a')
    assert isinstance(out.events[2], ReleasePending) and out.events[2].wait_s == 0.5
    assert out.status == 'halted: stop requested; release pending (minimum hold)'
    zero = [out.sample]
    t0 = r.now_s
    while not any(isinstance(e, StopChanged) and not e.stop for e in out.events):
        out = _cycle(r, tracking=True)
        zero.append(out.sample)
    assert r.now_s - t0 >= 0.5 - 1e-9
    assert all(s.insertion_vel == 0.0 for s in zero)
    assert StopChanged(False, '/b') in out.events
    assert str(StopChanged(True, '/a', 0.5)) == ('operator stop by /a: insertion held (at '
                                                 'least 0.5 s)')
    r.run(10, tracking=True)
    assert r.last is not None and r.last.status == 'running'


def test_the_status_is_stable_while_halted() -> None:
    r = Rig()
    r.run(50, tracking=True)
    r.run(40, tracking=False)
    assert r.of(Latched)
    statuses = set()
    for _ in range(300):
        statuses.add(_cycle(r, tracking=False).status)
    assert len(statuses) == 1, statuses
    (status,) = statuses
    assert status.startswith('halted: tracking lost for 0.3')
