"""
Node ``tracker``: Algorithm 5.1 on ``us/image``, tip and cutting path in ``tissue``.

Subscribes ``us/image`` (mono8; other common encodings are converted) and the probe position:
``robot/joint_states`` (``probe_source: joint_states``, the default, a robot holds the probe) or
``probe/pose`` (``probe_source: pose``, geometry_msgs/PoseStamped in ``tissue`` whose position.x
is the image plane's depth: a free or fixed probe tracked by the lab, e.g. needle_igtl's
igtl_source from a PLUS Server's ProbeToReference).  The probe position gives the image plane's
depth at the frame stamp (
interpolated between the two joint samples that bracket it: a tracked frame's tip waits, at most
``probe_wait_s`` of frame time, for the first joint sample at or after its stamp, so the tip is
the same whichever of the two messages arrived first, live or replayed from a bag; no tip is
published with a guessed depth).  Publishes ``tracking/tip`` (PointStamped, nothing while the
track is lost) and, from a timer, ``tracking/cutting_path`` (PoseArray, the least-squares cubic
spline, a knot every ``path_knot_spacing_m``, sampled every ``path_step_m`` from depth 0 to the
current depth).  The tracker runs in the image callback: it
takes about a millisecond per frame (scripts/bench_tracker.py), well below the frame period.
"""

from collections import deque
import math
from typing import Any, Optional

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseArray, PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Header

from needle_common.conversions import (
    all_finite,
    joint_positions,
    path_to_pose_array,
    stamp_to_ns,
)
from needle_common.diagnostics import Health, NodeDiagnostics, WARN
from needle_common.executor import drain, poll
from needle_common.guards import ClockMonitor, InputRejector, SourceGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_common.qos import polled, SENSOR_QOS, STATE_QOS
from needle_tracking.conversions import cdr_to_mono8, tip_to_point
from needle_tracking.cutting_path import CuttingPath, CuttingPathConfig
from needle_tracking.geometry import ImageGeometry, ProbeHistory
from needle_tracking.tracker import NeedleTracker, TrackerConfig, TrackResult


