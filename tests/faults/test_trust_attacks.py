"""
Tier C, issue 25: trust no process. The attacks, each through real node processes.

The robot driver runs as its own process (``process_rig.ProcessRig``), its inputs pinned to
this test process (the tracker and controller probes live here); every attacker is a process
of its own (``rogue.py``), so each has its own pid and GID.  Two graph starts cover the
attacks:

1. F1 and F2: with no tracker, a foreign ``SetParameters`` (``watchdog_enabled`` false,
   ``max_depth_m`` 0.2, the tracking timeout and the tip gate) is refused before the first
   configure and while configured, and activation stays refused; an impostor named
   ``tracker`` that starts *before* the real tracker is refused and named (pid, GID); the
   real tracker starting next does not make it trusted; the insertion never moves.  Once it
   is gone the pinned tracker is trusted, the driver activates and inserts; a same-named
   impostor started *after* the real one halts it at once.
2. The stop tool matched by the recorder first, F3 and F4: the recorder (a subscriber of
   robot/stop) runs before the driver; ``needle_stop`` waits until the driver itself has
   matched, then its stop holds the insertion (at 0: it arrives before the activation) and the
   driver's status confirms it.  A
   rogue sends 50 x ``robot/stop false`` while alive: every one refused, the insertion held,
   the log naming the rogue (node, GID, pid).  The tool releases its own stop (exit 0); a second
   ``/clock`` publisher alive about 90 ms (330 s ahead) halts and latches the driver (its
   matched event), the log naming it.  Last, the shutdown: the recorder is SIGKILLed, two busy
   processes load the machine, and the driver and the plant exit 0 on SIGTERM (no SIGKILL).
"""

import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time
from typing import Any

from process_rig import Proc, ProcessRig, STOP_BOUND_S
import pytest

pytestmark = pytest.mark.graph


def _named(pid: int) -> str:
    """How a log line names a publisher of process ``pid``: ``(gid <hex>, pid <pid16>)``."""
    return rf'\(gid [0-9a-f]{{32}}, pid {pid & 0xFFFF}\)'


