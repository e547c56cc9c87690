"""
Every package builds with colcon (as on a normal Jazzy install) and installs its executables.

Each node and each tool is a console script under ``lib/<package>/`` (what ``ros2 run`` finds),
the scenario files are installed under ``share/needle_bringup/config/scenarios`` and found
through the ament index of the install, and every package declares what it imports.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros2_ws' / 'src'
EXECUTABLES = {
    'needle_common': [],
    'needle_model': ['predictor'],
    'needle_tracking': ['us_ingest', 'tracker'],
    'needle_mpc': ['nmpc'],
    'needle_robot': ['robot_driver'],
    'needle_sim': ['plant', 'us_sim'],
    'needle_tools': ['needle_bag', 'needle_replay', 'needle_echo', 'needle_latency',
                     'needle_report', 'needle_ros'],
    'needle_viz': ['viz'],
    'needle_bringup': ['needle_launch', 'needle_soak'],
    'needle_evaluation': ['needle_evaluate', 'needle_sim_loop', 'needle_eval_tracker'],
}


def test_every_package_is_listed() -> None:
    assert sorted(p.name for p in SRC.iterdir() if (p / 'package.xml').exists()) == sorted(
        EXECUTABLES)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which('colcon') is None, reason='colcon not installed')
def test_colcon_build_installs_every_node_tool_and_scenario(tmp_path: Path) -> None:
    install = tmp_path / 'install'
    r = subprocess.run(
        ['colcon', 'build', '--base-paths', str(SRC), '--build-base', str(tmp_path / 'build'),
         '--install-base', str(install)],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert f'{len(EXECUTABLES)} packages finished' in r.stdout
    for pkg, executables in EXECUTABLES.items():
        base = install / pkg
        marker = base / 'share' / 'ament_index' / 'resource_index' / 'packages' / pkg
        assert marker.exists(), marker
        assert (base / 'share' / pkg / 'package.xml').exists()
        for exe in executables:
            assert (base / 'lib' / pkg / exe).exists(), (pkg, exe)
    scenarios = install / 'needle_bringup' / 'share' / 'needle_bringup' / 'config' / 'scenarios'
    assert sorted(p.name for p in scenarios.glob('*.yaml')) == sorted(
        p.name for p in (SRC / 'needle_bringup' / 'config' / 'scenarios').glob('*.yaml'))
    # the installed modules (first on the path) find the installed scenarios by the index
    prefixes = [str(install / p) for p in EXECUTABLES]
    site = sorted(str(s) for s in install.glob('*/lib/python3*/site-packages'))
    env = dict(os.environ, AMENT_PREFIX_PATH=os.pathsep.join(prefixes),
               PYTHONPATH=os.pathsep.join(site))
    code = ('import needle_bringup.scenarios as s, sys; '
            'sys.stdout.write(s.__file__ + "\\n" + str(s.scenario_path("obstacle")))')
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    module, found = out.stdout.split('\n')
    assert Path(module).is_relative_to(install), module
    assert Path(found) == scenarios / 'obstacle.yaml'
    # the launcher's declared-parameter table is a data file of the install, found the same way
    code = ('import needle_bringup.launcher as m, sys; '
            "sys.stdout.write(str(len(m.declared_table()['robot_driver']['parameters'])))")
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) > 30
    assert (scenarios.parent / 'declared_parameters.json').exists()
