"""The Jazzy ``main()`` idiom shared by every node."""

import faulthandler
import os
import signal
import sys
import time
from typing import Callable, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from needle_common.executor import make_executor
from needle_common.leave import leave
from needle_common.parameters import ParameterError

# Once the node is stopping, its cleanup (executor, node, context, interpreter exit) gets this
# long; if it hangs (issue 25: a writer towards a peer that was SIGKILLed, a thread inside a
# C call), faulthandler dumps every thread's stack into the log and the process exits 1, so the
# launcher never needs SIGKILL and the log says where it hung.  8 s: under the launcher's 10 s
# stop stage, above the slowest clean exit seen (viz at load average 20: over 5 s, with no
# Python frame, i.e. in the interpreter's finalization).  NEEDLE_STOP_GRACE_S overrides it.
STOP_GRACE_S = float(os.environ.get('NEEDLE_STOP_GRACE_S', '8.0'))


def arm_stop_watchdogs() -> None:
    """
    SIGQUIT dumps every thread's stack, then ends the process (no GIL needed for either).

    faulthandler's handler is C: it runs even while the main thread is blocked in a C call
    holding the GIL, where no Python signal handler (and none of rclpy's shutdown) can run.
    The launcher sends SIGQUIT when SIGTERM did not end a node within its stop stage.  The
    chained action is the default one even where SIGQUIT came ignored: a background job of a
    shell without job control (``nohup launcher ... &`` in a script) inherits SIG_IGN for it,
    and then the stack was dumped but the node lived on until the launcher's SIGKILL.
    """
    try:
        signal.signal(signal.SIGQUIT, signal.SIG_DFL)
        faulthandler.register(signal.SIGQUIT, all_threads=True, chain=True)
    except (AttributeError, RuntimeError, ValueError):  # no SIGQUIT (not Linux)
        pass


def single_threaded_kernels() -> None:
    """
    Run OpenCV's kernels on the calling thread only (``cv2.setNumThreads(1)``).

    A node is one of ten processes on a machine of a few cores: its parallelism is the
    processes.  OpenCV's pthreads pool would split a frame's small per-band calls over the
    cores, and its worker then spins in ``sched_yield`` waiting for the next call (``perf record
    -a`` of a real-time graph run: one worker thread, 9.6 % of a core, most of it in
    ``sched_yield``; us_sim took 8-12 % of a core less without the pool, docs/performance.md).
    A user who sets ``OPENCV_FOR_THREADS_NUM`` keeps that setting.
    """
    if os.environ.get('OPENCV_FOR_THREADS_NUM'):
        return
    cv2 = sys.modules.get('cv2')
    if cv2 is None:
        # not imported (yet): OpenCV reads this when it loads (no import, no 15 MB, here)
        os.environ['OPENCV_FOR_THREADS_NUM'] = '1'
        return
    cv2.setNumThreads(1)


def end_signal_thread() -> None:
    """
    Ignore SIGINT/SIGTERM from now on and join rclpy's signal thread, before any teardown.

    rclpy's handler wakes a thread of its own that triggers every executor's SIGINT guard
    condition, walking the global list without a lock, then shuts the contexts down.  Woken by
    the first trigger, this thread shut its executor down and so freed that guard condition and
    the list under the signal thread, when the signal thread had been preempted in the walk:
    SIGSEGV in ``rcl_trigger_guard_condition`` from rclpy's thread, 0.04-0.15 s after SIGTERM
    (the driver and the predictor in ``test_kill``, a core dump of a reproduction: 1 of 20
    stops with a peer SIGKILLed just before).  ``uninstall_signal_handlers`` joins that thread,
    so the walk has ended when it returns; SIGINT/SIGTERM are ignored first (the stop is under
    way, and rclpy would otherwise restore the default action, which kills), so rclpy keeps
    them ignored.  The watchdogs (faulthandler's timer, the launcher's SIGQUIT) still end a
    stop that hangs.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, signal.SIG_IGN)
        except (ValueError, OSError):  # not the main thread
            return
    try:
        from rclpy.signals import uninstall_signal_handlers

        uninstall_signal_handlers()
    except Exception:  # noqa: BLE001 - another rclpy: its own shutdown path applies
        pass


def run_node(factory: Callable[[], Node], args: Optional[list[str]] = None) -> None:
    """
    Jazzy ``main()`` idiom: init, spin, clean shutdown on Ctrl-C or external shutdown.

    The node is spun by ``needle_common.executor.LeanExecutor`` (half the CPU per message of
    rclpy's single-threaded executor, ``scripts/bench_executor.py``), or by rclpy's
    ``SingleThreadedExecutor`` with a warning on an rclpy other than the tested one
    (``make_executor``).  A parameter of the
    wrong type or out of range ends the process with one line and exit code 2.
    """
    single_threaded_kernels()
    arm_stop_watchdogs()
    rclpy.init(args=args)
    node = None
    code = 0
    executor = make_executor()
    try:
        node = factory()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        # a wrong type or an out-of-range value: one line naming it, no traceback
        print(f'error: {exc}', file=sys.stderr, flush=True)
        code = 2
    except Exception:
        # A SIGINT/SIGTERM shuts the context down asynchronously: a callback running at that
        # moment fails to publish (RCLError 'context is invalid') or a message take is
        # interrupted (RuntimeError).  That is a requested stop, not a failure.
        # The signal handler shuts the context down just after waking the executor: give it
        # a moment before calling the exception a failure.
        deadline = time.monotonic() + 0.5
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        if rclpy.ok():
            raise
    finally:
        # from here on the process must end within STOP_GRACE_S (stacks dumped if it hangs)
        faulthandler.dump_traceback_later(STOP_GRACE_S, exit=True)
        end_signal_thread()
        # the executor holds the node's handles between wake-ups: release them first, so the
        # node's entities are destroyed now rather than at interpreter exit
        executor.shutdown(timeout_sec=1.0)
        # one process of the domain at a time (needle_common.leave: a Fast DDS teardown
        # deadlock when a peer's departure is being processed meanwhile)
        leave(node)  # named after the node (None: no node was made)
    if code:
        sys.exit(code)
