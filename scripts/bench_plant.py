#!/usr/bin/env python3
"""
FE plant benchmark: one 140 mm open-loop insertion (the oracle's ideal robot), timed per seed.

``--old FILE`` also loads another version of ``needle_sim/plant.py`` (e.g. ``git show
REV:ros2_ws/src/needle_sim/needle_sim/plant.py > FILE``) and runs the same insertions on it,
alternately in this process (so both see the same load), and prints the speed-up and the
largest difference of any tip on any step (0: bit-identical).
"""

import argparse
import importlib.util
import time
from types import ModuleType
from typing import Optional

import numpy as np

import needle_evaluation.oracle as oracle
import needle_sim.plant as plant

CASES = ((0, (0.043, 0.068, 0.071)), (1, (0.041, 0.068, 0.070)), (2, ()),
         (3, (0.006, 0.042)))


def insertion(module: ModuleType, seed: int, flips: tuple) -> tuple[float, np.ndarray]:
    """Wall time [s] and the tip path (depths, y) of one insertion on ``module``'s Plant."""
    oracle.Plant = module.Plant  # PlantRunner builds the module's Plant
    try:
        runner = oracle.PlantRunner(module.PlantConfig(), seed, 2e-3, 0.15, 5e-3, 0.14,
                                    snapshot_every_m=1.0)
        t0 = time.perf_counter()
        d, y = runner.run(flips)
        return time.perf_counter() - t0, np.stack([d, y])
    finally:
        oracle.Plant = plant.Plant


def load(path: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location('plant_other', path)
    if spec is None or spec.loader is None:
        raise SystemExit(f'bench_plant: cannot load {path}')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: Optional[list] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--old', default=None, metavar='FILE',
                    help='another needle_sim/plant.py to compare with')
    args = ap.parse_args(argv)
    other = load(args.old) if args.old else None
    new_s, old_s, diff = [], [], 0.0
    for seed, flips in CASES:
        t_new, p_new = insertion(plant, seed, flips)
        new_s.append(t_new)
        line = f'seed {seed} flips {[round(f * 1e3) for f in flips]} mm: {t_new:.2f} s'
        if other is not None:
            t_old, p_old = insertion(other, seed, flips)
            old_s.append(t_old)
            diff = max(diff, float(np.max(np.abs(p_new - p_old))))
            line += f' (other {t_old:.2f} s, identical {np.array_equal(p_new, p_old)})'
        print(line, flush=True)
    print(f'140 mm insertion (1350 steps of 0.05 s): mean {np.mean(new_s):.2f} s', end='')
    if other is not None:
        print(f', other {np.mean(old_s):.2f} s, speed-up {np.mean(old_s) / np.mean(new_s):.2f}x,'
              f' max |diff| {diff:g} m')
    else:
        print()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
