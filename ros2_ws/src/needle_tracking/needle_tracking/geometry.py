"""
Image pixel -> ``tissue`` frame, and the probe-position history (ROS-free).

Contract (docs/CONTRACT.md): the image plane is at x = probe joint position; columns u grow
with +y and rows v with +z; y = (u - u0) * pixel_size_m, z = (v - v0) * pixel_size_m.
"""

from bisect import bisect_left
from collections import deque
from dataclasses import dataclass
import math
from typing import Optional


@dataclass(frozen=True)
class ImageGeometry:
    """
    Pixel size and image origin.

    Attributes
    ----------
    pixel_size_m : float
        Side of a pixel (m), the paper's 6.3e-5.
    origin_u, origin_v : float
        Pixel (column, row) of y = 0, z = 0.

    """

    pixel_size_m: float = 6.3e-5
    origin_u: float = 320.0
    origin_v: float = 240.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.pixel_size_m) and 1e-7 <= self.pixel_size_m <= 1e-2):
            raise ValueError(f'pixel_size_m must be in [1e-7, 1e-2], got {self.pixel_size_m}')
        for name in ('origin_u', 'origin_v'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'{name} must be finite, got {getattr(self, name)}')

    def to_tissue(self, u: float, v: float, probe_x_m: float) -> tuple[float, float, float]:
        """Pixel (u, v) in the image at probe position ``probe_x_m`` -> (x, y, z) m."""
        return (float(probe_x_m), (u - self.origin_u) * self.pixel_size_m,
                (v - self.origin_v) * self.pixel_size_m)

    def to_pixel(self, y_m: float, z_m: float) -> tuple[float, float]:
        """In-plane (y, z) m -> pixel (u, v)."""
        return (self.origin_u + y_m / self.pixel_size_m, self.origin_v + z_m / self.pixel_size_m)


class ProbeHistory:
    """
    Short history of (stamp_ns, probe position m).

    ``at`` interpolates between the two samples that bracket a stamp and answers None until a
    sample at or after it has arrived: the answer then depends only on the samples, never on
    when they arrived relative to the frame (a live tracker and a bag replay agree exactly).
    """

    def __init__(self, maxlen: int = 500) -> None:
        if maxlen < 1:
            raise ValueError(f'maxlen must be >= 1, got {maxlen}')
        self._t: deque[int] = deque(maxlen=maxlen)
        self._x: deque[float] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._t)

    def add(self, stamp_ns: int, x_m: float) -> None:
        """Append a sample; out-of-order samples older than the newest are ignored."""
        if self._t and stamp_ns < self._t[-1]:
            return
        self._t.append(int(stamp_ns))
        self._x.append(float(x_m))

    def latest(self) -> Optional[float]:
        return self._x[-1] if self._x else None

    def oldest_ns(self) -> Optional[int]:
        return self._t[0] if self._t else None

    def at(self, stamp_ns: int) -> Optional[float]:
        """
        Probe position at ``stamp_ns``, linear between the bracketing samples.

        None when no sample at or after ``stamp_ns`` has arrived yet, or the stamp is older than
        the oldest sample kept (the caller decides whether to wait or to drop).
        """
        if not self._t or stamp_ns > self._t[-1] or stamp_ns < self._t[0]:
            return None
        i = bisect_left(self._t, stamp_ns)
        t1, x1 = self._t[i], self._x[i]
        if t1 == stamp_ns or i == 0:
            return x1
        t0, x0 = self._t[i - 1], self._x[i - 1]
        return x0 + (x1 - x0) * (stamp_ns - t0) / (t1 - t0)
