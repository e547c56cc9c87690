"""The flip response correction (``ControllerConfig.flip_kink_gain``, ``KinkCorrection``)."""

import numpy as np
import pytest

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.controller import ControllerConfig, Measurement, NmpcController, scenario
from needle_mpc.exact import ExactSolver
from needle_mpc.problem import kink_shape, KinkCorrection, model_kink_m, Problem

pytestmark = pytest.mark.core

ELL = 2e-3


@pytest.fixture(scope='module')
def model() -> MechanicsModel:
    return MechanicsModel(NeedleParams(), ModelOptions(n_modes=4, step_m=5e-4))


def _problem(model: MechanicsModel, kink=None) -> Problem:
    pc, desired, ob = scenario('II')
    d = np.linspace(0.0, 0.040, 21)
    state = model.initial_state(0.040, 1e-3, (d, d * 0.025), 1, pc.speed_mps, [])
    return Problem(model, state, pc, desired, ob, kink=kink)


def test_a_zero_gain_is_the_model(model):
    plain = _problem(model)
    zero = _problem(model, KinkCorrection(0.0, ELL, ((0.039, -1),), 0.0385))
    assert zero.kink_shape is None
    np.testing.assert_array_equal(zero.G_m, plain.G_m)
    np.testing.assert_array_equal(zero.base_m, plain.base_m)


def test_each_planned_flip_jumps_by_the_gain_less_than_the_model_and_bends_as_it(model):
    plain = _problem(model)
    gain = 0.2
    pb = _problem(model, KinkCorrection(gain, ELL))
    d = plain.depths_m
    for j in (3, 20, 60):  # candidates some way into the horizon
        r = plain.candidates_m[j]
        diff = pb.G_m[j] - plain.G_m[j]
        # nothing before the flip; the kink, the model's own response within ELL, scaled by
        # the gain; beyond ELL the difference stays what it was there (the bend is the model's)
        assert np.all(diff[d <= r] == 0.0)
        jump = np.interp(r + ELL, d, plain.G_m[j]) - np.interp(r, d, plain.G_m[j])
        after = d >= r + ELL
        np.testing.assert_allclose(diff[after], -gain * jump, rtol=0, atol=1e-12)
        assert jump > 0.0
        mid = (d > r) & (d < r + ELL)
        assert np.all(np.abs(diff[mid]) <= gain * jump + 1e-15)
    # a flip's response in the plan (coefficient -2 s_prev) is corrected the same way
    idx = plain.indices_of([plain.candidates_m[20]])
    flip = pb.tips(idx) - pb.base_m
    flip0 = plain.tips(idx) - plain.base_m
    r = plain.candidates_m[20]
    jump = np.interp(r + ELL, d, plain.G_m[20]) - np.interp(r, d, plain.G_m[20])
    np.testing.assert_allclose((flip - flip0)[d >= r + ELL], 2.0 * gain * jump * plain.s0,
                               atol=1e-12)


def test_a_fixed_flip_moves_the_path_by_what_is_left_of_its_kink():
    shape = kink_shape(np.array([0.0, 0.01]), np.array([0.0, 0.001]), 0.0, ELL)  # 0.1 m/m
    # a flip from -1 at 20 mm, the prediction starting half-way through its kink
    k = KinkCorrection(0.1, ELL, ((0.020, -1), (0.010, 1)), 0.021)
    d = np.array([0.020, 0.021, 0.0215, 0.022, 0.030])
    got = k.shift(shape, d)
    # the flip at 10 mm is long done; the one at 20 mm: 2 gain s_prev (shape(x) - shape(1 mm))
    want = 2 * 0.1 * -1 * (np.minimum(np.maximum(d - 0.020, 0), ELL) * 0.1 - 1e-4)
    np.testing.assert_allclose(got, want, atol=1e-15)
    assert got[1] == 0.0 and got[-1] == pytest.approx(-2e-5)


def test_the_controller_corrects_a_committed_flip_on_its_checked_path(model):
    pc, desired, ob = scenario('II')
    d = np.linspace(0.0, 0.060, 31)
    meas = Measurement(depth_m=0.060, bevel_sign=1, tip_depth_m=0.060, tip_m=1.5e-3,
                       cutting_path=(d, d * 0.025), executed_flips_m=(0.030, 0.045))
    out = {}
    for gain in (0.0, 0.25):
        ctrl = NmpcController(model, ExactSolver(), desired,
                              ControllerConfig(pc, t_max_s=1.0, flip_kink_gain=gain), ob)
        ctrl.sent_plan = (0.0605,)  # committed: in (depth, d_a = 62 mm]
        res = ctrl.step(meas)
        assert res.committed_m == (0.0605,)
        out[gain] = res
    a, b = out[0.0], out[0.25]
    # up to the committed flip the paths agree; 2 mm after it the corrected one is lower by
    # the gain times the model's kink there (the flip goes from +1 to -1: its kink is -y)
    seg = a.path_depth_m <= 0.0605
    np.testing.assert_allclose(b.path_tip_m[:seg.sum()], a.path_tip_m[seg], atol=1e-12)
    at = 0.0605 + ELL
    ya = np.interp(at, a.path_depth_m, a.path_tip_m)
    yb = np.interp(at, b.path_depth_m, b.path_tip_m)
    kink = model_kink_m(model, 0.0605, pc.speed_mps, ELL)
    assert 0.0 < yb - ya < 0.25 * kink * 1.5 and yb - ya > 0.25 * kink * 0.5


def test_the_models_kink_is_its_jump_as_the_bevel_force_reverses(model):
    k = model_kink_m(model, 0.068, 2e-3, ELL)
    # about half a millimetre (the plant's kink at this depth is about as large)
    assert 2e-4 < k < 8e-4
    assert model_kink_m(model, 0.068, 2e-3, 1e-3) < k


@pytest.mark.parametrize('bad', (float('nan'), 1.0, -1.5))
def test_a_bad_gain_is_refused_by_name(bad):
    with pytest.raises(ValueError, match='flip_kink_gain'):
        ControllerConfig(flip_kink_gain=bad)
    with pytest.raises(ValueError, match='flip_kink_length_m'):
        ControllerConfig(flip_kink_length_m=0.0)


@pytest.mark.parametrize('bad', (float('nan'), 1.0, True, 'x'))
def test_the_harness_refuses_a_bad_gain_before_any_run(bad):
    from needle_evaluation.harness import HarnessConfig

    with pytest.raises(ValueError, match='HarnessConfig.flip_kink_gain'):
        HarnessConfig(flip_kink_gain=bad)
    assert HarnessConfig(flip_kink_gain=0.134).flip_kink_gain == 0.134
