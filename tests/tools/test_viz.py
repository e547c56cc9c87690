"""
Tier B, issue 15: the viz node's markers and annotated image, and its drawing core.

The markers come in frame ``tissue`` with the documented namespaces, ids, types and lifetimes
(live ones 3 marker periods, scenario ones forever) and follow the truth: the needle-shape
marker's last point is the plant's ``sim/tip_truth`` of the same stamp (a real PlantNode fed
joint states).  The annotated frames are rgb8 with the frame's stamp, the ROI around the tip
tracked in that frame and a scale bar.
"""

import math
import time
from typing import Any

from geometry_msgs.msg import Pose, PoseArray
from helpers import spin_until, wait_for_subscribers
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from needle_common.conversions import ns_to_stamp, stamp_to_ns
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_sim.conversions import image_to_msg, point_msg
from needle_sim.plant_node import PlantNode
from needle_viz.viz import annotate, desired_path, History, points_at_depths, scale_bar_px
from needle_viz.viz_node import VizNode

pytestmark = pytest.mark.node

RATE_HZ = 10.0
LIVE = {  # namespace -> type
    'sim/needle_shape': Marker.LINE_STRIP, 'sim/tip_truth': Marker.SPHERE,
    'tracking/tip': Marker.SPHERE, 'tracking/history': Marker.LINE_STRIP,
    'model/prediction': Marker.LINE_STRIP, 'mpc/flips': Marker.SPHERE_LIST,
    'us/plane': Marker.CUBE,
}
SCENARIO = {'scenario/desired_path': Marker.LINE_STRIP, 'scenario/obstacle': Marker.CYLINDER,
            'scenario/target': Marker.SPHERE}


def _joints(t_ns: int, depth: float) -> JointState:
    msg = JointState(name=['insertion', 'rotation', 'probe'],
                     position=[depth, 0.0, depth - 1e-3], velocity=[2e-3, 0.0, 2e-3])
    msg.header.stamp = ns_to_stamp(t_ns)
    return msg


def _prediction(stamp: Any) -> PoseArray:
    msg = PoseArray()
    msg.header.stamp = stamp
    msg.header.frame_id = 'tissue'
    for x in np.linspace(0.01, 0.14, 30):
        pose = Pose()
        pose.position.x, pose.position.y = float(x), float(1e-3 * x / 0.14)
        msg.poses.append(pose)
    return msg


