"""
The reachability oracle: the best final error any controller could have reached on a run's plant.

For one seeded run, the oracle searches the open-loop flip schedules on that run's **true plant**
(the seed's parameter factors and effects, the exact tip, no noise, the ideal robot of the tip
chain: constant speed, the 5 mm hand insertion, each flip a 180-degree turn of ``turn_time_s``
starting at its depth) for the least final error |tip(140 mm) - target| under

- the clearance requirement on the plant's own tip path: at least ``required_m`` (1.0 mm) from
  the obstacle's boundary at every plant step;
- the rotation budget: at most ``u_max`` (3) flips, on the controllers' absolute 1 mm grid.

How, by plant (``OracleResult.method``):

- ``'superposition'`` (the ``model`` plant, the perturbed 4-mode mechanics model): that plant
  is linear in the bevel sign, so the exact solver (``needle_mpc.exact``) on the plant's own
  model with the target as the only cost and the requirement as the obstacle margin returns
  the global optimum on the grid (certified: every schedule of <= U_max flips is costed).
- ``'search'`` (the ``fe`` plant): the FE plant is not linear in the bevel sign (the strain
  stiffening of the foundation, inclusions that depend on where the path cut; the torsional lag
  alone keeps it linear for turns that do not overlap), so the oracle cannot be certified. It
  is a search *evaluated on the plant* (the plant never shares the controller's equations):
  (1) the exact optimum on the mechanics model with the seed's Ks, Cs, Q, P factors, corrected
  by the defect (plant path minus model path) of the last schedule simulated on the plant,
  iterated (``iterations``) from the controller's own schedule, from no flip, from the model
  optimum with a 0.15 mm wider margin and from the model optimum of the scenario's
  path-tracking cost (schedules of other shapes: a wide swing, a jog beside the obstacle); (2) a
  coordinate search on the plant (each flip moved by +-1 mm, a flip removed) from the best
  feasible schedule found, until no move improves. Every candidate's figures are the plant's.
  The run's own executed schedule, replayed on the oracle's actuation, is always one of the
  candidates, so ``oracle <= replay`` by construction; ``check_not_beaten`` flags a run whose
  error is below its oracle by more than the actuation tolerance (a bug in the search or in
  the actuation).

**The regret split** (``split_at_m``, on by default in the evaluation): a run that kept the
required clearance kept some more, and on this scenario every 0.1 mm of extra clearance costs
0.2-0.3 mm of final error (the reach falls off steeply with the margin).  So the oracle is
searched again with the run's own true clearance as the requirement (the same search, sharing
the plant runs; the requirement is lowered to the run's schedule's replayed clearance when
that is less, so the run's schedule is one of its candidates): ``regret = control + margin``,
``control = error - oracle(run's clearance)`` (what the controller lost at the clearance it
kept) and ``margin = oracle(run's clearance) - oracle(required)`` (what the clearance beyond
the requirement cost: the price of the guarantee under the run's uncertainty, not a control
error at that clearance).

Plant simulations share their prefixes: the plant's state is kept every ``snapshot_every_m``
of depth for every flip prefix, and a schedule resumes from the deepest state whose flips
before it are its own (an exact resume: the same plant steps).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
import math
import time
from typing import Any, Optional, Sequence

import numpy as np

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.controller import advance_path
from needle_mpc.exact import ExactSolver
from needle_mpc.problem import MM, Problem, ProblemConfig
from needle_mpc.reach import reach_problem
from needle_mpc.trajectories import DesiredPath, Obstacle
from needle_sim.plant import EFFECTS, Plant, PlantConfig

METHODS = ('superposition', 'search')


@dataclass(frozen=True)
class OracleConfig:
    """
    The oracle's requirement, budget and search settings (SI units).

    required_m : clearance from the obstacle's boundary the true path must keep [m].
    u_max : most flips; grid_m : the flips' absolute depth grid [m].
    iterations : defect-corrected model solves per starting schedule (FE plant).
    polish_moves_m : the coordinate search's flip moves [m] (FE plant).
    max_sims : bound on plant simulations per run (FE plant; the search stops there).
    snapshot_every_m : depth between the plant states kept for prefix sharing [m].
    step_s : the ideal robot's plant step [s] (0.05 s = 0.1 mm at 2 mm/s, the tip chain's).
    tolerance_m : how far a run may end below its oracle before ``check_not_beaten`` calls
        it a bug: the actuation's difference (tip chain: the same robot, the plant stepped in
        other pieces; ultrasound chain: the driver's rotation PID instead of linear turns).
    """

    required_m: float = 1e-3
    u_max: int = 3
    grid_m: float = 1e-3
    iterations: int = 3
    polish_moves_m: tuple[float, ...] = (-1e-3, 1e-3)
    max_sims: int = 24
    snapshot_every_m: float = 2e-3
    step_s: float = 0.05
    tolerance_m: float = 5e-5

    def __post_init__(self) -> None:
        for name in ('required_m', 'grid_m', 'snapshot_every_m', 'step_s', 'tolerance_m'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'OracleConfig.{name} must be finite and >= 0, got {v}')
        if not 0 <= self.u_max <= 5:
            raise ValueError(f'OracleConfig.u_max must be in [0, 5], got {self.u_max}')
        if self.iterations < 1 or self.max_sims < 1:
            raise ValueError('OracleConfig.iterations and max_sims must be >= 1')


@dataclass(frozen=True)
class Candidate:
    """One schedule evaluated on the plant: flips [m], final error [m], true clearance [m]."""

    flips_m: tuple[float, ...]
    error_m: float
    clearance_m: float
    source: str

    def feasible(self, required_m: float) -> bool:
        return self.clearance_m >= required_m - 1e-12


@dataclass
class OracleResult:
    """
    A run's oracle.

    error_m, flips_m, clearance_m : the best feasible schedule's final error, flips and true
        clearance (error inf when no schedule keeps the clearance).
    method : 'superposition' (certified) or 'search'; sims : plant simulations (FE) or model
        solves; wall_s : the oracle's wall time [s].
    replay : the run's own schedule on the oracle's actuation (None: not given).
    candidates : every schedule evaluated, in order.
    at_clearance, at_required_m : the regret split (``split_at_m``): the oracle under the
        run's own true clearance as the requirement, and that requirement [m] (None: no
        split asked, or the run did not keep the required clearance).
    """

    error_m: float
    flips_m: tuple[float, ...]
    clearance_m: float
    method: str
    sims: int
    wall_s: float
    replay: Optional[Candidate] = None
    candidates: list[Candidate] = field(default_factory=list)
    at_clearance: Optional['OracleResult'] = None
    at_required_m: Optional[float] = None

    def summary(self) -> dict:
        """JSON-ready figures (mm)."""
        fin = math.isfinite(self.error_m)
        at = self.at_clearance
        at_fin = at is not None and math.isfinite(at.error_m)
        split = {
            'oracle_at_clearance_mm': at.error_m * MM if at_fin else None,
            'oracle_at_clearance_flips_mm': [f * MM for f in at.flips_m] if at_fin else None,
            'oracle_split_required_mm': (self.at_required_m * MM
                                         if self.at_required_m is not None else None),
            'oracle_split_sims': at.sims if at is not None else None,
            'oracle_split_wall_s': at.wall_s if at is not None else None,
        }
        return {**split,
            'oracle_error_mm': self.error_m * MM if fin else None,
            'oracle_flips_mm': [f * MM for f in self.flips_m],
            'oracle_clearance_mm': self.clearance_m * MM if fin else None,
            'oracle_method': self.method, 'oracle_sims': self.sims,
            'oracle_wall_s': self.wall_s,
            'oracle_replay_error_mm': None if self.replay is None else self.replay.error_m * MM,
            'oracle_replay_clearance_mm': (None if self.replay is None
                                           else self.replay.clearance_m * MM),
        }


# -- the FE plant on the ideal robot, with prefix sharing ---------------------------------------
def _snap(plant: Plant) -> Plant:
    """An independent copy of a plant (its arrays copied, its configuration shared)."""
    out = copy.copy(plant)
    for name, value in vars(plant).items():
        if isinstance(value, np.ndarray):
            setattr(out, name, value.copy())
    return out


class PlantRunner:
    """
    Open-loop insertions of one FE plant on the tip chain's ideal robot.

    ``run(flips)`` inserts from 0 (the hand insertion to ``start_depth_m`` at the speed, no
    flip), then to ``depth_end_m`` in steps of ``step_s``, each flip a linear 180-degree turn
    of ``turn_time_s`` from the time the needle reaches its depth (``FePlant.advance``'s
    actuation), and returns the tip path (depths, y) on every step.
    """

    def __init__(self, plant_config: PlantConfig, seed: int, speed_mps: float,
                 turn_time_s: float, start_depth_m: float, depth_end_m: float,
                 step_s: float = 0.05, snapshot_every_m: float = 2e-3) -> None:
        self.config = plant_config
        self.seed = seed
        self.speed = speed_mps
        self.turn = turn_time_s
        self.start = start_depth_m
        self.end = depth_end_m
        self.step_s = step_s
        self.n_steps = int(math.ceil((depth_end_m - start_depth_m) / (speed_mps * step_s)
                                     - 1e-9))
        self.every = max(1, int(round(snapshot_every_m / (speed_mps * step_s))))
        self.sims = 0
        self.steps = 0
        # (flip prefix, step index) -> (plant, depths so far, tips so far)
        self._snaps: dict[tuple[tuple[float, ...], int],
                          tuple[Plant, np.ndarray, np.ndarray]] = {}
        p = Plant(plant_config, seed=seed)
        t_hand = start_depth_m / speed_mps
        depths, tips = [0.0], [0.0]
        n = max(1, int(math.ceil(t_hand / step_s - 1e-9)))
        for k in range(1, n + 1):
            p.step(t_hand / n, start_depth_m * k / n, 0.0)
            depths.append(p.depth_m)
            tips.append(float(p.tip()[1]))
        self.t_hand = t_hand
        self._snaps[((), 0)] = (p, np.asarray(depths), np.asarray(tips))
        self.factors = dict(p.factors)

    def depth_at(self, k: int) -> float:
        return min(self.start + self.speed * self.step_s * k, self.end)

    def _angle(self, t: float, flips: Sequence[float]) -> float:
        a = 0.0
        for j, r in enumerate(flips):
            tf = r / self.speed  # the run's clock starts with the hand insertion at depth 0
            frac = min(max((t - tf) / self.turn, 0.0), 1.0) if self.turn > 0 else float(t >= tf)
            a += math.pi * frac if j % 2 == 0 else -math.pi * frac
        return a

    def run(self, flips_m: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The tip path (depths, y) [m] of the schedule ``flips_m`` (ascending, in range)."""
        flips = tuple(sorted(round(float(r), 9) for r in flips_m))
        self.sims += 1
        # the deepest kept state whose flips before it are this schedule's
        best_k = 0
        for (prefix, k) in self._snaps:
            if k > best_k and prefix == tuple(r for r in flips if r < self.depth_at(k) - 1e-12):
                best_k = k
        prefix0 = tuple(r for r in flips if r < self.depth_at(best_k) - 1e-12)
        plant0, d0, y0 = self._snaps[(prefix0 if best_k else (), best_k)]
        plant = _snap(plant0)
        n0 = d0.size
        depths = np.empty(n0 + self.n_steps - best_k)
        tips = np.empty_like(depths)
        depths[:n0], tips[:n0] = d0, y0
        i = n0
        for k in range(best_k + 1, self.n_steps + 1):
            t = self.t_hand + self.step_s * k
            d = self.depth_at(k)
            dt = (d - self.depth_at(k - 1)) / self.speed
            plant.step(dt, d, self._angle(t, flips))
            self.steps += 1
            depths[i], tips[i] = plant.depth_m, plant.tip()[1]
            i += 1
            if k % self.every == 0 and k < self.n_steps:
                key = (tuple(r for r in flips if r < d - 1e-12), k)
                if key not in self._snaps:
                    self._snaps[key] = (_snap(plant), depths[:i].copy(), tips[:i].copy())
        return depths, tips


