"""
Needle cross-section tracker in 2D transverse ultrasound images (Khadem et al. 2016, Alg. 5.1).

ROS-free core.  Per frame, restricted to a ``roi_size`` square ROI (default 75 px):

1. the ROI is centred on the position predicted from the previous frame (step 1 in the first
   frame: a given pixel, the paper's manual selection, or a global search);
2. median filtering and iterative (isodata) thresholding separate the needle from the speckle;
3. SUSAN with a circular mask of ``mask_diameter_px`` (21 px, the needle's 1.27 mm): for a
   binary image the USAN area of a bright nucleus is the number of bright pixels under the
   mask centred on it, i.e. the convolution of the binary ROI with the disc mask, computed for
   every nucleus at once with ``cv2.filter2D``.  The nucleus of maximum USAN is the centroid
   of the biggest needle-sized blob, which rejects the thin comet-tail echoes below it.  The
   integer nucleus is refined to sub-pixel: the mean of the USAN map's peak (centroid of its
   top 10 % in a 7x7 window) and of the gray-weighted centroid of the thresholded pixels
   inside the mask (iterated, the mask following the centroid);
4. the SSD motion vector of a 20x20 template between the previous and the current frame, with
   the paper's fast search (16 random neighbours, step halved until 1), extrapolates the ROI
   to the next frame.

Each frame gets a confidence in [0, 1] (blob fill of the disc, contrast to the background, SSD
match quality).  A frame is a *miss* when it is blank, the confidence is below
``min_confidence`` or the centroid jumps more than ``max_jump_px`` per frame; after
``lost_after`` consecutive misses (or at once for a blank ROI when not yet initialised) the
track is *lost* and every following frame runs a global search (a matched filter of the disc
on a downsampled image, in a window around the last position that grows with the time lost),
confirmed by the ROI pipeline, before tracking resumes.
"""

from dataclasses import dataclass
import math
from typing import Optional

import cv2
import numpy as np

STATUS_OK = 'ok'
STATUS_MISS = 'miss'
STATUS_LOST = 'lost'


