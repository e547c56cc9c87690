"""
Tier A: the fused 1 kHz ticks of RobotDriverCore.step are the per-tick loop, bit for bit.

``RobotDriverCore.step`` runs a step's ticks fused (``_run_ticks``) when nothing can happen in
it; the reference here is the same robot with the fused path switched off, driven through the same
random sequence of plans, depth limits, heartbeats with gaps (watchdog halts and resumes),
stops, run-time changes and step lengths.  Every sample, the whole stage and robot state, the
events and the status must be equal, not close.
"""

import math

import numpy as np
import pytest

from needle_robot.robot import RobotConfig, RobotDriverCore
from needle_sim.stages import SimStages

pytestmark = pytest.mark.core


def _state(sim: RobotDriverCore) -> tuple:
    st = sim._act
    return (sim.time_s, sim.sample, sim.max_accel_seen, sim.status, sim.executed_flips,
            sim.pending_flips, sim.limit_reached_m, sim.rotation_target, st._x, st._v, st._th,
            st._om, st._rot_int, st._p, st._pv, st._p_int, st._p_prev_err)


def _drive(seed: int, fused: bool, auto_resume: bool) -> tuple[list, list, int]:
    rng = np.random.default_rng(seed)
    cfg = RobotConfig(insertion_speed_mps=float(rng.uniform(0.001, 0.004)),
                      max_depth_m=float(rng.uniform(0.03, 0.06)),
                      tracking_timeout_s=0.5, command_timeout_s=1.5,
                      watchdog_auto_resume=auto_resume)
    sim = RobotDriverCore(cfg, SimStages(cfg))
    if not fused:
        sim._quiet_until = lambda n, h: None  # the per-tick reference
    calls = [0]
    run_ticks = sim._run_ticks

    def counted(n: int, h: float, t_end: float) -> None:
        calls[0] += 1
        run_ticks(n, h, t_end)
    sim._run_ticks = counted
    states, events = [], []
    for k in range(500):
        u = rng.random()
        if u < 0.01:
            d = sim.sample.insertion
            sim.set_plan(sorted(float(x) for x in d + rng.uniform(0.0005, 0.02, size=3)))
        elif u < 0.013:
            sim.set_depth_limit(sim.sample.insertion + float(rng.uniform(0.0, 0.01)), 'test')
        elif u < 0.018:
            sim.set_stop(bool(rng.random() < 0.5))
        elif u < 0.02:
            sim.reconfigure(insertion_speed_mps=float(rng.uniform(0.001, 0.004)))
        # heartbeats, with gaps long enough for a watchdog halt now and then
        if not (200 <= k < 230 or 400 <= k < 440) and rng.random() < 0.9:
            sim.note_tracking()
        if rng.random() < 0.5:
            sim.note_command()
        dt = float(rng.choice([1 / 30, 1 / 100, 0.01, 0.0333, 0.1, 1e-3]))
        sim.step(dt)
        states.append(_state(sim))
        events.extend(str(e) for e in sim.take_events())
    return states, events, calls[0]


@pytest.mark.parametrize('seed', range(3))
@pytest.mark.parametrize('auto_resume', [False, True])
def test_fused_ticks_equal_the_tick_loop(seed: int, auto_resume: bool) -> None:
    ref_states, ref_events, ref_fused = _drive(seed, False, auto_resume)
    states, events, fused = _drive(seed, True, auto_resume)
    assert ref_fused == 0
    assert fused > 20  # the fused path was taken (until a halt that does not resume)
    assert events == ref_events
    assert len(states) == len(ref_states)
    for k, (a, b) in enumerate(zip(states, ref_states)):
        assert a == b, f'step {k}: {a} != {b}'
    # the sequences did exercise what the fused path must leave to the loop
    assert any('tracking lost' in e for e in ref_events)
    assert any(s[3].startswith(('halted', 'ended', 'done')) for s in ref_states)
    assert math.isfinite(states[-1][0])
