"""
ROS plumbing shared by every node of the stack (the only module here that imports rclpy).

QoS profiles as named constants, a counter of rejected inputs with rate-limited error logs,
time helpers and the Jazzy ``main()`` idiom.  The other packages depend on needle_model and
import these, so every node handles bad input the same way.
"""

from collections import Counter
import math
import time
from typing import Callable, Optional, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

# Image and tip-estimate streams: newest data matters, a lost sample is not retransmitted.
SENSOR_QOS = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
)
# Robot state and commands: reliable, a short history.
STATE_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
# Latched-style plan and path topics: a late joiner gets the last value.
LATCHED_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)


class InputRejector:
    """
    Count rejected messages per reason and log each reason at most once per ``period_s``.

    ``reject(topic, reason)`` returns False so a callback can ``return rejector.reject(...)``.
    """

    def __init__(self, node: Node, period_s: float = 2.0) -> None:
        self._node = node
        self._period_s = period_s
        self._last_log: dict[str, float] = {}
        self.counts: Counter[str] = Counter()

    def reject(self, topic: str, reason: str) -> bool:
        key = f'{topic}: {reason}'
        self.counts[topic] += 1
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) >= self._period_s:
            self._last_log[key] = now
            self._node.get_logger().error(
                f'rejected message on {topic}: {reason} '
                f'({self.counts[topic]} rejected on this topic so far)')
        return False

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def stamp_to_ns(stamp: object) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> object:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def all_finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def run_node(factory: Callable[[], Node], args: Optional[list[str]] = None,
             threads: int = 1) -> None:
    """Jazzy ``main()`` idiom: init, spin, clean shutdown on Ctrl-C or external shutdown."""
    rclpy.init(args=args)
    node = None
    executor = MultiThreadedExecutor(num_threads=threads) if threads > 1 else None
    try:
        node = factory()
        if executor is None:
            rclpy.spin(node)
        else:
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A SIGINT/SIGTERM shuts the context down asynchronously: a callback running at that
        # moment fails to publish (RCLError 'context is invalid') or a message take is
        # interrupted (RuntimeError).  That is a requested stop, not a failure.
        if rclpy.ok():
            raise
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
