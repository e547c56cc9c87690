"""The run report's reachability floor: the run's final error beside the best reachable."""

import re

import numpy as np
import pytest

from needle_model.mechanics import MechanicsModel
from needle_mpc.controller import controller_model_options, scenario
from needle_mpc.reach import reach_floor
from needle_tools import report

pytestmark = pytest.mark.core

GEO = {'target_m': [0.14, 0.0], 'obstacle_center_m': [0.07, 0.0], 'obstacle_radius_m': 0.002,
       'desired_path_coeffs': [0.0, 0.08571429, -0.6122449, 0.0]}


def _run(y_end: float, used: float = 1.0) -> dict:
    truth = np.array([[0.0, 0.0, 0.0, 0.0], [70.0, 0.14, y_end, 0.0]])
    return {'truth': truth, 'tip': np.zeros((0, 4)), 'joints': np.zeros((0, 4)),
            'solve_times': [], 'estimates': [(1.0, used, 0.05, used)]}


def test_the_floor_is_the_nominal_models_without_a_calibration():
    s = report.run_summary(_run(3e-3), GEO)
    fl = s['floor']
    assert fl['model'] == 'nominal model' and fl['theta'] == 1.0
    _pc, desired, ob = scenario('II')
    want = reach_floor(MechanicsModel(options=controller_model_options()), desired, ob)
    assert fl['error_m'] == pytest.approx(want.error_m, abs=2e-6)  # the path from its cubic
    assert fl['clearance_m'] >= 1e-3 - 1e-9 and len(fl['flips_m']) <= 3
    line = next(ln for ln in report.format_run_summary(s) if 'reachability floor' in ln)
    assert 'on the nominal model; the true plant is unknown' in line
    nums = [float(v) for v in re.findall(r'([-+]?\d+\.\d+) mm', line)]
    floor_mm, run_mm, gap_mm = nums[0], nums[-2], nums[-1]
    assert floor_mm == pytest.approx(fl['error_m'] * 1e3, abs=1e-3)
    assert run_mm == pytest.approx(3.0, abs=1e-3)
    assert gap_mm == pytest.approx(run_mm - floor_mm, abs=2e-3)


def test_the_floor_follows_the_calibrated_bevel_force_and_needs_an_obstacle():
    weak = report.run_summary(_run(3e-3, used=0.8), GEO)['floor']
    nominal = report.run_summary(_run(3e-3), GEO)['floor']
    assert 'calibrated model (bevel-force scale 0.800' in weak['model']
    assert weak['error_m'] > nominal['error_m']  # a weaker bevel cannot come back as far
    s = report.run_summary(_run(3e-3), {'target_m': [0.14, 0.0]})
    assert s['floor'] is None
    assert not any('reachability floor' in ln for ln in report.format_run_summary(s))


def test_the_floor_at_the_runs_own_clearance_splits_its_distance_from_the_floor():
    # a true path that passes 0.3 mm further from the obstacle than required and ends 3 mm off
    x = np.linspace(0.0, 0.14, 141)
    y = 1.1 * 0.6122449 * x * (0.14 - x) + 3e-3 * x / 0.14
    truth = np.column_stack([np.arange(x.size) * 0.5, x, y, np.zeros_like(x)])
    run = {'truth': truth, 'tip': np.zeros((0, 4)), 'joints': np.zeros((0, 4)),
           'solve_times': [], 'estimates': []}
    s = report.run_summary(run, GEO)
    fl = s['floor']
    assert s['clearance_m'] > 1.1e-3
    assert s['clearance_m'] - 1e-6 <= fl['at_clearance_required_m'] <= s['clearance_m']
    _pc, desired, ob = scenario('II')
    model = MechanicsModel(options=controller_model_options())
    want = reach_floor(model, desired, ob, required_m=fl['at_clearance_required_m'])
    assert fl['at_clearance_error_m'] == pytest.approx(want.error_m, abs=2e-6)
    assert fl['at_clearance_error_m'] > fl['error_m']  # more clearance, less reach
    line = next(ln for ln in report.format_run_summary(s) if "this run's own clearance" in ln)
    nums = [float(v) for v in re.findall(r'([-+]?\d+\.\d{3}) mm', line)]  # not '1.0 mm'
    req_mm, at_mm, gap_mm, margin_mm, control_mm = nums
    assert at_mm == pytest.approx(fl['at_clearance_error_m'] * 1e3, abs=1e-3)
    assert margin_mm == pytest.approx(at_mm - fl['error_m'] * 1e3, abs=2e-3)
    assert margin_mm + control_mm == pytest.approx(gap_mm, abs=2e-3)
    # a run that passed closer than the requirement gets no split
    inside = report.run_summary(_run(3e-3), GEO)['floor']
    assert inside['at_clearance_error_m'] is None
