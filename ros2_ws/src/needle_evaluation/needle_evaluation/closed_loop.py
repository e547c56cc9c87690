"""
In-process closed loop: plant, robot flips, noisy tip measurement, NMPC with delay compensation.

The same order of events as the ROS graph, without ROS: every ``sample_s`` the tip is measured
(true tip + Gaussian noise), the controller solves from the measurement, and its plan reaches
the robot ``t_max`` later (the solve runs ahead by t_max; a plan that arrives after the needle
passed one of its depths would drop that flip, which is counted as late).  The insertion starts
at 5 mm (inserted by hand in the paper) after one solve before the insertion.

Plants: 'model' (the mechanics model with Ks, Cs, Q, P perturbed by up to +-25 %, seeded) or
'fe' (needle_robot_sim's finite-element plant, its own perturbations, layers, inhomogeneity;
flips are 180-degree turns of ``turn_time_s``).
"""

from dataclasses import dataclass, field
import math
from typing import Optional

import numpy as np

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.controller import (
    advance_path,
    ControllerConfig,
    make_model,
    Measurement,
    NmpcController,
    scenario,
)
from needle_mpc.solvers import make_solver

PAPER_T_MAX_S = 10.0  # the paper's time offset of the solve (Sec. 7.2)


@dataclass(frozen=True)
class LoopConfig:
    """
    plant : 'model' or 'fe'; deviation : plant parameter spread (+-); noise_m : tip noise std.

    sample_s : tracking/control period [s]; start_depth_m : hand-inserted depth [m];
    turn_time_s : duration of a flip on the 'fe' plant [s].
    """

    plant: str = 'model'
    deviation: float = 0.25
    noise_m: float = 6e-5
    sample_s: float = 0.5
    start_depth_m: float = 5e-3
    turn_time_s: float = 0.15

    def __post_init__(self) -> None:
        if self.plant not in ('model', 'fe'):
            raise ValueError(f"LoopConfig.plant must be 'model' or 'fe', got {self.plant!r}")
        for name in ('deviation', 'noise_m', 'sample_s', 'start_depth_m', 'turn_time_s'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'LoopConfig.{name} must be finite and >= 0, got {v}')
        if self.sample_s <= 0.0:
            raise ValueError(f'LoopConfig.sample_s must be > 0, got {self.sample_s}')


@dataclass
class LoopResult:
    """
    Outcome of one closed-loop insertion (SI units).

    depth_m, tip_m : the true tip path on the plant's own steps (0.5 mm model nodes, 0.1 mm
    FE steps); clearance_m : its smallest distance to the obstacle's boundary (the needle
    axis, not its surface: subtract the 0.635 mm needle radius for the surface).
    """

    depth_m: np.ndarray
    tip_m: np.ndarray
    flips_m: list[float]
    final_error_m: float
    clearance_m: float
    late_flips: int
    flip_lead_m: list[float] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)


class _ModelPlant:
    def __init__(self, params: NeedleParams, options: ModelOptions, speed: float) -> None:
        self.model = MechanicsModel(params, options)
        self.state = self.model.initial_state()
        self.speed = speed
        self.sign = 1
        self.path: list[tuple[float, float]] = [(0.0, 0.0)]

    def advance(self, depth_to: float, flips: list[float], dt: float) -> None:
        del dt
        self.state, d, y = advance_path(self.model, self.state, depth_to, self.speed, flips)
        self.path.extend(zip(d[1:].tolist(), y[1:].tolist()))
        self.sign = self.state.bevel_sign

    @property
    def depth(self) -> float:
        return float(self.state.depth_m)

    @property
    def tip(self) -> float:
        return self.state.tip_m


class _FePlant:
    def __init__(self, seed: int, deviation: float, speed: float, turn_time: float) -> None:
        from needle_robot_sim.plant import Plant, PlantConfig

        self.plant = Plant(PlantConfig(deviation=deviation), seed=seed)
        self.speed = speed
        self.turn = turn_time
        self.flip_times: list[float] = []
        self.t = 0.0
        self.sign = 1
        self.path: list[tuple[float, float]] = [(0.0, 0.0)]

    def _angle(self, t: float) -> float:
        a = 0.0
        for k, tf in enumerate(self.flip_times):
            frac = min(max((t - tf) / self.turn, 0.0), 1.0)
            a += math.pi * frac if k % 2 == 0 else -math.pi * frac
        return a

    def advance(self, depth_to: float, flips: list[float], dt: float) -> None:
        d0 = self.plant.depth_m
        for r in flips:
            self.flip_times.append(self.t + (r - d0) / self.speed)
        self.sign *= (-1) ** len(flips)
        n = max(1, int(math.ceil(dt / 0.05)))
        for k in range(1, n + 1):
            t = self.t + dt * k / n
            self.plant.step(dt / n, d0 + (depth_to - d0) * k / n, self._angle(t))
            self.path.append((self.depth, self.tip))
        self.t += dt

    @property
    def depth(self) -> float:
        return float(self.plant.depth_m)

    @property
    def tip(self) -> float:
        return float(self.plant.tip()[1])


