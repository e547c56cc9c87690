"""The Jazzy ``main()`` idiom shared by every node."""

import os
import sys
import time
from typing import Callable, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from needle_common.executor import make_executor
from needle_common.parameters import ParameterError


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
        # the executor holds the node's handles between wake-ups: release them first, so the
        # node's entities are destroyed now rather than at interpreter exit
        executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        sys.exit(code)
