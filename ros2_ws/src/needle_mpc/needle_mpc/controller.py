"""
The NMPC loop of Algorithm 6.1 with the delay compensation of Sec. 6.2 (ROS-free).

At each sample the controller gets the latest measurement (the tracked tip at its depth, the
cutting path, the insertion depth and the bevel sign now, the flips already executed).  The
solve runs ahead by ``t_max``: the state at the application depth d_a = depth + V t_max is
predicted by the model from the measurement and the buffer of commands already sent (the
executed flips after the measured depth and the planned flips before d_a, which the robot will
perform while the solve runs); the problem is solved from that state with rotations only
beyond d_a; the plan sent is the buffered flips in (depth, d_a] followed by the new ones (each
``mpc/command`` message replaces the robot's plan, so committed flips are repeated).  Before
the insertion starts one solve from the fresh state provides the first command.

The controller is typed against two seams: the model is a ``needle_model.predictor.Predictor``
(``make_model``: the mechanics or the kinematic model) and the solver a
``needle_mpc.solution.Solver`` (``needle_mpc.solvers.make_solver``).
"""

from dataclasses import dataclass, field, replace
import math
import time
from typing import Any, Optional, Sequence, TypeVar

import numpy as np

from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_model.predictor import ModelState, Predictor

from .adaptation import CurvatureEstimator, Estimate
from .clearance import check_clearance, ClearanceCheck, ClearanceConfig
from .problem import Problem, ProblemConfig
from .solution import Solution, Solver
from .trajectories import cubic_around_obstacle, DesiredPath, Obstacle, straight_line


@dataclass(frozen=True)
class ControllerConfig:
    """
    problem : the optimisation settings; t_max_s : the time offset of the solve [s].

    min_lead_m : rotations are planned at least this far beyond d_a [m] (robot reaction).
    clearance : with an obstacle, the true-tip clearance every decision is checked against
        (``needle_mpc.clearance``); None: no check, no depth limit.
    """

    problem: ProblemConfig = field(default_factory=ProblemConfig)
    t_max_s: float = 0.5
    min_lead_m: float = 0.0
    clearance: Optional[ClearanceConfig] = field(default_factory=ClearanceConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_max_s) and self.t_max_s >= 0.0):
            raise ValueError(f'ControllerConfig.t_max_s must be finite and >= 0, '
                             f'got {self.t_max_s}')
        if not (math.isfinite(self.min_lead_m) and self.min_lead_m >= 0.0):
            raise ValueError(f'ControllerConfig.min_lead_m must be finite and >= 0, '
                             f'got {self.min_lead_m}')


@dataclass(frozen=True)
class Measurement:
    """
    What the controller knows at a sample (SI units).

    depth_m : insertion depth now; bevel_sign : bevel direction now (+1/-1).
    tip_depth_m, tip_m : the tracked tip (x = probe plane depth, y); None: not tracked yet.
    cutting_path : (depths, deflections) samples, or None (straight from the entry).
    executed_flips_m : depths of the flips performed so far (ascending).
    """

    depth_m: float
    bevel_sign: int = 1
    tip_depth_m: Optional[float] = None
    tip_m: Optional[float] = None
    cutting_path: Optional[tuple[np.ndarray, np.ndarray]] = None
    executed_flips_m: tuple[float, ...] = ()


@dataclass(frozen=True)
class PlanResult:
    """
    One controller output.

    plan_m : the rotation depths to send (ascending, all beyond the current depth).
    apply_depth_m : d_a; committed_m : buffered flips kept in (depth, d_a];
    solution : the solver's answer for the flips beyond d_a (None if the horizon was empty);
    predicted_depth_m, predicted_tip_m : the model's tip prediction from d_a under the plan;
    wall_s : the whole step's computation time [s].
    estimate : the adaptation's estimate after this sample's update (None without one).
    clearance : the obstacle clearance check of the plan, on the path predicted from the
        measurement (None: no obstacle or no check).
    path_depth_m, path_tip_m : the tip path predicted from the measured tip (through d_a,
        then the horizon under the plan) [m]; measured_depth_m : where it starts [m].
    """

    plan_m: tuple[float, ...]
    apply_depth_m: float
    committed_m: tuple[float, ...]
    solution: Optional[Solution]
    predicted_depth_m: np.ndarray
    predicted_tip_m: np.ndarray
    wall_s: float
    estimate: Optional[Estimate] = None
    clearance: Optional[ClearanceCheck] = None
    path_depth_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    path_tip_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    measured_depth_m: float = 0.0

    @property
    def depth_limit_m(self) -> float:
        """Where the insertion must stop under this decision (inf: no limit) [m]."""
        return self.clearance.depth_limit_m if self.clearance is not None else math.inf


