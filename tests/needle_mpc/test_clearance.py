"""The clearance check, the planning tube and the stop before an obstacle no plan clears."""

from dataclasses import replace
import math

import numpy as np
import pytest

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.clearance import check_clearance, ClearanceConfig
from needle_mpc.controller import ControllerConfig, Measurement, NmpcController, scenario
from needle_mpc.problem import Problem
from needle_mpc.solvers import make_solver
from needle_mpc.trajectories import Obstacle
from needle_robot.robot import RobotConfig, RobotDriverCore
from needle_sim.stages import SimStages

pytestmark = pytest.mark.core


def _core(cfg: RobotConfig) -> RobotDriverCore:
    return RobotDriverCore(cfg, SimStages(cfg))


OB = Obstacle(0.07, 0.0, 0.002)
CFG = ClearanceConfig(required_m=1e-3, sigma0_m=1e-4, sigma_per_m=0.02, k=2.0, plan_k=3.0,
                      plan_cap_m=0.01, stop_buffer_m=5e-4, stop_on_growth=False,
                      plan_relief_per_m=0.0, plan_relief_max_m=0.0)


@pytest.fixture(scope='module')
def model() -> MechanicsModel:
    return MechanicsModel(NeedleParams(), ModelOptions(n_modes=4, step_m=5e-4))


def test_a_path_far_from_the_obstacle_is_clear():
    d = np.linspace(0.05, 0.09, 81)
    check = check_clearance(d, np.full_like(d, 0.006), 0.05, OB, CFG)
    assert check.ok and math.isinf(check.depth_limit_m)
    assert check.predicted_clearance_m == pytest.approx(0.004, abs=1e-9)
    assert 'clears the obstacle by 4.00 mm' in check.describe()


def test_a_path_into_the_widened_disc_stops_before_its_entry():
    d = np.linspace(0.05, 0.09, 401)
    y = np.full_like(d, 0.0032)  # 1.2 mm from the boundary: less than 1 mm + 2 sigma far off
    check = check_clearance(d, y, 0.05, OB, CFG)
    assert not check.ok
    entry = check.depth_limit_m + CFG.stop_buffer_m
    # at the entry the distance to the centre is exactly radius + required + k sigma(L)
    need = OB.radius_m + CFG.keep_out(np.array([entry - 0.05]))[0]
    assert math.hypot(entry - OB.depth_m, 0.0032) == pytest.approx(need, abs=2e-6)
    assert entry < OB.depth_m  # before the obstacle, on the approach side
    assert check.predicted_clearance_m == pytest.approx(0.0012, abs=1e-9)
    assert 'insertion limited to' in check.describe()


def test_a_measured_tip_already_too_close_stops_at_once():
    d = np.linspace(0.069, 0.075, 61)
    check = check_clearance(d, np.full_like(d, 0.0025), 0.069, OB, CFG)
    assert not check.ok and check.depth_limit_m == pytest.approx(0.069 - CFG.stop_buffer_m)


def test_the_tube_widens_with_the_lookahead_and_the_plan_tube_is_capped():
    L = np.array([0.0, 0.005, 0.01, 0.03, 0.06])
    need = CFG.keep_out(L)
    assert np.all(np.diff(need) > 0) and need[0] == pytest.approx(1e-3 + 2 * 1e-4)
    plan = CFG.plan_keep_out(L)
    assert plan[2] == plan[3] == plan[4]  # no wider beyond plan_cap_m
    assert plan[1] > need[1]  # plan_k > k below the cap


def test_the_plan_tube_narrows_beyond_its_cap_by_the_relief_never_below_the_requirement():
    cfg = replace(CFG, plan_cap_m=0.003, plan_relief_per_m=0.006, plan_relief_max_m=1.5e-4)
    L = np.array([0.0, 0.003, 0.013, 0.028, 0.06])
    plan, capped = cfg.plan_keep_out(L), CFG.plan_keep_out(np.minimum(L, 0.003))
    assert plan[0] == capped[0] and plan[1] == capped[1]  # nothing within the cap
    assert plan[2] == pytest.approx(capped[2] - 0.006 * 0.010)  # 0.06 mm 10 mm beyond it
    assert plan[3] == plan[4] == pytest.approx(capped[3] - 1.5e-4)  # at most the max
    # the check is unchanged, and a relief larger than the tube stops at the requirement
    np.testing.assert_array_equal(cfg.keep_out(L), replace(cfg, plan_relief_per_m=0.0).keep_out(L))
    big = replace(cfg, plan_relief_per_m=1.0, plan_relief_max_m=5e-3)
    assert np.all(big.plan_keep_out(L) >= big.required_m) and big.plan_keep_out(L)[-1] == 1e-3
    with pytest.raises(ValueError, match='plan_relief_per_m'):
        replace(cfg, plan_relief_per_m=-0.001)
    with pytest.raises(ValueError, match='plan_relief_max_m'):
        replace(cfg, plan_relief_max_m=float('nan'))


