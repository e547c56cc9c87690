#!/usr/bin/env python3
"""
The in-process closed loop: the one harness of the stack's cores, without ROS.

One seeded insertion of a scenario under a controller, on a plant, through a sensing chain:

- scenarios: ``straight`` and ``obstacle`` (the paper's scenarios I and II, accepted as aliases
  'I' / 'II'), built by ``needle_mpc.controller.scenario``;
- plants (``HarnessConfig.plant``): ``'model'`` (the 4-mode mechanics model with Ks, Cs, Q, P
  perturbed by up to +-25 %, seeded) or ``'fe'`` (needle_sim's finite-element plant with
  its own seeded perturbations, gelatin entry layer and inhomogeneity);
- sensing (``HarnessConfig.sensing``): ``'tip'`` (the true tip plus Gaussian noise every
  controller period, the measured tips as the cutting path, an ideal robot: constant speed,
  each flip at its planned depth) or ``'ultrasound'`` (``RobotDriverCore`` over ``SimStages``
  on a fixed joint tick, ``UltrasoundSim`` at the probe plane, the ``us_ingest`` mono8
  conversion, the tracker core of Algorithm 5.1 and the cutting-path cubic, in the node
  graph's event order);
- controllers (``make_controller``): ``nmpc`` (exact solver on the 4-mode mechanics model),
  ``kinematic`` (exact solver on ``needle_model.kinematic.KinematicModel``, curvature fitted to
  the nominal mechanics model), ``paper-sa`` (Algorithm 6.2 through the exact superposition map;
  the paper's t_max = period = 10 s) and ``none`` (no controller: no rotation ever planned).

What the controller gets is assembled by ``needle_mpc.inputs.ControllerInputs`` from joint
samples, tips and cutting paths, exactly as ``nmpc_node`` assembles it from its subscriptions.

The two sensing chains keep their own event loops (``_run_tip``, ``_run_ultrasound``): the tip
chain advances from event to event (samples and command deliveries) on an ideal robot, the
ultrasound chain on the driver's joint tick through the robot's joint loops; merging them would
change the order of events and with it the results.  Everything else (scenario, plant factory,
controller factory, controller inputs, result and figures, bag export) is shared.

Figures: targeting error = distance from the true final tip (plant) to the target (the desired
path at the final depth); clearance = smallest distance from the true tip path (every plant
step or tick) to the obstacle's boundary (tip centreline; the needle radius is 0.635 mm).

Usage (one run, prints a JSON summary)::

    python scripts/sim_loop.py --scenario straight --controller nmpc --seed 0
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time
from typing import Callable, Mapping, Optional

import numpy as np

from needle_bringup.scenarios import scenario_geometry, scenario_path
from needle_model.calibration import apply_values
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.adaptation import CurvatureEstimator
from needle_mpc.clearance import chain_tube, clearance_from_params, ClearanceConfig
from needle_mpc.controller import (
    advance_path,
    controller_model_options,
    ControllerConfig,
    make_model,
    NmpcController,
)
from needle_mpc.controller import scenario as build_scenario
from needle_mpc.inputs import ControllerInputs
from needle_mpc.problem import ProblemConfig
from needle_mpc.solvers import make_solver
from needle_mpc.trajectories import DesiredPath, Obstacle
from needle_robot.robot import RobotConfig, RobotDriverCore
from needle_sim.plant import check_effects, EFFECTS, Plant, PlantConfig
from needle_sim.stages import SimStages
from needle_sim.us_sim import UltrasoundSim, UsSimConfig
from needle_tracking.cutting_path import CuttingPath, CuttingPathConfig
from needle_tracking.frames import decode_image
from needle_tracking.geometry import ImageGeometry
from needle_tracking.tracker import NeedleTracker, TrackerConfig

CONTROLLERS = ('nmpc', 'paper-sa', 'kinematic', 'none')
PLANTS = ('model', 'fe')
SENSING = ('tip', 'ultrasound')
PAPER_PERIOD_S = 10.0  # the paper's t_c = t_max = 10 s (Sec. 7.2)
DEFAULT_PERIOD_S = 0.5  # nmpc_node's period_s = t_max_s


# -- scenarios ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A scenario: its name, the paper's number (needle_mpc's name), whether it has an obstacle."""

    name: str
    paper_id: str
    has_obstacle: bool


SCENARIOS = {'straight': Scenario('straight', 'I', False),
             'obstacle': Scenario('obstacle', 'II', True)}
SCENARIO_ALIASES = {'I': 'straight', 'II': 'obstacle'}


def resolve_scenario(name: str | Scenario) -> Scenario:
    """The scenario of ``name``: 'straight' / 'obstacle', or the paper's 'I' / 'II'."""
    if isinstance(name, Scenario):
        return name
    key = SCENARIO_ALIASES.get(name, name)
    if key not in SCENARIOS:
        raise ValueError(f'scenario must be one of {sorted(SCENARIOS)} (or '
                         f'{sorted(SCENARIO_ALIASES)}), got {name!r}')
    return SCENARIOS[key]


# -- settings ----------------------------------------------------------------------------------
# HarnessConfig.clearance's default: the sensing chain's calibrated tube (chain_tube)
CHAIN = 'chain'


