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

from needle_tracking.detection import (
    detect_needle,
    Detection,
    detection_confidence,
    disc_mask,
    fast_ssd_search,
    global_search,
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

    def confidence(self, det: Detection, ssd_norm: float = 0.0, shape: bool = False) -> float:
        """
        Confidence in [0, 1] of a detection (``detection.detection_confidence``).

        ``shape`` (re-acquisition) adds the roundness and, if ``reacquire_tail``, the comet
        tail to the blob fill, contrast and SSD match quality.
        """
        return detection_confidence(det, ssd_norm, shape, self.config.reacquire_tail)

    # --- global search (first frame, re-acquisition) ----------------------------------------

    def global_search(self, frame: np.ndarray,
                      around: Optional[tuple[float, float]] = None,
                      half_window: Optional[float] = None,
                      candidates: int = 1) -> list[tuple[float, float]]:
        """
        Candidate needle positions (u, v) px, best first (``detection.global_search``).

        The whole frame when ``around`` is None, else the window of ``half_window`` px around
        it; at most ``candidates`` local maxima of the matched filter.
        """
        cfg = self.config
        return global_search(frame, cfg.mask_diameter_px, cfg.downsample, around, half_window,
                             candidates)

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
        if _std_below(frame[v0:v0 + n, u0:u0 + n], cfg.blank_std):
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
        if _std_below(frame, cfg.blank_std):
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

