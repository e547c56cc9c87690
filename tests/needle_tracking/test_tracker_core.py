"""Tier A: the ROS-free Algorithm 5.1 core against analytic answers and synthetic truth."""

import math
from typing import Optional

import numpy as np
import pytest

from needle_tracking.detection import (
    detect_needle,
    detection_confidence,
    disc_mask,
    fast_ssd_search,
    global_search,
    isodata_threshold,
    roi_origin,
    susan_usan_area,
)
from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence
from needle_tracking.tracker import NeedleTracker, STATUS_LOST, STATUS_MISS, TrackerConfig

pytestmark = pytest.mark.core


def _run(cfg: SyntheticConfig, n: int, seed: int = 3, init: bool = True):
    seq = SyntheticSequence(cfg, seed=seed)
    frames = [seq.frame(k) for k in range(n)]
    tracker = NeedleTracker(TrackerConfig(), init_uv=frames[0][1] if init else None)
    return frames, [tracker.update(img) for img, _ in frames]


def test_isodata_bimodal_threshold_between_the_modes() -> None:
    img = np.full((40, 40), 50, np.uint8)
    img[:, 20:] = 200
    # Two equal classes at 50 and 200: the isodata fixed point is their midpoint.
    assert isodata_threshold(img) == pytest.approx(125.0, abs=0.5)


def test_isodata_unequal_classes() -> None:
    img = np.full((100,), 10, np.uint8)
    img[:10] = 250
    t = isodata_threshold(img)
    assert 10 < t < 250
    assert t == pytest.approx(0.5 * (10 + 250), abs=1.0)


@pytest.mark.parametrize('d', [5, 21, 22])
def test_disc_mask_area_and_symmetry(d: int) -> None:
    m = disc_mask(d)
    assert m.shape == (d, d)
    assert np.array_equal(m, m[::-1, ::-1]) and np.array_equal(m, m.T)
    assert abs(m.sum() - math.pi * d * d / 4) / (math.pi * d * d / 4) < 0.12


def test_usan_area_equals_brute_force_count() -> None:
    rng = np.random.default_rng(0)
    binary = (rng.random((30, 30)) > 0.6).astype(np.float32)
    mask = disc_mask(7)
    area = susan_usan_area(binary, mask)
    pad = np.pad(binary, 3)
    for v in range(30):
        for u in range(30):
            want = float((pad[v:v + 7, u:u + 7] * mask).sum()) if binary[v, u] else 0.0
            assert area[v, u] == pytest.approx(want)


def test_usan_maximum_at_disc_centre_not_on_the_tail() -> None:
    img = np.zeros((75, 75), np.float32)
    yy, xx = np.mgrid[0:75, 0:75]
    img[(xx - 30) ** 2 + (yy - 25) ** 2 <= 10 ** 2] = 1.0
    for row in (40, 44, 48, 52):  # comet-tail lines below the disc
        img[row:row + 2, 21:40] = 1.0
    area = susan_usan_area(img, disc_mask(21))
    v, u = np.unravel_index(int(np.argmax(area)), area.shape)
    assert (u, v) == (30, 25)


@pytest.mark.parametrize('shift', [(0, 0), (3, -2), (-5, 4), (7, 7)])
def test_fast_ssd_search_recovers_a_translation(shift: tuple[int, int]) -> None:
    rng = np.random.default_rng(1)
    base = rng.integers(0, 255, size=(120, 120)).astype(np.uint8)
    import cv2
    base = cv2.GaussianBlur(base, (0, 0), 3.0)
    cur = np.roll(base, (shift[1], shift[0]), axis=(0, 1))
    d, nssd = fast_ssd_search(base, (60, 60), cur, (0, 0), 20, 8, 16,
                              np.random.default_rng(0))
    assert d == shift
    assert nssd == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize('center, origin', [((320.0, 240.0), (283, 203)),
                                            ((3.0, 470.0), (0, 405)),
                                            ((700.0, -9.0), (565, 0))])
