"""
Message <-> numpy conversions of the topic contract: the one copy every package uses.

Every ``*_from_msg`` style parser raises ``ValueError`` naming what is wrong with a malformed
message, so a node can reject it with that reason and keep running.
"""

import math
import struct
from typing import NamedTuple, Optional, Sequence

from geometry_msgs.msg import Pose, PoseArray
import numpy as np
from sensor_msgs.msg import JointState

from needle_common.contract import JOINTS


def path_to_pose_array(depth_m: Sequence[float], y_m: Sequence[float], frame_id: str,
                       stamp: object) -> PoseArray:
    """Sampled path (x = depth, y = deflection) as a PoseArray with identity orientations."""
    msg = PoseArray()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    for x, y in zip(depth_m, y_m):
        pose = Pose()
        pose.position.x = float(x)
        pose.position.y = float(y)
        pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def pose_array_to_path(msg: PoseArray) -> tuple[np.ndarray, np.ndarray]:
    """
    PoseArray -> (depths, deflections), validated.

    Raises
    ------
    ValueError : fewer than 2 poses, NaN/inf values, or depths not strictly increasing.
    """
    xs = np.array([p.position.x for p in msg.poses], dtype=float)
    ys = np.array([p.position.y for p in msg.poses], dtype=float)
    if xs.size < 2:
        raise ValueError(f'cutting path has {xs.size} poses, need at least 2')
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise ValueError('cutting path contains NaN or infinite coordinates')
    if np.any(np.diff(xs) <= 0):
        raise ValueError('cutting path depths (position.x) are not strictly increasing')
    return xs, ys


def joint_positions(msg: JointState, required: Sequence[str] = JOINTS
                    ) -> dict[str, tuple[float, float]]:
    """
    JointState -> {name: (position, velocity)} of the ``required`` joints, validated.

    The one robot/joint_states parser of every consumer: each asks for the joints it uses
    (default: all contract joints); a non-finite value of any contract joint in the message
    rejects the whole sample.  Velocities may be absent (then 0.0).

    Raises
    ------
    ValueError : a required joint missing, array lengths inconsistent, NaN/inf values.
    """
    names = list(msg.name)
    if len(msg.position) != len(names):
        raise ValueError(f'joint_states has {len(names)} names but {len(msg.position)} '
                         'positions')
    if len(msg.velocity) not in (0, len(names)):
        raise ValueError(f'joint_states has {len(names)} names but {len(msg.velocity)} '
                         'velocities')
    for j in required:
        if j not in names:
            raise ValueError(f'joint_states lacks joint {j!r} (has {names})')
    out = {}
    for i, j in enumerate(names):
        if j not in JOINTS:
            continue
        pos = float(msg.position[i])
        vel = float(msg.velocity[i]) if len(msg.velocity) else 0.0
        # any non-finite contract joint makes the whole sample corrupt, used or not
        if not (math.isfinite(pos) and math.isfinite(vel)):
            raise ValueError(f'joint_states {j} has a non-finite value ({pos}, {vel})')
        if j in required:
            out[j] = (pos, vel)
    return out


def plan_from_array(data: Sequence[float]) -> list[float]:
    """mpc/command payload -> sorted flip depths, validated (finite, non-negative)."""
    plan = [float(v) for v in data]
    for v in plan:
        if not math.isfinite(v) or v < 0:
            raise ValueError(f'mpc/command has an invalid rotation depth {v!r}')
    return sorted(plan)


def flips_from_array(data: Sequence[float]) -> list[float]:
    """robot/flips payload -> the executed flip depths [m], validated (finite, >= 0, ascending)."""
    depths = [float(v) for v in data]
    if not all(math.isfinite(d) and d >= 0.0 for d in depths) or depths != sorted(depths):
        raise ValueError(f'flips {depths[:5]} m: not finite, ascending depths >= 0')
    return depths


def finite_point(x: float, y: float, z: float) -> Optional[str]:
    """Return None when all finite, else a reason string."""
    if not all(math.isfinite(v) for v in (x, y, z)):
        return f'point has non-finite coordinates ({x}, {y}, {z})'
    return None


def stamp_to_ns(stamp: object) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> object:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def all_finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for v in values)


# -- PoseArray of positions as CDR bytes (the needle shape, 30 messages/s of ~140 poses) -------
# rclpy builds or parses a PoseArray one Python object per pose (Pose, Point, Quaternion): for
# 140 poses about 0.4 ms to serialize and 1.2 ms to deserialize.  These two functions write and
# read the same bytes with numpy (XCDR1 little endian, as rmw_fastrtps and rclpy's
# serialize_message do; tested byte for byte against serialize_message).
_CDR_LE = b'\x00\x01\x00\x00'


# Offsets below count from the start of the buffer; CDR aligns from the data start (byte 4).
def _cdr_string(s: str, offset: int) -> bytes:
    """A CDR string (uint32 length with the NUL, the bytes, the NUL) at data ``offset``."""
    pad = b'\x00' * (-offset % 4)
    raw = s.encode() + b'\x00'
    return pad + struct.pack('<I', len(raw)) + raw


