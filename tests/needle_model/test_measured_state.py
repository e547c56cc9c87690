"""The state a prediction starts from (needle_model.predictor.measured_state)."""

import numpy as np
import pytest

from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel, ModelOptions, STEERING_MODES
from needle_model.predictor import measured_state

pytestmark = pytest.mark.core


@pytest.fixture(scope='module')
def model() -> MechanicsModel:
    return MechanicsModel(options=ModelOptions(n_modes=STEERING_MODES))


def test_a_flip_after_the_measured_depth_is_undone_and_replayed(model: MechanicsModel) -> None:
    x = np.linspace(0.0, 0.04, 21)
    cp = 0.1 * x ** 2
    state, d, replay = measured_state(model, 0.04, float(cp[-1]), (x, cp), -1,
                                      [0.02, 0.041, 0.0415], 0.002)
    assert d == 0.04 and replay == (0.041, 0.0415)
    # two flips after the image's depth: the sign there is the sign now
    assert state.bevel_sign == -1 and state.depth_m == pytest.approx(0.04)
    assert state.tip_m == pytest.approx(cp[-1])
    state, _d, replay = measured_state(model, 0.04, float(cp[-1]), (x, cp), -1, [0.02, 0.041],
                                       0.002)
    assert state.bevel_sign == 1 and replay == (0.041,)


@pytest.mark.parametrize('tip_depth', [None, 0.0, 0.003, 0.0049])
def test_no_tip_or_one_within_the_pre_insertion_is_the_fresh_start(
        model: MechanicsModel, tip_depth: float) -> None:
    fresh = model.initial_state()
    tip = None if tip_depth is None else 3e-4
    state, d, replay = measured_state(model, tip_depth, tip, None, -1, [0.002, 0.0045, 0.006],
                                      0.002)
    assert d == 0.0 and state.depth_m == fresh.depth_m == model.options.preinsert_m
    assert state.bevel_sign == 1 and state.tip_m == 0.0
    # flips within the pre-insertion act from its end, the model's start
    assert replay == (fresh.depth_m, fresh.depth_m, 0.006)


def test_any_predictor_applies() -> None:
    kin = KinematicModel(step_m=5e-4)
    state, d, replay = measured_state(kin, 0.03, 1e-4, None, 1, [0.031], 0.002)
    assert (d, replay, state.bevel_sign) == (0.03, (0.031,), -1)
    state, d, replay = measured_state(kin, None, None, None, 1, [], 0.002)
    assert (d, replay) == (0.0, ()) and state.depth_m == kin.initial_state().depth_m