def scenario(name: str, target_depth_m: float = 0.14, target_y_m: float = 0.0,
             obstacle: Optional[Obstacle] = None, distance_m: float = 3e-3,
             **problem_kw: Any) -> tuple[ProblemConfig, DesiredPath, Optional[Obstacle]]:
    """
    Build the paper's scenarios (Sec. 7.2) as (problem config, desired path, obstacle).

    'I': straight line to the target, horizon 20 mm, path tracking.  'II': cubic around a 4 mm
    obstacle at 70 mm (3 mm from its centroid), the whole insertion as horizon, half the weight
    on the target, the obstacle as a hard constraint.  ``problem_kw`` overrides ProblemConfig.
    """
    if name == 'I':
        cfg = ProblemConfig(horizon_m=0.02, target_depth_m=target_depth_m, u_max=3,
                            target_weight=0.0)
        return replace(cfg, **problem_kw), straight_line(target_depth_m, target_y_m), None
    if name == 'II':
        ob = obstacle if obstacle is not None else Obstacle(0.07, 0.0, 0.002)
        # Lambda 0.5 mm^2: tuned on 20 seeded closed loops (0.05 / 0.3 / 0.5 / 1.0 gave at most
        # 13 / 7 / 6 / 6 rotations with e_max 0.51 / 0.79 / 1.07 / 1.40 mm; docs/evaluation.md)
        cfg = ProblemConfig(horizon_m=0.0, target_depth_m=target_depth_m, u_max=3,
                            target_weight=0.5, obstacle_margin_m=1.25e-3,
                            rotation_penalty_mm2=0.5)
        path = cubic_around_obstacle(ob, distance_m, target_depth_m, target_y_m)
        return replace(cfg, **problem_kw), path, ob
    raise ValueError(f"scenario must be 'I' or 'II', got {name!r}")


MODELS = ('mechanics', 'kinematic')

S = TypeVar('S', bound=ModelState)


def make_model(name: str = 'mechanics', params: Optional[NeedleParams] = None,
               options: Optional[ModelOptions] = None) -> Predictor[Any]:
    """
    The controller's predictor: 'mechanics' (the paper's model) or 'kinematic' (the baseline).

    'kinematic' is needle_model's small-angle bicycle model with the curvature fitted to the
    mechanics model's straight insertion for ``params``, on the same depth step as ``options``.
    Both are ``Predictor``s (``transfer`` / ``predict`` / ``initial_state``), so every solver
    applies.
    """
    params = params if params is not None else NeedleParams()
    options = options if options is not None else ModelOptions(n_modes=4, step_m=5e-4)
    if name == 'mechanics':
        return MechanicsModel(params, options)
    if name == 'kinematic':
        return KinematicModel(params=params, step_m=options.step_m)
    raise ValueError(f'model must be one of {MODELS}, got {name!r}')


def advance_state(model: Predictor[S], state: S, depth_to_m: float, speed_mps: float,
                  flips_m: Sequence[float]) -> S:
    """
    Model state at ``depth_to_m`` after the flips in [state depth, depth_to] (m).

    A flip at the start depth acts from the start (the model's sign input accepts it); one at
    ``depth_to_m`` only switches the returned state's bevel sign.  Any ``Predictor`` applies:
    the state is continued through its prediction's ``state_at``.
    """
    return advance_path(model, state, depth_to_m, speed_mps, flips_m)[0]


