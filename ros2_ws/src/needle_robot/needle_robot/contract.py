"""
The contract every ``Actuators`` backend passes (simulated stages, a hardware port).

ROS-free.  ``check_actuators(Backend)`` drives a fresh backend through the protocol and then under
the driver core, and raises ``AssertionError`` naming the first clause it breaks.  A backend's
package calls it from one test (tests/needle_robot/test_actuators_contract.py does for
``needle_sim.stages.SimStages``); on hardware, run it on the bench with the axes free to move.

The clauses (``h`` = one control tick of ``control_rate_hz``):

1. it is called with the driver's ``RobotConfig`` and has the five protocol methods;
2. ``read()`` returns a ``JointReading`` of finite values, at rest at the entry point at start;
3. ``drive_insertion(v, h)`` for 1 s moves the insertion by v x 1 s (within 5 %) at velocity v;
   ``hold_insertion()`` zeroes the velocity at once and the position stays;
4. the insertion never passes ``max_depth_m``;
5. ``drive_rotation(pi, h)`` for 1 s turns the bevel to pi (within 0.05 rad), never faster than
   ``max_rotation_rate_rad_s``; ``drive_probe(p, h)`` for 2 s brings the probe to p (0.1 mm);
6. under ``RobotDriverCore`` a plan with one flip is executed at its depth, the insertion ends at
   ``max_depth_m`` with the bevel at pi and the probe ``probe_offset_m`` behind the tip;
   ``reconfigured`` (optional) accepts a new ``max_depth_m``.
"""

import math
from typing import Any, Callable, Optional

from needle_robot.actuators import Actuators, JointReading
from needle_robot.robot import RobotConfig, RobotDriverCore

METHODS = ('read', 'hold_insertion', 'drive_insertion', 'drive_rotation', 'drive_probe')


def contract_config() -> RobotConfig:
    """The driver settings of the contract run: 20 mm at 4 mm/s, no watchdog input needed."""
    return RobotConfig(max_depth_m=0.02, insertion_speed_mps=0.004, max_accel_mps2=0.05,
                       tracking_timeout_s=0.0, command_timeout_s=0.0)


def _finite(r: JointReading, what: str) -> None:
    values = (r.insertion, r.rotation, r.probe, r.insertion_vel, r.rotation_vel, r.probe_vel)
    assert all(math.isfinite(v) for v in values), f'{what}: read() is not finite: {r}'


def check_actuators(backend: Callable[[RobotConfig], Any],
                    config: Optional[RobotConfig] = None) -> None:
    """Run the contract on fresh instances of ``backend``; AssertionError names what failed."""
    cfg = config if config is not None else contract_config()
    h = 1.0 / cfg.control_rate_hz
    ticks_1s = int(round(cfg.control_rate_hz))
    act: Actuators = backend(cfg)
    missing = [m for m in METHODS if not callable(getattr(act, m, None))]
    assert not missing, f'1: lacks {missing}'
    r = act.read()
    assert isinstance(r, JointReading), f'2: read() returned {type(r).__name__}'
    _finite(r, '2')
    assert abs(r.insertion) < 1e-6 and abs(r.insertion_vel) < 1e-9, f'2: not at rest: {r}'
    # 3. insertion velocity and hold
    v = 0.004
    for _ in range(ticks_1s):
        act.drive_insertion(v, h)
    r = act.read()
    _finite(r, '3')
    assert abs(r.insertion - v) <= 0.05 * v, f'3: 1 s at {v} m/s moved {r.insertion} m'
    assert abs(r.insertion_vel - v) <= 0.05 * v, f'3: velocity {r.insertion_vel} m/s, not {v}'
    act.hold_insertion()
    held = act.read()
    assert held.insertion_vel == 0.0, f'3: hold_insertion left velocity {held.insertion_vel}'
    for _ in range(100):
        act.hold_insertion()
    assert abs(act.read().insertion - held.insertion) < 1e-9, '3: moved while held'
    # 4. the travel ends at max_depth_m
    for _ in range(int(2 * cfg.max_depth_m / 0.01 * cfg.control_rate_hz)):
        act.drive_insertion(0.01, h)
        assert act.read().insertion <= cfg.max_depth_m + 1e-9, '4: passed max_depth_m'
    # 5. rotation and probe reach their set-points, within the rotation speed limit
    for _ in range(ticks_1s):
        act.drive_rotation(math.pi, h)
        w = act.read().rotation_vel
        assert abs(w) <= cfg.max_rotation_rate_rad_s + 1e-9, f'5: rotation at {w} rad/s'
    r = act.read()
    assert abs(r.rotation - math.pi) <= 0.05, f'5: rotation {r.rotation} rad after 1 s to pi'
    target = 0.005
    for _ in range(2 * ticks_1s):
        act.drive_probe(target, h)
    r = act.read()
    assert abs(r.probe - target) <= 1e-4, f'5: probe {r.probe} m after 2 s to {target} m'
    # 6. under the driver core: a plan, the depth, the probe
    cfg6 = cfg
    act = backend(cfg6)
    core = RobotDriverCore(cfg6, act)
    flip = 0.5 * cfg6.max_depth_m
    core.set_plan([flip])
    t_end = 2.0 * cfg6.max_depth_m / cfg6.insertion_speed_mps + 2.0
    while core.time_s < t_end and not core.status.startswith('done'):
        core.step(0.01)
    core.step(1.0)  # settle the rotation and the probe
    s = core.sample
    assert core.status.startswith('done'), f'6: status {core.status!r} after {core.time_s} s'
    assert abs(s.insertion - cfg6.max_depth_m) <= 1e-6, f'6: ended at {s.insertion} m'
    assert core.executed_flips == (flip,), f'6: executed {core.executed_flips}, planned {flip}'
    assert abs(s.rotation - math.pi) <= 0.05, f'6: bevel at {s.rotation} rad after the flip'
    assert abs(s.probe - (s.insertion - cfg6.probe_offset_m)) <= 1e-4, (
        f'6: probe {s.probe} m, tip {s.insertion} m, offset {cfg6.probe_offset_m} m')
    if callable(getattr(act, 'reconfigured', None)):
        core.reconfigure(max_depth_m=cfg6.max_depth_m + 0.01)
        for _ in range(400):
            core.step(0.01)
        assert core.sample.insertion > cfg6.max_depth_m + 1e-4, (
            '6: reconfigured(max_depth_m) did not move the end of the travel')
