"""Tier A: the ultrasound simulator (speckle statistics, geometry, faults, detectability)."""

import math
from typing import Optional

import cv2
import numpy as np
import pytest

from needle_sim import us_sim
from needle_sim.plant import Plant, PlantConfig
from needle_sim.trackers import brightest_pixel, template_match
from needle_sim.us_sim import (
    analytic_signal_rows,
    speckle_texture,
    UltrasoundSim,
    UsFaults,
    UsFrame,
    UsSimConfig,
)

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


def test_analytic_signal_is_scipys_hilbert_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    # us_sim's own FFT Hilbert transform (no scipy.signal import at start-up) must leave every
    # frame as it was: the same complex64 values as scipy.signal.hilbert, for even and odd rows
    from scipy.signal import hilbert

    rng = np.random.default_rng(3)
    for rows, cols in ((64, 9), (63, 9), (1, 4), (2, 3)):
        rf = rng.standard_normal((rows, cols)).astype(np.float32)
        got, want = analytic_signal_rows(rf), hilbert(rf, axis=0)
        assert got.dtype == want.dtype == np.complex64
        assert np.array_equal(got, want)
    tex = speckle_texture(128, 96, UsSimConfig(), 1.0, np.random.default_rng(4))
    monkeypatch.setattr(us_sim, 'analytic_signal_rows', lambda rf: hilbert(rf, axis=0))
    want = speckle_texture(128, 96, UsSimConfig(), 1.0, np.random.default_rng(4))
    assert tex.dtype == np.complex64 and np.isfinite(tex).all() and np.array_equal(tex, want)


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


# --- reference: UltrasoundSim.render and .frame as first written (whole-image numpy), to check
# that the banded render makes the same frames --------------------------------------------------

def _ref_speckle(sim: UltrasoundSim, probe_x: float) -> np.ndarray:
    cfg = sim.config
    h, w = cfg.height, cfg.width
    pos = max(probe_x, 0.0) / cfg.slice_thickness_m
    k = int(math.floor(pos))
    f = pos - k
    k0, k1 = k % len(sim._off_r), (k + 1) % len(sim._off_r)
    a, b = np.float32(math.cos(0.5 * math.pi * f)), np.float32(math.sin(0.5 * math.pi * f))
    env = np.empty((h, w), dtype=np.float32)
    lo, hi = sim._r_split_lo, sim._r_split_hi
    for tex, weight, r0, r1 in ((sim._tex_tissue, sim._w_tissue, lo, h),
                                (sim._tex_gel, sim._w_gel, 0, hi)):
        if r1 <= r0:
            continue
        c0 = tex[sim._off_r[k0] + r0:sim._off_r[k0] + r1, sim._off_c[k0]:sim._off_c[k0] + w]
        c1 = tex[sim._off_r[k1] + r0:sim._off_r[k1] + r1, sim._off_c[k1]:sim._off_c[k1] + w]
        mag = np.abs(a * c0 + b * c1) if f > 1e-6 else np.abs(c0)
        mag *= weight[r0:r1]
        if tex is sim._tex_tissue:
            env[r0:r1] = mag
            env[:r0] = 0.0
        else:
            env[r0:r1] += mag
    return env


def _ref_add_needle(sim: UltrasoundSim, env: np.ndarray, u: float, v: float) -> None:
    cfg = sim.config
    r = 0.5 * cfg.needle_diameter_m / cfg.pixel_size_m
    tail = cfg.comet_length_m / cfg.pixel_size_m
    u_lo, u_hi = max(int(u - r - 6), 0), min(int(u + r + 7), cfg.width)
    v_lo, v_hi = max(int(v - r - 6), 0), min(int(v + r + tail + 6), cfg.height)
    if u_hi <= u_lo or v_hi <= v_lo:
        return
    dv = np.arange(v_lo, v_hi, dtype=np.float32)[:, None] - np.float32(v)
    du = np.arange(u_lo, u_hi, dtype=np.float32)[None, :] - np.float32(u)
    rr = np.sqrt(du * du + dv * dv)
    disc = 1.0 / (1.0 + np.exp((rr - r) / 1.2))
    top = 1.0 + 0.5 * np.clip(-dv / r, -1.0, 1.0)
    echo = cfg.needle_brightness * disc * top
    below = dv - r
    period = cfg.comet_period_m / cfg.pixel_size_m
    width = r * (0.9 - 0.4 * np.clip(below / max(tail, 1.0), 0.0, 1.0))
    lateral = 1.0 / (1.0 + np.exp((np.abs(du) - width) / 1.5))
    bands = 0.55 + 0.45 * np.cos(2.0 * math.pi * below / period)
    decay = np.exp(-np.clip(below, 0.0, None) / max(0.35 * tail, 1.0))
    comet = (cfg.comet_brightness * cfg.needle_brightness * lateral * bands * decay
             * (below > 0) * (below < tail))
    atten = math.exp(-cfg.attenuation_per_m * v * cfg.pixel_size_m)
    env[v_lo:v_hi, u_lo:u_hi] += (sim.gain * atten * (echo + comet)).astype(np.float32)


