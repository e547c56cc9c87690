"""Tier B: the us_ingest and tracker nodes in-process, on a private context and domain."""

import array
import os

from builtin_interfaces.msg import Time
import cv2
from geometry_msgs.msg import PointStamped, PoseArray
from helpers import spin_until, wait_for_publishers, wait_for_subscribers
import numpy as np
import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Header

from needle_common.diagnostics import OK, WARN
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_tracking.geometry import ImageGeometry
from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence
from needle_tracking.tracker import NeedleTracker, TrackerConfig
from needle_tracking.tracker_node import TrackerNode
from needle_tracking.us_ingest_node import UsIngestNode

pytestmark = pytest.mark.node


def _img_msg(img: np.ndarray, sec: int, nanosec: int = 0, encoding: str = 'mono8') -> Image:
    ch = 1 if img.ndim == 2 else img.shape[2]
    msg = Image(header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id='us_probe'),
                height=img.shape[0], width=img.shape[1], encoding=encoding, is_bigendian=0,
                step=img.shape[1] * ch * img.itemsize)
    msg.data = array.array('B', np.ascontiguousarray(img).tobytes())
    return msg


def _tracker_rig(ros_context: object, executor: object, probe_name: str,
                 init: tuple[float, float], **params: float) -> tuple:
    """A TrackerNode at ROI ``init`` and a probe node feeding it; waits for the matches."""
    node = TrackerNode(context=ros_context, parameter_overrides=[
        Parameter('roi_u', value=float(init[0])), Parameter('roi_v', value=float(init[1])),
        *[Parameter(k, value=v) for k, v in params.items()]])
    probe = Node(probe_name, context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    tips: list[PointStamped] = []
    img_pub = probe.create_publisher(Image, 'us/image', SENSOR_QOS)
    js_pub = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    tip_sub = probe.create_subscription(PointStamped, 'tracking/tip', tips.append, SENSOR_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, js_pub)
    assert wait_for_publishers(executor, tip_sub)
    return node, probe, img_pub, js_pub, tips


def test_tracker_node_publishes_the_cores_tips_and_a_cutting_path(ros_context: object,
                                                                    executor: object) -> None:
    n_frames = 12
    seq = SyntheticSequence(SyntheticConfig(noise=0.6), seed=7)
    frames = [seq.frame(k)[0] for k in range(n_frames)]
    init = seq.frame(0)[1]
    node, probe, img_pub, js_pub, tips = _tracker_rig(ros_context, executor, 'probe_test', init,
                                                      path_rate_hz=50.0)
    paths: list[PoseArray] = []
    path_sub = probe.create_subscription(PoseArray, 'tracking/cutting_path', paths.append,
                                         STATE_QOS)
    assert wait_for_publishers(executor, path_sub)

    core = NeedleTracker(TrackerConfig(), init_uv=(float(init[0]), float(init[1])))
    geo = ImageGeometry()
    for k, img in enumerate(frames):
        depth = 0.010 + 0.001 * k
        js = JointState(header=Header(stamp=Time(sec=100 + k)), name=['insertion', 'probe'],
                        position=[depth + 0.001, depth])
        js_pub.publish(js)
        assert spin_until(executor, lambda k=k: len(node._probe) == k + 1)
        img_pub.publish(_img_msg(img, 100 + k))
        # wait for the node to process this frame (one result per frame, in order)
        assert spin_until(executor, lambda k=k: node.frames == k + 1)
        r = core.update(img)
        assert r.ok
    assert spin_until(executor, lambda: len(tips) == n_frames)
    final_depth = 0.010 + 0.001 * (n_frames - 1)
    assert spin_until(executor, lambda: bool(paths) and abs(
        paths[-1].poses[-1].position.x - final_depth) < 1e-9)
    # Tips: same numbers as the core, in the tissue frame, stamped with the frame stamp.
    core = NeedleTracker(TrackerConfig(), init_uv=(float(init[0]), float(init[1])))
    for k, tip in enumerate(tips):
        r = core.update(frames[k])
        x, y, z = geo.to_tissue(r.u, r.v, 0.010 + 0.001 * k)
        assert tip.header.frame_id == 'tissue' and tip.header.stamp.sec == 100 + k
        assert tip.point.x == pytest.approx(x) and tip.point.y == pytest.approx(y)
        assert tip.point.z == pytest.approx(z)
    # Cutting path: from depth 0 to the current probe depth every 1 mm.
    last = paths[-1]
    xs = [p.position.x for p in last.poses]
    assert xs[0] == 0.0 and xs[-1] == pytest.approx(final_depth) and len(xs) == 22
    assert np.allclose(np.diff(xs), 1e-3)
    assert all(p.orientation.w == 1.0 for p in last.poses)
    ys_tip = np.array([t.point.y for t in tips])
    ys_path = np.interp([t.point.x for t in tips], xs, [p.position.y for p in last.poses])
    assert np.sqrt(np.mean((ys_tip - ys_path) ** 2)) < 2 * 6.3e-5


def test_tracker_tip_waits_for_the_bracketing_joint_sample_whatever_arrives_first(
        ros_context: object, executor: object) -> None:
    # x is the probe depth interpolated at the frame stamp: a frame that arrives before the joint
    # sample after it waits for that sample (so live and replayed tips agree exactly), and a
    # frame no joint sample brackets within probe_wait_s is dropped, never given a guessed x.
    seq = SyntheticSequence(SyntheticConfig(noise=0.5), seed=9)
    frames = [seq.frame(k) for k in range(8)]
    init = frames[0][1]
    node, _, img_pub, js_pub, tips = _tracker_rig(ros_context, executor, 'probe_test_wait', init,
                                                  probe_wait_s=0.25)

    def joints(sec: int, nanosec: int, depth: float) -> None:
        n = len(node._probe)
        js_pub.publish(JointState(header=Header(stamp=Time(sec=sec, nanosec=nanosec)),
                                  name=['probe'], position=[depth]))
        assert spin_until(executor, lambda: len(node._probe) == n + 1)

    def frame(k: int, sec: int, nanosec: int) -> None:
        n = node.frames
        img_pub.publish(_img_msg(frames[k][0], sec, nanosec))
        assert spin_until(executor, lambda: node.frames == n + 1)
        assert node.last_result is not None and node.last_result.ok

    # A frame before any joint sample waits; the first sample comes after it, so its depth is
    # unknown (older than every sample): dropped, named.
    frame(0, 10, 0)
    assert node.rejected == 0 and not tips
    joints(10, 100_000_000, 0.020)
    assert spin_until(executor, lambda: node.rejected == 1)
    frame(1, 10, 200_000_000)  # waits: no sample at or after 10.2 s yet
    frame(2, 10, 300_000_000)
    assert not tips and node.rejected == 1
    # The sample after frames 1 and 2 arrives: both go out, in order, interpolated.
    joints(10, 400_000_000, 0.023)
    assert spin_until(executor, lambda: len(tips) == 2)
    assert [t.header.stamp.nanosec for t in tips] == [200_000_000, 300_000_000]
    assert tips[0].point.x == pytest.approx(0.021) and tips[1].point.x == pytest.approx(0.022)
    # Joint sample first, frame after: the same interpolation, published at once.
    joints(10, 500_000_000, 0.024)
    frame(3, 10, 450_000_000)
    assert spin_until(executor, lambda: len(tips) == 3)
    assert tips[2].point.x == pytest.approx(0.0235)
    # The joint stream stops: frames go on, the waiting ones are dropped, no tip is guessed.
    for k, ns in ((4, 600_000_000), (5, 700_000_000), (6, 800_000_000), (7, 900_000_000)):
        frame(k, 10, ns)
    assert spin_until(executor, lambda: node.rejected == 2)  # 10.6 s is 0.3 s old at 10.9 s
    assert len(tips) == 3


def test_tracker_node_rejects_bad_input_and_keeps_running(ros_context: object,
                                                          executor: object) -> None:
    seq = SyntheticSequence(SyntheticConfig(noise=0.5), seed=8)
    img, truth = seq.frame(0)
    node = TrackerNode(context=ros_context, parameter_overrides=[
        Parameter('roi_u', value=float(truth[0])), Parameter('roi_v', value=float(truth[1]))])
    probe = Node('probe_test2', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    img_pub = probe.create_publisher(Image, 'us/image', SENSOR_QOS)
    js_pub = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, js_pub)
    bad = _img_msg(img, 1)
    bad.step = 10  # step < width
    img_pub.publish(bad)
    assert spin_until(executor, lambda: node.rejected == 1)
    short = _img_msg(img, 2)
    short.data = short.data[:1000]
    img_pub.publish(short)
    assert spin_until(executor, lambda: node.rejected == 2)
    img_pub.publish(_img_msg(img[:40, :40].copy(), 3))  # smaller than the ROI
    assert spin_until(executor, lambda: node.rejected == 3)
    js_pub.publish(JointState(name=['probe'], position=[float('nan')]))
    assert spin_until(executor, lambda: node.rejected == 4)
    js_pub.publish(JointState(name=['probe', 'insertion'], position=[0.01]))
    assert spin_until(executor, lambda: node.rejected == 5)
    assert node.frames == 0
    img_pub.publish(_img_msg(img, 4))  # a good frame still goes through
    assert spin_until(executor, lambda: node.frames == 1)
    assert node.last_result is not None and node.last_result.ok


def test_tracker_node_rejects_out_of_range_parameters(ros_context: object) -> None:
    with pytest.raises(InvalidParameterValueException):
        TrackerNode(context=ros_context, parameter_overrides=[
            Parameter('pixel_size_m', value=-1.0)])


@pytest.mark.parametrize('make, unit', [(TrackerNode, ('pixel_size_m', '[m]')),
                                        (UsIngestNode, ('frame_rate_hz', '[Hz]'))])
def test_node_parameters_are_read_only_with_units(ros_context: object, make: type,
                                                   unit: tuple[str, str]) -> None:
    node = make(context=ros_context)
    try:
        names = [n for n in node._parameters  # without rclpy's own
                 if n not in ('use_sim_time', 'start_type_description_service')]
        assert names and all(node.describe_parameter(n).read_only for n in names)
        assert node.describe_parameter(unit[0]).description.endswith(unit[1])
        res = node.set_parameters([Parameter(unit[0], value=1e-3)])[0]
        assert not res.successful and 'read-only' in res.reason
    finally:
        node.destroy_node()


def test_us_ingest_refuses_an_unknown_source_naming_it(ros_context: object) -> None:
    with pytest.raises(ValueError, match="'source'"):
        UsIngestNode(context=ros_context, parameter_overrides=[Parameter('source', value='usb')])


def test_us_ingest_converts_encodings_keeps_stamps_and_drops_malformed(
        ros_context: object, executor: object) -> None:
    node = UsIngestNode(context=ros_context)
    probe = Node('probe_ingest', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    out: list[Image] = []
    raw_pub = probe.create_publisher(Image, 'us/image_raw', SENSOR_QOS)
    sub = probe.create_subscription(Image, 'us/image', out.append, SENSOR_QOS)
    assert wait_for_subscribers(executor, raw_pub) and wait_for_publishers(executor, sub)
    gray = (np.arange(48 * 64, dtype=np.uint32).reshape(48, 64) % 251).astype(np.uint8)
    cases = [
        (gray, 'mono8'),
        (np.repeat(gray[:, :, None], 3, axis=2), 'rgb8'),
        (np.repeat(gray[:, :, None], 3, axis=2), 'bgr8'),
        (np.dstack([gray, gray, gray, np.full_like(gray, 255)]), 'rgba8'),
        (gray.astype(np.uint16) * 256, 'mono16'),
    ]
    for k, (img, enc) in enumerate(cases):
        raw_pub.publish(_img_msg(img, 50 + k, 123, enc))
        assert spin_until(executor, lambda k=k: len(out) == k + 1), enc
        msg = out[-1]
        assert msg.encoding == 'mono8' and msg.width == 64 and msg.height == 48
        assert msg.step == 64
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (50 + k, 123)
        got = np.frombuffer(bytes(msg.data), np.uint8).reshape(48, 64)
        assert np.abs(got.astype(int) - gray.astype(int)).max() <= 1, enc
    bad = _img_msg(gray, 60, 0, 'mono8')
    bad.height = 100  # data too short for the claimed size
    raw_pub.publish(bad)
    assert spin_until(executor, lambda: node.rejected == 1)
    odd = _img_msg(gray, 61, 0, 'mono8')
    odd.encoding = 'yuv422'
    raw_pub.publish(odd)
    assert spin_until(executor, lambda: node.rejected == 2)
    # its diagnostics say it refuses what comes (the tracker gets nothing): WARN, with the count
    health = node._health()
    assert health.level == WARN
    assert health.state == 'refusing frames (topic): 2 refused since the last frame published'
    raw_pub.publish(_img_msg(gray, 62))
    assert spin_until(executor, lambda: len(out) == len(cases) + 1)
    assert out[-1].header.stamp.sec == 62
    health = node._health()  # a frame out again: OK
    assert (health.level, health.state) == (OK, 'normalising frames (topic)')


def test_us_ingest_file_source(ros_context: object, executor: object, tmp_path: object) -> None:
    for k in range(3):
        cv2.imwrite(os.path.join(str(tmp_path), f'{k:02d}.png'),
                    np.full((30, 40), 50 * (k + 1), np.uint8))
    node = UsIngestNode(context=ros_context, parameter_overrides=[
        Parameter('source', value='file'), Parameter('path', value=str(tmp_path)),
        Parameter('frame_rate_hz', value=100.0)])
    probe = Node('probe_file', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    out: list[Image] = []
    probe.create_subscription(Image, 'us/image', out.append, SENSOR_QOS)
    assert spin_until(executor, lambda: node.published == 3)
    assert spin_until(executor, lambda: len(out) >= 1)
    vals = [int(np.frombuffer(bytes(m.data), np.uint8)[0]) for m in out]
    assert set(vals) <= {50, 100, 150} and vals == sorted(vals)
    assert all(m.encoding == 'mono8' and m.header.frame_id == 'us_probe' for m in out)
