"""Tier A: the NMPC core against brute force, constraints, delay compensation, closed loop."""

import itertools
import math

import numpy as np
import pytest

from needle_evaluation.closed_loop import LoopConfig, run_closed_loop
from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.controller import (
    advance_state,
    ControllerConfig,
    Measurement,
    NmpcController,
    scenario,
)
from needle_mpc.problem import Problem, ProblemConfig
from needle_mpc.solvers import (
    AnnealingConfig,
    ExactConfig,
    ExactSolver,
    quantize_violation,
    SimulatedAnnealing,
)
from needle_mpc.trajectories import cubic_around_obstacle, Obstacle, straight_line

pytestmark = pytest.mark.core

OB = Obstacle(0.07, 0.0, 0.002)


@pytest.fixture(scope='module')
def model() -> MechanicsModel:
    return MechanicsModel(NeedleParams(), ModelOptions(n_modes=4, step_m=5e-4))


def brute_force(pb: Problem) -> tuple[float, float, tuple]:
    """Every schedule on the grid, each costed by a full model prediction."""
    best = (math.inf, math.inf, ())
    for m in range(pb.config.u_max + 1):
        for comb in itertools.combinations(pb.candidates_m, m):
            cost, viol = pb.predict_cost(comb)
            viol = float(quantize_violation(viol))
            if (viol, cost) < (best[0], best[1]):
                best = (viol, cost, comb)
    return best


CASES = [  # depth, tip, sign, horizon, grid, u_max, target weight, obstacle
    (0.02, 5e-4, 1, 0.02, 2e-3, 3, 0.0, None),
    (0.05, 2e-3, -1, 0.03, 2e-3, 3, 0.3, OB),
    (0.06, 1e-3, 1, 0.02, 1e-3, 2, 0.5, OB),
    (0.10, -1e-3, -1, 0.0, 4e-3, 2, 1.0, None),
]


@pytest.mark.parametrize('case', CASES)
def test_exact_solver_hits_the_brute_force_optimum(model, case):
    d0, w0, s0, hor, grid, umax, tw, ob = case
    st = model.initial_state(d0, w0, None, s0)
    cfg = ProblemConfig(horizon_m=hor, grid_m=grid, u_max=umax, target_weight=tw,
                        obstacle_margin_m=7.5e-4)
    pb = Problem(model, st, cfg, cubic_around_obstacle(OB), ob)
    viol, cost, comb = brute_force(pb)
    sol = ExactSolver().solve(pb)
    assert sol.rotations_m == pytest.approx(comb, abs=1e-12)
    assert sol.cost == pytest.approx(cost, rel=1e-9, abs=1e-12)
    assert sol.violation_m == pytest.approx(viol, abs=1e-12)  # both on the 1 nm grid
    # the quadratic form and the model prediction agree on the answer
    assert pb.predict_cost(sol.rotations_m)[0] == pytest.approx(sol.cost, rel=1e-9)


def test_superposition_basis_equals_model_rotation_responses(model):
    st = model.initial_state(0.03, 1e-3, None, -1)
    pb = Problem(model, st, ProblemConfig(horizon_m=0.03), straight_line())
    d, base, G = model.rotation_responses(st, pb.depth_end_m, 2e-3, pb.candidates_m)
    np.testing.assert_allclose(pb.G_m, G, atol=1e-15)
    np.testing.assert_allclose(pb.base_m, base, atol=1e-15)


@pytest.mark.parametrize('evaluation', ['superposition', 'predict'])
def test_annealing_reaches_the_optimum_of_a_small_problem(model, evaluation):
    st = model.initial_state(0.02, 5e-4, None, 1)
    pb = Problem(model, st, ProblemConfig(horizon_m=0.02, grid_m=2e-3, u_max=2),
                 straight_line())
    _, cost, comb = brute_force(pb)
    sa = SimulatedAnnealing(AnnealingConfig(time_budget_s=1.5, reanneal=True, stall_iters=50,
                                            evaluation=evaluation, seed=3))
    sol = sa.solve(pb)
    assert sol.cost == pytest.approx(cost, rel=1e-9)
    assert sol.rotations_m == pytest.approx(comb, abs=1e-12)
    assert sol.evaluations > 20


@pytest.mark.parametrize('u_max', [0, 1, 2, 3])
def test_u_max_is_always_respected(model, u_max):
    rng = np.random.default_rng(u_max)
    for _ in range(3):
        d0 = float(rng.uniform(0.01, 0.1))
        st = model.initial_state(d0, float(rng.uniform(-3e-3, 3e-3)), None,
                                 int(rng.choice([-1, 1])))
        cfg = ProblemConfig(horizon_m=0.03, grid_m=1e-3, u_max=u_max,
                            rotation_penalty_mm2=0.0)
        pb = Problem(model, st, cfg, straight_line(0.14, float(rng.uniform(-5e-3, 5e-3))))
        for solver in (ExactSolver(), SimulatedAnnealing(AnnealingConfig(
                time_budget_s=0.2, evaluation='superposition'))):
            sol = solver.solve(pb)
            assert len(sol.rotations_m) <= u_max
            assert all(d0 < r < pb.depth_end_m for r in sol.rotations_m)
            assert list(sol.rotations_m) == sorted(set(sol.rotations_m))


