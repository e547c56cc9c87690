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
from typing import Any, Callable, Optional, Sequence, TypeVar

import numpy as np

from needle_common.geometry import ScenarioGeometry
from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel, ModelOptions, STEERING_MODES
from needle_model.params import NeedleParams
from needle_model.predictor import measured_state, ModelState, Predictor

from .adaptation import CurvatureEstimator, Estimate
from .clearance import check_clearance, ClearanceCheck, ClearanceConfig
from .problem import KinkCorrection, Problem, ProblemConfig
from .solution import Solution, Solver
from .trajectories import (
    cubic_around_obstacle,
    DesiredPath,
    Obstacle,
    obstacle_of,
    straight_line,
)


@dataclass(frozen=True)
class ControllerConfig:
    """
    problem : the optimisation settings; t_max_s : the time offset of the solve [s].

    min_lead_m : rotations are planned at least this far beyond d_a [m] (robot reaction).
    max_rotations : the most rotations of the whole insertion, executed, committed and planned
        (the paper's 7, Sec. 7.2: each rotation twists the tissue); each plan takes at most
        the rest (and U_max); 0: no limit.
    clearance : with an obstacle, the true-tip clearance every decision is checked against
        (``needle_mpc.clearance``); None: no check, no depth limit.
    robust_z : with an obstacle and the mechanics model, plan against bevel-force scale
        scenarios theta (1 + z sigma) for each z here besides z = 0 (the model planned with),
        sigma the adaptation's std (``robust_prior_std`` without one): the cost is the
        scenarios' weighted mean and the obstacle constraint must hold in every scenario, so
        the side, the margin and the first flips are chosen for the whole remaining path's
        uncertainty from the start (empty: the nominal plan only; default -1.5, +1.5).
    robust_weight : the weight of each extra scenario (the nominal one has the rest).
    robust_prior_std : sigma of theta without an adaptation, or before it is trusted.
    robust_min_std : the least sigma of the scenarios once the adaptation is trusted: its std
        is statistical (how well the tracked history determines theta) and shrinks with the
        data, while the model's own error over the remaining path does not.
    flip_kink_gain : the flip response correction (``needle_mpc.problem.KinkCorrection``):
        each flip's kink, the tip's jump in the ``flip_kink_length_m`` after it, is taken as
        the model's less this fraction of it, in the plan, the check and the path to d_a; 0
        (the default) is the model.  ``scripts/calibrate_clearance.py`` fits it (0.134 with tip
        sensing, 0.122 through ultrasound on seeds 0-19); it moves neither chain's frontier
        (docs/needle_mpc.md, "The flip's kink"), so it stays off.
    """

    problem: ProblemConfig = field(default_factory=ProblemConfig)
    t_max_s: float = 0.5
    min_lead_m: float = 0.0
    max_rotations: int = 7
    clearance: Optional[ClearanceConfig] = field(default_factory=ClearanceConfig)
    # the bevel-force scenarios theta (1 -+ 1.5 sigma) beside the nominal model: issue 29,
    # session 5, with the 8-mode model they keep a rotation for the tissue being otherwise than
    # modelled (without them 2 of 10 ultrasound tuning runs took a single flip that ended 0.7
    # and 2.0 mm off, where the oracle flips thrice; docs/evaluation.md)
    robust_z: tuple[float, ...] = (-1.5, 1.5)
    robust_weight: float = 0.25
    robust_prior_std: float = 0.2
    # session 6: once trusted, the adaptation's std was 0.02-0.025 in the ultrasound runs, so
    # the scenarios collapsed onto the nominal model; with the tracker's trailing removed, 2 of
    # 10 ultrasound tuning runs then took a single flip and ended 1.1 and 2.0 mm off (their
    # oracles reach 0.04 and 0.00 mm).  0.1 is the model's own error: its mean |error| 60 mm
    # ahead (0.33 mm, issue 28's fresh seeds) over the bevel's deflection in 60 mm from a
    # straight start (3.6 mm)
    robust_min_std: float = 0.1
    # the flip response correction (docs/needle_mpc.md, "The flip's kink"): 0 is the model
    flip_kink_gain: float = 0.0
    flip_kink_length_m: float = 2e-3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_max_s) and self.t_max_s >= 0.0):
            raise ValueError(f'ControllerConfig.t_max_s must be finite and >= 0, '
                             f'got {self.t_max_s}')
        if isinstance(self.max_rotations, bool) or not isinstance(self.max_rotations, int) \
                or not 0 <= self.max_rotations <= 100:
            raise ValueError(f'ControllerConfig.max_rotations must be an integer in [0, 100], '
                             f'got {self.max_rotations!r}')
        if not (math.isfinite(self.min_lead_m) and self.min_lead_m >= 0.0):
            raise ValueError(f'ControllerConfig.min_lead_m must be finite and >= 0, '
                             f'got {self.min_lead_m}')
        object.__setattr__(self, 'robust_z', tuple(float(z) for z in self.robust_z))
        if not all(math.isfinite(z) and z != 0.0 and abs(z) <= 4.0 for z in self.robust_z):
            raise ValueError(f'ControllerConfig.robust_z must be non-zero numbers in [-4, 4], '
                             f'got {self.robust_z}')
        if not 0.0 <= self.robust_weight * len(self.robust_z) < 1.0:
            raise ValueError(f'ControllerConfig.robust_weight times the scenarios must be in '
                             f'[0, 1), got {self.robust_weight} x {len(self.robust_z)}')
        for name in ('robust_prior_std', 'robust_min_std'):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f'ControllerConfig.{name} must be in [0, 1], got {v}')
        if not (math.isfinite(self.flip_kink_gain) and -1.0 < self.flip_kink_gain < 1.0):
            raise ValueError(f'ControllerConfig.flip_kink_gain must be in (-1, 1), '
                             f'got {self.flip_kink_gain!r}')
        if not (math.isfinite(self.flip_kink_length_m) and 0.0 < self.flip_kink_length_m <= 0.02):
            raise ValueError(f'ControllerConfig.flip_kink_length_m must be in (0, 0.02] m, '
                             f'got {self.flip_kink_length_m!r}')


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


