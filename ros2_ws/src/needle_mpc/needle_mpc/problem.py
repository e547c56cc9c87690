"""
The NMPC optimal control problem of Algorithm 6.1 (eqs. 23-24) on a grid of rotation depths.

From a model state at the application depth d_a the decision is a set of bevel flips at depths
r_1 < ... < r_m (m <= U_max) on a grid of candidate depths in (d_a, d_end).  The cost is

    J = sum_k w_k ((tip_k - desired_k) / 1 mm)^2 + Lambda * m

over the model's depth nodes k of the horizon (the initial node excluded: nothing can change
it).  The path weights are the trapezoid weights of the (possibly non-uniform) depth grid, so
the path term is a depth average; ``target_weight`` moves that fraction of the weight onto the
final node (1.0: pure targeting, w_{N-1} = 1 as in the paper's example).  Errors are in mm,
so J is a weighted mean-square error [mm^2] and Lambda is in mm^2 per rotation.

The model is any ``needle_model.predictor.Predictor`` (the mechanics or the kinematic model):
the problem needs its ``transfer`` (the basis) and ``predict`` (the paper's evaluation) only.
With the superposition basis of the model (``MechanicsModel.rotation_responses``) the tip of a
schedule is ``base + sum_j c_j G[i_j]``, c_j = -2 s_0 (-1)^(j-1), exactly for the discrete
model, so J is a quadratic form in the selected rows; the Gram matrix and the cross terms are
precomputed here.  An optional obstacle is a hard constraint: the predicted tip must keep
``radius + margin`` from its centroid at every depth node, or ``radius + keep_out(depth)``
where that is more (the clearance tube of ``needle_mpc.clearance``, widening with the
lookahead).
"""

from dataclasses import dataclass
import math
from typing import Any, Callable, Optional, Sequence

import numpy as np

from needle_model.predictor import ModelState, Predictor

from .trajectories import DesiredPath, Obstacle

MM = 1e3  # metres -> millimetres


@dataclass(frozen=True)
class ProblemConfig:
    """
    The optimisation problem's settings (SI units, Lambda in mm^2 per rotation).

    horizon_m : prediction horizon in depth [m] (0: up to the target depth; scenario I: 0.02).
    target_depth_m : insertion ends there [m].
    u_max : most rotations in the horizon (sum u <= U_max).
    rotation_penalty_mm2 : Lambda of eq. 23.
    grid_m : resolution of the candidate rotation depths [m], on an absolute grid from 0.
    target_weight : fraction of the cost weight on the final node of the horizon, in [0, 1].
    obstacle_margin_m : extra clearance the predicted tip keeps from an obstacle's boundary [m].
    speed_mps : insertion speed [m/s].
    """

    horizon_m: float = 0.02
    target_depth_m: float = 0.14
    u_max: int = 3
    rotation_penalty_mm2: float = 0.05
    grid_m: float = 1e-3
    target_weight: float = 0.0
    obstacle_margin_m: float = 1e-3
    speed_mps: float = 2e-3

    def __post_init__(self) -> None:
        for name in ('horizon_m', 'target_depth_m', 'rotation_penalty_mm2', 'grid_m',
                     'target_weight', 'obstacle_margin_m', 'speed_mps'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f'ProblemConfig.{name} must be a finite number, got {v!r}')
        if isinstance(self.u_max, bool) or not isinstance(self.u_max, int) \
                or not 0 <= self.u_max <= 8:
            raise ValueError(f'ProblemConfig.u_max must be an integer in [0, 8], '
                             f'got {self.u_max!r}')
        if self.horizon_m < 0.0:
            raise ValueError(f'ProblemConfig.horizon_m must be >= 0, got {self.horizon_m}')
        if self.target_depth_m <= 0.0:
            raise ValueError(f'ProblemConfig.target_depth_m must be > 0, '
                             f'got {self.target_depth_m}')
        if self.rotation_penalty_mm2 < 0.0:
            raise ValueError(f'ProblemConfig.rotation_penalty_mm2 must be >= 0, '
                             f'got {self.rotation_penalty_mm2}')
        if not 1e-4 <= self.grid_m <= 2e-2:
            raise ValueError(f'ProblemConfig.grid_m must be in [1e-4, 2e-2] m, got {self.grid_m}')
        if not 0.0 <= self.target_weight <= 1.0:
            raise ValueError(f'ProblemConfig.target_weight must be in [0, 1], '
                             f'got {self.target_weight}')
        if self.obstacle_margin_m < 0.0:
            raise ValueError(f'ProblemConfig.obstacle_margin_m must be >= 0, '
                             f'got {self.obstacle_margin_m}')
        if self.speed_mps <= 0.0:
            raise ValueError(f'ProblemConfig.speed_mps must be > 0, got {self.speed_mps}')

    def horizon_end(self, depth_start_m: float) -> float:
        """Last depth of the horizon from ``depth_start_m`` [m]."""
        if self.horizon_m <= 0.0:
            return self.target_depth_m
        return min(depth_start_m + self.horizon_m, self.target_depth_m)


