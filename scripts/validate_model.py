#!/usr/bin/env python3
"""
The paper's model-validation set-up (Sec. 7.1).

Insert to 135 mm at 5 mm/s with no rotation, one
rotation at 40 mm, one at 80 mm, and rotations at 40 and 80 mm.  Prints the final tip deflections
of the paper's 4-mode Galerkin model (the default), of a converged 16-mode one and of the
independent finite-element solution of the same PDE, and writes a plot.  ``--damping`` and
``--start`` select the model's physics options (defaults: the tissue's material rate and the
5 mm pre-insertion; ``needle_frame`` / ``ramp`` are the paper-literal damping and the start at
zero depth with the bevel ramp).  ``--sensitivity`` also prints the dependence of the
no-rotation final deflection on the insertion speed, the ramp length and the depth step, for
both damping options.

Usage: python scripts/validate_model.py [--out out/model_validation.png] [--no-fe]
           [--damping material|needle_frame] [--start preinserted|ramp|zero] [--sensitivity]
"""

import argparse
import math
import os
import sys
from typing import Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from needle_model.__main__ import START_OPTIONS  # noqa: E402
from needle_model.mechanics import DAMPING, MechanicsModel, ModelOptions  # noqa: E402
from needle_model.params import NeedleParams  # noqa: E402
from needle_model.reference import fe_reference  # noqa: E402

SCHEDULES = (('no rotation', []), ('rotation at 40 mm', [0.04]),
             ('rotation at 80 mm', [0.08]), ('rotations at 40 and 80 mm', [0.04, 0.08]))


def _final_mm(depth: float, speed: float, params: Optional[NeedleParams] = None,
              **options: object) -> float:
    model = MechanicsModel(params, ModelOptions(**options))
    return model.predict(None, depth, speed, []).final_tip_m * 1e3


def sensitivity(depth: float) -> None:
    """Print the no-rotation final deflection's dependence on speed, ramp length and step."""
    nominal = NeedleParams()
    lb = nominal.bevel_length_m
    print(f'\nSensitivity of the no-rotation final deflection at {depth * 1e3:.0f} mm [mm]')
    print('speed 2 / 5 mm/s (difference), 5 mm pre-insertion:')
    for damping in DAMPING:
        for n in (4, 16):
            a, b = (_final_mm(depth, v, n_modes=n, damping=damping) for v in (0.002, 0.005))
            print(f'  {damping:12s} {n:2d} modes: {a:7.3f} / {b:7.3f}  ({a - b:+.3f})')
    print('start at zero depth with the bevel ramp, 5 mm/s, 4 modes, ramp length (the bevel '
          'length, varied through the bevel angle): final; beside it the 5 mm pre-insertion:')
    for damping in DAMPING:
        row = []
        for scale in (0.5, 1.0, 2.0):
            bevel = nominal.replace(bevel_deg=math.degrees(math.atan(
                nominal.diameter_m / (scale * lb))))
            final = _final_mm(depth, 0.005, bevel, damping=damping, start='zero')
            row.append(f'{scale * lb * 1e3:.2f} mm: {final:7.3f}')
        pre = _final_mm(depth, 0.005, damping=damping)
        print(f'  {damping:12s} ' + ', '.join(row) + f'; pre-inserted: {pre:7.3f}')
    print('depth step 0.5 / 0.25 / 0.1 mm, 5 mm/s, 4 modes (--start):')
    for damping in DAMPING:
        for start, opts in START_OPTIONS.items():
            vals = [_final_mm(depth, 0.005, step_m=h, damping=damping, **opts)
                    for h in (5e-4, 2.5e-4, 1e-4)]
            print(f'  {damping:12s} {start:11s}: ' + ' / '.join(f'{v:7.3f}' for v in vals)
                  + f'  (spread {max(vals) - min(vals):.3f})')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default=os.path.join(ROOT, 'out', 'model_validation.png'))
    ap.add_argument('--no-fe', action='store_true', help='skip the finite-element reference')
    ap.add_argument('--depth', type=float, default=0.135)
    ap.add_argument('--speed', type=float, default=0.005)
    ap.add_argument('--damping', choices=DAMPING, default='material')
    ap.add_argument('--start', choices=tuple(START_OPTIONS), default='preinserted')
    ap.add_argument('--sensitivity', action='store_true',
                    help='also print the speed, ramp-length and step dependence')
    args = ap.parse_args()
    physics = dict(damping=args.damping, **START_OPTIONS[args.start])
    m4 = MechanicsModel(options=ModelOptions(n_modes=4, **physics))
    m16 = MechanicsModel(options=ModelOptions(n_modes=16, **physics))
    rows = []
    print(f'Model validation: insertion to {args.depth * 1e3:.0f} mm at '
          f'{args.speed * 1e3:.0f} mm/s, Table 1 parameters, damping {args.damping}, '
          f'start {args.start}')
    print(f'{"schedule":28s} {"4 modes [mm]":>13s} {"16 modes [mm]":>14s} {"FE [mm]":>9s}')
    for label, rot in SCHEDULES:
        p4 = m4.predict(None, args.depth, args.speed, rot)
        p16 = m16.predict(None, args.depth, args.speed, rot)
        fe = None
        if not args.no_fe:
            fe = fe_reference(None, args.depth, args.speed, rot, n_elements=40, step_m=5e-4,
                              **physics)
        rows.append((label, rot, p4, p16, fe))
        fe_txt = f'{fe[1][-1] * 1e3:9.3f}' if fe is not None else '        -'
        print(f'{label:28s} {p4.final_tip_m * 1e3:13.3f} {p16.final_tip_m * 1e3:14.3f} {fe_txt}')
    print('(final tip deflection; + = the direction the needle bends before any rotation)')
    if args.sensitivity:
        sensitivity(args.depth)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for (label, _rot, p4, p16, fe), c in zip(rows, ('C0', 'C1', 'C2', 'C3')):
        ax.plot(p4.depth_m * 1e3, p4.tip_m * 1e3, color=c, label=f'{label} (4 modes)')
        ax.plot(p16.depth_m * 1e3, p16.tip_m * 1e3, color=c, ls='--', lw=0.9)
        if fe is not None:
            ax.plot(fe[0][::10] * 1e3, fe[1][::10] * 1e3, color=c, ls='none', marker='.',
                    ms=2)
    ax.set_xlabel('insertion depth [mm]')
    ax.set_ylabel('tip deflection [mm]')
    ax.set_title('Galerkin model: 4 modes (solid), 16 modes (dashed), FE (dots)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f'plot: {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