# Scenario I's target weight.  The paper's scenario I tracks the line "regardless of the target
# position" (Sec. 7.2): weight 0, path tracking, kept for the paper-sa controller and as an
# option (--target-weight 0, the nmpc's target_weight).  The nmpc puts 0.7 of the cost on the
# horizon's last node, 20 mm ahead on the line and the target in the last 20 mm: the paper's
# Table 3 scores the final error, and with path tracking a final drift of 0.3 mm over the last
# 20 mm costs less than the rotation penalty.  Measured in session 3 on the tuning seeds, kept
# off then because every ultrasound run ended on the + side; session 4 traced that to a flip
# inside the hand pre-insertion that all those runs shared, which session 9 removed.  Session
# 10, fresh seeds, weight 0 -> 0.7: through ultrasound (1080000-1080049, adaptation) e_mean
# 0.135 -> 0.103 mm, e_max 0.302 -> 0.329 mm, rotations 5.5 -> 4.0 (at most 7 -> 5), 28 of 50
# runs end on the + side; tip sensing (1080000-1080019) e_mean 0.183 -> 0.064 mm, e_max 0.344
# -> 0.277 mm; the calibrated model (issue 28, tip, 1080100-1080139) e_mean 0.198 -> 0.073 mm,
# e_max 0.401 -> 0.208 mm (docs/evaluation.md, "Scenario I's target weight")
SCENARIO_I_TARGET_WEIGHT = 0.7
PAPER_SCENARIO_I_TARGET_WEIGHT = 0.0