def advance_path(model: Predictor[S], state: S, depth_to_m: float, speed_mps: float,
                 flips_m: Sequence[float]) -> tuple[S, np.ndarray, np.ndarray]:
    """
    ``advance_state`` that also returns the tip path on the way.

    Returns
    -------
    (state at depth_to_m, depths (K,) [m], tip deflections (K,) [m]) with K >= 1 model nodes
    from the start depth to depth_to_m.
    """
    eps = 1e-9
    d0 = float(state.depth_m)
    used = sorted(max(float(r), d0) for r in flips_m if d0 - eps <= r <= depth_to_m + eps)
    sign = int(state.bevel_sign) * (-1) ** len(used)
    if depth_to_m <= d0 + eps:
        return replace(state, bevel_sign=sign), np.array([d0]), np.array([float(state.tip_m)])
    pred = model.predict(state, depth_to_m, speed_mps, used)
    end = pred.state_at(float(pred.depth_m[-1]))
    return replace(end, bevel_sign=sign), np.asarray(pred.depth_m), np.asarray(pred.tip_m)


class NmpcController:
    """
    Receding-horizon controller with delay compensation.

    Parameters
    ----------
    model : the predictor, a ``needle_model.predictor.Predictor``: MechanicsModel or
        KinematicModel (``make_model``).
    solver : a ``needle_mpc.solution.Solver``, ``solve(Problem) -> Solution`` (ExactSolver,
        SimulatedAnnealing, NoRotation; ``make_solver``).
    desired : the desired tip path; obstacle : optional hard constraint.
    """

    def __init__(self, model: Predictor[Any], solver: Solver, desired: DesiredPath,
                 config: Optional[ControllerConfig] = None,
                 obstacle: Optional[Obstacle] = None,
                 adaptation: Optional[CurvatureEstimator] = None) -> None:
        self.nominal_model = model
        self.model = model
        self.adaptation = adaptation
        self.solver = solver
        self.desired = desired
        self.config = config if config is not None else ControllerConfig()
        self.obstacle = obstacle
        self.sent_plan: tuple[float, ...] = ()
        self.solves = 0
        self.escapes = 0  # decisions that took the escape plan (clearance check near a limit)

    def reset(self) -> None:
        self.sent_plan = ()
        self.solves = 0
        self.escapes = 0
        self.model = self.nominal_model
        if self.adaptation is not None:
            self.adaptation.reset()

    def apply_depth(self, depth_m: float) -> float:
        """d_a = depth + V t_max, capped below the target depth [m]."""
        pc = self.config.problem
        return min(depth_m + pc.speed_mps * self.config.t_max_s, pc.target_depth_m)

    def predict_apply_state(self, meas: Measurement, d_apply: float,
                            committed: Sequence[float]) -> ModelState:
        """
        Predict the model state at d_apply from the measurement and the command buffer.

        The flips between the measured depth and d_apply are the executed ones after the
        measurement plus the committed (sent, not yet executed) ones.
        """
        return self._apply_state_and_path(meas, d_apply, committed)[0]

    def _apply_state_and_path(self, meas: Measurement, d_apply: float,
                              committed: Sequence[float]
                              ) -> tuple[ModelState, float, np.ndarray, np.ndarray]:
        """``predict_apply_state`` with the measured depth and the predicted path to d_apply."""
        model = self.model
        speed = self.config.problem.speed_mps
        if meas.tip_depth_m is None or meas.tip_m is None or meas.tip_depth_m <= 0.0:
            d_meas, state = 0.0, model.initial_state(bevel_sign=1)
            replay = list(meas.executed_flips_m)
        else:
            d_meas = float(meas.tip_depth_m)
            after = [r for r in meas.executed_flips_m if r > d_meas]
            sign_meas = meas.bevel_sign * (-1) ** len(after)
            state = model.initial_state(d_meas, float(meas.tip_m), meas.cutting_path,
                                        int(sign_meas), speed)
            replay = after
        replay = sorted([r for r in replay if r > d_meas] + list(committed))
        end, depths, tips = advance_path(model, state, d_apply, speed, replay)
        return end, d_meas, depths, tips

    def step(self, meas: Measurement) -> PlanResult:
        """One sample of Algorithm 6.1 with delay compensation; updates the sent plan."""
        t0 = time.perf_counter()
        for name in ('depth_m', 'tip_depth_m', 'tip_m'):
            v = getattr(meas, name)
            if v is not None and not math.isfinite(float(v)):
                raise ValueError(f'Measurement.{name} must be finite, got {v!r}')
        if meas.bevel_sign not in (1, -1):
            raise ValueError(f'Measurement.bevel_sign must be +1 or -1, got {meas.bevel_sign!r}')
        estimate = None
        if self.adaptation is not None:  # the bevel-force scale from the tracked history
            self.adaptation.update(meas.cutting_path, meas.executed_flips_m)
            self.model = self.adaptation.controller_model()
            estimate = self.adaptation.estimate()
        d_now = float(meas.depth_m)
        d_apply = self.apply_depth(d_now)
        done = meas.executed_flips_m
        committed = tuple(r for r in self.sent_plan if d_now - 1e-9 <= r <= d_apply + 1e-9
                          and not any(abs(r - e) <= 1e-9 for e in done))
        pc = self.config.problem
        solution = None
        pdepth, ptip = np.zeros(0), np.zeros(0)
        new: tuple[float, ...] = ()
        check_cfg = self.config.clearance if self.obstacle is not None else None
        state, d_meas, seg_d, seg_y = self._apply_state_and_path(meas, d_apply, committed)
        problem: Optional[Problem] = None
        if pc.horizon_end(d_apply) > d_apply + pc.grid_m + self.config.min_lead_m:
            keep_out = None
            if check_cfg is not None:  # plan inside a tube wider than the check's
                def keep_out(depths: np.ndarray, c: ClearanceConfig = check_cfg,
                             d0: float = d_meas) -> np.ndarray:
                    return c.plan_keep_out(depths - d0)
            problem = Problem(self.model, state, pc, self.desired, self.obstacle, keep_out)
            if problem.n_candidates:
                solution = self.solver.solve(problem)
                new = tuple(r for r in solution.rotations_m
                            if r > d_apply + self.config.min_lead_m - 1e-12)
            pdepth = problem.depths_m
            ptip = problem.tips(problem.indices_of(new)) if new else problem.base_m
        check = None
        path_d, path_y = self._whole_path(seg_d, seg_y, pdepth, ptip)
        if check_cfg is not None and self.obstacle is not None and path_d.size:
            check = check_clearance(path_d, path_y, d_meas, self.obstacle, check_cfg,
                                    from_depth_m=d_now)
            if not check.ok and check.depth_limit_m < d_now + check_cfg.escape_within_m \
                    and problem is not None and problem.n_candidates:
                # the limit is near: before stopping, the plan that keeps the check's own
                # clearance (uncapped, k sigma) if one does, the cheapest of those
                esc, e_sol = self._escape(state, d_meas, check_cfg)
                e_new = tuple(r for r in e_sol.rotations_m
                              if r > d_apply + self.config.min_lead_m - 1e-12)
                e_tip = esc.tips(esc.indices_of(e_new)) if e_new else esc.base_m
                e_d, e_y = self._whole_path(seg_d, seg_y, esc.depths_m, e_tip)
                e_check = check_clearance(e_d, e_y, d_meas, self.obstacle, check_cfg,
                                          from_depth_m=d_now)
                if e_check.ok or e_check.depth_limit_m > check.depth_limit_m:
                    self.escapes += 1
                    new, solution, check = e_new, e_sol, e_check
                    pdepth, ptip, path_d, path_y = esc.depths_m, e_tip, e_d, e_y
        plan = tuple(sorted(committed + new))
        self.sent_plan = plan
        self.solves += 1
        return PlanResult(plan, d_apply, committed, solution, pdepth, ptip,
                          time.perf_counter() - t0, estimate, check, path_d, path_y, d_meas)

    @staticmethod
    def _whole_path(seg_d: np.ndarray, seg_y: np.ndarray, pdepth: np.ndarray,
                    ptip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The path from the measured tip: to d_apply, then the problem's horizon."""
        if not pdepth.size:
            return seg_d, seg_y
        return np.concatenate([seg_d, pdepth[1:]]), np.concatenate([seg_y, ptip[1:]])

    def _escape(self, state: ModelState, d_meas: float, check_cfg: ClearanceConfig
                ) -> tuple[Problem, Solution]:
        """The problem with the check's tube as its constraint, solved (least violation)."""
        def keep_out(depths: np.ndarray) -> np.ndarray:
            return check_cfg.keep_out(depths - d_meas)
        pb = Problem(self.model, state, self.config.problem, self.desired, self.obstacle,
                     keep_out)
        return pb, self.solver.solve(pb)