# -- the oracle ---------------------------------------------------------------------------------
def _evaluate(depths: np.ndarray, tips: np.ndarray, target: tuple[float, float],
              obstacle: Optional[Obstacle]) -> tuple[float, float]:
    err = math.hypot(float(depths[-1]) - target[0], float(tips[-1]) - target[1])
    clear = obstacle.clearance_m(depths, tips) if obstacle is not None else math.inf
    return err, clear


def _oracle_problem(model: MechanicsModel, desired: DesiredPath, obstacle: Optional[Obstacle],
                    depth_end_m: float, speed_mps: float, cfg: OracleConfig) -> Problem:
    """Pure targeting from the fresh start, the requirement as the obstacle margin."""
    return reach_problem(model, desired, obstacle, depth_end_m, speed_mps, cfg.u_max,
                         cfg.grid_m, cfg.required_m)


def _shift_base(pb: Problem, delta_m: np.ndarray) -> None:
    """Add a defect to a problem's no-flip tips and refresh the terms that depend on it."""
    pb.base_m = pb.base_m + delta_m
    err = (pb.base_m - pb.desired_m) * MM
    wG = pb.G_m * MM * pb.weights[None, :]
    pb.cross = wG @ err
    pb.e0 = float(np.sum(pb.weights * err ** 2))