def test_bad_paths_and_configs_are_refused_by_name():
    with pytest.raises(ValueError, match='finite'):
        check_clearance(np.array([0.05, np.nan]), np.zeros(2), 0.05, OB, CFG)
    with pytest.raises(ValueError, match='matching'):
        check_clearance(np.zeros(3), np.zeros(2), 0.0, OB, CFG)
    with pytest.raises(ValueError, match='plan_k'):
        ClearanceConfig(k=3.0, plan_k=2.0)
    with pytest.raises(ValueError, match='sigma_per_m'):
        ClearanceConfig(sigma_per_m=float('nan'))


def test_problem_keep_out_is_per_node_and_reaches_the_exact_solver(model):
    pc, desired, ob = scenario('II')
    state = model.initial_state(0.04, 0.0015, None, 1, pc.speed_mps)
    plain = Problem(model, state, pc, desired, ob)
    wide = Problem(model, state, pc, desired, ob, keep_out=lambda d: 1e-3 + 0.02 * (d - 0.04))
    assert wide.clear_w.size > plain.window.size - 1
    assert np.all(wide.clear_w >= ob.radius_m + pc.obstacle_margin_m - 1e-15)
    sol = make_solver('exact').solve(wide)
    tips = wide.tips(wide.indices_of(sol.rotations_m))
    # the solver's verdict is the per-node constraint's
    assert sol.violation_m == pytest.approx(wide.violation_of_tips(tips), abs=2e-9)
    if sol.feasible:
        dist = np.hypot(wide.depths_m[wide.window] - ob.depth_m, tips[wide.window] - ob.y_m)
        assert np.all(dist >= wide.clear_w - 1e-9)


def test_controller_limits_the_depth_before_an_obstacle_no_plan_clears(model):
    # no rotation allowed and an obstacle on the needle's own path: nothing can clear it
    free = model.predict(model.initial_state(), 0.06, 2e-3, [])
    y40 = float(np.interp(0.04, free.depth_m, free.tip_m))
    ob = Obstacle(0.04, y40, 0.002)
    pc, desired, _ = scenario('II', obstacle=ob, u_max=0)
    ctrl = NmpcController(model, make_solver('exact'), desired,
                          ControllerConfig(pc, 0.5, clearance=CFG), ob)
    res = ctrl.step(Measurement(depth_m=0.02, tip_depth_m=0.019,
                                tip_m=float(np.interp(0.019, free.depth_m, free.tip_m))))
    assert res.clearance is not None and not res.clearance.ok
    assert res.depth_limit_m < ob.depth_m - ob.radius_m - CFG.required_m
    assert res.path_depth_m[0] == pytest.approx(0.019) and res.measured_depth_m == 0.019
    # and a clear obstacle gives no limit
    far = Obstacle(0.04, y40 + 0.01, 0.002)
    pc2, desired2, _ = scenario('II', obstacle=far, u_max=0)
    ctrl2 = NmpcController(model, make_solver('exact'), desired2,
                           ControllerConfig(pc2, 0.5, clearance=CFG), far)
    res2 = ctrl2.step(Measurement(depth_m=0.02, tip_depth_m=0.019,
                                  tip_m=float(np.interp(0.019, free.depth_m, free.tip_m))))
    assert res2.clearance.ok and math.isinf(res2.depth_limit_m)
    # without an obstacle (scenario I) there is no check
    pc3, desired3, _ = scenario('I')
    ctrl3 = NmpcController(model, make_solver('exact'), desired3, ControllerConfig(pc3, 0.5))
    assert ctrl3.step(Measurement(depth_m=0.02)).clearance is None


def test_robot_stops_on_the_depth_limit_and_the_run_ends_there():
    robot = _core(RobotConfig(max_depth_m=0.14))
    robot.set_watchdog_enabled(False)
    robot.set_depth_limit(0.01, 'no plan keeps the obstacle clearance')
    for _ in range(800):  # 8 s at 2 mm/s: far past 10 mm if nothing stopped it
        s = robot.step(0.01)
    assert s.insertion == pytest.approx(0.01, abs=2e-5) and abs(s.insertion_vel) < 1e-6
    assert robot.status.startswith('ended: stopped on the depth limit at ')
    assert robot.status.endswith(' mm (no plan keeps the obstacle clearance)')
    assert robot.halted and robot.limit_reached_m == pytest.approx(0.01, abs=2e-5)
    robot.set_depth_limit(math.inf)  # a later limit does not restart a needle at rest
    robot.step(1.0)
    assert robot.sample.insertion == pytest.approx(0.01, abs=2e-5)
    with pytest.raises(ValueError, match='NaN'):
        _core(RobotConfig()).set_depth_limit(float('nan'))


