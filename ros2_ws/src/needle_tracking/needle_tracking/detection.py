"""
Image primitives of the needle tracker (Khadem et al. 2016, Sec. 5): ROS-free, stateless.

The pieces Algorithm 5.1 is built from, each a function of images and explicit settings (the
state machine that chains them frame to frame is ``needle_tracking.tracker``):

- ``detect_needle``, the ROI pipeline (steps 2-3): median filtering and iterative (isodata,
  ``isodata_threshold``) thresholding separate the needle from the speckle; SUSAN with a
  circular mask (``disc_mask``, about the needle's 1.27 mm): for a binary image the USAN area
  of a bright nucleus is the number of bright pixels under the mask centred on it, i.e. the
  convolution of the binary ROI with the disc mask, computed for every nucleus at once
  (``susan_usan_area``).  The nucleus of maximum USAN is the centroid of the biggest
  needle-sized blob, which rejects the thin comet-tail echoes below it.  The integer nucleus
  is refined to sub-pixel: the mean of the USAN map's peak (centroid of its top 10 % in a 7x7
  window) and of the gray-weighted centroid of the thresholded pixels inside the mask
  (iterated, the mask following the centroid).  The ``Detection`` also carries the figures
  the confidence is built from (blob fill, contrast, ring and comet-tail excess).
- ``detection_confidence``: a confidence in [0, 1] from those figures and the SSD match.
- ``fast_ssd_search`` (step 4): the SSD motion vector of a template between two frames with
  the paper's fast search (random neighbours, step halved until 1).
- ``global_search``: a matched filter of the disc on a downsampled image (first frame,
  re-acquisition), the candidates the state machine confirms with the ROI pipeline.
- ``roi_origin``: where a ROI centred on a point lies, clamped inside the image.
"""

from dataclasses import dataclass
import math
from typing import Optional

import cv2
import numpy as np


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


def roi_origin(center: tuple[float, float], shape: tuple[int, int],
               roi_size: int) -> tuple[int, int]:
    """Top-left corner (u0, v0) px of the ``roi_size`` square ROI centred on ``center``."""
    n = roi_size
    h, w = shape
    u0 = int(round(center[0])) - n // 2
    v0 = int(round(center[1])) - n // 2
    return min(max(u0, 0), w - n), min(max(v0, 0), h - n)


def detect_needle(frame: np.ndarray, center: tuple[float, float], roi_size: int,
                  mask: np.ndarray, median_ksize: int = 5, subpixel: str = 'mean',
                  intensity_weighted: bool = True) -> Optional[Detection]:
    """
    Run median filter, isodata threshold and SUSAN in the ROI around ``center``.

    Parameters
    ----------
    frame : ndarray, uint8, shape (H, W)
        The image, H and W >= roi_size.
    center : (float, float)
        ROI centre (u, v) px; the ROI is clamped inside the image.
    roi_size : int
        Side of the square ROI (px).
    mask : ndarray, float32, shape (d, d)
        The SUSAN circular mask (``disc_mask(d)``, d the needle diameter in px).
    median_ksize : int
        Median filter aperture (odd, 1 = none).
    subpixel : str
        Sub-pixel refinement: 'usan' (USAN-map peak), 'centroid', or 'mean' of both.
    intensity_weighted : bool
        Sub-pixel centroid weighted by gray level above the threshold (else binary shape).

    Returns
    -------
    Detection or None
        None when the ROI holds no bright pixel.

    """
    n = roi_size
    u0, v0 = roi_origin(center, frame.shape, n)
    roi = frame[v0:v0 + n, u0:u0 + n]
    filt = cv2.medianBlur(roi, median_ksize) if median_ksize > 1 else roi
    thr = isodata_threshold(filt)
    binary = (filt > thr).astype(np.float32)
    area = susan_usan_area(binary, mask)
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
    r = mask.shape[0] / 2.0  # the mask diameter / 2
    mask_area = float(mask.sum())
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
        fu, fv = pu, pv
    elif subpixel == 'mean':
        fu, fv = 0.5 * (fu + pu), 0.5 * (fv + pv)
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


def detection_confidence(det: Detection, ssd_norm: float = 0.0, shape: bool = False,
                         tail: bool = True) -> float:
    """
    Confidence in [0, 1] from the blob fill, the contrast and the SSD match quality.

    With ``shape`` (re-acquisition, no track to follow) also from the roundness (a blob
    elongated across the ring around the disc scores 0) and, if ``tail``, from the comet tail
    below it (round clutter has none).  While tracking, the needle may lie on a bright tissue
    boundary, so these terms are left out there.
    """
    fill = min(1.0, max(0.0, (det.fill - 0.8) / 0.13))
    contrast = min(1.0, max(0.0, (det.contrast - 1.5) / 2.5))
    roundness = 1.0
    if shape:
        roundness = min(1.0, max(0.0, 1.0 - (det.ring_excess - 0.25) / 0.15))
        if tail:
            roundness *= min(1.0, max(0.0, (det.tail_excess - 0.1) / 0.12))
    match = 1.0 / (1.0 + max(0.0, ssd_norm)) if math.isfinite(ssd_norm) else 0.0
    return float(fill * contrast * roundness * (0.7 + 0.3 * match))


def global_search(frame: np.ndarray, mask_diameter_px: int, downsample: int = 4,
                  around: Optional[tuple[float, float]] = None,
                  half_window: Optional[float] = None,
                  candidates: int = 1) -> list[tuple[float, float]]:
    """
    Find the best disc-like blobs by a matched filter on a downsampled frame.

    The kernel is centre-surround and zero-mean: the disc minus a ring around it.

    Parameters
    ----------
    frame : ndarray, uint8, shape (H, W)
        The image.
    mask_diameter_px : int
        Diameter of the disc (px), about the needle's outer diameter.
    downsample : int
        Downsampling factor of the search.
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
