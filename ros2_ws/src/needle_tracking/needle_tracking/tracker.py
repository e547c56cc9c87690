"""
The needle tracking state machine of Algorithm 5.1 (Khadem et al. 2016, Sec. 5): ROS-free.

Per frame, restricted to a ``roi_size`` square ROI (default 75 px), ``NeedleTracker``:

1. centres the ROI on the position predicted from the previous frame (in the first frame: a
   given pixel, the paper's manual selection, or a global search);
2. runs the ROI pipeline (median filter, isodata threshold, SUSAN, sub-pixel centroid) and
3. scores the detection (blob fill, contrast, SSD match quality);
4. extrapolates the ROI to the next frame by the SSD motion vector of a 20x20 template between
   the previous and the current frame.

The image primitives those steps call (``detect_needle``, ``detection_confidence``,
``fast_ssd_search``, ``global_search``, the SUSAN and threshold building blocks) are stateless
functions in ``needle_tracking.detection``; this module holds the state between frames: the
prediction, the motion, and the track's status.

A frame is a *miss* when it is blank, the confidence is below ``min_confidence`` or the
centroid jumps more than ``max_jump_px`` per frame; after ``lost_after`` consecutive misses
(or at once for a blank ROI when not yet initialised) the track is *lost* and every following
frame runs a global search (a matched filter of the disc on a downsampled image, in a window
around the last position that grows with the time lost), confirmed by the ROI pipeline, before
tracking resumes.  A track that has not looked like a needle for ``validate_after`` frames is
checked against a global search and moved to a clearly better candidate.
"""

from dataclasses import dataclass
import math
from typing import Optional

import cv2
import numpy as np

from needle_tracking.appearance import (
    CentreFit,
    circle_support,
    contrast_search,
    echo_contrast,
    fit_alternatives,
    fit_centre,
    tail_contrast,
    template_half,
    template_search,
)
from needle_tracking.detection import (
    _median_blur,
    detect_needle,
    Detection,
    detection_confidence,
    disc_mask,
    fast_ssd_search,
    roi_origin,
)

STATUS_OK = 'ok'
STATUS_MISS = 'miss'
STATUS_LOST = 'lost'


