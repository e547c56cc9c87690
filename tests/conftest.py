"""
Shared pytest fixtures: ROS isolation for in-process node tests, and the test tiers.

Every test process claims its own ROS domain id (a localhost TCP port held for the life of the
process, the domain_coordinator idea), discovery is restricted to localhost, each test gets a
private rclpy ``Context``, and executors are shut down in teardown so no spinning thread
survives interpreter exit.

Tests import the installed packages (``scripts/setup_env.sh`` installs ``ros2_ws/src/*``); nothing
here touches ``sys.path``.  Every test carries exactly one tier marker (``core``, ``node``,
``graph``, registered in pytest.ini), from a ``pytestmark = pytest.mark.<tier>`` line after the
module's imports; collection stops with the list of tests that have none, so ``-m core`` never
skips a module silently.
"""

import gc
import os
import socket
import subprocess
import sys
import time
from typing import Callable, Iterator

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
os.environ.setdefault('RCUTILS_LOGGING_BUFFERED_STREAM', '1')
# OpenBLAS on one thread, in this process and every process a test starts (set before numpy
# is imported: OpenBLAS reads it when it loads; nothing imports numpy before this conftest).
# With its default two threads on this 2-core machine, each of the many small LAPACK calls
# waits for a second thread that shares the cores with other processes: the two
# plant-vs-fe_reference tests took 1.3 + 1.6 s on one thread and 14.1 + 11.4 s on two (load
# average 3), 31.6 + 31.5 s in a whole-suite run; tests/needle_sim 32 vs 57 s, tests/evaluation
# 42 vs 53 s (``OPENBLAS_NUM_THREADS=1|2 python -m pytest tests/<dir>``).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

TIERS = ('core', 'node', 'graph')

_DOMAIN_PORT_BASE = 22119  # same base port as ament's domain_coordinator
_domain_lock: socket.socket | None = None


def _claim_domain_id() -> int:
    """Claim a ROS domain id no other local process holds (1..101), by binding a port."""
    global _domain_lock
    start = 1 + os.getpid() % 101
    for k in range(101):
        did = 1 + (start + k - 1) % 101
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(('127.0.0.1', _DOMAIN_PORT_BASE + did))
        except OSError:
            sock.close()
            continue
        _domain_lock = sock
        return did
    raise RuntimeError('no free ROS domain id on this machine (1..101 all claimed)')


DOMAIN_ID = _claim_domain_id()
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)


@pytest.fixture(scope='session')
def ros_domain_id() -> int:
    return DOMAIN_ID


@pytest.fixture
def ros_context(ros_domain_id: int) -> Iterator[object]:
    """Give a private, initialised rclpy Context; shut it down afterwards."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        yield ctx
    finally:
        close_context(ctx)


def close_context(ctx: object) -> None:
    """
    Shut ``ctx`` down and destroy it, after collecting the nodes its test left behind.

    A node a test did not destroy (one whose ``__init__`` raised on a refused parameter, one
    in a reference cycle with its callbacks) keeps its context's DDS participant and threads
    alive until the garbage collector finalizes it, at whatever line of a later test
    allocates then.  Destroying its DDS entities there raced that test's discovery and
    deadlocked the suite inside Fast DDS (``PDP::removeReaderProxyData``, waiting on a mutex,
    from ``gc_collect_main`` in a yaml parse): collected here, at the test's end with its
    context still up, they go while nothing else runs.  (The deadlock itself is Fast DDS's
    ``set_listener(nullptr)`` at participant teardown, docs/faults.md "Shutdown hangs": the
    fixtures leave the domain under ``needle_common.leave``'s lock, as every process does.)
    """
    import rclpy

    from needle_common.leave import leaving

    with leaving('pytest'):  # the collected nodes and the context leave the DDS domain here
        gc.collect()
        # What survived is alive now (imported modules, fixtures, caches): frozen, the next
        # test's collection scans only what that test allocated, not the whole session's heap
        # again (0.1 s a test on this machine, some 300 tests).  What was still referenced
        # here and is garbage later is collected at the module's end
        # (``_collect_after_module``).
        gc.freeze()
        rclpy.try_shutdown(context=ctx)
        ctx.destroy()


def _managed(ex: object) -> Iterator[object]:
    """Yield ``ex``; afterwards shut it down and destroy the nodes it had."""
    try:
        yield ex
    finally:
        from needle_common.leave import leaving

        nodes = list(ex.get_nodes())
        ex.shutdown(timeout_sec=2.0)
        with leaving('pytest'):  # one process of the domain at a time (needle_common.leave)
            for node in nodes:
                node.destroy_node()


@pytest.fixture
def executor(ros_context: object) -> Iterator[object]:
    """Give a SingleThreadedExecutor on the private context; its nodes are destroyed after."""
    from rclpy.executors import SingleThreadedExecutor

    yield from _managed(SingleThreadedExecutor(context=ros_context))


@pytest.fixture
def lean_executor(ros_context: object) -> Iterator[object]:
    """Give the node processes' LeanExecutor on the private context, managed as ``executor``."""
    from needle_common.executor import LeanExecutor

    yield from _managed(LeanExecutor(context=ros_context))


def spin_until(executor: object, condition: Callable[[], bool], timeout: float = 10.0,
               step: float = 0.02) -> bool:
    """Spin ``executor`` until ``condition()`` is true or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=step)
    return bool(condition())


def wait_for_subscribers(executor: object, publisher: object, count: int = 1,
                         timeout: float = 10.0) -> bool:
    """Spin until ``publisher`` has matched ``count`` subscriptions (never a fixed sleep)."""
    return spin_until(executor, lambda: publisher.get_subscription_count() >= count, timeout)


def wait_for_publishers(executor: object, subscription: object, count: int = 1,
                        timeout: float = 10.0) -> bool:
    """Spin until ``subscription`` has matched ``count`` publishers."""
    return spin_until(executor, lambda: subscription.get_publisher_count() >= count, timeout)


@pytest.fixture(scope='module', autouse=True)
def _collect_after_module() -> Iterator[None]:
    """After a module (its fixtures closed, nothing running), collect what was frozen."""
    yield
    gc.unfreeze()
    gc.collect()
    gc.freeze()


@pytest.fixture(scope='session', autouse=True)
def _clean_fastdds_shm() -> Iterator[None]:
    """Remove Fast DDS shared-memory segments left by killed processes, before and after."""
    def clean() -> None:
        try:
            subprocess.run(['fastdds', 'shm', 'clean'], capture_output=True, timeout=20)
        except (OSError, subprocess.SubprocessError):
            pass
    clean()
    yield
    clean()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Refuse a collected test without exactly one tier marker (``core``, ``node``, ``graph``)."""
    bad: dict[str, set[str]] = {}
    for item in items:
        tiers = {m.name for m in item.iter_markers() if m.name in TIERS}
        if len(tiers) != 1:
            bad.setdefault(item.nodeid.split('::')[0], set()).update(tiers)
    if bad:
        lines = [f'  {path}: {", ".join(sorted(t)) if t else "none"}'
                 for path, t in sorted(bad.items())]
        raise pytest.UsageError(
            'every test module needs exactly one tier marker, `pytestmark = pytest.mark.core`'
            ' (pure), `.node` (in-process nodes) or `.graph` (subprocess graph), after its '
            'imports; tiers found:\n' + '\n'.join(lines))
