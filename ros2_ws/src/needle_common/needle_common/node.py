"""The Jazzy ``main()`` idiom shared by every node."""

from typing import Callable, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def run_node(factory: Callable[[], Node], args: Optional[list[str]] = None) -> None:
    """Jazzy ``main()`` idiom: init, spin, clean shutdown on Ctrl-C or external shutdown."""
    rclpy.init(args=args)
    node = None
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A SIGINT/SIGTERM shuts the context down asynchronously: a callback running at that
        # moment fails to publish (RCLError 'context is invalid') or a message take is
        # interrupted (RuntimeError).  That is a requested stop, not a failure.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
