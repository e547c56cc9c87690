"""
Input guards of every node: a rate-limited rejector with counters, stamp and publisher checks.

Every node handles bad input the same way: a rejected message is counted per topic and logged
with its reason at most once per period per kind of reason, and the node keeps running.
"""

from collections import Counter, deque
import math
import re
import time
from typing import Any, Callable, Optional

from rclpy.node import Node

from needle_common.conversions import stamp_to_ns
from needle_common.identity import (
    child_of,
    describe,
    gid_host,
    layout_holds,
    own_host,
    pid_matches,
)

_NUMBER = re.compile(r'[-+]?(?:\d+\.?\d*(?:e[-+]?\d+)?|nan|inf)', re.IGNORECASE)
_DIGITS = re.compile(r'[-+]?\d+\.?\d*(?:e[-+]?\d+)?', re.IGNORECASE)  # nan/inf kept as words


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
        # per topic and kind of reason ('topic: reason', digits as '#'), for /diagnostics
        self.by_reason: Counter[str] = Counter()
        self.logged = 0  # error lines written (the rest were rate-limited)
        # distinct impostor publishers seen per topic (a process not pinned for it), and the
        # last one's description, for /diagnostics
        self.impostors: Counter[str] = Counter()
        self.last_impostor: dict[str, str] = {}

    def note_impostor(self, topic: str, who: str) -> None:
        self.impostors[topic] += 1
        self.last_impostor[topic] = who
        self._node.get_logger().error(f'impostor on {topic}: {who}')

    def reject(self, topic: str, reason: str) -> bool:
        # rate-limited per kind of reason: the numbers in it (stamps, sizes, values) vary
        key = f'{topic}: {_NUMBER.sub("#", reason)}'
        self.counts[topic] += 1
        self.by_reason[f'{topic}: {_DIGITS.sub("#", reason)}'] += 1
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


# -- one identified publisher per input -------------------------------------------------------
TRUSTED = 'trusted'
NO_PUBLISHER = 'no publisher'
AMBIGUOUS = 'ambiguous'
CHANGED = 'changed'
IMPOSTOR = 'impostor'  # a publisher from a process not pinned for the topic
UNIDENTIFIED = 'unidentified'  # matched, not yet in the graph: its process is unknown

# A message whose publisher the guard cannot name yet (matched, not yet in the graph; or a new
# writer's sequence numbers while the graph still shows the old one) is held, not dropped, until
# the graph says who sent it: a latched message is sent once, so a refusal would lose it for
# good.  Held at most HOLD_S (then refused, as before), at most HOLD_MAX per topic; while any is
# held the graph is asked again every RECHECK_S (and at every matched event and message).
HOLD_S = 2.0
HOLD_MAX = 100
RECHECK_S = 0.05

PINS_PARAM = 'pinned_publishers'
PARENT_PARAM = 'pinned_parent_pid'


