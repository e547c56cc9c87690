"""Command lines of the tools: our arguments, then ROS's after ``--ros-args``."""

import sys
from typing import Optional


def split_ros_args(argv: Optional[list[str]]) -> tuple[list[str], list[str]]:
    """Split a command line (default sys.argv[1:]) at ``--ros-args``: (ours, ROS's)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        return argv[:i], argv[i:]
    return argv, []
