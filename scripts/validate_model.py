#!/usr/bin/env python3
"""
The paper's model-validation set-up (Sec. 7.1).

Insert to 135 mm at 5 mm/s with no rotation, one
rotation at 40 mm, one at 80 mm, and rotations at 40 and 80 mm.  Prints the final tip deflections
of the paper's 4-mode Galerkin model (the default), of a converged 16-mode one and of the
independent finite-element solution of the same PDE, and writes a plot.

Usage: python scripts/validate_model.py [--out out/model_validation.png] [--no-fe]
"""

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from needle_model.mechanics import MechanicsModel, ModelOptions  # noqa: E402
from needle_model.reference import fe_reference  # noqa: E402

SCHEDULES = (('no rotation', []), ('rotation at 40 mm', [0.04]),
             ('rotation at 80 mm', [0.08]), ('rotations at 40 and 80 mm', [0.04, 0.08]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default=os.path.join(ROOT, 'out', 'model_validation.png'))
    ap.add_argument('--no-fe', action='store_true', help='skip the finite-element reference')
    ap.add_argument('--depth', type=float, default=0.135)
    ap.add_argument('--speed', type=float, default=0.005)
    args = ap.parse_args()
    m4 = MechanicsModel(options=ModelOptions(n_modes=4))
    m16 = MechanicsModel(options=ModelOptions(n_modes=16))
    rows = []
    print(f'Model validation: insertion to {args.depth * 1e3:.0f} mm at '
          f'{args.speed * 1e3:.0f} mm/s, Table 1 parameters')
    print(f'{"schedule":28s} {"4 modes [mm]":>13s} {"16 modes [mm]":>14s} {"FE [mm]":>9s}')
    for label, rot in SCHEDULES:
        p4 = m4.predict(None, args.depth, args.speed, rot)
        p16 = m16.predict(None, args.depth, args.speed, rot)
        fe = None
        if not args.no_fe:
            fe = fe_reference(None, args.depth, args.speed, rot, n_elements=40, step_m=5e-4)
        rows.append((label, rot, p4, p16, fe))
        fe_txt = f'{fe[1][-1] * 1e3:9.3f}' if fe is not None else '        -'
        print(f'{label:28s} {p4.final_tip_m * 1e3:13.3f} {p16.final_tip_m * 1e3:14.3f} {fe_txt}')
    print('(final tip deflection; + = the direction the needle bends before any rotation)')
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
