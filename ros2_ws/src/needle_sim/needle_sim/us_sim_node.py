"""
us_sim: transverse B-mode frames at the probe plane, from the true needle shape.

Subscribes sim/needle_shape (the plant) and robot/joint_states (the probe joint).  A frame is
acquired at a joint sample, at most ``frame_rate_hz`` (a sample at least 0.75 of a frame
period after the previous frame's), with that sample's probe position and stamp: the frame's
stamp is the instant its probe position is known for (so the tracker finds the joint sample of
its frame at once instead of waiting for the next one), and the graph's sim time needs no
frame timer.  It publishes us/image_raw (mono8, frame ``us_probe``) and sim/us_truth (same
stamp; point.x = u, point.y = v in px, frame ``us_probe_px``; NaN when no needle is in the
frame).  Dropped frames publish neither.  The needle shape is polled (taken at each frame).
"""

from typing import Any, Optional

from geometry_msgs.msg import PointStamped, PoseArray
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState

from needle_common.conversions import image_cdr, joint_positions, stamp_to_ns
from needle_common.diagnostics import Health, NodeDiagnostics
from needle_common.executor import drain, poll
from needle_common.guards import ClockMonitor, InputRejector, SourceGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_common.qos import polled, SENSOR_QOS, STATE_QOS
from needle_sim.conversions import (
    point_msg,
    shape_from_cdr,
    truth_px,
)
from needle_sim.us_sim import UltrasoundSim, UsFaults, UsSimConfig


