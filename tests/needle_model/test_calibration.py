"""The calibration core: recovery on the model's twin, refusals, identifiability, params file."""

import math

import numpy as np
import pytest

from needle_model.calibration import (
    apply_values,
    CalibrationError,
    fit,
    flips_from_joints,
    Insertion,
    insertion_from_samples,
    leave_one_out,
    load_params_file,
    prediction_tube,
    write_params_file,
)
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams

pytestmark = pytest.mark.core

SCHEDULES = ((), (0.045,), (0.045, 0.085))  # the protocol's first three insertions
TRUE = NeedleParams().replace(ks_n_m2=3.2e5 * 1.2, q_n=0.798 * 0.85, cs_ns_m2=9.6e4 * 0.9,
                              p_n=0.29 * 1.1)


def _twin_insertions(schedules=SCHEDULES, seed: int = 1) -> list[Insertion]:
    """Insertions of the model with TRUE parameters, tracker-like noise, dropouts, outliers."""
    model = MechanicsModel(TRUE, ModelOptions())
    rng = np.random.default_rng(seed)
    out = []
    for k, flips in enumerate(schedules):
        pred = model.predict(None, 0.14, 0.002, flips)
        x = np.arange(0.006, 0.140, 4e-4)  # a tip every 0.4 mm (5 Hz at 2 mm/s)
        y = np.interp(x, pred.depth_m, pred.tip_m) + rng.normal(0.0, 4e-5, x.size)
        y[rng.random(x.size) < 0.03] = np.nan  # dropouts
        wild = rng.random(x.size) < 0.02  # outliers of a wrong detection
        y[wild] += rng.normal(0.0, 2e-3, int(wild.sum()))
        t = x / 0.002
        rot = math.pi * np.searchsorted(np.asarray(flips), x, side='right')  # the robot's
        out.append(insertion_from_samples(f'twin {k}', t, x, rot, x, y))
    return out


def test_three_insertions_recover_ks_and_q_within_3_percent_on_the_twin() -> None:
    data = _twin_insertions()
    assert [len(d.flips_m) for d in data] == [0, 1, 2]
    assert sum(d.dropped for d in data) > 0
    for names in (('ks_n_m2', 'q_n'), ('ks_n_m2', 'q_n', 'cs_ns_m2', 'p_n', 'preinsert_m')):
        res = fit(data, names=names)
        assert abs(res.values['ks_n_m2'] / TRUE.ks_n_m2 - 1.0) < 0.03, (names, res.values)
        assert abs(res.values['q_n'] / TRUE.q_n - 1.0) < 0.03, (names, res.values)
        assert res.rel_std('ks_n_m2') < 0.03 and res.rel_std('q_n') < 0.03
        assert all(m < 1e-4 for m in res.median_abs_m)  # the robust fit ignores the outliers
        assert res.wall_s < 30.0  # a guard against a runaway fit, not a speed goal
    assert 'p_n' in res.held  # P is collinear with Q from these data: held at Table 1


def test_straight_insertions_alone_cannot_separate_ks_from_q() -> None:
    straight = fit(_twin_insertions(((),)), names=('ks_n_m2', 'q_n'))
    rotated = fit(_twin_insertions(), names=('ks_n_m2', 'q_n'))
    c_straight = abs(straight.corr[0, 1])
    assert c_straight > 0.99
    assert abs(rotated.corr[0, 1]) < c_straight
    assert straight.rel_std('ks_n_m2') > 3 * rotated.rel_std('ks_n_m2')


def test_refusals_say_what_is_missing() -> None:
    x = np.linspace(0.006, 0.1, 100)
    with pytest.raises(CalibrationError, match='no robot/joint_states'):
        insertion_from_samples('b', [], [], [], x, x)
    with pytest.raises(CalibrationError, match='no tracking/tip samples'):
        insertion_from_samples('b', [0, 1], [0, 0.1], [0, 0], [], [])
    with pytest.raises(CalibrationError, match='too short'):
        insertion_from_samples('b', [0, 1], [0, 0.1], [0, 0], [0.006, 0.01], [0.0, 1e-5])
    with pytest.raises(CalibrationError, match='no insertion'):
        fit([])


def test_flips_from_joints_at_the_sign_changes() -> None:
    d = np.linspace(0.0, 0.1, 101)
    rot = np.where(d < 0.0405, 0.0, np.where(d < 0.0805, math.pi, 2 * math.pi))
    assert np.allclose(flips_from_joints(d, rot), [0.0405, 0.0805], atol=6e-4)
    assert flips_from_joints([0.0], [0.0]) == ()


