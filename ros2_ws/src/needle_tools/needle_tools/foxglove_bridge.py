"""
Node ``foxglove_bridge``: the running graph in Foxglove, live (the shipped layout works on it).

The Foxglove SDK's WebSocket server (``foxglove-sdk`` 0.30, subprotocol ``foxglove.sdk.v1``: the
SDK's name for ``foxglove.websocket.v1``, the same messages) runs in this process; every
contract topic (docs/CONTRACT.md: images, markers, diagnostics, tips, paths, joint states,
plans, ...) is advertised as a channel with the ROS 2 schema (``ros2msg``, the message
definition of rosbags' Jazzy typestore, as a bag's MCAP schema) and the messages go out as their
CDR bytes, which Foxglove decodes itself: nothing is deserialized here. A channel is named by
its root topic (``/us/image``) also when the graph runs in a namespace (``/lab1/us/image`` is
subscribed), so the layout ``config/foxglove/needle_steering.json`` shows any namespace.

Nothing is taken from the graph for nobody: a topic is subscribed only while a Foxglove
client subscribes its channel (the server listener's ``on_subscribe`` / ``on_unsubscribe``,
called from the server's threads, wake the executor through a guard condition), so the bridge
costs the graph nothing while no one looks.  Subscriptions are polled (``needle_common.executor``)
and drained at ``drain_hz`` (wall clock): one wake-up per drain, not per message.

Parameters: ``port`` (8765, Foxglove's default; 0 picks a free one, logged), ``host``
(127.0.0.1; 0.0.0.0 to serve another host), ``drain_hz`` (30).  Connect Foxglove to
``ws://HOST:PORT`` and import the layout.
"""

from __future__ import annotations

import threading
from typing import Any, Optional

from rclpy.node import Node

from needle_common.contract import CONTRACT_TOPICS, resolve_topic
from needle_common.executor import drain, poll
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_tools.bag import resolve_msg_class, type_definition


class FoxgloveBridgeNode(Node):
    """Serve the contract topics over the Foxglove WebSocket protocol."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('foxglove_bridge', **kwargs)
        import foxglove
        from foxglove.websocket import Capability

        port = declare(self, 'port', 8765, 'WebSocket port (0: a free one)', lo=0, hi=65535,
                       read_only=True)
        host = declare(self, 'host', '127.0.0.1', 'interface to listen on', read_only=True)
        drain_hz = declare(self, 'drain_hz', 30.0, 'rate the subscriptions are drained at',
                           lo=1.0, hi=1000.0, units='Hz', read_only=True)
        from needle_tools.recorder import contract_qos

        self._qos = contract_qos
        ns = self.get_namespace()
        self._ctx = foxglove.Context()
        self._channels: dict[int, tuple[str, str, str, Any]] = {}  # id -> ros topic, type, ...
        for topic, (msgtype, kind) in CONTRACT_TOPICS.items():
            known = type_definition(msgtype)
            if known is None or resolve_msg_class(msgtype) is None:
                continue
            ch = foxglove.Channel(topic, message_encoding='cdr', context=self._ctx,
                                  schema=foxglove.Schema(name=msgtype, encoding='ros2msg',
                                                         data=known[0].encode()))
            self._channels[ch.id()] = (resolve_topic(topic, ns), msgtype, kind, ch)
        self._lock = threading.Lock()
        self._wanted: dict[int, int] = {}  # channel id -> subscribed clients
        self._subs: dict[int, Any] = {}  # channel id -> ROS subscription
        self.sent = 0
        self._changed = self.create_guard_condition(self._sync)
        self.server = foxglove.start_server(
            name='needle_steering', host=host, port=port, context=self._ctx,
            server_listener=self, capabilities=[Capability.Time])
        self.port = self.server.port
        self._timer = self.create_timer(1.0 / drain_hz, self._drain)
        self.get_logger().info(f'foxglove_bridge: ws://{host}:{self.port} '
                               f'({len(self._channels)} channels)')

    # -- server listener (called from the server's threads) -----------------------------------
    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._wanted[channel.id] = self._wanted.get(channel.id, 0) + 1
        self._changed.trigger()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._wanted[channel.id] = max(0, self._wanted.get(channel.id, 0) - 1)
        self._changed.trigger()

    # -- the executor's side ------------------------------------------------------------------
    def _sync(self) -> None:
        """Subscribe the topics some client wants, drop those no client wants any more."""
        with self._lock:
            wanted = {cid for cid, n in self._wanted.items() if n > 0}
        for cid in wanted - set(self._subs):
            if cid not in self._channels:
                continue
            topic, msgtype, kind, ch = self._channels[cid]

            def forward(data: bytes, info: Any, ch: Any = ch) -> None:
                t = int(info.get('received_timestamp', 0)) if isinstance(info, dict) else 0
                ch.log(data, log_time=t or None)
                self.sent += 1

            self._subs[cid] = poll(self.create_subscription(
                resolve_msg_class(msgtype), topic, forward, self._qos(kind, 10), raw=True))
        for cid in set(self._subs) - wanted:
            self.destroy_subscription(self._subs.pop(cid))

    def _drain(self) -> None:
        if self._subs:
            drain(self)
        self.server.broadcast_time(self.get_clock().now().nanoseconds)

    def subscribed_topics(self) -> list[str]:
        """The ROS topics subscribed now (some client watches their channels)."""
        return sorted(self._channels[cid][0] for cid in self._subs)

    def destroy_node(self) -> None:
        server: Optional[Any] = getattr(self, 'server', None)
        if server is not None:
            server.stop()
        super().destroy_node()


def main(args: Optional[list[str]] = None) -> None:
    run_node(FoxgloveBridgeNode, args=args)


if __name__ == '__main__':
    main()
