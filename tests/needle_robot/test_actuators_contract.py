"""
Tier A: the ``Actuators`` contract (``needle_robot.contract``) and how the driver finds a backend.

The simulated stages pass the contract; a backend breaking a clause fails it with that clause
named; ``load_actuators`` finds a backend by entry point or ``module:Class`` and refuses what it
cannot load in one line.  needle_robot imports no simulator.
"""

import ast
from pathlib import Path

import pytest

from needle_robot.actuators import load_actuators
from needle_robot.contract import check_actuators
from needle_robot.robot import RobotConfig
from needle_sim.stages import SimStages

pytestmark = pytest.mark.core

SRC = Path(__file__).resolve().parents[2] / 'ros2_ws' / 'src'


def test_the_simulated_stages_pass_the_contract() -> None:
    check_actuators(SimStages)


class NoHold(SimStages):
    def hold_insertion(self) -> None:
        pass  # keeps moving: a broken backend


class Overshoot(SimStages):
    def drive_insertion(self, velocity_mps: float, h_s: float) -> None:
        self._x += velocity_mps * h_s  # ignores the end of the travel
        self._v = velocity_mps


@pytest.mark.parametrize(('backend', 'clause'), [(NoHold, '3: hold_insertion'),
                                                 (Overshoot, '4: passed max_depth_m')])
def test_a_broken_backend_fails_the_contract_naming_the_clause(backend: type,
                                                              clause: str) -> None:
    with pytest.raises(AssertionError, match=clause):
        check_actuators(backend)


def test_load_actuators_by_module_path_and_by_entry_point() -> None:
    assert load_actuators('needle_sim.stages:SimStages') is SimStages
    assert load_actuators('sim') is SimStages  # needle_sim's entry point
    cfg = RobotConfig(max_depth_m=0.05)
    assert load_actuators('sim')(cfg).config.travel_m == 0.05


@pytest.mark.parametrize(('spec', 'reason'), [
    ('no_such_pkg.stages:Stages', 'cannot import no_such_pkg'),
    ('needle_sim.stages:NoSuchClass', 'has no NoSuchClass'),
    ('needle_sim.stages:StageConfig', 'no Actuators backend'),
    ('nonsense', 'not an entry point'),
])
def test_load_actuators_refuses_in_one_line(spec: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason) as exc:
        load_actuators(spec)
    assert '\n' not in str(exc.value) and spec in str(exc.value)


def test_needle_robot_imports_no_simulator() -> None:
    found = []
    for path in sorted((SRC / 'needle_robot').rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.module
                     else [])
            found += [(path.name, n) for n in names if n.split('.')[0] == 'needle_sim']
    assert not found, found


def test_the_simulated_clock_belongs_to_the_simulated_stages() -> None:
    # needle_sim owns /clock's time: rate x wall time, advanced per driver tick (issue 24)
    clk = SimStages(RobotConfig()).sim_clock(2.0, 10.0, 100.0)
    assert not clk.started and clk.now_ns == 0
    assert clk.advance(5.0) == 0.0 and clk.started
    assert clk.advance(5.25) == 0.5 and clk.now_ns == 500_000_000
    assert clk.publish_due() and not clk.publish_due()  # at most one per 0.1 s - half a tick
    clk.advance(5.3)
    assert clk.publish_due()
    assert clk.tick_period_s == 1.0 / 200.0  # 100 Hz ticks of scenario time, twice as fast