def model_params(factors: dict[str, float], nominal: Optional[NeedleParams] = None
                 ) -> NeedleParams:
    """NeedleParams with a plant's per-run factors (keys: NeedleParams field names)."""
    p = nominal if nominal is not None else NeedleParams()
    return p.replace(**{k: getattr(p, k) * v for k, v in factors.items()})


def fe_oracle(seed: int, desired: DesiredPath, obstacle: Optional[Obstacle],
              depth_end_m: float = 0.14, speed_mps: float = 2e-3, turn_time_s: float = 0.15,
              start_depth_m: float = 5e-3, plant_config: Optional[PlantConfig] = None,
              run_flips_m: Optional[Sequence[float]] = None,
              config: Optional[OracleConfig] = None,
              model_options: Optional[ModelOptions] = None,
              tracking: Optional[ProblemConfig] = None,
              split_at_m: Optional[float] = None) -> OracleResult:
    """
    The oracle of a run on the FE plant of ``seed`` (module doc, method 'search').

    ``run_flips_m``: the run's executed flips, replayed as a candidate and the first start of
    the defect iteration.  ``tracking``: the scenario's problem (path tracking), whose model
    optimum is one more start.  ``split_at_m``: the run's true clearance; the same search is
    then run again with it as the requirement (``OracleResult.at_clearance``, sharing the
    plant's runs), which splits the regret (module doc).
    """
    cfg = config if config is not None else OracleConfig()
    t0 = time.perf_counter()
    pcfg = plant_config if plant_config is not None else PlantConfig()
    runner = PlantRunner(pcfg, seed, speed_mps, turn_time_s, start_depth_m, depth_end_m,
                         cfg.step_s, cfg.snapshot_every_m)
    target = (depth_end_m, float(desired(np.array([depth_end_m]))[0]))
    cands: dict[tuple[float, ...], Candidate] = {}
    paths: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}
    lo, hi = start_depth_m, depth_end_m

    def key(flips: Sequence[float]) -> tuple[float, ...]:
        return tuple(sorted(round(float(r), 9) for r in flips))

    def sim(flips: Sequence[float], source: str) -> Candidate:
        k = key(flips)
        if k not in cands:
            d, y = runner.run(k)
            err, clear = _evaluate(d, y, target, obstacle)
            cands[k] = Candidate(k, err, clear, source)
            paths[k] = (d, y)
        return cands[k]

    def best(required_m: float) -> Optional[Candidate]:
        ok = [c for c in cands.values() if c.feasible(required_m)]
        return min(ok, key=lambda c: (c.error_m, len(c.flips_m))) if ok else None

    replay = None
    if run_flips_m is not None:
        flips = [r for r in run_flips_m if lo <= r < hi]
        replay = sim(flips, 'replay')
    model = MechanicsModel(model_params(runner.factors),
                           model_options or ModelOptions(n_modes=4, step_m=5e-4))
    solver = ExactSolver()
    # the fresh start and the depth nodes the defects are taken on (the requirement does not
    # change them: one problem serves every search)
    pb0 = _oracle_problem(model, desired, obstacle, depth_end_m, speed_mps, cfg)

    def search(required_m: float, budget: int) -> Candidate:
        """
        The search of the module doc under ``required_m``.

        It stops when the plant has run ``budget`` simulations in all, and shares the plant's
        runs (and their candidates) with any search before it.
        """
        rc = replace(cfg, required_m=required_m)
        # (1) the defect-corrected exact model optimum, from the run's schedule and from no
        # flip
        starts = [replay.flips_m] if replay is not None and len(replay.flips_m) <= cfg.u_max \
            else []
        starts.append(())
        # the model optima of other shapes: a wider margin, and the path-tracking cost of the
        # scenario (its plans jog beside the obstacle rather than swing wide)
        wide = reach_problem(model, desired, obstacle, depth_end_m, speed_mps, cfg.u_max,
                             cfg.grid_m, required_m + 1.5e-4)
        starts.append(key(solver.solve(wide).rotations_m))
        if tracking is not None:
            pc = replace(tracking, u_max=cfg.u_max, obstacle_margin_m=required_m,
                         target_depth_m=depth_end_m, horizon_m=0.0, grid_m=cfg.grid_m)
            starts.append(key(solver.solve(Problem(model, model.initial_state(), pc, desired,
                                                   obstacle)).rotations_m))
        starts = list(dict.fromkeys(starts))
        for start in starts:
            s = start
            for _ in range(cfg.iterations):
                if runner.sims >= budget:
                    break
                sim(s, 'model')
                d_p, y_p = paths[key(s)]
                pm = model.predict(pb0.state, depth_end_m, speed_mps, list(s))
                delta = np.interp(pb0.depths_m, d_p, y_p) - np.interp(pb0.depths_m, pm.depth_m,
                                                                    pm.tip_m)
                pb = _oracle_problem(model, desired, obstacle, depth_end_m, speed_mps, rc)
                _shift_base(pb, delta)
                nxt = key(solver.solve(pb).rotations_m)
                if nxt in cands:
                    break
                s = nxt
            if s not in cands and runner.sims < budget:
                sim(s, 'model')
        # (2) coordinate search on the plant from the best feasible schedule
        b = best(required_m)
        improved = b is not None
        while improved and runner.sims < budget:
            improved = False
            cur = b.flips_m
            moves: list[tuple[float, ...]] = []
            for j in range(len(cur)):
                for dm in cfg.polish_moves_m:
                    r = round(cur[j] + dm, 9)
                    if lo <= r < hi and all(abs(r - q) > 1e-9
                                            for i, q in enumerate(cur) if i != j):
                        moves.append(key(cur[:j] + (r,) + cur[j + 1:]))
                moves.append(key(cur[:j] + cur[j + 1:]))  # one flip fewer
            # cheapest first: moves of late flips resume from deep snapshots
            moves.sort(key=lambda m: -min([x for x in m if x not in cur] or [hi]))
            for m in moves:
                if runner.sims >= budget:
                    break
                c = sim(m, 'polish')
                if c.feasible(required_m) and c.error_m < b.error_m - 1e-9:
                    b, improved = c, True
                    break
        return b if b is not None else Candidate((), math.inf, math.nan, 'none')

    b = search(cfg.required_m, cfg.max_sims)
    out = OracleResult(b.error_m, b.flips_m, b.clearance_m, 'search', runner.sims,
                       time.perf_counter() - t0, replay, list(cands.values()))
    split = _split_requirement(split_at_m, replay, cfg)
    if split is not None:
        t1, n0 = time.perf_counter(), runner.sims
        a = search(split, n0 + cfg.max_sims)
        out.at_clearance = OracleResult(a.error_m, a.flips_m, a.clearance_m, 'search',
                                        runner.sims - n0, time.perf_counter() - t1, replay)
        out.at_required_m = split
        out.candidates = list(cands.values())
        out.wall_s = time.perf_counter() - t0
    return out