def _std_below(img: np.ndarray, limit: float) -> bool:
    """
    ``float(img.std()) < limit`` for a uint8 image, by cv2.meanStdDev (a fraction of the time).

    Both standard deviations are within 1e-11 of the exact one (integer sums), so they are
    on the same side of ``limit`` unless it is within 1e-6; then numpy's decides.
    """
    std = float(cv2.meanStdDev(img)[1][0, 0])
    if abs(std - limit) > 1e-6:
        return std < limit
    return float(img.std()) < limit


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
        Candidates of the global search measured per lost frame (with a learned template:
        all but one from the template search, one from the contrast search).
    search_every : int
        After ``search_every`` lost frames the global search runs on every
        ``search_every``-th frame (the last position is measured on every frame).
    forget_after : int
        Lost frames after which the learned template, contrast and motion are forgotten (the
        tail expectation is kept).
    reacquire_tail : bool
        Re-acquire only a blob with a comet tail below it when the track's echo had one
        (learned: its tail contrast >= 2 sigma; images without tails are not affected).
    validate_after : int
        Frames a track may look unlike a needle before a global search checks it (0 = never).
    intensity_weighted : bool
        Sub-pixel centroid weighted by gray level above the threshold (else binary shape).
    subpixel : str
        Sub-pixel refinement: 'usan' (USAN-map peak), 'centroid', or 'mean' of both.
    seed : int
        Seed of the fast search's random neighbours (deterministic runs).
    needle_diameter_px : float
        The needle's outer diameter (px) the appearance fit draws its templates with (0: the
        SUSAN mask's diameter).
    min_contrast : float
        Echo contrast (in units of the surrounding speckle's robust spread) at which the
        contrast term of the confidence starts; it is 1 at twice this.
    min_shape : float
        NCC of the best appearance template at which the shape term starts (1 at
        ``min_shape + 0.3``).
    learn_rate : float
        Weight of a confident frame in the track's learned template and contrast.
    search_px : float
        Half-size (px) of the appearance fit's search around the predicted centre.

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
    reacquire_candidates: int = 3
    search_every: int = 2
    forget_after: int = 60
    reacquire_tail: bool = True
    validate_after: int = 10
    intensity_weighted: bool = True
    subpixel: str = 'mean'
    seed: int = 0
    needle_diameter_px: float = 0.0
    min_contrast: float = 1.5
    min_shape: float = 0.4
    learn_rate: float = 0.1
    search_px: float = 14.0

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
        if self.forget_after < 1:
            raise ValueError(f'forget_after must be >= 1, got {self.forget_after}')
        if not 1 <= self.search_every <= 30:
            raise ValueError(f'search_every must be in [1, 30], got {self.search_every}')
        if not 1 <= self.reacquire_candidates <= 50:
            raise ValueError(f'reacquire_candidates must be in [1, 50], got '
                             f'{self.reacquire_candidates}')
        if self.subpixel not in ('usan', 'centroid', 'mean'):
            raise ValueError(f"subpixel must be 'usan', 'centroid' or 'mean', got "
                             f'{self.subpixel!r}')
        if not 1 <= self.downsample <= 8:
            raise ValueError(f'downsample must be in [1, 8], got {self.downsample}')
        if not (self.needle_diameter_px == 0.0 or 5.0 <= self.needle_diameter_px <= 101.0):
            raise ValueError(f'needle_diameter_px must be 0 or in [5, 101], got '
                             f'{self.needle_diameter_px}')
        if not 0.0 < self.min_contrast <= 50.0:
            raise ValueError(f'min_contrast must be in (0, 50], got {self.min_contrast}')
        if not 0.0 <= self.min_shape < 0.7:
            raise ValueError(f'min_shape must be in [0, 0.7), got {self.min_shape}')
        if not 0.0 < self.learn_rate <= 1.0:
            raise ValueError(f'learn_rate must be in (0, 1], got {self.learn_rate}')
        if not 1.0 <= self.search_px <= 100.0:
            raise ValueError(f'search_px must be in [1, 100], got {self.search_px}')

    @property
    def diameter_px(self) -> float:
        """The needle diameter of the appearance fit (px)."""
        return float(self.needle_diameter_px or self.mask_diameter_px)


@dataclass(frozen=True)
class TrackResult:
    """
    The tracker's output for one frame.

    Attributes
    ----------
    u, v : float
        Centre of the needle cross-section (px, column and row); NaN unless status is 'ok'.
    confidence : float
        In [0, 1]; 0 when lost.
    status : str
        'ok' (tip found), 'miss' (this frame rejected, still tracking) or 'lost'.
    reason : str
        Why the frame was a miss or the track is lost ('' when ok; 'reacquired' on the frame
        that resumed tracking).
    roi : tuple of int
        (u0, v0, size) of the ROI used (top-left corner, px).
    appearance : str
        The needle echo the centre was fitted to (one of ``appearance.APPEARANCES``; '' when
        no tip).
    offset_u, offset_v : float
        The reported centre minus the Algorithm 5.1 blob centroid (px): about (0, 0) for a
        filled disc, about (0, +0.6 radius) for an upper arc; NaN when no tip.
    contrast : float
        The echo's contrast to the surrounding speckle in units of its robust spread (NaN when
        no candidate was measured).

    """

    u: float
    v: float
    confidence: float
    status: str
    reason: str
    roi: tuple[int, int, int]
    appearance: str = ''
    offset_u: float = math.nan
    offset_v: float = math.nan
    contrast: float = math.nan

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


@dataclass(frozen=True)
class Candidate:
    """A measured needle candidate: Algorithm 5.1 blob, fitted centre and evidence."""

    det: Optional[Detection]  # None when measured only far enough to reject it
    fit: CentreFit
    contrast: float
    likeness: float  # NCC with the track's learned template (1 before one is learned)
    parts: dict
    confidence: float
    u: float  # the reported centre (px)
    v: float
    filt: np.ndarray  # the median-filtered ROI
    origin: tuple[int, int]  # its top-left corner in the frame
    tail: float = math.nan  # comet-tail contrast (appearance.tail_contrast), when measured
    contrast_tail: float = math.nan  # the contrast in units of the bright tail's spread


def _ramp(x: float, lo: float, hi: float) -> float:
    """0 at or below ``lo``, 1 at or above ``hi``, linear between."""
    if not math.isfinite(x):
        return 0.0
    return min(1.0, max(0.0, (x - lo) / (hi - lo)))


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
        self._rng = np.random.default_rng(config.seed)
        self._half = template_half(config.diameter_px)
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
        # what the track has learned: the echo's template (median-filtered patch around the
        # centre), its contrast and its usual NCC with the template
        self._template: Optional[np.ndarray] = None
        self._track_contrast = math.nan
        self._track_likeness = math.nan
        self._track_tail = 0.0  # how much the echo has a comet tail (0..1, see _learn)
        self._track_tail_excess = 0.0
        self._tail_samples = 0
        self._auto_init = init_uv is None
        # RMS distance of the tips from their prediction (px), learned from the track; the
        # prior before any is a quarter of the largest plausible motion per frame
        self._innov_rms = 0.25 * self.config.max_jump_px
        self.frame_index = -1

    @property
    def lost(self) -> bool:
        return self._lost

    # --- steps 2-3: the ROI pipeline (needle_tracking.detection) ---------------------------

    def _roi_origin(self, center: tuple[float, float], shape: tuple[int, int]) -> tuple[int, int]:
        return roi_origin(center, shape, self.config.roi_size)

    def detect(self, frame: np.ndarray, center: tuple[float, float]) -> Optional[Detection]:
        """
        Run the ROI pipeline (``detection.detect_needle``) around ``center`` with this config.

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
        return detect_needle(frame, center, cfg.roi_size, self._mask, cfg.median_ksize,
                             cfg.subpixel, cfg.intensity_weighted)

    def _blob(self, frame: np.ndarray, center: tuple[float, float],
              filt: Optional[np.ndarray] = None) -> Optional[Detection]:
        """``detect`` without the figures the tracker does not use (faster), on ``filt``."""
        cfg = self.config
        return detect_needle(frame, center, cfg.roi_size, self._mask, cfg.median_ksize,
                             cfg.subpixel, cfg.intensity_weighted, figures=False, filt=filt)

    def confidence(self, det: Detection, ssd_norm: float = 0.0, shape: bool = False) -> float:
        """
        The Algorithm 5.1 blob score of a detection (``detection.detection_confidence``).

        Kept for comparison: the tracker's own confidence is ``measure``'s, from the frame's
        statistics and the track (issue 26).
        """
        return detection_confidence(det, ssd_norm, shape, self.config.reacquire_tail)

    def measure(self, frame: np.ndarray, center: tuple[float, float],
                half_search: Optional[float] = None, ssd_norm: float = 0.0,
                predicted: Optional[tuple[float, float]] = None, need: float = 0.0,
                searched: bool = False, above: bool = True
                ) -> tuple[Optional[Candidate], str]:
        """
        Measure the needle candidate in the ROI around ``center``.

        The needle's circle fitted to the appearance around ``center`` in the median-filtered
        ROI (``appearance.fit_centre``), its contrast to the surrounding speckle
        (``appearance.echo_contrast``), its likeness to the track's learned template, its
        distance from the ``predicted`` centre, the confidence from these and the SSD match,
        and Algorithm 5.1's blob (median filter, isodata threshold, SUSAN), which gives the
        centre of a filled disc.  A candidate whose confidence is below ``need`` is returned
        without the Algorithm 5.1 blob (``det`` None; it cannot be accepted anyway).
        ``searched``: a re-acquisition's candidate, the best of many trials (a search of the
        frame, or the last position measured again on every lost frame), not the operator's
        pixel on the first frames or the track's prediction.  ``above``: the fit's search
        reaches a diameter above ``center`` (``appearance.fit_centre``).

        Returns
        -------
        (Candidate or None, reason)
            None with the reason when nothing could be measured.

        """
        cfg = self.config
        n = cfg.roi_size
        u0, v0 = self._roi_origin(center, frame.shape)
        filt = _median_blur(frame[v0:v0 + n, u0:u0 + n], cfg.median_ksize)
        half = cfg.search_px if half_search is None else half_search
        acquiring = predicted is None or self._template is None or self._frames_since_ok > 0
        gate = math.inf
        if predicted is not None and self._template is not None:
            # tracking: the motion gate (below); a centre more than two gates from the
            # prediction gets a motion term of 0, so when the search is centred on the
            # prediction it need not reach farther (a third of the fit's time in the track)
            gate = max(4.0 * self._innov_rms, 0.1 * cfg.diameter_px) * (1 + self._frames_since_ok)
            if tuple(center) == tuple(predicted):
                half = min(half, 2.0 * gate + 1.0)
        fit = fit_centre(filt, (center[0] - u0, center[1] - v0), cfg.diameter_px, half,
                         (u0, v0), above=above)
        if fit is None:
            return None, 'flat ROI'
        # (against the darker sectors around a track's echo: clutter may touch it)
        z, _, _, z_tail = echo_contrast(filt, fit.u - u0, fit.v - v0, cfg.diameter_px,
                                        fit.appearance, trim=self._template is not None)
        likeness = 1.0
        if self._template is not None:
            patch = self._patch(filt, fit.u - u0, fit.v - v0)
            likeness = (float(cv2.matchTemplate(patch, self._template,
                                                cv2.TM_CCOEFF_NORMED)[0, 0])
                        if patch is not None else -1.0)
            if not math.isfinite(likeness):
                likeness = -1.0
        parts = {
            'contrast': _ramp(z, cfg.min_contrast, 2.0 * cfg.min_contrast),
            'shape': _ramp(fit.score, cfg.min_shape, cfg.min_shape + 0.3),
        }
        if predicted is not None and self._template is not None:
            # tracking: motion consistency.  The distance from the prediction (the
            # innovation) within 4 of the track's own RMS innovations (at least a tenth of a
            # diameter), per frame since the last tip; 0 at twice that.  (Clutter touching
            # the needle may fit a wider blob, so the shape test is left to acquisition.)
            innov = math.hypot(fit.u - predicted[0], fit.v - predicted[1])
            parts['motion'] = _ramp(-innov, -2.0 * gate, -gate)
        if self._template is not None:
            # like the track's own echo: its template and its contrast (a drop to under a
            # third of the learned contrast is not the same echo)
            ref = self._track_likeness if math.isfinite(self._track_likeness) else 0.9
            parts['likeness'] = _ramp(likeness, 0.35 * ref, 0.65 * ref)
            parts['contrast vs track'] = _ramp(z / max(self._track_contrast, 1e-6),
                                               0.2, 0.4)
        match = 1.0 / (1.0 + max(0.0, ssd_norm)) if math.isfinite(ssd_norm) else 0.0
        conf = float(np.prod(list(parts.values()))) * (0.7 + 0.3 * match)
        tail = math.nan
        if acquiring and conf >= need:
            # acquiring (no track to follow, or the last frame gave no tip): better fitted by
            # the needle's circle than by a blob of another size or shape ...
            fit = fit_alternatives(filt, fit, cfg.diameter_px, (u0, v0))
            parts['unlike clutter'] = _ramp(fit.margin, 0.0, 0.1)
            if self._template is None and searched:
                # ... and, found by a search with nothing learned to vouch for it (no
                # template: the first acquisition, or lost for long), brighter than the
                # surroundings' bright tail, not only than their median: the best of the
                # many blobs a search looks at passes a test a blob at a given place rarely
                # does (a cluster of sparse scatterers on a dark gel or fluid is far above the
                # median of its dark gaps; see echo_contrast)
                parts['contrast'] = _ramp(z_tail, cfg.min_contrast, 2.0 * cfg.min_contrast)
            # ... and with a comet tail below it if the track's echo had one (learned)
            tail = tail_contrast(filt, fit.u - u0, fit.v - v0, cfg.diameter_px)
            if cfg.reacquire_tail and ((self._auto_init and not self._ever_ok)
                                       or self._track_tail >= 0.5):
                # automatic initialisation (no ROI, nothing learned), or a track whose echo
                # had a comet tail (learned): only a blob with a comet tail below it (tissue
                # boundaries, calcifications, round clutter have none).  The tail term of
                # Algorithm 5.1's blob figures (detection_confidence), relative to the
                # echo's own contrast.
                if self._track_tail >= 0.5:  # 0.3 to 0.6 of the track's own tail
                    full = self.detect(frame, (fit.u, fit.v))
                    excess = full.tail_excess if full is not None else 0.0
                    parts['tail'] = _ramp(excess / max(self._track_tail_excess, 0.22), 0.3, 0.6)
                else:  # automatic initialisation: the tail's contrast in speckle units
                    parts['tail'] = _ramp(tail, 1.0, 2.0)
            conf = float(np.prod(list(parts.values()))) * (0.7 + 0.3 * match)
        if conf < need:
            return Candidate(None, fit, z, likeness, parts, conf, fit.u, fit.v, filt,
                             (u0, v0), tail, z_tail), ''
        det = self._blob(frame, center, filt)  # the same ROI, already filtered
        if det is None:
            return None, 'no bright blob in the ROI'
        # The reported centre: for a filled disc the Algorithm 5.1 centroid (the paper's
        # estimate; it follows a brighter upper wall less than the symmetric template),
        # unless the two disagree by more than a tenth of a diameter (a bright structure
        # touching the needle pulls the centroid); else the fitted circle.  (Taking, then,
        # the one nearer the track's prediction was tried: the prediction follows the
        # reported centre, so a centroid pulled by clutter drifts with it.)
        u, v = fit.u, fit.v
        if fit.appearance == 'disc':
            if math.hypot(det.u - u, det.v - v) <= 0.1 * cfg.diameter_px:
                u, v = det.u, det.v
            elif (circle_support(filt, det.u - u0, det.v - v0, cfg.diameter_px)
                  > circle_support(filt, fit.u - u0, fit.v - v0, cfg.diameter_px)):
                u, v = det.u, det.v
        return Candidate(det, fit, z, likeness, parts, conf, u, v, filt, (u0, v0), tail,
                         z_tail), ''

    def _patch(self, filt: np.ndarray, u: float, v: float) -> Optional[np.ndarray]:
        """The (2h + 1)-square patch of ``filt`` around (u, v) (ROI px), float32, or None."""
        h = self._half
        iu, iv = int(round(u)), int(round(v))
        if iu - h < 0 or iv - h < 0 or iu + h + 1 > filt.shape[1] or iv + h + 1 > filt.shape[0]:
            return None
        return filt[iv - h:iv + h + 1, iu - h:iu + h + 1].astype(np.float32)

    def _learn(self, frame: np.ndarray, cand: Candidate) -> None:
        """Update the track's template and contrast from a confident frame."""
        cfg = self.config
        u0, v0 = cand.origin
        patch = self._patch(cand.filt, cand.fit.u - u0, cand.fit.v - v0)
        if patch is None or float(patch.std()) < 1e-3:
            return
        a = cfg.learn_rate
        if self._tail_samples < 10 and cand.fit.appearance == 'disc':
            # (the figure is measured around the Algorithm 5.1 centroid, the centre only for a
            # filled disc: a ring's or arc's track does not learn it)
            # does the track's echo have a comet tail?  (the mean of the Algorithm 5.1 tail
            # term over its first 10 confident disc frames; >= 0.5: the tail is required on
            # re-acquisition)
            full = self.detect(frame, (cand.u, cand.v))
            term = _ramp(full.tail_excess, 0.1, 0.22) if full is not None else 0.0
            n = self._tail_samples
            excess = full.tail_excess if full is not None else 0.0
            self._track_tail = (term if n == 0 else (n * self._track_tail + term) / (n + 1))
            self._track_tail_excess = (excess if n == 0
                                       else (n * self._track_tail_excess + excess) / (n + 1))
            self._tail_samples = n + 1
        if self._template is None:
            self._template = patch
            self._track_contrast = cand.contrast
            return
        self._template = ((1.0 - a) * self._template + a * patch).astype(np.float32)
        self._track_contrast = (1.0 - a) * self._track_contrast + a * cand.contrast
        like = cand.likeness
        self._track_likeness = like if not math.isfinite(self._track_likeness) \
            else (1.0 - a) * self._track_likeness + a * like

    def _why(self, cand: Candidate) -> str:
        """The weakest confidence term, for a miss's or a loss's reason."""
        name = min(cand.parts, key=cand.parts.get)
        if name == 'contrast':
            value = f'{cand.contrast:.1f} sigma'
            if 'unlike clutter' in cand.parts and 'likeness' not in cand.parts:
                value = f"{cand.contrast_tail:.1f} sigma of the surroundings' bright tail"
        elif name == 'shape':
            value = f'NCC {cand.fit.score:.2f}'
        elif name == 'unlike clutter':
            value = f'a {cand.fit.alt} fits as well'
        elif name == 'motion':
            value = (f'{math.hypot(cand.u - self._pred[0], cand.v - self._pred[1]):.1f} px '
                     'from the prediction') if self._pred is not None else ''
        elif name == 'tail':
            value = 'no comet tail below it'
        elif name == 'likeness':
            value = f"NCC {cand.likeness:.2f} with the track's template"
        else:
            value = f"{cand.contrast:.1f} of the track's {self._track_contrast:.1f} sigma"
        return f'{name}: {value}'

    # --- global search (first frame, re-acquisition) ----------------------------------------

    def global_search(self, frame: np.ndarray,
                      around: Optional[tuple[float, float]] = None,
                      half_window: Optional[float] = None,
                      candidates: int = 1) -> list[tuple[float, float]]:
        """
        Candidate needle positions (u, v) px, best first (``appearance.contrast_search``).

        Ranked by the matched filter's response in units of the local spread; the whole frame
        when ``around`` is None, else the window of ``half_window`` px around it.
        """
        cfg = self.config
        return [(u, v) for u, v, _ in contrast_search(frame, cfg.diameter_px, cfg.downsample,
                                                       around, half_window, candidates)]

    # --- per-frame update -------------------------------------------------------------------

    def _result(self, status: str, reason: str, roi: tuple[int, int, int],
                cand: Optional[Candidate] = None, conf: float = 0.0) -> TrackResult:
        z = cand.contrast if cand is not None else math.nan
        if cand is None or status != STATUS_OK:
            return TrackResult(math.nan, math.nan, 0.0 if status == STATUS_LOST else conf,
                               status, reason, roi, contrast=z)
        du = cand.u - cand.det.u if cand.det is not None else math.nan
        dv = cand.v - cand.det.v if cand.det is not None else math.nan
        return TrackResult(cand.u, cand.v, conf, status, reason, roi, cand.fit.appearance,
                           du, dv, z)

    def _miss(self, reason: str, roi: tuple[int, int, int], conf: float,
              cand: Optional[Candidate] = None) -> TrackResult:
        self._misses += 1
        self._frames_since_ok += 1
        self._velocity = (0.0, 0.0)
        if self._misses >= self.config.lost_after:
            self._lost = True
            self._lost_frames = 0
            self._weak = 0
            self._prev_img = None
            return self._result(STATUS_LOST, reason, roi, cand)
        return self._result(STATUS_MISS, reason, roi, cand, conf=conf)

    def _accept(self, frame: np.ndarray, cand: Candidate, conf: float, reason: str,
                roi: tuple[int, int, int], motion: Optional[tuple[float, float]]) -> TrackResult:
        if 'motion' in cand.parts and self._pred is not None and self._frames_since_ok == 0:
            a = self.config.learn_rate
            innov2 = (cand.u - self._pred[0]) ** 2 + (cand.v - self._pred[1]) ** 2
            self._innov_rms = math.sqrt((1.0 - a) * self._innov_rms ** 2 + a * innov2)
        if motion is None and self._last is not None and self._frames_since_ok == 0:
            motion = (cand.u - self._last[0], cand.v - self._last[1])
        elif motion is not None and self._frames_since_ok > 0:
            # the SSD motion is from the last tip's frame to this one, over 1 + the frames
            # missed since: the velocity is per frame (a miss's 3-frame displacement taken as
            # one frame's put the next prediction far ahead and the motion term at 0)
            k = 1.0 + self._frames_since_ok
            motion = (motion[0] / k, motion[1] / k)
        self._velocity = motion if motion is not None else (0.0, 0.0)
        self._last = (cand.u, cand.v)
        self._pred = (cand.u + self._velocity[0], cand.v + self._velocity[1])
        self._prev_img = frame
        self._misses = 0
        self._frames_since_ok = 0
        self._lost = False
        self._ever_ok = True
        if conf >= self.config.reacquire_confidence or self._template is None:
            self._learn(frame, cand)
        return self._result(STATUS_OK, reason, roi, cand, conf)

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
        if _std_below(frame[v0:v0 + n, u0:u0 + n], cfg.blank_std):
            return self._miss('blank', roi, 0.0)
        motion = None
        ssd_norm = 0.0
        if self._prev_img is not None and self._last is not None:
            pc = (int(round(self._last[0])), int(round(self._last[1])))
            start = (int(round(self._velocity[0])), int(round(self._velocity[1])))
            d, ssd_norm = fast_ssd_search(self._prev_img, pc, frame, start, cfg.template_size,
                                          cfg.search_step, cfg.search_points, self._rng)
            if math.isfinite(ssd_norm) and ssd_norm < 1.0:
                motion = (float(d[0]), float(d[1]))
        # the first frame: the operator's pixel may be anywhere on the echo
        half = cfg.search_px if self._ever_ok else max(cfg.search_px, 1.5 * cfg.diameter_px)
        cand, why = self.measure(frame, self._pred, half, ssd_norm,
                                 self._pred if self._ever_ok else None, cfg.min_confidence)
        if cand is None:
            return self._miss(why, roi, 0.0)
        if (self._ever_ok and self._template is not None
                and not self._plausible(cand, cfg.min_confidence)):
            # Tracking, and the circle fitted around the prediction fails (a bright structure
            # next to a faint needle drew the fit onto it): the Algorithm 5.1 blob of the same
            # ROI is a second, independent estimate of the centre; measured there (the fit
            # within a tenth of a diameter of it), with the same terms, it is taken if better.
            det = self._blob(frame, self._pred, cand.filt)
            if (det is not None and math.hypot(det.u - cand.fit.u, det.v - cand.fit.v)
                    > 0.1 * cfg.diameter_px):
                again, _ = self.measure(frame, (det.u, det.v), 0.1 * cfg.diameter_px, ssd_norm,
                                        self._pred, cfg.min_confidence, above=False)
                if again is not None and again.confidence > cand.confidence:
                    cand = again
        conf = cand.confidence
        if self._last is not None:
            jump = math.hypot(cand.u - self._last[0], cand.v - self._last[1])
            if jump > cfg.max_jump_px * (1 + self._frames_since_ok):
                return self._miss(f'jump of {jump:.1f} px', roi, conf, cand)
        if conf < cfg.min_confidence:
            return self._miss(f'low confidence {conf:.2f} ({self._why(cand)})', roi, conf,
                              cand)
        if cfg.validate_after > 0:
            # Track validation: a track that has not looked like a needle for validate_after
            # frames (e.g. clutter taken while the needle was out of view) is checked against
            # a global search and moved to a clearly better candidate.
            self._weak = self._weak + 1 if conf < cfg.reacquire_confidence \
                else max(0, self._weak - 2)
            if self._weak >= cfg.validate_after:
                self._weak = 0
                alt = self._best_candidate(frame, None, None, cfg.reacquire_confidence)
                if (alt is not None and alt.confidence >= cfg.reacquire_confidence
                        and alt.confidence > conf + 0.2
                        and math.hypot(alt.u - cand.u, alt.v - cand.v) > cfg.mask_diameter_px):
                    self._frames_since_ok = 1  # no motion vector across the switch
                    u0, v0 = self._roi_origin((alt.u, alt.v), frame.shape)
                    return self._accept(frame, alt, alt.confidence, 'switched', (u0, v0, n),
                                        None)
        return self._accept(frame, cand, conf, '', roi, motion)

    def _plausible(self, cand: Candidate, need: float) -> bool:
        """Whether ``cand`` passes ``update``'s jump and confidence tests."""
        cfg = self.config
        if cand.confidence < need:
            return False
        if self._last is None:
            return True
        jump = math.hypot(cand.u - self._last[0], cand.v - self._last[1])
        return jump <= cfg.max_jump_px * (1 + self._frames_since_ok)

    def _best_candidate(self, frame: np.ndarray, around: Optional[tuple[float, float]],
                        half: Optional[float], need: float = 0.0, search: bool = True
                        ) -> Optional[Candidate]:
        """
        Global-search candidates measured in their ROI; the most confident.

        Without ``search`` only the ROI around ``around`` is measured.
        """
        cfg = self.config
        best: Optional[Candidate] = None
        reach = 2.0 * cfg.downsample + 0.5 * cfg.diameter_px
        k = cfg.reacquire_candidates
        if (search is False and around is not None):
            points: list[tuple[float, float]] = []
        elif self._template is not None:
            # the track's own echo, searched by NCC with its learned template, and the best
            # by contrast
            points = (template_search(frame, self._template, cfg.downsample, around, half,
                                      max(1, k - 1))
                      + self.global_search(frame, around, half, 1))
        else:
            points = self.global_search(frame, around, half, k)
        if around is not None:
            points.insert(0, around)  # the needle often comes back where it left
        kept: list[tuple[float, float]] = []
        for p in points:  # one candidate per needle-sized neighbourhood
            if all(math.hypot(p[0] - q[0], p[1] - q[1]) > 0.5 * cfg.diameter_px
                   for q in kept):
                kept.append(p)
        # (every one is searched: the frame's candidates, and the last position measured
        # again on every lost frame, a trial per frame)
        for cu, cv in kept:
            cand, _ = self.measure(frame, (cu, cv), reach, need=need, searched=True)
            if cand is not None and (best is None or cand.confidence > best.confidence):
                best = cand
        if best is not None and best.confidence >= need:
            # Second pass centred on the fitted centre, so the whole echo is inside the ROI.
            again, _ = self.measure(frame, (best.u, best.v), 3.0, searched=True)
            best = again or best
        return best

    def _reacquire(self, frame: np.ndarray) -> TrackResult:
        cfg = self.config
        n = cfg.roi_size
        self._lost_frames += 1
        self._frames_since_ok += 1
        if self._lost_frames == cfg.forget_after and self._template is not None:
            # lost for long: what the track learned may be stale (or learned from a wrong
            # lock), so it no longer decides; re-acquisition by the image's evidence alone
            self._template = None
            self._track_contrast = self._track_likeness = math.nan
            self._innov_rms = 0.25 * cfg.max_jump_px
        if _std_below(frame, cfg.blank_std):
            return self._result(STATUS_LOST, 'blank frame', (0, 0, n))
        around = self._last if self._last is not None else self._pred
        half = None
        if around is not None:
            # The window grows with the time lost (the needle moves while out of view), but
            # not before the first tip: the operator's ROI says where the needle will be (it
            # may not have reached the image plane yet), and a search of the whole frame
            # would only find the best of the speckle's and tissue's many needle-sized blobs.
            half = cfg.reacquire_window_px * (self._lost_frames if self._ever_ok else 1)
        # Lost for long (the needle out of view): the global search on every
        # ``search_every``-th frame only, the last position on every frame.
        search = (self._lost_frames <= cfg.search_every or self._pending is not None
                  or self._lost_frames % cfg.search_every == 0)
        best = self._best_candidate(frame, around, half, cfg.reacquire_confidence, search)
        if best is None:
            return self._result(STATUS_LOST, 'no candidate', (0, 0, n))
        conf = best.confidence
        u0, v0 = self._roi_origin((best.u, best.v), frame.shape)
        need = cfg.reacquire_confidence
        if conf < need:
            self._pending = None
            return self._result(STATUS_LOST, f'best candidate confidence {conf:.2f} < '
                                f'{need:.2f} ({self._why(best)})', (u0, v0, n), best)
        first = self._ever_ok is False
        # near: within a frame's jump of the last tip plus a drift of a quarter of a jump per
        # frame since (the default spread of the motion, as ``_innov_rms`` before a track has
        # its own; a lost track's velocity is 0).  Farther, a candidate must repeat on two
        # frames.  (A whole jump per frame let a long-lost track accept, unconfirmed, the best
        # of the many speckle blobs of a wide region: a false tip 150 px away after 12 frames
        # out of view, tests/faults/test_track_loss.py.)
        drift = 0.25 * cfg.max_jump_px
        near = (self._last is not None and math.hypot(best.u - self._last[0],
                                                      best.v - self._last[1])
                <= cfg.max_jump_px + drift * self._frames_since_ok)
        if not first and not near:
            # A far candidate must repeat on two consecutive frames (speckle rarely does).
            pend = self._pending
            self._pending = (best.u, best.v)
            if pend is None or math.hypot(best.u - pend[0], best.v - pend[1]) > \
                    2 * cfg.max_jump_px:
                return self._result(STATUS_LOST, 'confirming candidate', (u0, v0, n), best)
        self._pending = None
        return self._accept(frame, best, conf, 'initialised' if first else 'reacquired',
                            (u0, v0, n), None)
