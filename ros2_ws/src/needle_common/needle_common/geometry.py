"""
The scenario geometry: target, obstacle and desired path, given once and derived once.

ROS-free.  A scenario file gives the geometry once, under ``/**`` (``KEYS``): ``target_m``
[x, y], ``obstacle_center_m`` [x, y], ``obstacle_radius_m`` (0 or absent: no obstacle) and
``obstacle_distance_m`` (how far from the obstacle's centroid the desired path passes).
``ScenarioGeometry.from_params`` parses and checks them; ``path_coeffs`` is the desired tip path
y(x) = c0 + c1 x + c2 x^2 + c3 x^3 (Khadem et al. 2016, Sec. 7.2): the straight line from the
entry point to the target, or around an obstacle the cubic from the entry point to the target
with its extremum at the obstacle's depth, ``obstacle_distance_m`` from its centroid.  The
launcher, the nmpc (``needle_mpc.trajectories`` samples the same cubic), viz, the OpenIGTLink
sink, the report and the harness all take the geometry from here; none renames a key or
re-derives the path.  Everything is in the ``tissue`` frame: x = depth, y = deflection, metres.
"""

from dataclasses import dataclass
import math
from typing import Any, Mapping, Optional

import numpy as np

# the /** keys of the scenario geometry (every node that needs it declares them by these names)
KEYS = ('target_m', 'obstacle_center_m', 'obstacle_radius_m', 'obstacle_distance_m')
# no longer given: the desired path is derived here (an old run's params file still has it)
DERIVED = 'desired_path_coeffs'
# how every node that reads the geometry declares each key: (description, lo, hi, units).  One
# table, so that the nmpc, viz and igtl_sink accept the same values with the same words
# (needle_common.parameters.declare_geometry); the checks across keys are ScenarioGeometry's.
PARAMETERS: dict[str, tuple[str, Optional[float], Optional[float], str]] = {
    'target_m': ('target [x depth, y deflection] in the tissue frame, m', None, None, ''),
    'obstacle_center_m': ('obstacle centroid [x depth, y deflection] in the tissue frame, m',
                          None, None, ''),
    'obstacle_radius_m': ('obstacle radius; 0: no obstacle', 0.0, 0.05, 'm'),
    'obstacle_distance_m': ('how far from the obstacle centroid the desired path passes',
                            1e-4, 0.05, 'm'),
}


def cubic_coeffs(obstacle_depth_m: float, path_y_m: float, target_depth_m: float,
                 target_y_m: float) -> tuple[float, float, float]:
    """
    (a, b, c) of y = a x + b x^2 + c x^3 through (0, 0) and the target, extremum at the obstacle.

    The extremum (y' = 0) is at ``obstacle_depth_m`` with the value ``path_y_m``.  For an
    obstacle midway on the entry-target line it is the parabola of that height.
    """
    xo, xt = obstacle_depth_m, target_depth_m
    lhs = np.array([[xo, xo ** 2, xo ** 3],
                    [1.0, 2 * xo, 3 * xo ** 2],
                    [xt, xt ** 2, xt ** 3]])
    a, b, c = np.linalg.solve(lhs, np.array([path_y_m, 0.0, target_y_m]))
    return a, b, c


def _point(key: str, value: Any) -> tuple[float, float]:
    if not (isinstance(value, (list, tuple)) and len(value) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) for v in value)):
        raise ValueError(f'{key}: expected [x, y] in m (finite numbers), got {value!r}')
    return float(value[0]), float(value[1])


def _length(key: str, value: Any) -> float:
    if (isinstance(value, bool) or not isinstance(value, (int, float))
            or not math.isfinite(value) or value < 0.0):
        raise ValueError(f'{key}: expected a length >= 0 in m, got {value!r}')
    return float(value)