def _split_requirement(split_at_m: Optional[float], replay: Optional[Candidate],
                       cfg: OracleConfig) -> Optional[float]:
    """
    The regret split's requirement: the run's own true clearance, floored to 1 um.

    Lowered to the run's schedule's replayed clearance when that is less, so the run's own
    schedule is always a candidate of the split's search (its control regret is then >= 0 up
    to the actuation).  None when no split is asked or the run did not keep ``required_m``.
    """
    if split_at_m is None or not math.isfinite(split_at_m) or split_at_m < cfg.required_m:
        return None
    c = split_at_m
    if replay is not None and math.isfinite(replay.clearance_m):
        c = min(c, replay.clearance_m)
    c = math.floor(c * 1e6) / 1e6 - 1e-9
    return c if c >= cfg.required_m else None


def model_oracle(params: NeedleParams, desired: DesiredPath, obstacle: Optional[Obstacle],
                 depth_end_m: float = 0.14, speed_mps: float = 2e-3,
                 run_flips_m: Optional[Sequence[float]] = None,
                 config: Optional[OracleConfig] = None,
                 model_options: Optional[ModelOptions] = None,
                 split_at_m: Optional[float] = None) -> OracleResult:
    """
    The oracle on a mechanics-model plant of ``params``: exact by superposition (module doc).

    ``split_at_m``: as ``fe_oracle``'s (the exact optimum again, under the run's clearance).

    The problem's constraint holds on the model's depth nodes, the same nodes the 'model'
    plant's path is recorded on, so its optimum is the plant's.
    """
    from needle_evaluation.harness import MODEL_PLANT_OPTIONS  # the 'model' plant's model

    cfg = config if config is not None else OracleConfig()
    t0 = time.perf_counter()
    model = MechanicsModel(params, model_options or MODEL_PLANT_OPTIONS)
    pb = _oracle_problem(model, desired, obstacle, depth_end_m, speed_mps, cfg)
    target = (depth_end_m, float(desired(np.array([depth_end_m]))[0]))

    def on_plant(flips: Sequence[float], source: str) -> Candidate:
        _s, d, y = advance_path(model, model.initial_state(), depth_end_m, speed_mps,
                                sorted(flips))
        err, clear = _evaluate(d, y, target, obstacle)
        return Candidate(tuple(sorted(flips)), err, clear, source)

    sol = ExactSolver().solve(pb)
    found = on_plant(sol.rotations_m, 'exact')
    cands = [found]
    replay = None
    if run_flips_m is not None:
        replay = on_plant([r for r in run_flips_m if 0.0 < r < depth_end_m], 'replay')
        cands.append(replay)

    def pick(required_m: float) -> Candidate:
        ok = [c for c in cands if c.feasible(required_m)]
        return min(ok, key=lambda c: c.error_m) if ok else Candidate((), math.inf, math.nan,
                                                                      'none')
    b = pick(cfg.required_m)
    out = OracleResult(b.error_m, b.flips_m, b.clearance_m, 'superposition', 1,
                       time.perf_counter() - t0, replay, cands)
    split = _split_requirement(split_at_m, replay, cfg)
    if split is not None:
        t1 = time.perf_counter()
        sol = ExactSolver().solve(_oracle_problem(model, desired, obstacle, depth_end_m,
                                                  speed_mps, replace(cfg, required_m=split)))
        cands.append(on_plant(sol.rotations_m, 'exact-split'))
        a = pick(split)
        out.at_clearance = OracleResult(a.error_m, a.flips_m, a.clearance_m, 'superposition',
                                        1, time.perf_counter() - t1, replay)
        out.at_required_m = split
        out.wall_s = time.perf_counter() - t0
    return out