def test_no_rotation_without_bevel_force():
    weak = MechanicsModel(NeedleParams(q_n=1e-9), ModelOptions(n_modes=4, step_m=5e-4))
    st = weak.initial_state(0.02, 0.0, None, 1)
    pb = Problem(weak, st, ProblemConfig(horizon_m=0.02, grid_m=1e-3), straight_line())
    assert np.max(np.abs(pb.base_m)) < 1e-9
    assert ExactSolver().solve(pb).rotations_m == ()
    # on this flat landscape plain SA may stall on a plateau: re-anneal for the whole budget.
    # The budget is an iteration count (a time budget made the test depend on the machine's
    # load: 0.3 s is about 700 iterations idle and failed under load)
    sa = SimulatedAnnealing(AnnealingConfig(time_budget_s=600.0, evaluation='superposition',
                                            reanneal=True, max_iter=2000))
    assert sa.solve(pb).rotations_m == ()


def test_cubic_path_passes_the_obstacle_at_the_set_distance():
    ob = Obstacle(0.07, 0.001, 0.002)
    path = cubic_around_obstacle(ob, 3e-3, 0.14, 2e-3)
    assert path(np.array([0.0]))[0] == pytest.approx(0.0, abs=1e-12)
    assert path.target == pytest.approx((0.14, 2e-3), abs=1e-9)
    assert path(np.array([0.07]))[0] == pytest.approx(0.004, abs=1e-9)
    assert ob.clearance_m(path.depths_m, path.ys_m) == pytest.approx(1e-3, abs=2e-5)


def test_invalid_configs_name_the_field():
    with pytest.raises(ValueError, match='u_max'):
        ProblemConfig(u_max=-1)
    with pytest.raises(ValueError, match='grid_m'):
        ProblemConfig(grid_m=float('nan'))
    with pytest.raises(ValueError, match='evaluation'):
        AnnealingConfig(evaluation='magic')
    with pytest.raises(ValueError, match='radius_m'):
        Obstacle(0.07, 0.0, -1.0)


def test_apply_state_uses_the_command_buffer(model):
    pc, desired, _ = scenario('I')
    ctrl = NmpcController(model, ExactSolver(), desired, ControllerConfig(pc, t_max_s=2.0))
    meas = Measurement(depth_m=0.030, bevel_sign=-1, tip_depth_m=0.029, tip_m=1e-3,
                       executed_flips_m=(0.0295,))
    # the flip at 29.5 mm happened after the measurement: the sign there was +1
    st = ctrl.predict_apply_state(meas, 0.034, committed=[0.032])
    ref0 = model.initial_state(0.029, 1e-3, None, 1)
    ref = model.predict(ref0, 0.034, 2e-3, [0.0295, 0.032])
    assert st.depth_m == pytest.approx(0.034)
    assert st.tip_m == pytest.approx(ref.final_tip_m, abs=1e-12)
    assert st.bevel_sign == 1


def test_pre_insertion_solve_gives_the_first_command(model):
    pc, desired, ob = scenario('II')
    ctrl = NmpcController(model, ExactSolver(), desired, ControllerConfig(pc, 0.5), ob)
    res = ctrl.step(Measurement(depth_m=0.0))
    assert res.solution is not None and res.solution.feasible
    assert len(res.plan_m) >= 1 and all(r > res.apply_depth_m for r in res.plan_m)


@pytest.mark.parametrize('t_max', [1.0, 3.0])
def test_delay_compensation_delivers_each_flip_before_its_depth(t_max):
    res = run_closed_loop('I', ExactSolver(), seed=4, t_max_s=t_max,
                          loop=LoopConfig(plant='model', sample_s=1.0))
    assert res.late_flips == 0
    assert len(res.flips_m) >= 1
    assert len(res.flip_lead_m) == len(res.flips_m)
    assert min(res.flip_lead_m) > 0.0  # delivered while the needle was short of the depth
    assert res.final_error_m < 2e-3


def test_closed_loop_scenario_two_avoids_the_obstacle():
    res = run_closed_loop('II', ExactSolver(), seed=2,
                          loop=LoopConfig(plant='model', sample_s=2.0))
    assert res.late_flips == 0
    assert res.clearance_m > 0.0
    assert res.final_error_m < 3e-3


@pytest.fixture(scope='module')
def kinematic() -> KinematicModel:
    return KinematicModel(params=NeedleParams(), step_m=5e-4)


@pytest.mark.parametrize('which, d0, w0, s0', [('mechanics', 0.02, 1e-3, -1),
                                               ('kinematic', 0.03, 1e-3, -1)])
