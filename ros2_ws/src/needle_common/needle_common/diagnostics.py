"""
/diagnostics from every node: one ``diagnostic_msgs/DiagnosticStatus`` per node at 1 Hz.

``NodeDiagnostics(node, rejector, inputs)`` is the one helper every node uses (the role of
``diagnostic_updater``, which is not in the Jazzy wheels).  Once a second (wall clock, so a
stalled ``/clock`` does not silence it) it publishes a ``DiagnosticArray`` on ``/diagnostics``
holding one status named after the node, with these keys in this order:

- ``state``: what the node says it is doing (also the status message);
- ``rejected``: the messages its ``InputRejector`` refused, then ``rejected <topic>`` per topic
  and ``rejected <topic>: <reason>`` per kind of reason (numbers masked as ``#``, as the
  rejector's log rate limit does);
- per input: ``age <topic> [s]`` (since the last message; ``never``) and ``timeout <topic>
  [s]`` (``0`` = none); an input older than its timeout raises the level to WARN and is named
  in the message.  The inputs of a ``SourceGuard`` (``sources=``) are aged on the wall clock
  from the guard's admission times (no code in the callbacks); inputs given in ``inputs`` are
  aged on the node clock (or ``now_ns``) from ``touch(topic)`` calls;
- the node's own keys (confidence, decision time, limits, halt reason, ...).

The level is the worst of the node's own level and the input ages.  The node's part comes from
a callback returning ``Health``; nothing in the message path besides ``touch(topic)`` (one dict
store of the clock) is added to any callback.
"""

from dataclasses import dataclass, field
import math
from typing import Callable, Mapping, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from needle_common.guards import InputRejector, SourceGuard

TOPIC = '/diagnostics'  # absolute, as diagnostic_updater and the aggregators use it
PERIOD_S = 1.0  # wall seconds
HARDWARE_ID = 'needle_steering'
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = ('OK', 'WARN', 'ERROR', 'STALE')
# reliable, a few messages deep: one status a second per node, every one worth keeping
DIAGNOSTICS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE,
                             history=HistoryPolicy.KEEP_LAST, depth=10)


@dataclass
class Health:
    """
    The node's own part of its diagnostics.

    Attributes
    ----------
    state : one line, the node's state (the ``state`` key and the status message).
    level : ``OK``, ``WARN``, ``ERROR`` or ``STALE``.
    values : further keys, in order (numbers, strings, bools; None shows as ``none``).
    timeouts : input timeouts [s] that changed at run time (overrides the constructor's
        ``inputs``).

    """

    state: str
    level: int = OK
    values: dict[str, object] = field(default_factory=dict)
    timeouts: dict[str, float] = field(default_factory=dict)


def format_value(value: object) -> str:
    """One value as diagnostics text: floats to 6 significant digits, bools lower-case."""
    if value is None:
        return 'none'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return f'{value:.6g}' if math.isfinite(value) else str(value)
    return str(value)


def summary(values_s: Sequence[float]) -> dict[str, Optional[float]]:
    """
    ``p50``, ``p95`` and ``max`` of a window of durations (s); None for an empty window.

    Parameters
    ----------
    values_s : durations [s], any order.

    Returns
    -------
    dict with keys ``p50``, ``p95``, ``max`` (nearest-rank percentiles).

    """
    if not values_s:
        return {'p50': None, 'p95': None, 'max': None}
    ordered = sorted(values_s)
    n = len(ordered)

    def rank(q: float) -> float:
        return ordered[min(n - 1, max(0, math.ceil(q * n) - 1))]
    return {'p50': rank(0.50), 'p95': rank(0.95), 'max': ordered[-1]}


