"""Tier A: the robot driver core (rotation PID, probe tracking, limits, stop, watchdog, plan)."""

import math

import numpy as np
import pytest

from needle_robot_sim.robot import RobotConfig, RobotSim, RPM_300

pytestmark = pytest.mark.core


def _run(sim: RobotSim, seconds: float, dt: float = 1e-3) -> list:
    return [sim.step(dt) for _ in range(int(round(seconds / dt)))]


@pytest.mark.parametrize('depth', [0.0, 0.05])
def test_rotation_step_180_degrees_within_0p2_s_small_overshoot(depth: float) -> None:
    sim = RobotSim(RobotConfig(insertion_speed_mps=0.002))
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
    sim = RobotSim(cfg)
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
    sim = RobotSim(cfg)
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
    sim = RobotSim()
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
    sim = RobotSim(RobotConfig(tracking_timeout_s=0.5, command_timeout_s=2.0))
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
    sim = RobotSim(RobotConfig(tracking_timeout_s=0.2))
    sim.set_watchdog_enabled(False)
    sim.note_tracking()
    _run(sim, 1.0, dt=0.01)
    assert sim.status == 'running'


def test_plan_flips_at_depths_once_late_ones_at_once_old_ones_dropped() -> None:
    sim = RobotSim(RobotConfig(insertion_speed_mps=0.005, flip_late_tol_m=1e-3,
                               command_timeout_s=0.0))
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
    assert sim.executed_flips[-1] == pytest.approx(x - 0.5e-3)
    assert len(warnings) == 1 and 'dropped' in warnings[0]
    with pytest.raises(ValueError, match='finite'):
        sim.set_plan([math.nan])
