"""Tier A: the online bevel-force (curvature) scale estimate and its safety rules."""

import math

import numpy as np
import pytest

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.adaptation import AdaptationConfig, CurvatureEstimator
from needle_mpc.controller import ControllerConfig, Measurement, NmpcController, scenario
from needle_mpc.solvers import make_solver

pytestmark = pytest.mark.core

OPT = ModelOptions(n_modes=4, step_m=5e-4)
FLIPS = (0.04, 0.08)
SPEED = 0.002


@pytest.fixture(scope='module')
def nominal() -> MechanicsModel:
    return MechanicsModel(NeedleParams(), OPT)


def _history(theta: float, noise: float = 0.0, seed: int = 1, depth: float = 0.14
             ) -> tuple[np.ndarray, np.ndarray]:
    """Tracked tips of a needle whose bevel force is theta x the model's (a known plant)."""
    p = NeedleParams()
    truth = MechanicsModel(p.replace(q_n=p.q_n * theta), OPT)
    pred = truth.predict(None, depth, SPEED, FLIPS)
    d = np.arange(0.006, depth, 0.002)
    y = np.interp(d, pred.depth_m, pred.tip_m)
    return d, y + np.random.default_rng(seed).normal(0.0, noise, d.size)


def _feed(est: CurvatureEstimator, d: np.ndarray, y: np.ndarray) -> list[float]:
    used = []
    for k in range(3, d.size + 1):
        est.update((d[:k], y[:k]), [f for f in FLIPS if f <= d[k - 1]])
        used.append(est.used_theta)
    return used


@pytest.mark.parametrize('theta', [0.8, 1.0, 1.3])
def test_converges_to_a_known_constant_bevel_force(nominal, theta):
    est = CurvatureEstimator(nominal, speed_mps=SPEED)
    used = _feed(est, *_history(theta, noise=6e-5))
    e = est.estimate()
    assert e.theta == pytest.approx(theta, abs=0.02)  # tracked tips with 0.06 mm noise
    assert e.std < 0.03 and e.resets == 0
    assert used[-1] == pytest.approx(theta, abs=0.02)
    assert used[0] == 1.0  # nominal until the data support an estimate
    # without noise the scale is recovered exactly (the model is linear in Q)
    exact = CurvatureEstimator(nominal, speed_mps=SPEED)
    _feed(exact, *_history(theta))
    assert exact.theta == pytest.approx(theta, abs=2e-3)


def test_non_finite_tips_are_skipped_and_counted(nominal):
    d, y = _history(1.3, noise=6e-5)
    y = y.copy()
    y[10::7] = math.nan
    d = d.copy()
    d[12] = math.inf
    est = CurvatureEstimator(nominal, speed_mps=SPEED)
    _feed(est, d, y)
    assert est.skipped['non-finite'] == np.count_nonzero(~np.isfinite(y) | ~np.isfinite(d))
    assert math.isfinite(est.theta) and est.theta == pytest.approx(1.3, abs=0.03)


def test_a_lost_track_restarts_the_window_after_the_gap(nominal):
    d, y = _history(0.8)
    lost = (d > 0.05) & (d < 0.07)  # 20 mm without a tip
    est = CurvatureEstimator(nominal, speed_mps=SPEED)
    _feed(est, d[~lost], y[~lost])
    assert est.skipped['gap'] == 1
    assert est.theta == pytest.approx(0.8, abs=0.02)  # the data after the gap still fit


def test_a_frozen_tip_is_not_used(nominal):
    d, y = _history(1.0)
    y = y.copy()
    frozen = (d > 0.06) & (d < 0.12)
    y[frozen] = y[np.flatnonzero(frozen)[0]]  # a tracker repeating one tip for 60 mm
    est = CurvatureEstimator(nominal, speed_mps=SPEED)
    _feed(est, d, y)
    assert est.skipped['frozen'] == np.count_nonzero(frozen)
    assert est.theta == pytest.approx(1.0, abs=0.02)
    # the same history with the frozen samples used would pull the estimate away
    naive = CurvatureEstimator(nominal, AdaptationConfig(frozen_m=1.0), speed_mps=SPEED)
    _feed(naive, d, y)
    assert abs(naive.theta - 1.0) > 0.05


def test_contradicting_data_restart_the_estimate_and_bounds_hold(nominal):
    d, y = _history(1.0)
    y = y.copy()
    y[d > 0.09] += 0.004  # a 4 mm jump: no bevel force explains it
    est = CurvatureEstimator(nominal, speed_mps=SPEED)
    _feed(est, d, y)
    assert est.resets >= 1
    for bad in (-5.0, 40.0):  # wildly scaled tips stay within the bounds
        b = CurvatureEstimator(nominal, speed_mps=SPEED)
        _feed(b, d, bad * y)
        assert b.config.lo <= b.theta <= b.config.hi


def test_a_tip_that_never_bends_leaves_the_estimate_nominal_or_bounded(nominal):
    d = np.arange(0.006, 0.14, 0.002)
    stuck = CurvatureEstimator(nominal, speed_mps=SPEED)
    for k in range(3, d.size + 1):  # a tracker reporting y = 0 exactly: frozen, never used
        stuck.update((d[:k], np.zeros(k)), [])
    assert stuck.windows == 0 and stuck.skipped['frozen'] > 50  # all but the newest samples
    assert stuck.used_theta == 1.0 and stuck.controller_model() is nominal
    flat = CurvatureEstimator(nominal, speed_mps=SPEED)
    noise = np.random.default_rng(3).normal(0.0, 6e-5, d.size)
    for k in range(3, d.size + 1):  # a needle on the axis though the model bends 17 mm
        flat.update((d[:k], noise[:k]), [])
    assert flat.config.lo <= flat.theta <= flat.config.hi
    assert flat.resets >= 1  # the data contradict the model: restarted, not trusted
    empty = CurvatureEstimator(nominal, speed_mps=SPEED)
    assert not empty.update(None, [])
    assert not empty.update((d[:2], np.zeros(2)), [])
    assert empty.used_theta == 1.0


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match='lo < 1 < hi'):
        AdaptationConfig(lo=1.2)
    with pytest.raises(ValueError, match='forget_m'):
        AdaptationConfig(forget_m=0.0)
    with pytest.raises(ValueError, match='max_outliers'):
        AdaptationConfig(max_outliers=0)


def test_the_controller_plans_with_the_adapted_model(nominal):
    pc, desired, _ = scenario('I')
    est = CurvatureEstimator(nominal, speed_mps=pc.speed_mps)
    ctrl = NmpcController(nominal, make_solver('exact'), desired, ControllerConfig(pc, 0.5),
                          adaptation=est)
    d, y = _history(1.3)
    keep = d <= 0.1
    meas = Measurement(depth_m=0.1, bevel_sign=1, tip_depth_m=float(d[keep][-1]),
                       tip_m=float(y[keep][-1]), cutting_path=(d[keep], y[keep]),
                       executed_flips_m=FLIPS)
    res = ctrl.step(meas)
    assert res.estimate is not None and res.estimate.windows == 1
    assert res.estimate.used_theta == pytest.approx(1.3, abs=0.03)
    assert ctrl.model.params.q_n == pytest.approx(nominal.params.q_n * res.estimate.used_theta)
    ctrl.reset()
    assert ctrl.model is nominal and est.windows == 0
