"""
Parameters checked, layered and documented; a node's one-line refusal; a quiet closed pipe.

The launcher's checks, params files, the scenario geometry, the nodes' one-line refusals, the
generated docs/parameters.md, and a tool's quiet end on a closed pipe.

Every mistake of issue 14 gets its exact message: a typo in a parameter name (``--set`` and a
scenario file), a typo in a node name, a geometry given twice and contradicting, a params file
with a string for a double, an out-of-range value, an unknown choice.
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import pytest
import yaml

from needle_bringup.launcher import (
    check_geometry,
    check_parameters,
    check_pixel_size,
    load_scenario,
    merge_params_file,
    NODE_MODULES,
    record_args,
)
from needle_bringup.param_table import outputs
from needle_bringup.scenarios import scenario_path
from needle_common.geometry import PARAMETERS as GEOMETRY_PARAMETERS

pytestmark = pytest.mark.node

ROOT = Path(__file__).resolve().parents[2]


def test_generated_parameter_table_and_docs_are_fresh() -> None:
    """Regenerate from the live descriptors: docs/parameters.md and the table are current."""
    for path, text in outputs(ROOT).items():
        assert path.read_text() == text, (
            f'{path.relative_to(ROOT)} is stale: run python scripts/gen_parameters.py')
    docs = (ROOT / 'docs' / 'parameters.md').read_text()
    assert ('| period_s | double | 0.5 | [0.01, 30] | s | solve period (read-only) |'
            in docs)


def test_every_node_declares_the_geometry_the_same_way() -> None:
    """The nmpc, viz and igtl_sink take the geometry keys with one description and one range."""
    table = json.loads((ROOT / 'ros2_ws/src/needle_bringup/config/declared_parameters.json')
                       .read_text())
    for key, (desc, lo, hi, units) in GEOMETRY_PARAMETERS.items():
        rows = {node: {f: t['parameters'][key][f] for f in ('description', 'range', 'units',
                                                             'read_only', 'type')}
                for node, t in table.items() if key in t['parameters']}
        assert set(rows) == {'nmpc', 'viz', 'igtl_sink'}, key
        assert len({json.dumps(r, sort_keys=True) for r in rows.values()}) == 1, (key, rows)
        row = rows['nmpc']
        assert row['description'].startswith(desc) and row['read_only'], (key, row)
        assert row['units'] == units, (key, row)
        assert row['range'] == ([lo, hi] if lo is not None else None), (key, row)


def _launch(*args: str, tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'needle_bringup.launcher', *args,
                           '--runs-dir', str(tmp_path / 'runs')], capture_output=True,
                          text=True, timeout=120, env=os.environ)


@pytest.mark.parametrize('args, message', [
    (['--set', 'nmpc.perod_s=0.1'],
     "launch: unknown parameter 'nmpc.perod_s': nmpc declares no 'perod_s' "
     "(nearest declared: 'period_s')"),
    (['--set', 'nmcp.period_s=0.1'],
     "launch: unknown node 'nmcp' (parameters period_s) (nearest node: 'nmpc'); nodes: "
     'us_sim, plant, robot_driver, us_ingest, tracker, predictor, nmpc, viz, igtl_source, '
     'igtl_sink, video_source'),
    (['--set', '/**.insertion_sped_mps=0.003'],
     "launch: unknown parameter '/**.insertion_sped_mps': no node declares "
     "'insertion_sped_mps' (nearest declared: 'insertion_speed_mps')"),
    (['--set', 'nmpc.target_m=[0.1, 0.0]'],
     'launch: nmpc.target_m: give the scenario geometry once, in /**.target_m '
     '(needle_common.geometry; the desired path is derived from it)'),
])
def test_the_launcher_refuses_unknown_keys_naming_the_nearest(args, message, tmp_path) -> None:
    out = _launch('--scenario', 'obstacle', *args, tmp_path=tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip() == message
    assert not (tmp_path / 'runs').exists()  # nothing started


def test_a_scenario_file_and_a_params_file_are_checked_too(tmp_path) -> None:
    data = yaml.safe_load(scenario_path('straight').read_text())
    data['tracker']['ros__parameters']['roi_sise'] = 75
    bad = tmp_path / 'typo.yaml'
    bad.write_text(yaml.safe_dump(data))
    out = _launch('--scenario', str(bad), tmp_path=tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip() == ("launch: unknown parameter 'tracker.roi_sise': tracker "
                                  "declares no 'roi_sise' (nearest declared: 'roi_size')")
    pf = tmp_path / 'over.yaml'
    pf.write_text('/nmpc:\n  ros__parameters:\n    u_maxx: 2\n')
    out = _launch('--scenario', 'straight', '--params-file', str(pf), tmp_path=tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip() == ("launch: unknown parameter 'nmpc.u_maxx': nmpc declares no "
                                  "'u_maxx' (nearest declared: 'u_max')")


def test_params_files_layer_over_the_scenario_and_the_geometry_is_given_once(tmp_path) -> None:
    _, params = load_scenario(scenario_path('obstacle'))
    assert 'obstacle_distance_m' not in params['nmpc']['ros__parameters']  # given once: /**
    pf = tmp_path / 'over.yaml'
    pf.write_text('/**:\n  ros__parameters:\n    target_m: [0.12, 0.001]\n'
                  '/nmpc:\n  ros__parameters:\n    period_s: 0.2\n'
                  '/ns/tracker:\n  ros__parameters:\n    roi_size: 61\n')
    merge_params_file(params, pf)
    geo = check_geometry(params)  # needle_common.geometry: no key renamed, the path derived
    nmpc = params['nmpc']['ros__parameters']
    assert (nmpc['period_s'], nmpc['u_max']) == (0.2, 3)  # layered: the rest stays
    assert geo.target_m == (0.12, 0.001) and geo.obstacle_center_m == (0.07, 0.0)
    c = geo.path_coeffs  # the cubic: at the target, apex 3 mm from the centroid at 70 mm
    assert sum(ci * 0.12 ** i for i, ci in enumerate(c)) == pytest.approx(0.001, abs=1e-12)
    assert sum(ci * 0.07 ** i for i, ci in enumerate(c)) == pytest.approx(0.003, abs=1e-12)
    assert params['tracker']['ros__parameters']['roi_size'] == 61
    assert check_parameters(params, dict(NODE_MODULES)) == []
    for name in ('straight', 'obstacle', 'custom_example', 'calibration'):
        _, p = load_scenario(scenario_path(name))
        check_geometry(p)
        assert check_parameters(p, dict(NODE_MODULES)) == [], name
    with pytest.raises(ValueError, match=r'/\*\*\.desired_path_coeffs: the desired path is '):
        check_geometry({'/**': {'ros__parameters': {'desired_path_coeffs': [0.0]}}})
    with pytest.raises(ValueError, match='nmpc.obstacle_distance_m: give the scenario geometry'):
        check_geometry({'nmpc': {'ros__parameters': {'obstacle_distance_m': 0.004}}})


def test_the_image_nodes_agree_on_the_pixel_size_or_the_launch_is_refused() -> None:
    """Source, tracker and viz must use one pixel size: sensor_msgs/Image cannot carry it."""
    for name in ('straight', 'obstacle', 'custom_example', 'calibration', 'igtl', 'igtl_robot'):
        launcher, p = load_scenario(scenario_path(name))
        nodes = list(launcher.get('nodes') or NODE_MODULES)
        assert check_pixel_size(nodes + ['viz'], p) == pytest.approx(6.3e-5), name
    _, p = load_scenario(scenario_path('igtl'))
    p['tracker']['ros__parameters']['pixel_size_m'] = 1e-4  # a new probe, set on one node
    with pytest.raises(ValueError) as err:
        check_pixel_size(['igtl_source', 'us_ingest', 'tracker', 'igtl_sink'], p)
    assert str(err.value) == (
        'pixel_size_m differs between the image nodes: igtl_source 6.3e-05 m '
        '(igtl_source.pixel_size_m), tracker 0.0001 m (tracker.pixel_size_m); one image, one '
        'pixel size: give it once, in /**.pixel_size_m')
    # given once in /**: every node takes it; the viz node, not given one, takes the tracker's
    p = {'/**': {'ros__parameters': {'pixel_size_m': 1e-4}}, 'us_sim': {'ros__parameters': {}}}
    assert check_pixel_size(['us_sim', 'tracker', 'viz'], p) == 1e-4
    p = {'tracker': {'ros__parameters': {'pixel_size_m': 8e-5}},
         'us_ingest': {'ros__parameters': {'source': 'file', 'pixel_size_m': 8e-5}}}
    assert check_pixel_size(['us_ingest', 'tracker', 'viz'], p) == 8e-5
    assert p['viz']['ros__parameters']['pixel_size_m'] == 8e-5
    p['viz']['ros__parameters']['pixel_size_m'] = 6.3e-5  # given, and different: refused
    with pytest.raises(ValueError, match=r'viz 6.3e-05 m \(viz.pixel_size_m\)'):
        check_pixel_size(['us_ingest', 'tracker', 'viz'], p)
    assert check_pixel_size(['robot_driver', 'plant'], {}) is None


def test_recording_namespace_and_ros_args_reach_the_processes(tmp_path) -> None:
    from dataclasses import replace

    from needle_bringup.launcher import LaunchConfig, namespace_args, node_ros_args

    cfg = LaunchConfig(scenario='x', nodes=('us_sim', 'us_ingest', 'tracker'),
                       modules=dict(NODE_MODULES),
                       record_options=('--exclude', '^/sim/', '--compression', 'lz4',
                                       '--max-bag-duration', '10.0'),
                       namespace='lab1', ros_args=('--ros-args', '--log-level', 'debug'))
    assert record_args(cfg) == ['--exclude', '(?:^/us/image_raw$)|(?:^/sim/)', '--compression',
                                'lz4', '--max-bag-duration', '10.0', '--namespace', 'lab1']
    assert record_args(replace(cfg, record_raw_images=True, namespace='')) == [
        '--exclude', '^/sim/', '--compression', 'lz4', '--max-bag-duration', '10.0']
    # without the simulator (a real probe): raw frames only where they differ
    assert record_args(replace(cfg, nodes=('us_ingest', 'tracker'), namespace='')) == [
        '--dedupe-raw', '/us/image_raw:/us/image', '--exclude', '^/sim/', '--compression', 'lz4',
        '--max-bag-duration', '10.0']
    assert namespace_args('lab1') == ['-r', '__ns:=/lab1'] and namespace_args('') == []
    assert node_ros_args(cfg) == ['--log-level', 'debug']


BAD_TYPE = 'tracker:\n  ros__parameters:\n    min_confidence: high\n'


@pytest.mark.parametrize('module, ros_args, line', [
    ('needle_tracking.tracker_node', ['--params-file', '{bad}'],
     "error: tracker: parameter 'min_confidence' = 'high' (string) refused: expected a double "
     'in [0, 1]'),
    ('needle_mpc.nmpc_node', ['-p', 'period_s:=100.0'],
     "error: nmpc: parameter 'period_s' = 100.0 (double) refused: expected a double in "
     '[0.01, 30] s'),
    ('needle_mpc.nmpc_node', ['-p', 'solver:=fast'],
     "error: nmpc: parameter 'solver' = 'fast' (string) refused: expected a string, one of: "
     'exact, annealing, paper-sa, none'),
])
def test_a_node_given_a_wrong_value_exits_with_one_line(module, ros_args, line,
                                                        tmp_path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text(BAD_TYPE)
    out = subprocess.run([sys.executable, '-m', module, '--ros-args',
                          *[a.format(bad=bad) for a in ros_args]],
                         capture_output=True, text=True, timeout=120, env=os.environ)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [line]


def test_bag_info_into_a_closed_pipe_ends_quietly(tmp_path) -> None:
    from needle_tools.bag import BagWriter, type_definition

    bag = tmp_path / 'bag'
    w = BagWriter(bag)
    w.open()
    msgdef, digest = type_definition('std_msgs/msg/Bool')
    for k in range(300):  # 300 topics: more lines than one write
        conn = w.add_connection(f'/t{k}', 'std_msgs/msg/Bool', msgdef=msgdef, rihs01=digest)
        w.write(conn, 10**9 + k, b'\x00\x01\x00\x00\x01')
    w.close()
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.bag_cli', 'info', str(bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=os.environ)
    proc.stdout.close()  # what `| head` does once it has its lines
    err = proc.stderr.read().decode()
    assert proc.wait(60) == 0
    assert err == ''