def test_roi_origin_centres_and_clamps_the_roi(center: tuple, origin: tuple) -> None:
    assert roi_origin(center, (480, 640), 75) == origin


def test_primitives_alone_find_the_needle_without_a_tracker() -> None:
    img, truth = SyntheticSequence(SyntheticConfig(noise=0.6), seed=4).frame(0)
    (gu, gv), *_ = global_search(img, 21, 4, candidates=3)
    assert math.hypot(gu - truth[0], gv - truth[1]) < 4.0
    det = detect_needle(img, (gu, gv), 75, disc_mask(21))
    assert det is not None and math.hypot(det.u - truth[0], det.v - truth[1]) < 1.5
    assert detection_confidence(det, shape=True) >= 0.6  # a needle: round, with a comet tail
    # the tracker's steps are these primitives with its config
    tracker = NeedleTracker(TrackerConfig())
    assert tracker.detect(img, (gu, gv)) == det
    assert tracker.confidence(det, 0.5) == detection_confidence(det, 0.5)
    assert detect_needle(np.full((80, 80), 9, np.uint8), (40.0, 40.0), 75, disc_mask(21)) is None


@pytest.mark.parametrize('noise', [0.4, 1.0])
def test_tracking_accuracy_on_synthetic_sequence(noise: float) -> None:
    frames, results = _run(SyntheticConfig(noise=noise), 80)
    err = [math.hypot(r.u - t[0], r.v - t[1]) for r, (_, t) in zip(results, frames)]
    assert all(r.ok for r in results), [r.reason for r in results if not r.ok]
    assert float(np.sqrt(np.mean(np.square(err)))) <= 1.5
    assert max(err) < 4.0
    assert all(0.0 < r.confidence <= 1.0 for r in results)


def test_comet_tail_does_not_bias_the_centroid_downwards() -> None:
    frames, results = _run(SyntheticConfig(noise=0.4, comet_echoes=8), 60)
    dv = [r.v - t[1] for r, (_, t) in zip(results, frames)]
    assert abs(float(np.mean(dv))) < 0.5


def test_automatic_initialisation_finds_the_needle() -> None:
    frames, results = _run(SyntheticConfig(noise=0.6, n_clutter=6), 10, init=False)
    # Issue 26: automatic initialisation needs the comet tail to stand 1 to 2 speckle sigmas
    # above its sides (the in-process closed loop's seed 2 locked on tissue with a weaker
    # test); this generator's 1-px tail lines mostly vanish in the median filter, so the
    # needle is taken on the third frame here (it was the first).
    k = next(i for i, r in enumerate(results) if r.ok)
    assert k <= 2 and results[k].reason == 'initialised'
    assert not any(r.ok for r in results[:k])
    assert math.hypot(results[k].u - frames[k][1][0], results[k].v - frames[k][1][1]) < 2.0


def test_blank_frames_out_of_view_and_reacquisition() -> None:
    cfg = SyntheticConfig(noise=0.7, blank_frames=(10,), out_of_view=((20, 30),))
    frames, results = _run(cfg, 45)
    assert results[10].status == STATUS_MISS and results[10].reason == 'blank'
    assert math.isnan(results[10].u)
    assert results[11].ok  # a single dropout does not lose the track
    hidden = results[20:30]
    assert not any(r.ok for r in hidden)  # nothing reported while out of view
    assert any(r.status == STATUS_LOST for r in hidden)
    assert all(r.confidence == 0.0 for r in hidden if r.status == STATUS_LOST)
    back = [k for k in range(30, 45) if results[k].ok]
    assert back and back[0] <= 32, 're-acquired within two frames'
    assert results[back[0]].reason == 'reacquired'
    for k in back:
        t = frames[k][1]
        assert math.hypot(results[k].u - t[0], results[k].v - t[1]) < 3.0


