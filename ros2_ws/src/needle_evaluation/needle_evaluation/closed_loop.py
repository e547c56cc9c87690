"""
``run_closed_loop``: the harness with tip sensing, under the settings and names it always had.

A thin front end of ``needle_evaluation.harness`` (sensing ``'tip'``): every ``sample_s`` the
tip is measured (true tip + Gaussian noise), the controller solves from the measurement, and its
plan reaches the robot ``t_max`` later; the insertion starts at 5 mm (inserted by hand in the
paper) after one solve before the insertion.  Plants: 'model' (the mechanics model with Ks, Cs,
Q, P perturbed by up to +-25 %, seeded) or 'fe' (needle_sim's finite-element plant; flips
are 180-degree turns of ``turn_time_s``).  Solvers by name as ``needle_mpc.solvers.make_solver``
('paper-sa': Algorithm 6.2 with the paper's settings, t_c <= 10 s wall clock, seeded with the
run's seed, t_max 10 s) or as an object.
"""

from dataclasses import dataclass
from typing import Optional

from needle_model.mechanics import ModelOptions
from needle_mpc.solvers import make_solver

from .harness import HarnessConfig, PAPER_PERIOD_S, run, RunResult

PAPER_T_MAX_S = PAPER_PERIOD_S  # the paper's time offset of the solve (Sec. 7.2)

LoopResult = RunResult  # depth_m, tip_m, flips_m, final_error_m, clearance_m, late_flips, ...


@dataclass(frozen=True)
class LoopConfig:
    """
    plant : 'model' or 'fe'; deviation : plant parameter spread (+-); noise_m : tip noise std.

    sample_s : tracking/control period [s]; start_depth_m : hand-inserted depth [m];
    turn_time_s : duration of a flip on the 'fe' plant [s].
    plant_effects : the 'fe' plant's effects beyond the model (None: all; (): the twin).
    adaptation : the controller re-estimates the bevel-force scale (needle_mpc.adaptation).
    """

    plant: str = 'model'
    deviation: float = 0.25
    noise_m: float = 6e-5
    sample_s: float = 0.5
    start_depth_m: float = 5e-3
    turn_time_s: float = 0.15
    plant_effects: Optional[tuple[str, ...]] = None
    adaptation: bool = False

    def __post_init__(self) -> None:
        self.harness_config()  # validates

    def harness_config(self, t_max_s: Optional[float] = None,
                       options: Optional[ModelOptions] = None, predictor: str = 'mechanics',
                       problem_overrides: Optional[dict] = None) -> HarnessConfig:
        """The harness settings of this loop (tip sensing; paper-sa at this sample period)."""
        return HarnessConfig(
            plant=self.plant, sensing='tip', deviation=self.deviation, noise_m=self.noise_m,
            plant_effects=self.plant_effects, adaptation=self.adaptation,
            start_depth_m=self.start_depth_m, turn_time_s=self.turn_time_s,
            period_s=self.sample_s, t_max_s=t_max_s, sa_period_s=self.sample_s,
            sa_t_max_s=PAPER_T_MAX_S if t_max_s is None else float(t_max_s),
            sa_max_iter=None, sa_budget_s=10.0, sa_seed=None, predictor=predictor,
            model_options=options, problem_overrides=dict(problem_overrides or {}))


def run_closed_loop(scenario_name: str, solver: object = 'exact', seed: int = 0,
                    loop: Optional[LoopConfig] = None, t_max_s: Optional[float] = None,
                    options: Optional[ModelOptions] = None, model: str = 'mechanics',
                    **problem_kw: object) -> RunResult:
    """
    One seeded closed-loop insertion of a scenario ('I' / 'straight', 'II' / 'obstacle').

    Parameters
    ----------
    solver : a solver object, or a name for ``make_solver``: 'exact', 'none' (no controller)
        or 'paper-sa' (Algorithm 6.2 with the paper's settings, superposition evaluation,
        t_c <= 10 s; t_max defaults to the paper's 10 s for it).
    t_max_s : time offset of the solve [s]; None: one sample period ('paper-sa': 10 s).
    options : the mechanics model's options (predictor and 'model' plant).
    model : the controller's predictor, 'mechanics' or 'kinematic'; the 'model' plant is always
        the perturbed mechanics model.
    problem_kw : overrides of ``needle_mpc.controller.scenario``.

    Returns
    -------
    RunResult with the true tip trajectory (``depth_m``, ``tip_m``), executed flips, the final
    targeting error, the smallest clearance from the obstacle boundary (inf without one), late
    flips, and for each executed flip how far ahead of the needle [m] its command was first
    delivered (``flip_lead_m``).
    """
    loop = loop if loop is not None else LoopConfig()
    cfg = loop.harness_config(t_max_s, options, model, problem_kw)
    obj = None
    if not isinstance(solver, str):
        controller, obj = 'nmpc', solver
    elif solver in ('exact', 'paper-sa', 'none'):
        controller = {'exact': 'nmpc', 'paper-sa': 'paper-sa', 'none': 'none'}[solver]
    else:
        controller, obj = 'nmpc', make_solver(solver)
    if controller == 'nmpc' and model == 'kinematic':
        controller = 'kinematic'
    return run(scenario_name, controller, seed, cfg, solver=obj)


__all__ = ['LoopConfig', 'LoopResult', 'PAPER_T_MAX_S', 'run_closed_loop']
