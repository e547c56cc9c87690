"""
Tier A: the tracker gives the same results as its first, straightforward implementation.

The image primitives were rewritten for speed (fewer and cheaper numpy calls, cv2 where it
computes the same values); kept here as they were, they make a reference tracker, and both
trackers must report bit-identical tips, confidences, states, reasons and ROIs, and draw the
same random numbers, on simulated frames with faults (misses, loss, re-acquisition, track
validation) and for several configurations.
"""

import math
from typing import Optional

import cv2
import numpy as np
import pytest

from needle_sim.us_sim import UltrasoundSim, UsFaults, UsSimConfig
from needle_tracking import tracker as tracker_module
from needle_tracking.appearance import circle_support as _ref_circle_support
from needle_tracking.detection import Detection, roi_origin, susan_usan_area
from needle_tracking.synthetic import default_sequences, SyntheticSequence
from needle_tracking.tracker import NeedleTracker, TrackerConfig, TrackResult

pytestmark = pytest.mark.core


# --- reference: the primitives as first written --------------------------------------------

def _ref_isodata_threshold(img: np.ndarray, tol: float = 0.5, max_iter: int = 64) -> float:
    hist = np.bincount(img.ravel(), minlength=256).astype(np.float64)
    levels = np.arange(256, dtype=np.float64)
    csum = np.cumsum(hist)
    cmom = np.cumsum(hist * levels)
    total, mom = csum[-1], cmom[-1]
    t = mom / max(total, 1.0)
    for _ in range(max_iter):
        k = int(math.floor(t))
        n_lo, m_lo = csum[k], cmom[k]
        n_hi, m_hi = total - n_lo, mom - m_lo
        if n_lo == 0 or n_hi == 0:
            break
        t_new = 0.5 * (m_lo / n_lo + m_hi / n_hi)
        if abs(t_new - t) < tol:
            t = t_new
            break
        t = t_new
    return float(t)


