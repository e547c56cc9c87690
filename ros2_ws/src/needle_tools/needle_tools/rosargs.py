"""Command lines of the tools: our arguments, then ROS's after ``--ros-args``; quiet ends."""

import functools
import os
import sys
from typing import Callable, Optional


def split_ros_args(argv: Optional[list[str]]) -> tuple[list[str], list[str]]:
    """Split a command line (default sys.argv[1:]) at ``--ros-args``: (ours, ROS's)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        return argv[:i], argv[i:]
    return argv, []


def quiet_pipe(main: Callable[..., int]) -> Callable[..., int]:
    """
    Wrap a tool's ``main``: a closed pipe (``| head``) ends it with 0, Ctrl-C with 130.

    Without this, ``needle_bag info BAG | head`` ends in a BrokenPipeError traceback (and a
    second one when the interpreter flushes stdout at exit); the output is redirected to
    /dev/null at that point, as the Python documentation recommends for SIGPIPE.
    """

    @functools.wraps(main)
    def wrapped(*args: object, **kwargs: object) -> int:
        try:
            code = main(*args, **kwargs)
            sys.stdout.flush()
            return code
        except BrokenPipeError:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            return 0
        except KeyboardInterrupt:
            return 130

    return wrapped