def test_params_file_round_trip_and_overrides(tmp_path) -> None:
    res = fit(_twin_insertions(), names=('ks_n_m2', 'q_n'))
    path = tmp_path / 'calib.yaml'
    write_params_file(res, str(path))
    params, options = load_params_file(str(path))
    assert params.ks_n_m2 == pytest.approx(res.values['ks_n_m2'], rel=1e-5)
    assert params.q_n == pytest.approx(res.values['q_n'], rel=1e-5)
    assert options.preinsert_m == pytest.approx(0.005)
    assert apply_values({'model_q_n': -1.0})[0] == NeedleParams()
    with pytest.raises(ValueError, match='model_ks_n_m2'):
        apply_values({'model_ks_n_m2': 'soft'})
    assert options.n_modes == res.n_modes == 4  # model_n_modes: the fitted model's
    assert apply_values({'model_n_modes': 8})[1].n_modes == 8
    with pytest.raises(ValueError, match='model_n_modes'):
        apply_values({'model_n_modes': 0})
    assert options.reinit == res.reinit == 'paper'  # model_reinit: the calibrated model's
    assert apply_values({'model_reinit': 'observer'})[1].reinit == 'observer'
    assert apply_values({'model_reinit': ''})[1].reinit == 'paper'  # '': the node's own
    with pytest.raises(ValueError, match='model_reinit'):
        apply_values({'model_reinit': 'reset'})
    (tmp_path / 'empty.yaml').write_text('nmpc:\n  ros__parameters: {period_s: 1.0}\n')
    with pytest.raises(ValueError, match='no model parameter'):
        load_params_file(str(tmp_path / 'empty.yaml'))


def test_with_tissue_is_the_fresh_model() -> None:
    p = NeedleParams().replace(ks_n_m2=2e5, cs_ns_m2=5e5, p_n=0.4, q_n=1.1)
    o = ModelOptions(preinsert_m=0.007)
    a = MechanicsModel(p, o).predict(None, 0.14, 0.002, [0.05]).tip_m
    b = MechanicsModel().with_tissue(p, o).predict(None, 0.14, 0.002, [0.05]).tip_m
    assert np.array_equal(a, b)
    with pytest.raises(ValueError, match='only Ks'):
        MechanicsModel().with_tissue(NeedleParams(length_m=0.25))


def test_leave_one_out_predicts_the_left_out_insertion_better_than_table_1() -> None:
    rows = leave_one_out(_twin_insertions(), names=('ks_n_m2', 'q_n'))
    assert len(rows) == 3
    for row in rows:  # the rms includes the outliers, so the fit's is not near zero
        assert row['rms_calibrated_m'] < 0.5 * row['rms_nominal_m'], row


def test_the_prediction_tube_of_the_fitted_model_is_narrower_than_table_1s(tmp_path) -> None:
    import yaml

    data = _twin_insertions()
    res = fit(data, names=('ks_n_m2', 'q_n'))
    # q90: 2 % outliers at the start or at the end spoil about 4 % of the predictions
    fitted = prediction_tube(data, res.params(), res.options(), quantile=0.9, every_m=4e-3)
    nominal = prediction_tube(data, NeedleParams(), ModelOptions(), quantile=0.9, every_m=4e-3)
    assert fitted.rows[-1][0] == 60 and fitted.rows[-1][1] > 50
    # the re-initialised state (eta = 0) errs even on the twin: the tube narrows, not to zero
    assert 0.0 < fitted.sigma_per_m < nominal.sigma_per_m
    assert fitted.rows[-1][3] < 0.7 * nominal.rows[-1][3]  # |error| q90 at 60 mm
    assert fitted.sigma0_m < 1.5e-4  # the noise of start and end (0.04 mm each), widened
    path = tmp_path / 'calib.yaml'
    write_params_file(res, str(path), tube=fitted)
    nmpc = yaml.safe_load(path.read_text())['nmpc']['ros__parameters']
    assert nmpc['clearance_sigma_per_m'] == pytest.approx(fitted.sigma_per_m, rel=1e-3)
    assert nmpc['clearance_sigma0_m'] == pytest.approx(fitted.sigma0_m, rel=1e-3)
    assert load_params_file(str(path))[0].q_n == pytest.approx(res.values['q_n'], rel=1e-5)
