"""
Leave the DDS domain one process at a time: the cure for a deadlock in Fast DDS's teardown.

**The deadlock** (found with gdb on nodes that hung at shutdown, docs/faults.md "Shutdown
hangs"): when the last node of a process is destroyed, rmw_fastrtps destroys the DDS
participant and first calls ``DomainParticipant::set_listener(nullptr)``, which waits, under
the participant's ``mtx_gs_``, until no discovery callback is running
(``cv_gs_.wait_until(lock, steady_clock::time_point::max(), ...)``).  The Fast DDS 2.14.5 of
the PyPI wheels is built against a glibc without ``pthread_cond_clockwait``, so libstdc++
converts that deadline to the system clock, the sum overflows, and ``pthread_cond_timedwait``
gets a negative time: it returns ``EINVAL`` at once *without releasing the mutex*.  The wait
loop spins holding ``mtx_gs_``, and a discovery callback that was running (a peer's reader or
writer removed, ``PDP::removeReaderProxyData``) can never take ``mtx_gs_`` to finish: the
process hangs until it is killed.  ``scripts/check_fastdds_teardown.py`` shows both halves on
this machine (the imported symbols of libfastrtps, glibc's answer to that deadline).

It needs a discovery callback running at the moment the participant is destroyed, which is
what happens when every process of a graph stops at once: each one's endpoint removals are
discovery callbacks in all the others, exactly while they destroy their own participants.

**The cure**: the processes of one ROS domain on this host destroy their nodes (the endpoints
and the participant) one at a time, under an exclusive ``flock`` on a file per user and
domain.  While one process leaves, the others are still there but quiet (their executors have
stopped; nothing of theirs changes in the graph), so no discovery callback runs in the leaving
process; a waiting process's own departure starts only after the previous one has finished.
A process leaves in 7-18 ms (15 publishers and 15 subscriptions, this machine), so a graph of
ten processes leaves within a fraction of a second.

The lock is released by the kernel if its holder dies.  A waiter that cannot have it within
``NEEDLE_LEAVE_WAIT_S`` (3 s) says which process holds it and leaves anyway: one stuck process
never holds the others.  ``NEEDLE_LEAVE_LOCK`` overrides the file (a path) or turns the
serialisation off (``off``).  Processes on other hosts, or outside this project, are not
serialised: their departures can still meet a leaving process here (rarely: a callback runs
for microseconds).
"""

from __future__ import annotations

from contextlib import contextmanager
import fcntl
import os
from pathlib import Path
import sys
import tempfile
import time
from typing import Callable, Iterator, Optional

LOCK_ENV = 'NEEDLE_LEAVE_LOCK'
WAIT_ENV = 'NEEDLE_LEAVE_WAIT_S'
DEFAULT_WAIT_S = 3.0
POLL_S = 0.002  # between attempts at the lock (a departure takes milliseconds)


def lock_path(domain_id: Optional[int] = None) -> Optional[Path]:
    """The lock file of this user's processes in ``domain_id`` (None: serialisation off)."""
    override = os.environ.get(LOCK_ENV, '').strip()
    if override.lower() == 'off':
        return None
    if override:
        return Path(override)
    if domain_id is None:
        try:
            domain_id = int(os.environ.get('ROS_DOMAIN_ID', '0') or 0)
        except ValueError:
            domain_id = 0
    base = Path(tempfile.gettempdir()) / f'needle-dds-leave-{os.getuid()}'
    return base / f'domain-{domain_id}.lock'


def wait_s() -> float:
    """How long a process waits for the lock before it leaves without it, s."""
    try:
        value = float(os.environ.get(WAIT_ENV, DEFAULT_WAIT_S))
    except ValueError:
        return DEFAULT_WAIT_S
    return value if value >= 0.0 else DEFAULT_WAIT_S


def _warn(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


@contextmanager
def leaving(who: str = '', domain_id: Optional[int] = None,
            warn: Callable[[str], None] = _warn) -> Iterator[bool]:
    """
    Hold this domain's leave lock around the body (destroy the nodes, shut the context down).

    Yields True when the lock is held, False when the body runs without it (serialisation
    off, no lock file possible, or the holder kept it beyond ``wait_s()``: ``warn`` names it).
    """
    path = lock_path(domain_id)
    fh = None
    held = False
    if path is not None:
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            fh = open(path, 'a+')  # noqa: SIM115 - closed below
        except OSError as exc:
            warn(f'leave: no leave lock ({path}: {exc}); leaving the DDS domain without it')
            fh = None
    if fh is not None:
        wait = wait_s()
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                held = True
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    break
                time.sleep(POLL_S)  # polling a lock held for milliseconds
            except OSError as exc:
                warn(f'leave: cannot lock {path}: {exc}; leaving the DDS domain without it')
                break
        if held:
            fh.seek(0)
            fh.truncate()
            fh.write(f'{os.getpid()} {who or Path(sys.argv[0]).name}\n')
            fh.flush()
        else:
            fh.seek(0)
            holder = fh.read().strip() or 'unknown'
            warn(f'leave: the leave lock {path} is still held after {wait:.1f} s by '
                 f'pid/name {holder}; leaving the DDS domain without it')
    try:
        yield held
    finally:
        if fh is not None:
            if held:
                try:
                    fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
                except OSError:
                    pass
            fh.close()


def leave(*nodes: object, context: object = None, who: str = '') -> None:
    """
    Destroy ``nodes`` and shut ``context`` (None: rclpy's default) down, under the leave lock.

    The nodes' executors must have been shut down first (they hold the nodes' handles).
    """
    import rclpy

    name = who or next((n.get_name() for n in nodes if n is not None), '')
    with leaving(name):
        for node in nodes:
            if node is not None:
                node.destroy_node()
        rclpy.try_shutdown(context=context)