def test_a_limit_behind_the_needle_stops_it_at_once():
    robot = _core(RobotConfig(max_depth_m=0.14))
    robot.set_watchdog_enabled(False)
    robot.step(5.0)  # 10 mm
    d0 = robot.sample.insertion
    robot.set_depth_limit(d0 - 0.002)
    robot.step(2.0)
    assert robot.sample.insertion - d0 < 1e-4  # decelerated within 0.1 mm
    assert robot.status.startswith('ended: stopped on the depth limit')


def test_evaluation_run_stops_before_an_obstacle_no_plan_can_clear(model):
    from needle_evaluation.harness import HarnessConfig, run

    free = model.predict(model.initial_state(), 0.07, 2e-3, [])
    y50 = float(np.interp(0.05, free.depth_m, free.tip_m))
    ob = Obstacle(0.05, y50, 0.002)
    cfg = HarnessConfig(sensing='tip', plant='model', period_s=1.0, max_depth_m=0.07,
                        problem_overrides={'obstacle': ob, 'u_max': 0}, deviation=0.0)
    res = run('obstacle', 'nmpc', 3, cfg)
    assert not res.completed and res.stopped_at_m is not None
    assert res.stopped_at_m < ob.depth_m - ob.radius_m
    assert res.limit_decisions > 0
    assert res.clearance_m >= 1e-3  # the true tip kept the required clearance
    # the same run without the check drives into the obstacle
    blind = run('obstacle', 'nmpc', 3, HarnessConfig(
        sensing='tip', plant='model', period_s=1.0, max_depth_m=0.07,
        problem_overrides={'obstacle': ob, 'u_max': 0}, deviation=0.0, clearance=None))
    assert blind.completed and blind.clearance_m < 0.0


def test_only_the_path_still_to_be_cut_is_checked():
    # the measured tip lags the needle: a too-close stretch behind the needle's depth now
    # cannot be undone by a stop, so it does not limit the depth
    d = np.linspace(0.068, 0.08, 121)
    y = np.where(d < 0.0715, 0.0031, 0.0045)
    whole = check_clearance(d, y, 0.068, OB, CFG)
    assert not whole.ok
    ahead = check_clearance(d, y, 0.068, OB, CFG, from_depth_m=0.0716)
    assert ahead.ok and math.isinf(ahead.depth_limit_m)
    # a too-close stretch ahead that moves away from the obstacle fails the check, but a stop
    # there would not keep the needle any farther: no limit
    y2 = np.where(d < 0.0715, 0.0045, 0.0025)
    away = check_clearance(d, y2, 0.068, OB, CFG, from_depth_m=0.0716)
    assert not away.ok and math.isinf(away.depth_limit_m)
    assert 'does not come closer' in away.describe()
    # but a too-close stretch ahead that comes closer still stops the needle before it
    d3 = np.linspace(0.062, 0.08, 181)
    y3 = np.where(d3 < 0.0675, 0.0045, 0.0025)
    near = check_clearance(d3, y3, 0.062, OB, CFG, from_depth_m=0.064)
    assert not near.ok and 0.064 < near.depth_limit_m < 0.0675
    assert check_clearance(d, y, 0.068, OB, CFG, from_depth_m=0.09).ok  # nothing left


def test_the_controller_limits_only_the_path_from_where_its_decision_takes_effect(model):
    # the decision at 40 mm takes effect at d_a = 40 + V t_max = 42 mm (2 mm/s, t_max 1 s): its
    # plan and its limit reach the robot by then.  The free path comes closest to the obstacle
    # near 41 mm, 1.1-1.2 mm from its edge, inside the widened disc, and moves away after:
    # a limit inside [40, 42] mm would arrive behind the needle and stop it at once beside an
    # obstacle it has passed (seed 1080212 of the tip chain, session 11), so there is none;
    # checked from the depth now (limit_from_apply false, sessions 3-10) there is
    free = model.predict(model.initial_state(), 0.08, 2e-3, [])
    y = lambda d: float(np.interp(d, free.depth_m, free.tip_m))  # noqa: E731
    ob = Obstacle(0.041, y(0.041) - 0.0031, 0.002)
    pc, desired, _ = scenario('II', obstacle=ob, u_max=0)
    meas = Measurement(depth_m=0.04, tip_depth_m=0.04, tip_m=y(0.04))
    out = {}
    for from_apply in (True, False):
        cfg = replace(CFG, limit_from_apply=from_apply)
        ctrl = NmpcController(model, make_solver('exact'), desired,
                              ControllerConfig(pc, 1.0, clearance=cfg), ob)
        out[from_apply] = res = ctrl.step(meas)
        assert res.measured_depth_m == 0.04 and res.clearance is not None
    assert out[True].clearance.ok and math.isinf(out[True].depth_limit_m)
    assert not out[False].clearance.ok and out[False].depth_limit_m < 0.041
    ch = out[False].clearance  # inside the widened disc, outside the required clearance
    assert 1e-3 < ch.predicted_clearance_m < ch.needed_m and ch.depth_m < 0.042
    # a path that still comes closer beyond d_a is limited as before: the obstacle at 46 mm
    ob2 = Obstacle(0.046, y(0.046) - 0.0031, 0.002)
    pc2, desired2, _ = scenario('II', obstacle=ob2, u_max=0)
    ctrl2 = NmpcController(model, make_solver('exact'), desired2,
                           ControllerConfig(pc2, 1.0, clearance=CFG), ob2)
    res2 = ctrl2.step(meas)
    assert not res2.clearance.ok and 0.042 < res2.depth_limit_m < 0.046