@dataclass(frozen=True)
class HarnessConfig:
    """
    Settings of one in-process insertion (SI units).

    Attributes
    ----------
    plant : 'fe' or 'model'; sensing : 'ultrasound' or 'tip' (see the module docstring; the
        ultrasound chain images the plant's needle shape, so it needs the 'fe' plant).
    deviation : plant parameter spread (+-25 %).
    plant_effects : the FE plant's effects beyond the model's physics
        (``needle_sim.plant.EFFECTS``); None: all of them (the independent plant, the
        default), (): the model's twin.
    adaptation : the mechanics-model controllers (nmpc, paper-sa) re-estimate the bevel-force
        scale from the tracked history (``needle_mpc.adaptation``).
    max_depth_m : insertion depth (the target is the desired path there); None: the
        scenario's target depth (140 mm).
    period_s, t_max_s : period and solve offset of nmpc / kinematic; None = nmpc_node's 0.5 s
        (t_max defaults to the period).  With tip sensing the period is also the sample period.
    sa_period_s, sa_t_max_s : the same for paper-sa (the paper's 10 s and 10 s).
    sa_max_iter : simulated-annealing iteration budget per solve (None: the wall-clock budget
        only); sa_budget_s : its wall-clock budget t_c; sa_seed : its seed (None: the run's).
    predictor : the controller's predictor, 'mechanics' or 'kinematic' (None: the controller's
        own: kinematic for 'kinematic', mechanics otherwise).
    model_options : options of the mechanics model (predictor and 'model' plant); None: 4
        modes, 0.5 mm steps.
    obstacle_margin_m : the controllers' obstacle margin beyond the radius (obstacle scenario);
        None: the scenario's (1.25 mm).
    rotation_penalty_mm2 : Lambda of eq. 23 (None: the scenario's default).
    target_weight : share of the cost on the horizon's final depth (None: the scenario's).
    problem_overrides : further keyword arguments of ``needle_mpc.controller.scenario``
        (ProblemConfig fields, target); ``speed_mps`` there is the run's insertion speed, the
        robot's and the controller's (default: the driver's, ``RobotConfig``).
    noise_m : tip sensing: the tip measurement noise (std); start_depth_m : the depth inserted
        by hand before the first solve; turn_time_s : duration of a flip on the 'fe' plant.
    frame_rate_hz : ultrasound frame rate (the graph's 30 Hz default).
    joint_dt_s : joint-state tick (robot -> plant -> controller), 0.01 s = the driver's 100 Hz.
    path_rate_hz : rate at which the controller gets a new cutting path (tracker_node: 5 Hz).
    robot_rate_hz : the robot's internal joint-loop rate (RobotConfig.control_rate_hz, >= 500).
    watchdog : the robot's watchdog (halts while tracking is lost > 0.5 s).
    max_time_s : give up after this much simulated time.
    record_frames : keep every k-th frame (0: none) with its ROI, for figures.
    clearance : the controllers' obstacle clearance check and planning tube
        (``needle_mpc.clearance``); ``CHAIN`` (the default): the sensing chain's calibrated
        tube at the run's period (``chain_tube``: with tip sensing the nmpc node's defaults,
        k = 1 at the default 0.5 s; through ultrasound the obstacle scenario's); None:
        neither (the plan keeps ``obstacle_margin_m`` only and nothing stops the insertion
        before the obstacle).  A mapping of the nmpc
        node's ``clearance_*`` parameters (``clearance_plan_k``: 1.5) stands for the chain's
        tube with those values (``clearance_from_params``; what ``evaluate.py
        --clearance-param`` and a params file's nmpc section give).
    model_params : the controller model's calibrated parameters, the ``model_*`` values of a
        ``needle_calibrate`` params file (``needle_model.calibration.apply_values``; negative:
        Table 1); None: Table 1.  Not the 'model' plant's.
    planned_flips_m : with controller 'none', the robot executes these flips (a calibration
        insertion, ``needle_evaluation.calibration``); ignored with a controller.
    flip_kink_gain : the nmpc's flip response correction (``ControllerConfig.flip_kink_gain``;
        0, the default: the model's own kink; docs/needle_mpc.md, "The flip's kink").

    """

    plant: str = 'fe'
    sensing: str = 'ultrasound'
    deviation: float = 0.25
    plant_effects: Optional[tuple[str, ...]] = None
    adaptation: bool = False
    max_depth_m: Optional[float] = None
    period_s: Optional[float] = None
    t_max_s: Optional[float] = None
    sa_period_s: float = PAPER_PERIOD_S
    sa_t_max_s: float = PAPER_PERIOD_S
    sa_max_iter: Optional[int] = 3000
    sa_budget_s: float = 60.0
    sa_seed: Optional[int] = 0
    predictor: Optional[str] = None
    model_options: Optional[ModelOptions] = None
    obstacle_margin_m: Optional[float] = None
    rotation_penalty_mm2: Optional[float] = None
    target_weight: Optional[float] = None
    problem_overrides: Mapping[str, object] = field(default_factory=dict)
    noise_m: float = 6e-5
    start_depth_m: float = 5e-3
    turn_time_s: float = 0.15
    frame_rate_hz: float = 30.0
    joint_dt_s: float = 0.01
    path_rate_hz: float = 5.0
    robot_rate_hz: float = 1000.0
    watchdog: bool = True
    max_time_s: float = 200.0
    record_frames: int = 0
    clearance: object = CHAIN
    model_params: Optional[Mapping[str, float]] = None
    planned_flips_m: tuple[float, ...] = ()
    flip_kink_gain: float = 0.0

    def __post_init__(self) -> None:
        name = type(self).__name__
        _check_calibration_fields(self, name)
        if self.plant_effects is not None:
            object.__setattr__(self, 'plant_effects',
                               check_effects(self.plant_effects, f'{name}.plant_effects'))
        if self.plant not in PLANTS:
            raise ValueError(f'{name}.plant must be one of {PLANTS}, got {self.plant!r}')
        if self.sensing not in SENSING:
            raise ValueError(f'{name}.sensing must be one of {SENSING}, got {self.sensing!r}')
        if isinstance(self.clearance, str) and self.clearance == CHAIN:
            object.__setattr__(self, 'clearance', chain_tube(self.sensing, self.period_s))
        elif isinstance(self.clearance, Mapping):
            try:
                object.__setattr__(self, 'clearance', clearance_from_params(
                    self.clearance, base=chain_tube(self.sensing, self.period_s)))
            except ValueError as exc:
                raise ValueError(f'{name}.clearance: {exc}') from exc
        elif self.clearance is not None and not isinstance(self.clearance, ClearanceConfig):
            raise ValueError(f"{name}.clearance must be a ClearanceConfig, 'chain', a "
                             f"mapping of the nmpc node's clearance_* parameters or None, got "
                             f'{type(self.clearance).__name__}')
        if self.sensing == 'ultrasound' and self.plant != 'fe':
            raise ValueError(f"{name}.sensing 'ultrasound' images the FE plant's needle shape: "
                             f"it needs plant 'fe', got {self.plant!r}")
        for f in ('frame_rate_hz', 'joint_dt_s', 'path_rate_hz', 'max_time_s', 'robot_rate_hz',
                  'sa_period_s', 'sa_budget_s'):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'{name}.{f} must be finite and > 0, got {v}')
        for f in ('noise_m', 'start_depth_m', 'turn_time_s', 'sa_t_max_s'):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'{name}.{f} must be finite and >= 0, got {v}')
        g = self.flip_kink_gain
        if isinstance(g, bool) or not isinstance(g, (int, float)) \
                or not (math.isfinite(g) and -1.0 < g < 1.0):
            raise ValueError(f'{name}.flip_kink_gain must be a number in (-1, 1), got {g!r}')
        for f in ('t_max_s', 'obstacle_margin_m'):
            v = getattr(self, f)
            if v is not None and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'{name}.{f} must be finite and >= 0, got {v}')
        for f in ('period_s', 'max_depth_m'):
            v = getattr(self, f)
            if v is not None and not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'{name}.{f} must be finite and > 0, got {v}')
        if self.sa_max_iter is not None and self.sa_max_iter < 1:
            raise ValueError(f'{name}.sa_max_iter must be >= 1, got {self.sa_max_iter}')
        if not 0.0 <= self.deviation < 1.0:
            raise ValueError(f'{name}.deviation must be in [0, 1), got {self.deviation}')
        if self.record_frames < 0:
            raise ValueError(f'{name}.record_frames must be >= 0, got {self.record_frames}')
        if self.predictor not in (None, 'mechanics', 'kinematic'):
            raise ValueError(f"{name}.predictor must be None, 'mechanics' or 'kinematic', "
                             f'got {self.predictor!r}')


