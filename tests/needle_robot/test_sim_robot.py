"""Tier A: the robot driver core (rotation PID, probe tracking, limits, stop, watchdog, plan)."""

import math
from typing import Optional

import numpy as np
import pytest

from needle_robot.actuators import Actuators, JointReading
from needle_robot.events import FlipDropped, InputsFresh, WatchdogHalt
from needle_robot.flip_plan import FlipPlan
from needle_robot.robot import RobotConfig, RobotDriverCore, RPM_300
from needle_sim.stages import SimStages

pytestmark = pytest.mark.core


def _core(cfg: Optional[RobotConfig] = None) -> RobotDriverCore:
    cfg = cfg if cfg is not None else RobotConfig()
    return RobotDriverCore(cfg, SimStages(cfg))


def _run(sim: RobotDriverCore, seconds: float, dt: float = 1e-3) -> list:
    return [sim.step(dt) for _ in range(int(round(seconds / dt)))]


@pytest.mark.parametrize('depth', [0.0, 0.05])
def test_rotation_step_180_degrees_within_0p2_s_small_overshoot(depth: float) -> None:
    sim = _core(RobotConfig(insertion_speed_mps=0.002))
    while sim.sample.insertion < depth:
        sim.step(0.01)
    sim.set_plan([sim.sample.insertion])  # due now: flip to pi
    t0 = sim.time_s
    samples = _run(sim, 0.5)
    t = np.array([s.t - t0 for s in samples])
    th = np.array([s.rotation for s in samples])
    om = np.array([s.rotation_vel for s in samples])
    assert sim.rotation_target == pytest.approx(math.pi)
    err_after = np.abs(th[t >= 0.2] - math.pi)
    assert np.max(err_after) < math.radians(2.0)  # settled within 0.2 s
    assert math.degrees(max(np.max(th) - math.pi, 0.0)) < 5.0  # overshoot
    assert np.max(np.abs(om)) <= RPM_300 + 1e-9  # 300 rpm
    # and back: the second flip returns to 0
    sim.set_plan([sim.sample.insertion + 1e-9])
    _run(sim, 0.3)
    assert abs(sim.sample.rotation) < math.radians(2.0)


def test_probe_follows_tip_with_bounded_error() -> None:
    cfg = RobotConfig()
    sim = _core(cfg)
    errs = []
    for _ in range(3000):  # 30 s at 2 mm/s
        s = sim.step(0.01)
        errs.append(s.probe - (s.insertion - cfg.probe_offset_m))
    errs = np.abs(np.array(errs))
    assert np.max(errs) < 5e-5  # 0.05 mm (under one pixel of 0.063 mm)
    assert np.max(errs[500:]) < 1e-5


def test_limits_hold_whatever_it_is_told() -> None:
    cfg = RobotConfig(insertion_speed_mps=0.05, max_speed_mps=0.005, max_accel_mps2=0.02,
                      max_depth_m=0.03)
    sim = _core(cfg)
    samples = _run(sim, 8.0, dt=0.005)
    v = np.array([s.insertion_vel for s in samples])
    x = np.array([s.insertion for s in samples])
    assert np.max(v) <= cfg.max_speed_mps + 1e-12
    assert np.max(x) <= cfg.max_depth_m + 1e-12
    assert x[-1] == pytest.approx(cfg.max_depth_m)
    assert sim.max_accel_seen <= cfg.max_accel_mps2 + 1e-9
    assert sim.status.startswith('done')
    with pytest.raises(ValueError, match='max_rotation_rate_rad_s'):
        RobotConfig(max_rotation_rate_rad_s=40.0)
    with pytest.raises(ValueError, match='control_rate_hz'):
        RobotConfig(control_rate_hz=100.0)


def test_stop_halts_at_once_and_holds_then_resumes() -> None:
    sim = _core()
    _run(sim, 2.0, dt=0.01)
    sim.set_stop(True)
    x_stop = sim.sample.insertion
    assert sim.sample.insertion_vel == 0.0
    _run(sim, 1.0, dt=0.01)
    assert sim.sample.insertion == x_stop
    assert sim.status == 'halted: stop requested'
    sim.set_stop(False)
    _run(sim, 1.0, dt=0.01)
    assert sim.sample.insertion > x_stop


