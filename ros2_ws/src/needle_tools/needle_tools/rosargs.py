"""Command lines of the tools: our arguments, then ROS's after ``--ros-args``; quiet ends."""

import functools
import os
import sys
from typing import Callable, Optional


def verb_node(name: str, **kwargs: object) -> object:
    """
    The node of a verb (or of the discovery daemon): no endpoint the graph need discover.

    Every endpoint of a joining participant is discovered and matched by every participant of
    the graph (SEDP in Fast DDS's threads of each process).  A default rclpy node brings 15 a
    verb never uses: 6 parameter services and the type-description service (a request and a
    reply endpoint each) and the /rosout publisher.  A verb has none of them (its output is
    its stdout); the /parameter_events publisher stays (rclpy always creates it).
    """
    import rclpy
    from rclpy.parameter import Parameter

    return rclpy.create_node(
        name, start_parameter_services=False, enable_rosout=False,
        parameter_overrides=[Parameter('start_type_description_service', value=False)],
        **kwargs)


def ros_args_error(ros_args: list[str]) -> Optional[str]:
    """
    None when rcl parses ``ros_args`` (``--ros-args ...``), else one line saying why not.

    rcl's own parser (``rclpy.utilities.remove_ros_args``: no context, no DDS participant),
    its message without the C source locations it appends (``..., at
    /project/src/rcl/arguments.c:380``).
    """
    if not ros_args:
        return None
    from rclpy.utilities import remove_ros_args

    try:
        remove_ros_args(['x', *ros_args])
    except Exception as exc:  # noqa: BLE001 - RCLInvalidROSArgsError, UnknownROSArgsError
        text = str(exc).split(', at /')[0].strip()
        if type(exc).__name__ == 'UnknownROSArgsError':
            text = f'unknown ROS arguments {text}'
        return f'--ros-args: {text}'
    return None


def split_ros_args(argv: Optional[list[str]],
                   tool: str = '') -> tuple[list[str], list[str]]:
    """
    Split a command line (default sys.argv[1:]) at ``--ros-args``: (ours, ROS's).

    Malformed ROS arguments end the tool with one line naming them and exit code 2
    (``TOOL: --ros-args: Failed to parse ROS arguments: Couldn't parse remap rule: ...``),
    before anything starts: not an rcl traceback, and not one per node started.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if '--ros-args' not in argv:
        return argv, []
    i = argv.index('--ros-args')
    ours, ros = argv[:i], argv[i:]
    why = ros_args_error(ros)
    if why:
        name = tool or os.path.basename(sys.argv[0] or 'tool')
        print(f'{name}: {why}', file=sys.stderr)
        raise SystemExit(2)
    return ours, ros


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