SimConfig = HarnessConfig  # the name run_insertion's callers use


def _check_calibration_fields(cfg: HarnessConfig, name: str) -> None:
    """The calibration fields (issue 28): a valid model, finite ascending planned flips."""
    if cfg.model_params is not None:
        try:
            apply_values(cfg.model_params)
        except ValueError as exc:
            raise ValueError(f'{name}.model_params: {exc}') from exc
    flips = tuple(float(r) for r in cfg.planned_flips_m)
    if any(not math.isfinite(r) or r <= 0.0 for r in flips) or list(flips) != sorted(flips):
        raise ValueError(f'{name}.planned_flips_m must be finite depths > 0 in ascending order, '
                         f'got {cfg.planned_flips_m!r}')
    object.__setattr__(cfg, 'planned_flips_m', flips)


def controller_model_params(cfg: HarnessConfig) -> tuple[NeedleParams, ModelOptions]:
    """The controller model's parameters and options: Table 1, or ``cfg.model_params``."""
    if cfg.model_params is None:
        return NeedleParams(), _model_options(cfg)
    return apply_values(cfg.model_params, NeedleParams(), _model_options(cfg))


# -- controller factory ------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerSetup:
    """A controller (None for 'none') with its problem, desired path, obstacle and timing [s]."""

    controller: Optional[NmpcController]
    problem: ProblemConfig
    desired: DesiredPath
    obstacle: Optional[Obstacle]
    period_s: float
    t_max_s: float


def make_controller(name: str, scenario: str | Scenario, config: Optional[HarnessConfig] = None,
                    seed: int = 0, solver: Optional[object] = None) -> ControllerSetup:
    """
    Build a controller of ``CONTROLLERS`` for a scenario.

    Parameters
    ----------
    name : 'nmpc', 'paper-sa', 'kinematic' or 'none'.
    scenario : a scenario name or alias, or a Scenario.
    config : the predictor, timing, annealing and problem settings (HarnessConfig).
    seed : the run's seed (the annealing seed when ``config.sa_seed`` is None).
    solver : a solver object replacing the controller's own (not for 'none').

    """
    if name not in CONTROLLERS:
        raise ValueError(f'controller must be one of {CONTROLLERS}, got {name!r}')
    scen = resolve_scenario(scenario)
    cfg = config if config is not None else HarnessConfig()
    kw = dict(cfg.problem_overrides)
    # one owner of the insertion speed: the driver's (RobotConfig), unless the run overrides
    # it; the plant, the robot and the controller all take it from here
    kw.setdefault('speed_mps', RobotConfig().insertion_speed_mps)
    if scen.has_obstacle and cfg.obstacle_margin_m is not None:
        kw['obstacle_margin_m'] = cfg.obstacle_margin_m
    if cfg.rotation_penalty_mm2 is not None:
        kw['rotation_penalty_mm2'] = cfg.rotation_penalty_mm2
    if cfg.target_weight is not None:
        kw['target_weight'] = cfg.target_weight
    # the geometry is the scenario file's (straight.yaml, obstacle.yaml), as in a launched graph
    # the paper's controller reads the paper's cost (scenario I: path tracking; controller.py)
    pc, desired, obstacle = build_scenario(scen.paper_id, geometry=scenario_geometry(scen.name),
                                           literal=name == 'paper-sa', **kw)
    if name == 'paper-sa':
        period, t_max = cfg.sa_period_s, cfg.sa_t_max_s
    else:
        period = cfg.period_s if cfg.period_s is not None else DEFAULT_PERIOD_S
        t_max = cfg.t_max_s if cfg.t_max_s is not None else period
    if name == 'none':
        if solver is not None:
            raise ValueError("controller 'none' takes no solver")
        return ControllerSetup(None, pc, desired, obstacle, period, t_max)
    predictor = cfg.predictor or ('kinematic' if name == 'kinematic' else 'mechanics')
    model = make_model(predictor, *controller_model_params(cfg))
    if solver is None:
        if name == 'paper-sa':
            sa: dict = {'time_budget_s': cfg.sa_budget_s,
                        'seed': seed if cfg.sa_seed is None else cfg.sa_seed}
            if cfg.sa_max_iter is not None:
                sa['max_iter'] = cfg.sa_max_iter
            solver = make_solver('paper-sa', **sa)
        else:
            solver = make_solver('exact')
    adaptation = None
    if cfg.adaptation and isinstance(model, MechanicsModel):
        adaptation = CurvatureEstimator(model, speed_mps=pc.speed_mps)
    ctrl = NmpcController(model, solver, desired,
                          ControllerConfig(pc, t_max, clearance=cfg.clearance,
                                           flip_kink_gain=cfg.flip_kink_gain),
                          obstacle,
                          adaptation)
    return ControllerSetup(ctrl, pc, desired, obstacle, period, t_max)


# the 'model' plant: the paper's 4-mode mechanics model with perturbed parameters (unless
# HarnessConfig.model_options gives the model); the oracle's superposition is on the same model
MODEL_PLANT_OPTIONS = ModelOptions(n_modes=4, step_m=5e-4)


def _model_options(cfg: HarnessConfig) -> ModelOptions:
    return cfg.model_options if cfg.model_options is not None else controller_model_options()


# -- plants ------------------------------------------------------------------------------------
class ModelPlant:
    """
    The mechanics model with perturbed Ks, Cs, Q, P as the plant (depth-driven, ideal robot).

    ``path`` holds (t, depth, tip) on the model's own depth nodes.
    """

    def __init__(self, params: NeedleParams, options: ModelOptions, speed_mps: float) -> None:
        self.model = MechanicsModel(params, options)
        self.state = self.model.initial_state()
        self.speed = speed_mps
        self.sign = 1
        self.path: list[tuple[float, float, float]] = []

    def advance(self, t0: float, depth_to: float, flips: list[float], dt: float) -> None:
        """Insert from time t0 to ``depth_to`` over dt, flipping at ``flips`` (ascending)."""
        del dt
        d0 = self.depth
        self.state, d, y = advance_path(self.model, self.state, depth_to, self.speed, flips)
        self.path.extend((t0 + (dk - d0) / self.speed, dk, yk)
                         for dk, yk in zip(d[1:].tolist(), y[1:].tolist()))
        self.sign = self.state.bevel_sign

    @property
    def depth(self) -> float:
        return float(self.state.depth_m)

    @property
    def tip(self) -> float:
        return self.state.tip_m


