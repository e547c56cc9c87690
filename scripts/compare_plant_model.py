#!/usr/bin/env python3
"""
Compare the sim's plant (FE beam, layers, seeded deviations) with the controller's model.

For the schedules none, [0.04], [0.08], [0.04, 0.08] (flip depths, m) at 5 mm/s to 135 mm,
prints the tip trajectories of ``needle_model.mechanics.MechanicsModel`` (Table 1) and of the
plant, their difference, and the plant's run time.  The plant is run at nominal parameters
(no deviation, no inhomogeneity, default gelatin-over-tissue layers), once as the model's
twin ('plant nom', no effect beyond the model) and once with the effects of the independent
plant ('plant ind', stiffening, torsion, the seed-0 inclusions), and with the seeded +-25 %
deviations of ``--seeds`` (effects on; ``--twin``: off).  Without needle_model's mechanics the
plant at nominal parameters is compared with its perturbed runs.

    python scripts/compare_plant_model.py [--seeds 0 1 2] [--every-mm 15] [--twin]
"""

import argparse
import time

import numpy as np

from needle_sim.plant import EFFECTS, Plant, PlantConfig, simulate_insertion

NOMINAL_TWIN, NOMINAL_INDEPENDENT = -1, -2

SCHEDULES = {'none': (), '[0.04]': (0.04,), '[0.08]': (0.08,), '[0.04, 0.08]': (0.04, 0.08)}
DEPTH_END = 0.135
SPEED = 0.005


def _plant_traj(seed: int, rotations: tuple, effects: tuple = EFFECTS
                ) -> tuple[np.ndarray, float]:
    if seed == NOMINAL_TWIN:
        cfg, seed = PlantConfig.twin(deviation=0.0, inhomogeneity=0.0), 0
    elif seed == NOMINAL_INDEPENDENT:
        cfg, seed = PlantConfig(deviation=0.0, inhomogeneity=0.0), 0
    else:
        cfg = PlantConfig(effects=effects)
    t0 = time.perf_counter()
    traj = simulate_insertion(Plant(cfg, seed=seed), DEPTH_END, SPEED, rotations, dt=0.01)
    return traj, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--seeds', type=int, nargs='*', default=[0, 1, 2])
    ap.add_argument('--every-mm', type=float, default=15.0)
    ap.add_argument('--twin', action='store_true',
                    help="the seeded plants without the effects beyond the model's physics")
    args = ap.parse_args()
    effects = () if args.twin else EFFECTS
    try:
        from needle_model.mechanics import MechanicsModel
        model = MechanicsModel()
    except ImportError:
        model = None
        print('needle_model.mechanics not available: reference = plant at nominal parameters')
    grid = np.arange(0.0, DEPTH_END + 1e-9, args.every_mm * 1e-3)
    grid[0] = 0.005
    header = 'depth mm ' + ''.join(f'{d * 1e3:7.0f}' for d in grid)
    summary = []
    for name, rot in SCHEDULES.items():
        if model is not None:
            pred = model.predict(None, depth_end_m=DEPTH_END, speed_mps=SPEED, rotations_m=rot)
            ref = np.interp(grid, np.asarray(pred.depth_m), np.asarray(pred.tip_m))
            ref_name = 'model'
        else:
            nom, _ = _plant_traj(NOMINAL_TWIN, rot)
            ref = np.interp(grid, nom[:, 0], nom[:, 1])
            ref_name = 'nominal'
        print(f'\nschedule {name} at {SPEED * 1e3:.0f} mm/s to {DEPTH_END * 1e3:.0f} mm '
              f'(tip y in mm)')
        print(header)
        print(f'{ref_name:9s}' + ''.join(f'{v * 1e3:7.2f}' for v in ref))
        seeds = ([NOMINAL_TWIN] if model is not None else []) + [NOMINAL_INDEPENDENT] + list(
            args.seeds)
        for seed in seeds:
            traj, wall = _plant_traj(seed, rot, effects)
            y = np.interp(grid, traj[:, 0], traj[:, 1])
            label = {NOMINAL_TWIN: 'plant nom', NOMINAL_INDEPENDENT: 'plant ind'}.get(
                seed, f'plant s{seed}')
            print(f'{label:9s}' + ''.join(f'{v * 1e3:7.2f}' for v in y))
            fine = np.linspace(0.005, DEPTH_END, 200)
            if model is not None:
                r = np.interp(fine, np.asarray(pred.depth_m), np.asarray(pred.tip_m))
            else:
                r = np.interp(fine, nom[:, 0], nom[:, 1])
            diff = np.interp(fine, traj[:, 0], traj[:, 1]) - r
            print(f'{"  diff":9s}' + ''.join(f'{v * 1e3:7.2f}' for v in y - ref)
                  + f'   rms {np.sqrt(np.mean(diff ** 2)) * 1e3:.2f} max '
                  f'{np.max(np.abs(diff)) * 1e3:.2f} mm; plant {wall:.2f} s for '
                  f'{DEPTH_END / SPEED:.0f} s simulated')
            summary.append((name, label, np.sqrt(np.mean(diff ** 2)), np.max(np.abs(diff))))
    print('\nsummary: plant - reference tip difference (mm)')
    for name, label, rms, mx in summary:
        print(f'  {name:14s} {label:10s} rms {rms * 1e3:6.2f}  max {mx * 1e3:6.2f}')
    t0 = time.perf_counter()
    simulate_insertion(Plant(PlantConfig(), seed=0), 0.14, 0.002, (0.04, 0.08), dt=0.01)
    wall = time.perf_counter() - t0
    print(f'\nplant: 140 mm at 2 mm/s (70 s simulated, dt 10 ms) in {wall:.2f} s wall '
          f'= {70.0 / wall:.0f}x real time')


if __name__ == '__main__':
    main()
