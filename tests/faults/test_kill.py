"""
Tier C: SIGKILL a node of the real graph mid-run, through the launcher.

Two launchers form one graph (docs/tools.md, "two hosts"): launcher K runs the node to kill
alone (``--no-record``), launcher B runs the rest with the recorder and starts last.  Once the
insertion runs, the test SIGKILLs the node: K must name the dead process and the signal; B's
robot_driver must halt (status ``halted: ...``, insertion velocity 0 in the bag) and hold
(``watchdog_auto_resume: false``), then end the run after ``watchdog_hold_timeout_s``.  In the
tracker run the recorder is then SIGKILLed too: B names it, the bag (without footer or
metadata) is recovered up to its last complete chunk and replay.py says so.

The measured time from the kill to the halted status and to zero insertion velocity (receive
times in the bag, wall clock, real-time run) is printed (``pytest -s``) and written to
``<tmp>/kill_<node>.json``; docs/faults.md states it.  It is bounded by what the configuration
allows (``halt_bound_s``: the victim's watchdog timeout, one control period and a stated
scheduling slack).  The test waits on conditions (output lines, the bag on disk), never on a
fixed sleep.
"""

import json
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Optional

from geometry_msgs.msg import PointStamped
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String
import yaml

from needle_bringup.scenarios import scenario_path
from needle_tools.bag import BagReader

pytestmark = pytest.mark.graph

ROOT = Path(__file__).resolve().parents[2]

DEPTH_M = 0.06        # long enough that the kill happens mid-insertion
KILL_AT_M = 0.004     # kill once the insertion passed this depth
TRACKING_TIMEOUT_S = 0.5
COMMAND_TIMEOUT_S = 3.0
# Held this long after the halt, then the run ends.  The nmpc run holds past the command
# timeout: the kill can stall the graph's DDS traffic (docs/faults.md, "A peer's SIGKILL stalls
# the graph"), tracking then goes stale first and halts the driver, and the controller's silence
# must still be detected by its own watchdog within the hold (a 1 s hold ended one such run 20 ms
# before the command timeout expired).
HOLD_TIMEOUT_S = {'tracker': 1.0, 'nmpc': COMMAND_TIMEOUT_S + 1.0}
# The driver's watchdog runs once per tick of its joint-state timer: robot_driver
# publish_rate_hz 30 in straight.yaml (1x: its node clock is the wall clock).
CONTROL_PERIOD_S = 1.0 / 30.0
# The driver's timer runs late on this loaded machine: the zero-velocity sample was stamped
# up to 0.005 s beyond timeout + period (driver clock; docs/faults.md).  1 s keeps the bound
# robust under load average ~10 and still catches a halt that waits for anything else.
SCHEDULING_SLACK_S = 1.0
# Receive times in the bag add the hop to the recorder, whose callbacks lag while it writes
# 18 MB/s of frames: the halted status arrived up to 0.55 s after the driver's halt (soak
# running) and, in one run at load average 10, a zero-velocity sample 0.5 s after its stamp.
DELIVERY_SLACK_S = 1.0
WATCHDOG_TIMEOUT_S = {'tracker': TRACKING_TIMEOUT_S, 'nmpc': COMMAND_TIMEOUT_S}
REASON = {'tracker': 'tracking lost', 'nmpc': 'controller silent'}
WATCHDOG_LOG = re.compile(r'\[WARN\] \[(\d+\.\d+)\] \[robot_driver\]: watchdog: (.+?) for '
                          r'[0-9.]+ s; insertion halted')
ALL = ['plant', 'us_sim', 'robot_driver', 'us_ingest', 'tracker', 'predictor', 'nmpc']
DEPTH = re.compile(r'depth\s+([0-9.]+) mm')


def _scenario(tmp: Path, victim: str) -> Path:
    data = yaml.safe_load(scenario_path('straight').read_text())
    # keep the graph up after the driver ends the run, so the recorder can be killed after it
    data['launcher'].update(max_depth_m=DEPTH_M, duration_s=90.0, stop_timeout_s=5.0,
                            end_when_driver_ends=False)
    common = data['/**']['ros__parameters']
    common.update(max_depth_m=DEPTH_M, target_m=[DEPTH_M, 0.0])
    data['robot_driver']['ros__parameters'].update(
        watchdog_auto_resume=False, watchdog_hold_timeout_s=HOLD_TIMEOUT_S[victim],
        tracking_timeout_s=TRACKING_TIMEOUT_S, command_timeout_s=COMMAND_TIMEOUT_S)
    path = tmp / 'kill.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Launcher:
    """scripts/launch.py as a subprocess, its output in a file."""

    def __init__(self, name: str, tmp: Path, scenario: Path, nodes: list[str],
                 record: bool) -> None:
        self.runs = tmp / f'runs_{name}'
        self.out = tmp / f'launch_{name}.txt'
        cmd = [sys.executable, '-m', 'needle_bringup.launcher', '--scenario', str(scenario),
               '--rate', '1', '--runs-dir', str(self.runs), '--nodes', ','.join(nodes)]
        if not record:
            cmd.append('--no-record')
        self._fh = open(self.out, 'w')  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self._fh, stderr=subprocess.STDOUT,
                                     env=dict(os.environ), cwd=ROOT)

    def text(self) -> str:
        return self.out.read_text()

    def pid(self, node: str) -> Optional[int]:
        m = re.search(rf'launch: started {node} \(pid (\d+)\)', self.text())
        return int(m.group(1)) if m else None

    def log(self, node: str) -> str:
        logs = list(self.runs.glob(f'*/logs/{node}.log'))
        return logs[0].read_text(errors='replace') if logs else ''

    def bag(self) -> Path:
        return next(self.runs.glob('*/bag'))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._fh.close()
        return rc