class FePlant:
    """
    needle_sim's FE plant: driven by joint values (``step``) or by an ideal robot.

    ``advance`` (tip sensing) performs each flip as a 180-degree turn of ``turn_time_s``
    starting when the needle reaches its depth and records (t, depth, tip) in ``path``.
    """

    def __init__(self, seed: int, deviation: float, speed_mps: float, turn_time_s: float,
                 effects: Optional[tuple[str, ...]] = None) -> None:
        self.plant = Plant(PlantConfig(deviation=deviation,
                                       effects=EFFECTS if effects is None else effects),
                           seed=seed)
        self.speed = speed_mps
        self.turn = turn_time_s
        self.flip_times: list[float] = []
        self.t = 0.0
        self.sign = 1
        self.path: list[tuple[float, float, float]] = []

    def step(self, dt: float, insertion_m: float, rotation_rad: float) -> None:
        """Advance by dt to the given joint values (the joint-driven plant)."""
        self.plant.step(dt, insertion_m, rotation_rad)

    def shape(self) -> np.ndarray:
        return self.plant.shape()

    def tip_xy(self) -> np.ndarray:
        return self.plant.tip()

    def _angle(self, t: float) -> float:
        a = 0.0
        for k, tf in enumerate(self.flip_times):
            frac = min(max((t - tf) / self.turn, 0.0), 1.0)
            a += math.pi * frac if k % 2 == 0 else -math.pi * frac
        return a

    def advance(self, t0: float, depth_to: float, flips: list[float], dt: float) -> None:
        """Insert from time t0 to ``depth_to`` over dt, flipping at ``flips`` (ascending)."""
        d0 = self.plant.depth_m
        for r in flips:
            self.flip_times.append(self.t + (r - d0) / self.speed)
        self.sign *= (-1) ** len(flips)
        n = max(1, int(math.ceil(dt / 0.05)))
        for k in range(1, n + 1):
            t = self.t + dt * k / n
            self.plant.step(dt / n, d0 + (depth_to - d0) * k / n, self._angle(t))
            self.path.append((t0 + dt * k / n, self.depth, self.tip))
        self.t += dt  # the flips' clock, started at the hand insertion

    @property
    def depth(self) -> float:
        return float(self.plant.depth_m)

    @property
    def tip(self) -> float:
        return float(self.plant.tip()[1])


def make_plant(kind: str, seed: int, config: HarnessConfig, rng: np.random.Generator,
               speed_mps: float) -> ModelPlant | FePlant:
    """The plant of a run ('model' draws its parameter factors from ``rng``; 'fe' its own)."""
    if kind == 'model':
        f = rng.uniform(1.0 - config.deviation, 1.0 + config.deviation, 4)
        nominal = NeedleParams()
        params = nominal.replace(ks_n_m2=nominal.ks_n_m2 * f[0], cs_ns_m2=nominal.cs_ns_m2 * f[1],
                                 q_n=nominal.q_n * f[2], p_n=nominal.p_n * f[3])
        options = config.model_options if config.model_options is not None \
            else MODEL_PLANT_OPTIONS
        return ModelPlant(params, options, speed_mps)
    if kind == 'fe':
        return FePlant(seed, config.deviation, speed_mps, config.turn_time_s,
                       config.plant_effects)
    raise ValueError(f'plant must be one of {PLANTS}, got {kind!r}')


# -- the result --------------------------------------------------------------------------------
@dataclass
class RunResult:
    """
    Outcome of one insertion (SI units).

    Arrays: ``true_m`` (N, 3) columns t [s], depth x [m], true tip y [m] on every plant step
    (tip sensing: the plant's own steps, from the start of the hand insertion) or joint tick
    (ultrasound);
    ``tracked_m`` (M, 4) t, x, measured / tracked y, true y there [m];
    ``frames`` (t, probe x, image, roi, ok, (u, v), truth) kept for figures (ultrasound);
    ``joints_m`` (N, 7) t, insertion, rotation, probe and their velocities (ultrasound);
    ``tips_m`` (M, 4) t, x, y, z of the tips the controller received;
    ``predictions`` [(t, depths, tips)] per solve (from d_a under the plan); ``paths`` [(t,
    measured depth, depths, tips)] per solve, the path predicted from the measured tip (what the
    clearance check holds); ``commands`` [(t delivered, plan)].
    ``flips_m`` the flips the robot executed; ``flip_lead_m`` (tip sensing) for each how far
    ahead of the needle its command was first delivered; ``lost_frames`` counts frames without a
    tip once the needle was in view; ``lost_episodes`` the lost-track episodes (status 'lost');
    ``halts`` the robot's halts (watchdog); ``completed`` whether the insertion reached its
    depth (before ``max_time_s``); ``stopped_at_m`` the depth where the insertion stopped on the
    controller's depth limit (no plan kept the obstacle clearance; None: it did not);
    ``limit_decisions`` the decisions whose clearance check failed.
    """

    scenario: str
    controller: str
    seed: int
    plant: str
    sensing: str
    final_error_m: float
    final_tip_m: tuple[float, float]
    target_m: tuple[float, float]
    clearance_m: float
    flips_m: list[float]
    plans: int
    late_flips: int
    tracking_rms_m: float
    tracking_max_m: float
    completed: bool
    sim_time_s: float
    wall_s: float
    lost_frames: int = 0
    lost_episodes: int = 0
    frames_total: int = 0
    halts: int = 0
    stopped_at_m: Optional[float] = None
    limit_decisions: int = 0
    flip_lead_m: list[float] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)
    true_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tracked_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    frames: list = field(default_factory=list)
    joints_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    tips_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    predictions: list = field(default_factory=list)
    paths: list = field(default_factory=list)
    commands: list = field(default_factory=list)

    @property
    def rotations(self) -> int:
        return len(self.flips_m)

    @property
    def depth_m(self) -> np.ndarray:
        """The true tip path's depths [m]."""
        return self.true_m[:, 1]

    @property
    def tip_m(self) -> np.ndarray:
        """The true tip path's deflections [m]."""
        return self.true_m[:, 2]

    def summary(self) -> dict:
        """JSON-ready scalars (mm for lengths)."""
        return {
            'scenario': self.scenario, 'paper_scenario': SCENARIOS[self.scenario].paper_id,
            'controller': self.controller, 'seed': self.seed, 'plant': self.plant,
            'sensing': self.sensing,
            'error_mm': self.final_error_m * 1e3,
            'final_tip_mm': [v * 1e3 for v in self.final_tip_m],
            'target_mm': [v * 1e3 for v in self.target_m],
            'clearance_mm': None if math.isinf(self.clearance_m) else self.clearance_m * 1e3,
            'rotations': self.rotations, 'flips_mm': [f * 1e3 for f in self.flips_m],
            'plans': self.plans, 'late_flips': self.late_flips,
            'tracking_rms_mm': self.tracking_rms_m * 1e3,
            'tracking_max_mm': self.tracking_max_m * 1e3,
            'lost_frames': self.lost_frames, 'lost_episodes': self.lost_episodes,
            'frames': self.frames_total, 'halts': self.halts, 'completed': self.completed,
            'stopped_at_mm': None if self.stopped_at_m is None else self.stopped_at_m * 1e3,
            'limit_decisions': self.limit_decisions,
            'sim_time_s': self.sim_time_s, 'wall_s': self.wall_s,
            'solve_mean_ms': float(np.mean(self.solve_s) * 1e3) if self.solve_s else 0.0,
            'solve_max_ms': float(np.max(self.solve_s) * 1e3) if self.solve_s else 0.0,
        }


