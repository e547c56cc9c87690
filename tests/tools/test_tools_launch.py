"""
The launcher's process management (``python -m needle_bringup.launcher``), with stand-in nodes.

The stand-ins are tests/tools/fake_*.py.  Two launcher processes form one graph (robot in one,
tracker + recorder in the other); the robot starts only once the recorder has matched the
tracker's publishers (the readiness handshake); every process exits 0 on SIGINT; a SIGKILLed
child is reported by name and signal; a missing node module is refused with a clear message.
"""

import json
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import yaml

from needle_bringup.launcher import apply_overrides, load_scenario, pin_topics, Progress
from needle_bringup.scenarios import scenario_path
from needle_common.geometry import ScenarioGeometry
from needle_tools.bag import BagReader, chunk_compression

pytestmark = pytest.mark.graph

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent


def _scenario(tmp_path: Path, max_depth: float, speed: float = 0.01) -> Path:
    path = tmp_path / 'fake.yaml'
    path.write_text(f"""launcher:
  nodes: [fake_robot, fake_tracker]
  start_last: [fake_robot]
  hold_node: fake_robot
  max_depth_m: {max_depth}
  stop_timeout_s: 10.0
  modules: {{fake_robot: fake_robot, fake_tracker: fake_tracker, ghost: no_such_pkg.ghost_node}}
/**:
  ros__parameters:
    insertion_speed_mps: {speed}
    max_depth_m: {max_depth}
""")
    return path