def _ref_median_u8(values: np.ndarray) -> float:
    counts = np.bincount(values.ravel(), minlength=256)
    return float(np.searchsorted(np.cumsum(counts), (values.size + 1) // 2))


def _ref_fast_ssd_search(prev: np.ndarray, prev_center: tuple[int, int], cur: np.ndarray,
                         start: tuple[int, int], template_size: int, step: int, points: int,
                         rng: np.random.Generator) -> tuple[tuple[int, int], float]:
    half = template_size // 2
    pu, pv = prev_center
    tpl = prev[pv - half:pv - half + template_size, pu - half:pu - half + template_size]
    if tpl.shape != (template_size, template_size):
        return (int(start[0]), int(start[1])), math.inf
    tpl = tpl.astype(np.float32)
    energy = float(np.sum((tpl - tpl.mean()) ** 2)) + 1e-6
    h, w = cur.shape
    # Every displacement the search can visit lies within +-reach of the start, so the SSD of
    # all of them is computed at once (cv2.matchTemplate TM_SQDIFF, eq. (21)) and the search
    # below only reads it: the same candidates and result as evaluating them one by one.
    s0 = max(1, int(step))
    reach = 0
    s = s0
    while True:
        reach += s
        if s == 1:
            break
        s //= 2
    su, sv = int(start[0]), int(start[1])
    ru0, rv0 = pu + su - half - reach, pv + sv - half - reach
    ru1, rv1 = ru0 + template_size + 2 * reach, rv0 + template_size + 2 * reach
    cu0, cv0 = max(ru0, 0), max(rv0, 0)
    cu1, cv1 = min(ru1, w), min(rv1, h)
    if cu1 - cu0 < template_size or cv1 - cv0 < template_size:
        return (su, sv), math.inf
    region = cur[cv0:cv1, cu0:cu1].astype(np.float32)
    table = cv2.matchTemplate(region, tpl, cv2.TM_SQDIFF)

    th, tw = table.shape
    ou, ov = pu - half - cu0, pv - half - cv0  # table index of displacement (0, 0)

    def cost(d: np.ndarray) -> np.ndarray:
        iu, iv = d[:, 0] + ou, d[:, 1] + ov
        ok = (iu >= 0) & (iv >= 0) & (iu < tw) & (iv < th)
        out = np.full(d.shape[0], np.inf)
        out[ok] = table[iv[ok], iu[ok]]
        return out

    best = np.array([su, sv])
    best_cost = float(cost(best[None, :])[0])
    s = s0
    while True:
        # ``points`` random neighbours within +-s of the current centre; keep the minimum.
        cand = best[None, :] + rng.integers(-s, s + 1, size=(points, 2))
        c = cost(cand)
        j = int(np.argmin(c))
        if c[j] < best_cost:
            best, best_cost = cand[j], float(c[j])
        if s == 1:
            break
        s //= 2
    best = (int(best[0]), int(best[1]))
    return best, best_cost / energy


def _ref_detect_needle(frame: np.ndarray, center: tuple[float, float], roi_size: int,
                       mask: np.ndarray, median_ksize: int = 5, subpixel: str = 'mean',
                       intensity_weighted: bool = True, figures: bool = True,
                       filt: Optional[np.ndarray] = None) -> Optional[Detection]:
    # ``figures`` (issue 26): the tracker asks for the blob only; the reference computes
    # every figure anyway and the tracker reads only the centroid and fill
    del figures
    n = roi_size
    u0, v0 = roi_origin(center, frame.shape, n)
    roi = frame[v0:v0 + n, u0:u0 + n]
    given = filt
    filt = cv2.medianBlur(roi, median_ksize) if median_ksize > 1 else roi
    # the tracker passes the ROI it filtered itself: it must be this ROI's median
    assert given is None or np.array_equal(given, filt)
    thr = _ref_isodata_threshold(filt)
    binary = (filt > thr).astype(np.float32)
    area = susan_usan_area(binary, mask)
    amax = float(area.max())
    if amax <= 0.0:
        return None
    r = mask.shape[0] / 2.0  # the mask diameter / 2
    mask_area = float(mask.sum())

    def refine(nu: int, nv: int) -> tuple[float, float]:
        # Sub-pixel refinement of the integer nucleus, two estimates:
        # (a) the peak of the USAN map: centroid of (area - 0.9 max) in a 7x7 window; it
        #     depends on the blob's outline only, not on the brightness inside;
        # (b) the centroid of the thresholded pixels inside the mask (weighted by gray level
        #     above the threshold if ``intensity_weighted``), the mask following the centroid.
        # ``subpixel`` = 'usan' (a), 'centroid' (b), or 'mean' of both.
        lo_u, hi_u = max(0, nu - int(r) - 3), min(n, nu + int(r) + 4)
        lo_v, hi_v = max(0, nv - int(r) - 3), min(n, nv + int(r) + 4)
        yy, xx = np.mgrid[lo_v:hi_v, lo_u:hi_u].astype(np.float32)
        bwin = binary[lo_v:hi_v, lo_u:hi_u]
        pu, pv = float(nu), float(nv)
        if subpixel != 'centroid':
            a0v, a0u = max(0, nv - 3), max(0, nu - 3)
            win = area[a0v:nv + 4, a0u:nu + 4]
            wgt = np.clip(win - 0.9 * amax, 0.0, None)
            sw = float(wgt.sum())
            if sw > 0:
                wy, wx = np.mgrid[0:win.shape[0], 0:win.shape[1]]
                pu = a0u + float((wgt * wx).sum() / sw)
                pv = a0v + float((wgt * wy).sum() / sw)
        fu, fv = float(nu), float(nv)
        if subpixel != 'usan':
            wwin = bwin * (filt[lo_v:hi_v, lo_u:hi_u].astype(np.float32) - thr) \
                if intensity_weighted else bwin
            for _ in range(3):
                inside = ((xx - fu) ** 2 + (yy - fv) ** 2 <= r * r) * wwin
                s = float(inside.sum())
                if s <= 0.0:
                    break
                fu = float((inside * xx).sum() / s)
                fv = float((inside * yy).sum() / s)
        if subpixel == 'usan':
            return pu, pv
        if subpixel == 'mean':
            return 0.5 * (fu + pu), 0.5 * (fv + pv)
        return fu, fv

    # Nucleus (session 6): among the (near-)ties of the maximum USAN the one closest to the
    # prediction; then the tie at its plateau's lateral centre (the mean column of the ties
    # within 0.3 diameters of it) in its row, unless the two refined centres disagree by more
    # than 0.05 diameters and the first one's circle has the better edge support.
    cand = np.argwhere(area >= amax - 0.5)
    cu, cv = center[0] - u0, center[1] - v0
    j = int(np.argmin((cand[:, 1] - cu) ** 2 + (cand[:, 0] - cv) ** 2))
    nv, nu = int(cand[j, 0]), int(cand[j, 1])
    fu, fv = refine(nu, nv)
    near = [i for i in range(len(cand))
            if (cand[i, 1] - nu) ** 2 + (cand[i, 0] - nv) ** 2 <= (0.3 * mask.shape[0]) ** 2]
    mu = float(np.mean([cand[i, 1] for i in near]))
    k = min(near, key=lambda i: ((cand[i, 1] - mu) ** 2 + (cand[i, 0] - nv) ** 2, i))
    if k != j:
        ku, kv = refine(int(cand[k, 1]), int(cand[k, 0]))
        keep_first = (math.hypot(ku - fu, kv - fv) > 0.05 * mask.shape[0]
                      and _ref_circle_support(filt, fu, fv, mask.shape[0])
                      > _ref_circle_support(filt, ku, kv, mask.shape[0]))
        if not keep_first:
            nv, nu, fu, fv = int(cand[k, 0]), int(cand[k, 1]), ku, kv
    lo_u, hi_u = max(0, nu - int(r) - 3), min(n, nu + int(r) + 4)
    lo_v, hi_v = max(0, nv - int(r) - 3), min(n, nv + int(r) + 4)
    yy, xx = np.mgrid[lo_v:hi_v, lo_u:hi_u].astype(np.float32)
    bwin = binary[lo_v:hi_v, lo_u:hi_u]
    disc = (xx - fu) ** 2 + (yy - fv) ** 2 <= r * r
    fill = min(1.0, float((bwin * disc).sum()) / mask_area)
    # Contrast: needle vs ROI background (outside a 2r-radius disc) in robust units (median
    # and MAD), so a bright structure elsewhere in the ROI does not mask the needle.
    inner = float(filt[lo_v:hi_v, lo_u:hi_u][disc].mean())
    gy, gx = np.ogrid[0:n, 0:n]
    bg_mask = (gx - fu) ** 2 + (gy - fv) ** 2 > (2.0 * r) ** 2
    bg = filt[bg_mask]
    if bg.size < 16:
        bg = filt.ravel()
    bg_med = _ref_median_u8(bg)
    bg_sigma = 1.4826 * _ref_median_u8(np.abs(bg.astype(np.int16) - int(bg_med)))
    contrast = (inner - bg_med) / (bg_sigma + 1.0)
    # Shape: mean gray level of a ring 1.5r..1.9r around the centroid, in 45-degree sectors,
    # above the background beyond 2.5r, relative to the needle's own contrast.  An elongated
    # blob (tissue boundary, clutter) brightens two opposite sectors; a needle with clutter
    # touching one side does not.  The vertical pair is skipped: the comet tail is below.
    du_, dv_ = gx - fu, gy - fv
    rr2 = du_ ** 2 + dv_ ** 2
    ring = (rr2 >= (1.5 * r) ** 2) & (rr2 < (1.9 * r) ** 2)
    far = rr2 >= (2.5 * r) ** 2
    far_mean = _ref_median_u8(filt[far]) if far.any() else bg_med
    scale = max(inner - far_mean, 1.0)
    sector = (np.round(np.arctan2(dv_, du_) / (math.pi / 4.0)).astype(int)) % 8
    sector = np.broadcast_to(sector, (n, n))
    cnt = np.bincount(sector[ring], minlength=8)
    tot = np.bincount(sector[ring], weights=filt[ring].astype(np.float64), minlength=8)
    excess = [(tot[k] / cnt[k] - far_mean) / scale if cnt[k] else 0.0 for k in range(8)]
    ring_excess = max(min(excess[0], excess[4]), min(excess[1], excess[5]),
                      min(excess[3], excess[7]))
    # Comet tail: the reverberation echoes below the needle (rows r+2 .. 3r under the
    # centroid, within 0.7r of its column), above the same rows beside it (1.2r..2.2r off
    # the column), relative to the needle's contrast.
    rows = (dv_ > r + 2.0) & (dv_ < 3.0 * r)
    tail = rows & (np.abs(du_) < 0.7 * r)
    side = rows & (np.abs(du_) > 1.2 * r) & (np.abs(du_) < 2.2 * r)
    tail_excess = ((float(filt[tail].mean()) - float(filt[side].mean())) / scale
                   if tail.any() and side.any() else 0.0)
    return Detection(u=fu + u0, v=fv + v0, nucleus=(nu + u0, nv + v0), fill=fill,
                     contrast=contrast, threshold=thr, ring_excess=ring_excess,
                     tail_excess=tail_excess)


def _ref_global_search(frame: np.ndarray, mask_diameter_px: int, downsample: int = 4,
                       around: Optional[tuple[float, float]] = None,
                       half_window: Optional[float] = None,
                       candidates: int = 1) -> list[tuple[float, float]]:
    f = downsample
    h, w = frame.shape
    u0, v0, u1, v1 = 0, 0, w, h
    if around is not None and half_window is not None:
        u0 = max(0, int(around[0] - half_window))
        v0 = max(0, int(around[1] - half_window))
        u1 = min(w, int(around[0] + half_window) + 1)
        v1 = min(h, int(around[1] + half_window) + 1)
    if u1 - u0 < 2 * f or v1 - v0 < 2 * f:
        return []
    sub = frame[v0:v1, u0:u1]
    small = cv2.resize(sub, ((u1 - u0) // f, (v1 - v0) // f),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    r = mask_diameter_px / (2.0 * f)
    k = int(math.ceil(2.0 * r)) * 2 + 1
    c = k // 2
    yy, xx = np.mgrid[0:k, 0:k]
    d2 = (xx - c) ** 2 + (yy - c) ** 2
    inner = (d2 <= r * r).astype(np.float32)
    ring = ((d2 > (1.3 * r) ** 2) & (d2 <= (2.0 * r) ** 2)).astype(np.float32)
    kern = inner / inner.sum() - ring / max(ring.sum(), 1.0)
    resp = cv2.filter2D(small, cv2.CV_32F, kern, borderType=cv2.BORDER_REPLICATE)
    # Local maxima (non-maximum suppression over a needle diameter), best first.
    peaks = (resp >= cv2.dilate(resp, np.ones((k, k), np.uint8))) & (resp > 0)
    pv, pu = np.nonzero(peaks)
    order = np.argsort(-resp[pv, pu])[:max(1, candidates)]
    return [(u0 + (pu[i] + 0.5) * f - 0.5, v0 + (pv[i] + 0.5) * f - 0.5) for i in order]


def _ref_std_below(img: np.ndarray, limit: float) -> bool:
    return float(img.std()) < limit


# The tracker's candidate search is ``appearance.contrast_search`` since issue 26;
# ``detection.global_search`` stays a primitive and is compared with its reference directly.
_REFERENCE = {'detect_needle': _ref_detect_needle, 'fast_ssd_search': _ref_fast_ssd_search,
              '_std_below': _ref_std_below}


def _sim_frames(faults: UsFaults, n: int, seed: int, sway_m: float) -> list:
    """Frames of a bent needle advancing at 2 mm/s, seen 1 mm behind the tip, at 30 Hz."""
    sim = UltrasoundSim(UsSimConfig(faults=faults), seed=seed)
    frames = []
    for i in range(n):
        t = i / 30.0
        tip = 0.02 + 2e-3 * t
        xs = np.linspace(0.0, tip, 60)
        ys = 0.6 * xs ** 2 + sway_m * math.sin(2 * math.pi * t)
        f = sim.frame(t, tip - 1e-3, np.column_stack([xs, ys]))
        if f.image is not None:
            frames.append((f.image, f.truth))
    return frames


@pytest.fixture(scope='module')
def sequences() -> dict[str, list]:
    synthetic = SyntheticSequence(default_sequences()['round_clutter'], seed=7)
    return {
        'sim': _sim_frames(UsFaults(), 90, 11, 0.0),
        'sim_faults': _sim_frames(UsFaults(blank_prob=0.05, clutter_count=6,
                                           gain_change_time_s=1.5, gain_change_factor=0.6,
                                           out_of_view=((2.5, 3.0),)), 150, 12, 1e-3),
        'synthetic_round_clutter': [synthetic.frame(k) for k in range(40)],
    }


def _same(a: TrackResult, b: TrackResult) -> bool:
    def eq(x: object, y: object) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float)
                          and math.isnan(x) and math.isnan(y))
    return all(eq(getattr(a, k), getattr(b, k))
               for k in ('u', 'v', 'confidence', 'status', 'reason', 'roi'))


@pytest.mark.parametrize('kw, init', [
    ({}, True),
    ({}, False),  # first frame by a global search
    (dict(reacquire_confidence=0.4, subpixel='usan', intensity_weighted=False), True),
    (dict(subpixel='centroid', validate_after=0, median_ksize=3, roi_size=41,
          mask_diameter_px=15, template_size=12, search_step=4, downsample=2,
          reacquire_tail=False), True),
], ids=['default', 'auto-init', 'usan-binary', 'small-centroid'])
def test_tracker_matches_the_reference_primitives(sequences: dict, kw: dict, init: bool,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    statuses = set()
    for name, frames in sequences.items():
        first = next((t for _, t in frames if t is not None), None) if init else None
        got = NeedleTracker(TrackerConfig(**kw), init_uv=first)
        want = NeedleTracker(TrackerConfig(**kw), init_uv=first)
        for k, (img, _) in enumerate(frames):
            a = got.update(img)
            with monkeypatch.context() as m:
                for attr, fn in _REFERENCE.items():
                    m.setattr(tracker_module, attr, fn)
                b = want.update(img)
            assert _same(a, b), (name, k, a, b)
            statuses.add((a.status, a.reason.split(' ')[0]))
        assert got._rng.bit_generator.state == want._rng.bit_generator.state, name
    assert {'ok', 'miss'} <= {s for s, _ in statuses}


def test_global_search_matches_the_reference(sequences: dict) -> None:
    from needle_tracking.detection import global_search

    for frames in sequences.values():
        for img, truth in frames[::10]:
            for kw in ({}, {'around': truth or (320.0, 240.0), 'half_window': 90.0}):
                assert global_search(img, 21, 4, candidates=5, **kw) == \
                    _ref_global_search(img, 21, 4, candidates=5, **kw)
