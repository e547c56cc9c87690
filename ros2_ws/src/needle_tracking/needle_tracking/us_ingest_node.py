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

from builtin_interfaces.msg import Time
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from needle_common.diagnostics import Health, NodeDiagnostics, OK, WARN
from needle_common.guards import ClockMonitor, InputRejector, SourceGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_common.qos import SENSOR_QOS
from needle_tracking.conversions import cdr_to_mono8, mono8_to_image
from needle_tracking.frames import FileSource, FileSourceConfig


class UsIngestNode(Node):
    """Validate and normalise raw frames, or play a recorded file."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__('us_ingest', **kwargs)
        # the source is opened once here: no parameter applies at run time, all are read-only
        self._source = declare(self, 'source', 'topic',
                               "'topic' (us/image_raw) or 'file' (video or folder of images)",
                               choices=('topic', 'file'), read_only=True)
        path = declare(self, 'path', '', 'video file or image folder when source is file',
                       read_only=True)
        rate = declare(self, 'frame_rate_hz', 30.0, 'frame rate of a file source', lo=0.1,
                       hi=1000.0, units='Hz', read_only=True)
        loop = declare(self, 'loop', False, 'restart a file source at its end', read_only=True)
        self.pixel_size_m = declare(self, 'pixel_size_m', 6.3e-5,
                                    'pixel size of the source; set the tracker to the same',
                                    lo=1e-7, hi=1e-2, units='m', read_only=True)
        self._frame_id = declare(self, 'frame_id', 'us_probe', 'frame_id of file-source frames',
                                 read_only=True)
        self._rejector = InputRejector(self)
        self._raw_stamps = StampGuard(self, 'us/image_raw', self._rejector)
        self._sources = SourceGuard(self, self._rejector)
        self._clock_monitor = ClockMonitor(self)
        self.published = 0
        self._rejected_at_publish = 0
        self._pub = self.create_publisher(Image, 'us/image', SENSOR_QOS)
        self._file: Optional[FileSource] = None
        if self._source == 'topic':
            # raw: parsed here with numpy; a frame already mono8 goes out as the same bytes
            self._sources.subscribe(Image, 'us/image_raw', self._on_raw, SENSOR_QOS, raw=True)
        else:
            self._file = FileSource(FileSourceConfig(path=path, loop=loop))
            self._timer = self.create_timer(1.0 / rate, self._on_file_timer)
        self._diag = NodeDiagnostics(self, self._health, self._rejector, sources=self._sources)
        self.get_logger().info(f'us_ingest: source {self._source} {path}, pixel '
                               f'{self.pixel_size_m} m')

    def _health(self) -> Health:
        # refusals since the last frame went out: the tracker gets nothing, so WARN (the counts
        # by reason follow under 'rejected ...')
        refused = self._rejector.total - self._rejected_at_publish
        if refused:
            state = (f'refusing frames ({self._source}): {refused} refused since the last '
                     f'frame published')
            level = WARN
        else:
            state = f'normalising frames ({self._source})' if self.published else \
                f'waiting for frames ({self._source})'
            level = OK
        return Health(state=state, level=level,
                      values={'frames published': self.published, 'source': self._source})

    def _published(self) -> None:
        self.published += 1
        self._rejected_at_publish = self._rejector.total

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def _on_raw(self, data: bytes) -> None:
        try:
            view, img = cdr_to_mono8(data)
        except ValueError as exc:
            self._rejector.reject('us/image_raw', str(exc))
            return
        stamp = Time(sec=view.sec, nanosec=view.nanosec)
        if not self._raw_stamps.accept(stamp):
            return
        if view.encoding == 'mono8' and view.step == view.width:
            out: object = data  # already normalised: republish the same bytes
        else:
            out = mono8_to_image(img, Header(stamp=stamp, frame_id=view.frame_id))
        self._pub.publish(out)
        self._published()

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
        self._published()

    def destroy_node(self) -> None:
        if self._file is not None:
            self._file.close()
        super().destroy_node()


def main(args: Optional[list[str]] = None) -> None:
    run_node(UsIngestNode, args=args)


if __name__ == '__main__':
    main()
