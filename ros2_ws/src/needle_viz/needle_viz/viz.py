"""
What the ``viz`` node draws, without ROS: marker geometry and the annotated ultrasound frame.

Everything is in the ``tissue`` frame (x depth, y in-plane deflection, z out of plane; m) or
in image pixels (u column, v row) of the contract's image geometry (docs/CONTRACT.md).  The
node (``viz_node``) converts these arrays into ``visualization_msgs`` and ``sensor_msgs``.
"""

from collections import deque
from dataclasses import dataclass
import math
from typing import Optional, Sequence

import numpy as np

PIXEL_M = 6.3e-5  # contract pixel size (m)


@dataclass(frozen=True)
class ImageGeometry:
    """The transverse image plane: ``y = (u - origin_u) * pixel_m``, z likewise from v."""

    pixel_m: float = PIXEL_M
    origin_u: float = 320.0
    origin_v: float = 240.0
    width_px: int = 640
    height_px: int = 480

    def __post_init__(self) -> None:
        if not self.pixel_m > 0.0:
            raise ValueError(f'pixel_m must be > 0, got {self.pixel_m}')

    def to_pixel(self, y_m: float, z_m: float) -> tuple[float, float]:
        """Tissue (y, z) [m] -> image (u, v) [px]."""
        return y_m / self.pixel_m + self.origin_u, z_m / self.pixel_m + self.origin_v

    def plane_extent_m(self) -> tuple[float, float, float, float]:
        """The image's (y_min, y_max, z_min, z_max) in tissue [m]."""
        p = self.pixel_m
        return (-self.origin_u * p, (self.width_px - self.origin_u) * p,
                -self.origin_v * p, (self.height_px - self.origin_v) * p)


def desired_path(coeffs: Sequence[float], depth_m: float, step_m: float = 1e-3) -> np.ndarray:
    """
    The desired tip path ``y = c0 + c1 x + c2 x^2 + c3 x^3`` sampled from 0 to ``depth_m``.

    Parameters
    ----------
    coeffs : polynomial coefficients, ascending powers (m, m^0, m^-1, ...).
    depth_m : last depth [m], > 0.
    step_m : spacing [m], > 0.

    Returns
    -------
    (N, 2) array of (x, y) [m].

    """
    if not depth_m > 0.0 or not step_m > 0.0:
        raise ValueError(f'depth_m and step_m must be > 0, got {depth_m}, {step_m}')
    x = np.linspace(0.0, depth_m, max(2, int(round(depth_m / step_m)) + 1))
    y = np.polynomial.polynomial.polyval(x, np.asarray(coeffs, dtype=float))
    return np.column_stack([x, y])


def points_at_depths(depths_m: Sequence[float], path_xy: Optional[np.ndarray],
                     coeffs: Sequence[float]) -> np.ndarray:
    """
    Where planned flips happen: (x, y) at each depth on a path.

    On ``path_xy`` (the prediction) when given, else on the desired path of ``coeffs``.

    Returns
    -------
    (K, 2) array [m].

    """
    d = np.asarray(list(depths_m), dtype=float)
    if d.size == 0:
        return np.zeros((0, 2))
    if path_xy is not None and len(path_xy) >= 2:
        y = np.interp(d, path_xy[:, 0], path_xy[:, 1])
    else:
        y = np.polynomial.polynomial.polyval(d, np.asarray(coeffs, dtype=float))
    return np.column_stack([d, y])


class History:
    """The last ``length`` tracked tips (x, y, z) [m], decimated to one per ``min_step_m``."""

    def __init__(self, length: int = 400, min_step_m: float = 2e-4) -> None:
        if length < 2:
            raise ValueError(f'length must be >= 2, got {length}')
        self._points: deque[tuple[float, float, float]] = deque(maxlen=length)
        self._min_step_m = min_step_m

    def add(self, x: float, y: float, z: float) -> None:
        if self._points:
            lx, ly, lz = self._points[-1]
            if math.dist((lx, ly, lz), (x, y, z)) < self._min_step_m:
                return
        self._points.append((x, y, z))

    def __len__(self) -> int:
        return len(self._points)

    @property
    def maxlen(self) -> int:
        return int(self._points.maxlen or 0)

    def last(self) -> Optional[tuple[float, float, float]]:
        """The newest point kept (None: none)."""
        return self._points[-1] if self._points else None

    def array(self) -> np.ndarray:
        """(N, 3) [m], oldest first."""
        return np.array(self._points, dtype=float).reshape(-1, 3)