def candidate_depths(depth_start_m: float, depth_end_m: float, grid_m: float) -> np.ndarray:
    """Grid depths strictly inside (depth_start, depth_end), multiples of ``grid_m`` [m]."""
    eps = 1e-9
    first = math.floor((depth_start_m + eps) / grid_m) + 1
    last = math.ceil((depth_end_m - eps) / grid_m) - 1
    if last < first:
        return np.zeros(0)
    return np.arange(first, last + 1) * grid_m


def horizon_weights(depths_m: np.ndarray, target_weight: float) -> np.ndarray:
    """
    Cost weights w_k on the depth nodes: trapezoid path weights plus a final-node share.

    Returns
    -------
    w : (N+1,) non-negative, sum 1, w[0] = 0 (the initial node is fixed).
    """
    d = np.asarray(depths_m, dtype=float)
    w = np.zeros(d.size)
    if d.size < 2:
        return w
    h = np.diff(d)
    w[1:] += 0.5 * h
    w[1:-1] += 0.5 * h[1:]
    w *= (1.0 - target_weight) / w.sum()
    w[-1] += target_weight
    return w


def flip_coefficients(m: int, s0: int) -> np.ndarray:
    """Superposition multipliers c_j = -2 s_{j-1} of m sorted flips from bevel sign s0: (m,)."""
    return -2.0 * s0 * (-1.0) ** np.arange(m)