def test_the_stop_counts_only_the_uncertainty_added_beyond_the_needle():
    # beside the obstacle, 1.23-1.25 mm from its edge on a path that comes 0.02 mm closer within
    # 0.3 mm: the whole tube (1 + 2 sigma0 = 1.28 mm here) would stop the needle for the
    # uncertainty of where its tip already is; the added uncertainty does not
    cfg = ClearanceConfig(required_m=1e-3, sigma0_m=1.4e-4, sigma_per_m=0.02, k=2.0)
    d = np.linspace(0.069, 0.075, 61)
    y = 0.00325 - 2e-5 * np.clip((d - 0.069) / 3e-4, 0.0, 1.0)
    assert not check_clearance(d, y, 0.069, OB, replace(cfg, stop_on_growth=False),
                               from_depth_m=0.069).ok
    grown = check_clearance(d, y, 0.069, OB, cfg, from_depth_m=0.069)
    assert grown.ok and math.isinf(grown.depth_limit_m)
    # a path heading into the obstacle still stops the needle before it
    y2 = 0.00325 - 0.5 * (d - 0.069)
    into = check_clearance(d, y2, 0.069, OB, cfg, from_depth_m=0.069)
    assert not into.ok and into.depth_limit_m < 0.0705


def test_the_node_parameter_names_map_onto_the_config_and_bad_values_are_named():
    from needle_mpc.clearance import clearance_from_params, CLEARANCE_PARAMS

    assert CLEARANCE_PARAMS['clearance_plan_k'] == 'plan_k'
    assert CLEARANCE_PARAMS['clearance_stop_on_growth'] == 'stop_on_growth'
    assert len(CLEARANCE_PARAMS) == len(ClearanceConfig.__dataclass_fields__)
    got = clearance_from_params({'clearance_plan_k': 1.5, 'clearance_k': 1, 'clearance_sigma0_m':
                                 5e-5, 'clearance_stop_on_growth': False})
    assert got == ClearanceConfig(plan_k=1.5, k=1.0, sigma0_m=5e-5, stop_on_growth=False)
    assert isinstance(got.k, float)
    base = ClearanceConfig(required_m=2e-3)
    assert clearance_from_params({}, base) == base
    assert clearance_from_params({'clearance_k': 1.0}, base).required_m == 2e-3
    for values, match in (({'clearance_plank': 1.5},
                           "unknown clearance parameter 'clearance_plank'"),
                          ({'clearance_k': True}, 'clearance_k must be a number'),
                          ({'clearance_k': '2'}, 'clearance_k must be a number'),
                          ({'clearance_stop_on_growth': 1}, 'must be true or false'),
                          ({'clearance_sigma0_m': float('nan')}, 'sigma0_m must be a finite'),
                          ({'clearance_k': 3.0}, r'plan_k \(2.0\) must be >= k \(3.0\)')):
        with pytest.raises(ValueError, match=match):
            clearance_from_params(values)


def test_a_value_outside_the_nodes_range_is_refused_as_the_node_refuses_it():
    from needle_mpc.clearance import (
        CLEARANCE_DECLARATIONS,
        clearance_from_params,
        CLEARANCE_PARAMS,
    )

    assert set(CLEARANCE_DECLARATIONS) == set(CLEARANCE_PARAMS)  # every field, declared
    assert clearance_from_params({'clearance_sigma0_m': 0.005}).sigma0_m == 0.005  # the edge
    with pytest.raises(ValueError, match=r"clearance_sigma0_m = 0.006 is outside the nmpc "
                                         r"node's range \[0, 0.005\] m"):
        clearance_from_params({'clearance_sigma0_m': 0.006})
    with pytest.raises(ValueError, match=r'clearance_plan_k = -1 is outside'):
        clearance_from_params({'clearance_plan_k': -1.0})