class Pins:
    """
    Which processes may publish each guarded input (issue 25): pids per topic, or a parent.

    ``by_topic``: topic (relative, as subscribed) -> pids; ``parents``: topic -> a pid whose
    live child processes may publish it (the launcher, for a publisher it has not started
    yet); ``parent``: the same for every topic without an entry of its own; 0: none.  A topic
    with none of these is unpinned (any process; the guard warns at start).  The process of a
    publisher is read from its GID (``needle_common.identity``).
    """

    def __init__(self, by_topic: Optional[dict[str, list[int]]] = None, parent: int = 0,
                 parents: Optional[dict[str, int]] = None) -> None:
        self.by_topic = {k.lstrip('/'): list(v) for k, v in (by_topic or {}).items()}
        self.parents = {k.lstrip('/'): int(v) for k, v in (parents or {}).items()}
        self.parent = int(parent)

    @classmethod
    def parse(cls, items: list[str], parent: int = 0) -> 'Pins':
        """
        From ``['tracking/tip=1234', 'mpc/command=1240,1241', 'robot/joint_states=parent:1200']``.

        (the parameter's form: ``topic=pid[,pid...]`` or ``topic=parent:pid``).
        """
        by_topic: dict[str, list[int]] = {}
        parents: dict[str, int] = {}
        for item in items:
            if not item.strip():
                continue
            topic, sep, pids = item.partition('=')
            topic = topic.strip().lstrip('/')
            try:
                if pids.strip().startswith('parent:'):
                    parents[topic] = int(pids.strip()[len('parent:'):])
                    continue
                values = [int(p) for p in pids.split(',') if p.strip()]
            except ValueError:
                values = []
            if not sep or not topic or not values:
                raise ValueError(f'{PINS_PARAM}: {item!r} is not topic=pid[,pid...] or '
                                 'topic=parent:pid')
            by_topic.setdefault(topic, []).extend(values)
        return cls(by_topic, parent, parents)

    def _parent(self, topic: str) -> int:
        return self.parents.get(topic.lstrip('/'), self.parent)

    def pinned(self, topic: str) -> bool:
        return topic.lstrip('/') in self.by_topic or self._parent(topic) > 0

    def describe(self, topic: str) -> str:
        pids = self.by_topic.get(topic.lstrip('/'))
        if pids:
            return 'pinned pid ' + ', '.join(str(p) for p in pids)
        if self._parent(topic) > 0:
            return f'pinned: children of pid {self._parent(topic)}'
        return 'unpinned'

    def allows(self, topic: str, gid: bytes) -> bool:
        pids = self.by_topic.get(topic.lstrip('/'))
        if pids:
            return any(pid_matches(gid, p) for p in pids)
        if self._parent(topic) > 0:
            return child_of(gid, self._parent(topic))
        return True


def node_pins(node: Node) -> Pins:
    """The node's pins from its (read-only) parameters, declared here if not yet."""
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType

    if not node.has_parameter(PINS_PARAM):
        node.declare_parameter(PINS_PARAM, [''], ParameterDescriptor(
            type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True,
            description='processes allowed to publish each guarded input, as topic=pid[,pid]; '
                        'a publisher from any other process is an impostor (refused, halts '
                        'the robot driver); the launcher sets it'))
    if not node.has_parameter(PARENT_PARAM):
        node.declare_parameter(PARENT_PARAM, 0, ParameterDescriptor(
            type=ParameterType.PARAMETER_INTEGER, read_only=True,
            description='> 0: an input without its own pinned_publishers entry may be '
                        'published only by a child process of this pid (the launcher)'))
    items = [str(v) for v in (node.get_parameter(PINS_PARAM).value or [])]
    return Pins.parse(items, int(node.get_parameter(PARENT_PARAM).value or 0))


_ADMIT, _HOLD, _REFUSE = 'admit', 'hold', 'refuse'  # verdicts on one message


class _Stream:
    def __init__(self, topic: str, require_release: bool) -> None:
        self.topic = topic
        self.require_release = require_release
        self.sub: Any = None
        self.state = NO_PUBLISHER
        self.reason = 'no publisher has matched yet'
        self.trusted: Optional[tuple[str, bytes]] = None  # (node name, gid) of the trusted one
        self.publishers: list[tuple[str, bytes]] = []
        self.matched = 0
        self.last_seq: Optional[int] = None
        self.gaps = 0  # messages of the trusted stream that never arrived (sequence gaps)
        self.transients = 0  # publishers that matched and left between two matched events
        self.accepted = 0
        self.last_admit_ns: Optional[int] = None  # time.monotonic_ns() of the last admitted
        self.impostors: set[bytes] = set()  # GIDs of the impostors seen
        self.callback: Optional[Callable[[Any], None]] = None
        # (message, info, time.monotonic() it was held) of messages whose publisher is not
        # identified yet, oldest first
        self.held: deque[tuple[Any, Any, float]] = deque()
        self.held_total = 0  # messages ever held (admitted or refused later)


