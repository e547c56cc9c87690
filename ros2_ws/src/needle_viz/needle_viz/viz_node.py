"""
viz: RViz / Foxglove markers of the run and the annotated ultrasound stream.

A listener on the contract topics; it publishes nothing any other node reads, so the control
nodes stay as they are (docs/visualization.md).

- ``viz/markers`` (visualization_msgs/MarkerArray, frame ``tissue``) at ``marker_rate_hz``:

  ======================== ===== ============ ======================================= ========
  namespace                id    type         from                                    lifetime
  ======================== ===== ============ ======================================= ========
  ``sim/needle_shape``     0     LINE_STRIP   sim/needle_shape (the plant's truth)     live
  ``sim/tip_truth``        0     SPHERE       the needle shape's last point (the tip)  live
  ``tracking/tip``         0     SPHERE       tracking/tip                             live
  ``tracking/history``     0     LINE_STRIP   the last ``history_length`` tracked tips live
  ``model/prediction``     0     LINE_STRIP   model/prediction (the latest)            live
  ``mpc/flips``            0     SPHERE_LIST  mpc/command depths, on the prediction    live
  ``us/plane``             0     CUBE         the image plane: the tracked tip's x     live
                                                (= the probe joint), else the driver's
                                                /diagnostics ``probe [m]``
  ``scenario/desired_path`` 0    LINE_STRIP   the geometry's path (``target_m``, ...)  forever
  ``scenario/obstacle``    0     CYLINDER     ``obstacle_center_m``, ``obstacle_radius_m`` forever
  ``scenario/target``      0     SPHERE       ``target_m``                             forever
  ======================== ===== ============ ======================================= ========

  "live" markers carry a lifetime of ``LIVE_PERIODS`` marker periods: they vanish when their
  source stops, instead of showing stale data; scenario markers have lifetime 0 (forever).
  A marker is published only once its source has sent something.
- ``us/image_annotated`` (sensor_msgs/Image rgb8, frame ``us_probe``, the frame's stamp):
  every ``annotate_every``-th frame of ``us/image``, scaled by ``annotate_scale``, with the
  tracker's ROI around the tip
  tracked in that frame (matched by stamp, as the tracker stamps a tip with its frame's), the
  tip, the tracker's confidence (from its /diagnostics, at most 1 s old) and a mm scale bar;
  0 = off (no ``us/image`` subscription at all).  Built here, in its own process, so the
  tracker's path to ``tracking/tip`` has no added work.

The process lowers its own priority (``niceness``, default +10): on a CPU-bound machine the
nodes of the control path get the cores first.
"""

from array import array
from collections import deque
import math
import os
import time
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PointStamped, PoseArray
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header
from visualization_msgs.msg import Marker, MarkerArray

from needle_common.contract import PROBE_FRAME, TISSUE_FRAME
from needle_common.conversions import pose_array_to_path, stamp_to_ns
from needle_common.diagnostics import Health, NodeDiagnostics
from needle_common.diagnostics import TOPIC as DIAGNOSTICS
from needle_common.executor import drain, poll
from needle_common.geometry import ScenarioGeometry
from needle_common.guards import InputRejector
from needle_common.node import run_node
from needle_common.parameters import declare, declare_geometry, ParameterError
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_tracking.conversions import image_to_mono8
from needle_viz.viz import (
    annotate,
    desired_path,
    History,
    ImageGeometry,
    points_at_depths,
)

MARKERS = 'viz/markers'
ANNOTATED = 'us/image_annotated'
DRAIN_PERIOD_S = 0.1  # the polled subscriptions' callbacks run this often (wall clock)
LIVE_PERIODS = 3.0  # lifetime of live markers, in marker periods
MATCH_WAIT_NS = 300_000_000  # a kept frame waits this long (frame time) for its tip
MAX_KEPT_FRAMES = 8
TIP_FRESH_S = 0.5  # a tracked tip this recent (wall) places the image plane


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _points(xyz: Any) -> list[Point]:
    return [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]) if len(p) > 2 else 0.0)
            for p in xyz]