@dataclass(frozen=True)
class TrackerConfig:
    """
    Tracker parameters (pixels and frames; see the module docstring).

    Attributes
    ----------
    roi_size : int
        Side of the square ROI (px), odd or even, >= mask_diameter_px + 4.
    mask_diameter_px : int
        Diameter of the SUSAN circular mask (px), about the needle's outer diameter.
    median_ksize : int
        Median filter aperture (odd, 1 = none).
    template_size : int
        Side of the SSD template (px).
    search_step : int
        First step of the fast SSD search (px), halved until 1.
    search_points : int
        Random neighbours evaluated per step.
    min_confidence : float
        Below it a frame is a miss.
    reacquire_confidence : float
        Confidence needed to resume after the track was lost.
    lost_after : int
        Consecutive misses that declare the track lost.
    max_jump_px : float
        Largest physically plausible centroid motion (px per frame).
    blank_std : float
        A ROI (or frame) whose gray-level standard deviation is below this is blank.
    reacquire_window_px : float
        Half-size of the first re-acquisition window; grows by the same amount per lost frame.
    downsample : int
        Downsampling factor of the global matched-filter search.
    reacquire_candidates : int
        Local maxima of the global search checked by the ROI pipeline.
    reacquire_tail : bool
        Re-acquire only a blob with a comet tail below it (the needle's reverberation).
    validate_after : int
        Frames a track may look unlike a needle before a global search checks it (0 = never).
    intensity_weighted : bool
        Sub-pixel centroid weighted by gray level above the threshold (else binary shape).
    subpixel : str
        Sub-pixel refinement: 'usan' (USAN-map peak), 'centroid', or 'mean' of both.
    seed : int
        Seed of the fast search's random neighbours (deterministic runs).

    """

    roi_size: int = 75
    mask_diameter_px: int = 21
    median_ksize: int = 5
    template_size: int = 20
    search_step: int = 8
    search_points: int = 16
    min_confidence: float = 0.2
    reacquire_confidence: float = 0.6
    lost_after: int = 3
    max_jump_px: float = 12.0
    blank_std: float = 2.0
    reacquire_window_px: float = 60.0
    downsample: int = 4
    reacquire_candidates: int = 5
    reacquire_tail: bool = True
    validate_after: int = 10
    intensity_weighted: bool = True
    subpixel: str = 'mean'
    seed: int = 0

    def __post_init__(self) -> None:
        if not 5 <= self.mask_diameter_px <= 101:
            raise ValueError(f'mask_diameter_px must be in [5, 101], got {self.mask_diameter_px}')
        if self.roi_size < self.mask_diameter_px + 4 or self.roi_size > 1001:
            raise ValueError(
                f'roi_size must be in [mask_diameter_px + 4, 1001], got {self.roi_size}')
        if self.median_ksize < 1 or self.median_ksize % 2 == 0 or self.median_ksize > 15:
            raise ValueError(f'median_ksize must be odd in [1, 15], got {self.median_ksize}')
        if not 4 <= self.template_size <= self.roi_size - 2:
            raise ValueError(f'template_size must be in [4, roi_size - 2], got '
                             f'{self.template_size}')
        if not 1 <= self.search_step <= 32:
            raise ValueError(f'search_step must be in [1, 32], got {self.search_step}')
        if not 1 <= self.search_points <= 256:
            raise ValueError(f'search_points must be in [1, 256], got {self.search_points}')
        for name in ('min_confidence', 'reacquire_confidence'):
            val = getattr(self, name)
            if not 0.0 <= val <= 1.0:
                raise ValueError(f'{name} must be in [0, 1], got {val}')
        if self.lost_after < 1:
            raise ValueError(f'lost_after must be >= 1, got {self.lost_after}')
        if not self.max_jump_px > 0.0 or not math.isfinite(self.max_jump_px):
            raise ValueError(f'max_jump_px must be finite and > 0, got {self.max_jump_px}')
        if not 0.0 <= self.blank_std < 255.0:
            raise ValueError(f'blank_std must be in [0, 255), got {self.blank_std}')
        if not self.reacquire_window_px > 0.0:
            raise ValueError(f'reacquire_window_px must be > 0, got {self.reacquire_window_px}')
        if self.validate_after < 0:
            raise ValueError(f'validate_after must be >= 0, got {self.validate_after}')
        if not 1 <= self.reacquire_candidates <= 50:
            raise ValueError(f'reacquire_candidates must be in [1, 50], got '
                             f'{self.reacquire_candidates}')
        if self.subpixel not in ('usan', 'centroid', 'mean'):
            raise ValueError(f"subpixel must be 'usan', 'centroid' or 'mean', got "
                             f'{self.subpixel!r}')
        if not 1 <= self.downsample <= 8:
            raise ValueError(f'downsample must be in [1, 8], got {self.downsample}')


@dataclass(frozen=True)
class TrackResult:
    """
    The tracker's output for one frame.

    Attributes
    ----------
    u, v : float
        Centroid of the needle cross-section (px, column and row); NaN unless status is 'ok'.
    confidence : float
        In [0, 1]; 0 when lost.
    status : str
        'ok' (tip found), 'miss' (this frame rejected, still tracking) or 'lost'.
    reason : str
        Why the frame was a miss or the track is lost ('' when ok; 'reacquired' on the frame
        that resumed tracking).
    roi : tuple of int
        (u0, v0, size) of the ROI used (top-left corner, px).

    """

    u: float
    v: float
    confidence: float
    status: str
    reason: str
    roi: tuple[int, int, int]

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


@dataclass(frozen=True)
class Detection:
    """Result of the ROI pipeline (steps 2-3): centroid in image px, confidence parts."""

    u: float
    v: float
    nucleus: tuple[int, int]
    fill: float
    contrast: float
    threshold: float
    ring_excess: float
    tail_excess: float