def test_watchdog_halts_when_tracking_stale_and_says_why() -> None:
    sim = _core(RobotConfig(tracking_timeout_s=0.5, command_timeout_s=2.0))
    _run(sim, 1.0, dt=0.01)  # not armed yet: no message seen
    assert sim.status == 'running'
    for _ in range(100):
        sim.note_tracking()
        sim.note_command()
        sim.step(0.01)
    x0 = sim.sample.insertion
    for _ in range(100):  # tracker silent for 1 s, controller still alive
        sim.note_command()
        sim.step(0.01)
    assert sim.status.startswith('halted: tracking lost for')
    assert sim.sample.insertion < x0 + 0.5 * 2e-3 * 1.02 + 1e-5  # at most 0.5 s worth
    x_h = sim.sample.insertion
    sim.note_command()
    sim.step(0.01)
    assert sim.sample.insertion == x_h
    sim.note_tracking()
    sim.note_command()
    sim.step(0.01)
    assert sim.status == 'running'  # auto resume once fresh
    _run(sim, 2.5, dt=0.01)  # nothing at all now: controller silent too
    assert 'halted' in sim.status
    assert any('watchdog' in m for m in sim.messages)


def test_watchdog_can_be_disabled() -> None:
    sim = _core(RobotConfig(tracking_timeout_s=0.2))
    sim.set_watchdog_enabled(False)
    sim.note_tracking()
    _run(sim, 1.0, dt=0.01)
    assert sim.status == 'running'


def test_plan_flips_at_depths_once_passed_ones_dropped_never_late() -> None:
    sim = _core(RobotConfig(insertion_speed_mps=0.005, command_timeout_s=0.0))
    sim.set_plan([0.004, 0.010])
    while sim.sample.insertion < 0.0045:
        sim.step(0.01)
    assert sim.executed_flips == (0.004,)
    assert sim.rotation_target == pytest.approx(math.pi)
    sim.set_plan([0.004, 0.010])  # re-sent: 0.004 must not repeat
    assert sim.executed_flips == (0.004,)
    while sim.sample.insertion < 0.0105:
        sim.step(0.01)
    assert sim.executed_flips == (0.004, 0.010)
    assert sim.rotation_target == pytest.approx(0.0)
    while sim.sample.insertion < 0.020:
        sim.step(0.01)
    x = sim.sample.insertion
    warnings = sim.set_plan([x - 0.5e-3, x - 5e-3])  # one just passed, one long past
    assert sim.executed_flips == (0.004, 0.010)  # a passed flip is never executed late
    assert len(warnings) == 2 and all('dropped' in w for w in warnings)
    with pytest.raises(ValueError, match='finite'):
        sim.set_plan([math.nan])


def test_core_events_are_typed_and_messages_keep_their_text() -> None:
    sim = _core(RobotConfig(tracking_timeout_s=0.5, command_timeout_s=0.0))
    sim.note_tracking()
    _run(sim, 1.0, dt=0.01)
    sim.note_tracking()
    sim.step(0.01)
    _run(sim, 0.3, dt=0.01)
    x = sim.sample.insertion
    assert sim.set_plan([x - 0.01]) == [str(FlipDropped(x - 0.01, x))]
    events = sim.take_events()
    assert [type(e) for e in events] == [WatchdogHalt, InputsFresh, FlipDropped]
    assert events[0].reason.startswith('tracking lost for 0.5')
    assert sim.messages == [str(e) for e in events]
    assert sim.messages[0].endswith('; insertion halted')
    assert sim.take_events() == []  # drained; messages keep the history


