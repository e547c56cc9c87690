"""
Node ``igtl_source``: ultrasound frames and the probe pose from an OpenIGTLink server (PLUS).

An OpenIGTLink client (``host``, ``port``; PLUS Server's default 18944) that reconnects when the
server goes away and comes back.  Messages of device ``image_device`` (IMAGE, default
``Image_Reference``) become ``sensor_msgs/Image`` mono8 on ``us/image_raw`` (to us_ingest);
messages of ``probe_device`` (TRANSFORM, default ``ProbeToReference``) become the probe pose
``probe/pose`` (geometry_msgs/PoseStamped in ``tissue``, m), which the tracker uses with
``probe_source: pose``.  With ``probe_device`` empty the probe is fixed: every frame is preceded
by a pose at ``fixed_probe_x_m`` with the frame's stamp.

- Conversion to mono8 (``needle_igtl.conversions.frame_to_mono8``): uint8 as is; uint16, int16
  and float32 through the window ``window_min``..``window_max`` (or, when they are equal, each
  frame's own min..max); uint8 RGB(A) to grey.
- Pixel spacing: the message's (the norms of its IJK-to-world columns, mm) against
  ``pixel_size_m`` (the tracker's: set both the same); ``spacing_check: check`` refuses a frame
  off by more than ``spacing_tolerance`` (relative), ``warn`` logs it once and passes the
  frame, ``ignore`` does not look (servers that send an identity matrix).
- Stamps: ``stamp_source: header`` (default) takes the OpenIGTLink header's timestamp (exact to
  the nanosecond; PLUS stamps each frame at acquisition), ``receipt`` the node clock when the
  message was read.
- Probe pose: ``tissue_from_reference`` (16 row-major values, mm) maps the server's Reference
  frame to the tissue frame; the pose's position is the probe origin there, in m.
- Refused, with one line each, counted, the node keeps running: a 3D volume, a scalar type or
  message type it does not know, a size mismatch (data against the header's image size, or the
  frame against ``width``/``height`` when given), a CRC mismatch, a malformed transform; a
  corrupt header (the stream cannot be re-framed) drops the connection, which is re-opened.
- /diagnostics: connected, connections, frames and poses, frames per second (over the last
  status period), the last refusal, the last link error.

Frames are converted and published from the client's thread (as they arrive, in order).
"""

from collections import deque
import threading
import time
from typing import Optional

from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image

from needle_common.contract import PROBE_FRAME, TISSUE_FRAME
from needle_common.conversions import image_cdr, ns_to_stamp
from needle_common.diagnostics import ERROR, Health, NodeDiagnostics, OK, WARN
from needle_common.guards import InputRejector
from needle_common.node import run_node
from needle_common.parameters import declare, ParameterError
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_igtl.conversions import (
    check_crc,
    decode_image,
    decode_transform,
    frame_to_mono8,
    Header,
    matrix_from_list,
    MM_PER_M,
    Refused,
    rotation_to_quaternion,
)
from needle_igtl.transport import IgtlClient

KNOWN_TYPES = ('IMAGE', 'TRANSFORM', 'STRING', 'STATUS', 'POINT', 'POSITION', 'POLYDATA',
               'QTDATA', 'TDATA', 'IMGMETA', 'LBMETA', 'COLORT', 'SENSOR', 'NDARRAY', 'CAPABIL',
               'BIND', 'TRAJ', 'COMMAND', 'RTS_COMMAND', 'VIDEO', 'VIDEOMETA')


