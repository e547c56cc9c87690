"""
The live view: ``foxglove_bridge`` serves the contract topics over the Foxglove WebSocket protocol.

A client speaking the Foxglove WebSocket protocol (the ``websockets`` package; subprotocol
``foxglove.sdk.v1``, the SDK's name for ``foxglove.websocket.v1``; the bridge on an ephemeral
port) subscribes the channels the shipped layout shows (the annotated image, the
markers, diagnostics, the tips, the paths) and receives each kind as its ROS 2 CDR bytes with
the ``ros2msg`` schema; a topic is subscribed in the graph only while a client watches it.
"""

import json
import struct
import threading
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray
from helpers import spin_until, wait_for_subscribers
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image
from visualization_msgs.msg import Marker, MarkerArray

from needle_common.diagnostics import DIAGNOSTICS_QOS
from needle_common.qos import SENSOR_QOS, STATE_QOS

pytestmark = pytest.mark.node

WATCHED = {'/us/image_annotated': Image, '/viz/markers': MarkerArray,
           '/diagnostics': DiagnosticArray, '/tracking/tip': PointStamped,
           '/sim/tip_truth': PointStamped, '/model/prediction': PoseArray,
           '/tracking/cutting_path': PoseArray}


class Client(threading.Thread):
    """A Foxglove WebSocket client: advertise, subscribe the WATCHED channels, collect data."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.channels: dict[str, dict[str, Any]] = {}
        self.got: dict[str, bytes] = {}
        self.server_info: dict[str, Any] = {}
        self.subprotocol = ''
        self.error: BaseException | None = None
        self.done = threading.Event()
        self.subscribed = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        try:
            # the SDK (0.30) names the protocol foxglove.sdk.v1: foxglove.websocket.v1 renamed,
            # the same messages (the Foxglove app offers both)
            with connect(f'ws://127.0.0.1:{self.port}', proxy=None, compression=None,
                         subprotocols=['foxglove.sdk.v1', 'foxglove.websocket.v1'],
                         max_size=2**24, close_timeout=2.0) as ws:
                self.subprotocol = ws.subprotocol
                by_sub: dict[int, str] = {}
                while not self.done.is_set():
                    try:
                        frame = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg['op'] == 'serverInfo':
                            self.server_info = msg
                        elif msg['op'] == 'advertise':
                            for ch in msg['channels']:
                                self.channels[ch['topic']] = ch
                            if set(WATCHED) <= set(self.channels) and not by_sub:
                                subs = [{'id': k + 1, 'channelId': self.channels[t]['id']}
                                        for k, t in enumerate(WATCHED)]
                                by_sub = {s['id']: t for s, t in zip(subs, WATCHED)}
                                ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))
                                self.subscribed.set()
                        continue
                    if frame[0] == 0x01:  # message data: sub id u32, log time u64, payload
                        sub_id, _log_time = struct.unpack_from('<IQ', frame, 1)
                        self.got.setdefault(by_sub[sub_id], bytes(frame[13:]))
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
            self.subscribed.set()


def test_a_foxglove_client_receives_every_kind_of_contract_topic(ros_context, executor) -> None:
    import rclpy

    from needle_tools.foxglove_bridge import FoxgloveBridgeNode

    bridge = FoxgloveBridgeNode(context=ros_context,
                                parameter_overrides=[Parameter('port', value=0)])
    executor.add_node(bridge)
    assert bridge.port > 0 and bridge.subscribed_topics() == []  # nobody looks: nothing taken
    client = Client(bridge.port)
    client.start()
    try:
        assert spin_until(executor, client.subscribed.is_set, timeout=20.0)
        assert client.error is None, client.error
        assert client.subprotocol == 'foxglove.sdk.v1'
        assert client.server_info['name'] == 'needle_steering'
        ch = client.channels['/us/image_annotated']
        assert (ch['encoding'], ch['schemaName'], ch['schemaEncoding']) == (
            'cdr', 'sensor_msgs/msg/Image', 'ros2msg')
        assert 'uint8[] data' in ch['schema']
        assert spin_until(executor, lambda: bridge.subscribed_topics() == sorted(WATCHED),
                          timeout=20.0)
        src = rclpy.create_node('graph', context=ros_context)
        executor.add_node(src)
        qos = {'/us/image_annotated': SENSOR_QOS, '/tracking/tip': SENSOR_QOS,
               '/sim/tip_truth': SENSOR_QOS, '/diagnostics': DIAGNOSTICS_QOS}
        pubs = {t: src.create_publisher(cls, t, qos.get(t, STATE_QOS))
                for t, cls in WATCHED.items()}
        for pub in pubs.values():
            assert wait_for_subscribers(executor, pub)
        img = Image(height=2, width=3, encoding='rgb8', step=9, data=bytes(range(18)))
        msgs = {'/us/image_annotated': img,
                '/viz/markers': MarkerArray(markers=[Marker(ns='needle', id=0)]),
                '/diagnostics': DiagnosticArray(status=[DiagnosticStatus(name='tracker',
                                                                         message='ok')]),
                '/tracking/tip': PointStamped(point=Point(x=0.05, y=0.001)),
                '/sim/tip_truth': PointStamped(point=Point(x=0.05, y=0.0012)),
                '/model/prediction': PoseArray(poses=[Pose(), Pose()]),
                '/tracking/cutting_path': PoseArray(poses=[Pose()])}

        def publish_until_received() -> bool:
            for t, pub in pubs.items():
                if t not in client.got:
                    pub.publish(msgs[t])  # best effort: again until one arrives
            return set(client.got) == set(WATCHED) or client.error is not None

        assert spin_until(executor, publish_until_received, timeout=30.0), sorted(client.got)
        assert client.error is None, client.error
        for t, cls in WATCHED.items():
            assert deserialize_message(client.got[t], cls) == msgs[t], t
    finally:
        client.done.set()
        # spun while the client closes (the bridge's unsubscribe wakes the executor)
        spin_until(executor, lambda: not client.is_alive(), timeout=10.0)
        client.join(1)
    # the client left: the bridge drops its subscriptions
    assert spin_until(executor, lambda: bridge.subscribed_topics() == [], timeout=20.0)
    assert bridge.sent >= len(WATCHED)