# Scenario II's Lambda (eq. 23) [mm^2].  0.1 from session 5 (0.5 kept 1-flip plans that end
# far from the target); session 11: 0.05, as the narrower ultrasound tube brought 1-flip plans
# back (5 of 50 runs through ultrasound, seeds 1080400-1080449, ending 0.46-1.03 mm off with
# oracles of 0.00-0.05 mm: two more flips cost 0.2 mm^2, more than their gain in the target
# term); with 0.05 those 5 ended 0.02-0.51 mm off with 3 flips, the other 45 unchanged, and the
# tip chain unchanged on 1080300-1080349 (docs/evaluation.md, "Issue 29, session 11")
SCENARIO_II_ROTATION_PENALTY_MM2 = 0.05

# the paper's geometry (Sec. 7.2): target at 140 mm, a 4 mm obstacle at 70 mm, the path 3 mm
# from its centroid (scenario I ignores the obstacle); the scenario files give the same numbers
PAPER = ScenarioGeometry(obstacle_radius_m=0.002)


def scenario(name: str, target_depth_m: Optional[float] = None,
             target_y_m: Optional[float] = None, obstacle: Optional[Obstacle] = None,
             distance_m: Optional[float] = None, geometry: Optional[ScenarioGeometry] = None,
             literal: bool = False,
             **problem_kw: Any) -> tuple[ProblemConfig, DesiredPath, Optional[Obstacle]]:
    """
    Build the paper's scenarios (Sec. 7.2) as (problem config, desired path, obstacle).

    'I': straight line to the target, horizon 20 mm, ``target_weight``
    ``SCENARIO_I_TARGET_WEIGHT`` (0.7: most of the cost on the horizon's last node, the target
    in the last 20 mm; the paper's literal path tracking, weight 0, is
    ``PAPER_SCENARIO_I_TARGET_WEIGHT``, the paper-sa controller's).  'II': cubic around a 4 mm
    obstacle at 70 mm (3 mm from its centroid), the whole insertion as horizon, half the weight
    on the target, the obstacle as a hard constraint.  The target, obstacle and path distance
    are ``geometry``'s (a scenario file's, ``needle_common.geometry``; default ``PAPER``, the
    paper's numbers) unless given as arguments.  ``literal``: the paper's own cost where ours
    differs (scenario I's weight 0; the paper-sa controller's).  ``problem_kw`` overrides
    ProblemConfig.
    """
    geo = geometry if geometry is not None else PAPER
    target_depth_m = geo.target_m[0] if target_depth_m is None else target_depth_m
    target_y_m = geo.target_m[1] if target_y_m is None else target_y_m
    distance_m = geo.obstacle_distance_m if distance_m is None else distance_m
    if name == 'I':
        cfg = ProblemConfig(horizon_m=0.02, target_depth_m=target_depth_m, u_max=3,
                            target_weight=PAPER_SCENARIO_I_TARGET_WEIGHT if literal
                            else SCENARIO_I_TARGET_WEIGHT)
        return replace(cfg, **problem_kw), straight_line(target_depth_m, target_y_m), None
    if name == 'II':
        ob = obstacle if obstacle is not None else obstacle_of(geo)
        # Lambda SCENARIO_II_ROTATION_PENALTY_MM2 (0.05 since session 11, 0.1 from session 5)
        # and the margin at the required 1.0 mm clearance (the clearance tube,
        # needle_mpc.clearance, adds the prediction's uncertainty): issue 29, session 5, on the
        # tuning seeds 0-19 with the 8-mode model (a 1.25 mm margin bound the plan above the
        # tube).  Session 1 had Lambda 0.5 and 1.25 mm (docs/evaluation.md)
        cfg = ProblemConfig(horizon_m=0.0, target_depth_m=target_depth_m, u_max=3,
                            target_weight=0.5, obstacle_margin_m=1.0e-3,
                            rotation_penalty_mm2=SCENARIO_II_ROTATION_PENALTY_MM2)
        path = cubic_around_obstacle(ob, distance_m, target_depth_m, target_y_m)
        return replace(cfg, **problem_kw), path, ob
    raise ValueError(f"scenario must be 'I' or 'II', got {name!r}")


MODELS = ('mechanics', 'kinematic')


