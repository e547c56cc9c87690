#!/usr/bin/env python3
"""
In-process closed-loop NMPC runs: scenario I and II over seeds, on the perturbed model or FE plant.

Prints per-scenario final targeting error (mean, max, sample sd: evaluate's Table 3 summary),
rotations, obstacle clearance (distance from the tip path, i.e. the needle axis, to the
obstacle's boundary), late flips and decision times (each figure measured in this run).  The
harness with tip sensing (``needle_evaluation.closed_loop``).  Problem settings can be
overridden to tune scenario II.
"""

import argparse
import time

import numpy as np

from needle_evaluation.closed_loop import LoopConfig, run_closed_loop
from needle_evaluation.evaluate import summarise
from needle_evaluation.harness import resolve_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--plant', default='model', choices=['model', 'fe'])
    ap.add_argument('--seeds', type=int, default=10)
    ap.add_argument('--first-seed', type=int, default=0)
    ap.add_argument('--scenarios', default='I,II')
    ap.add_argument('--solver', default='exact', choices=['exact', 'paper-sa', 'none'])
    ap.add_argument('--model', default='mechanics', choices=['mechanics', 'kinematic'])
    ap.add_argument('--sample-s', type=float, default=1.0, help='control period [s]')
    ap.add_argument('--t-max-s', type=float, default=None,
                    help="default: one period ('paper-sa': 10 s)")
    ap.add_argument('--margin-m', type=float, default=None, help='obstacle_margin_m override')
    ap.add_argument('--lambda-mm2', type=float, default=None, help='rotation penalty override')
    ap.add_argument('--target-weight', type=float, default=None)
    args = ap.parse_args()
    loop = LoopConfig(plant=args.plant, sample_s=args.sample_s)
    kw = {}
    if args.margin_m is not None:
        kw['obstacle_margin_m'] = args.margin_m
    if args.lambda_mm2 is not None:
        kw['rotation_penalty_mm2'] = args.lambda_mm2
    print(f'solver {args.solver}, model {args.model}, plant {args.plant}, period '
          f'{args.sample_s} s, overrides {kw or "none"}')
    for sc in args.scenarios.split(','):
        scen = resolve_scenario(sc)
        skw = dict(kw)
        if not scen.has_obstacle:
            skw.pop('obstacle_margin_m', None)
        if scen.has_obstacle and args.target_weight is not None:
            skw['target_weight'] = args.target_weight
        t0 = time.perf_counter()
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        rs = [run_closed_loop(sc, args.solver, seed=s, loop=loop, t_max_s=args.t_max_s,
                              model=args.model, **skw) for s in seeds]
        wall = time.perf_counter() - t0
        st = summarise([r.summary() for r in rs])
        line = (f'scenario {sc} ({args.plant} plant, {args.seeds} seeds): error mean '
                f'{st["e_mean_mm"]:.2f} max {st["e_max_mm"]:.2f} sd {st["e_std_mm"]:.2f} mm; '
                f'rotations max {st["rotations_max"]} mean {st["rotations_mean"]:.1f}; late '
                f'flips {st["late_flips"]}')
        sol = np.concatenate([np.asarray(r.solve_s) for r in rs]) * 1e3
        if sol.size:  # no decisions without a controller
            line += f'; decision median {np.median(sol):.0f} max {sol.max():.0f} ms'
        if scen.has_obstacle:
            cl = np.array([r.clearance_m for r in rs]) * 1e3
            worst = int(np.argmin(cl)) + args.first_seed
            line += (f'; clearance min {cl.min():.2f} (seed {worst}) mean {cl.mean():.2f} mm '
                     f'(tip path to boundary)')
        print(line + f'; wall {wall:.0f} s', flush=True)

if __name__ == '__main__':
    main()
