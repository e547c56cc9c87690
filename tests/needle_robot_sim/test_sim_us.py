"""Tier A: the ultrasound simulator (speckle statistics, geometry, faults, detectability)."""

import math

import numpy as np
import pytest

from needle_robot_sim.plant import Plant
from needle_robot_sim.trackers import brightest_pixel, template_match
from needle_robot_sim.us_sim import UltrasoundSim, UsFaults, UsSimConfig

pytestmark = pytest.mark.core

SHAPE = np.column_stack([np.linspace(0.0, 0.06, 61), np.linspace(0.0, 2e-3, 61)])


@pytest.fixture(scope='module')
def sim() -> UltrasoundSim:
    return UltrasoundSim(seed=5)


def test_envelope_snr_of_fully_developed_speckle_near_1p91(sim: UltrasoundSim) -> None:
    snrs = []
    for x in (0.01, 0.0302, 0.05):  # on a slice and between two slices (mixed crops)
        sim.render(x, None)
        env = sim.last_envelope / sim._w_tissue  # undo echogenicity and attenuation
        region = env[260:370, 40:600]  # tissue, away from the boundaries
        snrs.append(float(region.mean() / region.std()))
    rayleigh = math.sqrt(math.pi / (4.0 - math.pi))  # 1.913
    for snr in snrs:
        assert abs(snr - rayleigh) < 0.12, snrs


def test_log_compressed_image_is_not_gaussian_noise(sim: UltrasoundSim) -> None:
    img, _ = sim.render(0.02, None)
    region = img[260:370, 40:600].astype(float)
    # speckle is spatially correlated (grain of the PSF), white noise would not be
    r = np.corrcoef(region[:, :-2].ravel(), region[:, 2:].ravel())[0, 1]
    assert r > 0.3


def test_truth_follows_contract_geometry_and_tip_visibility(sim: UltrasoundSim) -> None:
    img, truth = sim.render(0.03, SHAPE)
    y = np.interp(0.03, SHAPE[:, 0], SHAPE[:, 1])
    assert truth == pytest.approx((320.0 + y / 6.3e-5, 240.0))
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    u, v = int(round(truth[0])), int(round(truth[1]))
    assert img[v - 3:v + 4, u - 3:u + 4].mean() > img[260:370, 40:200].mean() + 60
    # comet tail: brighter below the needle than beside it
    below = img[v + 14:v + 40, u - 4:u + 5].mean()
    beside = img[v + 14:v + 40, u + 40:u + 49].mean()
    assert below > beside + 10
    _, none = sim.render(0.0605, SHAPE)  # probe plane ahead of the tip
    assert none is None


def test_speckle_moves_with_the_probe_and_is_reproducible() -> None:
    a, b = UltrasoundSim(seed=9), UltrasoundSim(seed=9)
    a.render(0.02, None)
    e1 = a.last_envelope[260:370].copy()
    b.render(0.02, None)
    np.testing.assert_allclose(b.last_envelope[260:370], e1, rtol=1e-5, atol=0.1)
    a.render(0.02 + 5 * a.config.slice_thickness_m, None)
    e2 = a.last_envelope[260:370]
    assert abs(np.corrcoef(e1.ravel(), e2.ravel())[0, 1]) < 0.2
    a.render(0.02 + 0.05 * a.config.slice_thickness_m, None)
    e3 = a.last_envelope[260:370]
    assert np.corrcoef(e1.ravel(), e3.ravel())[0, 1] > 0.9


def test_faults() -> None:
    faults = UsFaults(drop_prob=0.2, blank_prob=0.2, gain_change_time_s=1.0,
                      gain_change_factor=0.3, out_of_view=((2.0, 2.5),))
    sim = UltrasoundSim(UsSimConfig(faults=faults), seed=1)
    frames = [sim.frame(k / 30.0, 0.03, SHAPE) for k in range(120)]
    dropped = [f for f in frames if f.image is None]
    blank = [f for f in frames if 'blank' in f.flags]
    assert 10 < len(dropped) < 40 and 10 < len(blank) < 40
    assert all(f.truth is None for f in dropped + blank)
    assert all(int(f.image.max()) == 0 for f in blank)
    normal = [f for f in frames if f.image is not None and not f.flags]
    gained = [f for f in frames if f.flags == ('gain_changed',)]
    assert normal and gained
    mean_gained = np.mean([f.image.mean() for f in gained])
    assert mean_gained < np.mean([f.image.mean() for f in normal]) - 10
    hidden = [f for f in frames if 'out_of_view' in f.flags]
    assert hidden and all(f.truth is None for f in hidden)
    with pytest.raises(ValueError, match='drop_prob'):
        UsFaults(drop_prob=1.5)


def test_naive_brightest_pixel_is_worse_than_template_matching() -> None:
    sim = UltrasoundSim(seed=2)
    plant = Plant(seed=2)
    naive, matched = [], []
    depth = 0.0
    for _ in range(90):  # 45 mm at 10 mm/s, 30 frames/s
        depth += 0.01 / 30.0
        plant.step(1.0 / 30.0, depth, 0.0)
        img, truth = sim.render(depth - 1e-3, plant.shape())
        if truth is None:
            continue
        for detector, errs in ((brightest_pixel, naive), (template_match, matched)):
            u, v = detector(img)
            errs.append(math.hypot(u - truth[0], v - truth[1]))
    assert len(naive) > 50
    assert np.mean(matched) < 4.0
    assert np.mean(naive) > 2.0 * np.mean(matched)
