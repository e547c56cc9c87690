"""
OpenIGTLink <-> numpy codecs of the needle_igtl nodes (ROS-free; the package's one conversions).

The protocol's message classes are pyigtl's (``ImageMessage``, ``TransformMessage``,
``PointMessage``, ``PolyDataMessage``); this module adds what a node needs around them:

- ``parse_header``: the 58-byte header with the timestamp kept exact (seconds and the 32-bit
  fraction, as integer nanoseconds; pyigtl's float seconds lose about 0.2 us at today's epoch);
- ``check_crc``: the CRC-64 of the body against the header's (pyigtl does not check it);
- ``decode_image``: an IMAGE body checked field by field (one 2D scalar frame, a known scalar
  type, the data size the header announces) before pyigtl unpacks it, and its pixel spacing;
- ``frame_to_mono8``: the documented conversion of uint8 / uint16 / int16 / float32 to mono8;
- ``decode_transform``: a TRANSFORM body, finite;
- ``pack``: a pyigtl message as bytes with an exact nanosecond timestamp;
- the sink's encoders (POINT, POLYDATA lines, TRANSFORM) in millimetres through the
  tissue -> RAS convention ``TissueToRas``.

Every decoder raises ``Refused`` with one line naming what was wrong; a node counts and logs it
and keeps running.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import struct
from typing import Optional, Sequence

import numpy as np
import pyigtl
from pyigtl.messages import _igtl_frac_to_nanosec, _igtl_nanosec_to_frac, CRC64

HEADER_SIZE = 58
_HEADER = struct.Struct('>H12s20sIIQQ')
_EXTENDED = struct.Struct('>HHII')
# IMAGE content header (protocol v2): version, components, scalar type, endian, coordinates,
# size i j k, matrix (t s n c, 12 floats), subvolume offset i j k, subvolume size i j k
_IMAGE = struct.Struct('>HBBBBHHH12f6H')
SCALAR_TYPES = {2: 'int8', 3: 'uint8', 4: 'int16', 5: 'uint16', 6: 'int32', 7: 'uint32',
                10: 'float32', 11: 'float64'}
ACCEPTED_SCALARS = ('uint8', 'uint16', 'int16', 'float32')
MM_PER_M = 1000.0


class Refused(ValueError):
    """A message refused, with the one-line reason (what was wrong)."""


@dataclass(frozen=True)
class Header:
    """An OpenIGTLink header; ``stamp_ns`` is the timestamp in integer nanoseconds."""

    version: int
    msg_type: str
    device: str
    stamp_ns: int
    body_size: int
    crc: int


def parse_header(data: bytes) -> Header:
    """The header of a message (58 bytes); Refused when they cannot be one."""
    if len(data) != HEADER_SIZE:
        raise Refused(f'header of {len(data)} bytes, expected {HEADER_SIZE}')
    version, typ, dev, sec, frac, size, crc = _HEADER.unpack(data)
    try:
        msg_type = typ.rstrip(b'\0').decode('ascii')
        device = dev.rstrip(b'\0').decode('utf-8')
    except UnicodeDecodeError:
        raise Refused(f'header type/device fields are not text ({typ!r}, {dev!r}): not an '
                      'OpenIGTLink stream') from None
    if version not in (1, 2, 3) or not msg_type.isprintable() or not msg_type:
        raise Refused(f'header version {version}, type {msg_type!r}: not an OpenIGTLink stream')
    return Header(version, msg_type, device, sec * 1_000_000_000 + _igtl_frac_to_nanosec(frac),
                  size, crc)


def check_crc(header: Header, body: bytes) -> None:
    """Refused when the body's CRC-64 is not the header's (a corrupt message)."""
    crc = CRC64(bytes(body))
    if crc != header.crc:
        raise Refused(f'{header.msg_type} {header.device!r}: CRC-64 {crc:#018x} of the '
                      f"{len(body)}-byte body is not the header's {header.crc:#018x} "
                      '(corrupt message)')


def _fields(header: Header) -> dict:
    return {'header_version': header.version, 'message_type': header.msg_type,
            'device_name': header.device, 'timestamp': header.stamp_ns * 1e-9,
            'body_size': header.body_size}


def content_of(header: Header, body: bytes) -> bytes:
    """The content part of a body (without a v2 extended header and metadata)."""
    if header.version < 2:
        return body
    if len(body) < _EXTENDED.size:
        raise Refused(f'{header.msg_type} {header.device!r}: body of {len(body)} bytes is '
                      'shorter than the extended header')
    ext, meta_head, meta_body, _ = _EXTENDED.unpack_from(body)
    end = len(body) - meta_head - meta_body
    if ext < _EXTENDED.size or end < ext:
        raise Refused(f'{header.msg_type} {header.device!r}: extended header sizes '
                      f'({ext}, {meta_head}, {meta_body}) do not fit the {len(body)}-byte body')
    return body[ext:end]


@dataclass(frozen=True)
class Frame:
    """
    One 2D frame of an IMAGE message.

    Attributes
    ----------
    image : (rows, columns) array of the message's scalar type (native byte order), or
        (rows, columns, components) for an RGB(A) uint8 frame.
    spacing_mm : (column, row) pixel spacing [mm], the norms of the IJK-to-world matrix columns
        of the two in-plane axes.
    scalar : the scalar type's name (``uint8``, ...).
    matrix : the 4x4 IJK-to-world matrix (mm) as pyigtl gives it (origin, not centre).
    stamp_ns, device : from the header.

    """

    image: np.ndarray
    spacing_mm: tuple[float, float]
    scalar: str
    matrix: np.ndarray
    stamp_ns: int
    device: str


def decode_image(header: Header, body: bytes) -> Frame:
    """
    An IMAGE body as one 2D frame, checked before pyigtl unpacks it.

    A frame is an image with exactly one axis of size 1: k (what PLUS and the OpenIGTLink
    library send: i = columns, j = rows) or i (what pyigtl sends for a 2D numpy array:
    j = columns, k = rows).  Refused: a 3D volume, a line, a scalar type other than uint8,
    uint16, int16, float32 (or uint8 with 3 or 4 components, converted to grey), data of another
    size than the header announces, a subvolume, a non-finite matrix.
    """
    what = f'IMAGE {header.device!r}'
    content = content_of(header, body)
    if len(content) < _IMAGE.size:
        raise Refused(f'{what}: content of {len(content)} bytes is shorter than the '
                      f'{_IMAGE.size}-byte image header')
    v = _IMAGE.unpack_from(content)
    comps, scalar_type, endian = v[1], v[2], v[3]
    size = v[5:8]
    sub_off, sub_size = v[20:23], v[23:26]
    scalar = SCALAR_TYPES.get(scalar_type)
    if scalar is None:
        raise Refused(f'{what}: unknown scalar type {scalar_type}')
    if endian not in (1, 2):
        raise Refused(f'{what}: unknown endianness {endian} (1 big, 2 little)')
    if comps == 1:
        if scalar not in ACCEPTED_SCALARS:
            raise Refused(f'{what}: scalar type {scalar} not supported (accepted: '
                          f'{", ".join(ACCEPTED_SCALARS)})')
    elif not (comps in (3, 4) and scalar == 'uint8'):
        raise Refused(f'{what}: {comps} components of {scalar}: only scalar frames, or uint8 '
                      'RGB/RGBA')
    if min(size) == 0:
        raise Refused(f'{what}: empty image (size {size[0]} x {size[1]} x {size[2]})')
    ones = [a for a in range(3) if size[a] == 1]
    if not ones:
        raise Refused(f'{what}: a 3D volume ({size[0]} x {size[1]} x {size[2]}): only 2D frames '
                      'are tracked')
    if len(ones) > 1:
        raise Refused(f'{what}: a 1D image ({size[0]} x {size[1]} x {size[2]}): only 2D frames')
    if tuple(sub_off) != (0, 0, 0) or tuple(sub_size) != tuple(size):
        raise Refused(f'{what}: a subvolume (offset {sub_off}, size {sub_size} of {size}): only '
                      'whole frames')
    itemsize = np.dtype(scalar).itemsize
    expected = size[0] * size[1] * size[2] * comps * itemsize
    got = len(content) - _IMAGE.size
    if got != expected:
        raise Refused(f'{what}: size mismatch: {size[0]} x {size[1]} x {size[2]} x {comps} '
                      f'{scalar} needs {expected} bytes of data, the message has {got}')
    if not all(math.isfinite(x) for x in v[8:20]):
        raise Refused(f'{what}: non-finite image matrix')
    msg = pyigtl.ImageMessage()
    try:
        msg.unpack(_fields(header), bytes(body))
    except Exception as exc:  # noqa: BLE001 - pyigtl raises what numpy or struct raise
        raise Refused(f'{what}: pyigtl could not unpack it ({type(exc).__name__}: {exc})') \
            from None
    data = np.asarray(msg.image)  # (k, j, i[, c])
    matrix = np.asarray(msg.ijk_to_world_matrix, dtype=float)
    if size[2] == 1:  # k = 1: rows j, columns i
        img = data[0]
        axes = (0, 1)
    else:  # i = 1: rows k, columns j
        img = data[:, :, 0]
        axes = (1, 2)
    spacing = (float(np.linalg.norm(matrix[:3, axes[0]])),
               float(np.linalg.norm(matrix[:3, axes[1]])))
    img = img.astype(img.dtype.newbyteorder('='), copy=False)
    return Frame(np.ascontiguousarray(img), spacing, scalar, matrix, header.stamp_ns,
                 header.device)


def frame_to_mono8(image: np.ndarray, window: Optional[tuple[float, float]] = None
                   ) -> np.ndarray:
    """
    A frame as mono8, the documented conversion.

    - uint8: as is (the same bytes); RGB(A) uint8: grey = 0.299 R + 0.587 G + 0.114 B (OpenCV);
    - uint16, int16, float32 with a window (lo < hi): ``round(255 (clip(v, lo, hi) - lo) /
      (hi - lo))``, the same mapping for every frame (set it to the scanner's range, e.g.
      0..4095 for 12-bit data);
    - without a window: the frame's own range min..max mapped to 0..255 the same way (a
      constant frame gives 0).  Its brightness then follows each frame's extremes: give a
      window for a live scanner.

    NaN pixels become 0.
    """
    if image.dtype == np.uint8:
        if image.ndim == 2:
            return image
        import cv2

        code = cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(image), code)
    f = image.astype(np.float32, copy=False)
    if window is not None and window[1] > window[0]:
        lo, hi = float(window[0]), float(window[1])
    else:
        finite = f[np.isfinite(f)] if image.dtype == np.float32 else f
        if finite.size == 0:
            return np.zeros(image.shape, np.uint8)
        lo, hi = float(finite.min()), float(finite.max())
        if hi <= lo:
            return np.zeros(image.shape, np.uint8)
    out = (np.clip(f, lo, hi) - lo) * np.float32(255.0 / (hi - lo)) + np.float32(0.5)
    out = np.nan_to_num(out, nan=0.0)
    return out.astype(np.uint8)


def decode_transform(header: Header, body: bytes) -> np.ndarray:
    """A TRANSFORM body as a 4x4 matrix (translation in mm); Refused unless 48 finite bytes."""
    what = f'TRANSFORM {header.device!r}'
    content = content_of(header, body)
    if len(content) != 48:
        raise Refused(f'{what}: size mismatch: content of {len(content)} bytes, a transform has '
                      '48')
    msg = pyigtl.TransformMessage()
    msg.unpack(_fields(header), bytes(body))
    m = np.asarray(msg.matrix, dtype=float)
    if not np.all(np.isfinite(m)):
        raise Refused(f'{what}: non-finite matrix values')
    return m


def pack(message: pyigtl.MessageBase, stamp_ns: int) -> bytes:
    """``message`` packed by pyigtl, its header timestamp set to ``stamp_ns`` exactly."""
    data = bytearray(message.pack())
    sec, ns = divmod(int(stamp_ns), 1_000_000_000)
    struct.pack_into('>II', data, 34, sec, _igtl_nanosec_to_frac(ns))  # the CRC is the body's
    return bytes(data)


# -- the sink's side: tissue frame (m) -> Slicer RAS (mm) --------------------------------------
def matrix_from_list(values: Sequence[float], name: str) -> np.ndarray:
    """A 4x4 matrix from 16 row-major values (a parameter); ValueError naming ``name``."""
    m = np.asarray(list(values), dtype=float)
    if m.size != 16 or not np.all(np.isfinite(m)):
        raise ValueError(f'{name}: expected 16 finite row-major values of a 4x4 matrix, got '
                         f'{list(values)}')
    m = m.reshape(4, 4)
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f'{name}: the last row must be 0 0 0 1, got {m[3].tolist()}')
    return m


@dataclass(frozen=True)
class TissueToRas:
    """
    The tissue frame (m) -> 3D Slicer's RAS (mm): ``p_ras = R (1000 p_tissue) + t``.

    ``matrix`` is 4x4 with R (3x3, a rotation) and t (mm).  The default, the identity, puts
    tissue x (depth along the insertion) on R, y (in-plane deflection) on A and z (out of the
    steering plane, the image rows) on S, with the entry point at the RAS origin.
    """

    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))

    def points(self, xyz_m: np.ndarray) -> np.ndarray:
        """(N, 3) tissue points [m] -> (N, 3) RAS [mm]."""
        p = np.asarray(xyz_m, dtype=float).reshape(-1, 3) * MM_PER_M
        return p @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def pose(self, rotation: np.ndarray, translation_m: Sequence[float]) -> np.ndarray:
        """A pose in tissue (3x3 rotation, translation m) -> a 4x4 RAS transform (mm)."""
        out = np.eye(4)
        out[:3, :3] = self.matrix[:3, :3] @ np.asarray(rotation, dtype=float)
        out[:3, 3] = self.points(np.asarray(translation_m, dtype=float))[0]
        return out


def point_message(device: str, xyz_mm: np.ndarray, stamp_ns: int, names: Sequence[str] = (),
                  rgba: Sequence[int] = (255, 255, 0, 255), diameter_mm: float = 0.0,
                  group: str = 'needle_steering') -> bytes:
    """A POINT message of (N, 3) points [mm]."""
    pts = np.asarray(xyz_mm, dtype=np.float32).reshape(-1, 3)
    n = pts.shape[0]
    msg = pyigtl.PointMessage(positions=pts, names=list(names) if names else [device] * n,
                              rgba_colors=[list(rgba)] * n,
                              diameters=[float(diameter_mm)] * n if diameter_mm else None,
                              groups=group, device_name=device)
    return pack(msg, stamp_ns)


def polyline_message(device: str, xyz_mm: np.ndarray, stamp_ns: int) -> bytes:
    """A POLYDATA message holding one line through (N, 3) points [mm] (N >= 2)."""
    pts = np.asarray(xyz_mm, dtype=np.float32).reshape(-1, 3)
    lines = np.concatenate(([pts.shape[0]], np.arange(pts.shape[0]))).astype(np.uint32)
    return pack(pyigtl.PolyDataMessage(points=pts, lines=lines, device_name=device), stamp_ns)


def transform_message(device: str, matrix_mm: np.ndarray, stamp_ns: int) -> bytes:
    """A TRANSFORM message of a 4x4 matrix (translation in mm)."""
    return pack(pyigtl.TransformMessage(np.asarray(matrix_mm, dtype=np.float32),
                                        device_name=device), stamp_ns)


def image_message(device: str, image: np.ndarray, stamp_ns: int, spacing_mm: float,
                  origin_px: tuple[float, float] = (0.0, 0.0), plane_x_mm: float = 0.0) -> bytes:
    """
    An IMAGE message of a 2D frame as PLUS sends it (k = 1: columns i, rows j).

    Placed in the transverse plane of the tissue frame (mm): column i along y, row j along z,
    the pixel ``origin_px`` at y = z = 0, the plane at x = ``plane_x_mm``.
    """
    s = float(spacing_mm)
    m = np.array([[0.0, 0.0, s, plane_x_mm],
                  [s, 0.0, 0.0, -origin_px[0] * s],
                  [0.0, s, 0.0, -origin_px[1] * s],
                  [0.0, 0.0, 0.0, 1.0]])
    msg = pyigtl.ImageMessage(np.ascontiguousarray(image)[np.newaxis], ijk_to_world_matrix=m,
                              device_name=device)
    return pack(msg, stamp_ns)


def rotation_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation nearest to the 3x3 ``r`` (orthonormalised by SVD)."""
    u, _, vt = np.linalg.svd(np.asarray(r, dtype=float))
    q = u @ vt
    if np.linalg.det(q) < 0:
        u[:, -1] *= -1
        q = u @ vt
    w = math.sqrt(max(0.0, 1.0 + q[0, 0] + q[1, 1] + q[2, 2])) / 2.0
    x = math.sqrt(max(0.0, 1.0 + q[0, 0] - q[1, 1] - q[2, 2])) / 2.0
    y = math.sqrt(max(0.0, 1.0 - q[0, 0] + q[1, 1] - q[2, 2])) / 2.0
    z = math.sqrt(max(0.0, 1.0 - q[0, 0] - q[1, 1] + q[2, 2])) / 2.0
    x = math.copysign(x, q[2, 1] - q[1, 2])
    y = math.copysign(y, q[0, 2] - q[2, 0])
    z = math.copysign(z, q[1, 0] - q[0, 1])
    return x, y, z, w


def rotation_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
