"""
Node ``us_ingest``: validated, mono8-normalised ultrasound frames on ``us/image``.

``source: topic`` (default) takes ``sensor_msgs/Image`` on ``us/image_raw`` in any of
mono8, mono16, rgb8, bgr8, rgba8, bgra8 (and 8UC1/3/4, 16UC1), converts to mono8 and
republishes with the acquisition stamp.  A malformed frame is dropped through
``InputRejector`` (a rate-limited error naming the bad field, a counter); the node keeps running.
The conversion is a few hundred microseconds, so it runs in the subscription callback.

``source: file`` reads a video file or a folder of images through OpenCV at ``frame_rate_hz``
(recorded clinical data), stamped with the node clock at read time.  ``pixel_size_m`` is the
recording's pixel size; ``sensor_msgs/Image`` cannot carry it, so it is logged at start and the
tracker's ``pixel_size_m`` must be set to the same value.
"""

from typing import Optional

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from needle_common.guards import InputRejector, PublisherGuard, StampGuard
from needle_common.node import run_node
from needle_common.qos import SENSOR_QOS
from needle_tracking.conversions import image_to_mono8, mono8_to_image
from needle_tracking.frames import FileSource, FileSourceConfig


class UsIngestNode(Node):
    """Validate and normalise raw frames, or play a recorded file."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__('us_ingest', **kwargs)
        self._source = str(self.declare_parameter('source', 'topic', ParameterDescriptor(
            description="'topic' (us/image_raw) or 'file' (video or folder of images)")).value)
        path = str(self.declare_parameter('path', '', ParameterDescriptor(
            description='video file or image folder when source is file')).value)
        rate = float(self.declare_parameter('frame_rate_hz', 30.0, ParameterDescriptor(
            description='frame rate of a file source (Hz)',
            floating_point_range=[FloatingPointRange(from_value=0.1, to_value=1000.0)])).value)
        loop = bool(self.declare_parameter('loop', False, ParameterDescriptor(
            description='restart a file source at its end')).value)
        self.pixel_size_m = float(self.declare_parameter('pixel_size_m', 6.3e-5,
                                  ParameterDescriptor(
            description='pixel size of the source (m); set the tracker to the same',
            floating_point_range=[FloatingPointRange(from_value=1e-7, to_value=1e-2)])).value)
        self._frame_id = str(self.declare_parameter('frame_id', 'us_probe', ParameterDescriptor(
            description='frame_id of file-source frames')).value)
        if self._source not in ('topic', 'file'):
            raise ValueError(f"parameter source must be 'topic' or 'file', got {self._source!r}")
        self._rejector = InputRejector(self)
        self._raw_stamps = StampGuard(self, 'us/image_raw', self._rejector)
        self._pub_guard = PublisherGuard(self, self._rejector)
        self.published = 0
        self._pub = self.create_publisher(Image, 'us/image', SENSOR_QOS)
        self._file: Optional[FileSource] = None
        if self._source == 'topic':
            self._pub_guard.watch(
                self.create_subscription(Image, 'us/image_raw', self._on_raw, SENSOR_QOS))
        else:
            self._file = FileSource(FileSourceConfig(path=path, loop=loop))
            self._timer = self.create_timer(1.0 / rate, self._on_file_timer)
        self.get_logger().info(f'us_ingest: source {self._source} {path}, pixel '
                               f'{self.pixel_size_m} m')

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def _on_raw(self, msg: Image) -> None:
        try:
            img = image_to_mono8(msg)
        except ValueError as exc:
            self._rejector.reject('us/image_raw', str(exc))
            return
        if not self._raw_stamps.accept(msg.header.stamp):
            return
        if msg.encoding == 'mono8' and msg.step == msg.width:
            out = msg  # already normalised: republish as is (no copy)
        else:
            out = mono8_to_image(img, msg.header)
        self._pub.publish(out)
        self.published += 1

    def _on_file_timer(self) -> None:
        assert self._file is not None
        try:
            img = self._file.read()
        except ValueError as exc:
            self._rejector.reject(self._file.config.path, str(exc))
            return
        if img is None:
            self.get_logger().info(f'end of {self._file.config.path} after '
                                   f'{self.published} frames')
            self._timer.cancel()
            return
        header = Header(stamp=self.get_clock().now().to_msg(), frame_id=self._frame_id)
        self._pub.publish(mono8_to_image(img, header))
        self.published += 1

    def destroy_node(self) -> None:
        if self._file is not None:
            self._file.close()
        super().destroy_node()


def main(args: Optional[list[str]] = None) -> None:
    run_node(UsIngestNode, args=args)


if __name__ == '__main__':
    main()
