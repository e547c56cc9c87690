"""scripts/calibrate_clearance.py: which decisions it counts, and the model its runs steer with."""

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from needle_model.mechanics import STEERING_MODES
from needle_mpc.controller import controller_model_options

pytestmark = pytest.mark.core

_SPEC = importlib.util.spec_from_file_location(
    'calibrate_clearance', Path(__file__).resolve().parents[2] / 'scripts' /
    'calibrate_clearance.py')
cc = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(cc)


def _run_with_two_decisions() -> SimpleNamespace:
    """A straight true path and two decisions: 1.0 mm off at 3 mm, 0.1 mm off at 10 mm."""
    d = np.linspace(0.0, 0.1, 201)
    true_m = np.column_stack([d / 0.002, d, np.zeros_like(d)])
    pd = np.linspace(0.0, 0.07, 141)  # every lookahead up to 60 mm
    paths = [(1.5, 0.003, pd + 0.003, np.full(pd.size, 1e-3)),
             (5.0, 0.010, pd + 0.010, np.full(pd.size, 1e-4))]
    return SimpleNamespace(true_m=true_m, paths=paths)


def test_decisions_within_the_hand_pre_insertion_are_left_out():
    res = _run_with_two_decisions()
    every = cc.residuals(res, 0.0)
    deep = cc.residuals(res, 6e-3)
    for L in cc.LOOKAHEADS_MM:
        assert sorted(every[L]) == pytest.approx([1e-4, 1e-3])
        assert deep[L] == pytest.approx([1e-4])
    # the default is beyond the 5 mm pre-insertion
    assert cc.parser().parse_args([]).min_depth_mm == 6.0


def test_reinit_keeps_the_controllers_modes_and_step():
    kw = cc.harness_kwargs(cc.parser().parse_args(['--reinit', 'equilibrium', '--sensing',
                                                   'ultrasound', '--period', '0.5']))
    opts = kw['model_options']
    # it built the paper's 4-mode model, not the controllers' 8-mode one
    assert opts.n_modes == STEERING_MODES == controller_model_options().n_modes
    assert opts.step_m == controller_model_options().step_m
    assert opts.reinit == 'equilibrium'
    assert kw['sensing'] == 'ultrasound' and kw['period_s'] == 0.5
    assert 'model_options' not in cc.harness_kwargs(cc.parser().parse_args([]))


@pytest.mark.parametrize('bad', (['--min-depth-mm', '-1'], ['--min-depth-mm', 'nan'],
                                 ['--quantile', '1.5']))
def test_bad_arguments_are_refused_before_any_run(bad, capsys):
    assert cc.main(bad + ['--runs', '1']) == 2
    assert '--min-depth-mm >= 0' in capsys.readouterr().err
