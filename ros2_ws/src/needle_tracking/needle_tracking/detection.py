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

import bisect
from dataclasses import dataclass
import functools
import math
from typing import Optional

import cv2
import numpy as np

_LEVELS = np.arange(256, dtype=np.float64)  # the gray levels of a uint8 histogram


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
    return _isodata_hist(_histogram(img), tol, max_iter)


def _isodata_hist(hist: np.ndarray, tol: float = 0.5, max_iter: int = 64) -> float:
    """``isodata_threshold`` from the image's gray-level histogram (float64 counts)."""
    # exact integer counts and moments (float64), read as Python floats in the scalar loop
    csum = hist.cumsum()
    cmom = (hist * _LEVELS).cumsum()
    total, mom = float(csum[-1]), float(cmom[-1])
    t = mom / max(total, 1.0)
    for _ in range(max_iter):
        k = int(math.floor(t))
        n_lo, m_lo = float(csum[k]), float(cmom[k])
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
    # (on 8-bit input into 16-bit integers: the same counts, exact, in 2/3 of the time)
    area = cv2.filter2D(binary.astype(np.uint8), cv2.CV_16S, mask,
                        borderType=cv2.BORDER_CONSTANT)
    return area.astype(np.float32) * binary


def _histogram(img: np.ndarray) -> np.ndarray:
    """Counts of the 256 gray levels of a uint8 array (float64, exact)."""
    if img.ndim == 2:
        return cv2.calcHist([img], [0], None, [256], [0, 256]).ravel().astype(np.float64)
    return np.bincount(img.ravel(), minlength=256).astype(np.float64)