@dataclass(frozen=True)
class ScenarioGeometry:
    """
    Target, obstacle and desired-path clearance of a scenario (m, ``tissue`` frame).

    ``obstacle_radius_m`` 0: no obstacle (the desired path is the straight line to the target).
    Checked on construction (ValueError naming the key).
    """

    target_m: tuple[float, float] = (0.14, 0.0)
    obstacle_center_m: tuple[float, float] = (0.07, 0.0)
    obstacle_radius_m: float = 0.0
    obstacle_distance_m: float = 3e-3  # the desired path passes on +y of the centroid

    def __post_init__(self) -> None:
        object.__setattr__(self, 'target_m', _point('target_m', self.target_m))
        object.__setattr__(self, 'obstacle_center_m',
                           _point('obstacle_center_m', self.obstacle_center_m))
        object.__setattr__(self, 'obstacle_radius_m',
                           _length('obstacle_radius_m', self.obstacle_radius_m))
        object.__setattr__(self, 'obstacle_distance_m',
                           _length('obstacle_distance_m', self.obstacle_distance_m))
        if self.target_m[0] <= 0.0:
            raise ValueError(f'target_m: the target depth must be > 0, got {self.target_m[0]}')
        if self.has_obstacle:
            if not 0.0 < self.obstacle_center_m[0] < self.target_m[0]:
                raise ValueError(f'obstacle_center_m: the obstacle depth '
                                 f'{self.obstacle_center_m[0]} m must lie between the entry '
                                 f'and the target depth {self.target_m[0]} m')
            if not self.obstacle_distance_m > self.obstacle_radius_m:
                raise ValueError(f'obstacle_distance_m {self.obstacle_distance_m} m must '
                                 f'exceed obstacle_radius_m {self.obstacle_radius_m} m')

    @property
    def has_obstacle(self) -> bool:
        """True with an obstacle (``obstacle_radius_m`` > 0)."""
        return self.obstacle_radius_m > 0.0

    @property
    def path_y_m(self) -> float:
        """Deflection of the desired path at the obstacle's depth (its extremum) [m]."""
        return self.obstacle_center_m[1] + self.obstacle_distance_m

    @property
    def path_coeffs(self) -> tuple[float, float, float, float]:
        """The desired path y(x) = c0 + c1 x + c2 x^2 + c3 x^3 as (c0, c1, c2, c3)."""
        xt, yt = self.target_m
        if not self.has_obstacle:
            return 0.0, yt / xt, 0.0, 0.0
        a, b, c = cubic_coeffs(self.obstacle_center_m[0], self.path_y_m, xt, yt)
        return 0.0, float(a), float(b), float(c)

    @classmethod
    def from_params(cls, params: Mapping[str, Any],
                    where: str = '/**') -> 'ScenarioGeometry':
        """
        The geometry of a params section (``/**``'s ``ros__parameters``); absent keys default.

        Raises ValueError naming the key: a malformed value, or ``desired_path_coeffs`` (derived
        here, no longer given).
        """
        if DERIVED in params:
            raise ValueError(f'{where}.{DERIVED}: the desired path is derived from '
                             f'{", ".join(KEYS)} (needle_common.geometry); remove it')
        kw: dict[str, Any] = {k: params[k] for k in KEYS if params.get(k) is not None}
        try:
            return cls(**kw)
        except ValueError as exc:
            raise ValueError(f'{where}.{exc}') from None

    def as_params(self) -> dict[str, Any]:
        """The ``KEYS`` as ROS parameter values (lists of floats)."""
        return {'target_m': list(self.target_m),
                'obstacle_center_m': list(self.obstacle_center_m),
                'obstacle_radius_m': self.obstacle_radius_m,
                'obstacle_distance_m': self.obstacle_distance_m}


def path_y(coeffs: Optional[tuple[float, ...]], x: Any) -> Any:
    """The polynomial ``coeffs`` (c0, c1, ...) at ``x`` (float or array)."""
    return sum(c * np.asarray(x, dtype=float) ** i for i, c in enumerate(coeffs or (0.0,)))
