"""Tier A: frame decoding/validation, file sources, geometry and the cutting-path spline."""

import math
import os

import cv2
import numpy as np
import pytest

from needle_tracking.cutting_path import CuttingPath, CuttingPathConfig
from needle_tracking.frames import decode_image, FileSource, FileSourceConfig
from needle_tracking.geometry import ImageGeometry, ProbeHistory

pytestmark = pytest.mark.core

GRAY = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20


def test_mono8_is_zero_copy_view_with_padding_removed() -> None:
    padded = np.zeros((3, 6), np.uint8)
    padded[:, :4] = GRAY
    out = decode_image(4, 3, 6, 'mono8', padded.tobytes())
    assert out.shape == (3, 4) and out.dtype == np.uint8
    assert np.array_equal(out, GRAY)


@pytest.mark.parametrize('big', [0, 1])
def test_mono16_takes_the_high_byte(big: int) -> None:
    px = GRAY.astype(np.uint16) * 256 + 77
    raw = px.astype('>u2' if big else '<u2').tobytes()
    assert np.array_equal(decode_image(4, 3, 8, 'mono16', raw, big), GRAY)


@pytest.mark.parametrize('enc, order', [('rgb8', [0, 1, 2]), ('bgr8', [2, 1, 0]),
                                        ('rgba8', [0, 1, 2, 3]), ('bgra8', [2, 1, 0, 3])])
def test_colour_encodings_give_luma(enc: str, order: list[int]) -> None:
    rgb = np.zeros((3, 4, 4), np.uint8)
    rgb[..., 0] = 200  # red
    rgb[..., 1] = 100
    rgb[..., 2] = 50
    rgb[..., 3] = 255
    ch = len(order)
    buf = rgb[..., order[:ch]] if ch == 3 else rgb[..., order]
    out = decode_image(4, 3, 4 * ch, enc, buf.tobytes())
    want = 0.299 * 200 + 0.587 * 100 + 0.114 * 50
    assert np.all(np.abs(out.astype(float) - want) <= 1.0)


@pytest.mark.parametrize('args, match', [
    ((4, 3, 4, 'yuv422', bytes(12)), 'encoding'),
    ((0, 3, 4, 'mono8', bytes(12)), 'width'),
    ((4, 99999, 4, 'mono8', bytes(12)), 'height'),
    ((4, 3, 3, 'mono8', bytes(12)), 'step'),
    ((4, 3, 4, 'mono8', bytes(11)), 'data length'),
    ((4, 3, 8, 'rgb8', bytes(36)), 'step'),
])
def test_malformed_buffers_name_the_bad_field(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        decode_image(*args)


def test_folder_source_reads_in_order_and_converts(tmp_path: object) -> None:
    for k in range(3):
        img = np.full((20, 30, 3), 40 * (k + 1), np.uint8)
        cv2.imwrite(os.path.join(str(tmp_path), f'frame_{k:03d}.png'), img)
    src = FileSource(FileSourceConfig(path=str(tmp_path)))
    got = [src.read() for _ in range(4)]
    assert [int(g[0, 0]) for g in got[:3]] == [40, 80, 120]
    assert got[3] is None
    assert got[0].shape == (20, 30) and got[0].dtype == np.uint8


def test_video_source(tmp_path: object) -> None:
    path = os.path.join(str(tmp_path), 'clip.avi')
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'MJPG'), 10.0, (64, 48))
    if not writer.isOpened():
        pytest.skip('this OpenCV build cannot write MJPG video')
    for k in range(5):
        writer.write(np.full((48, 64, 3), 30 * k + 20, np.uint8))
    writer.release()
    src = FileSource(FileSourceConfig(path=path, loop=True))
    frames = [src.read() for _ in range(7)]  # loops after 5
    assert all(f is not None and f.shape == (48, 64) for f in frames)
    assert abs(int(frames[5][10, 10]) - int(frames[0][10, 10])) <= 3


def test_file_source_errors(tmp_path: object) -> None:
    with pytest.raises(ValueError, match='does not exist'):
        FileSourceConfig(path=os.path.join(str(tmp_path), 'nope.avi'))
    with pytest.raises(ValueError, match='no image'):
        FileSource(FileSourceConfig(path=str(tmp_path)))


def test_geometry_follows_the_contract() -> None:
    g = ImageGeometry(pixel_size_m=6.3e-5, origin_u=320.0, origin_v=240.0)
    assert g.to_tissue(320.0, 240.0, 0.05) == (0.05, 0.0, 0.0)
    x, y, z = g.to_tissue(330.0, 230.0, 0.02)
    assert (x, y, z) == pytest.approx((0.02, 10 * 6.3e-5, -10 * 6.3e-5))
    assert g.to_pixel(y, z) == pytest.approx((330.0, 230.0))
    with pytest.raises(ValueError, match='pixel_size_m'):
        ImageGeometry(pixel_size_m=0.0)


def test_probe_history_interpolates_between_the_bracketing_samples_only() -> None:
    h = ProbeHistory(maxlen=3)
    assert h.at(5) is None and h.latest() is None
    for t, x in [(0, 0.0), (10, 1.0), (20, 2.0), (30, 3.0)]:
        h.add(t, x)
    assert len(h) == 3 and h.oldest_ns() == 10  # oldest dropped
    assert h.at(5) is None  # older than every sample kept
    assert h.at(10) == 1.0 and h.at(30) == 3.0
    assert h.at(14) == pytest.approx(1.4) and h.at(25) == pytest.approx(2.5)
    assert h.at(31) is None  # not bracketed yet: the caller waits
    h.add(25, 9.0)  # out of order: ignored
    assert h.at(28) == pytest.approx(2.8)
    h.add(40, 5.0)
    assert h.at(35) == pytest.approx(4.0) and h.latest() == 5.0