def superposition_basis(model: Predictor[Any], state: ModelState, depth_end_m: float,
                        speed_mps: float, candidates_m: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Build the basis of ``MechanicsModel.rotation_responses`` from one ``model.transfer`` call.

    Same definition (a flip inside a step enters as the step's mean sign).  A flip at r switches
    the sign on every step after r and on the share ``(hi - r) / (hi - lo)`` of the step that
    contains it, so G[r] is a reverse cumulative sum of the columns of T plus that share of one
    column: O(N^2) work instead of the O(R N^2) product of the step-share matrix with T.

    Returns
    -------
    depths : (N+1,) [m]; base : (N+1,) tip with no rotation [m]; G : (R, N+1) [m].
    """
    depths, free, T = model.transfer(state, depth_end_m, speed_mps)
    n = depths.size - 1
    base = free + T @ np.full(n, float(state.bevel_sign))
    r = np.asarray(candidates_m, dtype=float).reshape(-1)
    # tail[:, k] = sum_{j >= k} T[:, j]; tail[:, n] = 0
    tail = np.zeros((depths.size, n + 1))
    tail[:, :n] = np.cumsum(T[:, ::-1], axis=1)[:, ::-1]
    # step k holds r: depths[k] <= r < depths[k + 1] (clipped to the horizon)
    k = np.clip(np.searchsorted(depths, r, side='right') - 1, 0, n - 1)
    share = np.clip((depths[k + 1] - r) / (depths[k + 1] - depths[k]), 0.0, 1.0)
    G = tail[:, k + 1].T + share[:, None] * T[:, k].T
    return depths, base, np.ascontiguousarray(G)


def kink_shape(depths_m: np.ndarray, g_m: np.ndarray, r_m: float, length_m: float
               ) -> Callable[[np.ndarray], np.ndarray]:
    """
    The model's own kink: its response to switching the bevel force on, ``x`` after the switch.

    ``g_m`` is a row of the superposition basis (switched on at ``r_m``); the shape is that
    response up to ``length_m`` after the switch and held there beyond (0 before it): the tip's
    jump as the bevel force reverses at the tip, without the slow bend that follows.
    """
    def shape(x: np.ndarray) -> np.ndarray:
        xx = np.clip(np.asarray(x, dtype=float), 0.0, length_m)
        return np.interp(r_m + xx, depths_m, g_m) - np.interp(r_m, depths_m, g_m)
    return shape


def model_kink_m(model: Predictor[Any], depth_m: float, speed_mps: float, length_m: float
                 ) -> float:
    """
    The model's kink of a flip at ``depth_m`` [m].

    Twice its switch-on response ``length_m`` after the flip (``kink_shape``), on a straight
    needle inserted from the entry (the fresh start).
    """
    d0 = max(float(depth_m) - 2e-3, 0.0)
    dd = np.linspace(0.0, d0, max(2, int(d0 / 1e-3) + 1))
    state = model.initial_state(d0, 0.0, (dd, np.zeros_like(dd)), 1, speed_mps, [])
    end = float(depth_m) + length_m + 2e-3
    depths, _base, g = superposition_basis(model, state, end, speed_mps,
                                           np.array([float(depth_m)]))
    return 2.0 * float(kink_shape(depths, g[0], float(depth_m), length_m)(
        np.array([length_m]))[0])


@dataclass(frozen=True)
class KinkCorrection:
    """
    The flip response correction (``ControllerConfig.flip_kink_gain``).

    Each flip's kink is the model's less the fraction ``gain`` of it (a negative gain: more).

    fixed : the flips already fixed when the problem is built, (depth, bevel sign before it),
        executed, in progress or committed; from_m : where the prediction starts (the measured
        tip), which holds the part of a fixed flip's kink made before it.
    """

    gain: float
    length_m: float
    fixed: tuple[tuple[float, int], ...] = ()
    from_m: float = 0.0

    def shift(self, shape: Callable[[np.ndarray], np.ndarray], depths_m: np.ndarray
              ) -> np.ndarray:
        """The correction [m] of the path at ``depths_m`` for the fixed flips."""
        out = np.zeros(np.shape(depths_m))
        for f, s_prev in self.fixed:
            if f + self.length_m <= self.from_m:
                continue
            made = shape(np.array([self.from_m - f]))[0]
            # the flip's response is -2 s_prev times the switch-on response; the correction is
            # -gain times it, beyond the part made before the measured tip
            out += 2.0 * self.gain * s_prev * (shape(np.asarray(depths_m) - f) - made)
        return out


class Problem:
    """
    One NMPC problem instance: superposition basis, weights, desired path, constraint.

    Attributes
    ----------
    depths_m : (N+1,) model depth nodes of the horizon [m].
    desired_m : (N+1,) desired deflection at the nodes [m].
    weights : (N+1,) cost weights w_k (sum 1).
    base_m : (N+1,) predicted tip with no rotation [m].
    G_m : (R, N+1) tip response to switching the bevel force on from each candidate [m].
    candidates_m : (R,) candidate rotation depths [m].
    s0 : bevel sign at the start of the horizon.
    gram : (R, R) G W G^T [mm^2]; cross : (R,) G W (base - desired) [mm^2]; e0 : the
        no-rotation tracking cost [mm^2].
    """

    def __init__(self, model: Predictor[Any], state: Optional[ModelState],
                 config: ProblemConfig, desired: DesiredPath,
                 obstacle: Optional[Obstacle] = None,
                 keep_out: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                 kink: Optional[KinkCorrection] = None) -> None:
        self.model = model
        self.state: ModelState = state if state is not None else model.initial_state()
        self.config = config
        self.desired = desired
        self.obstacle = obstacle
        d0 = float(self.state.depth_m)
        d_end = config.horizon_end(d0)
        if not d_end > d0:
            raise ValueError(f'the horizon from {d0} m is empty (target depth '
                             f'{config.target_depth_m} m)')
        self.depth_end_m = d_end
        self.candidates_m = candidate_depths(d0, d_end, config.grid_m)
        self.depths_m, self.base_m, self.G_m = superposition_basis(
            model, self.state, d_end, config.speed_mps, self.candidates_m)
        self.s0 = int(self.state.bevel_sign)
        self.kink_shape: Optional[Callable[[np.ndarray], np.ndarray]] = None
        if kink is not None and kink.gain != 0.0 and self.n_candidates:
            # each candidate's own kink; the fixed flips (before the horizon) take the first
            # candidate's, the nearest the model has
            self.kink_shape = kink_shape(self.depths_m, self.G_m[0], float(self.candidates_m[0]),
                                         kink.length_m)
            G = self.G_m.copy()
            for j, r in enumerate(self.candidates_m):
                own = kink_shape(self.depths_m, self.G_m[j], float(r), kink.length_m)
                G[j] -= kink.gain * own(self.depths_m - r)
            self.G_m = G
            self.base_m = self.base_m + kink.shift(self.kink_shape, self.depths_m)
        self.desired_m = desired(self.depths_m)
        self.weights = horizon_weights(self.depths_m, config.target_weight)
        err = (self.base_m - self.desired_m) * MM
        Gs = self.G_m * MM
        wG = Gs * self.weights[None, :]
        self.gram = wG @ Gs.T
        self.cross = wG @ err
        self.e0 = float(np.sum(self.weights * err ** 2))
        # obstacle: the depth nodes where the constraint can bind, and the distance from the
        # centroid each must keep: radius + margin, or radius + keep_out(depth) where larger
        self.clear_m = 0.0
        self.window = np.zeros(0, dtype=int)
        self.clear_w = np.zeros(0)
        if obstacle is not None:
            clear = np.full(self.depths_m.size, obstacle.radius_m + config.obstacle_margin_m)
            if keep_out is not None:
                clear = np.maximum(clear, obstacle.radius_m + np.asarray(
                    keep_out(self.depths_m), dtype=float).reshape(-1))
            self.clear_m = float(clear.max())
            self.window = np.flatnonzero(np.abs(self.depths_m - obstacle.depth_m) < clear)
            self.clear_w = clear[self.window]

    @property
    def n_candidates(self) -> int:
        return int(self.candidates_m.size)

    # -------------------------------------------------------------- evaluation
    def tips(self, indices: Sequence[int]) -> np.ndarray:
        """Predicted tip (N+1,) [m] of flips at the candidates ``indices`` (any order)."""
        idx = np.sort(np.asarray(indices, dtype=int))
        c = flip_coefficients(idx.size, self.s0)
        return self.base_m + c @ self.G_m[idx] if idx.size else self.base_m.copy()

    def cost_of_tips(self, tips_m: np.ndarray, n_rotations: int) -> float:
        """Eq. 24 for a predicted tip trajectory on this problem's nodes [mm^2]."""
        e = (np.asarray(tips_m) - self.desired_m) * MM
        return float(np.sum(self.weights * e ** 2)
                     + self.config.rotation_penalty_mm2 * n_rotations)

    def violation_of_tips(self, tips_m: np.ndarray) -> float:
        """How far [m] the tip enters the obstacle's keep-out disc (0: feasible)."""
        if self.obstacle is None or self.window.size == 0:
            return 0.0
        t = np.asarray(tips_m)[self.window]
        dist = np.hypot(self.depths_m[self.window] - self.obstacle.depth_m,
                        t - self.obstacle.y_m)
        return float(max(0.0, float(np.max(self.clear_w - dist))))

    def cost(self, indices: Sequence[int]) -> float:
        """Quadratic-form cost of flips at candidate ``indices`` [mm^2] (O(m^2))."""
        idx = np.sort(np.asarray(indices, dtype=int))
        c = flip_coefficients(idx.size, self.s0)
        quad = c @ self.gram[np.ix_(idx, idx)] @ c if idx.size else 0.0
        return float(self.e0 + 2.0 * c @ self.cross[idx] + quad
                     + self.config.rotation_penalty_mm2 * idx.size)

    def indices_of(self, depths_m: Sequence[float]) -> np.ndarray:
        """Candidate indices of rotation depths on the grid (ValueError if off the grid)."""
        r = np.asarray(depths_m, dtype=float).reshape(-1)
        if r.size == 0:
            return np.zeros(0, dtype=int)
        if self.n_candidates == 0:
            raise ValueError('this problem has no candidate rotation depths')
        idx = np.clip(np.searchsorted(self.candidates_m, r), 0, self.n_candidates - 1)
        lo = np.clip(idx - 1, 0, None)
        idx = np.where(np.abs(self.candidates_m[lo] - r) < np.abs(self.candidates_m[idx] - r),
                       lo, idx)
        if np.any(np.abs(self.candidates_m[idx] - r) > 1e-9):
            raise ValueError(f'rotation depths {r.tolist()} are not all on the candidate grid')
        return idx

    def predict_cost(self, depths_m: Sequence[float]) -> tuple[float, float]:
        """
        Cost and obstacle violation by a full model prediction (the paper's evaluation).

        Returns
        -------
        (cost [mm^2], violation [m]).
        """
        r = sorted(float(x) for x in depths_m)
        pred = self.model.predict(self.state, self.depth_end_m, self.config.speed_mps, r)
        return self.cost_of_tips(pred.tip_m, len(r)), self.violation_of_tips(pred.tip_m)