def test_markers_have_their_frame_types_ids_lifetimes_and_follow_the_truth(
        ros_context: Any, executor: Any) -> None:
    import rclpy

    viz = VizNode(context=ros_context, parameter_overrides=[
        Parameter('marker_rate_hz', value=RATE_HZ), Parameter('annotate_every', value=0),
        Parameter('obstacle_radius_m', value=0.002)])  # the desired path: the geometry's
    plant = PlantNode(context=ros_context)
    probe = rclpy.create_node('viz_probe', context=ros_context)
    for n in (viz, plant, probe):
        executor.add_node(n)
    arrays: list[MarkerArray] = []
    truths: dict[int, Any] = {}
    probe.create_subscription(MarkerArray, 'viz/markers', arrays.append, STATE_QOS)
    from geometry_msgs.msg import PointStamped
    probe.create_subscription(PointStamped, 'sim/tip_truth',
                              lambda m: truths.__setitem__(stamp_to_ns(m.header.stamp), m),
                              SENSOR_QOS)
    joints = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    tips = probe.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    pred = probe.create_publisher(PoseArray, 'model/prediction', STATE_QOS)
    plan = probe.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
    for pub in (joints, tips, pred, plan):  # joints: the plant's; the others: viz's
        assert wait_for_subscribers(executor, pub)
    t0 = probe.get_clock().now().nanoseconds
    state = {'k': 0}
    probes: set[float] = set()

    def feed() -> None:
        k = state['k'] = state['k'] + 1
        t = t0 + k * 10_000_000
        depth = 5e-3 + 2e-5 * k
        msg = _joints(t, depth)
        probes.add(msg.position[2])
        joints.publish(msg)
        if k % 3 == 0:
            tips.publish(point_msg((depth - 1e-3, 1e-4, 0.0), ns_to_stamp(t), 'tissue'))
        if k % 20 == 0:
            pred.publish(_prediction(ns_to_stamp(t)))
            plan.publish(Float64MultiArray(data=[0.05, 0.09]))

    def matched() -> list[tuple[Marker, Any]]:
        out = []
        for arr in arrays:
            shape = [m for m in arr.markers if m.ns == 'sim/needle_shape']
            if shape and stamp_to_ns(shape[0].header.stamp) in truths:
                out.append((shape[0], truths[stamp_to_ns(shape[0].header.stamp)]))
        return out

    def step() -> bool:
        feed()
        have = {m.ns for m in arrays[-1].markers} if arrays else set()
        return len(matched()) >= 5 and have == set(LIVE) | set(SCENARIO)

    assert spin_until(executor, step, timeout=30.0, step=0.01)
    last = arrays[-1]
    assert {m.ns: m.type for m in last.markers} == {**LIVE, **SCENARIO}
    period_ns = int(1e9 / RATE_HZ)
    for m in last.markers:
        assert m.header.frame_id == 'tissue' and m.id == 0 and m.action == Marker.ADD
        life = m.lifetime.sec * 10 ** 9 + m.lifetime.nanosec
        assert life == (3 * period_ns if m.ns in LIVE else 0), m.ns
    # the needle-shape marker ends at the true tip of the same plant state
    for shape, truth in matched():
        tip = shape.points[-1]
        assert (tip.x, tip.y) == pytest.approx((truth.point.x, truth.point.y), abs=1e-12)
        assert shape.points[0].x == pytest.approx(0.0, abs=1e-9)
    by_ns = {m.ns: m for m in last.markers}
    # the true-tip sphere is the shape's last point, with its stamp
    tip_m, shape_m = by_ns['sim/tip_truth'], by_ns['sim/needle_shape']
    assert tip_m.header.stamp == shape_m.header.stamp
    assert (tip_m.pose.position.x, tip_m.pose.position.y) == (shape_m.points[-1].x,
                                                              shape_m.points[-1].y)
    ob = by_ns['scenario/obstacle']
    assert (ob.scale.x, ob.scale.y) == (0.004, 0.004)  # true scale: 4 mm diameter
    assert (ob.pose.position.x, ob.pose.position.y) == (0.07, 0.0)
    # planned flips sit on the prediction at their depths
    flips = by_ns['mpc/flips'].points
    assert [p.x for p in flips] == [0.05, 0.09]
    assert flips[0].y == pytest.approx(1e-3 * 0.05 / 0.14, rel=1e-6)
    # the image plane is at the probe joint
    plane = by_ns['us/plane']
    assert plane.pose.position.x in probes  # the tracked tip's x: a probe joint position sent
    assert plane.scale.y == pytest.approx(640 * 6.3e-5) and plane.scale.z == pytest.approx(
        480 * 6.3e-5)
    desired = by_ns['scenario/desired_path'].points
    assert desired[0].x == 0.0 and desired[-1].x == pytest.approx(0.14)
    assert max(p.y for p in desired) == pytest.approx(3e-3, rel=1e-3)
    assert len(by_ns['tracking/history'].points) >= 2
    # the history marker holds the kept tips, oldest first
    fresh = {m.ns: m for m in viz.build_markers().markers}
    assert [(p.x, p.y, p.z) for p in fresh['tracking/history'].points] == [
        tuple(r) for r in viz._history.array()]