SimResult = RunResult  # the name run_insertion's callers use


def _result(run: tuple[Scenario, str, int, HarnessConfig], setup: ControllerSetup,
            depth_end: float, true_m: np.ndarray, tracked_m: np.ndarray, **kw: object
            ) -> RunResult:
    """The figures of a run from its true tip path and its tracked tips (both chains)."""
    scen, controller, seed, cfg = run
    target = (depth_end, float(setup.desired(np.array([depth_end]))[0]))
    final = (float(true_m[-1, 1]), float(true_m[-1, 2]))
    err = math.hypot(final[0] - target[0], final[1] - target[1])
    clearance = (setup.obstacle.clearance_m(true_m[:, 1], true_m[:, 2])
                 if setup.obstacle is not None else math.inf)
    good = tracked_m[np.isfinite(tracked_m[:, 3])] if tracked_m.size else tracked_m
    terr = np.abs(good[:, 2] - good[:, 3]) if good.size else np.zeros(0)
    return RunResult(
        scenario=scen.name, controller=controller, seed=seed, plant=cfg.plant,
        sensing=cfg.sensing, final_error_m=err, final_tip_m=final, target_m=target,
        clearance_m=clearance,
        tracking_rms_m=float(np.sqrt(np.mean(terr ** 2))) if terr.size else math.nan,
        tracking_max_m=float(terr.max()) if terr.size else math.nan,
        true_m=true_m, tracked_m=tracked_m, **kw)


def _rows(rows: list, width: int) -> np.ndarray:
    return np.array(rows, dtype=float).reshape(-1, width)


# -- the harness -------------------------------------------------------------------------------
def run(scenario: str = 'straight', controller: str = 'nmpc', seed: int = 0,
        config: Optional[HarnessConfig] = None, solver: Optional[object] = None) -> RunResult:
    """
    One seeded closed-loop insertion.

    Parameters
    ----------
    scenario : 'straight' / 'I' or 'obstacle' / 'II'.
    controller : 'nmpc', 'paper-sa', 'kinematic' or 'none'.
    seed : seeds the plant (parameter factors, inhomogeneity), the tip noise and the
        ultrasound simulator.
    config : HarnessConfig (plant, sensing and the settings).
    solver : a solver object replacing the controller's own.

    Returns
    -------
    RunResult (deterministic for the arguments, apart from wall times and, for paper-sa
    without an iteration budget, the wall-clock-bounded annealing).

    """
    cfg = config if config is not None else HarnessConfig()
    scen = resolve_scenario(scenario)
    wall0 = time.perf_counter()
    setup = make_controller(controller, scen, cfg, seed, solver)
    loop = _run_tip if cfg.sensing == 'tip' else _run_ultrasound
    res = loop((scen, controller, seed, cfg), setup)
    res.wall_s = time.perf_counter() - wall0
    return res


def run_insertion(scenario_name: str = 'straight', controller: str = 'nmpc', seed: int = 0,
                  config: Optional[HarnessConfig] = None) -> RunResult:
    """``run`` under its older name (the full system: FE plant, ultrasound sensing)."""
    return run(scenario_name, controller, seed, config)


# Progress of the run going on in this process (``needle_evaluation.evaluate``'s bar): called
# with the fraction of the insertion done, from the loops; it reads, never changes, the run.
_progress_hook: Optional[Callable[[float], None]] = None


def set_progress_hook(hook: Optional[Callable[[float], None]]) -> None:
    """Have ``hook(fraction_done)`` called during the runs of this process (None: off)."""
    global _progress_hook
    _progress_hook = hook


def _progress(depth_m: float, d_end_m: float) -> None:
    if _progress_hook is not None and d_end_m > 0.0:
        _progress_hook(min(max(depth_m / d_end_m, 0.0), 1.0))


def _depth_end(cfg: HarnessConfig, setup: ControllerSetup) -> float:
    return cfg.max_depth_m if cfg.max_depth_m is not None else setup.problem.target_depth_m