def test_exact_solver_is_exact_where_the_obstacle_binds(model, kinematic, which, d0, w0, s0):
    mdl = model if which == 'mechanics' else kinematic
    st = mdl.initial_state(d0, w0, None, s0)
    cfg = ProblemConfig(horizon_m=0.0, grid_m=4e-3, u_max=2, target_weight=0.5,
                        obstacle_margin_m=7.5e-4)
    path = straight_line(0.14, 1e-3)
    pb = Problem(mdl, st, cfg, path, OB)
    free = ExactSolver().solve(Problem(mdl, st, cfg, path, None))
    # the constraint is active: the unconstrained optimum enters the keep-out disc
    assert pb.predict_cost(free.rotations_m)[1] > 0.0
    viol, cost, comb = brute_force(pb)
    sol = ExactSolver().solve(pb)
    assert viol == 0.0 and sol.feasible
    assert sol.rotations_m == pytest.approx(comb, abs=1e-12)
    assert sol.cost == pytest.approx(cost, rel=1e-9)
    assert sol.rotations_m != free.rotations_m


def test_feasibility_sweep_equals_the_block_enumeration(model, kinematic):
    """Seeded random problems: the U_max <= 3 sweep returns what the reference search returns."""
    rng = np.random.default_rng(7)
    infeasible = 0
    for t in range(60):
        mdl = kinematic if t % 3 == 0 else model
        ob = Obstacle(float(rng.uniform(0.03, 0.11)), float(rng.uniform(-3e-3, 3e-3)),
                      float(rng.uniform(1e-3, 3e-3)))
        d0 = float(rng.uniform(0.0, 0.1))
        st = mdl.initial_state(d0, float(rng.uniform(-3e-3, 3e-3)), None,
                               int(rng.choice([-1, 1])))
        cfg = ProblemConfig(horizon_m=float(rng.choice([0.0, 0.02, 0.04])),
                            grid_m=float(rng.choice([1e-3, 2e-3])), u_max=int(rng.integers(0, 4)),
                            target_weight=float(rng.uniform(0.0, 1.0)),
                            obstacle_margin_m=float(rng.uniform(0.0, 2e-3)),
                            rotation_penalty_mm2=float(rng.uniform(0.0, 1.0)))
        path = cubic_around_obstacle(ob, ob.radius_m + float(rng.uniform(1e-4, 3e-3)))
        pb = Problem(mdl, st, cfg, path, ob if t % 10 else None)
        fast = ExactSolver().solve(pb)
        ref = ExactSolver(ExactConfig(method='blocks')).solve(pb)
        assert ref.info['method'] == 'blocks'
        assert fast.info['method'] == 'sweep'
        infeasible += ref.violation_m > 0.0
        assert fast.rotations_m == ref.rotations_m, t
        assert fast.cost == pytest.approx(ref.cost, rel=1e-9, abs=1e-12)
        assert fast.violation_m == ref.violation_m  # on the 1 nm grid
        assert len(fast.rotations_m) <= cfg.u_max
    # both kinds ran: the cheapest feasible schedule, and the least violating one
    assert 3 <= infeasible <= 57


def test_exact_config_method_is_validated():
    with pytest.raises(ValueError, match='ExactConfig.method'):
        ExactConfig(method='fast')
    with pytest.raises(ValueError, match='ExactConfig.max_schedules'):
        ExactConfig(max_schedules=True)


def test_advance_state_handles_the_kinematic_model(kinematic):
    st = kinematic.initial_state(0.02, 1e-3, None, 1)
    out = advance_state(kinematic, st, 0.03, 2e-3, [0.02, 0.025, 0.03])
    ref = kinematic.predict(st, 0.03, 2e-3, [0.02, 0.025])
    assert out.depth_m == pytest.approx(0.03)
    assert out.tip_m == pytest.approx(ref.final_tip_m, abs=1e-15)
    assert out.heading_rad == pytest.approx(float(ref.heading_rad[-1]), abs=1e-15)
    assert out.bevel_sign == -1  # three flips, the last one at the end depth


def test_closed_loop_controller_options():
    loop = LoopConfig(plant='model', sample_s=2.0)
    none = run_closed_loop('I', 'none', seed=1, loop=loop)
    assert none.flips_m == [] and none.late_flips == 0
    kin = run_closed_loop('I', 'exact', seed=1, loop=loop, model='kinematic')
    exact = run_closed_loop('I', 'exact', seed=1, loop=loop)
    assert 1 <= len(exact.flips_m) and 1 <= len(kin.flips_m)
    assert exact.final_error_m < none.final_error_m and kin.final_error_m < none.final_error_m
    sa = run_closed_loop('I', 'paper-sa', seed=1, loop=loop)
    assert sa.late_flips == 0 and min(sa.flip_lead_m) >= 0.02 - 1e-9  # t_max = 10 s at 2 mm/s
    assert sa.final_error_m < none.final_error_m
