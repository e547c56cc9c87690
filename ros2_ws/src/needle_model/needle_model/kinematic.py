"""
Kinematic bicycle (constant-curvature) needle model, Webster et al. 2006 (paper ref. 11), planar.

The tip moves along arcs of constant curvature ``kappa`` whose sense follows the bevel:
``d theta / d x = s(x) kappa``, ``d y / d x = theta`` with x the insertion depth (the small-angle
form: headings stay below ~0.1 rad here, where tan(theta) - theta < 0.04 %).  In this form the
tip is linear in the bevel-sign input, so ``transfer`` gives the same superposition basis as the
mechanics model and the same MPC solvers apply.  It ignores
the tissue and the needle's elasticity, which is why the field's controllers built on it deviate
in soft tissue (paper Sec. 2.2); it is the baseline against the mechanics model.  Same interface
as :class:`needle_model.mechanics.MechanicsModel`.
"""

from dataclasses import dataclass
from functools import lru_cache
import math
from typing import Optional, Sequence

import numpy as np

from .mechanics import _sign_average, MechanicsModel
from .params import NeedleParams
from .predictor import CuttingPath


@dataclass(frozen=True)
class KinematicState:
    """The kinematic model's state: depth [m], tip deflection [m], heading [rad], bevel sign."""

    depth_m: float = 0.0
    tip_m: float = 0.0
    heading_rad: float = 0.0
    bevel_sign: int = 1


@dataclass(frozen=True)
class KinematicPrediction:
    """
    Predicted insertion from a state; continued from any node with ``state_at``.

    depth_m, tip_m, heading_rad : (N+1,) depth grid [m], tip deflection [m], heading [rad];
    start : the state it started from; rotations_m : the flip depths it applied (ascending).
    """

    depth_m: np.ndarray
    tip_m: np.ndarray
    heading_rad: np.ndarray
    start: KinematicState = KinematicState()
    rotations_m: tuple[float, ...] = ()

    @property
    def final_tip_m(self) -> float:
        return float(self.tip_m[-1])

    def state_at(self, depth_m: float) -> KinematicState:
        """The state at a grid depth (ValueError if not a node), to continue from there."""
        k = int(np.argmin(np.abs(self.depth_m - depth_m)))
        step = float(self.depth_m[1] - self.depth_m[0]) if self.depth_m.size > 1 else 0.0
        if abs(self.depth_m[k] - depth_m) > 1e-9 + 1e-6 * step:
            raise ValueError(f"depth {depth_m} m is not a node of this prediction's grid")
        # bevel direction at this depth: one flip per rotation at or before it
        flips = sum(1 for r in self.rotations_m if r <= self.depth_m[k] + 1e-12)
        return KinematicState(float(self.depth_m[k]), float(self.tip_m[k]),
                              float(self.heading_rad[k]), self.start.bevel_sign * (-1) ** flips)


@lru_cache(maxsize=8)
def fitted_curvature(params: NeedleParams, speed_mps: float = 0.002,
                     depth_m: float = 0.14) -> float:
    """Curvature [1/m] whose arc best fits (least squares) the mechanics model's straight run."""
    pred = MechanicsModel(params).predict(None, depth_m, speed_mps, [])
    x, y = pred.depth_m, pred.tip_m
    # y = kappa x^2 / 2 for small angles
    return float(2.0 * np.sum(y * x ** 2) / np.sum(x ** 4))