def _run_tip(run_key: tuple[Scenario, str, int, HarnessConfig], setup: ControllerSetup
             ) -> RunResult:
    """
    Tip sensing on an ideal robot, from event to event.

    Every period the tip is measured (true tip + Gaussian noise), the controller solves from the
    measurement, and its plan reaches the robot ``t_max`` later (a plan that arrives after the
    needle passed one of its depths drops that flip, counted as late).  The insertion starts at
    ``start_depth_m`` (inserted by hand in the paper) after one solve before the insertion,
    whose plan is delivered at once.  The joint samples the controller inputs get are the
    robot's at each flip and at the end of each advance.
    """
    _scen, _name, seed, cfg = run_key
    ctrl, t_max = setup.controller, setup.t_max_s
    sample_s = setup.period_s
    rng = np.random.default_rng(seed)
    speed = setup.problem.speed_mps
    plant = make_plant(cfg.plant, seed, cfg, rng, speed)
    d_end = _depth_end(cfg, setup)
    inputs = ControllerInputs()
    angle = 0.0  # the rotation joint of the ideal robot: 0 or pi
    # hand insertion to the start depth (no rotation); the loop's clock t starts after it, the
    # recorded times (the run's clock) at its start
    t_hand = cfg.start_depth_m / speed
    plant.path.append((0.0, 0.0, 0.0))
    plant.advance(0.0, cfg.start_depth_m, [], t_hand)
    inputs.on_joints(plant.depth, angle)
    hist_d, hist_y = [0.0], [0.0]
    executed: list[float] = []
    robot_plan: list[float] = []
    first_delivery: dict[float, float] = {}  # plan depth -> needle depth at first delivery
    deliveries: list[tuple[float, tuple[float, ...]]] = []
    tracked_rows: list[tuple[float, float, float, float]] = []
    predictions: list = []
    paths: list = []
    commands: list = []
    solve_s: list[float] = []
    late = 0
    limit = math.inf  # the controller's depth limit the robot has (delivered with the plan)
    limit_decisions = 0

    def sample(t: float) -> None:
        # the tip sensor: the true tip + noise; the measured tips are the cutting path
        y = plant.tip + rng.normal(0.0, cfg.noise_m)
        hist_d.append(plant.depth)
        hist_y.append(y)
        tracked_rows.append((t_hand + t, plant.depth, y, plant.tip))
        inputs.on_tip(plant.depth, y)
        inputs.on_cutting_path((np.array(hist_d), np.array(hist_y)))

    def solve(t: float) -> tuple[tuple[float, ...], float]:
        nonlocal limit_decisions
        res = ctrl.step(inputs.measurement())
        solve_s.append(res.wall_s)
        if res.predicted_depth_m.size:
            predictions.append((t_hand + t, res.predicted_depth_m.copy(),
                                res.predicted_tip_m.copy()))
        limit_decisions += int(res.clearance is not None and not res.clearance.ok)
        paths.append((t_hand + t, res.measured_depth_m, res.path_depth_m, res.path_tip_m))
        return res.plan_m, res.depth_limit_m

    def deliver(decision: tuple[tuple[float, ...], float], t: float) -> None:
        nonlocal late, robot_plan, limit
        plan, limit = decision
        commands.append((t_hand + t, plan))
        now = plant.depth
        keep = []
        for r in plan:
            if any(abs(r - e) < 1e-9 for e in executed):
                continue
            if r < now - 1e-12:
                late += 1
                continue
            keep.append(r)
            first_delivery.setdefault(round(r, 9), now)
        robot_plan = keep

    def advance(t0: float, dt: float) -> None:
        nonlocal robot_plan, angle
        d_to = max(min(plant.depth + speed * dt, d_end, limit), plant.depth)
        flips = [r for r in robot_plan if plant.depth <= r < d_to]
        plant.advance(t_hand + t0, d_to, flips, dt)
        for r in flips:  # the joint samples at each flip, then at the end of the advance
            angle = math.pi - angle
            inputs.on_joints(r, angle)
        inputs.on_joints(plant.depth, angle)
        executed.extend(flips)
        robot_plan = [r for r in robot_plan if r not in flips]

    sample(0.0)
    if ctrl is not None:  # the solve before the insertion starts (delivered at once)
        deliver(solve(0.0), 0.0)
    elif cfg.planned_flips_m:  # a calibration insertion: the planned schedule, no controller
        robot_plan = [r for r in cfg.planned_flips_m if r >= plant.depth]
    t = 0.0
    stopped_at: Optional[float] = None
    while plant.depth < d_end - 1e-9:
        if plant.depth >= limit - 1e-9:  # stopped on the depth limit: the run ends there
            stopped_at = plant.depth
            break
        _progress(plant.depth, d_end)
        t_next = t + sample_s
        # events in (t, t_next]: deliveries due, then the sample
        events = sorted([td for td, _ in deliveries if td <= t_next + 1e-12]) + [t_next]
        for te in events:
            dt = te - t
            if dt > 1e-12:
                advance(t, dt)
                t = te
            due = [p for td, p in deliveries if td <= t + 1e-12]
            deliveries = [(td, p) for td, p in deliveries if td > t + 1e-12]
            for p in due:
                deliver(p, t)
        if plant.depth >= d_end - 1e-9:
            break
        sample(t)
        if ctrl is not None:
            deliveries.append((t + t_max, solve(t)))
    lead = [r - first_delivery[round(r, 9)] for r in executed if round(r, 9) in first_delivery]
    tracked_m = _rows(tracked_rows, 4)
    return _result(
        run_key, setup, d_end, _rows(plant.path, 3), tracked_m, flips_m=list(executed),
        plans=len(solve_s), late_flips=late, completed=plant.depth >= d_end - 1e-9,
        stopped_at_m=stopped_at, limit_decisions=limit_decisions,
        sim_time_s=t_hand + t, wall_s=0.0, frames_total=len(tracked_rows), flip_lead_m=lead,
        solve_s=solve_s, tips_m=np.column_stack([tracked_m[:, :3], np.zeros(len(tracked_m))]),
        predictions=predictions, paths=paths, commands=commands)