def check_not_beaten(error_m: float, clearance_m: float, oracle: OracleResult,
                     config: Optional[OracleConfig] = None, completed: bool = True) -> bool:
    """
    False when a completed run that kept the clearance ended better than its oracle.

    Such a run is a bug (the search missed a schedule the run found, or the oracle's actuation
    is not the run's): the tolerance is ``OracleConfig.tolerance_m``.  A run that passed
    closer than the requirement, or stopped early, is not held to it.
    """
    cfg = config if config is not None else OracleConfig()
    if not completed or not clearance_m >= cfg.required_m:
        return True
    return bool(error_m >= oracle.error_m - cfg.tolerance_m)


# -- the evaluation's job -----------------------------------------------------------------------
def oracle_for_run(summary: dict, cfg_kw: dict, config: Optional[OracleConfig] = None,
                   split: bool = True) -> dict:
    """
    The oracle figures of one evaluation run: its summary and HarnessConfig fields in.

    Out: ``oracle_*``, ``regret_mm`` (= error - oracle) and ``oracle_ok``; with
    ``split`` (the default) also the regret split of a run that kept the clearance and
    completed: ``oracle_at_clearance_mm`` (the oracle under the run's own true clearance),
    ``regret_control_mm`` (= error - that: what the controller lost at the clearance it kept)
    and ``regret_margin_mm`` (= that - oracle: what keeping more than the required clearance
    cost).  The two add up to ``regret_mm``.

    Runs without an obstacle get ``oracle_error_mm`` None (scenario I has no requirement; its
    floor is the path-tracking cost, not the target alone).
    """
    from needle_evaluation.harness import HarnessConfig, make_controller

    hc = HarnessConfig(**cfg_kw)
    ocfg = config if config is not None else OracleConfig()
    if config is None and hc.clearance is not None:
        # the same clearance requirement as the run's (``--clearance-param
        # clearance_required_m``); the tube's other settings are the controller's, not physics
        ocfg = replace(ocfg, required_m=hc.clearance.required_m)
    setup = make_controller('none', summary['scenario'], hc)
    out: dict[str, Any] = {'oracle_error_mm': None, 'regret_mm': None, 'oracle_ok': None,
                           'regret_control_mm': None, 'regret_margin_mm': None}
    if setup.obstacle is None:
        return out
    split_at = None
    if split and bool(summary['completed']) and summary.get('stopped_at_mm') is None \
            and summary['clearance_mm'] is not None:
        split_at = summary['clearance_mm'] / MM
    depth_end = hc.max_depth_m if hc.max_depth_m is not None else setup.problem.target_depth_m
    flips = [f / MM for f in summary['flips_mm']]
    if hc.sensing == 'ultrasound':  # a flip's recorded depth is mid-turn: its planned depth
        flips = [round(f / ocfg.grid_m) * ocfg.grid_m
                 if abs(f - round(f / ocfg.grid_m) * ocfg.grid_m) < 3e-4 else f for f in flips]
        ocfg = replace(ocfg, tolerance_m=max(ocfg.tolerance_m, 5e-5))
    speed = setup.problem.speed_mps
    if hc.plant == 'model':
        rng = np.random.default_rng(summary['seed'])  # make_plant's draw for the model plant
        f = rng.uniform(1.0 - hc.deviation, 1.0 + hc.deviation, 4)
        params = model_params({'ks_n_m2': f[0], 'cs_ns_m2': f[1], 'q_n': f[2], 'p_n': f[3]})
        res = model_oracle(params, setup.desired, setup.obstacle, depth_end, speed, flips,
                           ocfg, hc.model_options, split_at)
    else:
        effects = EFFECTS if hc.plant_effects is None else hc.plant_effects
        res = fe_oracle(summary['seed'], setup.desired, setup.obstacle, depth_end, speed,
                        hc.turn_time_s, hc.start_depth_m,
                        PlantConfig(deviation=hc.deviation, effects=effects), flips, ocfg,
                        hc.model_options, setup.problem, split_at)
    out.update(res.summary())
    err = summary['error_mm']
    if out['oracle_error_mm'] is not None:
        out['regret_mm'] = err - out['oracle_error_mm']
        if out['oracle_at_clearance_mm'] is not None:
            out['regret_control_mm'] = err - out['oracle_at_clearance_mm']
            out['regret_margin_mm'] = out['oracle_at_clearance_mm'] - out['oracle_error_mm']
    clear = summary['clearance_mm'] / MM if summary['clearance_mm'] is not None else math.inf
    out['oracle_ok'] = check_not_beaten(err / MM, clear, res, ocfg,
                                        bool(summary['completed'])
                                        and summary.get('stopped_at_mm') is None)
    return out


