"""
Tier A: the robot driver's fail-safe policy as typed events (SafetyPolicy, RobotDriver).

Pure: the policy alone and the driver cycle over the simulated robot, on a scripted driver
clock (no ROS, no wall time).
"""

from typing import Any, Optional

import pytest

from needle_robot_sim.driver import DriverCycle, MAX_STEP_S, RobotDriver
from needle_robot_sim.events import (
    InputsFresh,
    Latched,
    Level,
    Resumed,
    ResumeRefused,
    RunEnded,
    StopChanged,
    WaitEnded,
    WatchdogHalt,
)
from needle_robot_sim.robot import RobotConfig, RobotSim
from needle_robot_sim.safety import SafetyConfig, SafetyPolicy, Watchdog

pytestmark = pytest.mark.core

DT = 0.01  # driver cycle (s), the node's 100 Hz


class Rig:
    """A RobotDriver on a scripted clock: tracking 0.3 s timeout, controller check off."""

    def __init__(self, **safety: Any) -> None:
        robot = RobotSim(RobotConfig(tracking_timeout_s=0.3, command_timeout_s=0.0))
        self.driver = RobotDriver(robot, SafetyPolicy(SafetyConfig(**safety)))
        self.k = 0
        self.events: list = []
        self.last: Optional[DriverCycle] = None

    @property
    def now_s(self) -> float:
        return self.k * DT

    def run(self, cycles: int, tracking: bool, stop: Optional[bool] = None,
            subscribers: int = 0) -> DriverCycle:
        """``cycles`` driver cycles; ``stop`` is sent in the first one; returns the last."""
        for i in range(cycles):
            self.k += 1
            self.last = self.driver.cycle(DT, self.now_s, subscribers=subscribers,
                                          stop=stop if i == 0 else None, tracking=tracking)
            self.events += [(self.now_s, e) for e in self.last.events]
        assert self.last is not None
        return self.last

    def of(self, kind: type) -> list:
        return [e for _, e in self.events if isinstance(e, kind)]

    def depth(self) -> float:
        assert self.last is not None
        return self.last.sample.insertion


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
    out = r.run(1, tracking=True, stop=True)  # repeated: no change, no event
    assert out.events == ()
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
    assert w.update(0.6) is None and w.halt_reason == 'tracking lost for 0.60 s'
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


def test_a_stalled_cycle_steps_at_most_max_step() -> None:
    r = Rig()
    out = r.driver.cycle(5.0, 5.0)
    assert out.sample.t == pytest.approx(MAX_STEP_S)


@pytest.mark.parametrize('bad', [dict(hold_timeout_s=-1.0), dict(hold_timeout_s=float('nan')),
                                 dict(hold_until_subscribers=-1)])
def test_safety_config_refuses_bad_values(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        SafetyConfig(**bad)