def test_f1_f2_no_setting_switched_off_and_no_impostor_tracker_trusted(
        tmp_path: Path, ros_context: Any, executor: Any) -> None:
    rig = ProcessRig(ros_context, executor, tmp_path, tracker=False, controller=True)
    try:
        # F2 (before): an impostor called tracker, started before the real tracker
        imp = rig.rogue('tips', 'tracker', 1.5)
        assert imp.wait_line('ready', rig), imp.text()
        # F1: a foreign SetParameters, before the first configure and while configured
        attack = dict(watchdog_enabled=False, max_depth_m=0.2, tracking_timeout_s=60.0,
                      tip_innovation_m=0.05)
        for state in ('unconfigured', 'inactive'):
            if state == 'inactive':
                assert rig.configure()
            results = rig.set_params(**attack)
            assert len(results) == len(attack)
            for res in results:
                assert not res.successful
                assert f'safety settings are read-only while the driver is {state}' \
                    in res.reason, res.reason
                assert '\n' not in res.reason
        assert rig.driver.wait_line('parameter set refused: watchdog_enabled=False', rig)
        # the culprit named: the service's client (this test process's probe), GID and pid
        for name, value in attack.items():
            assert re.search(rf'parameter set refused: {name}={value!r}, from /probe '
                             + _named(os.getpid()), rig.log()), rig.log()[-3000:]
        # the impostor is refused and named: node name, GID, pid
        assert rig.driver.wait_line('impostor on tracking/tip: /tracker (gid ', rig)
        assert re.search(r'impostor on tracking/tip: /tracker ' + _named(imp.pid), rig.log())
        assert not rig.activate()
        # the real (pinned) tracker starts: the impostor still makes the input untrusted
        rig.start_tracker()
        assert rig.driver.wait_line('2 publisher(s) matched', rig), rig.log()[-2000:]
        assert not rig.activate()
        refusal = [x for x in rig.log().splitlines() if 'activation refused' in x][-1]
        print(f'\n{refusal.split("]: ", 1)[-1]}')
        assert re.search(r'tracking/tip: impostor /tracker ' + _named(imp.pid), refusal)
        assert rig.spin(lambda: len(rig.joints) > 50)
        assert max(j.position[0] for j in rig.joints) == 0.0  # no motion at all
        # the impostor leaves: the pinned tracker is trusted, activation succeeds, it inserts
        assert imp.stop() is not None
        assert rig.spin(lambda: rig.activate(), timeout=60.0)
        # the impostor's fault latched: held until an explicit release (here the operator's)
        # (the latch keeps its first reason: named by pid, the node name perhaps not yet known)
        assert rig.spin(lambda: rig.last_status().startswith('halted: tracking/tip untrusted: '
                                                             'impostor ')), rig.status[-3:]
        assert re.search(_named(imp.pid), rig.last_status()), rig.last_status()
        rig.spin_for(0.3)
        assert rig.depth() == 0.0
        rig.stop(False)
        assert rig.spin(lambda: rig.last_status() == 'running' and rig.depth() > 1e-3), \
            rig.status[-3:]
        # F2 (after): a same-named impostor started while the real tracker runs halts it
        t_imp = time.monotonic()
        imp2 = rig.rogue('tips', 'tracker', 1.5)
        # (the latch keeps the first reason: the node name may not be known yet, the pid is)
        assert rig.spin(lambda: 'tracking/tip untrusted: impostor ' in rig.last_status()), \
            rig.status[-3:]
        assert re.search(_named(imp2.pid), rig.last_status()), rig.last_status()
        held = rig.depth_since_status()
        assert imp2.wait_line('ready', rig)
        rig.spin_for(0.5)
        assert rig.depth() == held
        print(f'impostor after the real tracker: started at {held * 1e3:.2f} mm, held there; '
              f'max depth since {rig.max_depth_since(t_imp) * 1e3:.2f} mm')
        assert re.search(r'impostor on tracking/tip: /tracker ' + _named(imp2.pid), rig.log())
    finally:
        rig.close()


