"""
A lean single-threaded executor for the node processes.

rclpy's ``SingleThreadedExecutor`` rebuilds its wait set in Python on every wake-up (a context
manager, a filter and a list per entity; the parameter services and the QoS event handlers of
every publisher and subscription are entities too) and wraps each callback in a ``Task`` whose
end triggers its guard condition, which wakes the wait set once more for nothing.  Measured on a
subscriber of 100 Hz joint states: about 1 ms of CPU per message (``scripts/bench_executor.py``).

``LeanExecutor`` keeps the entity lists and the handles between wake-ups (rebuilt only when a
node gains or loses an entity, or a node is added or removed), refills the same ``WaitSet`` with
one call per entity, and runs the ready callbacks directly, in the order timers, subscriptions
(each drained of at most ``max_take`` queued messages), clients, waitables, guard conditions.
Callbacks run one at a time, so every callback group behaves as mutually exclusive; coroutine
callbacks are run as tasks.  It is used by ``needle_common.node.run_node`` (every
node process); in-process tests keep using rclpy's executors, which run the same callbacks.

Entities that need no quick answer are kept out of the wait set every wake-up re-fills: the
services (parameter, lifecycle and type-description services: a node has 7 or more) and the
QoS event handlers rclpy adds to every publisher and subscription for its incompatible-QoS and
incompatible-type warnings (two per endpoint), and every event handler of a polled
subscription (below).  They are polled in a wait set of their own, without blocking, after a
wake-up at least ``slow_period_s`` (0.1 s) after the previous poll, and the wait ends for a
poll ``slow_max_s`` (1 s) after it at the latest: a node woken often anyway (every node of the
graph) polls them with no wake-up of its own, and a wake-up for a message costs one entry per
subscription, timer, guard condition and matched-event handler instead of all of them.  A
parameter request or a QoS warning is served within ``slow_period_s`` of a busy node's next
wake-up, within ``slow_max_s`` on an idle one.

**Polled subscriptions.**  A node that only uses a topic's messages at its own tick (a timer
that computes from what the callbacks stored) marks the subscription with ``poll(sub)`` and
calls ``drain(node)`` at the start of that tick.  ``LeanExecutor`` leaves polled subscriptions
out of its wait set, so their messages wait in the middleware's history (its QoS depth) and
the process is not woken for each of them; ``drain`` then runs their callbacks, oldest
reception first across the node's polled subscriptions.  Under any other executor a polled
subscription is an ordinary one and ``drain`` finds nothing to do, so the callbacks see the
same messages in either case, only later.  Every process wake-up costs CPU (about 0.3-0.6 ms
of a Python process here, most of it the cold path of waking, taking and converting one
message), so this is the executor's main saving for nodes fed faster than they compute.

**rclpy's private internals live here, and only here** (tests/test_packaging.py checks it):
``LeanExecutor`` uses ``Node._subscriptions`` / ``_timers`` / ... (the entity lists),
``Executor._guard`` / ``_sigint_gc`` / ``_tasks`` and the ``rclpy.impl`` ``WaitSet``;
``RCLError`` and ``parameter_override`` wrap the two other private names the nodes need.  They
are written against rclpy ``TESTED_RCLPY``: ``make_executor`` returns a ``LeanExecutor`` on
that version and rclpy's public ``SingleThreadedExecutor``, with a warning, on any other (or
when the internals are missing), which runs the same callbacks (polled subscriptions become
ordinary ones, above).
"""

from __future__ import annotations

from contextlib import ExitStack
import importlib.metadata
import inspect
import threading
import time
from typing import Any, Optional
import warnings

from rclpy.context import Context
from rclpy.event_handler import EventHandler, QoSPublisherEventType, QoSSubscriptionEventType
from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.subscription import Subscription
from rclpy.task import Task

try:  # private: the C extension's WaitSet (LeanExecutor) and RCLError
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
except ImportError:  # pragma: no cover - another rclpy layout: make_executor falls back
    _rclpy = None

#: the rclpy release whose private internals this module is written against
TESTED_RCLPY = '7.1.6'
_RCLPY_DISTS = ('ros-jazzy-rclpy', 'ros-rclpy', 'rclpy')  # the PyPI wheel first (README)
#: rclpy's error of a failed rcl call (a publish on a shut-down context, ...)
RCLError: type = getattr(_rclpy, 'RCLError', RuntimeError)


def rclpy_version() -> str:
    """The installed rclpy's version ('' when no distribution says)."""
    for dist in _RCLPY_DISTS:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return ''


def internals_missing() -> list[str]:
    """The private rclpy names this module imports that this rclpy lacks (none: all there)."""
    return [] if _rclpy is not None and hasattr(_rclpy, 'WaitSet') else ['rclpy.impl WaitSet']


