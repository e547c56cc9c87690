"""
Tier B: needle_igtl's nodes over real TCP, with pyigtl's own classes on the other end.

- Frames and probe poses from a pyigtl ``OpenIGTLinkServer`` through igtl_source, us_ingest
  and the tracker (``probe_source: pose``) give the same tips, bit for bit, as the same frames
  and joint states replayed from a bag into a tracker (``probe_source: joint_states``).
- igtl_source reconnects after the server goes away and a new one comes up on the port.
- Each malformed message is refused with its reason, counted, and the node keeps running.
- A pyigtl ``OpenIGTLinkClient`` receives igtl_sink's POINT, POLYDATA and TRANSFORM messages
  with the right values in mm (through a non-identity tissue -> RAS).
- A video written by OpenCV's VideoWriter, played through video_source: tips within 1 px of the
  bag's with the lossless FFV1, within the tracker's own error with the lossy MJPG.
"""

import signal
import struct
from typing import Any

from helpers import spin_until, wait_for_subscribers
from igtl_frames import (
    frames,
    N_FRAMES,
    PIXEL_MM,
    probe_mm,
    stamp_s,
    T0_NS,
    truths,
    write_bag,
)
import numpy as np
import pyigtl
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter

from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_tools.bag import BagReader

pytestmark = pytest.mark.node


def _ns(stamp: Any) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def pyigtl_server(port: int = 0) -> pyigtl.OpenIGTLinkServer:
    """Pyigtl's server on ``port`` (0: ephemeral), without the signal handlers it installs."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


@pytest.fixture(scope='module')
def imgs() -> list[np.ndarray]:
    return frames(N_FRAMES)


class Tips:
    """A subscriber of tracking/tip collecting tips by stamp."""

    def __init__(self, ctx: object, name: str) -> None:
        from geometry_msgs.msg import PointStamped

        self.node = Node(name, context=ctx)
        self.tips: dict[int, tuple[float, float, float]] = {}
        self.node.create_subscription(PointStamped, 'tracking/tip', self._on, SENSOR_QOS)

    def _on(self, m: Any) -> None:
        self.tips[_ns(m.header.stamp)] = (m.point.x, m.point.y, m.point.z)


def _tracker(ctx: object, probe_source: str) -> Any:
    from needle_tracking.tracker_node import TrackerNode

    return TrackerNode(context=ctx, parameter_overrides=[
        Parameter('roi_u', value=320.0), Parameter('roi_v', value=240.0),
        Parameter('probe_source', value=probe_source)])


def _teardown(executor: Any, *nodes: Any) -> None:
    for n in nodes:
        executor.remove_node(n)
        n.destroy_node()


def bag_tips(ctx: object, executor: Any, bag: Any) -> dict[int, tuple[float, float, float]]:
    """The bag's us/image and robot/joint_states replayed into a tracker, waiting for each."""
    from sensor_msgs.msg import Image, JointState

    tracker = _tracker(ctx, 'joint_states')
    sink = Tips(ctx, 'bag_tips')
    feeder = Node('bag_feeder', context=ctx)
    for n in (tracker, sink.node, feeder):
        executor.add_node(n)
    img_pub = feeder.create_publisher(Image, 'us/image', SENSOR_QOS)
    js_pub = feeder.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, js_pub)
    for msg in BagReader(bag).messages(['/us/image', '/robot/joint_states']):
        if msg.topic == '/us/image':
            n = tracker.frames
            img_pub.publish(msg.data)
            assert spin_until(executor, lambda n=n: tracker.frames > n, timeout=10.0)
        else:
            n = len(tracker._probe)
            js_pub.publish(msg.data)
            assert spin_until(executor, lambda n=n: len(tracker._probe) > n, timeout=10.0)
    assert spin_until(executor, lambda: len(sink.tips) >= tracker.tips, timeout=10.0)
    _teardown(executor, tracker, sink.node, feeder)
    return sink.tips


@pytest.fixture(scope='module')
def recorded(imgs: list[np.ndarray], tmp_path_factory: pytest.TempPathFactory) -> Any:
    return write_bag(tmp_path_factory.mktemp('igtl') / 'bag', imgs)


