"""
Command-line interface of the needle model.

``python -m needle_model predict --depth 0.135 --speed 0.005 --rotations 0.04 0.08`` prints one
JSON object with the predicted tip trajectory.  Defaults: the tissue damping acts on the
tissue's material rate and a fresh insertion starts from the paper's 5 mm straight
pre-insertion, so the trajectory starts at 5 mm; ``--damping needle_frame`` and
``--start ramp`` select the paper-literal damping and a start at zero depth.
"""

import argparse
import json
import math
import sys
from typing import Optional, Sequence

import numpy as np

from .kinematic import KinematicModel
from .mechanics import DAMPING, MechanicsModel, ModelOptions
from .params import NeedleParams

SIGN_HELP = ('Sign convention: positive deflection is the direction the needle bends before any '
             'rotation (the bevel force direction at insertion start); each rotation is a '
             '180-degree flip of the bevel.  All values SI (m, m/s).')
START_HELP = ('where a fresh insertion (--d0 0) starts: preinserted (default) = the straight '
              "needle at rest after a hand pre-insertion of --preinsert (the paper's 5 mm; the "
              'trajectory starts there, --depth stays the total inserted depth); ramp = at zero '
              'depth with the cutting forces ramped in over the bevel length (3.5 mm); zero = '
              'at zero depth without the ramp (log-singular: depends on --step)')
DAMPING_HELP = ("tissue damping: material (default) = Kelvin-Voigt on the tissue's material "
                "rate Cs (w_t - V w'), no force on a needle sliding along its channel; "
                "needle_frame = the paper's printed Cs w_t (rate at a fixed needle point)")
START_OPTIONS = {'preinserted': {'start': 'preinserted'},
                 'ramp': {'start': 'zero', 'bevel_ramp': True},
                 'zero': {'start': 'zero', 'bevel_ramp': False}}


def read_cutting_path_csv(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Two columns: depth [m], deflection [m]; an optional header line; ',' or whitespace."""
    rows = []
    with open(path, encoding='utf-8') as fh:
        for lineno, line in enumerate(fh, 1):
            line = line.strip()
            if not line or line.startswith('#'):
                continue
            parts = [p for p in line.replace(',', ' ').split() if p]
            try:
                vals = [float(p) for p in parts[:2]]
            except ValueError:
                if not rows and lineno == 1:
                    continue  # header
                raise ValueError(f'{path}:{lineno}: not two numbers: {line!r}') from None
            if len(vals) != 2:
                raise ValueError(f'{path}:{lineno}: expected depth,deflection, got {line!r}')
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f'{path}:{lineno}: NaN or infinite value')
            rows.append(vals)
    if not rows:
        raise ValueError(f'{path}: no cutting-path samples')
    arr = np.asarray(rows)
    return arr[:, 0], arr[:, 1]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='python -m needle_model', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest='cmd', required=True)
    pr = sub.add_parser('predict', help='predict a tip trajectory', description=SIGN_HELP)
    pr.add_argument('--depth', type=float, required=True, help='final insertion depth [m]')
    pr.add_argument('--speed', type=float, default=0.005, help='insertion speed [m/s]')
    pr.add_argument('--rotations', type=float, nargs='*', default=[],
                    help='depths of 180-degree bevel rotations [m] (may be empty)')
    pr.add_argument('--params', help='YAML file of needle/tissue parameters (Table 1 defaults)')
    pr.add_argument('--w0', type=float, default=0.0,
                    help='measured tip deflection at --d0 [m] (re-initialisation)')
    pr.add_argument('--d0', type=float, default=0.0,
                    help='insertion depth of --w0 [m] (0: a fresh insertion, see --start)')
    pr.add_argument('--cutting-path', help='CSV of depth,deflection [m] over [0, d0]')
    pr.add_argument('--bevel-sign', type=int, choices=(1, -1), default=1,
                    help='bevel direction at d0 (+1: bending toward +y)')
    pr.add_argument('--model', choices=('mechanics', 'kinematic'), default='mechanics')
    pr.add_argument('--modes', type=int, default=4, help='number of Galerkin modes (paper: 4)')
    pr.add_argument('--step', type=float, default=5e-4, help='depth step of the integration [m]')
    pr.add_argument('--damping', choices=DAMPING, default='material', help=DAMPING_HELP)
    pr.add_argument('--start', choices=tuple(START_OPTIONS), default='preinserted',
                    help=START_HELP)
    pr.add_argument('--preinsert', type=float, default=5e-3,
                    help='depth of the straight pre-insertion of --start preinserted [m]')
    pr.add_argument('--curvature', type=float, default=None,
                    help='kinematic model curvature [1/m] (default: fitted to the mechanics '
                         'model at the given parameters)')
    pr.add_argument('--every', type=int, default=1, help='print every k-th sample')
    pr.add_argument('--plot', help='also write a PNG plot of the trajectory here')
    return ap


def predict(args: argparse.Namespace) -> dict:
    params = NeedleParams.from_yaml(args.params) if args.params else NeedleParams()
    cp = read_cutting_path_csv(args.cutting_path) if args.cutting_path else None
    if args.d0 < 0:
        raise ValueError(f'--d0 must be >= 0, got {args.d0}')
    if args.d0 == 0 and (args.w0 != 0 or cp is not None):
        raise ValueError('--w0 and --cutting-path need a positive --d0')
    if args.every < 1:
        raise ValueError('--every must be >= 1')
    if args.model == 'mechanics':
        model = MechanicsModel(params, ModelOptions(
            n_modes=args.modes, step_m=args.step, damping=args.damping,
            preinsert_m=args.preinsert, **START_OPTIONS[args.start]))
    else:
        model = KinematicModel(args.curvature, params, step_m=args.step)
    state = model.initial_state(args.d0, args.w0, cp, args.bevel_sign, args.speed)
    pred = model.predict(state, args.depth, args.speed, args.rotations)
    sel = slice(None, None, args.every)
    depth = pred.depth_m[sel]
    tip = pred.tip_m[sel]
    if depth[-1] != pred.depth_m[-1]:
        depth = np.append(depth, pred.depth_m[-1])
        tip = np.append(tip, pred.tip_m[-1])
    out = {
        'model': args.model,
        'depth_m': [round(float(v), 9) for v in depth],
        'tip_deflection_m': [float(v) for v in tip],
        'final_tip_deflection_m': float(pred.final_tip_m),
        'final_depth_m': float(pred.depth_m[-1]),
        'speed_mps': args.speed,
        'rotations_m': sorted(args.rotations),
        'd0_m': args.d0,
        'w0_m': args.w0,
        'params': params.to_dict(),
        'sign_convention': '+ = direction of bending before any rotation',
    }
    if args.model == 'mechanics':
        out['n_modes'] = args.modes
        out['step_m'] = args.step
        out['damping'] = args.damping
        out['start'] = args.start
        out['start_depth_m'] = float(pred.depth_m[0])
    else:
        out['curvature_per_m'] = model.curvature_per_m
    if args.plot:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(pred.depth_m * 1e3, pred.tip_m * 1e3, label=f'{args.model} model')
        for r in args.rotations:
            ax.axvline(r * 1e3, color='k', ls=':', lw=0.8)
        ax.set_xlabel('insertion depth [mm]')
        ax.set_ylabel('tip deflection [mm]')
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        out['plot'] = args.plot
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        out = predict(args)
    except (ValueError, TypeError, OSError) as exc:
        print(f'needle_model: error: {exc}', file=sys.stderr)
        return 2
    json.dump(out, sys.stdout)
    sys.stdout.write('\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
