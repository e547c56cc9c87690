"""
The reachability floor on a model: the best final error any schedule reaches from the start.

The exact solver (``needle_mpc.exact``) on the fresh insertion with the target as the only cost
(``target_weight`` 1, a negligible rotation penalty) and the required clearance as the obstacle
margin (every model depth node keeps ``required_m`` from the obstacle's boundary), with at most
``u_max`` flips on the ``grid_m`` grid.  The model is linear in the bevel sign, so this is the
global optimum on the grid for that model (certified: every schedule is costed).

The evaluation's oracle (``needle_evaluation.oracle``) uses it on a run's own plant model and as
the first step of its search on the FE plant; the run report uses it on the nominal or the
calibrated model when the true plant is unknown (a recorded graph run).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Optional

import numpy as np

from needle_model.predictor import Predictor

from .controller import advance_path
from .exact import ExactSolver
from .problem import Problem, ProblemConfig
from .trajectories import DesiredPath, Obstacle


@dataclass(frozen=True)
class Floor:
    """The floor: final error [m], the schedule [m] and its clearance on the model [m]."""

    error_m: float
    flips_m: tuple[float, ...]
    clearance_m: float


def reach_problem(model: Predictor[Any], desired: DesiredPath, obstacle: Optional[Obstacle],
                  target_depth_m: float = 0.14, speed_mps: float = 2e-3, u_max: int = 3,
                  grid_m: float = 1e-3, required_m: float = 1e-3) -> Problem:
    """Pure targeting from the fresh start, ``required_m`` as the obstacle margin."""
    pc = ProblemConfig(horizon_m=0.0, target_depth_m=target_depth_m, u_max=u_max,
                       rotation_penalty_mm2=1e-9, grid_m=grid_m, target_weight=1.0,
                       obstacle_margin_m=required_m, speed_mps=speed_mps)
    return Problem(model, model.initial_state(), pc, desired, obstacle)


def reach_floor(model: Predictor[Any], desired: DesiredPath, obstacle: Optional[Obstacle],
                target_depth_m: float = 0.14, speed_mps: float = 2e-3, u_max: int = 3,
                grid_m: float = 1e-3, required_m: float = 1e-3) -> Floor:
    """The floor on ``model`` (module doc); error inf when no schedule keeps the clearance."""
    pb = reach_problem(model, desired, obstacle, target_depth_m, speed_mps, u_max, grid_m,
                       required_m)
    sol = ExactSolver().solve(pb)
    _s, d, y = advance_path(model, model.initial_state(), target_depth_m, speed_mps,
                            sorted(sol.rotations_m))
    target = (target_depth_m, float(desired(np.array([target_depth_m]))[0]))
    clear = obstacle.clearance_m(d, y) if obstacle is not None else math.inf
    if clear < required_m - 1e-9:
        return Floor(math.inf, tuple(sol.rotations_m), clear)
    err = math.hypot(float(d[-1]) - target[0], float(y[-1]) - target[1])
    return Floor(err, tuple(sol.rotations_m), clear)


__all__ = ['Floor', 'reach_floor', 'reach_problem']