def controller_model_options() -> ModelOptions:
    """The controllers' default ModelOptions: needle_model's STEERING_MODES, a 0.5 mm step."""
    return ModelOptions(n_modes=STEERING_MODES, step_m=5e-4)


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
    options = options if options is not None else controller_model_options()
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


def stack_problems(parts: Sequence[tuple[Problem, float]]) -> Problem:
    """
    One problem whose nodes are those of ``parts`` (problems on one candidate grid, weights).

    Its cost is the weighted sum of the parts' costs and its obstacle constraint is every
    part's (the exact solvers need only the stacked arrays).  Its ``tips`` are the stacked
    tips: use the parts' own for a path.
    """
    first = parts[0][0]
    out = object.__new__(Problem)
    out.__dict__.update(first.__dict__)
    sizes = [p.depths_m.size for p, _w in parts]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out.depths_m = np.concatenate([p.depths_m for p, _w in parts])
    out.base_m = np.concatenate([p.base_m for p, _w in parts])
    out.G_m = np.ascontiguousarray(np.hstack([p.G_m for p, _w in parts]))
    out.desired_m = np.concatenate([p.desired_m for p, _w in parts])
    out.weights = np.concatenate([p.weights * w for p, w in parts])
    out.gram = sum(p.gram * w for p, w in parts)
    out.cross = sum(p.cross * w for p, w in parts)
    out.e0 = float(sum(p.e0 * w for p, w in parts))
    out.window = np.concatenate([p.window + o for (p, _w), o in zip(parts, offsets)])
    out.clear_w = np.concatenate([p.clear_w for p, _w in parts])
    out.clear_m = max(p.clear_m for p, _w in parts)
    return out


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
        self.last_limit_m = math.inf  # the depth limit the last decision sent [m]
        self._scenario_models: dict[float, MechanicsModel] = {}

    def set_speed(self, speed_mps: float) -> None:
        """
        Plan for the insertion speed the driver runs at (m/s; its ``robot/insertion_speed``).

        The predictions and the delay compensation (``apply_depth``) use it from the next
        step; the online adaptation's predictions too.  ``ValueError`` unless finite and > 0.
        """
        if not (math.isfinite(speed_mps) and speed_mps > 0.0):
            raise ValueError(f'insertion speed must be finite and > 0, got {speed_mps} m/s')
        if speed_mps == self.config.problem.speed_mps:
            return
        self.config = replace(self.config,
                              problem=replace(self.config.problem, speed_mps=float(speed_mps)))
        if self.adaptation is not None:
            self.adaptation.speed = float(speed_mps)

    def reset(self) -> None:
        self.sent_plan = ()
        self.solves = 0
        self.escapes = 0
        self.last_limit_m = math.inf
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
                              committed: Sequence[float], model: Optional[Predictor[Any]] = None
                              ) -> tuple[ModelState, float, np.ndarray, np.ndarray]:
        """``predict_apply_state`` with the measured depth and the predicted path to d_apply."""
        model = model if model is not None else self.model
        speed = self.config.problem.speed_mps
        # at the measured tip, or the fresh start when there is none or it lies within the hand
        # pre-insertion (needle_model.predictor.measured_state: the predictor node's rule too)
        state, d_meas, replay = measured_state(model, meas.tip_depth_m, meas.tip_m,
                                               meas.cutting_path, meas.bevel_sign,
                                               meas.executed_flips_m, speed)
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
        left = self.config.max_rotations - len(done) - len(committed)
        if self.config.max_rotations > 0 and pc.u_max > left:
            # the insertion's rotation budget: this plan takes at most what is left
            pc = replace(pc, u_max=max(left, 0))
        solution = None
        pdepth, ptip = np.zeros(0), np.zeros(0)
        new: tuple[float, ...] = ()
        check_cfg = self.config.clearance if self.obstacle is not None else None
        state, d_meas, seg_d, seg_y = self._apply_state_and_path(meas, d_apply, committed)
        kink = self._kink(meas, committed, int(state.bevel_sign), d_meas)
        problem: Optional[Problem] = None
        if pc.horizon_end(d_apply) > d_apply + pc.grid_m + self.config.min_lead_m:
            keep_out = None
            if check_cfg is not None:  # plan inside a tube wider than the check's
                def keep_out(depths: np.ndarray, c: ClearanceConfig = check_cfg,
                             d0: float = d_meas) -> np.ndarray:
                    return c.plan_keep_out(depths - d0)
            problem = Problem(self.model, state, pc, self.desired, self.obstacle, keep_out,
                              kink)
            if problem.kink_shape is not None and kink is not None:
                seg_y = seg_y + kink.shift(problem.kink_shape, seg_d)
            if problem.n_candidates:
                robust = self._robust_problem(problem, meas, d_apply, committed, keep_out,
                                              estimate, kink)
                solution = self.solver.solve(robust if robust is not None else problem)
                new = tuple(r for r in solution.rotations_m
                            if r > d_apply + self.config.min_lead_m - 1e-12)
            pdepth = problem.depths_m
            ptip = problem.tips(problem.indices_of(new)) if new else problem.base_m
        check = None
        path_d, path_y = self._whole_path(seg_d, seg_y, pdepth, ptip)
        if check_cfg is not None and self.obstacle is not None and path_d.size:
            # the path this decision can still limit: from d_a (limit_from_apply), where its
            # plan and its limit take effect; the stretch before it was the previous decision's,
            # and where that one's limit holds the needle short of d_a, from that limit on (a
            # needle held there does not reach d_a: a deeper limit would release it)
            d_from = max(d_now, min(d_apply, self.last_limit_m)) \
                if check_cfg.limit_from_apply else d_now
            check = check_clearance(path_d, path_y, d_meas, self.obstacle, check_cfg,
                                    from_depth_m=d_from)
            if not check.ok and check.depth_limit_m < d_now + check_cfg.escape_within_m \
                    and problem is not None and problem.n_candidates:
                # the limit is near: before stopping, the plan that keeps the check's own
                # clearance (uncapped, k sigma) if one does, the cheapest of those
                esc, e_sol = self._escape(state, d_meas, check_cfg, pc, kink)
                e_new = tuple(r for r in e_sol.rotations_m
                              if r > d_apply + self.config.min_lead_m - 1e-12)
                e_tip = esc.tips(esc.indices_of(e_new)) if e_new else esc.base_m
                e_d, e_y = self._whole_path(seg_d, seg_y, esc.depths_m, e_tip)
                e_check = check_clearance(e_d, e_y, d_meas, self.obstacle, check_cfg,
                                          from_depth_m=d_from)
                if e_check.ok or e_check.depth_limit_m > check.depth_limit_m:
                    self.escapes += 1
                    new, solution, check = e_new, e_sol, e_check
                    pdepth, ptip, path_d, path_y = esc.depths_m, e_tip, e_d, e_y
        plan = tuple(sorted(committed + new))
        self.sent_plan = plan
        self.last_limit_m = check.depth_limit_m if check is not None else math.inf
        self.solves += 1
        return PlanResult(plan, d_apply, committed, solution, pdepth, ptip,
                          time.perf_counter() - t0, estimate, check, path_d, path_y, d_meas)

    def prepare(self) -> None:
        """
        Build the bevel-force scenario models of the prior and fill their caches.

        As the nominal model's caches are filled before the first decision: the scenario
        models of ``robust_z`` at theta 1 (their step maps and impulse tables took 0.3 s at
        the first solve with 8 modes).
        """
        base = self.nominal_model
        if not self.config.robust_z or self.obstacle is None \
                or not isinstance(base, MechanicsModel):
            return
        pc = self.config.problem
        for z in self.config.robust_z:
            model = self._scenario_model(
                base, self._scenario_theta(1.0, self.config.robust_prior_std, z))
            model.transfer(model.initial_state(), pc.target_depth_m, pc.speed_mps)

    def _scenario_model(self, base: MechanicsModel, theta: float) -> MechanicsModel:
        """``base`` with the bevel force scaled by ``theta``, kept per theta (at most 33)."""
        model = self._scenario_models.get(theta)
        if model is None:
            if len(self._scenario_models) > 32:
                self._scenario_models.clear()
            model = self._scenario_models[theta] = base.with_bevel_force_scale(theta)
        return model

    @staticmethod
    def _scenario_theta(theta: float, std: float, z: float) -> float:
        """The scenario's bevel-force scale theta (1 + z std), in [0.5, 2], on a 0.01 grid."""
        return round(min(max(theta * (1.0 + z * std), 0.5), 2.0) / 0.01) * 0.01

    def _robust_problem(self, nominal: Problem, meas: Measurement, d_apply: float,
                        committed: Sequence[float],
                        keep_out: Optional[Callable[[np.ndarray], np.ndarray]],
                        estimate: Optional[Estimate],
                        kink: Optional[KinkCorrection] = None) -> Optional[Problem]:
        """
        The bevel-force scenarios' problem (``ControllerConfig.robust_z``), or None.

        Each scenario's model predicts its own state at d_apply from the measurement and its
        own horizon; the problems share the candidate grid, so they stack into one problem
        whose nodes are every scenario's nodes (the weights scaled by the scenario's weight):
        its cost is the weighted mean, its obstacle constraint holds in each scenario, and
        the exact solver takes it as it is.
        """
        cfg = self.config
        base = self.nominal_model
        if not cfg.robust_z or self.obstacle is None or not isinstance(base, MechanicsModel):
            return None
        theta = estimate.used_theta if estimate is not None else 1.0
        std = cfg.robust_prior_std
        if estimate is not None and estimate.used_theta != 1.0:
            std = max(min(std, estimate.std), cfg.robust_min_std)
        parts = [(nominal, 1.0 - cfg.robust_weight * len(cfg.robust_z))]
        for z in cfg.robust_z:
            model = self._scenario_model(base, self._scenario_theta(theta, std, z))
            st = self._apply_state_and_path(meas, d_apply, committed, model)[0]
            pb = Problem(model, st, nominal.config, self.desired, self.obstacle, keep_out, kink)
            if pb.n_candidates != nominal.n_candidates:
                return None
            parts.append((pb, cfg.robust_weight))
        return stack_problems(parts)

    @staticmethod
    def _whole_path(seg_d: np.ndarray, seg_y: np.ndarray, pdepth: np.ndarray,
                    ptip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The path from the measured tip: to d_apply, then the problem's horizon."""
        if not pdepth.size:
            return seg_d, seg_y
        return np.concatenate([seg_d, pdepth[1:]]), np.concatenate([seg_y, ptip[1:]])

    def _escape(self, state: ModelState, d_meas: float, check_cfg: ClearanceConfig,
                pc: ProblemConfig, kink: Optional[KinkCorrection] = None
                ) -> tuple[Problem, Solution]:
        """The problem ``pc`` with the check's tube as its constraint, solved (least violation)."""
        def keep_out(depths: np.ndarray) -> np.ndarray:
            return check_cfg.keep_out(depths - d_meas)
        pb = Problem(self.model, state, pc, self.desired, self.obstacle, keep_out, kink)
        return pb, self.solver.solve(pb)

    def _kink(self, meas: Measurement, committed: Sequence[float], sign_after: int,
              d_meas: float) -> Optional[KinkCorrection]:
        """The flip response correction of this decision (None when its gain is 0)."""
        cfg = self.config
        if cfg.flip_kink_gain == 0.0:
            return None
        flips = sorted(set(meas.executed_flips_m) | set(committed))
        fixed = []
        s = sign_after
        for f in reversed(flips):  # the sign before each flip, from the sign after them all
            s = -s
            fixed.append((float(f), s))
        return KinkCorrection(cfg.flip_kink_gain, cfg.flip_kink_length_m, tuple(fixed[::-1]),
                              d_meas)