def test_stop_tool_f3_rogue_release_f4_clock_burst_and_shutdown(
        tmp_path: Path, ros_context: Any, executor: Any) -> None:
    from needle_bringup.launcher import NODE_MODULES

    # the recorder first: a robot/stop subscriber that is not the driver
    rec_cmd = [sys.executable, '-m', 'needle_tools.bag_cli', 'record', str(tmp_path / 'bag'),
               '--name', 'trust_recorder', '--contract']
    rig = None
    procs: list[Proc] = []
    try:
        recorder = Proc('recorder', rec_cmd, tmp_path / 'recorder.log')
        procs.append(recorder)
        assert recorder.wait_line('recording to', executor)
        tool = Proc('needle_stop', [sys.executable, '-m', 'needle_tools.stop_tool',
                                    '--timeout', '120', '--release'],
                    tmp_path / 'needle_stop.log', stdin=subprocess.PIPE)
        procs.append(tool)
        # the tool sees the recorder's reader and keeps waiting for the driver's
        assert tool.wait_line('graph: /trust_recorder; robot_driver not in the graph yet',
                              executor), tool.text()
        rig = ProcessRig(ros_context, executor, tmp_path, clock_rate_factor=1.0,
                         stop_min_hold_s=0.5)
        plant = rig.start('plant', [sys.executable, '-m', NODE_MODULES['plant'], '--ros-args',
                                    '-p', 'use_sim_time:=true'])
        assert rig.spin(lambda: rig.state() == 'unconfigured', timeout=60.0)
        # the tool sends once the driver's reader matched (reliable: it is delivered and taken
        # by the driver's first cycle, none is lost while unconfigured)
        assert tool.wait_line('stop sent to robot_driver', rig), tool.text()
        assert rig.configure() and rig.activate()
        # the tool: sent its stop once the driver matched (not when the recorder did), and
        # exits only on the driver's confirmation; the needle never moved
        assert rig.spin(lambda: 'halt confirmed' in tool.text(), timeout=60.0), tool.text()
        assert 'stop sent to robot_driver' in tool.text()
        # (the node name may not be discovered yet when the stop comes at the match: the pid is)
        assert re.search(r'operator stop by \S+ ' + _named(tool.pid), rig.log())
        assert rig.spin(lambda: rig.last_status() == 'halted: stop requested')
        held = rig.depth()
        assert held == 0.0
        # F3: a rogue sends 50 x false and stays matched
        rogue = rig.rogue('release', 'rogue', 50)
        assert rogue.wait_line('ready', rig)
        assert rig.driver.wait_line('release refused: robot/stop false from', rig)
        rig.spin_for(1.5)  # three minimum holds with the rogue's releases all taken
        assert rig.depth() == held and rig.last_status() == 'halted: stop requested'
        refused = [x.split(']: ', 1)[-1] for x in rig.log().splitlines()
                   if 'release refused' in x]
        print(f'\n{refused[0]}')
        # every refusal names the culprit: its process always, its node name once the graph
        # has it (discovery gives a GID before its node's name, and a refusal taken in between
        # names `_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_ (gid .., pid ..)`: seen once in
        # the suite, where this asserted the name on the first refusal)
        culprit = r'(/rogue|_NODE_NAME_UNKNOWN_) ' + _named(rogue.pid)
        assert all(re.search(culprit, x) for x in refused), refused
        assert not any('one of' in x for x in refused)
        # the rogue leaves; the tool releases its own stop (refused while the rogue is still a
        # candidate sender, STOP_DEPARTED_S after it left: the tool sends it again each second)
        assert rogue.stop() is not None
        tool.p.stdin.write(b'\n')
        tool.p.stdin.flush()
        assert rig.spin(lambda: tool.p.poll() is not None, timeout=60.0), tool.text()
        assert tool.p.returncode == 0, tool.text()
        assert 'release confirmed' in tool.text()
        assert rig.spin(lambda: rig.last_status() == 'running' and rig.depth() > held + 1e-4)
        # F4: a second /clock publisher alive ~90 ms, 330 s ahead
        burst = rig.rogue('clock', 'clock_burst', 330.0, 0.09)
        assert burst.wait_line('ready', rig)
        t_burst = time.monotonic()
        assert rig.spin(lambda: rig.last_status().startswith('halted: clock'), timeout=30.0)
        t_halt = next(t for t, s in rig.status if s.startswith('halted: clock'))
        assert burst.wait_line('done', rig)
        print(f'{burst.text().strip().splitlines()[-1]}; driver halted {t_halt - t_burst:.3f} s '
              'after its first message (status receipt)')
        stopped_at = rig.depth_since_status()
        rig.spin_for(1.0)
        assert rig.depth() == stopped_at  # held (latched)
        assert 'holding until robot/stop false' in rig.last_status()
        clock_lines = [x for x in rig.log().splitlines() if '/clock' in x and 'ERROR' in x]
        # named by its process (gid, pid); its node name can still be unknown to the graph
        # when the matched event fires (a ~90 ms publisher: the name arrives with the
        # participant's discovery info, which may come after the endpoint's)
        assert any(re.search(r'(/clock_burst|_NODE_NAME_UNKNOWN_|\S+) ' + _named(burst.pid), x)
                   for x in clock_lines), clock_lines
        # shutdown after a peer's SIGKILL, with the machine loaded: SIGTERM suffices
        recorder.p.kill()
        recorder.p.wait()
        hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(2)]
        try:
            took = {p.name: p.stop(signal.SIGTERM, STOP_BOUND_S) for p in (rig.driver, plant)}
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        print('SIGTERM after the recorder was SIGKILLed, 2 busy processes: ' + ', '.join(
            f'{n} {t:.2f} s' if t is not None else f'{n} still running' for n, t in took.items()))
        assert all(t is not None for t in took.values()), took
        assert rig.driver.p.returncode == 0 and plant.p.returncode == 0, (
            rig.driver.text()[-1500:], plant.text()[-1500:])
    finally:
        for p in procs:
            p.kill()
        if rig is not None:
            rig.close()
