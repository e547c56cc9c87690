"""The reachability oracle: exact on the model plant, a plant-evaluated search on the FE plant."""

import itertools
import math

import numpy as np
import pytest

from needle_evaluation import evaluate
from needle_evaluation.oracle import (
    check_not_beaten,
    fe_oracle,
    model_oracle,
    OracleConfig,
    OracleResult,
    PlantRunner,
)
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.controller import advance_path, scenario
from needle_mpc.trajectories import Obstacle
from needle_sim.plant import Plant, PlantConfig

pytestmark = pytest.mark.core

OPTIONS = ModelOptions(n_modes=4, step_m=5e-4)


def test_the_model_plant_oracle_is_the_brute_force_optimum():
    # a coarse grid and U_max 2 so that every schedule can be predicted one by one
    params = NeedleParams().replace(q_n=0.798 * 1.1, ks_n_m2=3.2e5 * 0.9)
    _pc, desired, ob = scenario('II')
    cfg = OracleConfig(u_max=2, grid_m=6e-3)
    res = model_oracle(params, desired, ob, config=cfg, model_options=OPTIONS)
    assert res.method == 'superposition'
    model = MechanicsModel(params, OPTIONS)
    grid = np.arange(1, 24) * 6e-3
    best = math.inf
    for m in range(3):
        for flips in itertools.combinations(grid, m):
            _s, d, y = advance_path(model, model.initial_state(), 0.14, 2e-3, list(flips))
            if ob.clearance_m(d, y) >= 1e-3:
                best = min(best, abs(y[-1] - desired.target[1]))
    assert res.error_m == pytest.approx(best, abs=1e-9)
    assert res.clearance_m >= 1e-3


def test_the_regret_split_is_the_certified_optimum_at_the_runs_own_clearance():
    # a run that kept more than the required clearance: the exact optimum under 1.3 mm, as
    # its schedule; the split's oracle is the brute-force optimum under the run's clearance
    params = NeedleParams().replace(q_n=0.798 * 1.1, ks_n_m2=3.2e5 * 0.9)
    _pc, desired, ob = scenario('II')
    cfg = OracleConfig(u_max=2, grid_m=6e-3)
    wide = model_oracle(params, desired, ob, config=OracleConfig(u_max=2, grid_m=6e-3,
                                                                   required_m=1.3e-3),
                        model_options=OPTIONS)
    run_clear = wide.clearance_m
    assert run_clear >= 1.3e-3
    plain = model_oracle(params, desired, ob, run_flips_m=list(wide.flips_m), config=cfg,
                         model_options=OPTIONS)
    res = model_oracle(params, desired, ob, run_flips_m=list(wide.flips_m), config=cfg,
                       model_options=OPTIONS, split_at_m=run_clear)
    assert (res.error_m, res.flips_m) == (plain.error_m, plain.flips_m)  # the oracle unchanged
    assert plain.at_clearance is None and res.at_required_m <= run_clear
    assert res.at_required_m >= run_clear - 1.01e-6  # floored to 1 um
    model = MechanicsModel(params, OPTIONS)
    best = math.inf
    for m in range(3):
        for flips in itertools.combinations(np.arange(1, 24) * 6e-3, m):
            _s, d, y = advance_path(model, model.initial_state(), 0.14, 2e-3, list(flips))
            if ob.clearance_m(d, y) >= res.at_required_m:
                best = min(best, abs(y[-1] - desired.target[1]))
    at = res.at_clearance
    assert at.error_m == pytest.approx(best, abs=1e-9)
    # the run's own schedule is feasible under its clearance: control >= 0, margin >= 0
    assert res.error_m <= at.error_m <= res.replay.error_m + 1e-12
    assert at.error_m > res.error_m  # 0.3 mm more clearance costs reach on this tissue
    summary = res.summary()
    assert summary['oracle_at_clearance_mm'] == pytest.approx(at.error_m * 1e3)
    assert summary['oracle_split_required_mm'] == pytest.approx(res.at_required_m * 1e3)
    # a run that passed closer than required gets no split
    close = model_oracle(params, desired, ob, run_flips_m=list(wide.flips_m), config=cfg,
                         model_options=OPTIONS, split_at_m=0.9e-3)
    assert close.at_clearance is None and close.summary()['oracle_at_clearance_mm'] is None