class SourceGuard:
    """
    One identified publisher per input: matched events, publisher identity, sequence numbers.

    In rclpy 7.1 (Jazzy) the ``MessageInfo`` of a message carries timestamps and the
    publication sequence number but no publisher GID, so streams are identified by what is
    there.  ``subscribe`` creates the subscription with a ``matched`` event callback, which
    reports at once when a publisher appears or leaves (no polling); the graph
    (``get_publishers_info_by_topic``) names it (node name, GID).  A message is admitted only
    while exactly one publisher is matched and it is the trusted one, and only if its
    publication sequence number is after the previous admitted one (a new writer starts at 1,
    so a short-lived foreign publisher is refused even before its matched event is handled).
    A message the guard cannot attribute yet is held, not dropped: one from a matched publisher
    the graph does not name yet (``unidentified``), and one whose sequence number is not the
    trusted stream's while the graph still shows only the trusted writer (a foreign writer, or
    the trusted one's successor not yet in the graph).  Held messages are judged again, in
    order, at every matched event, every message and every ``RECHECK_S`` while any is held:
    delivered once the graph names their writer as the trusted one, refused once it names
    another (or after ``HOLD_S``).  A latched input is sent once: dropping it for want of a
    graph update would lose it for good.

    States per topic: ``trusted``; ``no publisher``; ``ambiguous`` (more than one matched:
    refused until only one is left; its identity is checked again then; the matched count is
    also read from the middleware with every message, so the state never lags behind a matched
    event the executor has not handled yet); ``changed`` (the single
    publisher is not the trusted one: with ``require_release`` refused until ``release``, else
    logged and trusted).  ``on_change(topic, state, reason)`` is called on every change of
    state, so a driver can halt at once; also (as ``ambiguous``, the state staying
    ``trusted``) when a matched event shows that another publisher matched and left before
    the event was handled (a short-lived second publisher, counted in ``transients``).
    Refusals go through the node's ``InputRejector``.
    """

    def __init__(self, node: Node, rejector: 'InputRejector',
                 on_change: Optional[Callable[[str, str, str], None]] = None,
                 pins: Optional[Pins] = None) -> None:
        self._node = node
        self._rejector = rejector
        self._on_change = on_change
        self._streams: dict[str, _Stream] = {}
        self.pins = pins if pins is not None else node_pins(node)
        self._host: Optional[bytes] = None
        self._layout: Optional[bool] = None
        self._recheck: Any = None  # the timer that asks the graph again while a message is held

    def _allowed(self, topic: str, gid: bytes) -> bool:
        """The publisher ``gid`` is from a process pinned for ``topic`` (True: unpinned)."""
        if not self.pins.pinned(topic):
            return True
        if self._layout is None:
            self._layout = layout_holds(self._node)
            self._host = own_host(self._node)
            if not self._layout:
                self._node.get_logger().error(
                    'the Fast DDS GID layout does not carry the pid (needle_common.identity): '
                    'no publisher of a pinned input can be identified; all are refused')
        if not self._layout:
            return False
        if self._host is not None and gid_host(gid) != self._host:
            return False  # another host's process: not one this launcher started
        return self.pins.allows(topic, gid)

    def subscribe(self, msg_type: Any, topic: str, callback: Callable[[Any], None], qos: Any,
                  require_release: bool = False, **kwargs: Any) -> Any:
        """Create a guarded subscription: ``callback(msg)`` runs only for admitted messages."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        stream = _Stream(topic, require_release)
        stream.callback = callback
        self._streams[topic] = stream
        if not self.pins.pinned(topic) and topic.lstrip('/') != 'robot/stop':
            self._node.get_logger().warning(
                f'{topic}: unpinned: a publisher from any process is accepted (set '
                f'{PINS_PARAM} or {PARENT_PARAM} to pin it; the launcher does)')

        def on_message(msg: Any, info: Any) -> None:
            self._on_message(stream, msg, info)

        stream.sub = self._node.create_subscription(
            msg_type, topic, on_message, qos,
            event_callbacks=SubscriptionEventCallbacks(
                matched=lambda ev: self._on_matched(
                    stream, int(ev.current_count), int(getattr(ev, 'total_count_change', 0)),
                    int(getattr(ev, 'current_count_change', 0)))),
            **kwargs)
        return stream.sub

    # -- state -----------------------------------------------------------------------------
    def _graph_publishers(self, stream: _Stream) -> list[tuple[str, bytes]]:
        infos = self._node.get_publishers_info_by_topic(stream.sub.topic_name)
        return sorted((f'{i.node_namespace.rstrip("/")}/{i.node_name}', bytes(i.endpoint_gid))
                      for i in infos)

    def _on_matched(self, stream: _Stream, count: int, new_matches: int = 0,
                    net_change: int = 0) -> None:
        stream.matched = count
        before = stream.state
        before_gid = stream.trusted[1] if stream.trusted is not None else None
        self.refresh(stream.topic)
        # more publishers matched than are left: one came and went before this event was
        # handled (a short-lived publisher; its messages are refused by sequence number) ...
        transient = new_matches - max(net_change, 0)
        if (before_gid is not None and stream.trusted is not None
                and stream.trusted[1] != before_gid
                and all(g != before_gid for _, g in stream.publishers)):
            # ... unless the one that left is the trusted writer, replaced by the new one
            # (its unmatched and the new one's matched event handled as one)
            transient -= 1
        if transient > 0 and before == TRUSTED and stream.state == TRUSTED:
            stream.transients += transient
            reason = (f'{transient} other publisher(s) matched and left before the matched '
                      'event was handled (a short-lived second publisher)')
            self._node.get_logger().warning(f'{stream.topic}: {reason}')
            if self._on_change is not None:
                self._on_change(stream.topic, AMBIGUOUS, reason)
        # a publisher that came and went while the trusted one stayed: the held messages not
        # of the trusted stream were its (refused now)
        self._release_held(stream, final=transient > 0 and stream.state == TRUSTED
                           and stream.trusted is not None and stream.trusted[1] == before_gid)

    def refresh(self, topic: str) -> None:
        """Re-derive a topic's state from its matched count, the graph and the pins."""
        stream = self._streams[topic]
        stream.publishers = self._graph_publishers(stream)
        count = stream.matched
        names = ', '.join(describe(n, g) for n, g in stream.publishers) or 'unnamed'
        impostors = [(n, g) for n, g in stream.publishers if not self._allowed(topic, g)]
        for n, g in impostors:
            # counted and logged once per publisher, once the graph names its node
            if g not in stream.impostors and '_UNKNOWN_' not in n:
                stream.impostors.add(g)
                self._rejector.note_impostor(
                    topic, f'{describe(n, g)} is not a process pinned for it '
                    f'({self.pins.describe(topic)})')
        if impostors and count > 0:
            who = '; '.join(describe(n, g) for n, g in impostors)
            self._set(stream, IMPOSTOR, f'impostor {who} (not a pinned process: '
                      f'{self.pins.describe(topic)}); {count} publisher(s) matched')
        elif count <= 0:
            self._set(stream, NO_PUBLISHER, 'no publisher matched')
        elif count > 1:
            self._set(stream, AMBIGUOUS, f'{count} publishers matched ({names}); expected 1')
        elif len(stream.publishers) != 1 and self.pins.pinned(topic):
            # matched, not (or not only) in the graph yet: its process is unknown
            self._set(stream, UNIDENTIFIED, f'1 publisher matched, {len(stream.publishers)} '
                      f'in the graph ({names}): its process is not known yet')
        else:
            # the matched one; a QoS-incompatible extra publisher in the graph cannot deliver
            ident = (stream.publishers[0] if len(stream.publishers) == 1
                     else (names, b''.join(g for _, g in stream.publishers)))
            label = describe(*ident)
            if stream.trusted is None:
                stream.trusted = ident
                self._set(stream, TRUSTED, f'trusting {label}')
            elif ident[1] == stream.trusted[1]:
                # the same writer; its node name may have been unknown when it matched
                stream.trusted = ident
                self._set(stream, TRUSTED, f'trusting {label}')
            elif stream.require_release:
                self._set(stream, CHANGED, f'publisher changed from '
                          f'{describe(*stream.trusted)} to {label}: refused until a halt '
                          'and an explicit release')
            else:
                old = describe(*stream.trusted)
                stream.trusted = ident
                stream.last_seq = None  # the new writer counts from 1
                self._set(stream, TRUSTED, f'publisher changed from {old} to {label}; '
                          'trusting the new one')

    def _set(self, stream: _Stream, state: str, reason: str) -> None:
        if state == stream.state and reason == stream.reason:
            return
        if state != TRUSTED or stream.state != TRUSTED:
            stream.last_seq = None  # a new stream of sequence numbers
        stream.state, stream.reason = state, reason
        # (rclpy refuses two severities from one call site)
        if state == TRUSTED:
            self._node.get_logger().info(f'{stream.topic}: {reason}')
        else:
            self._node.get_logger().warning(f'{stream.topic}: {reason}')
        if self._on_change is not None:
            self._on_change(stream.topic, state, reason)

    def admit(self, topic: str, info: Any) -> bool:
        """True for a message of the trusted stream; refuses (with the reason) otherwise."""
        verdict, reason = self._judge(topic, info)
        if verdict == _ADMIT:
            return True
        return self._rejector.reject(topic, f'refused: {reason}')

    def _on_message(self, stream: _Stream, msg: Any, info: Any) -> None:
        """Deliver, hold or refuse one message (the held ones are looked at first)."""
        if stream.held:
            self._release_held(stream)
        if stream.held and stream.state == UNIDENTIFIED:
            self._hold(stream, msg, info)  # behind the held ones: they keep their order
            return
        verdict, reason = self._judge(stream.topic, info)
        if verdict == _ADMIT:
            stream.callback(msg)
        elif verdict == _HOLD:
            self._hold(stream, msg, info)
        else:
            self._rejector.reject(stream.topic, f'refused: {reason}')

    def _hold(self, stream: _Stream, msg: Any, info: Any) -> None:
        if len(stream.held) >= HOLD_MAX:
            stream.held.popleft()
            self._rejector.reject(stream.topic, f'refused: more than {HOLD_MAX} messages '
                                  'of publishers not identified yet')
        stream.held.append((msg, info, time.monotonic()))
        stream.held_total += 1
        if self._recheck is None:
            from rclpy.clock import Clock, ClockType
            self._recheck = self._node.create_timer(
                RECHECK_S, self._recheck_held, clock=Clock(clock_type=ClockType.STEADY_TIME))
        elif self._recheck.is_canceled():
            self._recheck.reset()

    def _recheck_held(self) -> None:
        for stream in self._streams.values():
            if stream.held:
                self._release_held(stream)
        if not any(s.held for s in self._streams.values()) and self._recheck is not None:
            self._recheck.cancel()

    def held(self, topic: str) -> int:
        """Messages of ``topic`` held now (their publisher not identified yet)."""
        return len(self._streams[topic].held)

    def _release_held(self, stream: _Stream, final: bool = False) -> None:
        """
        Deliver the held messages the graph now names the trusted publisher of, in order.

        Refuses those it names another publisher of, those held ``HOLD_S``, and with ``final``
        every one not of the trusted stream.
        """
        while stream.held:
            msg, info, since = stream.held[0]
            verdict, reason = self._judge(stream.topic, info)
            waited = time.monotonic() - since
            if verdict == _HOLD and waited < HOLD_S and not final:
                return  # not named yet: it and the later held ones wait (in order)
            stream.held.popleft()
            if verdict == _ADMIT:
                stream.callback(msg)
            elif verdict == _HOLD:
                self._rejector.reject(stream.topic, f'refused: {reason} (held {waited:.1f} s: '
                                      'the graph did not name it as the trusted one)')
            else:
                self._rejector.reject(stream.topic, f'refused: {reason}')

    def _judge(self, topic: str, info: Any) -> tuple[str, str]:
        """(_ADMIT, '') for a message of the trusted stream (booked); else why not."""
        stream = self._streams[topic]
        # the matched count from the middleware, now: a message can be taken before the
        # matched event that announced its publisher has been handled by the executor
        count = stream.sub.get_publisher_count() if stream.sub is not None else stream.matched
        if count != stream.matched:
            stream.matched = count
            self.refresh(topic)
        elif stream.state in (UNIDENTIFIED, IMPOSTOR) or (
                stream.trusted is not None and '_UNKNOWN_' in stream.trusted[0]):
            # not identified yet, or an impostor matched: ask the graph again (the node name
            # comes with discovery after the GID; a refusal path, so the cost is the attack's)
            # the writer matched before discovery gave its node name: ask the graph again
            # (the same GID stays trusted; the log then names the node)
            self.refresh(topic)
        if stream.state == UNIDENTIFIED:
            return _HOLD, stream.reason  # matched, the graph does not name it yet
        if stream.state != TRUSTED:
            return _REFUSE, stream.reason
        seq = info.get('publication_sequence_number') if isinstance(info, dict) else None
        if seq is not None and seq > 0:
            last = stream.last_seq
            if last is not None and seq <= last:
                # a publisher that left and another that came between two messages leave the
                # matched count at 1: the graph tells whether the writer changed
                self.refresh(topic)
                if stream.state == UNIDENTIFIED:
                    return _HOLD, stream.reason
                if stream.state != TRUSTED:
                    return _REFUSE, stream.reason
                last = stream.last_seq
            if last is not None and seq <= last:
                # another writer than the trusted one: a short-lived foreign one, or the
                # trusted one's successor that the graph does not show yet (held: the graph
                # decides; the messages of the trusted writer are not held up meanwhile)
                return _HOLD, (f'publication sequence number {seq} after {last} (not the '
                               'trusted stream)')
            if last is not None and seq > last + 1:
                stream.gaps += seq - last - 1
            stream.last_seq = seq
        stream.accepted += 1
        stream.last_admit_ns = time.monotonic_ns()
        return _ADMIT, ''

    def release(self, topic: str) -> bool:
        """Accept the single matched publisher of a ``changed`` topic as the trusted one."""
        stream = self._streams[topic]
        if stream.state != CHANGED or len(stream.publishers) != 1:
            return stream.state == TRUSTED
        stream.trusted = stream.publishers[0]
        self._set(stream, TRUSTED, f'released: trusting {stream.trusted[0]}')
        return True

    def state(self, topic: str) -> tuple[str, str]:
        s = self._streams[topic]
        return s.state, s.reason

    def trusted(self, topic: str) -> bool:
        return self._streams[topic].state == TRUSTED

    def topics(self) -> list[str]:
        """The guarded topics, in subscription order."""
        return list(self._streams)

    def age_s(self, topic: str) -> Optional[float]:
        """Wall seconds since the last admitted message of ``topic`` (None: none yet)."""
        last = self._streams[topic].last_admit_ns
        return None if last is None else (time.monotonic_ns() - last) * 1e-9

    def untrusted(self) -> dict[str, str]:
        """Topics not in the trusted state, with their reasons."""
        return {t: s.reason for t, s in self._streams.items() if s.state != TRUSTED}

    def gaps(self, topic: str) -> int:
        return self._streams[topic].gaps

    def publishers(self, topic: str) -> list[tuple[str, bytes]]:
        """(node name, GID) of the publishers in the graph at the last refresh."""
        return list(self._streams[topic].publishers)


