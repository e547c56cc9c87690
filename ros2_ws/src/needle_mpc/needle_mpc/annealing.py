"""
The paper's simulated annealing (Algorithm 6.2) on the same grid problem as the exact solver.

The decision variable is the number of rotations and their depths, encoded in the unit cube
[0, 1]^(1 + U_max) (x_0 -> m = floor(x_0 (U_max + 1)), x_1..x_m -> depths over the horizon,
snapped to the same grid so both solvers solve the same problem); a trial point is the current
point plus a step of length |N(0, 1)| T in a uniformly random direction (reflected into the
cube); a worse point is accepted with probability P = 1 / (1 + exp(Delta / (scale max(T))));
T = T0 / k with k the iteration; the run stops when the average change of the objective over
``stall_iters`` iterations is below ``tol`` or when the time budget t_c is spent.  Each
evaluation is one model prediction (``evaluation='predict'``, faithful) or the superposition
sum (``'superposition'``).  An obstacle violation adds ``violation_penalty`` per mm to the
objective.  ``SimulatedAnnealing`` satisfies ``needle_mpc.solution.Solver``.
"""

from dataclasses import dataclass
import math
import time
from typing import Any, Optional

import numpy as np

from .problem import Problem
from .solution import Solution


@dataclass(frozen=True)
class AnnealingConfig:
    """
    Settings of Algorithm 6.2.

    t0 : initial temperature (a step length in the unit cube of the decision variables).
    time_budget_s : t_c, the computation time limit [s] (the paper: 10 s).
    tol, stall_iters : stop when the mean |change| of the current objective over the last
        ``stall_iters`` iterations is below tol * max(1, |J|).
    reanneal : when stalled before the budget is spent, restart at T0 from the best point
        (keeps searching for the whole t_c) instead of stopping.
    cost_scale_mm2 : Delta is divided by this before the acceptance function.
    evaluation : 'predict' (one model prediction per evaluation) or 'superposition'.
    violation_penalty : objective added per mm of obstacle intrusion.
    max_iter : iteration cap; seed : random seed.
    """

    t0: float = 1.0
    time_budget_s: float = 10.0
    tol: float = 1e-6
    stall_iters: int = 500
    reanneal: bool = False
    cost_scale_mm2: float = 1.0
    evaluation: str = 'predict'
    violation_penalty: float = 1e3
    max_iter: int = 10_000_000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ('t0', 'time_budget_s', 'tol', 'cost_scale_mm2', 'violation_penalty'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'AnnealingConfig.{name} must be finite and > 0, got {v!r}')
        if self.evaluation not in ('predict', 'superposition'):
            raise ValueError(f"AnnealingConfig.evaluation must be 'predict' or "
                             f"'superposition', got {self.evaluation!r}")
        for name in ('stall_iters', 'max_iter'):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f'AnnealingConfig.{name} must be a positive integer, '
                                 f'got {v!r}')


class SimulatedAnnealing:
    """The paper's simulated annealing (Algorithm 6.2) on the same grid problem."""

    name = 'annealing'

    def __init__(self, config: Optional[AnnealingConfig] = None) -> None:
        self.config = config if config is not None else AnnealingConfig()

    def decode(self, problem: Problem, x: np.ndarray) -> np.ndarray:
        """Candidate indices of the schedule encoded by ``x`` (pairs at one depth cancel)."""
        U, R = problem.config.u_max, problem.n_candidates
        if R == 0 or U == 0:
            return np.zeros(0, dtype=int)
        m = min(U, int(x[0] * (U + 1)))
        idx = np.clip(np.rint(x[1:1 + m] * (R - 1)).astype(int), 0, R - 1)
        vals, counts = np.unique(idx, return_counts=True)
        return vals[counts % 2 == 1]

    def _objective(self, problem: Problem, idx: np.ndarray) -> tuple[float, float, float]:
        if self.config.evaluation == 'predict':
            cost, viol = problem.predict_cost(problem.candidates_m[idx])
        else:
            tips = problem.tips(idx)
            cost = problem.cost(idx)
            viol = problem.violation_of_tips(tips)
        return cost + self.config.violation_penalty * viol * 1e3, cost, viol

    def solve(self, problem: Problem) -> Solution:
        cfg = self.config
        t_start = time.perf_counter()
        rng = np.random.default_rng(cfg.seed)
        dim = 1 + problem.config.u_max
        x = rng.uniform(0.0, 1.0, dim)  # (1) a random initial point
        f, cost, viol = self._objective(problem, self.decode(problem, x))
        best = (f, cost, viol, self.decode(problem, x), 0.0)
        best_x = x.copy()
        evals, k, it, restarts = 1, 0, 0, 0
        changes: list[float] = []
        stop = 'budget'
        while True:
            if time.perf_counter() - t_start >= cfg.time_budget_s:
                break
            if it >= cfg.max_iter:
                stop = 'max_iter'
                break
            it += 1
            k += 1
            T = cfg.t0 / k  # (3) T = T0 / k
            direction = rng.normal(size=dim)
            direction /= np.linalg.norm(direction) + 1e-300
            y = x + abs(rng.normal()) * T * direction
            y = np.abs(y)  # reflect into [0, 1]
            y = 1.0 - np.abs(1.0 - np.mod(y, 2.0))
            idx = self.decode(problem, y)
            fy, cy, vy = self._objective(problem, idx)
            evals += 1
            delta = fy - f
            if delta <= 0.0:
                accept = True
            else:  # (2) P = 1 / (1 + exp(Delta / max(T)))
                z = delta / (cfg.cost_scale_mm2 * T)
                accept = z < 700.0 and rng.uniform() < 1.0 / (1.0 + math.exp(z))
            changes.append(abs(delta) if accept else 0.0)
            if accept:
                x, f = y, fy
                if fy < best[0]:
                    best = (fy, cy, vy, idx, time.perf_counter() - t_start)
                    best_x = y.copy()
            if len(changes) >= cfg.stall_iters:  # (4) average change below tolerance
                window = changes[-cfg.stall_iters:]
                if sum(window) / len(window) < cfg.tol * max(1.0, abs(f)):
                    if not cfg.reanneal:
                        stop = 'tolerance'
                        break
                    restarts += 1
                    k = 0
                    changes = []
                    # alternate restarts from a random point and from the best point
                    x = rng.uniform(0.0, 1.0, dim) if restarts % 2 else best_x.copy()
                    f = self._objective(problem, self.decode(problem, x))[0]
                    evals += 1
                if len(changes) > 4 * cfg.stall_iters:
                    del changes[:-cfg.stall_iters]
        idx = np.sort(best[3])
        rot = tuple(float(v) for v in problem.candidates_m[idx])
        return Solution(rot, float(best[1]), float(best[2]), evals,
                        time.perf_counter() - t_start, self.name,
                        {'iterations': it, 'stop': stop, 'restarts': restarts,
                         'time_to_best_s': best[4]})


def paper_annealing_config(**kwargs: Any) -> AnnealingConfig:
    """
    The paper's SA settings (Algorithm 6.2) with superposition evaluation.

    t_c = 10 s as the cap (the paper's t_max), T0 = 1, stop on the average-change tolerance
    (1e-6 relative over 500 iterations), no re-annealing, one seed; the superposition sum
    replaces the model prediction per evaluation (the same costs, much faster) so closed-loop
    runs stay short.  ``kwargs`` override fields.
    """
    base = {'t0': 1.0, 'time_budget_s': 10.0, 'tol': 1e-6, 'stall_iters': 500,
            'reanneal': False, 'evaluation': 'superposition'}
    base.update(kwargs)
    return AnnealingConfig(**base)
