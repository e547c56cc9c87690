"""needle_calibrate on bags of in-process calibration insertions (the 'model' plant, tip chain)."""

from dataclasses import replace

import numpy as np
import pytest

from needle_evaluation.calibration import load_protocol, run_protocol, synthesize_joints
from needle_evaluation.harness import HarnessConfig, write_bag
from needle_model.calibration import load_params_file
from needle_model.params import NeedleParams
from needle_tools import calibrate

pytestmark = pytest.mark.core

SEED = 5


def _bags(tmp_path, schedules, joints: bool = True, depth: float = 0.14) -> list:
    cfg = HarnessConfig(plant='model', sensing='tip', period_s=0.5, max_depth_m=depth)
    out = []
    for k, res in enumerate(run_protocol(SEED, schedules, cfg)):
        if joints:
            res.joints_m = synthesize_joints(res)
        bag = tmp_path / f'ins{k}' / 'bag'
        write_bag(res, bag)
        out.append(bag)
    return out


def test_calibrate_bags_recovers_the_model_plant_and_writes_the_params_file(
        tmp_path, capsys) -> None:
    schedules = load_protocol().take(3)
    assert schedules[0] == () and len(schedules[2]) == 2
    bags = _bags(tmp_path, schedules)
    out, png = tmp_path / 'calib.yaml', tmp_path / 'fit.png'
    # the 'model' plant is the 4-mode mechanics model: fit that model (default: 8 modes)
    assert calibrate.main([str(b) for b in bags] + ['--out', str(out), '--plot', str(png),
                                                    '--no-loo', '--modes', '4']) == 0
    text = capsys.readouterr().out
    assert 'correlation of the estimates' in text and 'wrote' in text
    params, options = load_params_file(str(out))
    # the 'model' plant's factors: the tip chain's first draws of its seeded generator (the
    # plumbing check: the 3 % recovery is test_calibration's; here the plant's own Cs and P
    # are off Table 1 too, and P is held)
    f = np.random.default_rng(SEED).uniform(0.75, 1.25, 4)
    nominal = NeedleParams()
    assert params.ks_n_m2 == pytest.approx(nominal.ks_n_m2 * f[0], rel=0.05)
    assert params.q_n == pytest.approx(nominal.q_n * f[2], rel=0.05)
    assert options.preinsert_m == pytest.approx(0.005, rel=0.05)
    assert options.n_modes == 4  # model_n_modes: the model the controller loads
    assert options.reinit == 'paper'  # model_reinit (--reinit observer: the observer)
    assert png.stat().st_size > 10_000


def test_bags_without_joints_or_too_short_are_refused_in_one_line(tmp_path, capsys) -> None:
    no_joints = _bags(tmp_path / 'a', [()], joints=False)
    short = _bags(tmp_path / 'b', [()], depth=0.012)
    assert calibrate.main([str(no_joints[0]), str(short[0])]) == 2
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    assert 'refused: no robot/joint_states' in lines[0]
    assert 'refused: too short' in lines[1]


def test_truth_reads_sim_tip_truth(tmp_path) -> None:
    bag = _bags(tmp_path, [(0.06,)])[0]
    ins = calibrate.read_bag(bag, truth=True)
    assert ins.flips_m == pytest.approx((0.06,), abs=1e-3)
    assert ins.depth_end_m == pytest.approx(0.14, abs=1e-3)
    assert replace(ins, name='x').name == 'x'