def _ref_add_clutter(sim: UltrasoundSim, env: np.ndarray, probe_x: float) -> None:
    cfg = sim.config
    n = cfg.faults.clutter_count
    if n <= 0:
        return
    k = int(math.floor(max(probe_x, 0.0) / (4.0 * cfg.slice_thickness_m)))
    rng = np.random.default_rng([sim._clutter_seed, k])
    r = 0.5 * cfg.needle_diameter_m / cfg.pixel_size_m
    for _ in range(n):
        cu = rng.uniform(40, cfg.width - 40)
        cv = rng.uniform(sim._r_split_hi + 20, cfg.height - 40)
        size = rng.uniform(0.4, 0.9) * r
        amp = cfg.faults.clutter_brightness * cfg.needle_brightness * rng.uniform(0.7, 1.3)
        u_lo, u_hi = int(cu - 3 * size), int(cu + 3 * size) + 1
        v_lo, v_hi = int(cv - 3 * size), int(cv + 3 * size) + 1
        dv = np.arange(v_lo, v_hi, dtype=np.float32)[:, None] - np.float32(cv)
        du = np.arange(u_lo, u_hi, dtype=np.float32)[None, :] - np.float32(cu)
        blob = amp * np.exp(-0.5 * (du * du / (size * size) + dv * dv / (0.5 * size) ** 2))
        env[v_lo:v_hi, u_lo:u_hi] += (sim.gain * blob).astype(np.float32)


def _ref_render(sim: UltrasoundSim, probe_x: float, needle_shape: Optional[np.ndarray],
                show_needle: bool = True) -> tuple[np.ndarray, Optional[tuple[float, float]]]:
    cfg = sim.config
    env = _ref_speckle(sim, probe_x)
    env *= np.float32(sim.gain)
    env += sim._boundary * np.float32(sim.gain)
    dr, dc = sim._rng.integers(0, 64, size=2)
    env += sim._noise[dr:dr + cfg.height, dc:dc + cfg.width]
    truth = sim.needle_truth(probe_x, needle_shape) if show_needle else None
    if truth is not None:
        _ref_add_needle(sim, env, truth[0], truth[1])
    _ref_add_clutter(sim, env, probe_x)
    sim.last_envelope = env
    logged = cv2.log(np.maximum(env, np.float32(1e-6)))
    img = cv2.convertScaleAbs(logged, alpha=float(sim._scale), beta=float(sim._offset))
    return img, truth


def _ref_frame(sim: UltrasoundSim, t: float, probe_x: float,
               needle_shape: Optional[np.ndarray]) -> UsFrame:
    faults = sim.config.faults
    flags: list[str] = []
    if (faults.gain_change_time_s >= 0.0 and t >= faults.gain_change_time_s
            and not sim._gain_changed):
        sim.gain *= faults.gain_change_factor
        sim._gain_changed = True
    if sim._gain_changed:
        flags.append('gain_changed')
    if faults.drop_prob > 0.0 and sim._rng.random() < faults.drop_prob:
        return UsFrame(t, None, None, tuple(flags + ['dropped']))
    if faults.blank_prob > 0.0 and sim._rng.random() < faults.blank_prob:
        blank = np.zeros((sim.config.height, sim.config.width), dtype=np.uint8)
        return UsFrame(t, blank, None, tuple(flags + ['blank']))
    hidden = any(a <= t <= b for a, b in faults.out_of_view)
    if hidden:
        flags.append('out_of_view')
    if faults.clutter_count > 0:
        flags.append('clutter')
    img, truth = _ref_render(sim, probe_x, needle_shape, show_needle=not hidden)
    return UsFrame(t, img, truth, tuple(flags))


def _insertion(n: int, seed: int) -> list[tuple[float, np.ndarray]]:
    """Probe planes and needle shapes as the graph makes frames: 1 mm behind the tip, 2 mm/s."""
    plant = Plant(PlantConfig(), seed=seed)
    depth, out = 0.005, []
    for _ in range(n):
        for _ in range(3):
            depth += 0.002 * 0.01
            plant.step(0.01, depth, 0.0)
        out.append((depth - 1e-3, plant.shape()))
    return out


