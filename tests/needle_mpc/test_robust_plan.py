"""Bevel-force scenarios in the planner (ControllerConfig.robust_z) and stacked problems."""

import numpy as np
import pytest

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_mpc.controller import (
    ControllerConfig,
    Measurement,
    NmpcController,
    scenario,
    stack_problems,
)
from needle_mpc.problem import Problem
from needle_mpc.solvers import make_solver

pytestmark = pytest.mark.core


@pytest.fixture(scope='module')
def model() -> MechanicsModel:
    return MechanicsModel(options=ModelOptions(n_modes=4, step_m=5e-4))


def test_a_problem_stacked_with_itself_has_its_optimum_and_cost(model):
    pc, desired, ob = scenario('II')
    st = model.initial_state(0.03, 8e-4, None, 1, pc.speed_mps)
    pb = Problem(model, st, pc, desired, ob)
    both = stack_problems([(pb, 0.5), (pb, 0.5)])
    a, b = make_solver('exact').solve(pb), make_solver('exact').solve(both)
    assert a.rotations_m == b.rotations_m and b.cost == pytest.approx(a.cost, rel=1e-9)
    assert both.window.size == 2 * pb.window.size


def test_the_stacked_constraint_holds_in_every_scenario(model):
    pc, desired, ob = scenario('II')
    st = model.initial_state(0.03, 8e-4, None, 1, pc.speed_mps)
    strong = model.with_bevel_force_scale(1.3)
    parts = [(Problem(model, st, pc, desired, ob), 0.5),
             (Problem(strong, strong.initial_state(0.03, 8e-4, None, 1, pc.speed_mps), pc,
                      desired, ob), 0.5)]
    sol = make_solver('exact').solve(stack_problems(parts))
    if sol.feasible:
        for pb, _w in parts:
            assert pb.violation_of_tips(pb.tips(pb.indices_of(sol.rotations_m))) == 0.0


def test_the_controller_plans_against_the_scenarios(model):
    pc, desired, ob = scenario('II')
    meas = Measurement(depth_m=0.02, tip_depth_m=0.019, tip_m=4e-4,
                       cutting_path=(np.linspace(0.0, 0.019, 20),
                                     np.linspace(0.0, 4e-4, 20)))
    assert ControllerConfig(pc, 1.0).robust_z == (-1.5, 1.5)  # the default (issue 29, s5)
    plain = NmpcController(model, make_solver('exact'), desired,
                           ControllerConfig(pc, 1.0, robust_z=()), ob).step(meas)
    robust = NmpcController(model, make_solver('exact'), desired,
                            ControllerConfig(pc, 1.0, robust_z=(-1.5, 1.5)), ob).step(meas)
    assert plain.plan_m and robust.plan_m
    assert robust.path_tip_m.size == plain.path_tip_m.size  # the nominal path is checked
    with pytest.raises(ValueError, match='robust_z'):
        ControllerConfig(pc, 1.0, robust_z=(0.0,))
    with pytest.raises(ValueError, match='robust_weight'):
        ControllerConfig(pc, 1.0, robust_z=(-1.0, 1.0, 2.0, -2.0), robust_weight=0.3)


def test_the_insertions_rotation_budget_caps_each_plan(model):
    # scenario I plans up to U_max = 3 rotations per horizon; with the budget spent, none
    pc, desired, _ = scenario('I')
    meas = dict(depth_m=0.08, tip_depth_m=0.079, tip_m=1.5e-3,
                cutting_path=(np.linspace(0.0, 0.079, 40), np.linspace(0.0, 1.5e-3, 40)))
    assert ControllerConfig(pc, 1.0).max_rotations == 7  # the paper's, the default
    done6 = (0.01, 0.02, 0.03, 0.04, 0.05, 0.06)

    def plan(budget: int, done: tuple) -> tuple:
        ctrl = NmpcController(model, make_solver('exact'), desired,
                              ControllerConfig(pc, 1.0, max_rotations=budget))
        return ctrl.step(Measurement(executed_flips_m=done, **meas)).plan_m

    assert len(plan(0, done6)) >= 1  # unlimited: this state wants a rotation
    assert len(plan(7, done6)) >= 1  # one left of 7
    assert plan(6, done6) == ()  # none left
    assert plan(7, done6 + (0.07,)) == ()
    with pytest.raises(ValueError, match='max_rotations'):
        ControllerConfig(pc, 1.0, max_rotations=-1)


def test_the_scenarios_keep_the_models_own_spread_once_the_adaptation_is_sure(model,
                                                                            monkeypatch):
    # session 6: the adaptation's std (statistical) shrank to 0.02 and the scenarios collapsed
    # onto the nominal model; they keep at least robust_min_std (the model's own error)
    from needle_mpc.adaptation import Estimate

    pc, desired, ob = scenario('II')
    meas = Measurement(depth_m=0.05, tip_depth_m=0.049, tip_m=1.0e-3,
                       cutting_path=(np.linspace(0.0, 0.049, 30),
                                     np.linspace(0.0, 1.0e-3, 30)))
    assert ControllerConfig(pc, 1.0).robust_min_std == 0.1  # the default
    with pytest.raises(ValueError, match='robust_min_std'):
        ControllerConfig(pc, 1.0, robust_min_std=float('nan'))

    def thetas(min_std: float, std: float) -> list[float]:
        ctrl = NmpcController(model, make_solver('exact'), desired,
                              ControllerConfig(pc, 1.0, robust_min_std=min_std), ob)
        seen: list[float] = []
        build = ctrl._scenario_model
        monkeypatch.setattr(ctrl, '_scenario_model',
                            lambda base, th: seen.append(th) or build(base, th))
        d_apply = ctrl.apply_depth(meas.depth_m)
        state = ctrl._apply_state_and_path(meas, d_apply, ())[0]
        nominal = Problem(ctrl.model, state, pc, desired, ob)
        est = Estimate(theta=1.4, std=std, used_theta=1.4, windows=12, resets=0)
        assert ctrl._robust_problem(nominal, meas, d_apply, (), None, est) is not None
        return seen

    assert thetas(0.1, 0.02) == pytest.approx([1.4 * 0.85, 1.4 * 1.15], abs=0.006)
    assert thetas(0.0, 0.02) == pytest.approx([1.4 * 0.97, 1.4 * 1.03], abs=0.006)
    # a wider adaptation std is kept (below the 0.2 prior)
    assert thetas(0.1, 0.15) == pytest.approx([1.4 * 0.775, 1.4 * 1.225], abs=0.006)
