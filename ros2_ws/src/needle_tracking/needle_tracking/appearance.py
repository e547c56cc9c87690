"""
Needle appearance and image-relative evidence (issue 26): ROS-free, stateless.

Algorithm 5.1 finds the centroid of the biggest needle-sized bright blob.  That is the needle's
centre only when the echo is a filled disc.  Real needles also show a hollow ring (the lumen),
a bright upper arc (the specular upper wall) with or without a comet tail below, or a partial
arc; the bright part's centroid then lies up to a radius above the centre.  Every one of those
echoes lies on, or inside, the needle's circle, whose radius the operator knows (the needle
diameter).  So the centre is found by fitting the known circle:

- ``appearance_templates``: one template per appearance (filled disc, ring, upper arc, partial
  arc), each drawn around the needle's centre for the known diameter and blurred by a pixel;
- ``fit_centre``: the zero-mean normalised cross-correlation (``cv2.TM_CCOEFF_NORMED``) of
  each template with the median-filtered ROI, around the Algorithm 5.1 centroid; the best
  template and its peak (refined to sub-pixel by a parabola) give the appearance and the centre.
  NCC is invariant to the display gain and dynamic range (an offset and a scale of the gray
  levels), so no intensity constant enters;
- ``echo_contrast``: the echo's mean gray level above the median of an annulus of speckle
  around the needle (1.5 to 2.6 radii, the sector below left out for the comet tail), in units
  of the annulus's robust spread (1.4826 x MAD): a contrast measured in the same frame, the
  same whatever the gain, dynamic range or speckle brightness;
- ``contrast_search``: the global search of re-acquisition and initialisation: a centre-surround
  matched filter on a downsampled frame, its response divided by the local spread (so
  candidates are ranked by contrast in speckle units, not by gray level).
"""

from dataclasses import dataclass, replace
import functools
import math
from typing import Optional

import cv2
import numpy as np

from needle_tracking.detection import (  # noqa: F401  (circle_support: its old home)
    centre_surround_kernel,
    circle_support,
    search_window,
    SUPPORT_BAND,
    SUPPORT_SECTORS,
)

#: the appearances ``fit_centre`` chooses from, in template order
APPEARANCES = ('disc', 'ring', 'arc', 'partial_arc')

#: angular half-extent (deg from the top) of the arc templates
_ARC_HALF_DEG = {'arc': 90.0, 'partial_arc': 50.0}

#: the gray-level spread below which a region counts as flat (quantisation of 8-bit images)
SIGMA_FLOOR = 1.0


#: bright blobs that are not the needle, fitted next to its appearances: a smaller blob, wide
#: flat ellipses (calcification, speckle cluster) and a horizontal band (tissue boundary),
#: as (semi-axis u, semi-axis v) in radii (the band is as wide as the template)
ALTERNATIVES = {'small_blob': (0.5, 0.5), 'wide_blob': (1.6, 0.8), 'flat_blob': (1.1, 0.5),
                'band': (math.inf, 0.45)}


@dataclass(frozen=True)
class CentreFit:
    """
    The needle centre fitted to an appearance (px in the frame), and the fit's NCC.

    ``alt_score`` is the best NCC of a not-needle blob (``ALTERNATIVES``) at the same place,
    ``alt`` its name, both at half resolution like ``coarse_score``, the needle's.
    """

    u: float
    v: float
    appearance: str
    score: float
    alt_score: float = -1.0
    alt: str = ''
    coarse_score: float = -1.0

    @property
    def margin(self) -> float:
        """How much better the needle's appearance fits than any not-needle blob (NCC)."""
        return self.coarse_score - self.alt_score


def _radius(diameter_px: float) -> float:
    return 0.5 * float(diameter_px)


def template_half(diameter_px: float) -> int:
    """Half-size (px) of the appearance templates: the radius plus a margin of background."""
    r = _radius(diameter_px)
    return int(math.ceil(r + max(4.0, 0.5 * r)))