def scale_bar_px(pixel_m: float, width_px: int, target_frac: float = 0.15) -> tuple[int, float]:
    """
    A round scale-bar length near ``target_frac`` of the image width.

    Returns
    -------
    (length [px], length [mm]) with the mm value one of 1, 2, 5, 10, 20.

    """
    want_mm = target_frac * width_px * pixel_m * 1e3
    mm = min((1.0, 2.0, 5.0, 10.0, 20.0), key=lambda c: abs(c - want_mm))
    return int(round(mm * 1e-3 / pixel_m)), mm


def annotate(frame: np.ndarray, tip_uv: Optional[tuple[float, float]], roi_size_px: int,
             confidence: Optional[float], pixel_m: float, label: str = '',
             scale: float = 1.0) -> np.ndarray:
    """
    Annotate an ultrasound frame: the tracker's ROI, the tip, its confidence, a mm scale bar.

    Parameters
    ----------
    frame : (H, W) uint8, the frame the tip was detected in.
    tip_uv : detected needle centroid (u, v) [px], or None (no detection in this frame).
    roi_size_px : side of the tracker's ROI, centred on the tip [px].
    confidence : the tracker's detection confidence in [0, 1], or None (unknown).
    pixel_m : pixel size [m].
    label : an extra line (e.g. the frame time).
    scale : output size over input size, in (0, 1] (the geometry is scaled with it).

    Returns
    -------
    (round(H scale), round(W scale), 3) uint8, RGB.

    """
    import cv2

    if frame.ndim != 2 or frame.dtype != np.uint8:
        raise ValueError(f'frame must be (H, W) uint8, got {frame.shape} {frame.dtype}')
    if not 0.0 < scale <= 1.0:
        raise ValueError(f'scale must be in (0, 1], got {scale}')
    if scale != 1.0:
        frame = cv2.resize(frame, (int(round(frame.shape[1] * scale)),
                                   int(round(frame.shape[0] * scale))),
                           interpolation=cv2.INTER_AREA)
        pixel_m = pixel_m / scale
    h, w = frame.shape
    rgb = cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    font = cv2.FONT_HERSHEY_SIMPLEX
    fs = 0.5 if w >= 480 else 0.4
    if tip_uv is not None:
        u, v = int(round(tip_uv[0] * scale)), int(round(tip_uv[1] * scale))
        half = int(round(roi_size_px * scale)) // 2
        cv2.rectangle(rgb, (u - half, v - half), (u + half, v + half), (255, 210, 0), 1)
        cv2.drawMarker(rgb, (u, v), (255, 40, 40), cv2.MARKER_CROSS, max(8, int(14 * scale)),
                       2 if scale >= 0.75 else 1)
        text = (f'tip u {tip_uv[0]:.1f} v {tip_uv[1]:.1f} px'
                + (f'  confidence {confidence:.2f}' if confidence is not None else ''))
        colour = (120, 255, 120)
    else:
        text = 'no tip detected in this frame'
        colour = (255, 120, 120)
    cv2.putText(rgb, text, (6, 16), font, fs, colour, 1, cv2.LINE_AA)
    if label:
        cv2.putText(rgb, label, (6, 32), font, fs * 0.9, (220, 220, 220), 1, cv2.LINE_AA)
    bar_px, bar_mm = scale_bar_px(pixel_m, w)
    x0, y0 = w - bar_px - 12, h - 12
    cv2.rectangle(rgb, (x0, y0 - 2), (x0 + bar_px, y0 + 2), (255, 255, 255), -1)
    cv2.putText(rgb, f'{bar_mm:g} mm', (x0, y0 - 7), font, fs, (255, 255, 255), 1,
                cv2.LINE_AA)
    return rgb
