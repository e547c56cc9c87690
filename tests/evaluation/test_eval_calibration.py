"""evaluate.py --calibration / --model-params on the 'model' plant (tip sensing: cheap)."""

from dataclasses import replace
import json

import pytest

from needle_evaluation import calibration, evaluate
from needle_model.calibration import CalibrationResult, write_params_file

pytestmark = pytest.mark.core

ARGS = ['--scenario', 'straight', '--controller', 'nmpc', '--runs', '1', '--seed', '3',
        '--plant', 'model', '--sensing', 'tip', '--period', '1.0', '--workers', '1',
        '--no-progress']


def test_calibration_fits_each_seed_and_reports_both_prediction_errors(tmp_path, capsys,
                                                                        monkeypatch):
    # the 'model' plant is the 4-mode model: calibrate that model (the protocol's is 8 modes,
    # for the FE plant; --workers 1 runs in this process)
    protocol = calibration.load_protocol()
    assert protocol.n_modes == 8
    monkeypatch.setattr(calibration, 'load_protocol', lambda: replace(protocol, n_modes=4))
    out = tmp_path / 'cal.json'
    assert evaluate.main(ARGS + ['--calibration', '2', '--calibration-reinit', 'observer',
                                 '--json', str(out)]) == 0
    text = capsys.readouterr().out
    assert '60 mm prediction error nominal' in text
    doc = json.loads(out.read_text())
    run = doc['runs'][0]
    cal = run['calibration']
    assert 'error' not in cal and cal['insertions'] == 2 and cal['n_modes'] == 4
    assert cal['reinit'] == 'observer'
    assert cal['flips_mm'] == [[], [pytest.approx(45.0)]]  # the protocol's first two
    assert run['pred_err_60mm_points'] > 10
    # the 'model' plant is the model with other Ks, Cs, Q, P: the fit predicts it far better
    assert run['pred_err_60mm_calibrated_mm'] < 0.5 * run['pred_err_60mm_nominal_mm']
    # each model with the other re-initialisation too, at the same points
    assert {'pred_err_60mm_nominal_observer_mm', 'pred_err_60mm_calibrated_paper_mm'} <= set(run)
    assert 'the other re-initialisation' in text
    s = doc['summary'][0]
    assert s['pred_err_60mm_calibrated_mm'] == pytest.approx(run['pred_err_60mm_calibrated_mm'])
    assert s['calibration_refused'] == 0


def _fitted() -> CalibrationResult:
    """A fit's result (Ks, Q determined) to write a params file from."""
    return CalibrationResult(
        names=('ks_n_m2', 'q_n'), values={'ks_n_m2': 2.5e5, 'q_n': 0.9, 'cs_ns_m2': 9.6e4,
                                          'p_n': 0.29, 'preinsert_m': 0.005},
        prior={}, std={'ks_n_m2': 1.0, 'q_n': 0.01}, corr=None, held={}, rms_m=[],
        rms_prior_m=[], insertions=['x'], median_abs_m=[], n_samples=0, wall_s=0.0,
        cpu_s=0.0, builds=0, success=True, message='')


