"""
Message <-> numpy conversion for the needle_tracking nodes (the cv_bridge role).

The cutting path goes out through the shared ``needle_common.conversions.path_to_pose_array``.
"""

import array

from geometry_msgs.msg import Point, PointStamped
import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from needle_common.conversions import image_view_from_cdr, ImageView
from needle_tracking.frames import decode_image


def image_to_mono8(msg: Image) -> np.ndarray:
    """
    Validate a sensor_msgs/Image and return it as mono8.

    Returns
    -------
    ndarray, uint8, shape (height, width)

    Raises
    ------
    ValueError
        Naming the bad field (see ``frames.decode_image``).

    """
    return decode_image(msg.width, msg.height, msg.step, msg.encoding, msg.data,
                        msg.is_bigendian)


def cdr_to_mono8(data: bytes) -> tuple[ImageView, np.ndarray]:
    """
    A serialized sensor_msgs/Image, validated, and its pixels as mono8 (see image_to_mono8).

    The nodes subscribe to the images raw: parsing the bytes here (numpy, no copy for mono8)
    costs a few microseconds, where rclpy's conversion to a Python Image costs about 0.1-0.2 ms
    per frame and publishing one back as much again.
    """
    view = image_view_from_cdr(data)
    return view, decode_image(view.width, view.height, view.step, view.encoding, view.data,
                              view.is_bigendian)


def mono8_to_image(img: np.ndarray, header: Header) -> Image:
    """Build a mono8 sensor_msgs/Image from a uint8 (H, W) array and a header."""
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f'image must be uint8 (H, W), got {img.dtype} {img.shape}')
    img = np.ascontiguousarray(img)
    msg = Image(header=header, height=int(img.shape[0]), width=int(img.shape[1]),
                encoding='mono8', is_bigendian=0, step=int(img.shape[1]))
    msg.data = array.array('B', img.tobytes())
    return msg


def tip_to_point(x_m: float, y_m: float, z_m: float, header: Header) -> PointStamped:
    """Tip in the ``tissue`` frame as geometry_msgs/PointStamped."""
    return PointStamped(header=header, point=Point(x=float(x_m), y=float(y_m), z=float(z_m)))
