"""
Message <-> numpy conversions of the needle_sim nodes (the only place touching msgs).

Every ``*_from_msg`` raises ``ValueError`` naming what is wrong with a malformed message.
"""

from array import array
import math
from typing import Optional, Sequence

from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray
import numpy as np
from sensor_msgs.msg import Image

from needle_common.conversions import pose_array_cdr, pose_array_xy_from_cdr


def shape_to_msg(shape: np.ndarray, stamp: object, frame_id: str = 'tissue') -> PoseArray:
    """Needle shape (N, 2) columns (x depth, y) in m -> PoseArray (orientation identity)."""
    msg = PoseArray()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    poses = []
    for x, y in np.asarray(shape, dtype=float)[:, :2]:
        pose = Pose()
        pose.position.x = float(x)
        pose.position.y = float(y)
        poses.append(pose)
    msg.poses = poses
    return msg


def shape_cdr(shape: np.ndarray, stamp: object, frame_id: str = 'tissue') -> bytes:
    """``shape_to_msg`` as serialized bytes, built with numpy (publish them as they are)."""
    return pose_array_cdr(np.asarray(shape, dtype=float)[:, :2], stamp.sec, stamp.nanosec,
                          frame_id)


def shape_from_cdr(data: bytes) -> np.ndarray:
    """``shape_from_msg`` of a serialized PoseArray (no Python object per pose)."""
    return _checked_shape(pose_array_xy_from_cdr(data)[3])


def shape_from_msg(msg: PoseArray) -> np.ndarray:
    """PoseArray -> (N, 2) (x, y) in m; ValueError if empty, non-finite or x not ascending."""
    return _checked_shape(np.array([[p.position.x, p.position.y] for p in msg.poses],
                                   dtype=float).reshape(-1, 2))


def _checked_shape(arr: np.ndarray) -> np.ndarray:
    if len(arr) == 0:
        raise ValueError('needle shape has no poses')
    if not np.all(np.isfinite(arr)):
        raise ValueError('needle shape contains NaN/inf')
    if len(arr) > 1 and np.any(np.diff(arr[:, 0]) < 0.0):
        raise ValueError('needle shape x (depth) is not ascending')
    return arr


def point_msg(xyz: Sequence[float], stamp: object, frame_id: str) -> PointStamped:
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.point = Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))
    return msg


def image_to_msg(image: np.ndarray, stamp: object, frame_id: str = 'us_probe') -> Image:
    """uint8 (H, W) -> sensor_msgs/Image mono8 (data filled from array('B'), fast)."""
    if image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError(f'image must be uint8 (H, W), got {image.dtype} {image.shape}')
    msg = Image()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(image.shape[0]), int(image.shape[1])
    msg.encoding = 'mono8'
    msg.is_bigendian = 0
    msg.step = msg.width
    msg.data = array('B', np.ascontiguousarray(image).tobytes())
    return msg


def image_from_msg(msg: Image) -> np.ndarray:
    """sensor_msgs/Image mono8 -> uint8 (H, W) view (zero-copy); ValueError if malformed."""
    if msg.encoding != 'mono8':
        raise ValueError(f'encoding {msg.encoding!r}, expected mono8')
    if msg.step < msg.width or len(msg.data) < msg.step * msg.height:
        raise ValueError(f'data length {len(msg.data)} too short for {msg.height} x {msg.step}')
    buf = np.frombuffer(msg.data, dtype=np.uint8, count=msg.step * msg.height)
    return buf.reshape(msg.height, msg.step)[:, :msg.width]


def truth_px(truth: Optional[tuple[float, float]]) -> tuple[float, float, float]:
    """US truth (u, v) or None -> point (u, v, 0), NaN when no needle is in the frame."""
    if truth is None:
        return (math.nan, math.nan, 0.0)
    return (float(truth[0]), float(truth[1]), 0.0)