@functools.lru_cache(maxsize=16)
def appearance_templates(diameter_px: float) -> tuple[np.ndarray, ...]:
    """
    The templates of ``APPEARANCES`` for a needle of ``diameter_px``, centred (read-only).

    Returns
    -------
    tuple of ndarray, float32, shape (2h + 1, 2h + 1), h = ``template_half``
        Filled disc of the needle's radius r; a ring on the circle (Gaussian across it, sigma
        max(1, 0.12 r)); the ring's upper half (the arc); its upper 100 degrees (partial arc).
        Each is blurred by a Gaussian of 1 px.

    """
    r = _radius(diameter_px)
    h = template_half(diameter_px)
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    d = np.hypot(xx, yy)
    disc = np.clip(r + 0.5 - d, 0.0, 1.0)
    wall = max(1.0, 0.12 * r)
    ring = np.exp(-0.5 * ((d - r) / wall) ** 2)
    ang = np.degrees(np.abs(np.arctan2(xx, -yy)))  # 0 at the top, 180 at the bottom
    out = [disc, ring]
    for name in ('arc', 'partial_arc'):
        out.append(ring * np.clip((_ARC_HALF_DEG[name] - ang) / 10.0 + 0.5, 0.0, 1.0))
    return _blurred(out)


def _blurred(out: list) -> tuple[np.ndarray, ...]:
    blurred = []
    for t in out:
        t = cv2.GaussianBlur(t.astype(np.float32), (0, 0), 1.0)
        t.flags.writeable = False
        blurred.append(t)
    return tuple(blurred)


@functools.lru_cache(maxsize=16)
def alternative_templates(diameter_px: float) -> tuple[np.ndarray, ...]:
    """The not-needle templates of ``ALTERNATIVES`` (same size as the appearances)."""
    r = _radius(diameter_px)
    h = template_half(diameter_px)
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    out = []
    for au, av in ALTERNATIVES.values():
        e = (xx / (au * r)) ** 2 + (yy / (av * r)) ** 2 if math.isfinite(au) \
            else (yy / (av * r)) ** 2
        out.append((e <= 1.0).astype(np.float64))
    return _blurred(out)


def _parabola(m: float, lo: float, hi: float) -> float:
    """Sub-pixel offset of a peak from three samples (lo, m, hi), within +-0.5."""
    den = lo - 2.0 * m + hi
    if den >= 0.0:
        return 0.0
    return float(min(0.5, max(-0.5, 0.5 * (lo - hi) / den)))


def _ncc(region: np.ndarray, tpl: np.ndarray) -> np.ndarray:
    """``cv2.matchTemplate`` TM_CCOEFF_NORMED, NaN (a flat window) read as -1."""
    m = cv2.matchTemplate(region, tpl, cv2.TM_CCOEFF_NORMED)
    cv2.patchNaNs(m, -1.0)
    return m


def _score_maps(region: np.ndarray, tpls: tuple[np.ndarray, ...],
                names: tuple[str, ...]) -> list[tuple[str, np.ndarray]]:
    return [(name, _ncc(region, tpl)) for name, tpl in zip(APPEARANCES, tpls) if name in names]


def _flat(img: np.ndarray) -> bool:
    return float(cv2.meanStdDev(img)[1][0, 0]) < 1e-3


#: a fit above the best one (within the needle's column) is preferred when it scores at least
#: this fraction of the best: a comet tail is always below its needle (tested 0.7 .. 0.9)
TOPMOST_FRACTION = 0.8


