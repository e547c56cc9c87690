"""
Tier B, issue 25 item 6: a node's shutdown never needs SIGKILL.

A node whose cleanup hangs after SIGTERM (here its ``destroy_node`` blocks) dumps every
thread's stack into its log and exits 1 after ``STOP_GRACE_S`` (faulthandler's C watchdog,
armed by ``run_node``); a process that ignores SIGTERM altogether is ended by the launcher's
SIGQUIT stage (stacks dumped, default action), not SIGKILL.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from needle_bringup.launcher import Child, stop_children

GRACE_S = 2  # NEEDLE_STOP_GRACE_S for the hanging node (the default is 8 s)

pytestmark = pytest.mark.node

HANGING_NODE = """
import time
from rclpy.node import Node
from needle_common.node import run_node

class Hangs(Node):
    def __init__(self):
        super().__init__('hangs_at_cleanup')
        print('up', flush=True)

    def destroy_node(self):
        time.sleep(600)  # a cleanup that never returns

run_node(Hangs)
"""

IGNORES_SIGTERM = """
import signal, time
from needle_common.node import arm_stop_watchdogs
signal.signal(signal.SIGQUIT, signal.SIG_IGN)  # as a background job of a script inherits it
arm_stop_watchdogs()
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print('up', flush=True)
def blocked_forever():
    time.sleep(600)
blocked_forever()
"""


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if text in path.read_text(errors='replace'):
            return
        time.sleep(0.02)  # polling a log file
    raise AssertionError(f'{text!r} not in {path}: {path.read_text(errors="replace")}')


def test_a_cleanup_that_hangs_after_sigterm_ends_the_process_with_its_stacks(
        tmp_path: Path) -> None:
    log = tmp_path / 'node.log'
    with log.open('wb') as fh:
        proc = subprocess.Popen([sys.executable, '-c', HANGING_NODE], stdout=fh,
                                stderr=subprocess.STDOUT,
                                env=dict(os.environ, NEEDLE_STOP_GRACE_S=str(GRACE_S)))
    try:
        _wait_for(log, 'up', proc)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=GRACE_S + 10.0)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text(errors='replace')
    print(f'\ncleanup hung: exit {code} {took:.2f} s after SIGTERM (NEEDLE_STOP_GRACE_S '
          f'{GRACE_S} s)')
    assert code == 1
    assert f'Timeout (0:00:{GRACE_S:02d})!' in text, text
    assert 'in destroy_node' in text  # the stack says where it hung


def test_the_launcher_ends_a_process_that_ignores_sigterm_without_sigkill(
        tmp_path: Path) -> None:
    child = Child('stubborn', [sys.executable, '-c', IGNORES_SIGTERM], tmp_path / 'stub.log')
    child.start(dict(os.environ))
    try:
        _wait_for(child.log_path, 'up', child.proc)
        stop_children([child], timeout_s=0.5)
    finally:
        if child.proc.poll() is None:
            child.proc.kill()
            child.proc.wait()
    text = child.log_path.read_text(errors='replace')
    assert child.escalation == 'SIGQUIT', child.report()
    assert child.poll() == -signal.SIGQUIT
    assert 'in blocked_forever' in text, text