CLOCK_FAULT_TOPIC = 'clock/fault'  # a sim-time node's clock fault, for the robot driver


class ClockMonitor:
    """
    Watches the node's ROS clock: a jump backwards and a second ``/clock`` source, in words.

    A backward jump (a restarted or replayed clock source) is caught at once by an rcl jump
    callback on the node's clock.  A second publisher on ``/clock`` is caught by the matched
    event of a ``/clock`` subscription of its own (issue 25): at once, and also when it matched
    and left before the event was handled (the cumulative count says so: a burst of tens of
    ms is seen), with a graph count every ``check_period_s`` as a fallback.  Each is logged as
    an error naming the publishers (node, GID, pid), counted, kept in ``fault`` (cleared by
    ``clear``), passed to ``on_fault(reason)`` (the driver halts) and, with ``report``,
    published on ``clock/fault`` (std_msgs/String, reliable), which the robot driver watches:
    a fault any sim-time node sees halts the robot.
    """

    def __init__(self, node: Node, on_fault: Optional[Callable[[str], None]] = None,
                 min_backward_s: float = 0.0, check_period_s: float = 1.0,
                 report: bool = True) -> None:
        from rclpy.clock import Clock, ClockType, JumpThreshold
        from rclpy.duration import Duration
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock as ClockMsg
        from std_msgs.msg import String

        self._node = node
        self._on_fault = on_fault
        self.fault = ''
        self.jumps = 0
        self.sources = 0
        self.transients = 0
        self.reports: list[str] = []
        self._seen: dict[bytes, str] = {}
        self._handle = node.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None,
                          min_backward=Duration(nanoseconds=-max(int(min_backward_s * 1e9), 1)),
                          on_clock_change=True),
            post_callback=self._on_jump)
        self._timer = node.create_timer(
            check_period_s, lambda: self._on_sources(node.count_publishers('/clock')),
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        # best effort matches any writer; the messages themselves are not used (depth 1)
        self._sub = node.create_subscription(
            ClockMsg, '/clock', lambda _msg: None,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
            # (no default QoS-warning handlers: a best-effort volatile reader matches any
            # writer, and each handler is one more entity every executor wake-up looks at)
            event_callbacks=SubscriptionEventCallbacks(matched=self._on_matched,
                                                       use_default_callbacks=False))
        self._report_pub = (node.create_publisher(String, CLOCK_FAULT_TOPIC, 10)
                            if report else None)

    def _publishers(self) -> str:
        for info in self._node.get_publishers_info_by_topic('/clock'):
            name = f'{info.node_namespace.rstrip("/")}/{info.node_name}'
            self._seen[bytes(info.endpoint_gid)] = name
        return '; '.join(describe(n, g) for g, n in sorted(self._seen.items())) or 'unnamed'

    def _on_matched(self, ev: Any) -> None:
        count = int(ev.current_count)
        new = int(getattr(ev, 'total_count_change', 0))
        net = int(getattr(ev, 'current_count_change', 0))
        gone = new - max(net, 0)  # matched and left before this event was handled
        names = self._publishers()
        if gone > 0:
            self.transients += gone
            self._report(f'{gone} /clock publisher(s) matched and left before the matched '
                         f'event was handled (a short-lived second clock source; seen: '
                         f'{names})')
        self._on_sources(max(count, self._node.count_publishers('/clock')), names)

    def _on_jump(self, jump: Any) -> None:
        delta_s = jump.delta.nanoseconds * 1e-9
        if delta_s < 0:
            self.jumps += 1
            self._report(f'/clock jumped back {-delta_s:.3f} s (a restarted or second clock '
                         'source?)')

    def _on_sources(self, count: int, names: str = '') -> None:
        was, self.sources = self.sources, count
        if count > 1 and was <= 1:
            self._report(f'{count} publishers on /clock ({names or self._publishers()}); '
                         'expected 1')

    def _report(self, reason: str) -> None:
        self.fault = reason
        self.reports.append(reason)
        self._node.get_logger().error(reason)
        if self._report_pub is not None:
            from std_msgs.msg import String

            try:
                self._report_pub.publish(String(data=reason))
            except Exception:  # noqa: BLE001 - a shutting-down context: the log has it
                pass
        if self._on_fault is not None:
            self._on_fault(reason)

    def clear(self) -> None:
        self.fault = ''