def halt_bound_s(victim: str) -> float:
    """
    Latest halt after the kill that the configuration allows, s.

    The victim's last message reached the driver at or before the kill, so its watchdog
    timeout expires at most ``timeout`` after the kill; the driver's next tick (one control
    period) halts the insertion and publishes the zero-velocity sample and the halted status;
    ``SCHEDULING_SLACK_S`` covers the timer running late.
    """
    return WATCHDOG_TIMEOUT_S[victim] + CONTROL_PERIOD_S + SCHEDULING_SLACK_S


def _wait(cond: Callable[[], bool], timeout: float, what: str, launchers: list,
          poll_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(poll_s)  # polling a condition, not a wait for something to happen
    pytest.fail(f'timed out waiting for {what}:\n' + '\n----\n'.join(
        la.text()[-3000:] for la in launchers))


def _depth(b: Launcher) -> float:
    found = DEPTH.findall(b.text())
    return float(found[-1]) * 1e-3 if found else 0.0


def _bag_holds_status(bag: Path, prefix: str) -> bool:
    """True once the bag on disk (complete chunks of a live bag) holds a status ``prefix...``."""
    try:
        return any(deserialize_message(m.data, String).data.startswith(prefix)
                   for m in BagReader(bag).messages(['/robot/status']))
    except Exception:  # noqa: BLE001 - not a readable bag yet (no complete chunk)
        return False


def _halt_figures(bag: Path, t_kill_ns: int) -> dict[str, Any]:
    reader = BagReader(bag)
    status, joints, tips = [], [], []
    for m in reader.messages(['/robot/status', '/robot/joint_states', '/tracking/tip']):
        if m.topic == '/robot/status':
            status.append((m.log_time_ns, deserialize_message(m.data, String).data))
        elif m.topic == '/tracking/tip':
            st = deserialize_message(m.data, PointStamped).header.stamp
            tips.append(st.sec * 10 ** 9 + st.nanosec)
        else:
            js = deserialize_message(m.data, JointState)
            i = list(js.name).index('insertion')
            joints.append((m.log_time_ns, js.position[i], js.velocity[i],
                           js.header.stamp.sec * 10 ** 9 + js.header.stamp.nanosec))
    # the first halt after the kill, whatever its reason (``_check_halt`` says which may halt)
    halted = [(t, s) for t, s in status if t >= t_kill_ns and s.startswith('halted: ')]
    zero = [(t, x) for t, x, v, _ in joints if t >= t_kill_ns and v == 0.0]
    # the driver's own time of the first zero-velocity sample (real-time run: its node clock is
    # the wall clock), free of the hop to the recorder
    zero_stamp = [st for t, x, v, st in joints if st >= t_kill_ns and v == 0.0]
    moving_before = [v for t, x, v, _ in joints if t < t_kill_ns][-20:]
    return {'info': reader.info, 'status': status, 'joints': joints, 'halted': halted,
            'tips': tips, 'ended': [t for t, s in status if s.startswith('ended: ')],
            'zero': zero, 'moving_before': moving_before,
            'zero_stamp_ns': zero_stamp[0] if zero_stamp else None,
            'halt_status_s': (halted[0][0] - t_kill_ns) * 1e-9 if halted else None,
            'zero_velocity_s': (zero[0][0] - t_kill_ns) * 1e-9 if zero else None,
            'zero_velocity_stamp_s': (zero_stamp[0] - t_kill_ns) * 1e-9 if zero_stamp else None}


def _run_kill(tmp: Path, victim: str, kill_recorder: bool) -> dict[str, Any]:
    scen = _scenario(tmp, victim)
    k = Launcher('k', tmp, scen, [victim], record=False)
    launchers = [k]
    try:
        # both launchers start together (K's node joins the graph while B's nodes start); the
        # kill waits until the insertion is under way and the victim's output has arrived
        b = Launcher('b', tmp, scen, [n for n in ALL if n != victim], record=True)
        launchers.append(b)
        armed = {'tracker': 'tip x ', 'nmpc': 'plan mm ['}[victim]
        _wait(lambda: _depth(b) >= KILL_AT_M and armed in (b.text().splitlines() or [''])[-1],
              180.0, 'insertion under way', launchers)
        pid = k.pid(victim)
        t_kill_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        k_rc = k.proc.wait(timeout=60)
        _wait(lambda: 'ended: ' in b.text(), 30.0, 'driver ended the run after holding',
              launchers)
        if kill_recorder:
            # SIGKILL the recorder once the bag on disk holds the end of the run (the recorder
            # closes and flushes a chunk at least every second)
            _wait(lambda: _bag_holds_status(b.bag(), 'ended: '), 30.0,
                  'the bag on disk to hold the ended status', launchers, poll_s=1.0)
            rec = b.pid('recorder')
            t_rec_kill = time.time_ns()
            os.kill(rec, signal.SIGKILL)
            b_rc = b.proc.wait(timeout=90)
        else:
            t_rec_kill = None
            b_rc = b.stop()  # SIGTERM: the recorder finalises the bag
        figs = _halt_figures(b.bag(), t_kill_ns)
        figs.update(victim=victim, t_kill_ns=t_kill_ns, k_rc=k_rc, k_out=k.text(),
                    b_out=b.text(),
                    b_rc=b_rc, t_rec_kill_ns=t_rec_kill, bag=b.bag())
        return figs
    finally:
        for la in reversed(launchers):
            la.stop()


def _report(tmp: Path, figs: dict[str, Any]) -> None:
    out = {k: figs[k] for k in ('victim', 'halt_status_s', 'zero_velocity_s',
                                'zero_velocity_stamp_s', 'first_halt', 'victim_detected_s',
                                'tip_hole_s')}
    out['bound_s'] = halt_bound_s(figs['victim'])
    (tmp / f'kill_{figs["victim"]}.json').write_text(json.dumps(out))
    print(f'\nSIGKILL {figs["victim"]}: halted status ({figs["first_halt"]}) after '
          f'{figs["halt_status_s"]:.3f} s, insertion velocity 0 after '
          f'{figs["zero_velocity_s"]:.3f} s (bag receive times); first zero-velocity sample '
          f'stamped {figs["zero_velocity_stamp_s"]:.3f} s after the kill (driver clock; wall, '
          f'real-time run); {REASON[figs["victim"]]} detected {figs["victim_detected_s"]:.3f} s '
          f'after the kill (driver log); longest hole in the tip stamps after the kill '
          f'{figs["tip_hole_s"]:.3f} s; bound {out["bound_s"]:.2f} s')


def _tip_hole_s(tips: list[int], t_kill_ns: int, t_end_ns: int) -> float:
    """
    The longest hole in the tip stamps (tracker: the frame's stamp) that ends after the kill, s.

    A hole ends at the next tip, or at ``t_end_ns`` when none came.  Holes that ended before
    the kill are not the kill's.
    """
    stamps = sorted(tips) + [t_end_ns]
    holes = [b - a for a, b in zip(stamps, stamps[1:]) if b > t_kill_ns]
    return max(holes, default=0) * 1e-9


def _check_halt(figs: dict[str, Any]) -> None:
    victim = figs['victim']
    reason = REASON[victim]
    # the launcher of the killed node names it and the signal, and fails
    assert figs['k_rc'] == 1, figs['k_out']
    assert re.search(rf'process {victim} \(pid \d+\) died during the run: killed by signal '
                     r'SIGKILL', figs['k_out']), figs['k_out']
    # it was moving before the kill, then halted and held
    assert figs['moving_before'] and max(figs['moving_before']) > 0.0
    assert figs['halted'], [s for _, s in figs['status']][-20:]
    assert 'holding until robot/stop false' in figs['halted'][0][1]
    assert figs['zero'], figs['joints'][-5:]
    t0, x0 = figs['zero'][0]
    held = [x for t, x, v, _ in figs['joints'] if t >= t0]
    assert max(held) - x0 < 1e-4 and x0 < DEPTH_M - 1e-3  # held short of the end
    # once halted it stays halted: every sample the driver stamped after its first zero-velocity
    # sample has zero insertion velocity (the driver's own clock: the bag's receive order across
    # topics put the halted status up to 0.4 s before earlier joint samples under load)
    assert figs['zero_stamp_ns'] is not None, figs['joints'][-5:]
    assert all(v == 0.0 for t, x, v, st in figs['joints'] if st >= figs['zero_stamp_ns'])
    # the halt came in time: the watchdog timeout plus one control period plus the slack, on
    # the driver's clock; the bag's receive times add the hop to the recorder.  (Shorter is
    # possible: a tracker that stalled before the kill was already stale when it died.)
    bound = halt_bound_s(victim)
    assert figs['zero_velocity_stamp_s'] is not None, figs['joints'][-5:]
    assert figs['zero_velocity_stamp_s'] <= bound, (figs['zero_velocity_stamp_s'], bound)
    assert figs['zero_velocity_s'] <= bound + DELIVERY_SLACK_S, (figs['zero_velocity_s'], bound)
    assert figs['halt_status_s'] <= bound + DELIVERY_SLACK_S, (figs['halt_status_s'], bound)
    # the first halt after the kill is the victim's silence, or, when the nmpc was killed,
    # tracking lost over a hole in the tip stream longer than the tracking timeout that ended
    # after the kill: a peer's SIGKILL can stall the graph's DDS traffic for over a second
    # (docs/faults.md, "A peer's SIGKILL stalls the graph": the driver published no joint state
    # for 1.73 s, so no frame and no tip was made); halting on it is the fail-safe answer
    t_end = figs['ended'][0] if figs['ended'] else figs['status'][-1][0]
    figs['tip_hole_s'] = _tip_hole_s(figs['tips'], figs['t_kill_ns'], t_end)
    first = figs['halted'][0][1]
    figs['first_halt'] = next((r for r in REASON.values() if f'halted: {r}' in first), first)
    if victim == 'nmpc' and figs['first_halt'] == REASON['tracker']:
        assert figs['tip_hole_s'] > TRACKING_TIMEOUT_S, (first, figs['tip_hole_s'])
    else:
        assert figs['first_halt'] == reason, first
    # it held, then ended the run; the victim's silence was detected by its own watchdog, in
    # time (the driver's log stamps: wall clock, real-time run), whatever halted first (the nmpc
    # run holds past the command timeout, HOLD_TIMEOUT_S)
    assert any(s.startswith('ended: held') for _, s in figs['status'])
    driver_log = (Path(figs['bag']).parent / 'logs' / 'robot_driver.log').read_text()
    detected = [float(t) for t, r in WATCHDOG_LOG.findall(driver_log) if r == reason]
    assert detected, driver_log[-2000:]
    figs['victim_detected_s'] = detected[0] - figs['t_kill_ns'] * 1e-9
    assert figs['victim_detected_s'] <= bound, (figs['victim_detected_s'], bound)
    _report(Path(figs['bag']).parents[2], figs)


@pytest.mark.slow
def test_sigkill_tracker_halts_driver_and_recorder_kill_leaves_a_readable_bag(
        tmp_path: Path) -> None:
    figs = _run_kill(tmp_path, 'tracker', kill_recorder=True)
    _check_halt(figs)
    # the recorder's launcher names the recorder and the signal
    assert figs['b_rc'] == 1, figs['b_out']
    assert re.search(r'process recorder \(pid \d+\) died during the run: killed by signal '
                     r'SIGKILL', figs['b_out']), figs['b_out'][-3000:]
    bag = Path(figs['bag'])
    info = figs['info']
    assert not (bag / 'metadata.yaml').exists()
    assert info.truncated and 'recovered' in info.note, info.note
    # the recovered bag holds the run from before the kill to past its end, without a hole:
    # joint samples from before the tracker's kill (``_check_halt``: moving_before) to after
    # the ended status, none more than 0.5 s apart (15 periods at 30 Hz).  Their number is not
    # a fixed one: it is the time from the recorder's subscription to its kill, and a tracker
    # whose first line came early was killed 0.2 s into the recording (83 samples, once,
    # against the > 100 this test asserted until session 10)
    t_joint = [t for t, _x, _v, _st in figs['joints']]
    ended = figs['ended']
    assert ended and t_joint and t_joint[-1] >= ended[0], (t_joint[-1:], ended)
    gaps = np.diff(np.asarray(t_joint)) * 1e-9
    assert gaps.max() < 0.5, gaps.max()
    assert info.topics['/robot/joint_states'].count == len(t_joint)
    out = subprocess.run([sys.executable, '-m', 'needle_tools.replay', str(bag),
                          '--topics', '/robot/status', '--rate', '100'],
                         capture_output=True, text=True, timeout=60, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'truncated' in (out.stdout + out.stderr), out.stdout + out.stderr
    said = [ln for ln in (out.stdout + out.stderr).splitlines() if 'truncated' in ln]
    print(f'recorder SIGKILL: BagReader: {info.note}; replay.py: {said[0]}')


@pytest.mark.slow
def test_sigkill_nmpc_halts_driver(tmp_path: Path) -> None:
    figs = _run_kill(tmp_path, 'nmpc', kill_recorder=False)
    _check_halt(figs)
    assert figs['b_rc'] == 0, figs['b_out'][-3000:]  # the rest of the graph stops cleanly