def test_a_run_that_ends_below_its_oracle_is_flagged():
    orc = OracleResult(2e-3, (0.04,), 1.1e-3, 'search', 3, 0.0)
    assert check_not_beaten(2.1e-3, 1.2e-3, orc)
    assert not check_not_beaten(1.5e-3, 1.2e-3, orc)  # kept the clearance, beat the oracle
    assert check_not_beaten(1.5e-3, 0.9e-3, orc)  # passed too close: not held to it
    assert check_not_beaten(1.5e-3, 1.2e-3, orc, completed=False)  # stopped early


def test_the_plant_runner_resumes_exactly_and_matches_a_fresh_plant():
    cfg = PlantConfig()
    runner = PlantRunner(cfg, 4, 2e-3, 0.15, 5e-3, 0.03, snapshot_every_m=2e-3)
    d1, y1 = runner.run([0.012, 0.02])
    d2, y2 = runner.run([0.012, 0.024])  # resumes after the shared first flip
    steps_second = runner.steps - int(round((0.03 - 0.005) / 1e-4))
    assert steps_second < int(round((0.03 - 0.012) / 1e-4)) + 1
    fresh = PlantRunner(cfg, 4, 2e-3, 0.15, 5e-3, 0.03)
    d3, y3 = fresh.run([0.012, 0.024])
    assert np.array_equal(d2, d3) and np.array_equal(y2, y3)
    assert np.array_equal(d1[:d3.size], d3[:d1.size]) and not np.array_equal(y1, y3)
    # the same actuation as stepping a Plant by hand: the hand insertion, then the flip
    p = Plant(cfg, seed=4)
    for k in range(1, 51):
        p.step(0.05, 5e-3 * k / 50, 0.0)
    angle = 0.0
    for k in range(1, 251):
        t = 2.5 + 0.05 * k
        a = min(max((t - 0.012 / 2e-3) / 0.15, 0.0), 1.0) * math.pi
        a -= min(max((t - 0.024 / 2e-3) / 0.15, 0.0), 1.0) * math.pi
        angle = a
        p.step(0.05, 5e-3 + 1e-4 * k, angle)
    assert float(p.tip()[1]) == pytest.approx(float(y3[-1]), abs=1e-12)


def test_the_fe_oracle_is_never_above_the_replayed_run_and_uses_the_plant():
    # a short insertion past a small obstacle, a small budget: its mechanics, not its quality
    ob = Obstacle(0.015, -1.5e-3, 3e-4)
    _pc, desired, _ = scenario('II', obstacle=ob, target_depth_m=0.025)
    cfg = OracleConfig(u_max=2, iterations=1, max_sims=5, polish_moves_m=(1e-3,))
    res = fe_oracle(7, desired, ob, depth_end_m=0.025, run_flips_m=[0.008], config=cfg)
    assert res.method == 'search' and res.replay is not None and res.sims <= 5
    # the split searches again under the run's clearance; the oracle itself is unchanged
    split = fe_oracle(7, desired, ob, depth_end_m=0.025, run_flips_m=[0.008], config=cfg,
                      split_at_m=1.2e-3)
    assert (split.error_m, split.flips_m, split.clearance_m) == (
        res.error_m, res.flips_m, res.clearance_m)
    if split.at_clearance is not None:
        req = split.at_required_m
        assert cfg.required_m <= req <= min(1.2e-3, split.replay.clearance_m)
        assert split.at_clearance.sims <= 5
        assert split.summary()['oracle_split_sims'] == split.at_clearance.sims
        assert split.sims == res.sims  # the oracle's own count: the first search only
        assert split.at_clearance.error_m >= res.error_m
        assert split.at_clearance.clearance_m >= req
        assert split.at_clearance.error_m <= split.replay.error_m  # the replay is a candidate
    else:
        assert split.replay.clearance_m < cfg.required_m
    assert res.replay.flips_m == (0.008,)
    feasible = [c for c in res.candidates if c.clearance_m >= 1e-3]
    assert res.error_m == min(c.error_m for c in feasible)
    if res.replay.clearance_m >= 1e-3:
        assert res.error_m <= res.replay.error_m
    # the best schedule's figures are the plant's
    d, y = PlantRunner(PlantConfig(), 7, 2e-3, 0.15, 5e-3, 0.025).run(res.flips_m)
    assert math.hypot(d[-1] - 0.025, y[-1] - desired.target[1]) == pytest.approx(res.error_m)
    assert ob.clearance_m(d, y) == pytest.approx(res.clearance_m)


