"""The Jazzy ``main()`` idiom shared by every node."""

import sys
import time
from typing import Callable, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from needle_common.executor import LeanExecutor
from needle_common.parameters import ParameterError


def run_node(factory: Callable[[], Node], args: Optional[list[str]] = None) -> None:
    """
    Jazzy ``main()`` idiom: init, spin, clean shutdown on Ctrl-C or external shutdown.

    The node is spun by ``needle_common.executor.LeanExecutor`` (half the CPU per message of
    rclpy's single-threaded executor, ``scripts/bench_executor.py``).  A parameter of the
    wrong type or out of range ends the process with one line and exit code 2.
    """
    rclpy.init(args=args)
    node = None
    code = 0
    executor = LeanExecutor()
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
