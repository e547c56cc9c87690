"""
Tier A: the harness with tip sensing (``run_closed_loop``), on the perturbed-model plant.

Moved from tests/needle_mpc/test_mpc_core.py (the loop lives in needle_evaluation).
"""

import pytest

from needle_evaluation.closed_loop import LoopConfig, run_closed_loop
from needle_evaluation.harness import HarnessConfig, run, write_bag
from needle_mpc.solvers import ExactSolver
from needle_tools import report

pytestmark = pytest.mark.core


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
    assert res.clearance_m >= 1e-3  # the clearance check's guarantee on the true tip
    # passing 1 mm + the tube outside the obstacle costs reach (README: the needle's reach)
    assert res.stopped_at_m is None and res.final_error_m < 3.5e-3


def test_closed_loop_controller_options():
    loop = LoopConfig(plant='model', sample_s=2.0)
    none = run_closed_loop('I', 'none', seed=1, loop=loop)
    assert none.flips_m == [] and none.late_flips == 0
    kin = run_closed_loop('I', 'exact', seed=1, loop=loop, model='kinematic')
    exact = run_closed_loop('I', 'exact', seed=1, loop=loop)
    assert 1 <= len(exact.flips_m) and 1 <= len(kin.flips_m)
    assert exact.final_error_m < none.final_error_m and kin.final_error_m < none.final_error_m
    sa = run_closed_loop('I', 'paper-sa', seed=1, loop=loop)
    # every flip reaches the robot before the needle is at its depth: the first plan is
    # delivered at once (its flips lie beyond d + V t_max = 20 mm ahead), each later plan
    # t_max after its solve, when the needle is at that solve's d_a, short of the new flips
    assert sa.late_flips == 0 and min(sa.flip_lead_m) >= 0.0
    assert sa.flip_lead_m[0] >= 0.02 - 1e-9  # t_max = 10 s at 2 mm/s
    assert sa.final_error_m < none.final_error_m


def test_run_closed_loop_is_the_harness_with_tip_sensing():
    loop = LoopConfig(plant='model', sample_s=2.0)
    a = run_closed_loop('II', 'exact', seed=3, loop=loop)
    b = run('obstacle', 'nmpc', 3, loop.harness_config())
    assert a.scenario == b.scenario == 'obstacle' and a.sensing == 'tip' and a.plant == 'model'
    assert a.flips_m == b.flips_m and a.final_error_m == b.final_error_m
    assert (a.true_m == b.true_m).all()
    # the true path starts at the entry, ends at the target depth; the tips are its noisy copy
    assert a.depth_m[0] == 0.0 and a.depth_m[-1] == pytest.approx(0.14)
    # a sample every 2 s over 67.5 s
    assert a.tips_m.shape[0] == a.tracked_m.shape[0] == a.frames_total > 30
    assert 3e-5 < a.tracking_rms_m < 1.2e-4  # noise_m = 0.06 mm
    assert a.plans == len(a.solve_s) == a.frames_total


def test_a_tip_sensing_run_exports_as_a_bag(tmp_path):
    res = run('straight', 'nmpc', 1, HarnessConfig(plant='model', sensing='tip',
                                                  max_depth_m=0.03, period_s=1.0))
    assert res.completed and res.true_m[0, 0] == 0.0 and (res.true_m[:, 0] >= 0.0).all()
    loaded = report.load_run(write_bag(res, tmp_path / 'bag'))
    assert loaded['tip'].shape[0] == res.tips_m.shape[0] == res.frames_total
    assert len(loaded['commands']) == len(res.commands) == res.plans
    assert loaded['joints'].shape[0] == 0 and len(loaded['images']) == 0