def test_model_params_file_steers_every_run_and_bad_files_are_refused(tmp_path, capsys):
    res = _fitted()
    path = tmp_path / 'calib.yaml'
    write_params_file(res, str(path))
    out = tmp_path / 'mp.json'
    assert evaluate.main(ARGS + ['--model-params', str(path), '--json', str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc['config']['model_params']['model_q_n'] == 0.9
    bad = tmp_path / 'bad.yaml'
    bad.write_text('nmpc:\n  ros__parameters: {period_s: 1.0}\n')
    with pytest.raises(SystemExit):
        evaluate.main(ARGS + ['--model-params', str(bad)])
    assert 'no model parameter' in capsys.readouterr().err


def test_the_params_files_tube_and_clearance_params_steer_as_the_node_would(tmp_path, capsys):
    # needle_calibrate --out writes the tube sized for the calibrated model into the nmpc
    # section; --model-params takes it as the nmpc node does, --clearance-param after it
    from needle_model.calibration import PredictionTube

    res = _fitted()
    path = tmp_path / 'calib.yaml'
    write_params_file(res, str(path), tube=PredictionTube(6e-5, 0.011, 2.0, 0.99, ()))
    assert evaluate.clearance_params_of_file(str(path)) == {
        'clearance_sigma0_m': 6e-5, 'clearance_sigma_per_m': 0.011}
    ap = evaluate.argparse.ArgumentParser()
    evaluate.add_calibration_arguments(ap)
    args = ap.parse_args(['--model-params', str(path), '--clearance-param',
                          'clearance_plan_k=2.5', 'clearance_stop_on_growth=false'])
    kw = evaluate.calibration_config(args)
    assert kw['clearance'] == {'clearance_sigma0_m': 6e-5, 'clearance_sigma_per_m': 0.011,
                               'clearance_plan_k': 2.5, 'clearance_stop_on_growth': False}
    hc = evaluate.HarnessConfig(**kw)
    # over the chain's own tube (the harness's default sensing is the ultrasound chain, k 1.25)
    assert (hc.clearance.sigma0_m, hc.clearance.sigma_per_m, hc.clearance.plan_k,
            hc.clearance.stop_on_growth, hc.clearance.k) == (6e-5, 0.011, 2.5, False, 1.25)
    tip = evaluate.HarnessConfig(**kw, sensing='tip', period_s=1.0)
    assert (tip.clearance.plan_k, tip.clearance.k) == (2.5, 2.0)  # the node's default k
    tip = evaluate.HarnessConfig(**kw, sensing='tip')  # at 0.5 s the tip chain's k is 1
    assert (tip.clearance.plan_k, tip.clearance.k) == (2.5, 1.0)
    # a run records the tube it steered with, and the oracle keeps the run's requirement
    out = tmp_path / 'cp.json'
    assert evaluate.main(['--scenario', 'obstacle', '--controller', 'nmpc', '--runs', '1',
                          '--seed', '3', '--plant', 'model', '--sensing', 'tip', '--period',
                          '1.0', '--workers', '1', '--no-progress', '--oracle',
                          '--clearance-param', 'clearance_required_m=0.0012',
                          'clearance_plan_k=2.5', '--json', str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc['config']['clearance'] == {'clearance_required_m': 0.0012,
                                          'clearance_plan_k': 2.5}
    run = doc['runs'][0]
    assert run['clearance_mm'] >= 1.2 - 1e-6 and run['oracle_clearance_mm'] >= 1.2 - 1e-6
    assert run['regret_mm'] >= -1e-6
    badfile = tmp_path / 'badtube.yaml'
    badfile.write_text(path.read_text().replace('clearance_sigma0_m: 6.0e-05',
                                                'clearance_sigma0_m: wide'))
    assert 'wide' in badfile.read_text()
    capsys.readouterr()
    with pytest.raises(SystemExit):  # the file's tube refused, naming the file and the value
        evaluate.main(ARGS + ['--model-params', str(badfile)])
    err = capsys.readouterr().err
    assert str(badfile) in err and "clearance_sigma0_m must be a number, got 'wide'" in err
    for bad, text in ((['clearance_plank=1'], "unknown clearance parameter 'clearance_plank'"),
                      (['clearance_k'], 'takes NAME=VALUE'),
                      (['clearance_k=3'], 'plan_k (2.0) must be >= k (3.0)'),
                      (['clearance_sigma0_m=5e-5', '--calibration', '2'],
                       'clearance_sigma0_m would be overwritten')):
        capsys.readouterr()
        with pytest.raises(SystemExit):  # refused before any run, naming what was wrong
            evaluate.main(ARGS + ['--clearance-param'] + bad)
        assert text in capsys.readouterr().err
