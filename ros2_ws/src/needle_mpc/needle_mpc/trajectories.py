"""
Desired tip trajectories and obstacles for the NMPC (Khadem et al. 2016, Sec. 7.2).

Scenario I: a straight line from the entry point to the target.  Scenario II: a cubic from the
entry point to the target that passes a set distance from an obstacle's centroid (the paper: a
4 mm obstacle at 70 mm depth, the path 3 mm from its centroid, the target at 140 mm).  Any other
desired path can be given as samples.  Everything is in the ``tissue`` frame: x = depth from the
entry point, y = in-plane deflection, metres.
"""

from dataclasses import dataclass
import math
from typing import Sequence

import numpy as np

from needle_common.geometry import cubic_coeffs, ScenarioGeometry


@dataclass(frozen=True)
class Obstacle:
    """
    A circular obstacle in the steering plane.

    depth_m, y_m : centroid (x, y) in ``tissue`` [m]; radius_m : its radius [m].
    """

    depth_m: float
    y_m: float
    radius_m: float

    def __post_init__(self) -> None:
        for name in ('depth_m', 'y_m', 'radius_m'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f'Obstacle.{name} must be a finite number, got {v!r}')
        if self.radius_m <= 0.0:
            raise ValueError(f'Obstacle.radius_m must be > 0, got {self.radius_m}')
        if self.depth_m <= 0.0:
            raise ValueError(f'Obstacle.depth_m must be > 0, got {self.depth_m}')

    def clearance_m(self, depths_m: np.ndarray, ys_m: np.ndarray) -> float:
        """Smallest distance of the points (depths, ys) to the obstacle's boundary [m]."""
        d = np.hypot(np.asarray(depths_m) - self.depth_m, np.asarray(ys_m) - self.y_m)
        return float(np.min(d) - self.radius_m) if d.size else math.inf


@dataclass(frozen=True)
class DesiredPath:
    """
    A desired tip trajectory given as samples, linearly interpolated.

    depths_m : (M,) strictly ascending depths [m]; ys_m : (M,) desired deflections [m].
    Outside the sampled range the end values are held.
    """

    depths_m: np.ndarray
    ys_m: np.ndarray

    def __post_init__(self) -> None:
        x = np.asarray(self.depths_m, dtype=float).reshape(-1)
        y = np.asarray(self.ys_m, dtype=float).reshape(-1)
        if x.size < 2 or x.size != y.size:
            raise ValueError('DesiredPath.depths_m and ys_m must be equal-length with >= 2 '
                             f'samples, got {x.size} and {y.size}')
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError('DesiredPath.depths_m / ys_m contain NaN or infinite values')
        if np.any(np.diff(x) <= 0.0):
            raise ValueError('DesiredPath.depths_m must be strictly ascending')
        x.setflags(write=False)
        y.setflags(write=False)
        object.__setattr__(self, 'depths_m', x)
        object.__setattr__(self, 'ys_m', y)

    def __call__(self, depths_m: np.ndarray) -> np.ndarray:
        """Desired deflection [m] at ``depths_m`` [m] (any shape)."""
        return np.interp(np.asarray(depths_m, dtype=float), self.depths_m, self.ys_m)

    @property
    def target(self) -> tuple[float, float]:
        """The last sample (depth, deflection) [m]: the target point."""
        return float(self.depths_m[-1]), float(self.ys_m[-1])


def straight_line(target_depth_m: float = 0.14, target_y_m: float = 0.0,
                  entry_y_m: float = 0.0, samples: int = 281) -> DesiredPath:
    """Scenario I: the straight line from the entry point (0, entry_y) to the target."""
    if not (math.isfinite(target_depth_m) and target_depth_m > 0.0):
        raise ValueError(f'target_depth_m must be > 0, got {target_depth_m}')
    x = np.linspace(0.0, target_depth_m, max(2, int(samples)))
    return DesiredPath(x, entry_y_m + (target_y_m - entry_y_m) * x / target_depth_m)


def cubic_around_obstacle(obstacle: Obstacle, distance_m: float = 3e-3,
                          target_depth_m: float = 0.14, target_y_m: float = 0.0,
                          side: int = 1, samples: int = 281) -> DesiredPath:
    """
    Scenario II: the cubic y(x) from the entry (0, 0) to the target around an obstacle.

    The cubic y = a x + b x^2 + c x^3 starts at the entry point, ends at the target and has its
    extremum at the obstacle's depth, ``distance_m`` from the centroid on ``side`` (+1: +y).
    For an obstacle midway on the entry-target line it is the parabola of height distance_m.

    Returns
    -------
    DesiredPath sampled at ``samples`` depths from 0 to target_depth_m.
    """
    if side not in (1, -1):
        raise ValueError(f'side must be +1 or -1, got {side!r}')
    if not 0.0 < obstacle.depth_m < target_depth_m:
        raise ValueError(f'the obstacle depth {obstacle.depth_m} m must lie between the entry '
                         f'and the target depth {target_depth_m} m')
    if not (math.isfinite(distance_m) and distance_m > obstacle.radius_m):
        raise ValueError(f'distance_m must exceed the obstacle radius {obstacle.radius_m} m, '
                         f'got {distance_m}')
    xt = target_depth_m
    # the coefficients are the scenario geometry's (needle_common.geometry, their one owner)
    a, b, c = cubic_coeffs(obstacle.depth_m, obstacle.y_m + side * distance_m, xt, target_y_m)
    x = np.linspace(0.0, xt, max(2, int(samples)))
    return DesiredPath(x, a * x + b * x ** 2 + c * x ** 3)


def desired_path(geometry: ScenarioGeometry, samples: int = 281) -> DesiredPath:
    """The desired path of a scenario geometry, sampled: the straight line or the cubic."""
    xt, yt = geometry.target_m
    if not geometry.has_obstacle:
        return straight_line(xt, yt, samples=samples)
    return cubic_around_obstacle(obstacle_of(geometry), geometry.obstacle_distance_m, xt, yt,
                                 samples=samples)


def obstacle_of(geometry: ScenarioGeometry) -> Obstacle:
    """The geometry's obstacle (ValueError without one)."""
    if not geometry.has_obstacle:
        raise ValueError('the scenario has no obstacle (obstacle_radius_m 0)')
    return Obstacle(*geometry.obstacle_center_m, geometry.obstacle_radius_m)


def path_from_samples(depths_m: Sequence[float], ys_m: Sequence[float]) -> DesiredPath:
    """Any desired path given as (depth, deflection) samples (sorted here)."""
    x = np.asarray(depths_m, dtype=float).reshape(-1)
    y = np.asarray(ys_m, dtype=float).reshape(-1)
    if x.size != y.size:
        raise ValueError(f'depths_m and ys_m differ in length: {x.size} vs {y.size}')
    order = np.argsort(x, kind='stable')
    return DesiredPath(x[order], y[order])
