"""
Issue 30's rough edges that need no graph.

A ``.mcap`` path is a bag, ``--set`` types are checked before anything starts (ros2's
rule: no integer for a double), malformed ``--ros-args`` are one line, and contract topics
resolve in a namespace as ROS resolves them.
"""

import os
from pathlib import Path
import subprocess
import sys

import pytest

from needle_bringup.launcher import check_parameters, NODE_MODULES, type_error, yaml_type
from needle_common.contract import resolve_topic
from needle_tools.bag import bag_directory, BagReader, BagWriter, type_definition
from needle_tools.report import _run_dir, scenario_geometry
from needle_tools.rosargs import ros_args_error

pytestmark = pytest.mark.core


def _bag(path: Path, n: int = 6, max_bag_size: int = 0) -> Path:
    w = BagWriter(path, compression='none', max_bag_size=max_bag_size)
    w.open()
    msgdef, digest = type_definition('std_msgs/msg/Bool')
    conn = w.add_connection('/robot/stop', 'std_msgs/msg/Bool', msgdef=msgdef, rihs01=digest)
    for k in range(n):
        w.write(conn, 10**9 + k * 10**8, b'\x00\x01\x00\x00\x01')
        if max_bag_size:
            w.flush()
    w.close()
    return path


def test_a_path_to_the_mcap_file_is_the_bag(tmp_path: Path) -> None:
    run = tmp_path / 'run'
    bag = _bag(run / 'bag')
    (run / 'params.yaml').write_text('/**:\n  ros__parameters:\n    target_m: [0.14, 0.0]\n')
    file = bag / 'bag_0.mcap'
    reader = BagReader(file)
    assert reader.info.note == ''  # was 'metadata.yaml missing: read 6 messages ...'
    assert reader.path == bag and reader.info.message_count == 6
    assert [m.log_time_ns for m in reader.messages()] == [10**9 + k * 10**8 for k in range(6)]
    assert bag_directory(file) == bag == bag_directory(bag)
    assert _run_dir(file) == run == _run_dir(bag)  # the report writes beside the run
    # the geometry's one owner (needle_common.geometry) derives the desired path: straight here
    assert scenario_geometry(file) == {'target_m': [0.14, 0.0],
                                       'desired_path_coeffs': [0.0, 0.0, 0.0, 0.0]}
    out = subprocess.run([sys.executable, '-m', 'needle_tools.bag_cli', 'info', str(file)],
                         capture_output=True, text=True, timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert 'metadata' not in out.stdout and 'Messages:          6' in out.stdout


def test_one_split_of_a_bag_reads_alone_and_quietly(tmp_path: Path) -> None:
    bag = _bag(tmp_path / 'bag', n=4, max_bag_size=1)
    files = sorted(p.name for p in bag.glob('*.mcap'))
    assert len(files) == 4
    one = BagReader(bag / 'bag_2.mcap')
    assert one.info.note == '' and one.info.message_count == 1
    assert [m.log_time_ns for m in one.messages()] == [10**9 + 2 * 10**8]
    assert BagReader(bag).info.message_count == 4


@pytest.mark.parametrize('value, declared, message', [
    (1, 'double', "parameter 'tracker.min_confidence' = 1 (integer) refused: declared a "
     'double (write 1.0: ros2 takes no integer for a double)'),
    ('high', 'double', "parameter 'tracker.min_confidence' = 'high' (string) refused: "
     'declared a double'),
    ([0, 0.5], 'double_array', "parameter 'tracker.min_confidence' = [0, 0.5] (mixed) "
     'refused: declared a double array (write every item with a decimal point: ros2 takes no '
     'integer for a double)'),
    (2.0, 'integer', "parameter 'tracker.min_confidence' = 2.0 (double) refused: declared an "
     'integer'),
])
def test_a_value_of_another_type_is_refused_as_ros2_refuses_it(value, declared,
                                                               message) -> None:
    assert type_error('tracker.min_confidence', value, declared) == message


def test_types_are_checked_against_the_declared_table_before_anything_starts(
        tmp_path: Path) -> None:
    assert [yaml_type(v) for v in (True, 1, 1.0, 'a', [1.0], [], [1, 'a'])] == [
        'bool', 'integer', 'double', 'string', 'double_array', 'array', 'mixed']
    assert type_error('x', [], 'double_array') is None and type_error('x', 3, 'integer') is None
    params = {'tracker': {'ros__parameters': {'min_confidence': 1, 'roi_size': 61}},
              '/**': {'ros__parameters': {'insertion_speed_mps': 0}}}
    errors = sorted(check_parameters(params, dict(NODE_MODULES)))
    assert errors[0] == ("parameter '/**.insertion_speed_mps' = 0 (integer) refused: declared "
                         'a double (write 0.0: ros2 takes no integer for a double) by '
                         'robot_driver')
    assert errors[1:] == [
        "parameter 'tracker.min_confidence' = 1 (integer) refused: declared a double "
        '(write 1.0: ros2 takes no integer for a double)']
    out = subprocess.run([sys.executable, '-m', 'needle_bringup.launcher', '--scenario',
                          'straight', '--set', '/**.insertion_speed_mps=0',
                          '--runs-dir', str(tmp_path / 'runs')],
                         capture_output=True, text=True, timeout=120, env=os.environ)
    assert out.returncode == 2
    assert out.stderr.strip() == (
        "launch: parameter '/**.insertion_speed_mps' = 0 (integer) refused: declared a double "
        '(write 0.0: ros2 takes no integer for a double) by robot_driver')
    assert not (tmp_path / 'runs').exists()  # refused before anything started


@pytest.mark.parametrize('args, line', [
    (['-r', 'foo'], "--ros-args: Failed to parse ROS arguments: Couldn't parse remap rule: "
     "'-r foo'. Error: Expected lexeme type (19) not found, search ended at index 3"),
    (['--log-level', 'loud'], "--ros-args: Failed to parse ROS arguments: Couldn't parse log "
     "level: '--log-level loud'. Error: Argument does not use a valid severity level"),
    (['--bogus'], "--ros-args: unknown ROS arguments ['--bogus']"),
])
def test_malformed_ros_args_are_one_line(args, line) -> None:
    assert ros_args_error(['--ros-args', *args]) == line
    assert ros_args_error(['--ros-args', '--log-level', 'debug', '-r', 'a:=b']) is None


def test_every_tool_refuses_malformed_ros_args_in_one_line(tmp_path: Path) -> None:
    for module, tool, extra in (
            ('needle_bringup.launcher', 'launch', ['--runs-dir', str(tmp_path / 'runs')]),
            ('needle_tools.ros_cli', 'ros', ['node', 'list']),
            ('needle_tools.echo', 'echo', ['list'])):
        out = subprocess.run([sys.executable, '-m', module, *extra, '--ros-args', '-r', 'foo'],
                             capture_output=True, text=True, timeout=120, env=os.environ)
        assert out.returncode == 2, (module, out.stderr)
        assert out.stderr.splitlines() == [
            f"{tool}: --ros-args: Failed to parse ROS arguments: Couldn't parse remap rule: "
            "'-r foo'. Error: Expected lexeme type (19) not found, search ended at index 3"]
    assert not (tmp_path / 'runs').exists()


def test_contract_topics_resolve_in_a_namespace_as_ros_resolves_them() -> None:
    assert resolve_topic('/us/image', '/lab1') == '/lab1/us/image'
    assert resolve_topic('/us/image', 'lab1/') == '/lab1/us/image'
    assert resolve_topic('/diagnostics', '/lab1') == '/diagnostics'  # absolute: stays
    assert resolve_topic('/clock', '/lab1') == '/clock'
    assert resolve_topic('/us/image', '') == '/us/image' == resolve_topic('/us/image', '/')
