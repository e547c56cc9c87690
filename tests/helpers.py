"""Re-export of the conftest helpers for test modules (``from helpers import spin_until``)."""

from typing import Any

from conftest import spin_until, wait_for_publishers, wait_for_subscribers

__all__ = ['activate_driver', 'spin_until', 'wait_for_publishers', 'wait_for_subscribers']


def activate_driver(node: Any) -> None:
    """Configure and activate a lifecycle robot_driver in-process (asserting both succeed)."""
    from rclpy.lifecycle import TransitionCallbackReturn

    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    res = node.trigger_activate()
    assert res == TransitionCallbackReturn.SUCCESS, node.lifecycle_note
