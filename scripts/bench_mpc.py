#!/usr/bin/env python3
"""
Solver benchmark: the paper's simulated annealing (t_c = 10 s) vs the exact superposition solver.

Same problems for both (scenario I windows and scenario II's full horizon from fresh and
mid-insertion states); prints cost, feasibility, wall time and the speed ratio, measured in one
run.  SA evaluates each candidate by one model prediction (the paper's way) and re-anneals until
its budget is spent.  ``--quick`` uses a 1 s budget.
"""

import argparse
import time

import numpy as np

from needle_evaluation.closed_loop import LoopConfig, run_closed_loop
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_mpc.annealing import AnnealingConfig, SimulatedAnnealing
from needle_mpc.controller import ControllerConfig, Measurement, NmpcController, scenario
from needle_mpc.exact import ExactConfig, ExactSolver
from needle_mpc.problem import Problem


def reachability() -> None:
    """Scenario II from 5 mm, pure targeting: the exact optimum's target error per margin."""
    model = MechanicsModel(options=ModelOptions(n_modes=4, step_m=5e-4))
    st = model.initial_state(0.005, 2e-4, None, 1)
    print('scenario II, nominal model, from 5 mm, target_weight 1 (pure targeting), exact')
    for u_max, grid in ((3, 1e-3), (4, 2e-3), (5, 4e-3)):
        for margin in (0.75e-3, 1.0e-3, 1.25e-3):
            pc, desired, ob = scenario('II', target_weight=1.0, obstacle_margin_m=margin,
                                       u_max=u_max, grid_m=grid)
            pb = Problem(model, st, pc, desired, ob)
            sol = ExactSolver().solve(pb)
            tips = pb.tips(pb.indices_of(sol.rotations_m))
            print(f'U_max {u_max} grid {grid * 1e3:.0f} mm margin {margin * 1e3:.2f} mm: '
                  f'target error {abs(tips[-1] - desired.target[1]) * 1e3:.2f} mm, '
                  f'predicted clearance {ob.clearance_m(pb.depths_m, tips) * 1e3:.2f} mm, '
                  f'flips {[round(r * 1e3) for r in sol.rotations_m]} mm')


def measurement_at(d: float) -> Measurement:
    """The bench's measurement at depth d: tip at the path start, a straight cutting path."""
    cp = (np.linspace(0.0, d, 20), np.zeros(20)) if d > 0 else None
    return Measurement(depth_m=float(d), bevel_sign=1, tip_depth_m=float(d) if d else None,
                       tip_m=0.0 if d else None, cutting_path=cp)