class Recording:
    """Wraps an Actuators implementation and records the calls the driver core makes."""

    def __init__(self, inner: Actuators) -> None:
        self.inner = inner
        self.calls: list[tuple] = []

    def read(self) -> JointReading:
        self.calls.append(('read',))
        return self.inner.read()

    def hold_insertion(self) -> None:
        self.calls.append(('hold',))
        self.inner.hold_insertion()

    def drive_insertion(self, velocity_mps: float, h_s: float) -> None:
        self.calls.append(('insertion', velocity_mps, h_s))
        self.inner.drive_insertion(velocity_mps, h_s)

    def drive_rotation(self, angle_rad: float, h_s: float) -> None:
        self.calls.append(('rotation', angle_rad, h_s))
        self.inner.drive_rotation(angle_rad, h_s)

    def drive_probe(self, position_m: float, h_s: float) -> None:
        self.calls.append(('probe', position_m, h_s))
        self.inner.drive_probe(position_m, h_s)


def test_the_core_drives_any_actuators_through_the_protocol_per_tick() -> None:
    cfg = RobotConfig(max_depth_m=0.01, insertion_speed_mps=0.004, max_accel_mps2=0.01,
                      command_timeout_s=0.0)
    rec = Recording(SimStages(cfg))
    sim, ref = RobotDriverCore(cfg, rec), _core(cfg)
    for s in (sim, ref):
        s.set_plan([0.002])
    rec.calls.clear()
    a = [sim.step(0.01) for _ in range(400)]
    b = [ref.step(0.01) for _ in range(400)]
    assert a == b  # the same trajectory as the built-in simulated stages
    per_tick = [c[0] for c in rec.calls[:5]]
    assert per_tick == ['read', 'insertion', 'read', 'rotation', 'probe']
    drives = [c for c in rec.calls if c[0] != 'read']
    h = 1.0 / cfg.control_rate_hz
    assert all(c[-1] == pytest.approx(h) for c in drives)
    v = np.array([c[1] for c in drives if c[0] == 'insertion'])
    assert np.max(v) <= cfg.insertion_speed_mps + 1e-12  # the driver limits the set-point
    until_end = v[:np.flatnonzero(v == 0.0)[0]]  # the stage's end stop zeroes it at the end
    assert np.max(np.abs(np.diff(until_end))) <= cfg.max_accel_mps2 * h + 1e-12
    targets = {c[1] for c in drives if c[0] == 'rotation'}
    assert targets == {0.0, math.pi}  # the plan's flip at 2 mm
    probe = [(c[1], s.insertion) for c, s in zip([c for c in drives if c[0] == 'probe'][9::10],
                                                 a)]
    assert all(t == pytest.approx(x - cfg.probe_offset_m) for t, x in probe)
    assert a[-1].insertion == pytest.approx(cfg.max_depth_m)
    sim.set_stop(True)
    rec.calls.clear()
    sim.step(0.002)
    assert [c[0] for c in rec.calls].count('hold') == 2 and not any(
        c[0] == 'insertion' for c in rec.calls)


def test_flip_plan_alternates_the_target_and_reports_dropped_depths() -> None:
    plan = FlipPlan(same_tol_m=5e-4)
    assert plan.set([0.010, 0.004], depth_now_m=0.0) == []
    assert plan.pending == (0.004, 0.010) and plan.rotation_target == 0.0
    plan.advance(0.0045)
    assert plan.executed == (0.004,) and plan.rotation_target == math.pi
    dropped = plan.set([0.0042, 0.001, 0.0040, 0.012], depth_now_m=0.0045)
    assert dropped == [FlipDropped(0.001, 0.0045)]  # 0.0042 and 0.0040 are the executed flip
    assert plan.pending == (0.012,)
    # 0.2 mm late: dropped and reported, never executed late
    assert plan.set([0.0048], depth_now_m=0.005) == [FlipDropped(0.0048, 0.005)]
    assert plan.executed == (0.004,) and plan.rotation_target == math.pi
    with pytest.raises(ValueError, match='finite'):
        plan.set([0.02, math.inf], depth_now_m=0.005)
    assert plan.pending == ()  # the last accepted plan stays
