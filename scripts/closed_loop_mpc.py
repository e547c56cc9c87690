#!/usr/bin/env python3
"""
In-process closed-loop NMPC runs: scenario I and II over seeds, on the perturbed model or FE plant.

Prints per-scenario final targeting error, rotations, obstacle clearance, late flips and solve
times (each figure measured in this run).
"""

import argparse

import numpy as np

from needle_mpc.closed_loop import LoopConfig, run_closed_loop
from needle_mpc.solvers import ExactSolver


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--plant', default='model', choices=['model', 'fe'])
    ap.add_argument('--seeds', type=int, default=10)
    ap.add_argument('--sample-s', type=float, default=1.0, help='control period [s]')
    ap.add_argument('--t-max-s', type=float, default=None, help='default: one period')
    args = ap.parse_args()
    loop = LoopConfig(plant=args.plant, sample_s=args.sample_s)
    for sc in ('I', 'II'):
        rs = [run_closed_loop(sc, ExactSolver(), seed=s, loop=loop, t_max_s=args.t_max_s)
              for s in range(args.seeds)]
        err = np.array([r.final_error_m for r in rs]) * 1e3
        rot = [len(r.flips_m) for r in rs]
        sol = np.concatenate([r.solve_s for r in rs]) * 1e3
        late = sum(r.late_flips for r in rs)
        line = (f'scenario {sc} ({args.plant} plant, {args.seeds} seeds): error mean '
                f'{err.mean():.2f} max {err.max():.2f} sd {err.std():.2f} mm; rotations '
                f'max {max(rot)} mean {np.mean(rot):.1f}; late flips {late}'
                f'; solve mean {sol.mean():.0f} max {sol.max():.0f} ms')
        if sc == 'II':
            cl = np.array([r.clearance_m for r in rs]) * 1e3
            line += f'; clearance min {cl.min():.2f} mean {cl.mean():.2f} mm (tip to boundary)'
        print(line)


if __name__ == '__main__':
    main()
