"""
Cutting path: least-squares cubic fit of tracked tip deflections against depth (Section 5).

ROS-free.  The cutting path CP(x) is the path the needle tip has followed; the tracker gives one
(depth x = probe position, deflection y) sample per frame, and CP is fitted to them by linear
least squares: a cubic spline with a knot every ``knot_spacing_m`` (10 mm) of depth, or with
``knot_spacing_m`` 0 the paper's single 3rd-order polynomial over the whole path (lower degree
while there are too few distinct depths, in both).

Why pieces (session 4, issue 28): the path of a steered needle bends back at every flip (4 to 6
over 140 mm in scenario I), and one cubic cannot follow that: at the newest depths, where the
model anchors the tissue behind the tip, the single cubic was 0.10-0.23 mm (rms over the
depths of 8 runs) and up to 0.53 mm off the true tip path, and it lags the last bend, so the
model under-predicted the needle's travel in its approach direction; a piece per 10 mm is
0.05 mm rms.  A cubic is one piece of the spline, so a cubic path is still recovered exactly.
"""

from dataclasses import dataclass
import math
from typing import Callable, Optional

import numpy as np
from numpy.polynomial import Polynomial
from scipy.interpolate import make_lsq_spline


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
    knot_spacing_m : float
        Depth between the spline's knots (m), on a grid from depth 0; 0: one polynomial over
        the whole path (the paper's cubic).  A piece spans 0.5 to 1.5 spacings (the first and
        the last are merged into their neighbour when shorter).

    """

    degree: int = 3
    sample_step_m: float = 1e-3
    max_samples: int = 20000
    min_depth_spread_m: float = 1e-4
    knot_spacing_m: float = 0.01

    def __post_init__(self) -> None:
        if not 1 <= self.degree <= 5:
            raise ValueError(f'degree must be in [1, 5], got {self.degree}')
        if not (math.isfinite(self.sample_step_m) and 1e-5 <= self.sample_step_m <= 0.1):
            raise ValueError(f'sample_step_m must be in [1e-5, 0.1], got {self.sample_step_m}')
        if self.max_samples < 2:
            raise ValueError(f'max_samples must be >= 2, got {self.max_samples}')
        if not self.min_depth_spread_m > 0.0:
            raise ValueError(f'min_depth_spread_m must be > 0, got {self.min_depth_spread_m}')
        if not (math.isfinite(self.knot_spacing_m) and 0.0 <= self.knot_spacing_m <= 1.0):
            raise ValueError(f'knot_spacing_m must be in [0, 1] m, got {self.knot_spacing_m}')


class CuttingPath:
    """Accumulate (depth, deflection) tip samples and fit the cubic cutting path."""

    def __init__(self, config: CuttingPathConfig = CuttingPathConfig()) -> None:
        self.config = config
        self._x: list[float] = []
        self._y: list[float] = []
        self._poly: Optional[Callable[[np.ndarray], np.ndarray]] = None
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

    def fit(self) -> Optional[Callable[[np.ndarray], np.ndarray]]:
        """
        Least-squares spline (or polynomial) y(x), or None with no sample.

        The degree is the configured one, reduced to (number of distinct depths - 1); with a
        single depth the path is the constant mean deflection.  With ``knot_spacing_m`` > 0
        and more than one piece's depth the fit is the least-squares spline on the knots
        (``_knots``); else, or when the samples cannot determine every piece, one polynomial.

        Returns
        -------
        callable or None
            CP(x), x and y in m: a numpy Polynomial (one piece) or a scipy BSpline.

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
            return self._poly
        self._poly = self._spline(x, y, deg) or Polynomial.fit(x, y, deg)
        return self._poly

    def _spline(self, x: np.ndarray, y: np.ndarray, deg: int
                ) -> Optional[Callable[[np.ndarray], np.ndarray]]:
        """The least-squares spline of degree ``deg`` on ``_knots``, or None (one piece)."""
        order = np.argsort(x, kind='stable')
        x, y = x[order], y[order]
        inner = self._knots(x, deg)
        if inner.size == 0:
            return None
        lo, hi = float(x[0]), float(x[-1])
        t = np.concatenate([[lo] * (deg + 1), inner, [hi] * (deg + 1)])
        try:
            return make_lsq_spline(x, y, t, k=deg)
        except (ValueError, np.linalg.LinAlgError):  # Schoenberg-Whitney not met: one piece
            return None

    def _knots(self, x: np.ndarray, deg: int) -> np.ndarray:
        """
        Interior knots: the multiples of ``knot_spacing_m`` inside the sampled depths.

        The first and the last piece are at least half a spacing long, and every piece holds
        more than ``deg`` distinct depths (a knot beside a sparser piece, e.g. across a lost
        track, is dropped), so each piece is determined by its own samples.
        """
        k = self.config.knot_spacing_m
        lo, hi = float(x[0]), float(x[-1])
        if k <= 0.0 or hi - lo < 2.0 * k:
            return np.zeros(0)
        grid = k * np.arange(math.ceil(lo / k), math.floor(hi / k) + 1)
        knots = [g for g in grid if lo + 0.5 * k <= g <= hi - 0.5 * k]
        q = np.round(x / self.config.min_depth_spread_m)
        while knots:
            edges = np.concatenate([[lo], knots, [hi + 1e-12]])
            counts = [np.unique(q[(x >= a) & (x < b)]).size for a, b in zip(edges, edges[1:])]
            poor = [i for i, c in enumerate(counts) if c <= deg]
            if not poor:
                break
            i = poor[0]
            del knots[min(i, len(knots) - 1)]  # merge the sparse piece with its neighbour
        return np.asarray(knots, dtype=float)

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
