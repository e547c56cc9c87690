"""
Node ``video_source``: frames from a video file or a frame grabber on ``us/image_raw``.

``path`` (a video file) or ``device`` (a capture device index, e.g. a frame grabber on
``/dev/video0``), ``crop`` [x, y, width, height] px (the ultrasound image inside the
machine's video output; [0, 0, 0, 0] = whole frame), ``frame_rate_hz`` (the publishing rate;
0 = the file's own rate, a device as fast as it delivers), ``at_end`` ('stop': the node says
so and publishes nothing more; 'loop').  Frames are mono8, stamped with the node clock when
read (a video carries no acquisition time).  ``pixel_size_m`` is the calibrated pixel size of
the cropped image: sensor_msgs/Image cannot carry it, so it is logged and in /diagnostics, and
the tracker's ``pixel_size_m`` must be the same.  ``publish_probe_pose`` publishes a fixed probe
at ``probe_x_m`` on ``probe/pose`` before each frame, with its stamp (the tracker's
``probe_source: pose`` for a tracking-only graph with a fixed probe).

A missing file or device ends the node at start with one line (exit code 2).
"""

from typing import Optional

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import Image

from needle_common.contract import PROBE_FRAME, TISSUE_FRAME
from needle_common.conversions import image_cdr
from needle_common.diagnostics import Health, NodeDiagnostics, OK, WARN
from needle_common.node import run_node
from needle_common.parameters import declare, ParameterError
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_igtl.video import VideoConfig, VideoSource


class VideoSourceNode(Node):
    """OpenCV VideoCapture -> us/image_raw (mono8)."""

    def __init__(self, describe_only: bool = False, **kwargs: object) -> None:
        # describe_only: parameters declared, nothing opened (needle_bringup.param_table)
        super().__init__('video_source', **kwargs)

        def p(name: str, default: object, description: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '', choices: object = None) -> object:
            return declare(self, name, default, description, lo=lo, hi=hi, units=units,
                           read_only=True, choices=choices)

        path = p('path', '', 'video file (or give device)')
        device = p('device', -1, 'capture device index, e.g. a frame grabber (-1 = use path)',
                   -1, 1000)
        crop = p('crop', [0, 0, 0, 0], 'x, y, width, height of the image in the frame; width 0 '
                 '= whole frame')
        rate = p('frame_rate_hz', 30.0, "publishing rate; 0 = the file's own rate", 0.0,
                 1000.0, 'Hz')
        at_end = p('at_end', 'stop', "end of a file: 'stop' or 'loop'",
                   choices=('stop', 'loop'))
        self.pixel_size_m = p('pixel_size_m', 6.3e-5, 'pixel size of the cropped image; set '
                              'the tracker to the same', 1e-7, 1e-2, 'm')
        self._frame_id = p('frame_id', PROBE_FRAME, 'frame_id of the images')
        self._probe_pose = p('publish_probe_pose', False,
                             'publish a fixed probe pose (probe_x_m) with each frame')
        self._probe_x = p('probe_x_m', 0.0, 'image plane depth of the fixed probe', -10.0,
                          10.0, 'm')
        if describe_only:
            return
        try:
            self._source = VideoSource(VideoConfig(path=path, device=device,
                                                   crop=tuple(int(v) for v in crop),
                                                   at_end=at_end))
        except (ValueError, TypeError) as exc:
            raise ParameterError(str(exc)) from None
        if rate <= 0:
            rate = self._source.fps if self._source.fps > 0 else 30.0
        self.rate_hz = rate
        self.published = 0
        self.ended = False
        self._pub = self.create_publisher(Image, 'us/image_raw', SENSOR_QOS)
        self._pose_pub = self.create_publisher(PoseStamped, 'probe/pose', STATE_QOS)
        self._timer = self.create_timer(1.0 / rate, self._tick)
        self._diag = NodeDiagnostics(self, self._health)
        self.get_logger().info(f'video_source: {self._source.what}, {self._source.size[0]} x '
                               f'{self._source.size[1]} px, crop {list(crop)}, {rate:g} Hz, '
                               f'pixel {self.pixel_size_m} m, at end: {at_end}')

    def _health(self) -> Health:
        state = 'ended' if self.ended else ('publishing' if self.published else 'starting')
        return Health(state=f'{state}: {self._source.what}', level=WARN if self.ended else OK,
                      values={'frames published': self.published, 'loops': self._source.loops,
                              'frame rate [Hz]': self.rate_hz,
                              'pixel_size_m': self.pixel_size_m})

    def _tick(self) -> None:
        img = self._source.read()
        if img is None:
            self.ended = True
            self._timer.cancel()
            self.get_logger().info(f'video_source: end of {self._source.what} after '
                                   f'{self.published} frames (at_end: stop)')
            return
        now = self.get_clock().now()
        sec, nsec = divmod(now.nanoseconds, 1_000_000_000)
        if self._probe_pose:
            msg = PoseStamped()
            msg.header.stamp = now.to_msg()
            msg.header.frame_id = TISSUE_FRAME
            msg.pose.position.x = float(self._probe_x)
            msg.pose.orientation.w = 1.0
            self._pose_pub.publish(msg)
        self._pub.publish(image_cdr(img, sec, nsec, self._frame_id))
        self.published += 1

    def destroy_node(self) -> None:
        if hasattr(self, '_source'):
            self._source.close()
        super().destroy_node()


def main(args: Optional[list[str]] = None) -> None:
    run_node(VideoSourceNode, args=args)


if __name__ == '__main__':
    main()