def fit_centre(filt: np.ndarray, anchor: tuple[float, float], diameter_px: float,
               half_search: float, origin: tuple[int, int] = (0, 0),
               appearances: Optional[tuple[str, ...]] = None, above: bool = True
               ) -> Optional[CentreFit]:
    """
    Fit the needle's circle to the median-filtered ROI ``filt`` around ``anchor``.

    Coarse to fine: every template on the ROI downsampled by 2 over the search window, then
    the winning template at full resolution within +-2 px, its peak refined by a parabola.
    A comet tail is always below its needle: a fit above the best one, in the needle's
    column, that scores at least ``TOPMOST_FRACTION`` of it is taken instead (a bright tail
    can pass for a filled disc under a hollow or arc-shaped echo).

    Parameters
    ----------
    filt : ndarray, uint8, shape (H, W)
        The median-filtered ROI.
    anchor : (float, float)
        Where to search (u, v) px in ROI coordinates, e.g. the Algorithm 5.1 centroid.
    diameter_px : float
        The needle's outer diameter (px).
    half_search : float
        Centres within +-half_search px of the anchor (each axis) are tried, and up to one
        more diameter above it.
    origin : (int, int)
        The ROI's top-left (u0, v0) in the frame; added to the returned centre.
    appearances : tuple of str, optional
        The templates to try (default all of ``APPEARANCES``).
    above : bool
        Whether the search reaches a diameter above the anchor (the anchor may be on an
        upper wall's echo); False: within +-half_search only.

    Returns
    -------
    CentreFit or None
        None when the ROI is too small for a template or flat (no variance).

    """
    names = APPEARANCES if appearances is None else tuple(appearances)
    d = float(diameter_px)
    rows, cols = filt.shape
    # -- coarse: half resolution
    tpls2 = appearance_templates(0.5 * d)
    h2 = tpls2[0].shape[0] // 2
    s2 = int(math.ceil(0.5 * half_search))
    up2 = int(math.ceil(0.5 * d)) if above else 0
    au2, av2 = int(round(0.5 * anchor[0])), int(round(0.5 * anchor[1]))
    small = cv2.resize(filt, (cols // 2, rows // 2), interpolation=cv2.INTER_AREA)
    r2, c2 = small.shape
    cu0, cu1 = max(h2, au2 - s2), min(c2 - 1 - h2, au2 + s2)
    cv0, cv1 = max(h2, av2 - s2 - up2), min(r2 - 1 - h2, av2 + s2)
    if cu1 < cu0 or cv1 < cv0:
        return None
    region = small[cv0 - h2:cv1 + h2 + 1, cu0 - h2:cu1 + h2 + 1].astype(np.float32)
    if _flat(region):
        return None
    maps = _score_maps(region, tpls2, names)
    if not maps:
        return None
    # the best per map and overall
    peaks = []
    for name, m in maps:
        j = int(m.argmax())
        jv, ju = divmod(j, m.shape[1])
        peaks.append((float(m[jv, ju]), ju, jv, name, m))
    val, ju, jv, name, _ = max(peaks, key=lambda p: p[0])
    # topmost rule: a good fit above the best one, within the needle's column
    rr = 0.25 * d  # the radius at half resolution
    for _val, _u, _v, pname, m in peaks:
        lo_v = max(0, int(jv - 2.6 * rr))
        hi_v = int(jv - 1.2 * rr)
        if hi_v <= lo_v:
            continue
        lo_u, hi_u = max(0, int(ju - 0.6 * rr)), min(m.shape[1], int(ju + 0.6 * rr) + 1)
        sub = m[lo_v:hi_v, lo_u:hi_u]
        if sub.size == 0:
            continue
        k = int(sub.argmax())
        kv, ku = divmod(k, sub.shape[1])
        if float(sub[kv, ku]) >= TOPMOST_FRACTION * val and float(sub[kv, ku]) > 0.0:
            val, ju, jv, name = float(sub[kv, ku]), lo_u + ku, lo_v + kv, pname
    alt_score, alt = -1.0, ''
    coarse = val
    cu = 2.0 * (cu0 + ju) + 0.5
    cv = 2.0 * (cv0 + jv) + 0.5
    # -- fine: full resolution, the winning template, +-2 px
    tpl = appearance_templates(d)[APPEARANCES.index(name)]
    h = tpl.shape[0] // 2
    iu, iv = int(round(cu)), int(round(cv))
    fu0, fu1 = max(h, iu - 2), min(cols - 1 - h, iu + 2)
    fv0, fv1 = max(h, iv - 2), min(rows - 1 - h, iv + 2)
    if fu1 < fu0 or fv1 < fv0:
        return CentreFit(origin[0] + cu, origin[1] + cv, name, val, alt_score, alt, coarse)
    fine = filt[fv0 - h:fv1 + h + 1, fu0 - h:fu1 + h + 1].astype(np.float32)
    m = _ncc(fine, tpl)
    j = int(m.argmax())
    jv, ju = divmod(j, m.shape[1])
    val = float(m[jv, ju])
    du = dv = 0.0
    if 0 < ju < m.shape[1] - 1:
        du = _parabola(val, float(m[jv, ju - 1]), float(m[jv, ju + 1]))
    if 0 < jv < m.shape[0] - 1:
        dv = _parabola(val, float(m[jv - 1, ju]), float(m[jv + 1, ju]))
    return CentreFit(u=origin[0] + fu0 + ju + du, v=origin[1] + fv0 + jv + dv,
                     appearance=name, score=val, alt_score=alt_score, alt=alt,
                     coarse_score=coarse)


#: how far (in radii) above the centre each appearance's bright part reaches
_ECHO_RISE = {'partial_arc': 1.0}


def fit_alternatives(filt: np.ndarray, fit: CentreFit, diameter_px: float,
                     origin: tuple[int, int] = (0, 0)) -> CentreFit:
    """
    ``fit`` with the best not-needle blob (``ALTERNATIVES``) fitted at its place.

    At half resolution like the fit's coarse stage, within +-1 coarse px of its centre (for
    an arc, from there up to its bright part a radius above); the result's ``margin`` says
    how much better the needle's appearance fits.
    """
    d = float(diameter_px)
    rows, cols = filt.shape
    tpls = alternative_templates(0.5 * d)
    h2 = tpls[0].shape[0] // 2
    small = cv2.resize(filt, (cols // 2, rows // 2), interpolation=cv2.INTER_AREA)
    ju = int(round((fit.u - origin[0] - 0.5) / 2.0))
    jv = int(round((fit.v - origin[1] - 0.5) / 2.0))
    # the window of the centre +-1 coarse px, clipped to the ROI (near the image's border the
    # needle's own fit was restricted the same way); the centre itself must be in it
    r2, c2 = small.shape
    # an arc's bright part lies above the centre (by up to a radius): the blobs are fitted
    # where the echo is, from the centre up to it
    up = int(math.ceil(0.25 * d * _ECHO_RISE.get(fit.appearance, 0.0)))
    a0u, a0v = max(0, ju - 1 - h2), max(0, jv - 1 - up - h2)
    a1u, a1v = min(c2, ju + 2 + h2), min(r2, jv + 2 + h2)
    if a1u - a0u < 2 * h2 + 1 or a1v - a0v < 2 * h2 + 1:
        # not measurable: no evidence that it is unlike clutter (margin 0)
        return replace(fit, alt_score=fit.coarse_score, alt='unmeasured')
    near = small[a0v:a1v, a0u:a1u].astype(np.float32)
    alt_score, alt = -1.0, ''
    for aname, tpl in zip(ALTERNATIVES, tpls):
        score = float(_ncc(near, tpl).max())
        if score > alt_score:
            alt_score, alt = score, aname
    return replace(fit, alt_score=alt_score, alt=alt)


def tail_contrast(filt: np.ndarray, u: float, v: float, diameter_px: float) -> float:
    """
    The comet tail's contrast: below the centre against beside it, in units of the spread.

    Rows r + 2 .. 3 r below the centre (u, v): the column within 0.7 r of it against the
    columns 1.2 r .. 2.2 r beside it, (mean - mean) / max(std beside, 1 gray level); 0 when
    the boxes leave the image.
    """
    r = _radius(diameter_px)
    rows, cols = filt.shape
    r0, r1 = int(v + r + 2.0), int(v + 3.0 * r)
    if r0 < 0 or r1 > rows or r1 <= r0:
        return 0.0
    t0, t1 = int(round(u - 0.7 * r)), int(round(u + 0.7 * r)) + 1
    left = (int(round(u - 2.2 * r)), int(round(u - 1.2 * r)))
    right = (int(round(u + 1.2 * r)) + 1, int(round(u + 2.2 * r)) + 1)
    if left[0] < 0 or right[1] > cols:
        return 0.0
    tail = filt[r0:r1, t0:t1]
    side = np.concatenate([filt[r0:r1, left[0]:left[1]].ravel(),
                           filt[r0:r1, right[0]:right[1]].ravel()]).astype(np.float32)
    mean, sd = cv2.meanStdDev(side)
    return (float(cv2.mean(tail)[0]) - float(mean[0, 0])) / max(float(sd[0, 0]), SIGMA_FLOOR)


@functools.lru_cache(maxsize=64)
def _contrast_masks(diameter_px: float, appearance: str, frac_u: int, frac_v: int
                    ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Echo and annulus masks around a centre at sub-pixel (frac / 4) for ``echo_contrast``."""
    r = _radius(diameter_px)
    h = int(math.ceil(2.6 * r)) + 1
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    xx -= frac_u / 4.0
    yy -= frac_v / 4.0
    d = np.hypot(xx, yy)
    ang = np.degrees(np.abs(np.arctan2(xx, -yy)))
    if appearance == 'disc':
        echo = d <= 0.8 * r
    else:
        band = np.abs(d - r) <= max(1.0, 0.2 * r)
        echo = band & (ang <= _ARC_HALF_DEG.get(appearance, 180.0))
    annulus = (d >= 1.5 * r) & (d <= 2.6 * r) & (ang <= 135.0)  # not the tail below
    # the annulus's six 45-degree sectors (0 .. 5 from the left around the top to the right)
    sector = np.clip(((np.degrees(np.arctan2(xx, -yy)) + 135.0) // 45.0).astype(np.int64),
                     0, 5)
    sector[~annulus] = -1
    sector.flags.writeable = False
    return echo, annulus, h, sector


def echo_contrast(filt: np.ndarray, u: float, v: float, diameter_px: float,
                  appearance: str, trim: bool = False) -> tuple[float, float, float, float]:
    """
    The echo's contrast to the surrounding speckle, in units of the speckle's spread.

    Parameters
    ----------
    filt : ndarray, uint8
        Median-filtered image (or ROI); (u, v) in its coordinates.
    u, v : float
        The fitted centre (px).
    diameter_px : float
        The needle's diameter (px).
    appearance : str
        One of ``APPEARANCES``: which pixels are the echo (the disc's inside, or the wall on
        the arc's extent).

    Returns
    -------
    (z, background median, background sigma, z of the bright tail)
        z = (mean of the echo's brighter half - median of the annulus) / max(1.4826 MAD of
        the annulus, 1 gray level); with ``trim`` the annulus is the half of its six sectors
        that are the darkest (clutter touching the needle fills a few of them).  The last is
        the same contrast in units of the annulus's spread measured on its bright tail,
        max(1.4826 MAD, (95th percentile - median) / 1.645): the two agree on fully
        developed speckle (both are the standard deviation of a normal law), but where the
        background is not a speckle of that kind (sparse scatterers on an anechoic
        background: a gel, a fluid, a cyst's edge, or bright clutter next to the echo), the
        MAD measures the dark gaps and calls any bright grain an outlier; the tail's spread
        does not (``NeedleTracker.measure`` judges re-acquisitions with nothing learned by
        it).  Both are 0 when too little of the annulus lies in the image.

    """
    iu, iv = int(math.floor(u)), int(math.floor(v))
    fu, fv = int((u - iu) * 4.0), int((v - iv) * 4.0)
    echo, annulus, h, sector = _contrast_masks(float(diameter_px), appearance, fu, fv)
    rows, cols = filt.shape
    u0, v0, u1, v1 = iu - h, iv - h, iu + h + 1, iv + h + 1
    cu0, cv0, cu1, cv1 = max(u0, 0), max(v0, 0), min(u1, cols), min(v1, rows)
    if cu1 <= cu0 or cv1 <= cv0:
        return 0.0, 0.0, 0.0, 0.0
    win = filt[cv0:cv1, cu0:cu1]
    sl = (slice(cv0 - v0, cv1 - v0), slice(cu0 - u0, cu1 - u0))
    e = win[echo[sl]]
    ann = annulus[sl]
    b = win[ann]
    if e.size < 4 or b.size < 0.5 * annulus.sum():
        return 0.0, 0.0, 0.0, 0.0
    # With ``trim``: clutter touching the needle (an elongated blob across it, a tissue
    # boundary) fills a few sectors of the annulus: the background is the sectors no brighter
    # than the median sector (at least half of them), so it is the speckle's, not the
    # clutter's.  (For a track's own echo: the darker half lowers the background of pure
    # speckle too, so acquisitions, which must not take speckle, use the whole annulus.)
    sec = sector[sl][ann]
    cnt = np.bincount(sec, minlength=6)
    mean = np.bincount(sec, weights=b, minlength=6) / np.maximum(cnt, 1)
    full = cnt > 0
    if trim and full.sum() >= 2:
        keep = full & (mean <= np.median(mean[full]))
        b = b[keep[sec]]
    cum = np.bincount(b, minlength=256).cumsum()
    med = float(cum.searchsorted((b.size + 1) // 2))
    q95 = float(cum.searchsorted(int(math.ceil(0.95 * b.size))))
    sigma = 1.4826 * _median_u8(np.abs(b.astype(np.int16) - int(med)).astype(np.uint8))
    # the echo's brighter half (an appearance only approximates where its bright part is)
    top = np.partition(e, e.size // 2)[e.size // 2:]
    lift = float(top.mean()) - med
    z = lift / max(sigma, SIGMA_FLOOR)
    z_tail = lift / max(sigma, (q95 - med) / 1.645, SIGMA_FLOOR)
    return z, med, sigma, z_tail


def _median_u8(values: np.ndarray) -> float:
    """The (lower) median of uint8 values, from their histogram."""
    cum = np.bincount(values, minlength=256).cumsum()
    return float(cum.searchsorted((values.size + 1) // 2))


def contrast_search(frame: np.ndarray, diameter_px: float, downsample: int = 4,
                    around: Optional[tuple[float, float]] = None,
                    half_window: Optional[float] = None,
                    candidates: int = 5) -> list[tuple[float, float, float]]:
    """
    Candidate needle positions ranked by contrast in units of the local speckle spread.

    A disc (1.1 radii, wide enough for a ring's wall) minus a ring around it (1.5 to 2.2
    radii), on the frame downsampled by ``downsample``; the response is divided by the local
    standard deviation over a square of 4.4 radii (floored at 1 gray level), so a bright
    tissue region does not outrank a needle in dark speckle.

    Returns
    -------
    list of (u, v, z)
        Local maxima (px in the frame, and the normalised response), best first.

    """
    f = int(downsample)
    u0, v0, u1, v1 = search_window(frame.shape, around, half_window)
    if u1 - u0 < 2 * f or v1 - v0 < 2 * f:
        return []
    small = cv2.resize(frame[v0:v1, u0:u1], ((u1 - u0) // f, (v1 - v0) // f),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    # a disc of 1.1 radii (wide enough for a ring's wall) minus the ring from 1.5 to 2.2
    kern = centre_surround_kernel(float(diameter_px) / (2.0 * f), 1.1, 1.5, 2.2)
    k = kern.shape[0]
    resp = cv2.filter2D(small, cv2.CV_32F, kern, borderType=cv2.BORDER_REPLICATE)
    mean = cv2.blur(small, (k, k), borderType=cv2.BORDER_REPLICATE)
    sq = cv2.blur(small * small, (k, k), borderType=cv2.BORDER_REPLICATE)
    sd = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    z = resp / np.maximum(sd, SIGMA_FLOOR)
    peaks = (z >= cv2.dilate(z, np.ones((k, k), np.uint8))) & (z > 0)
    pv, pu = np.nonzero(peaks)
    order = np.argsort(-z[pv, pu])[:max(1, candidates)]
    return [(u0 + (pu[i] + 0.5) * f - 0.5, v0 + (pv[i] + 0.5) * f - 0.5, float(z[pv[i], pu[i]]))
            for i in order]


def template_search(frame: np.ndarray, template: np.ndarray, downsample: int = 4,
                    around: Optional[tuple[float, float]] = None,
                    half_window: Optional[float] = None,
                    candidates: int = 5) -> list[tuple[float, float]]:
    """
    Candidate positions of a learned echo template, by NCC on a downsampled frame.

    ``template`` is centred on the needle (odd size, px of the full-resolution frame).
    Returns the centres (u, v) px of the best local maxima of the NCC, best first.
    """
    f = int(downsample)
    u0, v0, u1, v1 = search_window(frame.shape, around, half_window)
    ts = max(3, template.shape[0] // f)
    if (u1 - u0) // f <= ts or (v1 - v0) // f <= ts:
        return []
    small = cv2.resize(frame[v0:v1, u0:u1], ((u1 - u0) // f, (v1 - v0) // f),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    tpl = cv2.resize(template, (ts, ts), interpolation=cv2.INTER_AREA)
    score = _ncc(small, tpl)
    k = max(3, ts // 2) | 1
    peaks = (score >= cv2.dilate(score, np.ones((k, k), np.uint8))) & (score > 0)
    pv, pu = np.nonzero(peaks)
    order = np.argsort(-score[pv, pu])[:max(1, candidates)]
    off = (ts - 1) / 2.0
    return [(u0 + (pu[i] + off + 0.5) * f - 0.5, v0 + (pv[i] + off + 0.5) * f - 0.5)
            for i in order]