class TrackerNode(Node):
    """Thin ROS wrapper of ``needle_tracking.tracker.NeedleTracker``."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__('tracker', **kwargs)

        def p(name: str, default: object, description: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '') -> Any:
            # the tracker, geometry and path are built once here: no parameter applies at
            # run time, so all are read-only
            return declare(self, name, default, description, lo=lo, hi=hi, units=units,
                           read_only=True)

        roi_u = p('roi_u', -1.0, 'initial needle column; negative = automatic first-frame '
                  'search', -1.0, 8192.0, 'px')
        roi_v = p('roi_v', -1.0, 'initial needle row; negative = automatic first-frame search',
                  -1.0, 8192.0, 'px')
        self._config = TrackerConfig(
            roi_size=p('roi_size', 75, 'ROI side', 25, 1001, 'px'),
            mask_diameter_px=p('mask_diameter_px', 21,
                               'SUSAN circular mask diameter, the needle diameter', 5, 101, 'px'),
            median_ksize=p('median_ksize', 5, 'median filter aperture (odd)', 1, 15, 'px'),
            min_confidence=p('min_confidence', 0.2, 'frames below this confidence are misses',
                             0.0, 1.0),
            reacquire_confidence=p('reacquire_confidence', 0.4,
                                   'confidence needed to resume a lost track', 0.0, 1.0),
            lost_after=p('lost_after', 3, 'consecutive misses that lose the track', 1, 1000,
                         'frames'),
            max_jump_px=p('max_jump_px', 12.0, 'largest plausible centroid motion', 0.5, 500.0,
                          'px per frame'),
            blank_std=p('blank_std', 2.0, 'gray-level std below which a ROI or frame is blank',
                        0.0, 254.0, 'gray levels'),
            validate_after=p('validate_after', 10,
                             'frames unlike a needle before a track check (0 = off)', 0, 10000,
                             'frames'),
            reacquire_tail=p('reacquire_tail', True,
                             're-acquire only blobs with a comet tail below them'),
            seed=p('seed', 0, 'seed of the fast SSD search', 0, 2**31 - 1),
        )
        self._geometry = ImageGeometry(
            pixel_size_m=p('pixel_size_m', 6.3e-5, 'pixel size', 1e-7, 1e-2, 'm'),
            origin_u=p('origin_u', 320.0, 'column of y = 0', -1e5, 1e5, 'px'),
            origin_v=p('origin_v', 240.0, 'row of z = 0', -1e5, 1e5, 'px'),
        )
        self._path_config = CuttingPathConfig(
            degree=p('path_degree', 3, 'cutting path polynomial (spline piece) degree', 1, 5),
            sample_step_m=p('path_step_m', 1e-3, 'spacing of the published path samples',
                            1e-5, 0.1, 'm'),
            knot_spacing_m=p('path_knot_spacing_m', 0.01, 'depth between the knots of the '
                             'cutting path spline; 0: one polynomial over the whole path '
                             "(the paper's cubic)", 0.0, 1.0, 'm'),
        )
        path_rate = p('path_rate_hz', 5.0, 'cutting path publishing rate', 0.1, 100.0, 'Hz')
        self._frame_id = p('frame_id', 'tissue', 'frame of the outputs')
        self._probe_wait_ns = int(1e9 * p(
            'probe_wait_s', 0.5, 'longest a tracked frame waits for a joint sample at or after '
            'its stamp (frame time); older frames are dropped with a warning', 0.0, 10.0, 's'))
        self._probe_source = declare(
            self, 'probe_source', 'joint_states', "where the image plane's depth comes from: "
            "'joint_states' (the probe joint of robot/joint_states) or 'pose' (position.x of "
            'probe/pose, a PoseStamped in tissue: a probe tracked without a robot)',
            choices=('joint_states', 'pose'), read_only=True)
        self._probe_topic = 'robot/joint_states' if self._probe_source == 'joint_states' \
            else 'probe/pose'
        init = (roi_u, roi_v) if roi_u >= 0.0 and roi_v >= 0.0 else None

        self._tracker = NeedleTracker(self._config, init_uv=init)
        self._path = CuttingPath(self._path_config)
        self._probe = ProbeHistory()
        self._rejector = InputRejector(self)
        self._image_stamps = StampGuard(self, 'us/image', self._rejector)
        self._joint_stamps = StampGuard(self, self._probe_topic, self._rejector)
        self._sources = SourceGuard(self, self._rejector)
        self._clock_monitor = ClockMonitor(self)
        self._path_dirty = False
        self._last_stamp = None
        # tracked frames waiting for the joint sample that brackets their stamp, oldest first:
        # (stamp ns, header stamp, u, v)
        self._pending: deque[tuple[int, Any, float, float]] = deque()
        self.frames = 0
        self.tips = 0
        self.lost_events = 0
        self.last_result: Optional[TrackResult] = None

        self._tip_pub = self.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
        self._path_pub = self.create_publisher(PoseArray, 'tracking/cutting_path', STATE_QOS)
        # raw: the frame is parsed with numpy (needle_tracking.conversions.cdr_to_mono8)
        self._sources.subscribe(Image, 'us/image', self._on_image, SENSOR_QOS, raw=True)
        # polled: the joint samples are taken when a frame arrives (its sample came first: the
        # frame is stamped with it and took two more hops) and at the path timer
        if self._probe_source == 'joint_states':
            poll(self._sources.subscribe(JointState, 'robot/joint_states', self._on_joints,
                                         polled(STATE_QOS)))
        else:
            poll(self._sources.subscribe(PoseStamped, 'probe/pose', self._on_pose,
                                         polled(STATE_QOS)))
        self.create_timer(1.0 / path_rate, self._publish_path)
        self._diag = NodeDiagnostics(self, self._health, self._rejector, sources=self._sources)
        self.get_logger().info(
            f'tracker: ROI {self._config.roi_size} px at '
            f'{"automatic search" if init is None else init}, mask '
            f'{self._config.mask_diameter_px} px, pixel {self._geometry.pixel_size_m} m, '
            f'probe position from {self._probe_topic}')

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def _health(self) -> Health:
        res = self.last_result
        if res is None:
            state, level = 'no frame yet', WARN
        elif res.status == 'lost':
            state, level = f'lost: {res.reason}', WARN
        else:
            state, level = ('tracking' if res.status == 'ok' else f'miss: {res.reason}'), 0
        return Health(state=state, level=level, values={
            'confidence': float(res.confidence) if res is not None else None,
            'appearance': res.appearance if res is not None and res.ok else None,
            'centre offset u px': (float(res.offset_u) if res is not None and res.ok
                                   else None),
            'centre offset v px': (float(res.offset_v) if res is not None and res.ok
                                   else None),
            'echo contrast sigma': (float(res.contrast) if res is not None
                                    and math.isfinite(res.contrast) else None),
            'track losses': self.lost_events, 'frames': self.frames, 'tips': self.tips,
            'tips waiting for a joint sample': len(self._pending)})

    def _on_joints(self, msg: JointState) -> None:
        if not all_finite(msg.position):
            # only the probe joint is used here, but a NaN anywhere means a broken sample
            values = ', '.join(f'{n}={p}' for n, p in zip(msg.name, msg.position))
            self._rejector.reject('robot/joint_states',
                                  f'position has a non-finite value ({values})')
            return
        try:
            x = joint_positions(msg, ('probe',))['probe'][0]
        except ValueError as exc:
            self._rejector.reject('robot/joint_states', str(exc))
            return
        if self._joint_stamps.accept(msg.header.stamp):
            self._probe.add(stamp_to_ns(msg.header.stamp), x)
            self._flush_pending()

    def _on_pose(self, msg: PoseStamped) -> None:
        p = msg.pose.position
        if not all_finite((p.x, p.y, p.z)):
            self._rejector.reject('probe/pose', f'position has a non-finite value '
                                  f'({p.x}, {p.y}, {p.z})')
            return
        if self._joint_stamps.accept(msg.header.stamp):
            self._probe.add(stamp_to_ns(msg.header.stamp), float(p.x))
            self._flush_pending()

    def _on_image(self, data: bytes) -> None:
        drain(self)
        try:
            view, frame = cdr_to_mono8(data)
        except ValueError as exc:
            self._rejector.reject('us/image', str(exc))
            return
        n = self._config.roi_size
        if frame.shape[0] < n or frame.shape[1] < n:
            self._rejector.reject('us/image', f'image {frame.shape[1]}x{frame.shape[0]} '
                                  f'smaller than roi_size {n}')
            return
        stamp = Time(sec=view.sec, nanosec=view.nanosec)
        if not self._image_stamps.accept(stamp):
            return
        self.frames += 1
        result = self._tracker.update(frame)
        previous = self.last_result.status if self.last_result is not None else 'ok'
        self.last_result = result
        if result.status == 'lost' and previous != 'lost':
            self.lost_events += 1
            self.get_logger().warning(f'track lost ({result.reason}): no tip is published '
                                      'until the needle is found again')
        elif result.ok and previous == 'lost':
            self.get_logger().info(f'track re-acquired at ({result.u:.1f}, {result.v:.1f}) px')
        if not result.ok:
            return
        self._pending.append((stamp_to_ns(stamp), stamp, result.u, result.v))
        self._flush_pending()

    def _flush_pending(self) -> None:
        """Publish, in frame order, every waiting tip whose stamp the joint samples bracket."""
        newest = self._pending[-1][0] if self._pending else 0
        while self._pending:
            stamp_ns, stamp, u, v = self._pending[0]
            probe_x = self._probe.at(stamp_ns)
            if probe_x is None:
                oldest = self._probe.oldest_ns()
                if oldest is not None and stamp_ns < oldest:
                    reason = f'is older than every {self._probe_topic} sample kept'
                elif newest - stamp_ns > self._probe_wait_ns:
                    reason = (f'had no {self._probe_topic} sample at or after it within '
                              f'{self._probe_wait_ns / 1e9:g} s of frame time')
                else:
                    return  # wait for the next joint sample
                self._pending.popleft()
                self._rejector.reject('us/image', f'tracked frame at {stamp_ns / 1e9:.3f} s '
                                      f'{reason}: its depth is unknown, no tip published')
                continue
            self._pending.popleft()
            x, y, z = self._geometry.to_tissue(u, v, probe_x)
            header = Header(stamp=stamp, frame_id=self._frame_id)
            self._tip_pub.publish(tip_to_point(x, y, z, header))
            self.tips += 1
            if self._path.add(x, y):
                self._path_dirty = True
                self._last_stamp = stamp

    def _publish_path(self) -> None:
        drain(self)
        if not self._path_dirty or self._last_stamp is None:
            return
        self._path_dirty = False
        depth = self._probe.latest()
        samples = self._path.sample(depth)
        if samples.shape[0] == 0:
            return
        self._path_pub.publish(path_to_pose_array(samples[:, 0], samples[:, 1], self._frame_id,
                                                  self._last_stamp))


def main(args: Optional[list[str]] = None) -> None:
    run_node(TrackerNode, args=args)


if __name__ == '__main__':
    main()