class VizNode(Node):
    """Markers of the needle, path, obstacle, target, prediction, plan and image plane."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__('viz', **kwargs)

        def p(name: str, default: object, desc: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '') -> Any:
            return declare(self, name, default, desc, lo=lo, hi=hi, units=units,
                           read_only=True)

        rate = p('marker_rate_hz', 2.0, 'viz/markers rate (wall clock)', 0.1, 30.0, 'Hz')
        self._history = History(p('history_length', 400, 'tracked tips kept in the history '
                                  'marker (one per 0.2 mm)', 2, 100000))
        self._annotate_every = p('annotate_every', 10, 'annotate every N-th us/image frame '
                                 '(30 Hz frames: 10 = 3 Hz); 0 = no annotated stream',
                                 0, 10000)
        self._annotate_scale = p(
            'annotate_scale', 0.5, 'annotated image size over the frame size: 0.5 gives 320 x 240 '
            'rgb8 (230 kB); a full 640 x 480 rgb8 frame (922 kB) exceeds Fast DDS shared-memory '
            'segments and over UDP most were lost to the recorder (measured)', 0.1, 1.0)
        # the scenario geometry (/** keys; needle_common.geometry derives the desired path)
        try:
            geo = ScenarioGeometry.from_params(declare_geometry(self), where=self.get_name())
        except ValueError as exc:
            raise ParameterError(f'parameter refused: {exc}') from None
        self._coeffs = list(geo.path_coeffs)  # desired path y(x) = c0 + c1 x + ... (m)
        self._target = list(geo.target_m)
        self._obstacle = list(geo.obstacle_center_m)
        self._obstacle_r = geo.obstacle_radius_m
        self._depth = p('max_depth_m', 0.14, 'insertion depth (desired path length)',
                        1e-3, 0.5, 'm')
        self._geometry = ImageGeometry(
            pixel_m=p('pixel_size_m', 6.3e-5, 'image pixel size', 1e-7, 1e-2, 'm'),
            origin_u=p('origin_u', 320.0, 'column of y = 0', -1e5, 1e5, 'px'),
            origin_v=p('origin_v', 240.0, 'row of z = 0', -1e5, 1e5, 'px'),
            width_px=p('image_width', 640, 'image width (plane marker)', 1, 8192, 'px'),
            height_px=p('image_height', 480, 'image height (plane marker)', 1, 8192, 'px'))
        self._roi = p('roi_size', 75, "the tracker's ROI side", 1, 1001, 'px')
        self.niceness = p('niceness', 10, 'run as a process: raise its nice value by this at '
                          'start, so it yields the CPU to the nodes of the control path', 0, 19)
        self._lifetime = Duration(seconds=LIVE_PERIODS / rate).to_msg()
        self._rejector = InputRejector(self)
        self._desired_points = _points(desired_path(self._coeffs, self._depth))
        self._history_points: deque[Point] = deque(maxlen=self._history.maxlen)
        self._last_history: Optional[tuple[float, float, float]] = None
        # the latest serialized message of the fast streams, deserialized at marker time only
        # (the graph is CPU-bound: a 100 Hz JointState or 30 Hz PoseArray turned into Python
        # objects for a 2 Hz marker cost more than the markers)
        self._raw: dict[str, bytes] = {}
        self._tip: Optional[PointStamped] = None
        self._plan: Optional[list[float]] = None
        self._confidence: Optional[tuple[float, float]] = None  # (value, wall s)
        self._probe: Optional[tuple[float, float]] = None  # driver's probe [m], wall s
        self._tip_wall = -math.inf
        # kept frames waiting for their tip: (stamp ns, msg); tips by stamp ns -> (y, z)
        self._frames: deque[tuple[int, Image]] = deque()
        self._tips_by_stamp: dict[int, tuple[float, float]] = {}
        self._frame_count = 0
        self.markers_published = 0
        self.annotated_published = 0
        self._pub = self.create_publisher(MarkerArray, MARKERS, STATE_QOS)
        self._img_pub = (self.create_publisher(Image, ANNOTATED, SENSOR_QOS)
                         if self._annotate_every > 0 else None)
        # no robot/joint_states (100 Hz) and no sim/tip_truth: the tip is the shape's last
        # point, the image plane the tracked tip's x (the probe joint, CONTRACT.md) or the
        # driver's /diagnostics; every message is a wake-up of this process
        # the timers run on the wall clock: a display's rates, not the scenario's (at --rate 4
        # sim-time timers made this process 4x as busy for nobody)
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        subs = [self.create_subscription(msg_type, topic, self._keeper(topic), qos, raw=True)
                for msg_type, topic, qos in ((PoseArray, 'sim/needle_shape', STATE_QOS),
                                             (PoseArray, 'model/prediction', STATE_QOS))]
        subs.append(self.create_subscription(PointStamped, 'tracking/tip', self._on_tip,
                                             SENSOR_QOS))
        subs.append(self.create_subscription(Float64MultiArray, 'mpc/command', self._on_plan,
                                             STATE_QOS))
        subs.append(self.create_subscription(DiagnosticArray, DIAGNOSTICS,
                                             self._on_diagnostics, STATE_QOS))
        if self._img_pub is not None:
            subs.append(self.create_subscription(Image, 'us/image', self._on_image, SENSOR_QOS,
                                                 raw=True))
            self.create_timer(0.1, self._annotate_due, clock=wall)
        # polled: the callbacks run from the 10 Hz drain (needle_common.executor), not one
        # wake-up of this process per message (the depths hold 0.1 s of every stream)
        for sub in subs:
            poll(sub)
        self.create_timer(DRAIN_PERIOD_S, lambda: drain(self), clock=wall)
        self.create_timer(1.0 / rate, self.publish_markers, clock=wall)
        self._diag = NodeDiagnostics(self, self._health, self._rejector)
        self.get_logger().info(f'viz: markers at {rate:g} Hz on {MARKERS}; '
                               + (f'every {self._annotate_every}th frame annotated on '
                                  f'{ANNOTATED}' if self._img_pub else 'no annotated stream'))

    # -- callbacks store -------------------------------------------------------------------
    def _keeper(self, topic: str) -> Any:
        def keep(data: bytes) -> None:
            self._raw[topic] = data
        return keep

    def _latest(self, topic: str, msg_type: Any) -> Any:
        """The newest message of a raw-subscribed topic (None: none, or undecodable)."""
        data = self._raw.get(topic)
        if data is None:
            return None
        try:
            return deserialize_message(data, msg_type)
        except Exception as exc:  # a malformed message must not stop the markers
            self._raw.pop(topic, None)
            self._rejector.reject(topic, f'undecodable: {exc}')
            return None

    def _on_tip(self, msg: PointStamped) -> None:
        self._tip = msg
        self._tip_wall = time.monotonic()
        pt = msg.point
        n = len(self._history)
        self._history.add(pt.x, pt.y, pt.z)
        if len(self._history) != n or self._history.last() != self._last_history:
            # the marker's points, kept with the history (not rebuilt at each marker)
            self._last_history = self._history.last()
            self._history_points.append(Point(x=pt.x, y=pt.y, z=pt.z))
        if self._img_pub is not None:
            self._tips_by_stamp[stamp_to_ns(msg.header.stamp)] = (pt.y, pt.z)

    def _on_plan(self, msg: Float64MultiArray) -> None:
        self._plan = list(msg.data)

    def _on_image(self, data: bytes) -> None:
        # only the kept frames are deserialized (every annotate_every-th)
        self._frame_count += 1
        if self._frame_count % self._annotate_every == 0:
            msg = self._latest_image(data)
            if msg is None:
                return
            self._frames.append((stamp_to_ns(msg.header.stamp), msg))
            while len(self._frames) > MAX_KEPT_FRAMES:
                self._frames.popleft()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            key = {'/tracker': 'confidence', '/robot_driver': 'probe [m]'}.get(
                '/' + status.name.rsplit('/', 1)[-1])
            for kv in status.values if key else ():
                if kv.key == key and kv.value not in ('none', ''):
                    try:
                        value = (float(kv.value), time.monotonic())
                    except ValueError:
                        continue
                    if key == 'confidence':
                        self._confidence = value
                    else:
                        self._probe = value

    def _latest_image(self, data: bytes) -> Optional[Image]:
        try:
            return deserialize_message(data, Image)
        except Exception as exc:
            self._rejector.reject('us/image', f'undecodable: {exc}')
            return None

    # -- timers compute --------------------------------------------------------------------
    def _annotate_due(self) -> None:
        """Annotate each kept frame once its tip has arrived or it waited ``MATCH_WAIT_NS``."""
        drain(self)
        newest = self._frames[-1][0] if self._frames else 0
        while self._frames:
            stamp_ns, msg = self._frames[0]
            tip = self._tips_by_stamp.get(stamp_ns)
            if tip is None and newest - stamp_ns < MATCH_WAIT_NS:
                break
            self._frames.popleft()
            try:
                frame = image_to_mono8(msg)
            except ValueError as exc:
                self._rejector.reject('us/image', str(exc))
                continue
            uv = self._geometry.to_pixel(*tip) if tip is not None else None
            conf = self._confidence
            confidence = (conf[0] if conf is not None and time.monotonic() - conf[1] <= 1.5
                          else None)
            rgb = annotate(frame, uv, self._roi, confidence, self._geometry.pixel_m,
                           label=f't {stamp_ns * 1e-9:.2f} s', scale=self._annotate_scale)
            out = Image(header=Header(stamp=msg.header.stamp, frame_id=PROBE_FRAME),
                        height=rgb.shape[0], width=rgb.shape[1], encoding='rgb8',
                        is_bigendian=0, step=rgb.shape[1] * 3)
            out.data = array('B', rgb.tobytes())
            self._img_pub.publish(out)
            self.annotated_published += 1
        # tips of frames no longer kept
        oldest = self._frames[0][0] if self._frames else newest
        for s in [s for s in self._tips_by_stamp if s < oldest]:
            del self._tips_by_stamp[s]

    def _marker(self, ns: str, mtype: int, scale: tuple[float, float, float],
                colour: ColorRGBA, live: bool = True) -> Marker:
        m = Marker(ns=ns, id=0, type=mtype, action=Marker.ADD, color=colour)
        m.header.frame_id = TISSUE_FRAME
        m.header.stamp = self.get_clock().now().to_msg()
        m.scale.x, m.scale.y, m.scale.z = scale
        m.pose.orientation.w = 1.0
        m.frame_locked = False
        if live:
            m.lifetime = self._lifetime
        return m

    def build_markers(self) -> MarkerArray:
        """The markers of everything received so far."""
        out: list[Marker] = []
        shape = self._latest('sim/needle_shape', PoseArray)
        prediction = self._latest('model/prediction', PoseArray)
        now = time.monotonic()
        if self._tip is not None and now - self._tip_wall <= TIP_FRESH_S:
            probe_x: Optional[float] = float(self._tip.point.x)
        elif self._probe is not None and now - self._probe[1] <= 2.0:
            probe_x = self._probe[0]
        else:
            probe_x = None
        truth = None
        if shape is not None and shape.poses:
            # the plant's true tip is the shape's last point (same state, same stamp)
            truth = PointStamped(header=shape.header)
            last = shape.poses[-1].position
            truth.point = Point(x=last.x, y=last.y, z=last.z)
            m = self._marker('sim/needle_shape', Marker.LINE_STRIP, (6.35e-4 * 2, 0.0, 0.0),
                             _rgba(0.75, 0.75, 0.8))
            m.points = [Point(x=q.position.x, y=q.position.y, z=q.position.z)
                        for q in shape.poses]
            m.header.stamp = shape.header.stamp  # the plant state it shows
            out.append(m)
        for ns, msg, colour in (('sim/tip_truth', truth, _rgba(0.2, 0.9, 0.2)),
                                ('tracking/tip', self._tip, _rgba(1.0, 0.2, 0.2))):
            if msg is not None:
                m = self._marker(ns, Marker.SPHERE, (1e-3, 1e-3, 1e-3), colour)
                m.pose.position = Point(x=msg.point.x, y=msg.point.y, z=msg.point.z)
                m.header.stamp = msg.header.stamp
                out.append(m)
        if len(self._history_points) >= 2:
            m = self._marker('tracking/history', Marker.LINE_STRIP, (3e-4, 0.0, 0.0),
                             _rgba(1.0, 0.5, 0.3, 0.9))
            m.points = list(self._history_points)
            out.append(m)
        pred = None
        if prediction is not None and len(prediction.poses) >= 2:
            try:
                depths, ys = pose_array_to_path(prediction)
            except ValueError as exc:
                self._rejector.reject('model/prediction', str(exc))
            else:
                pred = np.column_stack([depths, ys])
                m = self._marker('model/prediction', Marker.LINE_STRIP, (3e-4, 0.0, 0.0),
                                 _rgba(0.3, 0.6, 1.0, 0.9))
                m.points = _points(pred)
                out.append(m)
        if self._plan is not None:
            m = self._marker('mpc/flips', Marker.SPHERE_LIST, (1.5e-3, 1.5e-3, 1.5e-3),
                             _rgba(1.0, 0.85, 0.1))
            m.points = _points(points_at_depths(self._plan, pred, self._coeffs))
            out.append(m)
        if probe_x is not None:
            y0, y1, z0, z1 = self._geometry.plane_extent_m()
            m = self._marker('us/plane', Marker.CUBE, (2e-4, y1 - y0, z1 - z0),
                             _rgba(0.4, 0.8, 1.0, 0.25))
            m.pose.position = Point(x=probe_x, y=(y0 + y1) / 2, z=(z0 + z1) / 2)
            out.append(m)
        m = self._marker('scenario/desired_path', Marker.LINE_STRIP, (3e-4, 0.0, 0.0),
                         _rgba(1.0, 1.0, 1.0, 0.8), live=False)
        m.points = self._desired_points  # built once
        out.append(m)
        if self._obstacle_r > 0.0:
            d = 2.0 * self._obstacle_r
            m = self._marker('scenario/obstacle', Marker.CYLINDER, (d, d, d),
                             _rgba(0.9, 0.3, 0.9, 0.6), live=False)
            m.pose.position = Point(x=self._obstacle[0], y=self._obstacle[1], z=0.0)
            out.append(m)
        m = self._marker('scenario/target', Marker.SPHERE, (1.5e-3, 1.5e-3, 1.5e-3),
                         _rgba(1.0, 0.3, 0.3, 0.8), live=False)
        m.pose.position = Point(x=self._target[0], y=self._target[1], z=0.0)
        out.append(m)
        return MarkerArray(markers=out)

    def publish_markers(self) -> None:
        drain(self)
        self._pub.publish(self.build_markers())
        self.markers_published += 1

    def _health(self) -> Health:
        return Health(state='publishing markers', values={
            'markers published': self.markers_published,
            'annotated frames published': self.annotated_published,
            'annotate every': self._annotate_every,
            'frames kept': len(self._frames)})


def _niced() -> VizNode:
    node = VizNode()
    if node.niceness > 0:
        # not on the control path: on a CPU-bound machine it waits, the graph's nodes do not
        os.nice(node.niceness)
    return node


def main(args: Optional[list[str]] = None) -> None:
    run_node(_niced, args)


if __name__ == '__main__':
    main()