def make_executor(*, context: Optional[Context] = None, version: Optional[str] = None,
                  **kw: Any) -> Executor:
    """
    ``LeanExecutor`` on the tested rclpy, else rclpy's ``SingleThreadedExecutor`` and a warning.

    ``version`` overrides the installed rclpy's (tests); ``kw`` go to ``LeanExecutor``.
    """
    found = rclpy_version() if version is None else version
    missing = internals_missing()
    if found == TESTED_RCLPY and not missing:
        return LeanExecutor(context=context, **kw)
    why = (f'rclpy {found or "(unknown version)"}, not the tested {TESTED_RCLPY}'
           if found != TESTED_RCLPY else f'rclpy lacks {", ".join(missing)}')
    warnings.warn(f"needle_common.executor: {why}: using rclpy's SingleThreadedExecutor "
                  '(the same callbacks, more CPU per message)', RuntimeWarning, stacklevel=2)
    return SingleThreadedExecutor(context=context)


def parameter_override(node: Any, name: str) -> Any:
    """The value ``node`` was given for parameter ``name`` at construction (None: none)."""
    return getattr(node, '_parameter_overrides', {}).get(name)  # private, no public accessor

#: QoS events that only log a warning: polled with the services (``slow_period_s``)
SLOW_EVENTS = frozenset({
    QoSPublisherEventType.RCL_PUBLISHER_OFFERED_INCOMPATIBLE_QOS,
    QoSPublisherEventType.RCL_PUBLISHER_INCOMPATIBLE_TYPE,
    QoSSubscriptionEventType.RCL_SUBSCRIPTION_REQUESTED_INCOMPATIBLE_QOS,
    QoSSubscriptionEventType.RCL_SUBSCRIPTION_INCOMPATIBLE_TYPE,
})


POLLED = '_needle_polled'
DRAINED = '_needle_drained'  # set by a LeanExecutor that leaves the subscription to drain()


def poll(sub: Subscription) -> Subscription:
    """Mark ``sub`` as polled: its callback runs from ``drain`` (see the module docstring)."""
    setattr(sub, POLLED, True)
    return sub


def drain(node: Any, max_take: int = 1000) -> int:
    """
    Run the callbacks of ``node``'s polled subscriptions for every message waiting.

    Only subscriptions a ``LeanExecutor`` left out of its wait set are taken (under another
    executor their callbacks have already run).  Messages are delivered oldest reception first
    across the subscriptions; returns how many were delivered.
    """
    waiting: list[tuple[int, int, Any, Any, Any]] = []
    for sub in list(node.subscriptions):
        if not getattr(sub, DRAINED, False):
            continue
        for _ in range(max_take):
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:
                break
            if taken is None:
                break
            msg, info = taken
            waiting.append((int(info.get('received_timestamp', 0)), len(waiting), sub, msg,
                            info))
    waiting.sort(key=lambda w: (w[0], w[1]))
    for _, _, sub, msg, info in waiting:
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            result = sub.callback(msg)
        else:
            result = sub.callback(msg, info)
        if inspect.iscoroutine(result):
            result.close()
            raise TypeError(f'drain: coroutine callback on polled {sub.topic_name} is not '
                            'supported')
    return len(waiting)


def _is_slow(waitable: Any) -> bool:
    return isinstance(waitable, EventHandler) and waitable.event_type in SLOW_EVENTS