def _run_ultrasound(run_key: tuple[Scenario, str, int, HarnessConfig], setup: ControllerSetup
                    ) -> RunResult:
    """
    The full system on the driver's joint tick (``joint_dt_s``), in the graph's event order.

    1. ``RobotDriverCore.step`` (insertion at 2 mm/s, rotation PID executing the plan's flips,
       probe PID keeping the image plane 1 mm behind the tip, watchdog);
    2. ``FePlant.step`` with the joint values;
    3. the controller inputs' joint-state sample (depth, bevel sign, executed flips);
    4. at the frame rate: ``UltrasoundSim.frame`` at the probe plane with the plant's true
       shape, ``decode_image`` (the ``us_ingest`` mono8 conversion), the tracker core, pixel ->
       ``tissue`` with the probe position, the cutting-path cubic fit; a tip is a tracking
       heartbeat for the robot's watchdog and the controller's latest tip; nothing while the
       track is lost;
    5. at the cutting-path rate (5 Hz, as ``tracker_node``): the sampled cubic becomes the
       controller's cutting path;
    6. at the controller period: ``NmpcController.step`` from the controller inputs'
       measurement; the plan reaches ``RobotDriverCore.set_plan`` ``t_max`` later (the delay
       compensation assumes exactly that).  One solve runs before the insertion starts.
    """
    _scen, _name, seed, cfg = run_key
    ctrl, period, t_max = setup.controller, setup.period_s, setup.t_max_s
    d_end = _depth_end(cfg, setup)
    # the driver's controller watchdog must outlast the controller period (as a graph run with
    # the paper's 10 s period would configure it): 2 s or two periods
    robot_cfg = RobotConfig(max_depth_m=d_end, control_rate_hz=cfg.robot_rate_hz,
                            command_timeout_s=max(2.0, 2.0 * period),
                            insertion_speed_mps=setup.problem.speed_mps)
    robot = RobotDriverCore(robot_cfg, SimStages(robot_cfg))
    robot.set_watchdog_enabled(cfg.watchdog)
    plant = make_plant(cfg.plant, seed, cfg, np.random.default_rng(seed),
                       robot.config.insertion_speed_mps)
    us = UltrasoundSim(UsSimConfig(), seed=seed)
    geom = ImageGeometry(pixel_size_m=us.config.pixel_size_m, origin_u=us.config.u0,
                         origin_v=us.config.v0)
    tracker = NeedleTracker(TrackerConfig(), init_uv=None)
    path = CuttingPath(CuttingPathConfig())
    inputs = ControllerInputs()
    pending_plans: list[tuple[float, tuple[tuple[float, ...], float]]] = []
    solve_s: list[float] = []
    late = 0
    predictions: list = []
    paths: list = []
    commands: list = []

    limit_decisions = 0

    def solve(t_now: float) -> None:
        nonlocal limit_decisions
        res = ctrl.step(inputs.measurement())
        solve_s.append(res.wall_s)
        if res.predicted_depth_m.size:
            predictions.append((t_now, res.predicted_depth_m.copy(), res.predicted_tip_m.copy()))
        limit_decisions += int(res.clearance is not None and not res.clearance.ok)
        paths.append((t_now, res.measured_depth_m, res.path_depth_m, res.path_tip_m))
        pending_plans.append((t_now + t_max, (res.plan_m, res.depth_limit_m)))

    joint_rows: list[tuple[float, ...]] = []
    tip_rows: list[tuple[float, float, float, float]] = []
    true_rows = [(0.0, 0.0, 0.0)]
    tracked_rows: list[tuple[float, float, float, float]] = []
    frames: list = []
    frame_dt = 1.0 / cfg.frame_rate_hz
    path_dt = 1.0 / cfg.path_rate_hz
    dt = cfg.joint_dt_s
    k_tick = 0
    next_frame = 0.0
    next_path = path_dt
    next_solve = period
    n_frames = 0
    lost_frames = 0
    lost_episodes = 0
    was_lost = False
    seen_needle = False
    halts = 0
    was_halted = False
    if ctrl is not None:
        solve(0.0)  # the solve before the insertion starts
    planned = list(cfg.planned_flips_m) if ctrl is None else []
    if planned:  # a calibration insertion: the schedule, re-sent every period as a heartbeat
        robot.set_plan(planned)
    t = 0.0
    while True:
        k_tick += 1
        t = k_tick * dt
        # deliveries due: mpc/command reaches the driver
        due = [p for td, p in pending_plans if td <= t + 1e-9]
        pending_plans = [(td, p) for td, p in pending_plans if td > t + 1e-9]
        for p, lim in due:  # mpc/depth_limit, then mpc/command (the nmpc node's order)
            robot.set_depth_limit(lim, 'no plan keeps the obstacle clearance')
            late += len(robot.set_plan(p))
            commands.append((t, p))
        s = robot.step(dt)
        _progress(s.insertion, d_end)
        joint_rows.append((t, s.insertion, s.rotation, s.probe, s.insertion_vel,
                           s.rotation_vel, s.probe_vel))
        if robot.halted and not was_halted:
            halts += 1
        was_halted = robot.halted
        plant.step(dt, s.insertion, s.rotation)
        tip = plant.tip_xy()
        true_rows.append((t, float(tip[0]), float(tip[1])))
        inputs.on_joints(s.insertion, s.rotation)  # the controller's joint-state callback
        inputs.on_driver_flips(robot.executed_flips)  # and its robot/flips (latched)
        # ultrasound frame -> ingest -> tracker
        if t >= next_frame - 1e-9:
            next_frame += frame_dt
            fr = us.frame(t, s.probe, plant.shape())
            if fr.image is not None:
                img = fr.image
                mono = decode_image(img.shape[1], img.shape[0], img.shape[1], 'mono8',
                                    img.tobytes())
                res = tracker.update(mono)
                n_frames += 1
                seen_needle = seen_needle or fr.truth is not None
                if res.ok:
                    x, y, z = geom.to_tissue(res.u, res.v, s.probe)
                    tip_rows.append((t, x, y, z))
                    inputs.on_tip(x, y)
                    robot.note_tracking()
                    path.add(x, y)
                    y_true = (float(np.interp(s.probe, *plant.shape().T))
                              if fr.truth is not None else math.nan)
                    tracked_rows.append((t, x, y, y_true))
                elif seen_needle:
                    lost_frames += 1
                is_lost = res.status == 'lost'
                if is_lost and not was_lost and seen_needle:
                    lost_episodes += 1
                was_lost = is_lost
                if cfg.record_frames and (n_frames - 1) % cfg.record_frames == 0:
                    frames.append((t, s.probe, mono.copy(), res.roi, res.ok,
                                   (res.u, res.v), fr.truth))
        if t >= next_path - 1e-9:
            next_path += path_dt
            samples = path.sample(s.probe) if len(path) else np.zeros((0, 2))
            if samples.shape[0] >= 2:
                inputs.on_cutting_path((samples[:, 0].copy(), samples[:, 1].copy()))
        if robot.status.startswith(('done', 'ended')) or t > cfg.max_time_s:
            break
        if ctrl is not None and t >= next_solve - 1e-9:
            next_solve += period
            solve(t)
        elif planned and t >= next_solve - 1e-9:
            next_solve += period
            robot.set_plan([r for r in planned if r > s.insertion])
    return _result(
        run_key, setup, d_end, np.array(true_rows), _rows(tracked_rows, 4),
        flips_m=list(robot.executed_flips), plans=len(solve_s), late_flips=late,
        completed=robot.status.startswith('done'), sim_time_s=t, wall_s=0.0,
        stopped_at_m=robot.limit_reached_m, limit_decisions=limit_decisions,
        lost_frames=lost_frames, lost_episodes=lost_episodes, frames_total=n_frames,
        halts=halts, solve_s=solve_s, frames=frames, joints_m=_rows(joint_rows, 7),
        tips_m=_rows(tip_rows, 4), predictions=predictions, paths=paths, commands=commands)


