"""The four packages build with colcon (as on a normal Jazzy install) and install their nodes."""

import os
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NODES = {
    'needle_model': ['predictor'],
    'needle_tracking': ['us_ingest', 'tracker'],
    'needle_mpc': ['nmpc'],
    'needle_robot_sim': ['robot_driver', 'plant', 'us_sim'],
}


@pytest.mark.skipif(shutil.which('colcon') is None, reason='colcon not installed')
def test_colcon_build_installs_every_node(tmp_path) -> None:
    r = subprocess.run(
        ['colcon', 'build', '--base-paths', os.path.join(ROOT, 'ros2_ws', 'src'),
         '--build-base', str(tmp_path / 'build'), '--install-base', str(tmp_path / 'install')],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert '4 packages finished' in r.stdout
    for pkg, nodes in NODES.items():
        base = tmp_path / 'install' / pkg
        marker = base / 'share' / 'ament_index' / 'resource_index' / 'packages' / pkg
        assert marker.exists(), marker
        assert (base / 'share' / pkg / 'package.xml').exists()
        for node in nodes:
            assert (base / 'lib' / pkg / node).exists(), (pkg, node)