def test_jump_beyond_the_physical_limit_is_a_miss() -> None:
    seq = SyntheticSequence(SyntheticConfig(noise=0.4, speed_px=0.0), seed=2)
    img, truth = seq.frame(0)
    tracker = NeedleTracker(TrackerConfig(max_jump_px=3.0), init_uv=truth)
    assert tracker.update(img).ok
    moved = SyntheticSequence(SyntheticConfig(noise=0.4, speed_px=0.0,
                                              start_uv=(truth[0] + 15.0, truth[1])), seed=2)
    r = tracker.update(moved.frame(1)[0])
    assert r.status == STATUS_MISS and 'jump' in r.reason


@pytest.mark.parametrize('field, value', [
    ('roi_size', 10), ('mask_diameter_px', 3), ('median_ksize', 4),
    ('min_confidence', 1.5), ('max_jump_px', float('nan')), ('lost_after', 0),
])
def test_config_rejects_bad_values_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        TrackerConfig(**{field: value})


@pytest.mark.parametrize('frame, match', [
    (np.zeros((480, 640), np.float32), 'uint8'),
    (np.zeros((480, 640, 3), np.uint8), '2-D'),
    (np.zeros((40, 640), np.uint8), 'smaller than roi_size'),
])
def test_update_rejects_bad_frames(frame: np.ndarray, match: str) -> None:
    tracker = NeedleTracker(TrackerConfig(), init_uv=(320.0, 240.0))
    with pytest.raises(ValueError, match=match):
        tracker.update(frame)


def test_init_must_be_finite() -> None:
    with pytest.raises(ValueError, match='init_uv'):
        NeedleTracker(TrackerConfig(), init_uv=(float('nan'), 3.0))


def test_reacquisition_ignores_round_clutter_without_a_comet_tail() -> None:
    cfg = SyntheticConfig(noise=0.6, n_round_clutter=4, out_of_view=((10, 25),))
    frames, results = _run(cfg, 35, seed=11)
    assert not any(r.ok for r in results[10:25])  # the discs never pass for the needle
    back = [k for k in range(25, 35) if results[k].ok]
    assert back and back[0] <= 27
    t = frames[back[0]][1]
    assert math.hypot(results[back[0]].u - t[0], results[back[0]].v - t[1]) < 3.0


def test_without_the_tail_requirement_round_clutter_can_be_taken() -> None:
    cfg = SyntheticConfig(noise=0.6, n_round_clutter=4, out_of_view=((10, 25),))
    seq = SyntheticSequence(cfg, seed=11)
    tracker = NeedleTracker(TrackerConfig(reacquire_tail=False), init_uv=seq.frame(0)[1])
    results = [tracker.update(seq.frame(k)[0]) for k in range(25)]
    # documents why reacquire_tail exists: a tail-less disc passes the other tests
    assert any(r.ok for r in results[10:25])


@pytest.mark.parametrize('kw, appearance, offset', [
    (dict(), 'disc', 0.0),
    (dict(needle_fill=0.0, comet_brightness=0.0), 'ring', None),
    (dict(needle_fill=0.0, needle_arc_deg=180.0, needle_top_boost=0.6, comet_brightness=0.0),
     'arc', 3.0),
    # with a comet tail the biggest blob (SUSAN) is the tail, below the centre
    (dict(needle_fill=0.0, needle_arc_deg=180.0, needle_top_boost=0.6, comet_brightness=0.5),
     'arc', None),
])
def test_the_centre_of_each_appearance_and_its_offset(kw: dict, appearance: str,
                                                      offset: Optional[float]) -> None:
    # issue 26: the tip is the needle's centre whatever its echo, with the appearance and the
    # offset from the Algorithm 5.1 blob centroid (an upper arc's centroid lies above it)
    from needle_sim.us_sim import UltrasoundSim, UsSimConfig

    sim = UltrasoundSim(UsSimConfig(**kw), seed=8)
    xs = np.linspace(0.0, 0.03, 40)
    frames = [sim.render(0.025 + 1e-4 * k, np.column_stack([xs, 0.5 * xs ** 2 + 2e-5 * k]))
              for k in range(20)]
    tracker = NeedleTracker(TrackerConfig(), init_uv=frames[0][1])
    results = [tracker.update(img) for img, _ in frames]
    assert all(r.ok for r in results), [r.reason for r in results if not r.ok]
    err = [math.hypot(r.u - t[0], r.v - t[1]) for r, (_, t) in zip(results, frames)]
    assert max(err) < 2.0
    assert {r.appearance for r in results[5:]} == {appearance}
    if offset is not None:
        assert np.median([r.offset_v for r in results]) >= offset
    assert all(r.contrast > 3.0 for r in results)


