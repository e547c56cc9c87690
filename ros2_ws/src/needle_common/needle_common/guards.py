"""
Input guards of every node: a rate-limited rejector with counters, stamp and publisher checks.

Every node handles bad input the same way: a rejected message is counted per topic and logged
with its reason at most once per period per kind of reason, and the node keeps running.
"""

from collections import Counter
import math
import re
import time
from typing import Callable, Optional

from rclpy.node import Node

from needle_common.conversions import stamp_to_ns

_NUMBER = re.compile(r'[-+]?(?:\d+\.?\d*(?:e[-+]?\d+)?|nan|inf)', re.IGNORECASE)


class InputRejector:
    """
    Count rejected messages per reason and log each reason at most once per ``period_s``.

    ``reject(topic, reason)`` returns False so a callback can ``return rejector.reject(...)``.
    The rate limit is per topic and kind of reason: numbers in the reason do not make it new.
    """

    def __init__(self, node: Node, period_s: float = 2.0) -> None:
        self._node = node
        self._period_s = period_s
        self._last_log: dict[str, float] = {}
        self.counts: Counter[str] = Counter()
        self.logged = 0  # error lines written (the rest were rate-limited)

    def reject(self, topic: str, reason: str) -> bool:
        # rate-limited per kind of reason: the numbers in it (stamps, sizes, values) vary
        key = f'{topic}: {_NUMBER.sub("#", reason)}'
        self.counts[topic] += 1
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) >= self._period_s:
            self._last_log[key] = now
            self.logged += 1
            self._node.get_logger().error(
                f'rejected message on {topic}: {reason} '
                f'({self.counts[topic]} rejected on this topic so far)')
        return False

    @property
    def total(self) -> int:
        return sum(self.counts.values())


# A stamp further ahead of the receiving node's clock than this is rejected (sim time included:
# /clock reaches the processes of one graph within a few ms, so 1 s is a wide margin).
MAX_FUTURE_S = 1.0
# After this many consecutive stamps older than the newest accepted one, the source is taken to
# have restarted (a replay loop, a restarted driver): the guard re-anchors on the next stamp.
REARM_AFTER = 20


class StampGuard:
    """
    Per-topic stamp check: rejects duplicated, out-of-order and far-future stamps.

    ``accept(stamp)`` returns True for a stamp strictly after the newest accepted one and at most
    ``max_future_s`` ahead of the node's clock (the future check is skipped while the clock reads
    0, i.e. before the first /clock under ``use_sim_time``).  A rejected stamp goes through the
    node's ``InputRejector`` with the reason named (``duplicate stamp``, ``out-of-order stamp``,
    ``stamp ... ahead of the clock``).  After ``rearm_after`` consecutive out-of-order stamps the
    guard re-anchors (logged), so a restarted source is followed again.  ``now_ns`` replaces
    the node clock (e.g. the sim clock a node publishes itself).
    """

    def __init__(self, node: Node, topic: str, rejector: 'InputRejector',
                 max_future_s: float = MAX_FUTURE_S, rearm_after: int = REARM_AFTER,
                 now_ns: Optional[Callable[[], int]] = None) -> None:
        self._node = node
        self._now_ns = now_ns if now_ns is not None else (
            lambda: node.get_clock().now().nanoseconds)
        self.topic = topic
        self._rejector = rejector
        self._max_future_ns = int(max_future_s * 1e9)
        self._rearm_after = rearm_after
        self._older_in_row = 0
        self.last_ns: Optional[int] = None

    def accept(self, stamp: object) -> bool:
        t_ns = stamp_to_ns(stamp)
        now_ns = self._now_ns()
        if now_ns > 0 and t_ns > now_ns + self._max_future_ns:
            return self._rejector.reject(
                self.topic, f'stamp {t_ns * 1e-9:.3f} s is {(t_ns - now_ns) * 1e-9:.3f} s ahead '
                f'of the clock (limit {self._max_future_ns * 1e-9:g} s)')
        last = self.last_ns
        if last is not None and t_ns == last:
            return self._rejector.reject(self.topic,
                                         f'duplicate stamp {t_ns * 1e-9:.3f} s')
        if last is not None and t_ns < last:
            self._older_in_row += 1
            if self._older_in_row < self._rearm_after:
                return self._rejector.reject(
                    self.topic, f'out-of-order stamp {t_ns * 1e-9:.3f} s, '
                    f'{(last - t_ns) * 1e-9:.3f} s before the previous one')
            self._node.get_logger().warning(
                f'{self.topic}: {self._older_in_row} stamps in a row before {last * 1e-9:.3f} s: '
                f'source restarted? following it from {t_ns * 1e-9:.3f} s')
        self._older_in_row = 0
        self.last_ns = t_ns
        return True

    def reset(self) -> None:
        self.last_ns = None
        self._older_in_row = 0


class PublisherGuard:
    """
    Detects a second publisher on topics that must have one (checked by a 1 s node timer).

    ``watch(subscription, expected=1)`` registers a topic; ``extra(topic)`` is True while more
    than ``expected`` publishers are matched.  Each check that finds too many counts a rejection
    (reason ``N publishers, expected at most M``) through the ``InputRejector``, rate-limited.
    Per-message publisher identity is not available: Jazzy's MessageInfo holds timestamps and
    sequence numbers only, so the graph count is the evidence.
    """

    def __init__(self, node: Node, rejector: 'InputRejector', period_s: float = 1.0) -> None:
        self._node = node
        self._rejector = rejector
        self._subs: dict[str, tuple[object, int]] = {}
        self._extra: dict[str, int] = {}
        self._timer = node.create_timer(period_s, self.check)

    def watch(self, subscription: object, expected: int = 1) -> None:
        self._subs[subscription.topic_name] = (subscription, expected)

    def check(self) -> None:
        for topic, (sub, expected) in self._subs.items():
            n = sub.get_publisher_count()
            if n > expected:
                self._extra[topic] = n
                self._rejector.reject(topic, f'{n} publishers, expected at most {expected} '
                                      '(a second publisher on this topic)')
            else:
                self._extra.pop(topic, None)

    def extra(self, topic: str) -> bool:
        return any(t == topic or t.endswith('/' + topic.lstrip('/')) for t in self._extra)

    @property
    def topics_with_extra(self) -> dict[str, int]:
        return dict(self._extra)
