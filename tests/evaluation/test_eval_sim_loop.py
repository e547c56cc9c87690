"""The harness, full system (scripts/sim_loop.py): determinism, a short run, the factories."""

from dataclasses import replace
import math

import numpy as np
import pytest

from needle_bringup.scenarios import scenario_path
from needle_evaluation.harness import (
    HarnessConfig,
    make_controller,
    resolve_scenario,
    run_insertion,
    SCENARIOS,
    SimConfig,
    write_bag,
)
from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel
from needle_mpc.solvers import ExactSolver, SimulatedAnnealing
from needle_tools import report

pytestmark = pytest.mark.core

FAST = dict(frame_rate_hz=10.0, joint_dt_s=0.02, robot_rate_hz=500.0, period_s=1.0)


def test_same_seed_same_run_and_other_seed_differs(tmp_path):
    cfg = SimConfig(max_depth_m=0.012, record_frames=10, **FAST)
    a = run_insertion('straight', 'nmpc', seed=3, config=cfg)
    b = run_insertion('straight', 'nmpc', seed=3, config=cfg)
    c = run_insertion('straight', 'nmpc', seed=4, config=cfg)
    assert a.completed and b.completed
    np.testing.assert_array_equal(a.true_m, b.true_m)
    np.testing.assert_array_equal(a.tracked_m, b.tracked_m)
    assert a.flips_m == b.flips_m
    assert a.final_error_m == b.final_error_m
    # another seed: another plant (parameter factors) and other speckle
    assert not np.array_equal(a.true_m[:, 2], c.true_m[:, 2])
    # the run as a bag of contract topics, read back by report.py
    scen = scenario_path('straight')
    bag = write_bag(a, tmp_path / 'bag', scen)
    run = report.load_run(bag)
    assert run['tip'].shape[0] == a.tips_m.shape[0] > 0
    assert len(run['images']) == len(a.frames) > 0
    assert len(run['predictions']) == len(a.predictions)
    assert report.scenario_geometry(bag)['desired_path_coeffs'] == [0.0, 0.0, 0.0, 0.0]
    assert len(report.make_figures(bag, tmp_path / 'fig', n_frames=3)) == 3


def test_short_insertion_tracker_in_the_loop_steers_better_than_none():
    cfg = SimConfig(max_depth_m=0.04, **FAST)
    steer = run_insertion('straight', 'nmpc', seed=1, config=cfg)
    free = run_insertion('straight', 'none', seed=1, config=cfg)
    for r in (steer, free):
        assert r.completed
        assert r.true_m[-1, 1] == pytest.approx(0.04, abs=1e-6)
        assert r.frames_total > 0.9 * 20.0 * 10.0  # 20 s of insertion at 10 frames/s
        # the tracker follows the needle cross-section to a small error (px = 0.063 mm)
        assert r.tracking_rms_m < 0.15e-3
        assert r.lost_episodes == 0
    assert free.rotations == 0 and free.plans == 0
    assert steer.rotations >= 1 and steer.late_flips == 0
    # without steering the bevel pushes the tip ~1-4 mm off at 40 mm; the NMPC keeps it close
    assert free.final_error_m > 1e-3
    assert steer.final_error_m < 0.5e-3
    assert steer.final_error_m < 0.25 * free.final_error_m
    s = steer.summary()
    assert s['error_mm'] == pytest.approx(steer.final_error_m * 1e3)
    assert s['clearance_mm'] is None and s['completed'] is True


def test_scenario_names_and_their_paper_aliases():
    assert resolve_scenario('I') is resolve_scenario('straight') is SCENARIOS['straight']
    assert resolve_scenario('II').name == 'obstacle' and resolve_scenario('II').paper_id == 'II'
    assert not SCENARIOS['straight'].has_obstacle and SCENARIOS['obstacle'].has_obstacle


