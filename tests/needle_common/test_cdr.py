"""Tier A: the numpy PoseArray codec is rclpy's serialization of the same message."""

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseArray
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from needle_common.conversions import pose_array_cdr, pose_array_xy_from_cdr
from needle_sim.conversions import shape_cdr, shape_from_cdr, shape_from_msg, shape_to_msg

pytestmark = pytest.mark.core


@pytest.mark.parametrize('n, frame_id', [(0, 'tissue'), (1, 't'), (3, 'abc'), (7, 'ab'),
                                         (5, ''), (140, 'tissue')])
def test_pose_array_cdr_round_trips_through_rclpy(n: int, frame_id: str) -> None:
    xy = np.random.default_rng(n).normal(size=(n, 2))
    msg = shape_to_msg(xy, Time(sec=12, nanosec=345), frame_id)
    # ours -> rclpy: the same message (padding bytes aside, rclpy leaves them uninitialised)
    assert deserialize_message(pose_array_cdr(xy, 12, 345, frame_id), PoseArray) == msg
    # rclpy -> ours
    sec, nanosec, fid, back = pose_array_xy_from_cdr(serialize_message(msg))
    assert (sec, nanosec, fid) == (12, 345, frame_id)
    assert np.array_equal(back, xy.reshape(-1, 2))


def test_shape_codec_validates_as_the_message_path() -> None:
    stamp = Time(sec=1, nanosec=2)
    good = np.array([[0.0, 0.0], [0.001, 1e-5], [0.002, 3e-5]])
    assert np.array_equal(shape_from_cdr(shape_cdr(good, stamp)), good)
    for bad, why in ((np.zeros((0, 2)), 'no poses'), (good[::-1], 'not ascending'),
                     (np.array([[0.0, np.nan]]), 'NaN')):
        with pytest.raises(ValueError, match=why):
            shape_from_cdr(shape_cdr(bad, stamp))
        with pytest.raises(ValueError, match=why):
            shape_from_msg(shape_to_msg(bad, stamp))


@pytest.mark.parametrize('data', [b'', b'\x00\x01\x00\x00' + b'\x00' * 8,
                                  b'\x00\x00\x00\x00' + b'\x00' * 20])
def test_truncated_or_big_endian_pose_array_is_refused(data: bytes) -> None:
    with pytest.raises(ValueError, match='PoseArray'):
        pose_array_xy_from_cdr(data)


def test_a_count_beyond_the_bytes_is_refused() -> None:
    data = bytearray(pose_array_cdr(np.zeros((3, 2)), 0, 0, 'tissue'))
    with pytest.raises(ValueError, match='do not fit'):
        pose_array_xy_from_cdr(bytes(data[:-8]))


@pytest.mark.parametrize('h, w, frame_id', [(480, 640, 'us_probe'), (3, 5, ''), (1, 1, 'abc'),
                                            (2, 7, 'ab')])
def test_image_cdr_round_trips_through_rclpy(h: int, w: int, frame_id: str) -> None:
    from sensor_msgs.msg import Image

    from needle_common.conversions import image_cdr, image_view_from_cdr
    from needle_sim.conversions import image_to_msg

    img = np.random.default_rng(h * w).integers(0, 256, (h, w), dtype=np.uint8)
    msg = image_to_msg(img, Time(sec=5, nanosec=7), frame_id)
    assert deserialize_message(image_cdr(img, 5, 7, frame_id), Image) == msg
    v = image_view_from_cdr(serialize_message(msg))
    assert (v.sec, v.nanosec, v.frame_id, v.height, v.width, v.encoding, v.is_bigendian,
            v.step) == (5, 7, frame_id, h, w, 'mono8', 0, w)
    assert bytes(v.data) == img.tobytes()


def test_a_colour_image_is_parsed_and_a_truncated_one_refused() -> None:
    from sensor_msgs.msg import Image

    from needle_common.conversions import image_view_from_cdr
    from needle_tracking.conversions import cdr_to_mono8

    msg = Image(height=2, width=3, encoding='rgb8', step=9, data=bytes(range(18)))
    data = serialize_message(msg)
    view, mono = cdr_to_mono8(data)
    assert view.encoding == 'rgb8' and mono.shape == (2, 3) and mono.dtype == np.uint8
    for cut in (1, 10, len(data) // 2):
        with pytest.raises(ValueError, match='Image'):
            image_view_from_cdr(data[:-cut])
    bad = serialize_message(Image(height=2, width=3, encoding='mono8', step=3, data=bytes(5)))
    with pytest.raises(ValueError, match='data'):
        cdr_to_mono8(bad)