class KinematicModel:
    """
    The constant-curvature bicycle model; a ``needle_model.predictor.Predictor``.

    Parameters
    ----------
    curvature_per_m : kappa [1/m]; None: fitted to the mechanics model's straight insertion
        for ``params`` (``fitted_curvature``).
    params : needle and tissue parameters (default: Table 1).
    step_m : depth step of the prediction grid [m].
    """

    name = 'kinematic'

    def __init__(self, curvature_per_m: Optional[float] = None,
                 params: Optional[NeedleParams] = None, step_m: float = 5e-4) -> None:
        self.params = params if params is not None else NeedleParams()
        if curvature_per_m is None:
            curvature_per_m = fitted_curvature(self.params)
        if not (math.isfinite(curvature_per_m) and curvature_per_m >= 0):
            raise ValueError(f'curvature_per_m must be finite and >= 0, got {curvature_per_m!r}')
        if not (math.isfinite(step_m) and 1e-6 <= step_m <= 5e-3):
            raise ValueError(f'step_m must be in [1e-6, 5e-3] m, got {step_m!r}')
        self.curvature_per_m = float(curvature_per_m)
        self.step_m = step_m

    def initial_state(self, depth_m: float = 0.0, tip_m: float = 0.0,
                      cutting_path: CuttingPath = None, bevel_sign: int = 1,
                      speed_mps: float = 0.002,
                      flips_m: Optional[Sequence[float]] = None) -> KinematicState:
        """Return the state from feedback: the heading is the slope of the cutting path at d0."""
        if not (math.isfinite(depth_m) and math.isfinite(tip_m)):
            raise ValueError('depth_m and tip_m must be finite')
        if bevel_sign not in (1, -1):
            raise ValueError(f'bevel_sign must be +1 or -1, got {bevel_sign!r}')
        heading = 0.0
        if depth_m > 0:
            d = min(depth_m, 0.01)
            xs = np.array([depth_m - d, depth_m])
            if cutting_path is None:
                ys = np.array([tip_m * (depth_m - d) / depth_m, tip_m])
            elif callable(cutting_path):
                ys = np.asarray(cutting_path(xs), dtype=float)
            else:
                px, py = (np.asarray(a, dtype=float) for a in cutting_path)
                order = np.argsort(px)
                ys = np.interp(xs, px[order], py[order])
            heading = math.atan2(ys[1] - ys[0], d)
        return KinematicState(float(depth_m), float(tip_m), heading, bevel_sign)

    def _grid(self, d0: float, d1: float) -> np.ndarray:
        k = max(1, int(math.ceil((d1 - d0) / self.step_m - 1e-9)))
        return d0 + (d1 - d0) * np.arange(k + 1) / k

    def _run(self, state: KinematicState, depths: np.ndarray, sign: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        h = np.diff(depths)
        theta = state.heading_rad + np.concatenate(
            [[0.0], np.cumsum(sign * self.curvature_per_m * h, axis=-1)], axis=-1) \
            if sign.ndim == 1 else None
        if sign.ndim == 2:
            theta = state.heading_rad + np.concatenate(
                [np.zeros((sign.shape[0], 1)), np.cumsum(sign * self.curvature_per_m * h,
                                                         axis=1)], axis=1)
        mid = 0.5 * (theta[..., 1:] + theta[..., :-1])
        y = state.tip_m + np.concatenate(
            [np.zeros(theta.shape[:-1] + (1,)), np.cumsum(mid * h, axis=-1)], axis=-1)
        return y, theta

    def transfer(self, state: Optional[KinematicState], depth_end_m: float,
                 speed_mps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Exact linear map ``tip = free + T @ sign`` (same contract as MechanicsModel.transfer).

        Returns
        -------
        depths : (N+1,) [m]; free : (N+1,) [m]; T : (N+1, N) [m].

        """
        state = state or KinematicState()
        depths = self._grid(state.depth_m, depth_end_m)
        h = np.diff(depths)
        n = h.size
        zero = KinematicState(state.depth_m, state.tip_m, state.heading_rad, state.bevel_sign)
        free, _ = self._run(zero, depths, np.zeros(n))
        # unit sign on step j: theta gains kappa h_j from node j+1 on (half of it on step j)
        T = np.zeros((n + 1, n))
        kh = self.curvature_per_m * h
        for j in range(n):
            T[j + 1, j] = 0.5 * kh[j] * h[j]
            if j + 2 <= n:
                T[j + 2:, j] = 0.5 * kh[j] * h[j] + kh[j] * np.cumsum(h[j + 1:])
        return depths, free, T

    def predict(self, state: Optional[KinematicState], depth_end_m: float, speed_mps: float,
                rotations_m: Sequence[float] = ()) -> KinematicPrediction:
        """
        Predict the tip from ``state`` (None: fresh insertion) to ``depth_end_m`` [m].

        Parameters
        ----------
        rotations_m : depths [m] of 180-degree bevel rotations (any number, any order).
        """
        state = state or KinematicState()
        if not (math.isfinite(depth_end_m) and depth_end_m > state.depth_m):
            raise ValueError(f'depth_end_m must be > {state.depth_m}, got {depth_end_m}')
        rot = MechanicsModel._check_rotations(rotations_m, state.depth_m)
        depths = self._grid(state.depth_m, depth_end_m)
        sign = _sign_average(depths, rot, state.bevel_sign)
        y, theta = self._run(state, depths, sign)
        return KinematicPrediction(depths, y, theta, state, tuple(rot))

    def predict_batch(self, state: Optional[KinematicState], depth_end_m: float,
                      speed_mps: float, schedules: Sequence[Sequence[float]]
                      ) -> tuple[np.ndarray, np.ndarray]:
        state = state or KinematicState()
        depths = self._grid(state.depth_m, depth_end_m)
        sign = np.stack([_sign_average(depths, MechanicsModel._check_rotations(r, depths[0]),
                                       state.bevel_sign) for r in schedules])
        y, _ = self._run(state, depths, sign)
        return depths, y
