"""
The DDS domain is left one process at a time (needle_common.leave).

Plain processes and a file lock, no ROS graph: a process that finds the lock free holds it
and names itself in the lock file; one that finds it held waits, then leaves without it after
``NEEDLE_LEAVE_WAIT_S`` and names the holder; ``NEEDLE_LEAVE_LOCK=off`` turns it off; the lock
file is per user and ROS domain.  The graph tests leave through it at every stop
(``run_node``, the launcher, the recorder, the tools, the test fixtures).
"""

import fcntl
import os
from pathlib import Path
import subprocess
import sys

import pytest

from needle_common import leave

pytestmark = pytest.mark.core

CHILD = """
import sys
from needle_common.leave import leaving
with leaving('child-under-test') as held:
    print('held', held, flush=True)
"""


def _child(env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', CHILD], capture_output=True, text=True,
                          timeout=60, env=env)


def _env(tmp: Path, **extra: str) -> dict:
    env = dict(os.environ)
    env[leave.LOCK_ENV] = str(tmp / 'leave.lock')
    env.update(extra)
    return env


def test_a_free_lock_is_held_and_names_its_holder(tmp_path: Path) -> None:
    out = _child(_env(tmp_path))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['held', 'True'], out.stdout
    pid, name = (tmp_path / 'leave.lock').read_text().split()
    assert name == 'child-under-test' and int(pid) > 0
    assert 'leave:' not in out.stderr


def test_a_held_lock_is_waited_for_then_the_holder_is_named(tmp_path: Path) -> None:
    path = tmp_path / 'leave.lock'
    with open(path, 'a+') as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        fh.write(f'{os.getpid()} the-holder\n')
        fh.flush()
        out = _child(_env(tmp_path, **{leave.WAIT_ENV: '0.2'}))
        # the child could not have it while this process held it: it left without it
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == ['held', 'False'], out.stdout
        assert f'held after 0.2 s by pid/name {os.getpid()} the-holder' in out.stderr, out.stderr
        assert path.read_text().split() == [str(os.getpid()), 'the-holder']
    # released: the next one has it
    out = _child(_env(tmp_path))
    assert out.stdout.split() == ['held', 'True'], out.stdout + out.stderr


def test_off_and_the_per_domain_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(leave.LOCK_ENV, 'off')
    assert leave.lock_path() is None
    with leave.leaving('x') as held:
        assert held is False
    monkeypatch.delenv(leave.LOCK_ENV)
    monkeypatch.setenv('ROS_DOMAIN_ID', '42')
    p42 = leave.lock_path()
    assert p42.name == 'domain-42.lock' and str(os.getuid()) in p42.parent.name
    assert leave.lock_path(domain_id=7).name == 'domain-7.lock'
    monkeypatch.setenv(leave.WAIT_ENV, 'nonsense')
    assert leave.wait_s() == leave.DEFAULT_WAIT_S
    # an unwritable lock place: the body still runs, without the lock, and says so
    (tmp_path / 'a-file').write_text('')
    monkeypatch.setenv(leave.LOCK_ENV, str(tmp_path / 'a-file' / 'leave.lock'))
    said = []
    with leave.leaving('x', warn=said.append) as held:
        assert held is False
    assert said and 'without it' in said[0]