def _median_cum(cum: list, size: int) -> float:
    """Median (lower) of ``size`` integer values from their cumulative histogram ``cum``."""
    return float(bisect.bisect_left(cum, (size + 1) // 2))


def _mad_cum(cum: list, size: int, center: int) -> float:
    """
    Median (lower) of ``|value - center|`` from the cumulative uint8 histogram ``cum``.

    The smallest k with at least half the values in [center - k, center + k]: the median of
    the distances, as from their own histogram.
    """
    half = (size + 1) // 2
    top = len(cum) - 1
    for k in range(top + 1):
        inside = cum[min(center + k, top)] - (cum[center - k - 1] if center - k > 0 else 0)
        if inside >= half:
            return float(k)
    return float(top)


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
    energy = float(((tpl - tpl.mean()) ** 2).sum()) + 1e-6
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

    # The table padded with inf to every displacement within +-reach of the start (those the
    # region clipped at the image border has no SSD for), flattened: displacement (du, dv) is
    # at (dv - sv + reach) * side + du - su + reach, and each step below is one lookup.
    th, tw = table.shape
    side = 2 * reach + 1
    costs = np.full((side, side), np.inf)
    costs[cv0 - rv0:cv0 - rv0 + th, cu0 - ru0:cu0 - ru0 + tw] = table
    costs = costs.ravel()
    stride = np.array([1, side])
    best = reach * side + reach
    best_cost = float(costs[best])
    s = s0
    while True:
        # ``points`` random neighbours (du, dv) within +-s of the current centre; keep the
        # minimum.
        cand = rng.integers(-s, s + 1, size=(points, 2)).dot(stride) + best
        c = costs[cand]
        j = int(c.argmin())
        if c[j] < best_cost:
            best, best_cost = int(cand[j]), float(c[j])
        if s == 1:
            break
        s //= 2
    dv, du = divmod(best, side)
    return (du - reach + su, dv - reach + sv), best_cost / energy


def roi_origin(center: tuple[float, float], shape: tuple[int, int],
               roi_size: int) -> tuple[int, int]:
    """Top-left corner (u0, v0) px of the ``roi_size`` square ROI centred on ``center``."""
    n = roi_size
    h, w = shape
    u0 = int(round(center[0])) - n // 2
    v0 = int(round(center[1])) - n // 2
    return min(max(u0, 0), w - n), min(max(v0, 0), h - n)


def _median_blur(img: np.ndarray, ksize: int) -> np.ndarray:
    """
    ``cv2.medianBlur(img, ksize)`` of a uint8 image (``img`` itself for ksize 1).

    For ksize 5 OpenCV takes a histogram method for uint8 and a sorting network for uint16,
    the latter about twice as fast on a ROI: the same medians (and replicated border).
    """
    if ksize == 1:
        return img
    if ksize == 5:
        return cv2.medianBlur(img.astype(np.uint16), 5).astype(np.uint8)
    return cv2.medianBlur(img, ksize)


#: the sectors around the circle ``circle_support`` takes its median over (tested 6 .. 12)
SUPPORT_SECTORS = 8

#: the width of ``circle_support``'s bands, in radii (at least 1.5 px; tested 0.15 .. 0.4)
SUPPORT_BAND = 0.25


@functools.lru_cache(maxsize=64)
def _support_masks(diameter_px: float, frac_u: int, frac_v: int, sectors: int, band: float
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """Sector labels of the bands just inside / outside the circle, centre at frac / 4 px."""
    r = 0.5 * float(diameter_px)
    w = max(1.5, band * r)  # the bands' width
    h = int(math.ceil(r + w)) + 1
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    xx -= frac_u / 4.0
    yy -= frac_v / 4.0
    d = np.hypot(xx, yy)
    sector = np.clip(((np.arctan2(xx, -yy) + math.pi) / (2.0 * math.pi)
                      * sectors).astype(np.int64), 0, sectors - 1)
    inner = np.where((d >= r - w) & (d < r - 0.5), sector, -1)
    outer = np.where((d > r + 0.5) & (d <= r + w), sector, -1)
    inner.flags.writeable = False
    outer.flags.writeable = False
    return inner, outer, h


def circle_support(filt: np.ndarray, u: float, v: float, diameter_px: float) -> float:
    """
    How well the image supports a filled disc of the known diameter centred at (u, v).

    The disc's edge: per each of ``SUPPORT_SECTORS`` sectors around the circle, the mean gray
    level of a band just inside the circle minus that of a band just outside (``SUPPORT_BAND``
    radii wide, at least 1.5 px), and the median over the sectors (gray levels; to compare
    two centres in the same image).  A disc centred on a needle-sized blob has its edge all
    round; a disc pulled onto a bright structure next to the needle has it on that side only
    (and none where its edge crosses the needle).  The median ignores the few sectors where
    clutter touches the needle.  -inf when the bands leave the image.
    """
    iu, iv = int(math.floor(u)), int(math.floor(v))
    fu, fv = int((u - iu) * 4.0), int((v - iv) * 4.0)
    inner, outer, h = _support_masks(float(diameter_px), fu, fv, SUPPORT_SECTORS, SUPPORT_BAND)
    rows, cols = filt.shape
    if iu - h < 0 or iv - h < 0 or iu + h + 1 > cols or iv + h + 1 > rows:
        return -math.inf
    win = filt[iv - h:iv + h + 1, iu - h:iu + h + 1].astype(np.float64)
    diffs = []
    for band in (inner, outer):
        lab = band.ravel()
        keep = lab >= 0
        cnt = np.bincount(lab[keep], minlength=SUPPORT_SECTORS)
        tot = np.bincount(lab[keep], weights=win.ravel()[keep], minlength=SUPPORT_SECTORS)
        diffs.append(tot / np.maximum(cnt, 1))
    return float(np.median(diffs[0] - diffs[1]))


#: the ties of the USAN maximum within this fraction of the mask diameter of the one nearest
#: the prediction make its plateau, whose lateral centre is the nucleus (``detect_needle``)
PLATEAU_FRACTION = 0.3

#: two nuclei whose refined centres lie farther apart than this fraction of the mask diameter
#: disagree (``detect_needle``: the circle support chooses)
NUCLEUS_AGREE = 0.05


def _refine(area: np.ndarray, amax: float, binary: np.ndarray, filt: np.ndarray, thr: float,
            intensity_weighted: bool, nu: int, nv: int, r: float, n: int, subpixel: str
            ) -> tuple[int, int, float, float]:
    """
    Sub-pixel refinement of the integer nucleus (nu, nv): (nu, nv, u, v), ROI px.

    Two estimates:
    (a) the peak of the USAN map: centroid of (area - 0.9 max) in a 7x7 window; it depends on
        the blob's outline only, not on the brightness inside (a brighter upper wall);
    (b) the centroid of the thresholded pixels inside the mask (weighted by gray level above
        the threshold ``thr`` if ``intensity_weighted``, else the binary shape), the mask
        following the centroid (3 steps).
    ``subpixel`` = 'usan' (a), 'centroid' (b), or 'mean' of both (the default: lowest error on
    both simulators, scripts/eval_tracker.py).  Pixel coordinates are a row (xx) and a column
    (yy) broadcast against the windows: the same values, products and sums as full
    coordinate grids.
    """
    pu, pv = float(nu), float(nv)
    if subpixel != 'centroid':
        a0v, a0u = max(0, nv - 3), max(0, nu - 3)
        win = area[a0v:nv + 4, a0u:nu + 4]
        wgt = np.maximum(win - 0.9 * amax, 0.0)
        sw = float(wgt.sum())
        if sw > 0:
            pu = a0u + float((wgt * np.arange(win.shape[1])[None, :]).sum() / sw)
            pv = a0v + float((wgt * np.arange(win.shape[0])[:, None]).sum() / sw)
    fu, fv = float(nu), float(nv)
    if subpixel != 'usan':
        lo_u, hi_u = max(0, nu - int(r) - 3), min(n, nu + int(r) + 4)
        lo_v, hi_v = max(0, nv - int(r) - 3), min(n, nv + int(r) + 4)
        xx = np.arange(lo_u, hi_u, dtype=np.float32)[None, :]
        yy = np.arange(lo_v, hi_v, dtype=np.float32)[:, None]
        wwin = binary[lo_v:hi_v, lo_u:hi_u]
        if intensity_weighted:
            wwin = wwin * (filt[lo_v:hi_v, lo_u:hi_u].astype(np.float32) - thr)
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
    return nu, nv, fu, fv


def detect_needle(frame: np.ndarray, center: tuple[float, float], roi_size: int,
                  mask: np.ndarray, median_ksize: int = 5, subpixel: str = 'mean',
                  intensity_weighted: bool = True, figures: bool = True,
                  filt: Optional[np.ndarray] = None) -> Optional[Detection]:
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
    figures : bool
        Also compute the figures ``detection_confidence`` scores (contrast, ring and tail
        excess); without them they are NaN (the tracker measures its own evidence, issue 26).
    filt : ndarray, optional
        The ROI already median-filtered with ``median_ksize`` (the caller's; not filtered
        again).

    Returns
    -------
    Detection or None
        None when the ROI holds no bright pixel.

    """
    n = roi_size
    u0, v0 = roi_origin(center, frame.shape, n)
    if filt is None:
        filt = _median_blur(frame[v0:v0 + n, u0:u0 + n], median_ksize)
    elif filt.shape != (n, n):
        raise ValueError(f'detect_needle: filt must be the {n}x{n} ROI, got {filt.shape}')
    hist_roi = _histogram(filt)
    thr = _isodata_hist(hist_roi)
    binary = (filt > thr).astype(np.float32)
    area = susan_usan_area(binary, mask)
    amax = float(area.max())
    if amax <= 0.0:
        return None
    # Nucleus: maximum USAN.  The thresholded echo (blurred edge, comet tail) is wider than
    # the mask, so the maximum is a plateau of (near-)ties.  The tie nearest the prediction
    # lies on the side the needle came from (its last centre), and the refinement below moves
    # it only part of the way back: the centre trailed a needle moving sideways by about
    # 0.55 px at any speed (docs/needle_tracking.md, session 6).  So the nucleus is the tie
    # at the lateral centre of that tie's plateau: the mean column of the ties within
    # PLATEAU_FRACTION of a diameter of it, in its row.  Laterally the echo is symmetric (the
    # beam is); axially it is not (the brighter upper wall, the comet tail below), so the
    # plateau's axial centre is not the needle's and the row stays the one nearest the
    # prediction.  Where a bright structure touches the needle the plateau reaches onto it:
    # when the two nuclei's refined centres disagree by more than NUCLEUS_AGREE of a diameter
    # (twice the trailing), the one whose circle the image's edge supports better is taken.
    cand_v, cand_u = np.divmod((area >= amax - 0.5).ravel().nonzero()[0], n)
    cu, cv = center[0] - u0, center[1] - v0
    j = int(((cand_u - cu) ** 2 + (cand_v - cv) ** 2).argmin()) if cand_v.size > 1 else 0
    r = mask.shape[0] / 2.0  # the mask diameter / 2
    mask_area = float(mask.sum())
    refine = functools.partial(_refine, area, amax, binary, filt, thr, intensity_weighted,
                               r=r, n=n, subpixel=subpixel)
    first = refine(int(cand_u[j]), int(cand_v[j]))
    best = first
    if cand_v.size > 1:
        rm = PLATEAU_FRACTION * mask.shape[0]
        same = (cand_u - cand_u[j]) ** 2 + (cand_v - cand_v[j]) ** 2 <= rm * rm
        mu = float(cand_u[same].mean())
        k = int(np.where(same, (cand_u - mu) ** 2 + (cand_v - cand_v[j]) ** 2, np.inf).argmin())
        if k != j:
            mid = refine(int(cand_u[k]), int(cand_v[k]))
            best = mid
            if (math.hypot(mid[2] - first[2], mid[3] - first[3])
                    > NUCLEUS_AGREE * mask.shape[0]
                    and circle_support(filt, first[2], first[3], mask.shape[0])
                    > circle_support(filt, mid[2], mid[3], mask.shape[0])):
                best = first
    nu, nv, fu, fv = best
    lo_u, hi_u = max(0, nu - int(r) - 3), min(n, nu + int(r) + 4)
    lo_v, hi_v = max(0, nv - int(r) - 3), min(n, nv + int(r) + 4)
    xx = np.arange(lo_u, hi_u, dtype=np.float32)[None, :]
    yy = np.arange(lo_v, hi_v, dtype=np.float32)[:, None]
    bwin = binary[lo_v:hi_v, lo_u:hi_u]
    disc = (xx - fu) ** 2 + (yy - fv) ** 2 <= r * r
    fill = min(1.0, float((bwin * disc).sum()) / mask_area)
    if not figures:
        return Detection(u=fu + u0, v=fv + v0, nucleus=(nu + u0, nv + v0), fill=fill,
                         contrast=math.nan, threshold=thr, ring_excess=math.nan,
                         tail_excess=math.nan)
    # Contrast: needle vs ROI background (outside a 2r-radius disc) in robust units (median
    # and MAD), so a bright structure elsewhere in the ROI does not mask the needle.
    disc_px = filt[lo_v:hi_v, lo_u:hi_u][disc]  # mean: exact integer sum / count
    inner = int(disc_px.sum(dtype=np.int64)) / disc_px.size if disc_px.size else math.nan
    # Offsets from the centroid (float64, a row and a column) and their squared distances;
    # every pixel within 2.5r lies in the box around the centroid, those outside are beyond
    # 2.5r: the background and far histograms are the ROI's minus the box's pixels nearer.
    du = np.arange(n) - fu
    dv = np.arange(n) - fv
    reach = 2.5 * r + 2.0
    bu0, bu1 = max(0, int(fu - reach)), min(n, int(fu + reach) + 1)
    bv0, bv1 = max(0, int(fv - reach)), min(n, int(fv + reach) + 1)
    rr2 = du[None, bu0:bu1] ** 2 + dv[bv0:bv1, None] ** 2
    fbox = filt[bv0:bv1, bu0:bu1]
    near = fbox[rr2 <= (2.0 * r) ** 2]  # the complement of the background rr2 > (2r)^2
    if n * n - near.size >= 16:
        cum, size = (hist_roi - _histogram(near)).cumsum().tolist(), n * n - near.size
    else:
        cum, size = hist_roi.cumsum().tolist(), n * n
    bg_med = _median_cum(cum, size)
    bg_sigma = 1.4826 * _mad_cum(cum, size, int(bg_med))
    contrast = (inner - bg_med) / (bg_sigma + 1.0)
    # Shape: mean gray level of a ring 1.5r..1.9r around the centroid, in 45-degree sectors,
    # above the background beyond 2.5r, relative to the needle's own contrast.  An elongated
    # blob (tissue boundary, clutter) brightens two opposite sectors; a needle with clutter
    # touching one side does not.  The vertical pair is skipped: the comet tail is below.
    near = fbox[rr2 < (2.5 * r) ** 2]  # the complement of far, rr2 >= (2.5r)^2
    far_mean = (_median_cum((hist_roi - _histogram(near)).cumsum().tolist(), n * n - near.size)
                if near.size < n * n else bg_med)
    scale = max(inner - far_mean, 1.0)
    # the sector of each ring pixel, in row-major order
    ring = ((rr2 >= (1.5 * r) ** 2) & (rr2 < (1.9 * r) ** 2)).ravel().nonzero()[0]
    ring_v, ring_u = np.divmod(ring, bu1 - bu0)
    sector = (np.rint(np.arctan2(dv[bv0 + ring_v], du[bu0 + ring_u]) / (math.pi / 4.0))
              .astype(int)) % 8
    cnt = np.bincount(sector, minlength=8)
    tot = np.bincount(sector, weights=fbox.ravel()[ring].astype(np.float64), minlength=8)
    excess = [(tot[k] / cnt[k] - far_mean) / scale if cnt[k] else 0.0 for k in range(8)]
    ring_excess = max(min(excess[0], excess[4]), min(excess[1], excess[5]),
                      min(excess[3], excess[7]))
    # Comet tail: the reverberation echoes below the needle (rows r+2 .. 3r under the
    # centroid, within 0.7r of its column), above the same rows beside it (1.2r..2.2r off
    # the column), relative to the needle's contrast.  The offsets increase along the rows
    # and columns, so these are blocks, found by bisection (the same comparisons), and their
    # means are exact integer sums / counts.
    r0, r1 = int(dv.searchsorted(r + 2.0, 'right')), int(dv.searchsorted(3.0 * r, 'left'))
    t0, c00, c10 = du.searchsorted([-0.7 * r, -2.2 * r, 1.2 * r], 'right').tolist()  # > bound
    t1, c01, c11 = du.searchsorted([0.7 * r, -1.2 * r, 2.2 * r], 'left').tolist()  # < bound
    cols = [(c00, c01), (c10, c11)]
    side_n = sum(max(0, c1 - c0) for c0, c1 in cols)
    tail_excess = 0.0
    if r1 > r0 and t1 > t0 and side_n:
        tail_mean = cv2.sumElems(filt[r0:r1, t0:t1])[0] / ((r1 - r0) * (t1 - t0))
        side_sum = sum(cv2.sumElems(filt[r0:r1, c0:c1])[0] for c0, c1 in cols if c1 > c0)
        tail_excess = (tail_mean - side_sum / ((r1 - r0) * side_n)) / scale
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


@functools.lru_cache(maxsize=16)
def centre_surround_kernel(radius_px: float, inner: float, ring_from: float,
                           ring_to: float) -> np.ndarray:
    """
    A zero-mean disc-minus-ring kernel (read-only, cached).

    The disc of ``inner`` radii minus the ring from ``ring_from`` to ``ring_to`` radii, each
    normalised to unit sum, on a square of odd side 2 ceil(``ring_to`` r) + 1.
    """
    r = radius_px
    k = int(math.ceil(ring_to * r)) * 2 + 1
    c = k // 2
    yy, xx = np.mgrid[0:k, 0:k]
    d2 = (xx - c) ** 2 + (yy - c) ** 2
    disc = (d2 <= (inner * r) ** 2).astype(np.float32)
    ring = ((d2 > (ring_from * r) ** 2) & (d2 <= (ring_to * r) ** 2)).astype(np.float32)
    kern = disc / disc.sum() - ring / max(ring.sum(), 1.0)
    kern.flags.writeable = False
    return kern


def search_window(shape: tuple[int, ...], around: Optional[tuple[float, float]],
                  half_window: Optional[float]) -> tuple[int, int, int, int]:
    """
    The window (u0, v0, u1, v1) px a search looks in, u1 and v1 exclusive.

    The whole frame, or the square of ``half_window`` px around ``around`` (u, v) clipped to it.
    """
    h, w = shape[:2]
    if around is None or half_window is None:
        return 0, 0, w, h
    return (max(0, int(around[0] - half_window)), max(0, int(around[1] - half_window)),
            min(w, int(around[0] + half_window) + 1), min(h, int(around[1] + half_window) + 1))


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
    u0, v0, u1, v1 = search_window(frame.shape, around, half_window)
    if u1 - u0 < 2 * f or v1 - v0 < 2 * f:
        return []
    sub = frame[v0:v1, u0:u1]
    small = cv2.resize(sub, ((u1 - u0) // f, (v1 - v0) // f),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    # the disc minus the ring from 1.3 to 2 radii
    kern = centre_surround_kernel(mask_diameter_px / (2.0 * f), 1.0, 1.3, 2.0)
    k = kern.shape[0]
    resp = cv2.filter2D(small, cv2.CV_32F, kern, borderType=cv2.BORDER_REPLICATE)
    # Local maxima (non-maximum suppression over a needle diameter), best first.
    peaks = (resp >= cv2.dilate(resp, np.ones((k, k), np.uint8))) & (resp > 0)
    pv, pu = np.nonzero(peaks)
    order = np.argsort(-resp[pv, pu])[:max(1, candidates)]
    return [(u0 + (pu[i] + 0.5) * f - 0.5, v0 + (pv[i] + 0.5) * f - 0.5) for i in order]