def run_job_with_oracle(job: tuple) -> dict:
    """``needle_evaluation.evaluate.run_job`` followed by the run's oracle (one task per run)."""
    from needle_evaluation.evaluate import run_job

    out = run_job(job)
    out.update(oracle_for_run(out, job[3]))
    return out


def summarise_oracle(runs: Sequence[dict]) -> dict:
    """The oracle columns of a cell: oracle mean, regret median and max, runs beating it."""
    reg = np.array([r['regret_mm'] for r in runs if r.get('regret_mm') is not None])
    orc = np.array([r['oracle_error_mm'] for r in runs if r.get('oracle_error_mm') is not None])
    wall = [r['oracle_wall_s'] for r in runs if r.get('oracle_wall_s') is not None]
    if not orc.size:
        return {}
    ctl = np.array([r['regret_control_mm'] for r in runs
                    if r.get('regret_control_mm') is not None])
    mrg = np.array([r['regret_margin_mm'] for r in runs
                    if r.get('regret_margin_mm') is not None])
    return {'oracle_mean_mm': float(orc.mean()),
            'regret_median_mm': float(np.median(reg)) if reg.size else None,
            'regret_max_mm': float(reg.max()) if reg.size else None,
            'regret_control_median_mm': float(np.median(ctl)) if ctl.size else None,
            'regret_control_max_mm': float(ctl.max()) if ctl.size else None,
            'regret_margin_median_mm': float(np.median(mrg)) if mrg.size else None,
            'oracle_beaten': int(sum(1 for r in runs if r.get('oracle_ok') is False)),
            'oracle_wall_s_mean': float(np.mean(wall)) if wall else None,
            'oracle_sims_mean': float(np.mean([r['oracle_sims'] for r in runs
                                               if r.get('oracle_sims') is not None]))}


__all__ = ['Candidate', 'check_not_beaten', 'fe_oracle', 'METHODS', 'model_oracle',
           'model_params', 'oracle_for_run', 'OracleConfig', 'OracleResult', 'PlantRunner',
           'run_job_with_oracle', 'summarise_oracle']
