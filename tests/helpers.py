"""Re-export of the conftest helpers for test modules (``from helpers import spin_until``)."""

from conftest import spin_until, wait_for_publishers, wait_for_subscribers

__all__ = ['spin_until', 'wait_for_publishers', 'wait_for_subscribers']