# -- bag export --------------------------------------------------------------------------------
def write_bag(result: RunResult, bag_dir: Path, scenario_file: Optional[Path] = None) -> Path:
    """
    Write an in-process run as a rosbag2 MCAP bag of the contract topics (for report.py).

    Stamps and log times are the run's simulated time [s].  Topics: ``/robot/joint_states``
    (ultrasound runs), ``/sim/tip_truth``, ``/tracking/tip``, ``/model/prediction``,
    ``/mpc/command`` and, for the recorded frames (``HarnessConfig.record_frames``),
    ``/us/image`` and ``/sim/us_truth``; every message is built by the conversion its graph
    publisher uses.  The scenario's ``/**`` parameters go to ``params.yaml`` beside the bag
    directory.
    """
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from std_msgs.msg import Header
    import yaml

    from needle_common.conversions import ns_to_stamp, path_to_pose_array
    from needle_mpc.conversions import plan_to_msg
    from needle_robot.conversions import joint_state_to_msg
    from needle_robot.robot import JointSample
    from needle_sim.conversions import point_msg, truth_px
    from needle_tools.bag import type_definition
    from needle_tracking.conversions import mono8_to_image, tip_to_point

    def stamp(t: float) -> object:
        return ns_to_stamp(int(round(t * 1e9)))

    def header(t: float, frame: str) -> Header:
        return Header(stamp=stamp(t), frame_id=frame)

    topics = {'/robot/joint_states': 'sensor_msgs/msg/JointState',
              '/sim/tip_truth': 'geometry_msgs/msg/PointStamped',
              '/tracking/tip': 'geometry_msgs/msg/PointStamped',
              '/sim/us_truth': 'geometry_msgs/msg/PointStamped',
              '/model/prediction': 'geometry_msgs/msg/PoseArray',
              '/mpc/command': 'std_msgs/msg/Float64MultiArray',
              '/us/image': 'sensor_msgs/msg/Image'}
    events: list[tuple[float, str, object]] = []
    for row in result.joints_m[::2]:
        t = float(row[0])
        events.append((t, '/robot/joint_states',
                       joint_state_to_msg(JointSample(*(float(v) for v in row)), stamp(t))))
    for t, x, y in result.true_m[::5]:
        events.append((t, '/sim/tip_truth', point_msg((x, y, 0.0), stamp(t), 'tissue')))
    for t, x, y, z in result.tips_m:
        events.append((t, '/tracking/tip', tip_to_point(x, y, z, header(t, 'tissue'))))
    for t, depths, tips in result.predictions:
        events.append((t, '/model/prediction',
                       path_to_pose_array(depths[::4], tips[::4], 'tissue', stamp(t))))
    for t, plan in result.commands:
        events.append((t, '/mpc/command', plan_to_msg(plan)))
    for t, _probe, img, _roi, _ok, _uv, truth in result.frames:
        events.append((t, '/us/image', mono8_to_image(img, header(t, 'us_probe'))))
        events.append((t, '/sim/us_truth', point_msg(truth_px(truth), stamp(t),
                                                     'us_probe_px')))
    events.sort(key=lambda e: e[0])
    bag_dir = Path(bag_dir)
    writer = Writer(bag_dir, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in topics.items():
        msgdef, digest = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)
    for t, topic, msg in events:
        writer.write(conns[topic], int(round(t * 1e9)), serialize_message(msg))
    writer.close()
    if scenario_file is not None and scenario_file.is_file():
        doc = yaml.safe_load(scenario_file.read_text()) or {}
        common = {'/**': doc.get('/**', {})}
        (bag_dir.parent / 'params.yaml').write_text(yaml.safe_dump(common))
    return bag_dir


def add_plant_effect_arguments(ap: argparse.ArgumentParser) -> None:
    """The FE plant's effect flags: ``--twin`` and one ``--no-EFFECT`` per effect."""
    g = ap.add_argument_group('FE plant effects beyond the model (all on by default)')
    g.add_argument('--twin', action='store_true',
                   help="the model's twin: no effect beyond the controller model's physics")
    for effect in EFFECTS:
        g.add_argument(f'--no-{effect}', dest=f'no_{effect}', action='store_true',
                       help=f"switch the plant's '{effect}' off")


def plant_effects_from_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The effects that are on after ``add_plant_effect_arguments``' flags."""
    if args.twin:
        return ()
    return tuple(e for e in EFFECTS if not getattr(args, f'no_{e}'))


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description='One in-process closed-loop insertion.')
    ap.add_argument('--scenario', default='straight',
                    choices=sorted(SCENARIOS) + sorted(SCENARIO_ALIASES))
    ap.add_argument('--controller', default='nmpc', choices=list(CONTROLLERS))
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--plant', default='fe', choices=list(PLANTS))
    ap.add_argument('--sensing', default='ultrasound', choices=list(SENSING),
                    help="'ultrasound' (robot, US sim, tracker) or 'tip' (true tip + noise)")
    ap.add_argument('--frame-rate', type=float, default=30.0, help='ultrasound frames/s')
    ap.add_argument('--depth', type=float, default=0.14, help='insertion depth [m]')
    ap.add_argument('--period', type=float, default=None, help='controller period [s]')
    ap.add_argument('--t-max', type=float, default=None, help='solve offset t_max [s]')
    ap.add_argument('--bag', type=Path, default=None,
                    help='write the run as an MCAP bag here (for scripts/report.py)')
    ap.add_argument('--bag-frame-every', type=int, default=10,
                    help='record every k-th ultrasound frame into the bag')
    add_plant_effect_arguments(ap)
    args = ap.parse_args(argv)
    try:
        cfg = HarnessConfig(plant=args.plant, sensing=args.sensing,
                            plant_effects=plant_effects_from_args(args),
                            frame_rate_hz=args.frame_rate, max_depth_m=args.depth,
                            period_s=args.period, t_max_s=args.t_max,
                            record_frames=args.bag_frame_every if args.bag else 0)
    except ValueError as exc:
        ap.error(str(exc))
    res = run(args.scenario, args.controller, args.seed, cfg)
    print(json.dumps(res.summary(), indent=1))
    if args.bag is not None:
        write_bag(res, args.bag, scenario_path(res.scenario))
        print(f'wrote {args.bag}')
    return 0


__all__ = ['add_plant_effect_arguments', 'CONTROLLERS', 'controller_model_params',
           'ControllerSetup', 'FePlant',
           'HarnessConfig', 'make_controller', 'plant_effects_from_args',
           'make_plant', 'ModelPlant', 'PLANTS', 'resolve_scenario', 'run', 'run_insertion',
           'RunResult', 'Scenario', 'SCENARIO_ALIASES', 'SCENARIOS', 'SENSING', 'SimConfig',
           'SimResult', 'write_bag']

if __name__ == '__main__':
    sys.exit(main())