def per_depth() -> None:
    """Scenario II decisions from a fresh model: 3 timed repeats per measured depth."""
    model = MechanicsModel(options=ModelOptions(n_modes=4, step_m=5e-4))
    pc, desired, ob = scenario('II')
    ctrl = NmpcController(model, ExactSolver(), desired, ControllerConfig(pc, 1.0), ob)
    print('scenario II decision (NmpcController.step, exact) per depth; the first call of the '
          'process fills the model caches')
    for d in np.arange(0.0, 0.125, 0.005):
        meas = measurement_at(d)
        ms = []
        for _ in range(3):
            ctrl.reset()
            t0 = time.perf_counter()
            res = ctrl.step(meas)
            ms.append((time.perf_counter() - t0) * 1e3)
        sol = res.solution
        print(f'{d * 1e3:5.0f} mm: {" ".join(f"{t:5.1f}" for t in ms)} ms, '
              f'{sol.info["candidates"] if sol else 0:3d} candidates, predicted intrusion '
              f'{sol.violation_m * 1e3 if sol else 0.0:.3f} mm')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--quick', action='store_true', help='SA budget 1 s instead of 10 s')
    ap.add_argument('--evaluation', default='predict', choices=['predict', 'superposition'])
    ap.add_argument('--reachability', action='store_true',
                    help='only: best open-loop target error vs obstacle margin (nominal model)')
    ap.add_argument('--per-depth', action='store_true',
                    help='only: scenario II decision time per depth (3 repeats, a fresh model)')
    args = ap.parse_args()
    if args.reachability:
        reachability()
        return
    if args.per_depth:
        per_depth()
        return
    budget = 1.0 if args.quick else 10.0
    model = MechanicsModel(options=ModelOptions(n_modes=4, step_m=5e-4))
    problems = []
    for name, d0, w0, s0 in (('I', 0.005, 2e-4, 1), ('I', 0.06, 1.5e-3, -1),
                             ('II', 0.005, 2e-4, 1), ('II', 0.04, 1.5e-3, -1)):
        pc, desired, ob = scenario(name)
        st = model.initial_state(d0, w0, None, s0)
        problems.append((f'{name} from {d0 * 1e3:.0f} mm', Problem(model, st, pc, desired, ob)))
    print(f'SA budget t_c = {budget:.0f} s, evaluation = {args.evaluation}')
    print(f'{"problem":16s} {"cand":>4s} {"exact cost":>10s} {"ms":>7s} {"SA cost":>10s} '
          f'{"SA s":>6s} {"SA best at s":>12s} {"evals":>6s} {"SA/exact t":>10s} feasible')
    for label, pb in problems:
        t0 = time.perf_counter()
        pb2 = Problem(pb.model, pb.state, pb.config, pb.desired, pb.obstacle)
        build = time.perf_counter() - t0
        ex = ExactSolver().solve(pb2)
        t_exact = build + ex.wall_s
        sa = SimulatedAnnealing(AnnealingConfig(time_budget_s=budget, reanneal=True,
                                                evaluation=args.evaluation, seed=1)).solve(pb)
        print(f'{label:16s} {pb.n_candidates:4d} {ex.cost:10.4f} {t_exact * 1e3:7.1f} '
              f'{sa.cost:10.4f} {sa.wall_s:6.2f} {sa.info["time_to_best_s"]:12.2f} '
              f'{sa.evaluations:6d} {sa.wall_s / t_exact:10.0f} '
              f'{ex.feasible}/{sa.feasible}')
    print('exact ms = problem build (model transfer + basis) + enumeration; '
          'cost in mm^2 (eq. 24)')
    # whole controller decisions (state prediction from the measurement + build + solve)
    pc, desired, ob = scenario('II')
    print('scenario II full-horizon decisions (NmpcController.step = state prediction + '
          'build + solve):')
    ref = {}
    for method in ('blocks', 'auto'):
        ctrl = NmpcController(model, ExactSolver(ExactConfig(method=method)), desired,
                              ControllerConfig(pc, 1.0), ob)
        times = []
        for d in np.arange(0.0, 0.125, 0.005):
            meas = measurement_at(d)
            for _ in range(3):
                ctrl.reset()
                t0 = time.perf_counter()
                ctrl.step(meas)
                times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        ref[method] = ms
        label = 'block enumeration (reference)' if method == 'blocks' else 'exact (sweep)'
        print(f'  {label:30s} depths 0-120 mm, {ms.size} solves: median {np.median(ms):5.1f} '
              f'ms, p95 {np.percentile(ms, 95):5.1f} ms, max {ms.max():5.1f} ms')
    print(f'  blocks/sweep median ratio {np.median(ref["blocks"]) / np.median(ref["auto"]):.1f}x,'
          f' max ratio {ref["blocks"].max() / ref["auto"].max():.1f}x')
    ms = []
    for seed in range(3):
        res = run_closed_loop('II', ExactSolver(), seed=seed, loop=LoopConfig(plant='fe'))
        ms.extend(res.solve_s)
    ms = np.array(ms) * 1e3
    print(f'  closed loop, FE plant, seeds 0-2, {ms.size} decisions:         median '
          f'{np.median(ms):5.1f} ms, p95 {np.percentile(ms, 95):5.1f} ms, max {ms.max():5.1f} ms')

if __name__ == '__main__':
    main()
