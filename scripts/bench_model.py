#!/usr/bin/env python3
"""
Benchmark of the needle model.

One full 140 mm prediction and a batch of 1000 candidate rotation
schedules, next to the straightforward reference integration of the same model measured in the
same run, with the largest difference between them.

Usage: python scripts/bench_model.py [--repeat 20] [--batch 1000] [--seed 0]
"""

import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

from needle_model.mechanics import MechanicsModel  # noqa: E402
from needle_model.reference import galerkin_reference  # noqa: E402


def timed(fn, repeat: int) -> tuple[float, object]:
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--repeat', type=int, default=20)
    ap.add_argument('--batch', type=int, default=1000)
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()
    depth, speed = 0.14, 0.002
    rng = np.random.default_rng(args.seed)
    schedules = [sorted(rng.uniform(0.005, depth, rng.integers(0, 4))) for _ in range(args.batch)]
    rot = [0.04, 0.08]

    t_ref, (d_ref, y_ref) = timed(lambda: galerkin_reference(None, None, depth, speed, rot),
                                  max(1, args.repeat // 10))

    t_build, model = timed(MechanicsModel, 3)  # once per parameter set
    counter = iter(range(10 ** 6))

    def cold() -> object:
        model.step_maps.clear()  # nothing cached: step maps assembled anew
        return model.predict(None, depth, speed, rot)
    t_cold, pred = timed(cold, args.repeat)
    t_warm, pred_w = timed(lambda: model.predict(None, depth, speed, rot), args.repeat)
    t_new_state, _ = timed(lambda: model.predict(
        model.initial_state(0.03 + 1e-6 * next(counter), 1e-3), depth, speed, rot), args.repeat)
    diff = float(np.abs(pred.tip_m - y_ref).max())

    n_ref_batch = 20
    t_ref_b, _ = timed(lambda: [galerkin_reference(None, None, depth, speed, s)
                                for s in schedules[:n_ref_batch]], 1)
    t_ref_batch = t_ref_b / n_ref_batch * args.batch
    fresh = MechanicsModel()
    def batch_cold() -> object:
        fresh.step_maps.clear()
        return fresh.predict_batch(None, depth, speed, schedules)
    t_batch_cold, (_, tips) = timed(batch_cold, 3)
    fresh.predict_batch(None, depth, speed, schedules)
    t_batch, (_, tips) = timed(lambda: fresh.predict_batch(None, depth, speed, schedules), 5)
    check = [0, 1, 2, args.batch - 1]
    bdiff = max(float(np.abs(tips[i] - galerkin_reference(None, None, depth, speed,
                                                          schedules[i])[1]).max())
                for i in check)

    # transfer (the MPC's impulse responses) from a new state: cached table vs forward loop
    def transfer_parts() -> tuple:
        st = model.initial_state(0.005 + 1e-6 * next(counter), 2e-4)
        depths = model.grid(st.depth_m, depth)
        Phi, Gam = model.transitions(depths, speed)
        return depths, Phi, Gam, model.pack(st)
    model.transfer(None, depth, speed)  # the table of the speed
    parts = [transfer_parts() for _ in range(args.repeat)]
    it_loop, it_tab = iter(parts), iter(parts)
    t_loop, (free_l, T_l) = timed(lambda: model._transfer_loop(
        *next(it_loop)[1:], model._out_row()), args.repeat)
    t_tab, (free_t, T_t) = timed(lambda: model._transfer_on_grid(
        *next(it_tab), speed, model._out_row()), args.repeat)
    tdiff = float(np.abs(T_t - T_l).max() / np.abs(T_l).max())

    steps = pred.depth_m.size - 1
    print(f'needle model benchmark: 140 mm at 2 mm/s, 4 modes, {steps} depth steps')
    print(f'  reference (straightforward) one prediction : {t_ref * 1e3:9.2f} ms')
    print(f'  model construction (once per parameters)   : {t_build * 1e3:9.2f} ms')
    print(f'  fast, one prediction, nothing cached       : {t_cold * 1e3:9.2f} ms'
          f'   ({t_ref / t_cold:5.0f}x faster)')
    print(f'  fast, one prediction, same grid (cached)   : {t_warm * 1e3:9.2f} ms'
          f'   ({t_ref / t_warm:5.0f}x faster)')
    print(f'  fast, one prediction, new re-init at 30 mm : {t_new_state * 1e3:9.2f} ms'
          '   (a new measured state each time; maps of the shared grid cached)')
    print(f'  max |fast - reference| tip difference      : {diff * 1e3:.2e} mm')
    print(f'  reference, {args.batch} candidates (extrapolated from {n_ref_batch}) : '
          f'{t_ref_batch:8.2f} s')
    print(f'  fast batch of {args.batch}, nothing cached  : {t_batch_cold * 1e3:9.2f} ms'
          f'   ({t_ref_batch / t_batch_cold:5.0f}x faster)')
    print(f'  fast batch of {args.batch}, cached grid       : {t_batch * 1e3:9.2f} ms'
          f'   ({t_ref_batch / t_batch:5.0f}x faster)')
    print(f'  max |batch - reference| on {len(check)} checked rows : {bdiff * 1e3:.2e} mm')
    print(f'  transfer from a new state at 5 mm, forward loop  : {t_loop * 1e3:9.2f} ms')
    print(f'  transfer from a new state, cached grid table    : {t_tab * 1e3:9.2f} ms'
          f'   ({t_loop / t_tab:5.1f}x faster; max relative difference {tdiff:.1e})')
    print('  paper: ~20 predictions in a 10 s budget (~500 ms each)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