@pytest.mark.parametrize('seed', [0, 1])
def test_no_tip_before_the_needle_reaches_the_image_plane(seed: int) -> None:
    # issue 26: the graph's start.  The operator's ROI (the image centre) is given while the
    # probe's plane is still ahead of the tip: the frames show gel and tissue only, and the
    # tracker must say why it has nothing, never report the best of the speckle (it did, in
    # the gel's sparse scatterers at the top of the frame).  Then the needle arrives there.
    from needle_sim.us_sim import UltrasoundSim, UsSimConfig

    sim = UltrasoundSim(UsSimConfig(), seed=seed)
    hidden = 40
    frames = []
    for k in range(hidden + 12):
        # the plane sweeps 0.1 mm per frame (new speckle every 4 frames), the tip catches up
        # from 2 mm behind it and crosses it at frame 40
        plane, tip = 0.01 + 1e-4 * k, 0.008 + 1.5e-4 * k
        xs = np.linspace(0.0, tip, 30)
        frames.append(sim.render(plane, np.column_stack([xs, 0.0 * xs])))
    tracker = NeedleTracker(TrackerConfig(), init_uv=(320.0, 240.0))
    results = [tracker.update(img) for img, _ in frames]
    before = [r for r, (_, t) in zip(results, frames) if t is None]
    assert len(before) >= hidden - 1
    assert not any(r.ok for r in before), [(r.u, r.v, r.reason) for r in before if r.ok]
    assert all(r.status in (STATUS_MISS, STATUS_LOST) and r.reason for r in before)
    after = [(r, t) for r, (_, t) in zip(results, frames) if t is not None]
    found = [math.hypot(r.u - t[0], r.v - t[1]) for r, t in after[4:] if r.ok]
    assert len(found) == len(after) - 4 and max(found) < 2.0


def test_lost_says_why_nothing_qualifies() -> None:
    seq = SyntheticSequence(SyntheticConfig(noise=0.6, out_of_view=((5, 30),)), seed=5)
    tracker = NeedleTracker(TrackerConfig(), init_uv=seq.frame(0)[1])
    results = [tracker.update(seq.frame(k)[0]) for k in range(14)]
    lost = [r for r in results if r.status == STATUS_LOST]
    assert lost and all(r.reason for r in lost)
    # the weakest evidence is named, e.g. 'best candidate confidence 0.00 < 0.60 (contrast: ...)'
    assert any(r.reason.startswith('best candidate confidence') and '(' in r.reason
               for r in lost)


def test_a_bright_streak_above_a_faint_needle_does_not_pull_its_centre() -> None:
    # issue 26 (third pass): the synthetic `clutter` set's worst frames (eval_tracker, seed 0,
    # frames 135-149): an elongated bright blob a radius above a faint needle drew the fitted
    # disc 8 px up onto it (4.4, 8.9, 4.3 px, then a miss); the Algorithm 5.1 centroid was
    # right.  The centre is now the one of the two whose circle the image's edge supports
    # (appearance.circle_support).
    from needle_tracking.appearance import circle_support
    from needle_tracking.synthetic import default_sequences

    sets = default_sequences()
    seq = SyntheticSequence(sets['clutter'], seed=100 + list(sets).index('clutter'))
    frames = [seq.frame(k) for k in range(135, 150)]
    tracker = NeedleTracker(TrackerConfig(), init_uv=frames[0][1])
    results = [tracker.update(img) for img, _ in frames]
    assert all(r.ok for r in results), [r.reason for r in results if not r.ok]
    err = [math.hypot(r.u - t[0], r.v - t[1]) for r, (_, t) in zip(results, frames)]
    assert max(err) < 3.0, err
    # the support itself: the true centre's circle against one 8 px above it (on the streak)
    img, (u, v) = frames[11]
    filt = np.asarray(img)
    assert circle_support(filt, u, v, 21.0) > circle_support(filt, u, v - 8.0, 21.0)


