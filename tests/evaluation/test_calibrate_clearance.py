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


class _InProcess:
    """ProcessPoolExecutor's stand-in: maps in this process (the fake run is a closure)."""

    def __init__(self, *_a: object) -> None:
        pass

    def __enter__(self) -> '_InProcess':
        return self

    def __exit__(self, *_a: object) -> None:
        return None

    def map(self, fn, jobs):  # noqa: ANN001, ANN201
        return [fn(j) for j in jobs]


def test_the_closed_loop_k_is_the_least_whose_runs_all_keep_the_clearance(monkeypatch, capsys):
    seen = []

    def fake_run(job: tuple) -> tuple:
        # a run's true clearance grows with the tube's k: 1.0 mm + (k - 0.8) 0.15 mm - 0.01 mm
        # per seed; seed 0 stops on the depth limit with k < 1.2
        seed, kw, _min_depth = job
        tube = kw['clearance']
        k = tube['clearance_k']
        assert tube['clearance_plan_k'] == k and tube['clearance_sigma0_m'] == 5e-5
        seen.append((seed, k))
        clear = 1e-3 + (k - 0.8) * 1.5e-4 - seed * 1e-5
        return seed, {}, clear, (0.06 if seed == 0 and k < 1.2 else None), 1e-3

    monkeypatch.setattr(cc, 'errors_of', fake_run)
    monkeypatch.setattr(cc, 'ProcessPoolExecutor', _InProcess)
    argv = ['--runs', '3', '--seed', '0', '--sigma0', '5e-5', '--closed-loop', '2.0', '1.0',
            '1.15', '1.5']
    assert cc.main(argv) == 0
    out = capsys.readouterr().out
    # the reserve is 0.06 mm: k 1.0: least 1.01 mm and a stop; 1.15: 1.0325 mm and a stop;
    # 1.5: 1.085 mm, the least that holds
    assert 'clearance_k = clearance_plan_k = 1.5 ' in out
    assert sorted({k for _s, k in seen}) == [1.0, 1.15, 1.5, 2.0]
    assert out.count('does not hold') == 2 and out.count(' holds') == 2
    # nothing holds: it says so and fails
    assert cc.main(['--runs', '3', '--sigma0', '5e-5', '--closed-loop', '0.9', '1.0']) == 1
    assert 'no k of [0.9, 1.0] keeps 1.060 mm' in capsys.readouterr().out
    assert cc.main(['--runs', '1', '--closed-loop', '0']) == 2


def test_the_kink_fit_takes_each_prediction_across_a_flip_and_recovers_the_gain():
    from needle_mpc.controller import make_model
    from needle_mpc.problem import model_kink_m

    d = np.linspace(0.0, 0.1, 1001)
    true_m = np.column_stack([d / 0.002, d, np.zeros_like(d)])
    kink = model_kink_m(make_model('mechanics'), 0.040, 2e-3, 2e-3)
    kink20 = model_kink_m(make_model('mechanics'), 0.020, 2e-3, 2e-3)
    pd = np.linspace(0.0, 0.02, 41)
    # the second flip (to +1) at 40 mm: the prediction from 38 mm ends gain x the model's kink
    # too far to +y; from 36 mm it is too far ahead of the flip, from 39.5 mm the one at 41 mm
    # follows too soon; the first flip (to -1) at 20 mm: too far to -y
    paths = [(0.0, 0.038, pd + 0.038, np.full(pd.size, 0.3 * kink)),
             (0.0, 0.036, pd + 0.036, np.full(pd.size, 5e-3)),
             (0.0, 0.0185, pd + 0.0185, np.full(pd.size, -0.3 * kink20)),
             (0.0, 0.003, pd + 0.003, np.full(pd.size, 5e-3))]
    res = SimpleNamespace(true_m=true_m, paths=paths, flips_m=[0.020, 0.040, 0.0425])
    got = cc.kink_residuals(res, 6e-3)
    assert [f for f, _ in got] == pytest.approx([0.020])
    res.flips_m = [0.020, 0.040, 0.050]
    got = sorted(cc.kink_residuals(res, 6e-3))
    assert [f for f, _ in got] == pytest.approx([0.020, 0.040])
    assert [v for _, v in got] == pytest.approx([0.3 * kink20, 0.3 * kink])
    assert kink20 != pytest.approx(kink, rel=0.02)  # the fit divides by each flip's own kink
    runs = [(0, {}, 1e-3, None, 1e-3, got)]
    gain, se, n = cc.kink_gain_fit(runs, {})
    assert n == 2 and gain == pytest.approx(0.3) and se < 1e-9
    # the runs steered with a gain: the fit is what is left on top of it
    assert cc.kink_gain_fit(runs, {'flip_kink_gain': 0.1})[0] == pytest.approx(gain + 0.1)
    assert cc.kink_gain_fit([(0, {}, 1e-3, None, 1e-3, [])], {}) is None
    kw = cc.harness_kwargs(cc.parser().parse_args(['--flip-kink-gain', '0.1']))
    assert kw['flip_kink_gain'] == 0.1
    assert 'flip_kink_gain' not in cc.harness_kwargs(cc.parser().parse_args([]))
