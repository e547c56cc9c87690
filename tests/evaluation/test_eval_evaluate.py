"""scripts/evaluate.py: the JSON schema and the Table 3 summary on a tiny run."""

import json

import numpy as np
import pytest

from needle_evaluation import evaluate

pytestmark = pytest.mark.core


def test_tiny_evaluation_json_schema(tmp_path, capsys):
    out = tmp_path / 'eval.json'
    # 'II': the paper's name of the obstacle scenario, an alias
    rc = evaluate.main(['--scenario', 'II', '--controller', 'none', 'nmpc',
                        '--runs', '2', '--seed', '5', '--depth', '0.012', '--frame-rate', '5',
                        '--joint-dt', '0.02', '--robot-rate', '500', '--workers', '1',
                        '--no-progress', '--json', str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert 'paper T3' in text and 'e_mean' in text and f'wrote {out}' in text
    doc = json.loads(out.read_text())
    assert set(doc) >= {'config', 'summary', 'runs', 'paper_table3'}
    assert doc['config']['runs'] == 2 and doc['config']['frame_rate_hz'] == 5.0
    assert len(doc['runs']) == 4
    assert sorted({r['seed'] for r in doc['runs']}) == [5, 6]
    assert len(doc['summary']) == 2
    for s in doc['summary']:
        for key in ('e_max_mm', 'e_mean_mm', 'e_std_mm', 'rotations_max', 'clearance_min_mm'):
            assert key in s
        runs = [r for r in doc['runs'] if r['scenario_name'] == s['scenario']
                and r['controller'] == s['controller']]
        err = np.array([r['error_mm'] for r in runs])
        assert s['runs'] == 2 and s['scenario'] == 'obstacle'
        assert all(r['scenario'] == 'obstacle' and r['paper_scenario'] == 'II' for r in runs)
        assert s['e_max_mm'] == pytest.approx(err.max())
        assert s['e_mean_mm'] == pytest.approx(err.mean())
        assert s['e_std_mm'] == pytest.approx(err.std(ddof=1))
        assert s['rotations_max'] == max(r['rotations'] for r in runs)
        if s['scenario'] == 'obstacle':
            # the 12 mm runs never reach the obstacle at 70 mm (radius 2 mm)
            assert s['clearance_min_mm'] == pytest.approx(
                min(r['clearance_mm'] for r in runs))
            assert s['clearance_min_mm'] > 50.0
        else:
            assert s['clearance_min_mm'] is None
        if s['controller'] == 'none':
            assert s['rotations_max'] == 0
    assert not (tmp_path / 'eval.partial.json').exists() or json.loads(
        (tmp_path / 'eval.partial.json').read_text())['partial'] is True


def test_summarise_matches_numpy():
    runs = [{'error_mm': e, 'rotations': k, 'clearance_mm': c, 'late_flips': 0,
             'lost_episodes': 1, 'tracking_rms_mm': 0.03, 'halts': 0, 'wall_s': 1.0,
             'completed': True}
            for e, k, c in ((0.2, 3, 1.5), (0.6, 5, 0.9), (0.4, 4, 1.2))]
    s = evaluate.summarise(runs)
    assert s['e_max_mm'] == pytest.approx(0.6)
    assert s['e_mean_mm'] == pytest.approx(0.4)
    assert s['e_std_mm'] == pytest.approx(np.std([0.2, 0.6, 0.4], ddof=1))
    assert s['rotations_max'] == 5 and s['clearance_min_mm'] == pytest.approx(0.9)
    assert s['clearance_below_1mm'] == 1 and s['lost_episodes'] == 3
    table = evaluate.format_table([{'scenario': 'obstacle', 'controller': 'nmpc', **s}])
    assert '2.85' in table and '1.40' in table and '0.60' in table


@pytest.mark.parametrize('flags, effects', [
    ([], ['stiffening', 'torsion', 'inclusions']),
    (['--no-torsion'], ['stiffening', 'inclusions']),
    (['--no-stiffening', '--no-inclusions'], ['torsion']),
    (['--twin'], []),
])
def test_the_plant_effects_are_chosen_by_flags_and_recorded(tmp_path, capsys, flags, effects):
    out = tmp_path / 'eval.json'
    rc = evaluate.main(['--scenario', 'I', '--controller', 'none', '--runs', '1',
                        '--depth', '0.012', '--frame-rate', '5', '--joint-dt', '0.02',
                        '--robot-rate', '500', '--workers', '1', '--no-progress',
                        '--json', str(out), *flags])
    assert rc == 0
    assert ('plant effects ' + (' '.join(effects) if effects else 'none (twin)')
            in capsys.readouterr().out)
    assert json.loads(out.read_text())['config']['plant_effects'] == effects


def test_the_plant_effects_change_the_run_and_bad_names_are_refused():
    from needle_evaluation.harness import HarnessConfig, run

    kw = dict(sensing='tip', period_s=1.0, max_depth_m=0.05)
    twin = run('straight', 'none', 3, HarnessConfig(plant_effects=(), **kw))
    indep = run('straight', 'none', 3, HarnessConfig(**kw))
    assert twin.final_error_m != indep.final_error_m
    with pytest.raises(ValueError, match="plant_effects must be distinct names of .*'creep'"):
        HarnessConfig(plant_effects=('creep',))