@pytest.mark.parametrize('seed', [0, 1])
def test_the_velocity_after_missed_frames_is_per_frame(seed: int) -> None:
    # issue 26 (third pass): after two blank frames the SSD motion spans three frames; taken
    # as one frame's velocity it put the next prediction 3 steps ahead (eval_tracker's
    # sim_all_faults: the motion term at 0, two misses).  The needle moves 3.2 px per frame.
    from needle_sim.us_sim import UltrasoundSim, UsSimConfig

    sim = UltrasoundSim(UsSimConfig(), seed=seed)
    xs = np.linspace(0.0, 0.03, 30)
    frames = []
    for k in range(16):
        img, truth = sim.render(0.029, np.column_stack([xs, 0.0 * xs + 2e-4 * (k - 10)]))
        frames.append((np.zeros_like(img), None) if k in (12, 13) else (img, truth))
    tracker = NeedleTracker(TrackerConfig(), init_uv=frames[0][1])
    results = [tracker.update(img) for img, _ in frames]
    assert [r.reason for r in results[12:14]] == ['blank', 'blank']
    assert all(r.ok for k, r in enumerate(results) if k not in (12, 13))
    u0, _, n = results[15].roi  # the ROI is centred on the prediction from frame 14
    truth = frames[15][1]
    assert abs(u0 + n // 2 - truth[0]) <= 2.0
    assert math.hypot(results[15].u - truth[0], results[15].v - truth[1]) < 1.5


@pytest.mark.parametrize('speed_mps', [0.07e-3, 0.3e-3])
def test_the_centre_does_not_trail_a_needle_moving_sideways(speed_mps: float) -> None:
    # session 6: the tie of the USAN plateau nearest the prediction (the last centre) lay on
    # the side the needle came from, and the centre trailed a needle moving sideways by
    # 0.033-0.039 mm (0.55 px) at every speed.  Tracking the same frames forward and in
    # reverse order reverses the velocity and keeps every image, so half the difference of
    # the two errors is the trailing alone (a fixed bias of the echo cancels).
    from needle_sim.us_sim import UltrasoundSim, UsSimConfig
    from needle_tracking.geometry import ImageGeometry

    geom = ImageGeometry()
    n, trailing, err = 100, [], []
    for seed in (100, 101):
        sim = UltrasoundSim(UsSimConfig(), seed=seed)
        frames, truth = [], []
        for k in range(n):
            t = k / 30.0
            x, y0 = 0.05 + 0.002 * t, speed_mps * t - 0.1e-3
            frames.append(sim.frame(t, x, np.array([[0.0, y0], [x + 0.001, y0]])).image)
            truth.append(y0)
        out = {}
        for name, order in (('fwd', range(n)), ('rev', range(n - 1, -1, -1))):
            tracker = NeedleTracker(TrackerConfig(), init_uv=None)
            e = np.full(n, np.nan)
            for k in order:
                r = tracker.update(frames[k])
                if r.ok:
                    e[k] = (r.u - geom.origin_u) * geom.pixel_size_m - truth[k]
            out[name] = e[20:80]
            assert np.isfinite(out[name]).all(), (seed, name)
        trailing.append(float(np.mean(out['fwd'] - out['rev'])) / 2.0)
        err.append(float(np.sqrt(np.mean(out['fwd'] ** 2))))
    # main's tracker: -0.033 / -0.039 mm at these speeds; 0.0000 mm measured now
    assert abs(np.mean(trailing)) < 0.008e-3, trailing
    assert max(err) < 0.03e-3, err