def test_evaluate_oracle_columns_on_the_model_plant(tmp_path, capsys):
    out = tmp_path / 'eval.json'
    rc = evaluate.main(['--scenario', 'obstacle', '--controller', 'nmpc', '--runs', '1',
                        '--seed', '910990', '--plant', 'model', '--sensing', 'tip',
                        '--period', '2.0', '--workers', '1', '--no-progress', '--oracle',
                        '--json', str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert 'regret' in text and 'oracle' in text
    import json
    doc = json.loads(out.read_text())
    run = doc['runs'][0]
    assert run['oracle_method'] == 'superposition'
    assert run['regret_mm'] == pytest.approx(run['error_mm'] - run['oracle_error_mm'])
    assert run['oracle_ok'] is True and run['oracle_clearance_mm'] >= 1.0
    if run['clearance_mm'] >= 1.0 and run['stopped_at_mm'] is None:
        assert run['regret_mm'] >= -1e-6  # no run beats its certified oracle
        # the split: control + margin, both certified on the model plant
        assert run['regret_control_mm'] + run['regret_margin_mm'] == pytest.approx(
            run['regret_mm'])
        assert run['regret_control_mm'] >= -1e-6 and run['regret_margin_mm'] >= -1e-9
        assert run['oracle_split_required_mm'] <= run['clearance_mm'] + 1e-9
        assert 'control' in text and 'margin' in text
    s = doc['summary'][0]
    assert s['oracle_mean_mm'] == pytest.approx(run['oracle_error_mm'])
    assert s['regret_median_mm'] == pytest.approx(run['regret_mm'])
    assert s['oracle_beaten'] == 0 and doc['config']['oracle'] is True
    if run['regret_control_mm'] is not None:
        assert s['regret_control_median_mm'] == pytest.approx(run['regret_control_mm'])
        assert s['regret_margin_median_mm'] == pytest.approx(run['regret_margin_mm'])


def test_the_oracle_runs_in_the_runs_dask_task_with_the_local_figures():
    from distributed import Client, LocalCluster

    from needle_evaluation.executors import DaskExecutor, LocalExecutor

    cfg = {'plant': 'model', 'sensing': 'tip', 'max_depth_m': 0.03, 'period_s': 1.0}
    args = (['obstacle'], ['nmpc'], 1, 930990, cfg)
    local = evaluate.evaluate(*args, progress=False, executor=LocalExecutor(1), oracle=True)
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                           dashboard_address=None)
    try:
        with Client(cluster) as client:
            dask = evaluate.evaluate(*args, progress=False, oracle=True,
                                     executor=DaskExecutor(client=client))
    finally:
        cluster.close()
    keys = ('oracle_error_mm', 'oracle_flips_mm', 'regret_mm', 'oracle_ok', 'error_mm',
            'regret_control_mm', 'regret_margin_mm')
    assert [{k: r[k] for k in keys} for r in dask['runs']] == [
        {k: r[k] for k in keys} for r in local['runs']]
    assert dask['runs'][0]['oracle_error_mm'] is not None
