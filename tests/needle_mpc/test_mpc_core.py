"""Tier A: the NMPC core against brute force, constraints, delay compensation."""

import itertools
import math

import numpy as np
import pytest

from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_model.predictor import Predictor
from needle_mpc.annealing import AnnealingConfig, SimulatedAnnealing
from needle_mpc.controller import (
    advance_state,
    ControllerConfig,
    make_model,
    Measurement,
    MODELS,
    NmpcController,
    scenario,
)
from needle_mpc.exact import ExactConfig, ExactSolver, quantize_violation
from needle_mpc.problem import Problem, ProblemConfig
from needle_mpc.solution import Solution, Solver
from needle_mpc.solvers import make_solver, SOLVERS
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


def test_a_flip_within_the_hand_pre_insertion_counts_before_the_first_tip(model):
    """No tip yet, a flip done at 4.5 mm: the model's fresh state (5 mm) turns with it."""
    pc, desired, _ = scenario('I')
    ctrl = NmpcController(model, ExactSolver(), desired, ControllerConfig(pc, t_max_s=0.5))
    start = model.initial_state(bevel_sign=1)
    assert start.depth_m == pytest.approx(5e-3)

    def state(flips: tuple[float, ...]):
        meas = Measurement(depth_m=0.0065, bevel_sign=(-1) ** len(flips),
                           executed_flips_m=flips)
        return ctrl.predict_apply_state(meas, 0.0075, committed=())

    straight, flipped, twice = state(()), state((0.0045,)), state((0.0045, 0.0048))
    # the flip acts from the pre-insertion's end, where the model applies it: the mirror
    ref = model.predict(start, 0.0075, pc.speed_mps, [start.depth_m])
    assert flipped.bevel_sign == -1 and straight.bevel_sign == 1
    assert flipped.tip_m == pytest.approx(ref.final_tip_m, abs=1e-12)
    assert flipped.tip_m == pytest.approx(-straight.tip_m, abs=1e-12)
    assert abs(straight.tip_m) > 1e-5  # the bevel has bent it, so the sign is seen
    # two flips within it cancel; one after it still acts at its own depth
    assert twice.bevel_sign == 1 and twice.tip_m == pytest.approx(straight.tip_m, abs=1e-12)
    later = state((0.0045, 0.006))
    ref2 = model.predict(start, 0.0075, pc.speed_mps, [start.depth_m, 0.006])
    assert later.bevel_sign == 1 and later.tip_m == pytest.approx(ref2.final_tip_m, abs=1e-12)


def test_a_tip_within_the_hand_pre_insertion_is_the_straight_needle(model):
    """The needle is held straight to 5 mm: a tip measured there does not re-initialise."""
    pc, desired, _ = scenario('I')
    ctrl = NmpcController(model, ExactSolver(), desired, ControllerConfig(pc, t_max_s=0.5))
    path = (np.array([0.0, 0.002, 0.003]), np.array([0.0, 2e-5, 4e-5]))

    def state(tip_depth, tip, flips=()):
        meas = Measurement(depth_m=0.004, bevel_sign=(-1) ** len(flips), tip_depth_m=tip_depth,
                           tip_m=tip, cutting_path=path, executed_flips_m=flips)
        return ctrl.predict_apply_state(meas, 0.006, committed=())

    none = state(None, None)
    inside = state(0.003, 4e-5)
    assert inside.depth_m == pytest.approx(0.006)
    assert inside.tip_m == pytest.approx(none.tip_m, abs=1e-15)
    assert np.allclose(inside.phi, none.phi, atol=1e-15)
    # with a flip done at 3.5 mm, after that tip: the bevel turned, as without a tip
    assert state(0.003, 4e-5, (0.0035,)).bevel_sign == -1
    # at the pre-insertion's end the measured tip is the state (it was the fresh state before)
    at_end = state(0.005, 4e-5)
    ref = model.predict(model.initial_state(0.005, 4e-5, path, 1), 0.006, pc.speed_mps, [])
    assert at_end.tip_m == pytest.approx(ref.final_tip_m, abs=1e-12)
    assert abs(at_end.tip_m - none.tip_m) > 1e-5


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


@pytest.mark.parametrize('name', SOLVERS)
def test_every_solver_by_name_is_a_solver(model, name):
    solver = make_solver(name, **({'max_iter': 200} if name in ('annealing', 'paper-sa') else {}))
    assert isinstance(solver, Solver)
    pc, desired, _ = scenario('I')
    sol = solver.solve(Problem(model, model.initial_state(0.02, 1e-4, None, 1), pc, desired))
    assert isinstance(sol, Solution) and sol.solver == solver.name
    assert list(sol.rotations_m) == sorted(sol.rotations_m)
    assert all(0.02 < r < 0.04 for r in sol.rotations_m)


@pytest.mark.parametrize('name', MODELS)
def test_every_model_by_name_is_a_predictor_the_controller_continues(name):
    m = make_model(name)
    assert isinstance(m, Predictor)
    st = m.initial_state(0.02, 1e-3, None, 1)
    full = m.predict(st, 0.04, 2e-3, [0.025])
    k = int(np.argmin(np.abs(full.depth_m - 0.03)))  # a node of the model's own grid
    mid = advance_state(m, st, float(full.depth_m[k]), 2e-3, [0.025])
    assert mid.depth_m == full.depth_m[k] and mid.bevel_sign == -1
    rest = m.predict(mid, 0.04, 2e-3, [])
    np.testing.assert_allclose(rest.depth_m, full.depth_m[k:], atol=1e-12)
    np.testing.assert_allclose(rest.tip_m, full.tip_m[k:], atol=1e-12)


def test_the_scenario_geometry_has_one_owner_and_the_nmpc_samples_its_path() -> None:
    # needle_common.geometry parses the /** keys once and derives the desired path (issue 24)
    import numpy as np

    from needle_bringup.scenarios import scenario_geometry
    from needle_common.geometry import ScenarioGeometry
    from needle_mpc.controller import PAPER

    geo = scenario_geometry('obstacle')
    assert geo == PAPER and scenario_geometry('straight').has_obstacle is False
    _pc, path, ob = scenario('II', geometry=geo)
    assert ob == OB
    x = np.linspace(0.0, 0.14, 29)
    y = sum(c * x ** i for i, c in enumerate(geo.path_coeffs))
    assert np.allclose(path(x), y, rtol=0.0, atol=1e-15)  # the same cubic, apex 3 mm at 70 mm
    assert float(path(np.array([0.07]))[0]) == pytest.approx(3e-3, abs=1e-15)
    for bad, msg in [({'target_m': [0.14]}, r'/\*\*\.target_m: expected \[x, y\]'),
                     ({'obstacle_radius_m': 0.002, 'obstacle_center_m': [0.2, 0.0]},
                      'obstacle depth 0.2 m must lie between'),
                     ({'desired_path_coeffs': [0.0]}, 'derived from target_m')]:
        with pytest.raises(ValueError, match=msg):
            ScenarioGeometry.from_params(bad)