def test_annotated_frames_carry_the_stamp_roi_and_tip(ros_context: Any, executor: Any) -> None:
    from geometry_msgs.msg import PointStamped
    import rclpy

    viz = VizNode(context=ros_context, parameter_overrides=[
        Parameter('annotate_every', value=2), Parameter('annotate_scale', value=1.0)])
    probe = rclpy.create_node('viz_img_probe', context=ros_context)
    executor.add_node(viz)
    executor.add_node(probe)
    out: list[Image] = []
    probe.create_subscription(Image, 'us/image_annotated', out.append, SENSOR_QOS)
    img_pub = probe.create_publisher(Image, 'us/image', SENSOR_QOS)
    tip_pub = probe.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, tip_pub)
    frame = np.full((480, 640), 40, np.uint8)
    t0 = 10 ** 9
    sent: list[int] = []
    k = {'n': 0}

    last = {'wall': 0.0}

    def feed() -> None:
        # one frame (and its tip) per 33 ms of wall time, as a 30 Hz tracker sends them
        # (spin_until's condition runs after every callback: feeding each time would queue
        # frames faster than the node takes them)
        now = time.monotonic()
        if now - last['wall'] < 0.033:
            return
        last['wall'] = now
        k['n'] += 1
        t = t0 + k['n'] * 33_000_000
        img_pub.publish(image_to_msg(frame, ns_to_stamp(t)))
        # the needle tracked at u = 320 + 50, v = 240 - 20 in every frame
        tip_pub.publish(point_msg((0.01, 50 * 6.3e-5, -20 * 6.3e-5), ns_to_stamp(t), 'tissue'))
        sent.append(t)
    # best effort: the first messages may go before both streams are matched both ways; once
    # a tip has reached viz, the frames annotated after it are checked
    def fed_until(cond: Any) -> bool:
        def step() -> bool:
            feed()
            return cond()
        return spin_until(executor, step, timeout=20.0, step=0.02)
    assert fed_until(lambda: len(viz._history.array()) > 0)
    first = len(out)
    assert fed_until(lambda: len(out) >= first + 3)
    # every 2nd frame received is annotated (annotate_every 2)
    assert viz.annotated_published <= viz._frame_count // 2
    for msg in out[first:]:
        assert msg.encoding == 'rgb8' and (msg.width, msg.height) == (640, 480)
        assert msg.header.frame_id == 'us_probe'
        assert stamp_to_ns(msg.header.stamp) in sent
        rgb = np.frombuffer(bytes(msg.data), np.uint8).reshape(480, 640, 3)
        # the ROI (75 px, yellow) around the tip at (370, 220): its left edge at u = 370 - 37
        assert tuple(rgb[220, 333]) == (255, 210, 0)
        assert tuple(rgb[220, 370])[0] == 255  # the tip cross (red)


def test_drawing_core() -> None:
    path = desired_path([0.0, 0.08571429, -0.6122449, 0.0], 0.14)
    assert path.shape == (141, 2) and path[70, 1] == pytest.approx(3e-3, rel=1e-4)
    with pytest.raises(ValueError):
        desired_path([0.0], 0.0)
    pts = points_at_depths([0.07], None, [0.0, 0.08571429, -0.6122449, 0.0])
    assert pts[0, 1] == pytest.approx(3e-3, rel=1e-4)
    assert points_at_depths([], None, [0.0]).shape == (0, 2)
    h = History(length=3, min_step_m=1e-3)
    for x in (0.0, 0.0005, 0.002, 0.004, 0.006):
        h.add(x, 0.0, 0.0)
    assert h.array()[:, 0].tolist() == [0.002, 0.004, 0.006]
    assert scale_bar_px(6.3e-5, 640) == (79, 5.0)
    frame = np.zeros((480, 640), np.uint8)
    rgb = annotate(frame, (100.0, 100.0), 75, 0.8, 6.3e-5)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    # the 5 mm bar: 79 px of white at the bottom right
    row = rgb[480 - 12, :, :].min(axis=1)
    assert int((row == 255).sum()) == 80  # 79 px long, both ends drawn
    # the default half size: 320 x 240, the geometry scaled (ROI 38 px around (50, 50))
    half = annotate(frame, (100.0, 100.0), 75, 0.8, 6.3e-5, scale=0.5)
    assert half.shape == (240, 320, 3)
    assert tuple(half[50, 50 - 19]) == (255, 210, 0)
    assert int((half[240 - 12, :, :].min(axis=1) == 255).sum()) == 41  # 5 mm = 40 px here
    with pytest.raises(ValueError):
        annotate(frame, None, 75, None, 6.3e-5, scale=0.0)
    blank = annotate(frame, None, 75, None, 6.3e-5)
    assert blank[100, 100 - 37].tolist() == [0, 0, 0]  # no ROI without a tip
    assert math.isfinite(float(rgb.mean()))