class IgtlSourceNode(Node):
    """OpenIGTLink IMAGE -> us/image_raw, TRANSFORM -> probe/pose."""

    def __init__(self, describe_only: bool = False, **kwargs: object) -> None:
        # describe_only: parameters declared, no connection (needle_bringup.param_table)
        super().__init__('igtl_source', **kwargs)

        def p(name: str, default: object, description: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '', choices: object = None) -> object:
            # the client is opened once here: every parameter is read-only
            return declare(self, name, default, description, lo=lo, hi=hi, units=units,
                           read_only=True, choices=choices)

        self.host = p('host', '127.0.0.1', 'OpenIGTLink server (PLUS Server) host')
        self.port = p('port', 18944, 'OpenIGTLink server port (PLUS default 18944)', 1, 65535)
        self._image_device = p('image_device', 'Image_Reference',
                               'device name of the IMAGE messages to track')
        self._probe_device = p('probe_device', 'ProbeToReference',
                               "device name of the probe's TRANSFORM; '' = a fixed probe at "
                               'fixed_probe_x_m')
        self._fixed_x = p('fixed_probe_x_m', 0.0, 'image plane depth of a fixed probe '
                          "(probe_device '')", -10.0, 10.0, 'm')
        self._stamp_source = p('stamp_source', 'header',
                               "stamp of the outputs: 'header' (the OpenIGTLink timestamp) or "
                               "'receipt' (the node clock when read)",
                               choices=('header', 'receipt'))
        self.pixel_size_m = p('pixel_size_m', 6.3e-5, 'pixel size the tracker uses; the '
                              "messages' spacing is checked against it", 1e-7, 1e-2, 'm')
        self._spacing_check = p('spacing_check', 'check',
                                "'check' refuses a frame whose spacing differs from "
                                "pixel_size_m, 'warn' logs it once, 'ignore' does not look",
                                choices=('check', 'warn', 'ignore'))
        self._spacing_tol = p('spacing_tolerance', 0.01, 'relative spacing difference allowed',
                              0.0, 1.0)
        self._window = (p('window_min', 0.0, 'gray level mapped to 0 (non-uint8 frames)',
                          -1e9, 1e9), p('window_max', 0.0, 'gray level mapped to 255; equal '
                                        "to window_min: each frame's own range", -1e9, 1e9))
        self._width = p('width', 0, 'expected frame width (0 = any)', 0, 65535, 'px')
        self._height = p('height', 0, 'expected frame height (0 = any)', 0, 65535, 'px')
        self._frame_id = p('frame_id', PROBE_FRAME, 'frame_id of the images')
        reconnect = p('reconnect_period_s', 0.5, 'wait between connection attempts', 0.01,
                      60.0, 's')
        try:
            self._tissue_from_ref = matrix_from_list(
                p('tissue_from_reference', [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
                                            0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                  "4x4 row-major: the server's Reference frame -> tissue (translation mm)"),
                'igtl_source: tissue_from_reference')
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self._rejector = InputRejector(self)
        self._lock = threading.Lock()
        self.frames = 0
        self.poses = 0
        self.ignored = 0
        self.last_refusal = ''
        self._spacing_warned = False
        self._recent: deque[float] = deque(maxlen=1000)  # monotonic receipt times of frames
        self._last_stamp_ns: dict[str, int] = {}
        self._image_pub = self.create_publisher(Image, 'us/image_raw', SENSOR_QOS)
        self._pose_pub = self.create_publisher(PoseStamped, 'probe/pose', STATE_QOS)
        self._diag = NodeDiagnostics(self, self._health, self._rejector)
        self._client = IgtlClient(self.host, self.port, self._on_message, self._on_link,
                                  self._on_refused, reconnect_s=reconnect)
        self.get_logger().info(
            f'igtl_source: OpenIGTLink client of {self.host}:{self.port}, IMAGE '
            f'{self._image_device!r} -> us/image_raw, '
            + (f'TRANSFORM {self._probe_device!r} -> probe/pose' if self._probe_device
               else f'fixed probe at x = {self._fixed_x} m -> probe/pose')
            + f', pixel {self.pixel_size_m} m (spacing {self._spacing_check}), stamps from '
            f'the {self._stamp_source}')
        if not describe_only:
            self._client.start()

    # -- status --------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._client.status.connected

    @property
    def connections(self) -> int:
        return self._client.status.connections

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def fps(self, window_s: float = 1.0) -> float:
        now = time.monotonic()
        with self._lock:
            n = sum(1 for t in self._recent if now - t <= window_s)
        return n / window_s

    def _health(self) -> Health:
        st = self._client.status
        if st.connected:
            state, level = f'connected to {self.host}:{self.port}', OK
        elif st.connections:
            state, level = f'disconnected from {self.host}:{self.port}, reconnecting', ERROR
        else:
            state, level = f'connecting to {self.host}:{self.port}', WARN
        return Health(state=state, level=level, values={
            'connected': st.connected, 'connections': st.connections,
            'frames': self.frames, 'frames per second': round(self.fps(), 2),
            'probe poses': self.poses, 'messages ignored (other devices/types)': self.ignored,
            'last refusal': self.last_refusal or 'none',
            'last link error': st.last_error or 'none'})

    # -- the client thread ---------------------------------------------------------------------
    def _on_link(self, connected: bool, reason: str) -> None:
        if connected:
            self.get_logger().info(f'igtl_source: {reason}')
        else:
            self.get_logger().warning(f'igtl_source: connection lost ({reason}); reconnecting '
                                      f'to {self.host}:{self.port}')

    def _refuse(self, what: str, reason: str) -> None:
        self.last_refusal = reason
        self._rejector.reject(what, reason)

    def _on_refused(self, reason: str) -> None:
        self._refuse(f'igtl {self.host}:{self.port}', reason)

    def _stamp_ns(self, header: Header) -> int:
        if self._stamp_source == 'header':
            return header.stamp_ns
        return self.get_clock().now().nanoseconds

    def _on_message(self, header: Header, body: bytes) -> None:
        try:
            self._handle(header, body)
        except Refused as exc:
            self._refuse(f'igtl {header.device or header.msg_type}', str(exc))
        except Exception as exc:  # noqa: BLE001 - a message must never end the client thread
            self._refuse(f'igtl {header.device or header.msg_type}',
                         f'{header.msg_type} {header.device!r}: {type(exc).__name__}: {exc}')

    def _handle(self, header: Header, body: bytes) -> None:
        base = header.msg_type
        for prefix in ('GET_', 'STT_', 'STP_', 'RTS_'):  # the protocol's query/stream forms
            if base.startswith(prefix):
                base = base[len(prefix):]
        if base not in KNOWN_TYPES:
            raise Refused(f'unknown message type {header.msg_type!r} (device '
                          f'{header.device!r})')
        wanted = ((header.msg_type == 'IMAGE' and header.device == self._image_device)
                  or (header.msg_type == 'TRANSFORM' and self._probe_device
                      and header.device == self._probe_device))
        if not wanted:
            self.ignored += 1
            return
        check_crc(header, body)
        if header.msg_type == 'IMAGE':
            self._on_image(header, body)
        else:
            self._on_transform(header, body)

    def _fresh(self, key: str, stamp_ns: int, what: str) -> None:
        last = self._last_stamp_ns.get(key)
        if last is not None and stamp_ns <= last and self._stamp_source == 'header':
            raise Refused(f'{what}: stamp {stamp_ns * 1e-9:.6f} s not after the previous '
                          f'{last * 1e-9:.6f} s')
        self._last_stamp_ns[key] = stamp_ns

    def _on_image(self, header: Header, body: bytes) -> None:
        frame = decode_image(header, body)
        what = f'IMAGE {header.device!r}'
        h, w = frame.image.shape[:2]
        if (self._width and w != self._width) or (self._height and h != self._height):
            raise Refused(f'{what}: size mismatch: {w} x {h} px, expected '
                          f'{self._width or w} x {self._height or h}')
        if self._spacing_check != 'ignore':
            want = self.pixel_size_m * MM_PER_M
            off = max(abs(s / want - 1.0) for s in frame.spacing_mm)
            if off > self._spacing_tol:
                text = (f'{what}: pixel spacing {frame.spacing_mm[0]:.4g} x '
                        f'{frame.spacing_mm[1]:.4g} mm differs from pixel_size_m '
                        f'{want:.4g} mm by {100 * off:.1f} % (tolerance '
                        f'{100 * self._spacing_tol:g} %): set pixel_size_m of igtl_source '
                        'and the tracker to the probe calibration')
                if self._spacing_check == 'check':
                    raise Refused(text)
                if not self._spacing_warned:
                    self._spacing_warned = True
                    self.get_logger().warning(text + ' (spacing_check: warn, passed on)')
        mono = frame_to_mono8(frame.image, self._window)
        stamp_ns = self._stamp_ns(header)
        self._fresh('image', stamp_ns, what)
        if not self._probe_device:
            self._publish_pose(stamp_ns, np.eye(3), (self._fixed_x, 0.0, 0.0))
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        self._image_pub.publish(image_cdr(mono, sec, nsec, self._frame_id))
        self.frames += 1
        with self._lock:
            self._recent.append(time.monotonic())

    def _on_transform(self, header: Header, body: bytes) -> None:
        m = self._tissue_from_ref @ decode_transform(header, body)
        stamp_ns = self._stamp_ns(header)
        self._fresh('pose', stamp_ns, f'TRANSFORM {header.device!r}')
        self._publish_pose(stamp_ns, m[:3, :3], m[:3, 3] / MM_PER_M)

    def _publish_pose(self, stamp_ns: int, rotation: np.ndarray, xyz_m: object) -> None:
        msg = PoseStamped()
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = TISSUE_FRAME
        x, y, z = (float(v) for v in xyz_m)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
        q = rotation_to_quaternion(rotation)
        (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
         msg.pose.orientation.w) = q
        self._pose_pub.publish(msg)
        self.poses += 1

    def destroy_node(self) -> None:
        self._client.stop()
        super().destroy_node()


def main(args: Optional[list[str]] = None) -> None:
    run_node(IgtlSourceNode, args=args)


if __name__ == '__main__':
    main()