class IgtlGraph:
    """pyigtl server -> igtl_source -> us_ingest -> tracker (pose) -> tips, in-process."""

    def __init__(self, ctx: object, executor: Any, **source_params: Any) -> None:
        from needle_igtl.igtl_source_node import IgtlSourceNode

        from needle_tracking.us_ingest_node import UsIngestNode

        self.executor = executor
        self.server = pyigtl_server()
        self.port = self.server.server_address[1]
        params = {'port': self.port, 'reconnect_period_s': 0.05, **source_params}
        self.source = IgtlSourceNode(context=ctx, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        self.ingest = UsIngestNode(context=ctx)
        self.tracker = _tracker(ctx, 'pose')
        self.sink = Tips(ctx, 'igtl_tips')
        self.nodes = (self.source, self.ingest, self.tracker, self.sink.node)
        for n in self.nodes:
            executor.add_node(n)
        assert wait_for_subscribers(executor, self.source._image_pub)
        assert wait_for_subscribers(executor, self.source._pose_pub)
        assert wait_for_subscribers(executor, self.ingest._pub)
        assert spin_until(executor, lambda: self.server.is_connected() and self.source.connected)

    def send(self, msg: pyigtl.MessageBase) -> None:
        assert self.server.send_message(msg, wait=True)

    def frame(self, k: int, img: np.ndarray, spacing_mm: float = PIXEL_MM) -> None:
        """Send frame k and its probe pose (as PLUS does) and wait for the tracker to take it."""
        t = stamp_s(k)
        pose = np.eye(4)
        pose[0, 3] = probe_mm(k)
        self.send(pyigtl.TransformMessage(pose, timestamp=t, device_name='ProbeToReference'))
        n = self.tracker.frames
        self.send(pyigtl.ImageMessage(img[np.newaxis], timestamp=t, device_name='Image_Reference',
                                      ijk_to_world_matrix=np.diag([spacing_mm, spacing_mm,
                                                                   1.0, 1.0])))
        assert spin_until(self.executor, lambda: self.tracker.frames > n, timeout=10.0)

    def close(self) -> None:
        _teardown(self.executor, *self.nodes)
        self.server.stop()


@pytest.fixture
def igtl(ros_context: object, executor: Any) -> Any:
    g = IgtlGraph(ros_context, executor)
    yield g
    g.close()


def test_frames_over_openigtlink_give_the_tips_of_the_same_frames_from_a_bag(
        imgs: list[np.ndarray], recorded: Any, ros_context: object, executor: Any) -> None:
    # first the bag (one publisher per input: the two graphs one after the other)
    replayed = bag_tips(ros_context, executor, recorded)
    assert len(replayed) >= 0.8 * N_FRAMES, len(replayed)
    igtl = IgtlGraph(ros_context, executor)
    try:
        for k, img in enumerate(imgs):
            igtl.frame(k, img)
        assert spin_until(executor, lambda: len(igtl.sink.tips) >= igtl.tracker.tips)
        # the same stamps (the header's, to the ns), the same probe depth, the same pixels
        assert igtl.sink.tips == replayed
        assert sorted(igtl.sink.tips)[0] == T0_NS
        assert igtl.source.frames == N_FRAMES and igtl.source.poses == N_FRAMES
        assert igtl.source.rejected == 0 and igtl.ingest.rejected == 0
        health = igtl.source._health()
        assert health.values['connected'] is True and health.values['frames'] == N_FRAMES
        assert health.values['frames per second'] > 0
    finally:
        igtl.close()


def test_igtl_source_reconnects_when_the_server_restarts(igtl: IgtlGraph,
                                                         imgs: list[np.ndarray]) -> None:
    igtl.frame(0, imgs[0])
    assert igtl.source.connections == 1
    igtl.server.stop()
    assert spin_until(igtl.executor, lambda: not igtl.source.connected)
    assert 'disconnected' in igtl.source._health().state
    igtl.server = pyigtl_server(igtl.port)  # a new server on the same port
    assert spin_until(igtl.executor, lambda: igtl.source.connected
                      and igtl.source.connections == 2 and igtl.server.is_connected())
    igtl.frame(1, imgs[1])
    assert igtl.tracker.frames == 2 and igtl.source.frames == 2


class Raw(pyigtl.MessageBase):
    """Bytes sent as they are (a message pyigtl's server queues like any other)."""

    def __init__(self, data: bytes) -> None:
        super().__init__()
        self._data = data
        self._valid_message = True

    def pack(self) -> bytes:
        return self._data


def _with_body(packed: bytes, body: bytes, crc: bool = True) -> bytes:
    """A packed message with another body (its size in the header, its CRC unless not crc)."""
    from pyigtl.messages import CRC64

    head = bytearray(packed[:58])
    struct.pack_into('>Q', head, 42, len(body))
    if crc:
        struct.pack_into('>Q', head, 50, CRC64(body))
    return bytes(head) + body


def test_each_malformed_message_is_refused_with_its_reason(igtl: IgtlGraph,
                                                           imgs: list[np.ndarray]) -> None:
    t = stamp_s(0)
    eye = np.diag([PIXEL_MM, PIXEL_MM, 1.0, 1.0])
    good = pyigtl.ImageMessage(imgs[0][np.newaxis], timestamp=t, ijk_to_world_matrix=eye,
                               device_name='Image_Reference').pack()
    string = pyigtl.StringMessage('hello', device_name='Image_Reference').pack()
    flipped = bytearray(good)
    flipped[58 + 100] ^= 0xFF
    transform = pyigtl.TransformMessage(np.eye(4), device_name='ProbeToReference').pack()
    cases = [
        (pyigtl.ImageMessage(np.zeros((3, 40, 50), np.uint8), device_name='Image_Reference',
                             timestamp=t), 'a 3D volume (50 x 40 x 3)'),
        (pyigtl.ImageMessage(np.zeros((1, 40, 50), np.int32), device_name='Image_Reference',
                             timestamp=t), 'scalar type int32 not supported'),
        (Raw(string[:2] + b'FOO'.ljust(12, b'\0') + string[14:]),
         "unknown message type 'FOO'"),
        (Raw(_with_body(good, good[58:-1000])), 'size mismatch: 640 x 480 x 1 x 1 uint8 needs '
         '307200 bytes of data, the message has 306200'),
        (Raw(bytes(flipped)), 'CRC-64'),
        (Raw(_with_body(transform, transform[58:-8])), 'size mismatch: content of 40 bytes'),
        (pyigtl.ImageMessage(imgs[0][np.newaxis], timestamp=t, device_name='Image_Reference',
                             ijk_to_world_matrix=np.diag([0.1, 0.1, 1.0, 1.0])),
         'pixel spacing 0.1 x 0.1 mm differs from pixel_size_m 0.063 mm'),
    ]
    for i, (msg, reason) in enumerate(cases):
        igtl.send(msg)
        assert spin_until(igtl.executor, lambda i=i: igtl.source.rejected == i + 1), reason
        assert reason in igtl.source.last_refusal, (reason, igtl.source.last_refusal)
        assert igtl.source._health().values['last refusal'] == igtl.source.last_refusal
    # still running: a good frame goes through
    igtl.frame(0, imgs[0])
    assert igtl.source.frames == 1 and igtl.tracker.frames == 1
    assert igtl.source.rejected == len(cases)
    # a header no stream can be framed by (a body of 1 TB announced): the connection is
    # dropped, said so, and opened again
    head = bytearray(good[:58])
    struct.pack_into('>Q', head, 42, 1 << 40)
    igtl.send(Raw(bytes(head)))
    assert spin_until(igtl.executor, lambda: igtl.source.rejected == len(cases) + 1)
    assert 'body of 1099511627776 bytes announced' in igtl.source.last_refusal
    assert spin_until(igtl.executor, lambda: igtl.source.connections == 2)


class PolyLines(pyigtl.PolyDataMessage):
    """pyigtl's PolyDataMessage with a working unpack (pyigtl 0.3.4's is unfinished)."""

    def _unpack_content(self, content: bytes) -> None:
        h = struct.unpack_from('>10I', content)
        off = 40
        self.points = np.frombuffer(content, '>f4', 3 * h[0], off).reshape(h[0], 3)
        off += 12 * h[0] + h[2]
        self.lines = np.frombuffer(content, '>u4', h[4] // 4, off)


def test_a_pyigtl_client_receives_the_sinks_points_lines_and_transforms(
        ros_context: object, executor: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from geometry_msgs.msg import PointStamped, Pose, PoseArray
    from needle_igtl.igtl_sink_node import IgtlSinkNode
    from sensor_msgs.msg import JointState

    monkeypatch.setitem(pyigtl.messages.message_type_to_class_constructor, 'POLYDATA',
                        PolyLines)
    ras = [1.0, 0.0, 0.0, 10.0, 0.0, 1.0, 0.0, 20.0, 0.0, 0.0, 1.0, 30.0, 0.0, 0.0, 0.0, 1.0]
    sink = IgtlSinkNode(context=ros_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('host', value='127.0.0.1'),
        Parameter('tissue_to_ras', value=ras), Parameter('target_m', value=[0.14, 0.002]),
        Parameter('obstacle_center_m', value=[0.07, 0.0]),
        Parameter('obstacle_radius_m', value=0.002), Parameter('static_period_s', value=0.1)])
    pub_node = Node('sink_feeder', context=ros_context)
    executor.add_node(sink)
    executor.add_node(pub_node)
    client = pyigtl.OpenIGTLinkClient(host='127.0.0.1', port=sink.port)
    try:
        tip_pub = pub_node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
        path_pub = pub_node.create_publisher(PoseArray, 'tracking/cutting_path', STATE_QOS)
        js_pub = pub_node.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
        for p in (tip_pub, path_pub, js_pub):
            assert wait_for_subscribers(executor, p)
        assert spin_until(executor, lambda: sink._server.clients == 1)

        def wait(device: str) -> Any:
            got: list[Any] = []
            assert spin_until(executor, lambda: bool(got.append(client.wait_for_message(
                device, timeout=0)) or got[-1] is not None), timeout=10.0), device
            return got[-1]

        tip = PointStamped()
        tip.header.stamp.sec = 12
        tip.point.x, tip.point.y, tip.point.z = 0.05, 0.001, -0.0005
        tip_pub.publish(tip)
        m = wait('NeedleTip')
        assert m.message_type == 'POINT'
        assert np.allclose(m.positions[0], (60.0, 21.0, 29.5), atol=1e-4)
        assert m.timestamp == pytest.approx(12.0)
        path = PoseArray()
        for x, y in ((0.0, 0.0), (0.01, 0.0002), (0.02, 0.0008)):
            path.poses.append(Pose())
            path.poses[-1].position.x, path.poses[-1].position.y = x, y
        path_pub.publish(path)
        m = wait('NeedleShape')
        assert np.allclose(m.points, [(10.0, 20.0, 30.0), (20.0, 20.2, 30.0),
                                      (30.0, 20.8, 30.0)], atol=1e-4)
        assert m.lines.tolist() == [3, 0, 1, 2]
        js = JointState(name=['insertion', 'rotation', 'probe'], position=[0.05, np.pi, 0.049])
        js_pub.publish(js)
        m = wait('NeedleBase')
        assert m.message_type == 'TRANSFORM'
        assert np.allclose(m.matrix[:3, 3], (50.0 - 200.0 + 10.0, 20.0, 30.0), atol=1e-3)
        assert np.allclose(m.matrix[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-6)
        m = wait('Target')
        assert np.allclose(m.positions[0], (150.0, 22.0, 30.0), atol=1e-4)
        m = wait('Obstacle')
        assert np.allclose(m.positions[0], (80.0, 20.0, 30.0), atol=1e-4)
        assert m.diameters[0] == pytest.approx(4.0)
        m = wait('DesiredPath')
        assert np.allclose(m.points[0], (10.0, 20.0, 30.0), atol=1e-4)
        # the geometry's desired path (needle_common.geometry) ends at the target
        assert np.allclose(m.points[-1], (150.0, 20.0 + 2.0, 30.0), atol=1e-3)
        assert sink.rejected == 0
        # 3D Slicer disconnects and connects again: the static items come again
        client.stop()
        assert spin_until(executor, lambda: sink._server.clients == 0)
        client = pyigtl.OpenIGTLinkClient(host='127.0.0.1', port=sink.port)
        assert spin_until(executor, lambda: sink._server.clients == 1)
        m = wait('Target')
        assert np.allclose(m.positions[0], (150.0, 22.0, 30.0), atol=1e-4)
        assert sink._server.accepted == 2
    finally:
        client.stop()
        _teardown(executor, sink, pub_node)


@pytest.mark.parametrize('fourcc, ext, lossless', [('FFV1', 'avi', True), ('MJPG', 'avi', False)])
def test_a_video_through_video_source_gives_the_tips_of_the_bag(
        fourcc: str, ext: str, lossless: bool, imgs: list[np.ndarray], recorded: Any,
        ros_context: object, executor: Any, tmp_path: Any) -> None:
    import cv2
    from needle_igtl.video_source_node import VideoSourceNode

    from needle_tracking.us_ingest_node import UsIngestNode

    path = tmp_path / f'frames.{ext}'
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 32.0, (640, 480),
                             isColor=False)
    assert writer.isOpened(), f'this OpenCV cannot write {fourcc}'
    for img in imgs:
        writer.write(img)
    writer.release()
    # the test drives the node's tick itself (its timer is slower than the test), one frame at
    # a time, so no frame is dropped on the way
    video = VideoSourceNode(context=ros_context, parameter_overrides=[
        Parameter('path', value=str(path)), Parameter('frame_rate_hz', value=0.01),
        Parameter('publish_probe_pose', value=True), Parameter('probe_x_m', value=0.01)])
    ingest = UsIngestNode(context=ros_context)
    tracker = _tracker(ros_context, 'pose')
    sink = Tips(ros_context, 'video_tips')
    nodes = (video, ingest, tracker, sink.node)
    for n in nodes:
        executor.add_node(n)
    try:
        assert wait_for_subscribers(executor, video._pub)
        assert wait_for_subscribers(executor, ingest._pub)
        assert wait_for_subscribers(executor, video._pose_pub)
        by_frame: dict[int, tuple[float, float]] = {}
        for k in range(N_FRAMES):
            n, tips = tracker.frames, tracker.tips
            video._tick()
            assert spin_until(executor, lambda n=n: tracker.frames > n)
            if tracker.tips > tips:
                assert spin_until(executor, lambda: len(sink.tips) >= tracker.tips)
                _, y, z = sink.tips[max(sink.tips)]
                by_frame[k] = (320.0 + y / 6.3e-5, 240.0 + z / 6.3e-5)
        video._tick()
        assert video.ended and video.published == N_FRAMES
    finally:
        _teardown(executor, *nodes)
    replayed = bag_tips(ros_context, executor, recorded)
    bag = {(s - T0_NS) // 31_250_000: (320.0 + y / 6.3e-5, 240.0 + z / 6.3e-5)
           for s, (_, y, z) in replayed.items()}
    common = sorted(set(bag) & set(by_frame))
    assert len(common) >= 0.8 * N_FRAMES, (len(common), len(bag), len(by_frame))
    d = np.array([np.subtract(by_frame[k], bag[k]) for k in common])
    truth = truths(N_FRAMES)
    own = np.array([np.subtract(bag[k], truth[k]) for k in common])  # the tracker's own error
    err = np.hypot(d[:, 0], d[:, 1])
    print(f'{fourcc}: {len(common)} frames, |video - bag| max {err.max():.3f} px, mean '
          f'{err.mean():.3f} px; the tracker against the truth: max '
          f'{np.hypot(own[:, 0], own[:, 1]).max():.3f} px')
    if lossless:
        assert np.abs(d).max() <= 1.0
    else:
        assert err.max() <= np.hypot(own[:, 0], own[:, 1]).max()