def _cdr_stamp(buf: memoryview, what: str, min_len: int) -> tuple[int, int]:
    """The header stamp (sec, nanosec) of a little-endian CDR message ``what``."""
    if len(buf) < min_len or bytes(buf[:4]) != _CDR_LE:
        raise ValueError(f'{what}: not little-endian CDR or too short ({len(buf)} bytes)')
    return struct.unpack_from('<iI', buf, 4)


def _cdr_u32(buf: memoryview, off: int, what: str) -> int:
    if off + 4 > len(buf):
        raise ValueError(f'{what}: truncated at byte {off} of {len(buf)}')
    return struct.unpack_from('<I', buf, off)[0]


def _cdr_read_string(buf: memoryview, off: int, what: str) -> tuple[str, int]:
    """(the string at ``off``, aligned, and the offset after it)."""
    off += -(off - 4) % 4
    size = _cdr_u32(buf, off, what)
    if size < 1 or off + 4 + size > len(buf):
        raise ValueError(f'{what}: a string of {size} bytes runs past byte {len(buf)}')
    return bytes(buf[off + 4:off + 3 + size]).decode(errors='replace'), off + 4 + size


def pose_array_cdr(xy: np.ndarray, sec: int, nanosec: int, frame_id: str) -> bytes:
    """Serialized geometry_msgs/PoseArray: positions (x, y, 0), identity orientations."""
    pts = np.asarray(xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f'pose_array_cdr: xy must have shape (N, 2), got {pts.shape}')
    head = struct.pack('<iI', int(sec), int(nanosec))
    head += _cdr_string(frame_id, len(head))
    head += b'\x00' * (-len(head) % 4) + struct.pack('<I', pts.shape[0])
    head += b'\x00' * (-len(head) % 8)  # doubles align to 8
    poses = np.zeros((pts.shape[0], 7), dtype='<f8')
    poses[:, :2] = pts[:, :2]
    poses[:, 6] = 1.0  # w
    return _CDR_LE + head + poses.tobytes()


def pose_array_xy_from_cdr(data: bytes) -> tuple[int, int, str, np.ndarray]:
    """(sec, nanosec, frame_id, positions (N, 2)) of a serialized PoseArray; ValueError if bad."""
    buf = memoryview(data)
    sec, nanosec = _cdr_stamp(buf, 'PoseArray', 16)
    frame_id, off = _cdr_read_string(buf, 12, 'PoseArray')
    off += -(off - 4) % 4
    count = _cdr_u32(buf, off, 'PoseArray')
    off += 4
    off += -(off - 4) % 8
    if off + 56 * count != len(buf):
        raise ValueError(f'PoseArray: {count} poses do not fit {len(buf) - off} bytes')
    poses = np.frombuffer(buf, dtype='<f8', count=7 * count, offset=off).reshape(count, 7)
    return sec, nanosec, frame_id, poses[:, :2].copy()


# -- sensor_msgs/Image as CDR bytes (30 frames/s of 300 KB through two hops) -----------------
class ImageView(NamedTuple):
    """The fields of a serialized sensor_msgs/Image; ``data`` is a zero-copy memoryview."""

    sec: int
    nanosec: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: memoryview


def image_cdr(image: np.ndarray, sec: int, nanosec: int, frame_id: str,
              encoding: str = 'mono8') -> bytes:
    """Serialized sensor_msgs/Image of a uint8 (H, W) array (step = W, little endian)."""
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f'image_cdr: need uint8 (H, W), got {img.dtype} {img.shape}')
    h, w = img.shape
    head = struct.pack('<iI', int(sec), int(nanosec))
    head += _cdr_string(frame_id, len(head))
    head += b'\x00' * (-len(head) % 4) + struct.pack('<II', h, w)
    head += _cdr_string(encoding, len(head))
    head += b'\x00'  # is_bigendian
    head += b'\x00' * (-len(head) % 4) + struct.pack('<II', w, h * w)
    return b''.join((_CDR_LE, head, memoryview(img).cast('B')))  # one copy of the pixels


def image_view_from_cdr(data: bytes) -> ImageView:
    """Parse a serialized sensor_msgs/Image (no copy of the pixels); ValueError if malformed."""
    buf = memoryview(data)
    n = len(buf)
    sec, nanosec = _cdr_stamp(buf, 'Image', 12)
    frame_id, off = _cdr_read_string(buf, 12, 'Image')
    off += -(off - 4) % 4
    height, width = _cdr_u32(buf, off, 'Image'), _cdr_u32(buf, off + 4, 'Image')
    encoding, off = _cdr_read_string(buf, off + 8, 'Image')
    if off + 1 > n:
        raise ValueError(f'Image: truncated at byte {off} of {n}')
    is_bigendian = buf[off]
    off += 1
    off += -(off - 4) % 4
    step, size = _cdr_u32(buf, off, 'Image'), _cdr_u32(buf, off + 4, 'Image')
    off += 8
    if off + size != n:
        raise ValueError(f'Image: data of {size} bytes does not fit the {n - off} left')
    return ImageView(sec, nanosec, frame_id, height, width, encoding, is_bigendian, step,
                     buf[off:])