class Launcher:
    """A launcher subprocess whose output lines are collected by a thread."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ)
        env['PYTHONPATH'] = os.pathsep.join([str(HERE), env.get('PYTHONPATH', '')])
        self.proc = subprocess.Popen([sys.executable, '-m', 'needle_bringup.launcher'] + args,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip('\n'))

    @property
    def text(self) -> str:
        return '\n'.join(self.lines)

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.text)
            if m:
                return m
            if self.proc.poll() is not None:
                self._t.join(5)
                m = re.search(pattern, self.text)
                if m:
                    return m
                raise AssertionError(f'launcher exited before {pattern!r}:\n{self.text}')
            time.sleep(0.05)
        raise AssertionError(f'no {pattern!r} within {timeout} s:\n{self.text}')

    def finish(self, timeout: float = 60.0) -> int:
        try:
            rc = self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._t.join(5)
        return rc

    def run_dir(self) -> Path:
        return Path(re.search(r'^run (\S+)$', self.text, re.M).group(1))


def test_scenario_files_load_and_progress_math():
    for name in ('straight', 'obstacle', 'custom_example', 'calibration'):
        launcher, params = load_scenario(scenario_path(name))
        assert launcher['max_depth_m'] > 0
        assert params['/**']['ros__parameters']['insertion_speed_mps'] == 0.002
    # issue 28: the calibration protocol's planned flips come from the nmpc's fixed schedule,
    # the publisher the launcher pins mpc/command to
    launcher, params = load_scenario(scenario_path('calibration'))
    assert 'nmpc' in launcher['nodes']
    assert params['nmpc']['ros__parameters']['fixed_schedule_m'] == [0.045]
    assert pin_topics(launcher['nodes'], {'nmpc': 4242})['mpc/command'] == '4242'
    _, params = load_scenario(scenario_path('obstacle'))
    geo = ScenarioGeometry.from_params(params['/**']['ros__parameters'])
    p = Progress(coeffs=geo.path_coeffs)
    p.tip = (0.07, 0.0, 0.0)  # at the obstacle centroid: 3 mm from the desired path's apex
    assert abs(p.path_error_m() - 0.003) < 1e-6
    for r in (0.0, 3.14159, 0.0, 3.14159):
        p.on_joints(['insertion', 'rotation'], [0.01, r])
    assert p.rotations == 3


def test_parameter_overrides_from_the_command_line(tmp_path):
    _, params = load_scenario(scenario_path('obstacle'))
    apply_overrides(params, ['nmpc.period_s=0.1', 'nmpc.solver=paper-sa', '/**.seed=3',
                             'new_node.flags=[1, 2]'])
    assert params['nmpc']['ros__parameters']['period_s'] == 0.1
    assert params['nmpc']['ros__parameters']['solver'] == 'paper-sa'
    assert params['nmpc']['ros__parameters']['u_max'] == 3  # the rest of the section stays
    assert params['/**']['ros__parameters']['seed'] == 3
    assert params['new_node']['ros__parameters']['flags'] == [1, 2]
    for bad, why in (('nmpc.period_s', 'expected NODE.PARAM=VALUE'),
                     ('period_s=0.1', 'expected NODE.PARAM=VALUE'),
                     ('nmpc.period_s=', 'expected NODE.PARAM=VALUE'),
                     ('nm pc.period_s=1', 'is not a node name'),
                     ('nmpc.period_s=[1', 'not valid YAML'),
                     ('nmpc.period_s={a: 1}', 'scalar or a list')):
        with pytest.raises(ValueError, match=why):
            apply_overrides(params, [bad])
    out = subprocess.run([sys.executable, '-m', 'needle_bringup.launcher', '--scenario',
                          'obstacle', '--set', 'nmpc.period_s', '--runs-dir',
                          str(tmp_path / 'runs')], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--set 'nmpc.period_s': expected" in out.stderr
    assert not (tmp_path / 'runs').exists()


def test_missing_module_is_refused(tmp_path):
    out = subprocess.run([sys.executable, '-m', 'needle_bringup.launcher', '--scenario',
                          str(_scenario(tmp_path, 0.05)), '--nodes', 'fake_robot,ghost',
                          '--runs-dir', str(tmp_path / 'runs')],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert 'node ghost not available (module no_such_pkg.ghost_node not importable)' in out.stderr
    assert not (tmp_path / 'runs').exists()


def test_two_launchers_one_graph_end_of_insertion_and_sigint(tmp_path):
    scen = str(_scenario(tmp_path, max_depth=0.03, speed=0.01))  # 3 s insertion
    runs = str(tmp_path / 'runs')
    # B: the "tracker host", recording; A: the "robot host", no recording
    b = Launcher(['--scenario', scen, '--nodes', 'fake_tracker', '--runs-dir', runs])
    try:
        # the readiness handshake: B's recorder has matched fake_tracker's publisher of
        # tracking/tip (which publishes as soon as joint states arrive); only then the robot
        # host starts (docs/tools.md: start the robot's host last)
        ready = b.wait_for(r'launch: recorder ready: matched (\d+)/\d+ contract topics (.*)')
        assert '/tracking/tip 1/1' in ready.group(2), b.text
        # the robot holds the insertion until the whole graph's joint-state subscribers have
        # matched (both progress nodes, the recorder, fake_tracker): under load A discovers
        # B's processes only seconds after it starts
        a = Launcher(['--scenario', scen, '--nodes', 'fake_robot', '--no-record',
                      '--runs-dir', runs, '--hold-subscribers', '4'])
        try:
            # B sees tracked tips, which its tracker only publishes on A's joint states
            b.wait_for(r'tip x \d')
            b.wait_for(r'depth +[12]\d\.\d\d mm')  # give the recorder time to record
            b.proc.send_signal(signal.SIGINT)  # Ctrl-C on the tracker host
            assert b.finish() == 0, b.text
            a.wait_for(r'insertion complete', timeout=60)  # the robot host runs to the end
            assert a.finish() == 0, a.text
        finally:
            if a.proc.poll() is None:
                a.proc.kill()
    finally:
        if b.proc.poll() is None:
            b.proc.kill()
    assert 'fake_robot holds the insertion until 4 subscribers' in a.text, a.text
    assert 'fake_robot     pid' in a.text and 'exited with code 0' in a.text
    report = json.loads((b.run_dir() / 'report.json').read_text())
    assert report['end_reason'] == 'stopped by SIGINT'
    assert report['clean_exit']
    assert {p['name']: p['returncode'] for p in report['processes']} == {
        'fake_tracker': 0, 'recorder': 0}
    assert report['recorder_ready']['ready'], report['recorder_ready']
    assert report['recorder_ready']['matched']['/tracking/tip'] == [1, 1]
    assert report['recorder']['topics']['/tracking/tip']['count'] > 0, (report['recorder'],
                                                                        b.text)
    log = (b.run_dir() / 'logs' / 'recorder.log').read_text()
    assert re.search(r'^recorder: ready: matched 1/1 contract topics \(/tracking/tip 1/1\)$',
                     log, re.M), log
    bag = BagReader(report['bag'])
    assert not bag.info.truncated
    assert bag.info.topics['/tracking/tip'].count > 0
    assert bag.info.topics['/robot/joint_states'].count > 0


def test_recorder_not_ready_is_named_and_the_run_goes_on(tmp_path):
    # fake_tracker also publishes robot/status BEST_EFFORT: the recorder's RELIABLE contract
    # subscription never matches it, so the handshake times out and says what is missing
    scen = _scenario(tmp_path, max_depth=0.005, speed=0.01)
    scen.write_text(scen.read_text().replace('  max_depth_m: 0.005\n', '  max_depth_m: 0.005\n'
                                             '  recorder_ready_timeout_s: 2.0\n', 1)
                    + 'fake_tracker:\n  ros__parameters:\n    best_effort_status: true\n')
    lau = Launcher(['--scenario', str(scen), '--runs-dir', str(tmp_path / 'runs')])
    try:
        rc = lau.finish()
    finally:
        if lau.proc.poll() is None:
            lau.proc.kill()
    assert rc == 0, lau.text
    # the unmatched publisher is named (the tracker's tip may also still be unmatched after 2 s
    # when discovery is slow on a loaded machine)
    assert re.search(r'launch: recorder not ready after 2 s: publishers matched '
                     r'(/\S+ \d+ of \d+, )*/robot/status 0 of 1(, /\S+ \d+ of \d+)*; '
                     r'starting anyway', lau.text), lau.text
    report = json.loads((lau.run_dir() / 'report.json').read_text())
    assert report['end_reason'].startswith('insertion complete'), report['end_reason']
    assert not report['recorder_ready']['ready']
    missing = report['recorder_ready']['missing']
    assert missing['/robot/status'] == [0, 1]
    assert set(missing) <= {'/robot/status', '/tracking/tip'}, missing
    if '/tracking/tip' not in missing:
        assert report['recorder_ready']['matched']['/tracking/tip'] == [1, 1]


def test_namespace_params_file_and_ros_args_reach_the_nodes(tmp_path):
    """--namespace lab, a params file over the scenario, --ros-args --log-level debug."""
    scen = str(_scenario(tmp_path, max_depth=0.01, speed=0.01))  # 1 s insertion
    pf = tmp_path / 'over.yaml'
    # the params file slows it to 2.5 s: the recorder matches the robot, which starts after
    # the recorder's readiness handshake, within that time (it missed a 0.5 s run under load)
    pf.write_text('/**:\n  ros__parameters:\n    insertion_speed_mps: 0.004\n')
    lau = Launcher(['--scenario', scen, '--runs-dir', str(tmp_path / 'runs'), '--namespace',
                    'lab', '--params-file', str(pf), '--compression', 'lz4',
                    '--ros-args', '--log-level', 'debug'])
    try:
        lau.wait_for(r'insertion complete', timeout=90)
        assert lau.finish() == 0, lau.text
    finally:
        if lau.proc.poll() is None:
            lau.proc.kill()
    run = lau.run_dir()
    params = yaml.safe_load((run / 'params.yaml').read_text())
    assert params['/**']['ros__parameters']['insertion_speed_mps'] == 0.004
    assert '[DEBUG]' in (run / 'logs' / 'fake_tracker.log').read_text()
    report = json.loads((run / 'report.json').read_text())
    assert report['recorder_ready']['matched']['/lab/tracking/tip'] == [1, 1]
    bag = BagReader(report['bag'])
    assert bag.info.topics['/lab/tracking/tip'].count > 0
    assert bag.info.topics['/lab/robot/joint_states'].count > 0
    assert '/tracking/tip' not in bag.info.topics
    assert set(chunk_compression(bag.info.files)) == {'lz4'}


def test_sigkilled_child_is_reported(tmp_path):
    scen = str(_scenario(tmp_path, max_depth=1.0, speed=0.01))  # would run 100 s
    lau = Launcher(['--scenario', scen, '--runs-dir', str(tmp_path / 'runs')])
    try:
        pid = int(lau.wait_for(r'started fake_tracker \(pid (\d+)\)').group(1))
        lau.wait_for(r'tip x \d')
        os.kill(pid, signal.SIGKILL)
        rc = lau.finish()
    finally:
        if lau.proc.poll() is None:
            lau.proc.kill()
    assert rc == 1, lau.text
    assert (f'process fake_tracker (pid {pid}) died during the run: killed by signal SIGKILL'
            in lau.text)
    report = json.loads((lau.run_dir() / 'report.json').read_text())
    procs = {p['name']: p for p in report['processes']}
    assert procs['fake_tracker']['died_during_run']
    assert procs['fake_tracker']['how'] == 'killed by signal SIGKILL'
    assert procs['fake_robot']['returncode'] == 0
    assert procs['recorder']['returncode'] == 0
    assert (Path(report['bag']) / 'metadata.yaml').exists()
