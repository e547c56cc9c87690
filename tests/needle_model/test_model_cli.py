"""The acceptance interface: python -m needle_model predict ... prints one JSON object."""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.core

ENV = dict(os.environ)


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'needle_model', 'predict', *args],
                          capture_output=True, text=True, env=ENV, timeout=120)


def test_predict_json() -> None:
    r = run('--depth', '0.135', '--speed', '0.005', '--rotations', '0.04', '0.08')
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert len(out['depth_m']) == len(out['tip_deflection_m']) > 100
    # the default: a fresh insertion from the 5 mm pre-insertion, material-rate damping
    assert out['damping'] == 'material' and out['start'] == 'preinserted'
    assert out['depth_m'][0] == out['start_depth_m'] == 0.005
    assert out['tip_deflection_m'][0] == 0.0 and out['depth_m'][-1] == pytest.approx(0.135)
    assert out['final_tip_deflection_m'] == out['tip_deflection_m'][-1]
    r0 = run('--depth', '0.135', '--speed', '0.005', '--rotations')
    assert r0.returncode == 0, r0.stderr
    assert json.loads(r0.stdout)['final_tip_deflection_m'] > out['final_tip_deflection_m'] > 0


def test_physics_options() -> None:
    base = ('--depth', '0.135', '--speed', '0.005', '--rotations', '0.04', '0.08')
    default = json.loads(run(*base).stdout)['final_tip_deflection_m']
    literal = run(*base, '--damping', 'needle_frame', '--start', 'ramp')
    assert literal.returncode == 0, literal.stderr
    out = json.loads(literal.stdout)
    assert out['damping'] == 'needle_frame' and out['start'] == 'ramp'
    assert out['depth_m'][0] == 0.0 and out['final_tip_deflection_m'] != default
    deeper = json.loads(run(*base, '--preinsert', '0.01').stdout)
    assert deeper['depth_m'][0] == pytest.approx(0.01)
    bad = run(*base, '--damping', 'tissue')
    assert bad.returncode == 2 and 'invalid choice' in bad.stderr


def test_reinit_options_and_kinematic(tmp_path) -> None:
    cp = tmp_path / 'cp.csv'
    cp.write_text('depth_m,deflection_m\n0,0\n0.02,0.0004\n0.04,0.0012\n')
    yml = tmp_path / 'p.yaml'
    yml.write_text('ks_n_m2: 2.5e5\n')
    r = run('--depth', '0.1', '--speed', '0.002', '--rotations', '0.06', '--d0', '0.04',
            '--w0', '0.0012', '--cutting-path', str(cp), '--params', str(yml))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out['depth_m'][0] == pytest.approx(0.04)
    assert out['tip_deflection_m'][0] == pytest.approx(0.0012)
    assert out['params']['ks_n_m2'] == 2.5e5
    k = run('--depth', '0.1', '--model', 'kinematic', '--rotations', '0.05')
    assert k.returncode == 0, k.stderr
    assert json.loads(k.stdout)['model'] == 'kinematic'


@pytest.mark.parametrize('args,message', [
    (('--depth', '0.135', '--speed', 'nan'), 'speed_mps must be finite'),
    (('--depth', '0.5'), 'depth_end_m'),
    (('--depth', '0.1', '--w0', '0.001'), 'positive --d0'),
])
def test_errors_are_clear(args: tuple, message: str) -> None:
    r = run(*args)
    assert r.returncode == 2
    assert message in r.stderr and 'Traceback' not in r.stderr


def test_help_states_sign_convention_and_physics_options() -> None:
    r = run('--help')
    text = ' '.join(r.stdout.split())
    assert r.returncode == 0 and 'positive deflection is the direction the needle bends' in text
    assert '--damping {material,needle_frame}' in text and 'material (default)' in text
    assert '--start {preinserted,ramp,zero}' in text and 'preinserted (default)' in text