def disc_mask(diameter_px: int) -> np.ndarray:
    """
    Circular SUSAN mask.

    Returns
    -------
    ndarray, float32, shape (d, d)
        1 inside the circle of diameter ``diameter_px`` centred on the middle pixel, else 0.

    """
    d = int(diameter_px)
    c = (d - 1) / 2.0
    yy, xx = np.mgrid[0:d, 0:d]
    return ((xx - c) ** 2 + (yy - c) ** 2 <= (d / 2.0) ** 2).astype(np.float32)


def isodata_threshold(img: np.ndarray, tol: float = 0.5, max_iter: int = 64) -> float:
    """
    Compute the iterative (isodata / Ridler-Calvard) threshold of a uint8 image (Section 5).

    T starts at the mean; T <- mean of the two class means until T changes by < ``tol``.

    Parameters
    ----------
    img : ndarray, uint8, any shape
        The image (the median-filtered ROI).
    tol : float
        Convergence tolerance (gray levels).
    max_iter : int
        Iteration cap.

    Returns
    -------
    float
        The threshold; pixels > T are foreground.

    """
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


def susan_usan_area(binary: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """
    SUSAN USAN area of every bright nucleus of a binary image.

    For a binary image, the pixels "similar to the nucleus" under the circular mask are the
    bright ones, so the USAN area is the correlation of the image with the mask; dark nuclei
    get 0 (the needle is bright).

    Parameters
    ----------
    binary : ndarray, float32, shape (H, W)
        Thresholded ROI, values 0 or 1.
    mask : ndarray, float32, shape (d, d)
        Circular mask (``disc_mask``).

    Returns
    -------
    ndarray, float32, shape (H, W)
        Number of bright pixels under the mask centred on each bright pixel (0 elsewhere).

    """
    area = cv2.filter2D(binary, cv2.CV_32F, mask, borderType=cv2.BORDER_CONSTANT)
    return area * binary


def _median_u8(values: np.ndarray) -> float:
    """Median (lower) of non-negative integer values < 256 by histogram, O(n)."""
    counts = np.bincount(values.ravel(), minlength=256)
    return float(np.searchsorted(np.cumsum(counts), (values.size + 1) // 2))


def ssd(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of squared differences of two equal-shape patches, eq. (21)."""
    d = a.astype(np.float32) - b.astype(np.float32)
    return float(np.dot(d.ravel(), d.ravel()))


def fast_ssd_search(prev: np.ndarray, prev_center: tuple[int, int], cur: np.ndarray,
                    start: tuple[int, int], template_size: int, step: int, points: int,
                    rng: np.random.Generator) -> tuple[tuple[int, int], float]:
    """
    Paper's fast template search for the motion vector (Section 5).

    The ``template_size`` square of ``prev`` around ``prev_center`` is compared (SSD) with the
    same-size patch of ``cur`` centred on candidate displacements: ``points`` random
    neighbours within +-``step`` of the best so far, the step halved until it reaches 1.

    Parameters
    ----------
    prev : ndarray, shape (H, W)
        Previous image.
    prev_center : (int, int)
        (u, v) template centre in ``prev``.
    cur : ndarray, shape (H, W)
        Current image (same coordinates as ``prev``).
    start : (int, int)
        Initial displacement guess (du, dv) px.
    template_size : int
        Side of the square template (px).
    step : int
        First search step (px).
    points : int
        Random neighbours per step.
    rng : numpy.random.Generator
        Source of the random neighbours.

    Returns
    -------
    (du, dv), normalised_ssd
        Best displacement (px) and SSD / template energy about its mean (0 = perfect match;
        inf when no candidate fits in the images).

    """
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


class NeedleTracker:
    """
    Stateful tracker of Algorithm 5.1 (see the module docstring).

    Usage: ``tracker = NeedleTracker(config, init_uv=(u, v))`` (or ``init_uv=None`` for an
    automatic first-frame search), then ``result = tracker.update(frame)`` per uint8 frame.
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(),
                 init_uv: Optional[tuple[float, float]] = None) -> None:
        self.config = config
        self._mask = disc_mask(config.mask_diameter_px)
        self._mask_area = float(self._mask.sum())
        self._rng = np.random.default_rng(config.seed)
        self.reset(init_uv)

    def reset(self, init_uv: Optional[tuple[float, float]] = None) -> None:
        """Forget the track; start again at ``init_uv`` (px) or by a global search."""
        if init_uv is not None:
            u, v = float(init_uv[0]), float(init_uv[1])
            if not (math.isfinite(u) and math.isfinite(v)):
                raise ValueError(f'init_uv must be finite, got {init_uv}')
            self._pred: Optional[tuple[float, float]] = (u, v)
        else:
            self._pred = None
        self._last: Optional[tuple[float, float]] = None
        self._prev_img: Optional[np.ndarray] = None
        self._velocity = (0.0, 0.0)
        self._misses = 0
        self._lost = init_uv is None
        self._lost_frames = 0
        self._frames_since_ok = 0
        self._pending: Optional[tuple[float, float]] = None
        self._weak = 0
        self._ever_ok = False
        self.frame_index = -1

    @property
    def lost(self) -> bool:
        return self._lost

    # --- steps 2-3: the ROI pipeline -------------------------------------------------------

    def _roi_origin(self, center: tuple[float, float], shape: tuple[int, int]) -> tuple[int, int]:
        n = self.config.roi_size
        h, w = shape
        u0 = int(round(center[0])) - n // 2
        v0 = int(round(center[1])) - n // 2
        return min(max(u0, 0), w - n), min(max(v0, 0), h - n)

    def detect(self, frame: np.ndarray, center: tuple[float, float]) -> Optional[Detection]:
        """
        Run median filter, isodata threshold and SUSAN in the ROI around ``center``.

        Parameters
        ----------
        frame : ndarray, uint8, shape (H, W)
            The image.
        center : (float, float)
            ROI centre (u, v) px; the ROI is clamped inside the image.

        Returns
        -------
        Detection or None
            None when the ROI holds no bright pixel.

        """
        cfg = self.config
        n = cfg.roi_size
        u0, v0 = self._roi_origin(center, frame.shape)
        roi = frame[v0:v0 + n, u0:u0 + n]
        filt = cv2.medianBlur(roi, cfg.median_ksize) if cfg.median_ksize > 1 else roi
        thr = isodata_threshold(filt)
        binary = (filt > thr).astype(np.float32)
        area = susan_usan_area(binary, self._mask)
        amax = float(area.max())
        if amax <= 0.0:
            return None
        # Nucleus: maximum USAN; among (near-)ties the one closest to the prediction.
        cand = np.argwhere(area >= amax - 0.5)
        cu, cv = center[0] - u0, center[1] - v0
        j = int(np.argmin((cand[:, 1] - cu) ** 2 + (cand[:, 0] - cv) ** 2))
        nv, nu = int(cand[j, 0]), int(cand[j, 1])
        # Sub-pixel refinement of the integer nucleus, two estimates:
        # (a) the peak of the USAN map: centroid of (area - 0.9 max) in a 7x7 window; it depends
        #     on the blob's outline only, not on the brightness inside (a brighter upper wall);
        # (b) the centroid of the thresholded pixels inside the mask (weighted by gray level above
        #     the threshold if ``intensity_weighted``), the mask following the centroid.
        # ``subpixel`` = 'usan' (a), 'centroid' (b), or 'mean' of both (the default: lowest
        # error on both simulators, scripts/eval_tracker.py).
        r = cfg.mask_diameter_px / 2.0
        lo_u, hi_u = max(0, nu - int(r) - 3), min(n, nu + int(r) + 4)
        lo_v, hi_v = max(0, nv - int(r) - 3), min(n, nv + int(r) + 4)
        yy, xx = np.mgrid[lo_v:hi_v, lo_u:hi_u].astype(np.float32)
        bwin = binary[lo_v:hi_v, lo_u:hi_u]
        pu, pv = float(nu), float(nv)
        if cfg.subpixel != 'centroid':
            a0v, a0u = max(0, nv - 3), max(0, nu - 3)
            win = area[a0v:nv + 4, a0u:nu + 4]
            wgt = np.clip(win - 0.9 * amax, 0.0, None)
            sw = float(wgt.sum())
            if sw > 0:
                wy, wx = np.mgrid[0:win.shape[0], 0:win.shape[1]]
                pu = a0u + float((wgt * wx).sum() / sw)
                pv = a0v + float((wgt * wy).sum() / sw)
        fu, fv = float(nu), float(nv)
        if cfg.subpixel != 'usan':
            wwin = bwin * (filt[lo_v:hi_v, lo_u:hi_u].astype(np.float32) - thr) \
                if cfg.intensity_weighted else bwin
            for _ in range(3):
                inside = ((xx - fu) ** 2 + (yy - fv) ** 2 <= r * r) * wwin
                s = float(inside.sum())
                if s <= 0.0:
                    break
                fu = float((inside * xx).sum() / s)
                fv = float((inside * yy).sum() / s)
        if cfg.subpixel == 'usan':
            fu, fv = pu, pv
        elif cfg.subpixel == 'mean':
            fu, fv = 0.5 * (fu + pu), 0.5 * (fv + pv)
        disc = (xx - fu) ** 2 + (yy - fv) ** 2 <= r * r
        fill = min(1.0, float((bwin * disc).sum()) / self._mask_area)
        # Contrast: needle vs ROI background (outside a 2r-radius disc) in robust units (median
        # and MAD), so a bright structure elsewhere in the ROI does not mask the needle.
        inner = float(filt[lo_v:hi_v, lo_u:hi_u][disc].mean())
        gy, gx = np.ogrid[0:n, 0:n]
        bg_mask = (gx - fu) ** 2 + (gy - fv) ** 2 > (2.0 * r) ** 2
        bg = filt[bg_mask]
        if bg.size < 16:
            bg = filt.ravel()
        bg_med = _median_u8(bg)
        bg_sigma = 1.4826 * _median_u8(np.abs(bg.astype(np.int16) - int(bg_med)))
        contrast = (inner - bg_med) / (bg_sigma + 1.0)
        # Shape: mean gray level of a ring 1.5r..1.9r around the centroid, in 45-degree sectors,
        # above the background beyond 2.5r, relative to the needle's own contrast.  An elongated
        # blob (tissue boundary, clutter) brightens two opposite sectors; a needle with clutter
        # touching one side does not.  The vertical pair is skipped: the comet tail is below.
        du_, dv_ = gx - fu, gy - fv
        rr2 = du_ ** 2 + dv_ ** 2
        ring = (rr2 >= (1.5 * r) ** 2) & (rr2 < (1.9 * r) ** 2)
        far = rr2 >= (2.5 * r) ** 2
        far_mean = _median_u8(filt[far]) if far.any() else bg_med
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

    def confidence(self, det: Detection, ssd_norm: float = 0.0, shape: bool = False) -> float:
        """
        Confidence in [0, 1] from the blob fill, the contrast and the SSD match quality.

        With ``shape`` (re-acquisition, no track to follow) also from the roundness (a blob
        elongated across the ring around the disc scores 0) and, if ``reacquire_tail``, from the
        comet tail below it (round clutter has none).  While tracking, the needle may lie on a
        bright tissue boundary, so these terms are left out there.
        """
        fill = min(1.0, max(0.0, (det.fill - 0.8) / 0.13))
        contrast = min(1.0, max(0.0, (det.contrast - 1.5) / 2.5))
        roundness = 1.0
        if shape:
            roundness = min(1.0, max(0.0, 1.0 - (det.ring_excess - 0.25) / 0.15))
            if self.config.reacquire_tail:
                roundness *= min(1.0, max(0.0, (det.tail_excess - 0.1) / 0.12))
        match = 1.0 / (1.0 + max(0.0, ssd_norm)) if math.isfinite(ssd_norm) else 0.0
        return float(fill * contrast * roundness * (0.7 + 0.3 * match))

    # --- global search (first frame, re-acquisition) ----------------------------------------

    def global_search(self, frame: np.ndarray,
                      around: Optional[tuple[float, float]] = None,
                      half_window: Optional[float] = None,
                      candidates: int = 1) -> list[tuple[float, float]]:
        """
        Find the best disc-like blob by a matched filter on a downsampled frame.

        The kernel is centre-surround and zero-mean: the disc minus a ring around it.

        Parameters
        ----------
        frame : ndarray, uint8, shape (H, W)
            The image.
        around : (float, float), optional
            Centre (u, v) px of the search window; the whole frame when None.
        half_window : float, optional
            Half-size of the window (px).
        candidates : int
            Number of local maxima to return.

        Returns
        -------
        list of (u, v) px
            The strongest local maxima of the response, best first (empty if the window is
            empty).

        """
        cfg = self.config
        f = cfg.downsample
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
        r = cfg.mask_diameter_px / (2.0 * f)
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

    # --- per-frame update -------------------------------------------------------------------

    def _result(self, status: str, reason: str, roi: tuple[int, int, int],
                det: Optional[Detection] = None, conf: float = 0.0) -> TrackResult:
        if det is None or status != STATUS_OK:
            return TrackResult(math.nan, math.nan, 0.0 if status == STATUS_LOST else conf,
                               status, reason, roi)
        return TrackResult(det.u, det.v, conf, status, reason, roi)

    def _miss(self, reason: str, roi: tuple[int, int, int], conf: float) -> TrackResult:
        self._misses += 1
        self._frames_since_ok += 1
        self._velocity = (0.0, 0.0)
        if self._misses >= self.config.lost_after:
            self._lost = True
            self._lost_frames = 0
            self._weak = 0
            self._prev_img = None
            return self._result(STATUS_LOST, reason, roi)
        return self._result(STATUS_MISS, reason, roi, conf=conf)

    def _accept(self, frame: np.ndarray, det: Detection, conf: float, reason: str,
                roi: tuple[int, int, int], motion: Optional[tuple[float, float]]) -> TrackResult:
        if motion is None and self._last is not None and self._frames_since_ok == 0:
            motion = (det.u - self._last[0], det.v - self._last[1])
        self._velocity = motion if motion is not None else (0.0, 0.0)
        self._last = (det.u, det.v)
        self._pred = (det.u + self._velocity[0], det.v + self._velocity[1])
        self._prev_img = frame
        self._misses = 0
        self._frames_since_ok = 0
        self._lost = False
        self._ever_ok = True
        return self._result(STATUS_OK, reason, roi, det, conf)

    def update(self, frame: np.ndarray) -> TrackResult:
        """
        Process one frame.

        Parameters
        ----------
        frame : ndarray, uint8, shape (H, W)
            The image, H and W >= roi_size.

        Returns
        -------
        TrackResult

        """
        cfg = self.config
        if not isinstance(frame, np.ndarray) or frame.ndim != 2 or frame.dtype != np.uint8:
            raise ValueError('frame must be a 2-D uint8 array, got '
                             f'{getattr(frame, "dtype", type(frame))} '
                             f'shape {getattr(frame, "shape", None)}')
        h, w = frame.shape
        if h < cfg.roi_size or w < cfg.roi_size:
            raise ValueError(f'frame {w}x{h} is smaller than roi_size {cfg.roi_size}')
        self.frame_index += 1
        n = cfg.roi_size
        if self._lost:
            return self._reacquire(frame)
        assert self._pred is not None
        u0, v0 = self._roi_origin(self._pred, frame.shape)
        roi = (u0, v0, n)
        if float(frame[v0:v0 + n, u0:u0 + n].std()) < cfg.blank_std:
            return self._miss('blank', roi, 0.0)
        det = self.detect(frame, self._pred)
        if det is None:
            return self._miss('no bright blob in the ROI', roi, 0.0)
        motion = None
        ssd_norm = 0.0
        if self._prev_img is not None and self._last is not None:
            pc = (int(round(self._last[0])), int(round(self._last[1])))
            start = (int(round(self._velocity[0])), int(round(self._velocity[1])))
            d, ssd_norm = fast_ssd_search(self._prev_img, pc, frame, start, cfg.template_size,
                                          cfg.search_step, cfg.search_points, self._rng)
            if math.isfinite(ssd_norm) and ssd_norm < 1.0:
                motion = (float(d[0]), float(d[1]))
        conf = self.confidence(det, ssd_norm)
        if conf < cfg.min_confidence:
            return self._miss(f'low confidence {conf:.2f}', roi, conf)
        if self._last is not None:
            jump = math.hypot(det.u - self._last[0], det.v - self._last[1])
            if jump > cfg.max_jump_px * (1 + self._frames_since_ok):
                return self._miss(f'jump of {jump:.1f} px', roi, conf)
        if cfg.validate_after > 0:
            # Track validation: a track that has not looked like a needle (round, with a comet
            # tail) for validate_after frames, e.g. clutter taken while the needle was out of
            # view, is checked against a global search and moved to a clearly better candidate.
            now = self.confidence(det, ssd_norm, shape=True)
            # leaky count: a single needle-like frame does not clear a long unlike-needle run
            self._weak = self._weak + 1 if now < cfg.reacquire_confidence \
                else max(0, self._weak - 2)
            if self._weak >= cfg.validate_after:
                self._weak = 0
                alt, alt_conf = self._best_candidate(frame, None, None)
                if (alt is not None and alt_conf >= cfg.reacquire_confidence
                        and alt_conf > now + 0.2
                        and math.hypot(alt.u - det.u, alt.v - det.v) > cfg.mask_diameter_px):
                    self._frames_since_ok = 1  # no motion vector across the switch
                    u0, v0 = self._roi_origin((alt.u, alt.v), frame.shape)
                    return self._accept(frame, alt, alt_conf, 'switched', (u0, v0, n), None)
        return self._accept(frame, det, conf, '', roi, motion)

    def _best_candidate(self, frame: np.ndarray, around: Optional[tuple[float, float]],
                        half: Optional[float]) -> tuple[Optional[Detection], float]:
        """Global-search candidates through the ROI pipeline; the best by shape confidence."""
        best: Optional[Detection] = None
        conf = -1.0
        for cand in self.global_search(frame, around, half, self.config.reacquire_candidates):
            d = self.detect(frame, cand)
            if d is None:
                continue
            # Second pass centred on the detection, so the whole blob is inside the ROI.
            d = self.detect(frame, (d.u, d.v)) or d
            c = self.confidence(d, shape=True)
            if c > conf:
                best, conf = d, c
        return best, conf

    def _reacquire(self, frame: np.ndarray) -> TrackResult:
        cfg = self.config
        n = cfg.roi_size
        self._lost_frames += 1
        self._frames_since_ok += 1
        if float(frame.std()) < cfg.blank_std:
            return self._result(STATUS_LOST, 'blank frame', (0, 0, n))
        around = self._last if self._last is not None else self._pred
        half = None
        if around is not None:
            half = cfg.reacquire_window_px * self._lost_frames
        best, conf = self._best_candidate(frame, around, half)
        if best is None:
            return self._result(STATUS_LOST, 'no candidate', (0, 0, n))
        det = best
        u0, v0 = self._roi_origin((det.u, det.v), frame.shape)
        need = cfg.reacquire_confidence if self._ever_ok else cfg.min_confidence
        if conf < need:
            self._pending = None
            return self._result(STATUS_LOST, f'candidate confidence {conf:.2f}', (u0, v0, n))
        first = self._ever_ok is False
        near = (self._last is not None and math.hypot(det.u - self._last[0], det.v - self._last[1])
                <= cfg.max_jump_px * (1 + self._frames_since_ok))
        if not first and not near:
            # A far candidate must repeat on two consecutive frames (speckle rarely does).
            pend = self._pending
            self._pending = (det.u, det.v)
            if pend is None or math.hypot(det.u - pend[0], det.v - pend[1]) > 2 * cfg.max_jump_px:
                return self._result(STATUS_LOST, 'confirming candidate', (u0, v0, n))
        self._pending = None
        return self._accept(frame, det, conf, 'initialised' if first else 'reacquired',
                            (u0, v0, n), None)