def test_cutting_path_recovers_an_exact_cubic_and_drops_nan() -> None:
    cp = CuttingPath()
    xs = np.linspace(0.0, 0.1, 40)
    ys = 1e-3 + 0.02 * xs - 0.5 * xs ** 2 + 3.0 * xs ** 3
    for x, y in zip(xs, ys):
        assert cp.add(x, y)
    assert not cp.add(float('nan'), 0.0) and not cp.add(0.05, float('inf'))
    assert len(cp) == 40
    samples = cp.sample(0.1)
    assert samples[0, 0] == 0.0 and samples[-1, 0] == pytest.approx(0.1)
    assert np.allclose(np.diff(samples[:-1, 0]), 1e-3)
    want = 1e-3 + 0.02 * samples[:, 0] - 0.5 * samples[:, 0] ** 2 + 3.0 * samples[:, 0] ** 3
    assert np.allclose(samples[:, 1], want, atol=1e-12)


def test_cutting_path_least_squares_on_noisy_samples() -> None:
    rng = np.random.default_rng(0)
    cp = CuttingPath()
    xs = np.linspace(0.0, 0.08, 400)
    truth = 0.3 * xs ** 2
    for x, y in zip(xs, truth + rng.normal(0, 6.3e-5, xs.size)):
        cp.add(x, y)
    s = cp.sample(0.08)
    assert np.max(np.abs(s[:, 1] - 0.3 * s[:, 0] ** 2)) < 3e-5  # below half a pixel


def test_cutting_path_degree_reduced_for_few_depths() -> None:
    cp = CuttingPath()
    assert cp.sample(0.01).shape == (0, 2)
    cp.add(0.01, 2e-4)
    cp.add(0.01, 4e-4)
    s = cp.sample()
    assert s.shape[1] == 2 and np.allclose(s[:, 1], 3e-4)
    cp.add(0.02, 5e-4)
    assert cp.fit().degree() == 1
    assert not math.isnan(cp.sample(0.02)[-1, 1])


def _steered_path(xs: np.ndarray) -> np.ndarray:
    """A steered needle's tip path: arcs of curvature +-2 /m, the bevel flipped 5 times."""
    flips = np.array([0.015, 0.045, 0.085, 0.115, 0.128])
    sign = np.where(np.searchsorted(flips, xs) % 2 == 0, 1.0, -1.0)
    curv = 2.0 * sign
    slope = np.concatenate([[0.0], np.cumsum(0.5 * (curv[1:] + curv[:-1]) * np.diff(xs))])
    return np.concatenate([[0.0], np.cumsum(0.5 * (slope[1:] + slope[:-1]) * np.diff(xs))])


def test_cutting_path_follows_a_steered_needle_at_its_newest_depths() -> None:
    # tracked tips at 15 per mm (30 frames/s at 2 mm/s) with 0.03 mm noise; the flips bend the
    # path back 5 times, which one cubic cannot follow: near the tip, where the model anchors
    # the tissue behind it, it was 0.1-0.5 mm off (issue 28, session 4).  The spline's pieces
    # (a knot every 10 mm) follow it.
    rng = np.random.default_rng(3)
    xs = np.linspace(0.005, 0.14, 2026)
    truth = _steered_path(xs)
    ys = truth + rng.normal(0.0, 3e-5, xs.size)
    errors = {}
    for spacing in (0.0, 0.01):
        worst = 0.0
        for end in (0.09, 0.12, 0.13, 0.14):
            cp = CuttingPath(CuttingPathConfig(knot_spacing_m=spacing))
            for x, y in zip(xs[xs <= end], ys[xs <= end]):
                cp.add(x, y)
            s = cp.sample(end)
            last = s[:, 0] >= end - 0.01  # the newest 10 mm
            want = np.interp(s[last, 0], xs, truth)
            worst = max(worst, float(np.max(np.abs(s[last, 1] - want))))
        errors[spacing] = worst
    assert errors[0.01] < 4e-5  # the default: within 0.04 mm over the newest 10 mm
    assert errors[0.0] > 1e-4  # the paper's single cubic: over 0.1 mm off there


def test_cutting_path_pieces_merge_across_a_lost_track() -> None:
    cp = CuttingPath()
    xs = np.concatenate([np.linspace(0.0, 0.03, 60), np.linspace(0.055, 0.08, 50)])
    for x in xs:
        cp.add(x, 0.2 * x ** 2)
    s = cp.sample(0.08)
    assert np.all(np.isfinite(s[:, 1]))
    assert np.max(np.abs(s[:, 1] - 0.2 * s[:, 0] ** 2)) < 1e-9  # a quadratic, exactly
    cp2 = CuttingPath()
    for x in (0.0, 0.02, 0.04, 0.06):  # too few depths per piece: one cubic through them
        cp2.add(x, x)
    assert np.allclose(cp2.sample(0.06)[:, 1], cp2.sample(0.06)[:, 0])


def test_cutting_path_config_errors() -> None:
    with pytest.raises(ValueError, match='degree'):
        CuttingPathConfig(degree=0)
    with pytest.raises(ValueError, match='sample_step_m'):
        CuttingPathConfig(sample_step_m=float('nan'))
    with pytest.raises(ValueError, match='knot_spacing_m'):
        CuttingPathConfig(knot_spacing_m=-1e-3)