@pytest.mark.parametrize('faults, n', [
    (UsFaults(), 300),
    (UsFaults(drop_prob=0.1, blank_prob=0.1, gain_change_time_s=2.0, gain_change_factor=0.3,
              out_of_view=((3.0, 3.5),), clutter_count=3), 150),
], ids=['plain', 'faults'])
def test_render_makes_the_reference_frames(faults: UsFaults, n: int) -> None:
    # n frames along an insertion: the same uint8 images (0 pixels differ), truths, flags,
    # envelopes (bit for bit) and RNG draws as the whole-image reference above
    cfg = UsSimConfig(faults=faults)
    sim, ref = UltrasoundSim(cfg, seed=3), UltrasoundSim(cfg, seed=3)
    differing = images = 0
    for k, (x, shape) in enumerate(_insertion(n, seed=3)):
        got, want = sim.frame(k / 30.0, x, shape), _ref_frame(ref, k / 30.0, x, shape)
        assert (got.t, got.truth, got.flags) == (want.t, want.truth, want.flags)
        if want.image is None:
            assert got.image is None
            continue
        images += 1
        assert got.image.dtype == np.uint8 and got.image.shape == want.image.shape
        differing += int(np.count_nonzero(got.image != want.image))
        if 'blank' not in want.flags:
            assert np.array_equal(sim.last_envelope, ref.last_envelope), k
    assert images > 0.7 * n
    assert differing == 0
    assert sim._rng.bit_generator.state == ref._rng.bit_generator.state


@pytest.mark.parametrize('kw', [
    dict(gain=1.7, noise_level=0.0),  # gain != 1, the log floor applied
    dict(gel_depth_m=0.0),
    dict(gel_depth_m=0.02, height=300, v0=150.0),
    dict(width=320, height=240, u0=160.0, v0=120.0, texture_rows=512, texture_cols=512),
], ids=['gain-floor', 'no-gel', 'deep-gel', 'small'])
@pytest.mark.filterwarnings('ignore:overflow encountered in exp:RuntimeWarning')  # deep gel
def test_render_matches_the_reference_for_other_configs(kw: dict) -> None:
    cfg = UsSimConfig(**kw)
    sim, ref = UltrasoundSim(cfg, seed=4), UltrasoundSim(cfg, seed=4)
    for x, shape in _insertion(20, seed=4) + [(0.0, None), (0.0008, None)]:
        got, want = sim.render(x, shape), _ref_render(ref, x, shape)
        assert got[1] == want[1]
        assert np.array_equal(got[0], want[0])
        assert np.array_equal(sim.last_envelope, ref.last_envelope)


def _echo(**kw: object) -> tuple[np.ndarray, tuple[int, int]]:
    sim = UltrasoundSim(UsSimConfig(**kw), seed=2)
    img, truth = sim.render(0.03, SHAPE)
    return cv2.medianBlur(img, 5), (int(round(truth[0])), int(round(truth[1])))


def test_needle_echo_variations_ring_arc_display_gain_and_saturated_frames() -> None:
    # issue 26: the needle echo model and the display of the tracker's variation test bed
    r = 10  # 1.27 mm / 63 um / 2
    img, (u, v) = _echo(needle_fill=0.0, comet_brightness=0.0)  # hollow ring
    assert img[v, u] + 40 < min(img[v - r, u], img[v + r, u], img[v, u - r], img[v, u + r])
    img, (u, v) = _echo(needle_fill=0.0, needle_arc_deg=180.0, comet_brightness=0.0)
    assert img[v - r, u] > img[v + r, u] + 40  # the upper arc only
    assert img[v, u - r] > img[v + r, u]  # its ends reach the sides
    base, _ = _echo()
    up, _ = _echo(display_gain_db=10.0)
    shift = up.astype(int) - base.astype(int)
    assert np.median(shift[base < 150]) == pytest.approx(10.0 * 255 / 55, abs=1.0)
    deep, _ = _echo(tgc_slope_db_per_m=300.0)  # deeper brighter, the top rows as before
    assert np.median(deep[400:460].astype(int) - base[400:460]) > 10
    sim = UltrasoundSim(UsSimConfig(faults=UsFaults(saturated_prob=1.0)), seed=2)
    f = sim.frame(0.0, 0.03, SHAPE)
    assert f.truth is None and 'saturated' in f.flags and np.mean(f.image == 255) > 0.8
    with pytest.raises(ValueError, match='needle_arc_deg'):
        UsSimConfig(needle_arc_deg=0.0)