class LeanExecutor(Executor):
    """Single-threaded executor with a persistent wait set (see the module docstring)."""

    def __init__(self, *, context: Optional[Context] = None, max_take: int = 10,
                 slow_period_s: float = 0.1, slow_max_s: float = 1.0) -> None:
        super().__init__(context=context)
        self._max_take = max(1, int(max_take))
        self._slow_period = max(float(slow_period_s), 0.0)
        self._slow_max = max(float(slow_max_s), self._slow_period)
        self._next_slow = 0.0
        self._slow_set: Any = None
        self._slow_waitables: list[Any] = []
        self._signature: Optional[tuple[Any, ...]] = None
        self._stack: Optional[ExitStack] = None
        self._wait_set: Any = None
        self._subs: list[Any] = []
        self._timers: list[Any] = []
        self._services: list[Any] = []
        self._clients: list[Any] = []
        self._guards: list[Any] = []
        self._waitables: list[Any] = []
        self.wakeups = 0
        self.rebuilds = 0
        # held while spinning: shutdown() from another thread waits for the wait to end before
        # it releases the handles the wait set uses
        self._spin_lock = threading.Lock()

    # -- the entity lists ---------------------------------------------------------------------
    def _current_signature(self) -> tuple[Any, ...]:
        sig: list[Any] = []
        for node in self.get_nodes():
            sig.append((id(node), len(node._subscriptions), len(node._timers),
                        len(node._services), len(node._clients), len(node._guards),
                        len(node._Node__waitables)))
        return tuple(sorted(sig))

    def _release(self) -> None:
        if self._stack is not None:
            self._stack.close()
        self._stack = None
        self._wait_set = None
        self._slow_set = None

    def _rebuild(self) -> None:
        self._release()
        self.rebuilds += 1
        nodes = self.get_nodes()
        stack = ExitStack()
        subs, timers, services, clients, guards, waitables = [], [], [], [], [], []

        def enter(entity: Any, handle: Any, into: list[Any]) -> None:
            try:
                stack.enter_context(handle)
            except InvalidHandle:
                return
            into.append(entity)

        for node in nodes:
            for s in node.subscriptions:
                if getattr(s, POLLED, False):
                    setattr(s, DRAINED, True)  # drain() takes its messages
                    continue
                enter(s, s.handle, subs)
            for t in node.timers:
                enter(t, t.handle, timers)
            for s in node.services:
                enter(s, s.handle, services)
            for c in node.clients:
                enter(c, c.handle, clients)
            for g in node.guards:
                enter(g, g.handle, guards)
            for w in node.waitables:
                enter(w, w, waitables)
        own = []
        for g in (self._guard, self._sigint_gc):
            if g is not None:
                enter(g, g.handle, own)
        stack.enter_context(self._context.handle)
        # a polled subscription's event handlers go with the slow entities: in the wait set,
        # they make the wait return at once while the subscription holds messages
        of_polled = {id(h) for node in nodes for s in node.subscriptions
                     if getattr(s, POLLED, False) for h in getattr(s, 'event_handlers', ())}
        slow, fast = [], []
        for w in waitables:
            (slow if _is_slow(w) or id(w) in of_polled else fast).append(w)
        self._wait_set = self._make_wait_set(len(subs), len(guards) + len(own), len(timers),
                                             len(clients), 0, fast)
        self._slow_set = self._make_wait_set(0, 0, 0, 0, len(services), slow)
        self._stack = stack
        self._subs, self._timers, self._services = subs, timers, services
        self._clients, self._guards, self._waitables = clients, guards + own, fast
        self._slow_waitables = slow
        self._signature = self._current_signature()

    def _make_wait_set(self, n_subs: int, n_guards: int, n_timers: int, n_clients: int,
                       n_services: int, waitables: list[Any]) -> Any:
        n_events = 0
        for w in waitables:
            n = w.get_num_entities()
            n_subs += n.num_subscriptions
            n_guards += n.num_guard_conditions
            n_timers += n.num_timers
            n_clients += n.num_clients
            n_services += n.num_services
            n_events += n.num_events
        return _rclpy.WaitSet(n_subs, n_guards, n_timers, n_clients, n_services, n_events,
                              self._context.handle)

    # -- spinning -----------------------------------------------------------------------------
    def spin_once(self, timeout_sec: Optional[float] = None) -> None:
        """
        Wait (at most ``timeout_sec``; None: forever) and run every ready callback.

        Returns at once after ``shutdown``; raises ``ExternalShutdownException`` when the
        context is shut down (a signal), as rclpy's executors do.
        """
        with self._spin_lock:
            if self._is_shutdown:
                self._release()
                return
            self._spin_once(timeout_sec)

    def _spin_once(self, timeout_sec: Optional[float]) -> None:
        if not self._context.ok():
            raise ExternalShutdownException()
        self._run_tasks()
        if self._wait_set is None or self._current_signature() != self._signature:
            self._rebuild()
        ws = self._wait_set
        ws.clear_entities()
        for s in self._subs:
            ws.add_subscription(s.handle)
        for t in self._timers:
            ws.add_timer(t.handle)
        for c in self._clients:
            ws.add_client(c.handle)
        for g in self._guards:
            ws.add_guard_condition(g.handle)
        for w in self._waitables:
            w.add_to_wait_set(ws)
        timeout_ns = -1 if timeout_sec is None or timeout_sec < 0 else int(timeout_sec * 1e9)
        if self._services or self._slow_waitables:
            # the wait ends for a poll of the slow entities slow_max_s after the last at most
            due = self._next_slow - self._slow_period + self._slow_max
            to_slow = int(max(due - time.monotonic(), 0.0) * 1e9)
            timeout_ns = to_slow if timeout_ns < 0 else min(timeout_ns, to_slow)
        ws.wait(timeout_ns)
        self.wakeups += 1
        if self._is_shutdown:
            self._release()
            return
        if not self._context.ok():
            raise ExternalShutdownException()
        guards_ready = set(ws.get_ready_entities('guard_condition'))
        timers_ready = set(ws.get_ready_entities('timer'))
        subs_ready = set(ws.get_ready_entities('subscription'))
        clients_ready = set(ws.get_ready_entities('client'))
        ready_waitables = [w for w in self._waitables if w.is_ready(ws)]
        if self._sigint_gc is not None and self._sigint_gc.handle.pointer in guards_ready:
            # SIGINT/SIGTERM: rclpy triggers this before it shuts the context down; a take
            # now can fail on the closing context, so nothing more is run
            raise ExternalShutdownException()
        if self._guard is not None and self._guard.handle.pointer in guards_ready:
            self._signature = None  # add/remove node, new task, shutdown: rebuild next time
        for t in self._timers:
            if t.handle.pointer in timers_ready:
                try:
                    with t.handle:
                        if not t.handle.is_timer_ready():
                            continue
                        t.handle.call_timer()
                except InvalidHandle:
                    continue
                self._call(t.callback)
        for s in self._subs:
            if s.handle.pointer in subs_ready:
                self._take_messages(s)
        for c in self._clients:
            if c.handle.pointer in clients_ready:
                try:
                    with c.handle:
                        header, response = c.handle.take_response(c.srv_type.Response)
                except InvalidHandle:
                    continue
                if header is None:
                    continue
                try:
                    future = c.get_pending_request(header.request_id.sequence_number)
                except KeyError:
                    continue
                future._set_executor(self)
                future.set_result(response)
        for w in ready_waitables:
            data = w.take_data()
            for future in getattr(w, '_futures', ()):
                future._set_executor(self)
            self._call(w.execute, data)
        for g in self._guards:
            if (g is not self._guard and g is not self._sigint_gc
                    and g.handle.pointer in guards_ready and g.callback is not None):
                self._call(g.callback)
        if time.monotonic() >= self._next_slow and self._signature is not None:
            self._poll_slow()
        self._run_tasks()

    def _poll_slow(self) -> None:
        """Serve the services and the warning-only QoS events that are ready (no blocking)."""
        self._next_slow = time.monotonic() + self._slow_period
        ws = self._slow_set
        if ws is None or not (self._services or self._slow_waitables):
            return
        ws.clear_entities()
        for s in self._services:
            ws.add_service(s.handle)
        for w in self._slow_waitables:
            w.add_to_wait_set(ws)
        ws.wait(0)
        services_ready = set(ws.get_ready_entities('service'))
        for s in self._services:
            if s.handle.pointer in services_ready:
                try:
                    with s.handle:
                        request, header = s.handle.service_take_request(s.srv_type.Request)
                except InvalidHandle:
                    continue
                if header is None:
                    continue
                response = self._call(s.callback, request, s.srv_type.Response())
                s.send_response(response, header)
        for w in [w for w in self._slow_waitables if w.is_ready(ws)]:
            self._call(w.execute, w.take_data())

    def _take_messages(self, s: Subscription) -> None:
        message_only = s._callback_type is Subscription.CallbackType.MessageOnly
        for _ in range(self._max_take):
            try:
                with s.handle:
                    msg_info = s.handle.take_message(s.msg_type, s.raw)
            except InvalidHandle:
                return
            if msg_info is None:
                return
            if message_only:
                self._call(s.callback, msg_info[0])
            else:
                self._call(s.callback, *msg_info)

    def _call(self, callback: Any, *args: Any) -> Any:
        result = callback(*args)
        if inspect.iscoroutine(result):
            task = Task(result, executor=self)  # run it to its first await now
            task()
            if not task.done():
                with self._tasks_lock:
                    self._tasks.append((task, None, None))
                return None
            return task.result()
        return result

    def _run_tasks(self) -> None:
        if not self._tasks:
            return
        with self._tasks_lock:
            tasks = list(self._tasks)
        for task, _, _ in tasks:
            if not task.done() and not task.executing():
                task()
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not t[0].done()]

    def spin_once_until_future_complete(self, future: Any,
                                        timeout_sec: Optional[float] = None) -> None:
        """As ``spin_once`` (the future wakes the executor when done)."""
        future.add_done_callback(lambda _f: self.wake())
        self.spin_once(getattr(timeout_sec, 'timeout', timeout_sec))

    def shutdown(self, timeout_sec: Optional[float] = None) -> bool:
        """Stop: wake a spinning thread, release the handles it held, then rclpy's shutdown."""
        with self._shutdown_lock:
            if not self._is_shutdown and self._guard is not None:
                self._is_shutdown = True
                self._guard.trigger()
        self._is_shutdown = True
        wait = 5.0 if timeout_sec is None or timeout_sec < 0 else float(timeout_sec)
        got = self._spin_lock.acquire(timeout=wait)
        try:
            if got:
                self._release()
                self._signature = None
        finally:
            if got:
                self._spin_lock.release()
        return super().shutdown(timeout_sec) and got
