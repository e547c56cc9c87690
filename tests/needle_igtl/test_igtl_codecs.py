"""
Tier A: needle_igtl's ROS-free codecs, the video reader's errors and the serve verb's.

Exact nanosecond stamps through a pyigtl-packed header; the documented mono8 conversion of
uint16 / int16 / float32 frames; the tissue -> RAS convention; a missing video file or device
and a missing bag each end with one line.
"""

import subprocess
import sys

from needle_igtl.conversions import (
    decode_image,
    frame_to_mono8,
    image_message,
    pack,
    parse_header,
    rotation_to_quaternion,
    rotation_x,
    TissueToRas,
)
from needle_igtl.video import VideoConfig, VideoSource
import numpy as np
import pyigtl
import pytest

pytestmark = pytest.mark.core


@pytest.mark.parametrize('stamp_ns', [0, 1, 999_999_999, 1_700_000_000_123_456_789,
                                      1_798_098_549_383_886_814])
def test_header_stamps_are_exact_to_the_nanosecond(stamp_ns: int) -> None:
    data = pack(pyigtl.StringMessage('x', device_name='Dev'), stamp_ns)
    header = parse_header(data[:58])
    assert (header.stamp_ns, header.msg_type, header.device) == (stamp_ns, 'STRING', 'Dev')


def test_a_frame_as_plus_sends_it_keeps_pixels_spacing_and_stamp() -> None:
    img = (np.arange(48 * 64) % 256).astype(np.uint8).reshape(48, 64)
    data = image_message('Image_Reference', img, 12_345, 0.063, (32.0, 24.0), 7.0)
    frame = decode_image(parse_header(data[:58]), data[58:])
    assert np.array_equal(frame.image, img) and frame.scalar == 'uint8'
    assert frame.spacing_mm == pytest.approx((0.063, 0.063), rel=1e-6)
    assert frame.stamp_ns == 12_345
    # pixel (32, 24) sits on the insertion axis at the plane's depth (tissue mm)
    assert frame.matrix @ np.array([32.0, 24.0, 0.0, 1.0]) == pytest.approx([7.0, 0, 0, 1],
                                                                            abs=1e-5)


def test_the_mono8_conversion_is_the_documented_one() -> None:
    u8 = np.array([[0, 7, 255]], np.uint8)
    assert frame_to_mono8(u8) is u8  # uint8: as is
    u16 = np.array([[0, 1000, 2047.5, 4095, 60000]], np.float32).astype(np.uint16)
    assert frame_to_mono8(u16, (0.0, 4095.0)).tolist() == [[0, 62, 127, 255, 255]]
    s16 = np.array([[-100, 0, 100]], np.int16)  # no window: the frame's own range
    assert frame_to_mono8(s16, (0.0, 0.0)).tolist() == [[0, 128, 255]]
    f32 = np.array([[0.0, 0.5, np.nan, 1.0]], np.float32)
    assert frame_to_mono8(f32).tolist() == [[0, 128, 0, 255]]
    assert frame_to_mono8(np.full((2, 2), 9, np.uint16)).tolist() == [[0, 0], [0, 0]]
    rgb = np.zeros((1, 2, 3), np.uint8)
    rgb[0, 1] = (255, 255, 255)
    assert frame_to_mono8(rgb).tolist() == [[0, 255]]


def test_tissue_to_ras_scales_to_mm_rotates_and_translates() -> None:
    m = np.eye(4)
    m[:3, :3] = rotation_x(np.pi / 2)
    m[:3, 3] = (1.0, 2.0, 3.0)
    ras = TissueToRas(m)
    assert ras.points([0.01, 0.002, 0.0])[0] == pytest.approx([11.0, 2.0, 5.0])
    pose = ras.pose(np.eye(3), (0.01, 0.0, 0.0))
    assert pose[:3, 3] == pytest.approx([11.0, 2.0, 3.0])
    assert rotation_to_quaternion(rotation_x(np.pi)) == pytest.approx((1.0, 0.0, 0.0, 0.0),
                                                                      abs=1e-12)


def test_a_missing_video_file_or_device_is_one_clear_error(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"video file '.*nope.avi' does not exist"):
        VideoSource(VideoConfig(path=str(tmp_path / 'nope.avi')))
    with pytest.raises(ValueError, match=r'cannot open capture device 97 \(/dev/video97\)'):
        VideoSource(VideoConfig(device=97))
    with pytest.raises(ValueError, match='give a video file'):
        VideoConfig()
    with pytest.raises(ValueError, match='crop'):
        VideoConfig(path='x.avi', crop=(0, 0, 10, 0))
    out = subprocess.run([sys.executable, '-m', 'needle_igtl.video_source_node', '--ros-args',
                          '-p', f'path:={tmp_path / "nope.avi"}'],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1].endswith("nope.avi' does not exist"), out.stderr


def test_serving_a_path_that_is_no_bag_is_one_line(tmp_path) -> None:
    out = subprocess.run([sys.executable, '-m', 'needle_igtl.serve', str(tmp_path / 'none'),
                          '--port', '0'], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip() == f'needle_igtl_serve: {tmp_path / "none"}: no such bag'