class UsSimNode(Node):

    def __init__(self, **kwargs: object) -> None:
        super().__init__('us_sim', **kwargs)
        d = UsSimConfig()
        df = UsFaults()

        def fp(name: str, default: float, desc: str, lo: float, hi: float,
               units: str = '') -> float:
            # every parameter is read once here (read-only: none is applied at run time)
            return declare(self, name, default, desc, lo=lo, hi=hi, units=units, read_only=True)

        def ip(name: str, default: int, desc: str, lo: int, hi: int, units: str = '') -> int:
            return declare(self, name, default, desc, lo=lo, hi=hi, units=units, read_only=True)

        seed = ip('seed', 0, 'speckle, clutter, noise and fault draws', 0, 2 ** 31 - 1)
        rate = fp('frame_rate_hz', 30.0, 'frame rate (at most: frames are taken at joint samples)',
                  1.0, 200.0, 'Hz')
        t_oov = fp('out_of_view_start_s', -1.0,
                   'needle out of view from this time (since the first frame); < 0: never',
                   -1.0, 1e6, 's')
        t_oov_end = fp('out_of_view_end_s', -1.0, 'end of the out-of-view interval',
                       -1.0, 1e6, 's')
        faults = UsFaults(
            drop_prob=fp('drop_prob', df.drop_prob, 'probability of a dropped frame', 0.0, 1.0),
            blank_prob=fp('blank_prob', df.blank_prob, 'probability of a black frame',
                          0.0, 1.0),
            gain_change_time_s=fp('gain_change_time_s', df.gain_change_time_s,
                                  'sudden gain change at this time (since the first frame); '
                                  '< 0: never', -1.0, 1e6, 's'),
            gain_change_factor=fp('gain_change_factor', df.gain_change_factor,
                                  'the sudden gain factor', 0.01, 100.0),
            out_of_view=((t_oov, t_oov_end),) if 0.0 <= t_oov <= t_oov_end else (),
            clutter_count=ip('clutter_count', df.clutter_count,
                             'extra bright echoes per elevation slice', 0, 50),
            clutter_brightness=fp('clutter_brightness', df.clutter_brightness,
                                  'clutter amplitude relative to the needle echo', 0.0, 10.0),
        )
        cfg = UsSimConfig(
            width=ip('width', d.width, 'image width', 64, 4096, 'px'),
            height=ip('height', d.height, 'image height', 64, 4096, 'px'),
            pixel_size_m=fp('pixel_size_m', d.pixel_size_m, 'pixel size', 1e-6, 1e-3, 'm'),
            u0=fp('u0', d.u0, 'column of y = 0', -1e4, 1e4, 'px'),
            v0=fp('v0', d.v0, 'row of z = 0', -1e4, 1e4, 'px'),
            gain=fp('gain', d.gain, 'envelope gain', 0.01, 100.0),
            noise_level=fp('noise_level', d.noise_level, 'electronic noise (tissue = 1)',
                           0.0, 10.0),
            z_drift_per_m=fp('z_drift_per_m', d.z_drift_per_m,
                             'out-of-plane needle drift z per m of probe x', -1.0, 1.0,
                             'm/m'),
            faults=faults,
        )
        self._sim = UltrasoundSim(cfg, seed=seed)
        self._rejector = InputRejector(self)
        self._joint_stamps = StampGuard(self, 'robot/joint_states', self._rejector)
        self._sources = SourceGuard(self, self._rejector)
        self._clock_monitor = ClockMonitor(self)
        self._shape = None
        self._probe_x: Optional[float] = None
        self._t0_ns: Optional[int] = None
        self.frames_published = 0
        self._img_pub = self.create_publisher(Image, 'us/image_raw', SENSOR_QOS)
        self._truth_pub = self.create_publisher(PointStamped, 'sim/us_truth', SENSOR_QOS)
        self._period_ns = int(1e9 / rate)
        self._last_frame_ns: Optional[int] = None
        # raw: only the newest shape is decoded, at a frame (numpy, not a Python object per pose)
        self._shape_raw: Optional[bytes] = None
        poll(self._sources.subscribe(PoseArray, 'sim/needle_shape', self._on_shape,
                                     polled(STATE_QOS), raw=True))
        self._sources.subscribe(JointState, 'robot/joint_states', self._on_joints, STATE_QOS)
        self._diag = NodeDiagnostics(self, self._health, self._rejector, sources=self._sources)

    def _health(self) -> Health:
        state = ('rendering' if self.frames_published else
                 'waiting for sim/needle_shape and robot/joint_states')
        return Health(state=state, values={'frames published': self.frames_published,
                                           'probe x [m]': self._probe_x})

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def _on_shape(self, data: bytes) -> None:
        self._shape_raw = data

    def _decode_shape(self) -> None:
        data, self._shape_raw = self._shape_raw, None
        if data is None:
            return
        try:
            self._shape = shape_from_cdr(data)
        except ValueError as exc:
            self._rejector.reject('sim/needle_shape', str(exc))

    def _on_joints(self, msg: JointState) -> None:
        try:
            pos = joint_positions(msg, ('probe',))
        except ValueError as exc:
            self._rejector.reject('robot/joint_states', str(exc))
            return
        if not self._joint_stamps.accept(msg.header.stamp):
            return
        self._probe_x = pos['probe'][0]
        t_ns = stamp_to_ns(msg.header.stamp)
        if (self._last_frame_ns is None
                or t_ns - self._last_frame_ns >= 0.75 * self._period_ns):
            self._last_frame_ns = t_ns
            self._acquire(t_ns, msg.header.stamp)

    def _acquire(self, t_ns: int, stamp: Any) -> None:
        """Render and publish the frame at the joint sample of ``t_ns`` (its stamp)."""
        drain(self)  # the newest needle shape
        self._decode_shape()
        if self._t0_ns is None:
            self._t0_ns = t_ns
        t = (t_ns - self._t0_ns) * 1e-9
        frame = self._sim.frame(t, self._probe_x, self._shape)
        if frame.image is None:
            return
        # serialized with numpy (one copy of the pixels; rclpy's conversion costs ~0.5 ms)
        self._img_pub.publish(image_cdr(frame.image, stamp.sec, stamp.nanosec, 'us_probe'))
        self._truth_pub.publish(point_msg(truth_px(frame.truth), stamp, 'us_probe_px'))
        self.frames_published += 1


def main(args: Optional[list[str]] = None) -> None:
    run_node(UsSimNode, args)


if __name__ == '__main__':
    main()
