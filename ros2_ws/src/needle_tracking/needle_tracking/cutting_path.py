"""
Cutting path: least-squares cubic fit of tracked tip deflections against depth (Section 5).

ROS-free.  The cutting path CP(x) is the path the needle tip has followed; the tracker gives one
(depth x = probe position, deflection y) sample per frame, and CP is the 3rd-order polynomial
fitted to them by linear least squares (lower degree while there are too few distinct depths).
"""

from dataclasses import dataclass
import math
from typing import Optional

import numpy as np
from numpy.polynomial import Polynomial


@dataclass(frozen=True)
class CuttingPathConfig:
    """
    Cutting-path fit parameters.

    Attributes
    ----------
    degree : int
        Polynomial degree (the paper's 3).
    sample_step_m : float
        Spacing of the published samples (m), 1 mm by default.
    max_samples : int
        Oldest tip samples are dropped beyond this many.
    min_depth_spread_m : float
        Distinct depths closer than this count as one when choosing the usable degree.

    """

    degree: int = 3
    sample_step_m: float = 1e-3
    max_samples: int = 20000
    min_depth_spread_m: float = 1e-4

    def __post_init__(self) -> None:
        if not 1 <= self.degree <= 5:
            raise ValueError(f'degree must be in [1, 5], got {self.degree}')
        if not (math.isfinite(self.sample_step_m) and 1e-5 <= self.sample_step_m <= 0.1):
            raise ValueError(f'sample_step_m must be in [1e-5, 0.1], got {self.sample_step_m}')
        if self.max_samples < 2:
            raise ValueError(f'max_samples must be >= 2, got {self.max_samples}')
        if not self.min_depth_spread_m > 0.0:
            raise ValueError(f'min_depth_spread_m must be > 0, got {self.min_depth_spread_m}')


class CuttingPath:
    """Accumulate (depth, deflection) tip samples and fit the cubic cutting path."""

    def __init__(self, config: CuttingPathConfig = CuttingPathConfig()) -> None:
        self.config = config
        self._x: list[float] = []
        self._y: list[float] = []
        self._poly: Optional[Polynomial] = None
        self._dirty = False

    def __len__(self) -> int:
        return len(self._x)

    def add(self, depth_m: float, y_m: float) -> bool:
        """
        Add one tip sample; samples with NaN or inf are dropped.

        Parameters
        ----------
        depth_m : float
            Insertion depth of the image plane (m), the probe position.
        y_m : float
            In-plane tip deflection (m).

        Returns
        -------
        bool
            Whether the sample was kept.

        """
        if not (math.isfinite(depth_m) and math.isfinite(y_m)):
            return False
        self._x.append(float(depth_m))
        self._y.append(float(y_m))
        if len(self._x) > self.config.max_samples:
            del self._x[0], self._y[0]
        self._dirty = True
        return True

    def fit(self) -> Optional[Polynomial]:
        """
        Least-squares polynomial y(x), or None with no sample.

        The degree is the configured one, reduced to (number of distinct depths - 1); with a
        single depth the path is the constant mean deflection.

        Returns
        -------
        numpy.polynomial.Polynomial or None
            CP(x), x and y in m.

        """
        if not self._dirty:
            return self._poly
        self._dirty = False
        if not self._x:
            self._poly = None
            return None
        x = np.asarray(self._x)
        y = np.asarray(self._y)
        distinct = np.unique(np.round(x / self.config.min_depth_spread_m)).size
        deg = min(self.config.degree, distinct - 1)
        if deg <= 0:
            self._poly = Polynomial([float(y.mean())])
        else:
            self._poly = Polynomial.fit(x, y, deg)
        return self._poly

    def sample(self, depth_m: Optional[float] = None) -> np.ndarray:
        """
        Sample the fitted path from depth 0 to ``depth_m`` every ``sample_step_m``.

        Parameters
        ----------
        depth_m : float, optional
            Last depth (m); the deepest sample's depth when None.

        Returns
        -------
        ndarray, shape (N, 2)
            Columns depth x (m) and CP(x) (m); the last row is at ``depth_m`` exactly.
            Empty (0, 2) when there is no sample yet.

        """
        poly = self.fit()
        if poly is None:
            return np.zeros((0, 2))
        end = max(self._x) if depth_m is None else float(depth_m)
        if not math.isfinite(end) or end < 0.0:
            return np.zeros((0, 2))
        step = self.config.sample_step_m
        xs = np.arange(0.0, end, step)
        xs = np.append(xs, end) if xs.size == 0 or end - xs[-1] > 1e-12 else xs
        return np.column_stack([xs, poly(xs)])
