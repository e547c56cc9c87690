#!/usr/bin/env python3
"""
needle_calibrate: fit the mechanics model to recorded insertions (bags) and write a params file.

    needle_calibrate BAG [BAG ...] [--truth] [--fit ks_n_m2 q_n cs_ns_m2 p_n preinsert_m]
        [--out calib.yaml] [--plot fit.png] [--loss soft_l1] [--f-scale-mm 0.2] [--no-loo]
        [--modes 8]

From each bag: ``robot/joint_states`` (insertion depth and rotation: the executed flip depths,
the insertion speed) and ``tracking/tip`` (``--truth``: ``sim/tip_truth``).  A bag without one
of them, or too short to determine Ks, gets a one-line refusal and is left out.  The fit
(``needle_model.calibration.fit``) prints the estimates with standard errors, their
correlations, which quantities the data determine, the residual rms per bag and (with more than
one bag) the leave-one-bag-out prediction error of the calibrated against the nominal model;
``--out`` writes the ROS 2 params file the predictor and nmpc load with ``--params-file`` (and
``evaluate.py --model-params``), ``--plot`` a figure of the fit against the data.
Exit status: 0 fitted, 2 nothing to fit on (every bag refused) or the fit refused.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import sys
import time
from typing import Optional, Sequence

import numpy as np

from needle_model.calibration import (
    CALIBRATION_MODES,
    CALIBRATION_REINIT,
    CalibrationError,
    CalibrationResult,
    fit,
    FIT_NAMES,
    Insertion,
    insertion_from_samples,
    leave_one_out,
    predict_insertions,
    prediction_tube,
    write_params_file,
)
from needle_model.mechanics import ModelOptions, REINITS
from needle_tools.bag import BagError, BagReader, resolve_msg_class

TIP_TOPIC, TRUTH_TOPIC, JOINT_TOPIC = '/tracking/tip', '/sim/tip_truth', '/robot/joint_states'


def read_bag(path: Path, truth: bool = False) -> Insertion:
    """The insertion of a bag (CalibrationError naming what is missing; BagError: no bag)."""
    from rclpy.serialization import deserialize_message

    tip_topic = TRUTH_TOPIC if truth else TIP_TOPIC
    reader = BagReader(path)
    joints: list[tuple[float, float, float]] = []
    tips: list[tuple[float, float]] = []
    classes: dict[str, object] = {}
    for m in reader.messages([JOINT_TOPIC, tip_topic]):
        cls = classes.get(m.msgtype) or resolve_msg_class(m.msgtype)
        if cls is None:
            continue
        classes[m.msgtype] = cls
        msg = deserialize_message(m.data, cls)
        if m.topic == JOINT_TOPIC:
            pos = dict(zip(msg.name, msg.position))
            if 'insertion' in pos and 'rotation' in pos:
                t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                joints.append((t, float(pos['insertion']), float(pos['rotation'])))
        else:
            tips.append((float(msg.point.x), float(msg.point.y)))
    j = np.array(joints, dtype=float).reshape(-1, 3)
    tp = np.array(tips, dtype=float).reshape(-1, 2)
    return insertion_from_samples(str(path), j[:, 0], j[:, 1], j[:, 2], tp[:, 0], tp[:, 1],
                                  tip_topic.lstrip('/'))


def plot_fit(insertions: Sequence[Insertion], result: CalibrationResult, path: Path) -> None:
    """Tip samples, the nominal and the calibrated model per insertion, and the residuals."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fitted = predict_insertions(insertions, result.params(), result.options())
    nominal = predict_insertions(insertions, result.params().replace(
        **{k: result.prior[k] for k in FIT_NAMES if k != 'preinsert_m'}),
        result.options().__class__(preinsert_m=result.prior['preinsert_m']))
    fig, (ax, ax_r) = plt.subplots(2, 1, figsize=(8, 7), sharex=True,
                                   gridspec_kw={'height_ratios': [3, 1]})
    colours = plt.rcParams['axes.prop_cycle'].by_key()['color']
    for k, (ins, yf, yn) in enumerate(zip(insertions, fitted, nominal)):
        c = colours[k % len(colours)]
        x = ins.depth_m * 1e3
        flips = ', '.join(f'{f * 1e3:.0f}' for f in ins.flips_m) or 'none'
        ax.plot(x, ins.tip_m * 1e3, '.', ms=2, color=c, alpha=0.5)
        ax.plot(x, yf * 1e3, '-', color=c, lw=1.5, label=f'{k}: flips {flips} mm')
        ax.plot(x, yn * 1e3, ':', color=c, lw=1.0)
        ax_r.plot(x, (ins.tip_m - yf) * 1e3, '.', ms=2, color=c)
    ax.set_ylabel('tip y [mm]')
    ax.set_title('calibration: data (dots), calibrated model (solid), nominal (dotted)')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax_r.axhline(0.0, color='k', lw=0.5)
    ax_r.set_ylabel('data - fit [mm]')
    ax_r.set_xlabel('depth [mm]')
    ax_r.grid(alpha=0.3)
    lim = max(0.5, float(np.nanpercentile(np.abs(np.concatenate(
        [ins.tip_m - yf for ins, yf in zip(insertions, fitted)])) * 1e3, 99)) * 1.5)
    ax_r.set_ylim(-lim, lim)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('bags', nargs='+', type=Path, help='recorded insertions (bag directories)')
    ap.add_argument('--truth', action='store_true',
                    help="fit the simulator's true tip (sim/tip_truth) instead of tracking/tip")
    ap.add_argument('--fit', nargs='+', default=list(FIT_NAMES), choices=list(FIT_NAMES),
                    help='quantities to fit (Ks and Q always; the others where determined)')
    ap.add_argument('--no-auto', action='store_true',
                    help='fit every --fit quantity even where the data do not determine it')
    ap.add_argument('--loss', default='soft_l1',
                    choices=('linear', 'soft_l1', 'huber', 'cauchy', 'arctan'))
    ap.add_argument('--f-scale-mm', type=float, default=0.2,
                    help='inlier scale of the robust loss [mm]')
    ap.add_argument('--out', type=Path, default=None, help='write the ROS 2 params file here')
    ap.add_argument('--plot', type=Path, default=None, help='write a figure of the fit here')
    ap.add_argument('--no-loo', action='store_true', help='skip the leave-one-bag-out check')
    ap.add_argument('--modes', type=int, default=CALIBRATION_MODES,
                    help='Galerkin modes of the calibrated model (written to the params file as '
                    'model_n_modes; docs/needle_model.md: the 4 of the paper cannot fit this '
                    'plant without a distorted damping)')
    ap.add_argument('--reinit', default=CALIBRATION_REINIT, choices=REINITS,
                    help='how the calibrated model is re-initialised from image feedback '
                    '(written to the params file as model_reinit; docs/needle_model.md, '
                    '"The observer")')
    args = ap.parse_args(argv)
    if not 1 <= args.modes <= 24:
        ap.error('--modes must be in [1, 24]')
    if not (math.isfinite(args.f_scale_mm) and args.f_scale_mm > 0):
        ap.error('--f-scale-mm must be > 0')
    data: list[Insertion] = []
    for bag in args.bags:
        try:
            data.append(read_bag(bag, args.truth))
        except CalibrationError as exc:
            print(exc)
        except (BagError, OSError) as exc:
            print(f'{bag}: refused: not a readable bag ({exc})')
    if not data:
        print('needle_calibrate: no usable insertion: nothing to fit', file=sys.stderr)
        return 2
    for ins in data:
        print(f'{ins.name}: {ins.depth_m.size} tips over {ins.depth_m[0] * 1e3:.1f}-'
              f'{ins.depth_end_m * 1e3:.1f} mm ({ins.dropped} dropped), flips '
              f'{[round(f * 1e3, 1) for f in ins.flips_m]} mm, {ins.speed_mps * 1e3:.2f} mm/s')
    kw = dict(names=args.fit, loss=args.loss, f_scale_m=args.f_scale_mm * 1e-3,
              auto=not args.no_auto, options=ModelOptions(n_modes=args.modes),
              reinit=args.reinit)
    try:
        result = fit(data, **kw)
    except CalibrationError as exc:
        print(f'needle_calibrate: {exc}', file=sys.stderr)
        return 2
    print(result.report())
    if any(ins.flips_m for ins in data):
        print('(with rotations: each flip starts a new transient, which separates Ks from Q)')
    else:
        print('(straight insertions only: Ks and Q are nearly collinear, add insertions with '
              'rotations; docs/needle_model.md)')
    if len(data) > 1 and not args.no_loo:
        t0 = time.perf_counter()
        print('leave-one-bag-out: fit on the others, predict the one left out (rms, mm)')
        for row in leave_one_out(data, **kw):
            extra = f'  ({row["error"]})' if 'error' in row else ''
            print(f'  {row["name"]}: nominal {row["rms_nominal_m"] * 1e3:.3f}  calibrated '
                  f'{row["rms_calibrated_m"] * 1e3:.3f}{extra}')
        print(f'  ({time.perf_counter() - t0:.1f} s)')
    t0 = time.perf_counter()
    tube = prediction_tube(data, result.params(), result.options())
    print(f'clearance tube for the calibrated model (its predictions along these insertions, '
          f'q{100 * tube.quantile:g} at every lookahead, k = {tube.k:g}): clearance_sigma0_m '
          f'{tube.sigma0_m:.3g}, clearance_sigma_per_m {tube.sigma_per_m:.3g} '
          f'({time.perf_counter() - t0:.1f} s)')
    if args.out is not None:
        write_params_file(result, str(args.out), tube=tube)
        print(f'wrote {args.out} (load with --params-file / evaluate.py --model-params)')
    if args.plot is not None:
        plot_fit(data, result, args.plot)
        print(f'wrote {args.plot}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