def run_closed_loop(scenario_name: str, solver: object = 'exact', seed: int = 0,
                    loop: Optional[LoopConfig] = None, t_max_s: Optional[float] = None,
                    options: Optional[ModelOptions] = None, model: str = 'mechanics',
                    **problem_kw: object) -> LoopResult:
    """
    One seeded closed-loop insertion of scenario 'I' or 'II' to the target depth.

    Parameters
    ----------
    solver : a solver object, or a name for ``make_solver``: 'exact', 'none' (no rotation)
        or 'paper-sa' (Algorithm 6.2 with the paper's settings, superposition evaluation,
        t_c <= 10 s; t_max defaults to the paper's 10 s for it).
    t_max_s : time offset of the solve [s]; None: one sample period ('paper-sa': 10 s).
    model : the controller's predictor, 'mechanics' or 'kinematic' (``make_model``); the
        'model' plant is always the perturbed mechanics model.

    Returns
    -------
    LoopResult with the true tip trajectory, executed flips, final targeting error |y - y_t|,
    the smallest clearance from the obstacle boundary (inf without one), late flips, and for
    each executed flip how far ahead of the needle [m] its command was first delivered.
    """
    loop = loop if loop is not None else LoopConfig()
    options = options if options is not None else ModelOptions(n_modes=4, step_m=5e-4)
    pc, desired, obstacle = scenario(scenario_name, **problem_kw)
    if isinstance(solver, str):
        name = solver
        solver = make_solver(name, seed=seed) if name == 'paper-sa' else make_solver(name)
        if t_max_s is None and name == 'paper-sa':
            t_max_s = PAPER_T_MAX_S
    t_max = loop.sample_s if t_max_s is None else float(t_max_s)
    predictor = make_model(model, NeedleParams(), options)
    ctrl = NmpcController(predictor, solver, desired, ControllerConfig(pc, t_max), obstacle)
    rng = np.random.default_rng(seed)
    speed = pc.speed_mps
    if loop.plant == 'model':
        f = rng.uniform(1.0 - loop.deviation, 1.0 + loop.deviation, 4)
        nominal = NeedleParams()
        params = nominal.replace(ks_n_m2=nominal.ks_n_m2 * f[0], cs_ns_m2=nominal.cs_ns_m2 * f[1],
                                 q_n=nominal.q_n * f[2], p_n=nominal.p_n * f[3])
        plant: object = _ModelPlant(params, options, speed)
    else:
        plant = _FePlant(seed, loop.deviation, speed, loop.turn_time_s)
    d_end = pc.target_depth_m
    # hand insertion to the start depth (no rotation)
    plant.advance(loop.start_depth_m, [], loop.start_depth_m / speed)
    hist_d, hist_y = [0.0], [0.0]
    executed: list[float] = []
    robot_plan: list[float] = []
    first_delivery: dict[float, float] = {}  # plan depth -> needle depth at first delivery
    deliveries: list[tuple[float, tuple[float, ...]]] = []
    late = 0
    solve_s: list[float] = []

    def measure() -> Measurement:
        y = plant.tip + rng.normal(0.0, loop.noise_m)
        hist_d.append(plant.depth)
        hist_y.append(y)
        return Measurement(depth_m=plant.depth, bevel_sign=plant.sign,
                           tip_depth_m=plant.depth, tip_m=y,
                           cutting_path=(np.array(hist_d), np.array(hist_y)),
                           executed_flips_m=tuple(executed))

    def deliver(plan: tuple[float, ...]) -> None:
        nonlocal late, robot_plan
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

    # the solve before the insertion starts provides the first command (delivered at once)
    res = ctrl.step(measure())
    solve_s.append(res.wall_s)
    deliver(res.plan_m)
    t = 0.0
    while plant.depth < d_end - 1e-9:
        t_next = t + loop.sample_s
        # events in (t, t_next]: deliveries due, then the sample
        events = sorted([td for td, _ in deliveries if td <= t_next + 1e-12]) + [t_next]
        for te in events:
            dt = te - t
            if dt > 1e-12:
                d_to = min(plant.depth + speed * dt, d_end)
                flips = [r for r in robot_plan if plant.depth <= r < d_to]
                plant.advance(d_to, flips, dt)
                executed.extend(flips)
                robot_plan = [r for r in robot_plan if r not in flips]
                t = te
            due = [p for td, p in deliveries if td <= t + 1e-12]
            deliveries = [(td, p) for td, p in deliveries if td > t + 1e-12]
            for p in due:
                deliver(p)
        if plant.depth >= d_end - 1e-9:
            break
        res = ctrl.step(measure())
        solve_s.append(res.wall_s)
        deliveries.append((t + t_max, res.plan_m))
    td, ty = (np.array(a) for a in zip(*plant.path))  # the tip path on the plant's own steps
    target_y = float(desired(np.array([d_end]))[0])
    clearance = obstacle.clearance_m(td, ty) if obstacle is not None else math.inf
    lead = [r - first_delivery[round(r, 9)] for r in executed if round(r, 9) in first_delivery]
    return LoopResult(td, ty, executed, abs(float(ty[-1]) - target_y), clearance, late, lead,
                      solve_s)