def status_values(health: Health, rejector: Optional[InputRejector],
                  ages_s: Mapping[str, Optional[float]],
                  timeouts_s: Mapping[str, float]) -> tuple[int, str, list[tuple[str, str]]]:
    """
    The level, message and key/value pairs of one node's status (no ROS).

    Parameters
    ----------
    health : the node's part.
    rejector : the node's input rejector (None: no ``rejected`` keys).
    ages_s : input -> seconds since its last message (None: never).
    timeouts_s : input -> timeout [s], 0 = none.

    Returns
    -------
    (level, message, [(key, value), ...])

    """
    level = health.level
    pairs: list[tuple[str, str]] = [('state', health.state)]
    if rejector is not None:
        pairs.append(('rejected', str(rejector.total)))
        pairs += [(f'rejected {t}', str(n)) for t, n in sorted(rejector.counts.items())]
        pairs += [(f'rejected {k}', str(n)) for k, n in sorted(rejector.by_reason.items())]
    stale = []
    for topic in ages_s:
        age = ages_s[topic]
        timeout = float(timeouts_s.get(topic, 0.0))
        pairs.append((f'age {topic} [s]', 'never' if age is None else f'{age:.3f}'))
        pairs.append((f'timeout {topic} [s]', format_value(timeout)))
        if age is not None and timeout > 0.0 and age > timeout:
            stale.append(f'{topic} {age:.2f} s old (timeout {timeout:g} s)')
    if stale:
        level = max(level, WARN)
    pairs += [(k, format_value(v)) for k, v in health.values.items()]
    message = health.state + (('; stale: ' + ', '.join(stale)) if stale else '')
    return level, message, pairs


class NodeDiagnostics:
    """
    Publish the node's status on ``/diagnostics`` once a second.

    Parameters
    ----------
    node : the node.
    report : returns the node's ``Health``, called once a second.
    rejector : the node's input rejector (its counters are listed).
    inputs : input topic -> timeout [s] (0 = none), in the order listed; aged from
        ``touch(topic)`` on ``now_ns``.
    sources : a ``SourceGuard`` whose topics not in ``inputs`` are listed too, aged on the wall
        clock from its admissions (timeouts from ``source_timeouts``, default 0 = none).
    source_timeouts : timeouts [s] of ``sources`` topics.
    now_ns : the clock the ``inputs`` ages are measured on (default: the node clock).
    period_s : wall seconds between statuses.

    """

    def __init__(self, node: Node, report: Callable[[], Health],
                 rejector: Optional[InputRejector] = None,
                 inputs: Optional[Mapping[str, float]] = None,
                 sources: Optional[SourceGuard] = None,
                 source_timeouts: Optional[Mapping[str, float]] = None,
                 now_ns: Optional[Callable[[], int]] = None,
                 period_s: float = PERIOD_S) -> None:
        self._node = node
        self._report = report
        self._rejector = rejector
        self._timeouts = dict(inputs or {})
        self._sources = sources
        self._source_timeouts = dict(source_timeouts or {})
        self._last_ns: dict[str, int] = {}
        self._now_ns = now_ns if now_ns is not None else (
            lambda: node.get_clock().now().nanoseconds)
        self._name = node.get_fully_qualified_name()
        self._pub = node.create_publisher(DiagnosticArray, TOPIC, DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.published = 0

    def touch(self, topic: str) -> None:
        """A message of input ``topic`` arrived now."""
        self._last_ns[topic] = self._now_ns()

    def build(self) -> DiagnosticStatus:
        """The node's status now."""
        health = self._report()
        self._timeouts.update(health.timeouts)
        now = self._now_ns()
        ages = {t: (None if t not in self._last_ns else max(now - self._last_ns[t], 0) * 1e-9)
                for t in self._timeouts}
        timeouts = dict(self._timeouts)
        if self._sources is not None:
            for topic in self._sources.topics():
                if topic not in ages:
                    ages[topic] = self._sources.age_s(topic)
                    timeouts[topic] = self._source_timeouts.get(topic, 0.0)
        level, message, pairs = status_values(health, self._rejector, ages, timeouts)
        return DiagnosticStatus(level=bytes([level]), name=self._name, message=message,
                                hardware_id=HARDWARE_ID,
                                values=[KeyValue(key=k, value=v) for k, v in pairs])

    def publish(self) -> None:
        msg = DiagnosticArray(status=[self.build()])
        msg.header.stamp = self._node.get_clock().now().to_msg()
        self._pub.publish(msg)
        self.published += 1