def test_controller_factory():
    cfg = HarnessConfig(period_s=1.0)
    kin = make_controller('kinematic', 'II', cfg)
    assert isinstance(kin.controller.model, KinematicModel)
    assert isinstance(kin.controller.solver, ExactSolver)
    assert kin.obstacle is not None and kin.problem.obstacle_margin_m == 1.0e-3
    assert kin.problem.rotation_penalty_mm2 == 0.05  # scenario II's (issue 29, session 11)
    assert (kin.period_s, kin.t_max_s) == (1.0, 1.0)
    nmpc = make_controller('nmpc', 'straight')
    assert isinstance(nmpc.controller.model, MechanicsModel)
    assert nmpc.obstacle is None and (nmpc.period_s, nmpc.t_max_s) == (0.5, 0.5)
    # paper-sa: the paper's 10 s period and t_max whatever the nmpc period, an iteration budget
    sa = make_controller('paper-sa', 'obstacle', cfg)
    assert isinstance(sa.controller.solver, SimulatedAnnealing)
    assert (sa.period_s, sa.t_max_s) == (10.0, 10.0)
    assert sa.controller.solver.config.max_iter == 3000 and sa.controller.solver.config.seed == 0
    assert sa.controller.solver.config.evaluation == 'superposition'
    none = make_controller('none', 'I', HarnessConfig(rotation_penalty_mm2=0.3))
    assert none.controller is None and none.problem.rotation_penalty_mm2 == 0.3
    # scenario I's target weight: the nmpc's 0.7, the paper's path tracking (0) for paper-sa,
    # and the --target-weight override for either; scenario II keeps its 0.5
    assert nmpc.problem.target_weight == 0.7
    assert make_controller('paper-sa', 'I', cfg).problem.target_weight == 0.0
    assert make_controller('paper-sa', 'II', cfg).problem.target_weight == 0.5
    assert make_controller('nmpc', 'II', cfg).problem.target_weight == 0.5
    for name in ('nmpc', 'paper-sa'):
        assert make_controller(name, 'I', HarnessConfig(target_weight=0.3)).problem \
            .target_weight == 0.3


def test_ultrasound_sensing_needs_the_fe_plant():
    with pytest.raises(ValueError, match='plant'):
        HarnessConfig(plant='model', sensing='ultrasound')
    with pytest.raises(ValueError, match='sensing'):
        HarnessConfig(sensing='camera')
    assert HarnessConfig(plant='model', sensing='tip').plant == 'model'


@pytest.mark.parametrize('field,value', [('frame_rate_hz', 0.0), ('period_s', -1.0),
                                         ('deviation', 1.5), ('robot_rate_hz', math.nan)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})


def test_unknown_controller_and_scenario_rejected():
    with pytest.raises(ValueError, match='controller'):
        run_insertion('straight', 'pid')
    with pytest.raises(ValueError, match='scenario'):
        run_insertion('curvy', 'none')


def test_each_sensing_chain_steers_with_its_own_calibrated_tube_as_the_graph_does():
    import yaml

    from needle_mpc.clearance import (
        chain_tube,
        CHAIN_TUBES,
        CLEARANCE_PARAMS,
        ClearanceConfig,
        TIP_TUBE_05,
        ULTRASOUND_TUBE,
    )
    # the tip chain at 1.0 s keeps the node's defaults; at the nmpc's default 0.5 s its own k
    assert HarnessConfig(sensing='tip', period_s=1.0).clearance == ClearanceConfig() \
        == chain_tube('tip', 1.0) == CHAIN_TUBES['tip']
    fast = HarnessConfig(sensing='tip').clearance
    assert fast == chain_tube('tip') == chain_tube('tip', 0.5) == TIP_TUBE_05
    assert (fast.k, fast.plan_k) == (1.0, 1.0) and replace(fast, k=2.0, plan_k=2.0) \
        == ClearanceConfig()
    assert chain_tube('ultrasound', 1.0) == chain_tube('ultrasound') == ULTRASOUND_TUBE
    us = HarnessConfig(sensing='ultrasound').clearance
    assert us == ULTRASOUND_TUBE == CHAIN_TUBES['ultrasound'] and us != ClearanceConfig()
    assert (us.k, us.plan_k) == (1.25, 1.25) and us.sigma0_m < ClearanceConfig().sigma0_m
    # a mapping of the node's parameters changes the chain's tube, not the node's defaults
    got = HarnessConfig(sensing='ultrasound', clearance={'clearance_plan_k': 1.5}).clearance
    assert got == replace(ULTRASOUND_TUBE, plan_k=1.5)
    assert HarnessConfig(sensing='tip', period_s=1.0,
                         clearance={'clearance_plan_k': 2.5}).clearance \
        == replace(ClearanceConfig(), plan_k=2.5)
    assert HarnessConfig(sensing='tip', clearance={'clearance_plan_k': 1.5}).clearance \
        == replace(TIP_TUBE_05, plan_k=1.5)
    assert HarnessConfig(clearance=None).clearance is None
    with pytest.raises(ValueError, match="'chain'"):
        HarnessConfig(clearance='wide')
    with pytest.raises(ValueError, match='no calibrated clearance tube'):
        chain_tube('stereo')
    # the graph's obstacle scenario (an ultrasound chain) sets the same tube on the nmpc
    nmpc = yaml.safe_load(scenario_path('obstacle').read_text())['nmpc']['ros__parameters']
    for name, field_name in CLEARANCE_PARAMS.items():
        assert nmpc.get(name, getattr(ClearanceConfig(), field_name)) \
            == getattr(ULTRASOUND_TUBE, field_name), name
    assert nmpc['rotation_penalty_mm2'] == 0.05
