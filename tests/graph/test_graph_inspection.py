"""
Inspection never disturbs a run: every verb, round after round, during a real-time run.

Issue 30: two verbs (``echo.py list -t``, ``ros.py node list``) during a real-time run starved
the tracker until its watchdog halted the insertion. Here the launcher runs scenario I at real
time; from the moment the driver is active every verb runs in turn (the graph verbs through the
discovery daemon, ``echo`` and ``hz`` with their own participant), ``ROUNDS`` rounds, and the
run goes on for two more progress lines (a starved tracker's watchdog halts within its 0.5 s).
The run must still be going then with no halt (the test ends it with SIGINT, exit 0), every
verb must answer (exit 0), and every ``node list`` must give the whole graph.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import pytest
import yaml

from needle_bringup.scenarios import scenario_path

pytestmark = pytest.mark.graph

# the test ends the run after the rounds (SIGINT), not a shortened depth: a plan flipping
# beyond a shortened max_depth_m is refused and the driver then halts on the silent controller
# (seen at 30 mm); the scenario's 140 mm (70 s) outlast two rounds (28 s at load average 10)
ROUNDS = 2
NODES = ['/nmpc', '/plant', '/predictor', '/robot_driver', '/tracker', '/us_ingest', '/us_sim']
VERBS = [
    ('ros', 'node', 'list'),
    ('ros', 'node', 'info', '/tracker'),
    ('ros', 'topic', 'info', '/us/image', '-v'),
    ('ros', 'service', 'list', '-t'),
    ('ros', 'service', 'call', '/robot_driver/get_state'),
    ('ros', 'lifecycle', 'nodes'),
    ('ros', 'lifecycle', 'get', 'robot_driver'),
    ('ros', 'param', 'get', 'tracker', 'min_confidence'),
    ('echo', 'list', '-t'),
    ('echo', 'echo', 'tracking/tip', '--once'),
    ('echo', 'hz', 'us/image', '--count', '1'),
]
MODULES = {'ros': 'needle_tools.ros_cli', 'echo': 'needle_tools.echo'}


def _verb(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    tool, rest = args[0], list(args[1:])
    # the verbs run niced: the test is about what they do to the graph over DDS, not about
    # the CPU their start-up takes from it.  On the 2 cores of this machine a verb's start-up
    # (about 0.7 s of a core each) once starved the real-time image chain for 0.5 s; the
    # driver's watchdog then halted the insertion, as it should, and the run ended 10 s later
    # on the latched hold (session 9), before the test's SIGINT
    try:
        return subprocess.run(['nice', '-n', '10', sys.executable, '-m', MODULES[tool], *rest],
                              capture_output=True, text=True, timeout=timeout, env=os.environ)
    except subprocess.TimeoutExpired as exc:  # echo --once of a graph that just ended
        return subprocess.CompletedProcess(exc.cmd, -1, exc.stdout or '', 'timed out')


def _whole_graph(out: subprocess.CompletedProcess) -> bool:
    """``node list`` gave every node of the graph (the launcher's own node aside)."""
    return (out.returncode == 0
            and [n for n in out.stdout.split() if not n.startswith('/launcher_')] == NODES)


def test_every_verb_during_a_real_time_run_halts_nothing(tmp_path: Path) -> None:
    data = yaml.safe_load(scenario_path('straight').read_text())
    data['launcher'].update(rate=1.0)
    scenario = tmp_path / 'straight.yaml'
    scenario.write_text(yaml.safe_dump(data))
    assert _verb('ros', 'daemon', 'start').returncode == 0
    launch = subprocess.Popen([sys.executable, '-m', 'needle_bringup.launcher', '--scenario',
                               str(scenario), '--no-record', '--no-viz', '--runs-dir',
                               str(tmp_path / 'runs')], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, env=os.environ)
    lines: list[str] = []
    active = threading.Event()

    def read() -> None:
        for line in launch.stdout:
            lines.append(line.rstrip())
            if 'robot_driver activated' in line:
                active.set()
        active.set()  # ended (the assertions below say why)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    answers: list[tuple[tuple[str, ...], subprocess.CompletedProcess]] = []
    try:
        assert active.wait(180), 'the launcher did not activate the driver'
        # the daemon discovers the graph on its own: the driver (started last) may reach the
        # launcher before it reaches the daemon (seen at load 6: the first `node list` lacked
        # /robot_driver); the rounds start once the daemon has the whole graph, and every
        # `node list` of the rounds must then give it
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and launch.poll() is None and not _whole_graph(
                _verb('ros', 'node', 'list', timeout=30.0)):
            pass
        t0 = time.monotonic()
        for _ in range(ROUNDS):
            for verb in VERBS:
                if launch.poll() is not None:
                    break
                answers.append((verb, _verb(*verb, timeout=30.0)))
        print(f'{ROUNDS} rounds of {len(VERBS)} verbs in {time.monotonic() - t0:.1f} s')
        n = len(lines)  # then two more progress lines (about 2 s) of the undisturbed run
        deadline = time.monotonic() + 30.0
        while len(lines) < n + 2 and launch.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # polling the reader's lines (the launcher prints once a second)
        running = launch.poll() is None
        if running:
            launch.send_signal(signal.SIGINT)
        launch.wait(60)
        reader.join(30)
    finally:
        if launch.poll() is None:
            launch.kill()
        _verb('ros', 'daemon', 'stop')
    text = '\n'.join(lines)
    tail = '\n'.join(ln for ln in lines if not ln.startswith('t ')) [-3000:]
    assert running, tail  # nothing ended the run during the rounds
    assert launch.returncode == 0, tail
    assert 'launch: stopped by SIGINT' in text, tail
    assert 'halted' not in text, [ln for ln in lines if 'halted' in ln][:5]
    assert len(answers) == ROUNDS * len(VERBS)
    for verb, out in answers:  # every verb ran while the graph was up: each answers
        assert out.returncode == 0, (verb, out.stderr)
    for verb, out in answers:
        if verb[1:] == ('node', 'list'):
            assert _whole_graph(out), out.stdout
