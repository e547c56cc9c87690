#!/usr/bin/env python3
"""
Calibrate the clearance tube of ``needle_mpc.clearance`` (how wrong is the prediction L ahead).

Runs seeded in-process insertions (``needle_evaluation.harness``, the obstacle scenario, nmpc)
and compares, at every decision, the tip path the controller predicted from the measured tip
(``RunResult.paths``: what the clearance check holds) with the true tip path the plant then
took.  Prints, per lookahead L from the measured tip, the count, mean, rms, the chosen quantile
and the maximum of |predicted - true|, and the tube parameters that cover that quantile at
every L with ``k`` standard deviations:

    k * sqrt(sigma0^2 + (sigma_per_m * L)^2) >= quantile(|error| at L)   for every L,

sigma0 from the lookaheads up to 3 mm, sigma_per_m the smallest growth that satisfies every L.
Calibrate on seeds you will not evaluate on (docs/evaluation.md names them).  Decisions measured
within the hand pre-insertion (``--min-depth-mm``, default 6) are left out: the ultrasound
chain's robot inserts from 0 mm and decides there, where the plant holds the needle straight
and the model does not (errors up to 1.2 mm, which set the near field's quantile before).

    python scripts/calibrate_clearance.py --seed 0 --runs 20 --sensing tip --period 1.0

It also prints the flip kink fit (``kink_gain_fit``): how much smaller the tissue's jump at a
flip is than the model's, from the predictions that cross an executed flip, as the fraction
``flip_kink_gain`` of the controller's ``ControllerConfig`` (``--flip-kink-gain`` steers the runs
with one; the fit then adds what is left).  It is a measurement of the model, not a default:
docs/needle_mpc.md, "The flip's kink".

``--closed-loop K ...`` calibrates the tube's k instead: the insertions are steered with the
chain's tube at each k and the least k whose runs all keep the clearance (plus a reserve) is
printed (``closed_loop``); the chain's tubes of ``needle_mpc.clearance.CHAIN_TUBES`` came from
both steps.

    python scripts/calibrate_clearance.py --seed 0 --runs 20 --sensing ultrasound --period 0.5 \
        --adaptation --closed-loop 1.0 1.5 2.0
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import json
import math
import sys
from typing import Optional

import numpy as np

LOOKAHEADS_MM = (1, 2, 3, 5, 7, 10, 15, 20, 30, 40, 60)


def errors_of(args: tuple) -> tuple[int, dict, float, Optional[float], float]:
    """Run (seed, harness kwargs, least measured depth [m]): seed, errors, clearance, stop, e."""
    from needle_evaluation.harness import HarnessConfig, run

    seed, cfg_kw, min_depth_m = args
    res = run('obstacle', 'nmpc', seed, HarnessConfig(**cfg_kw))
    return (seed, residuals(res, min_depth_m), res.clearance_m, res.stopped_at_m,
            res.final_error_m, kink_residuals(res, min_depth_m))


#: the flip kink fit: predictions that cross a flip at most this far ahead of the measured tip
#: are compared with the true path ``KINK_AFTER_M`` beyond the flip (the kink made, the slow
#: bend after it still small)
KINK_LEAD_M = 3e-3
KINK_AFTER_M = 3e-3


def kink_residuals(res, min_depth_m: float) -> list[tuple[float, float]]:
    """
    The predictions across a flip: (flip depth, error toward the flip's new bevel side) [m].

    For each decision whose prediction crosses an executed flip within ``KINK_LEAD_M``, the
    predicted minus the true tip ``KINK_AFTER_M`` after the flip (before the next one), signed
    toward the bevel's side after the flip: positive where the model's kink is larger than the
    plant's.
    """
    d_true, y_true = res.true_m[:, 1], res.true_m[:, 2]
    d_max = float(d_true.max())
    flips = sorted(res.flips_m)
    out = []
    for _t, d0, pd, pt in res.paths:
        if pd.size < 2 or d0 < min_depth_m:
            continue
        for j, f in enumerate(flips):
            d = f + KINK_AFTER_M
            if not d0 < f <= d0 + KINK_LEAD_M or d > pd[-1] or d > d_max \
                    or (j + 1 < len(flips) and flips[j + 1] <= d):
                continue
            side = (-1) ** (j + 1)  # the bevel sign after the flip, from +1 at the entry
            out.append((f, side * float(np.interp(d, pd, pt) - np.interp(d, d_true, y_true))))
    return out


def kink_gain_fit(results: list, cfg_kw: dict) -> Optional[tuple[float, float, int]]:
    """
    The flip kink gain that removes the mean kink residual, with its standard error and count.

    The residuals (``kink_residuals``) over the controller's nominal model's kink at each flip
    (``needle_mpc.problem.model_kink_m``), least squares, plus the gain the runs steered with
    (the correction is linear in it).  None without residuals.
    """
    from needle_mpc.controller import ControllerConfig, make_model, scenario
    from needle_mpc.problem import model_kink_m

    pairs = [p for r in results for p in r[5]]
    if not pairs:
        return None
    # the controller's model, kink length and the scenario's speed; one model call per flip
    # depth (the decisions before a flip share it)
    model = make_model('mechanics')
    length = ControllerConfig().flip_kink_length_m
    speed = scenario('II')[0].speed_mps
    kinks = {f: model_kink_m(model, f, speed, length) for f in {f for f, _ in pairs}}
    a = np.array([kinks[f] for f, _ in pairs])
    e = np.array([v for _, v in pairs])
    gain = float(a @ e / (a @ a))
    resid = e - gain * a
    se = float(np.sqrt(np.sum(resid ** 2) / max(len(e) - 1, 1) / (a @ a)))
    return gain + float(cfg_kw.get('flip_kink_gain', 0.0)), se, len(e)


def residuals(res, min_depth_m: float) -> dict[int, list[float]]:
    """Predicted - true tip [m] per lookahead [mm], decisions measured >= ``min_depth_m`` deep."""
    d_true, y_true = res.true_m[:, 1], res.true_m[:, 2]
    d_max = float(d_true.max())
    out: dict[int, list[float]] = {L: [] for L in LOOKAHEADS_MM}
    for _t, d0, pd, pt in res.paths:
        if pd.size < 2 or d0 < min_depth_m:
            continue
        for L in LOOKAHEADS_MM:
            d = d0 + L * 1e-3
            if d > pd[-1] or d > d_max:
                continue
            out[L].append(float(np.interp(d, pd, pt) - np.interp(d, d_true, y_true)))
    return out


def harness_kwargs(args: argparse.Namespace) -> dict:
    """The HarnessConfig keywords of the runs the tube is calibrated on."""
    cfg_kw: dict = {'sensing': args.sensing, 'period_s': args.period,
                    'adaptation': args.adaptation}
    if args.twin:
        cfg_kw['plant_effects'] = ()
    if args.reinit is not None:
        # the controllers' own model (its modes and step) with that re-initialisation: this
        # built a 4-mode model, the paper's, after the controllers had moved to 8 (session 5)
        from dataclasses import replace

        from needle_mpc.controller import controller_model_options
        cfg_kw['model_options'] = replace(controller_model_options(), reinit=args.reinit)
    # the chain's own tube (needle_mpc.clearance.chain_tube) with these values
    tube = {k: v for k, v in (('clearance_sigma0_m', args.sigma0),
                              ('clearance_sigma_per_m', args.sigma_per_m)) if v is not None}
    if tube:
        cfg_kw['clearance'] = tube
    if args.flip_kink_gain is not None:
        cfg_kw['flip_kink_gain'] = args.flip_kink_gain
    return cfg_kw


def closed_loop(args: argparse.Namespace, cfg_kw: dict) -> int:
    """
    The closed-loop k: steer the seeds with the tube at each k and keep the least that holds.

    For each ``k`` of ``--closed-loop`` the insertions run with ``clearance_k`` =
    ``clearance_plan_k`` = k (the chain's sigma); printed per k: the least and median true
    clearance, the runs stopped on the depth limit, the mean final error.  The chain's k is the
    least k whose runs all keep the required clearance plus ``CLOSED_LOOP_RESERVE_M`` and none
    stopped: the realized clearance, not the open-loop errors, is what the guarantee is about
    (the last decisions before the obstacle re-plan from near it, and the 1 mm flip grid
    rounds each plan's clearance up).
    """
    from needle_mpc.clearance import chain_tube, CLOSED_LOOP_RESERVE_M

    tube = chain_tube(args.sensing, args.period)
    need = tube.required_m + CLOSED_LOOP_RESERVE_M
    chosen = None
    print(f'{"k":>5} {"least":>7} {"median":>7} {"stopped":>7} {"e_mean":>7}   (true clearance '
          f'and final error, mm; {args.runs} runs from seed {args.seed}, {args.sensing})')
    with ProcessPoolExecutor(max(1, args.workers)) as ex:  # one pool for every k
        for k in sorted(args.closed_loop):
            kw = dict(cfg_kw)
            kw['clearance'] = dict(kw.get('clearance', {}), clearance_k=k, clearance_plan_k=k)
            jobs = [(s, kw, args.min_depth_mm * 1e-3)
                    for s in range(args.seed, args.seed + args.runs)]
            results = list(ex.map(errors_of, jobs))
            clear = np.array([r[2] for r in results])
            stopped = sum(r[3] is not None for r in results)
            errors = np.array([r[4] for r in results])
            holds = stopped == 0 and bool(np.all(clear >= need))
            print(f'{k:5.2f} {clear.min() * 1e3:7.3f} {np.median(clear) * 1e3:7.3f} '
                  f'{stopped:7d} {errors.mean() * 1e3:7.3f}   '
                  f'{"holds" if holds else "does not hold"}', flush=True)
            if holds and chosen is None:
                chosen = k
    if chosen is None:
        print(f'closed loop: no k of {sorted(args.closed_loop)} keeps {need * 1e3:.3f} mm in '
              'every run')
        return 1
    print(f'closed loop: clearance_k = clearance_plan_k = {chosen:g} (the least k whose runs '
          f'all keep {need * 1e3:.3f} mm and none stopped)')
    return 0


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seed', type=int, default=0, help='first seed')
    ap.add_argument('--runs', type=int, default=20)
    ap.add_argument('--sensing', choices=('tip', 'ultrasound'), default='tip')
    ap.add_argument('--period', type=float, default=1.0, help='nmpc period = t_max [s]')
    ap.add_argument('--k', type=float, default=2.0, help='standard deviations of the tube')
    ap.add_argument('--quantile', type=float, default=0.99,
                    help='fraction of |error| the tube must cover at every lookahead')
    ap.add_argument('--twin', action='store_true', help="the model's twin plant")
    ap.add_argument('--adaptation', action='store_true')
    ap.add_argument('--reinit', choices=('paper', 'equilibrium', 'observer'), default=None,
                    help="the controller model's re-initialisation (ModelOptions.reinit; "
                         "default: the harness's, the paper's rule)")
    ap.add_argument('--sigma0', type=float, default=None,
                    help='the tube the runs steer with: clearance sigma0 [m] (default: the '
                         "nmpc's)")
    ap.add_argument('--sigma-per-m', type=float, default=None,
                    help='the tube the runs steer with: sigma growth [m/m]')
    ap.add_argument('--flip-kink-gain', type=float, default=None,
                    help="the flip kink gain the runs steer with (default: the controller's, 0)")
    ap.add_argument('--min-depth-mm', type=float, default=6.0,
                    help='count the decisions measured at least this deep [mm] (default 6: '
                    'beyond the 5 mm hand pre-insertion, where the plant holds the needle '
                    'straight while the model already bends it)')
    ap.add_argument('--closed-loop', type=float, nargs='+', default=None, metavar='K',
                    help="instead of the open-loop fit: steer the seeds with the chain's tube "
                         'at each k (clearance_k = clearance_plan_k = K) and print the least '
                         'k whose runs all keep the required clearance plus the reserve')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--json', default=None, help='write the table and the fit here')
    return ap


def main(argv: Optional[list] = None) -> int:
    args = parser().parse_args(argv)
    if not 0.5 < args.quantile < 1.0 or args.k <= 0.0 or args.runs < 1 \
            or not math.isfinite(args.min_depth_mm) or args.min_depth_mm < 0.0:
        print('calibrate_clearance: --quantile in (0.5, 1), --k > 0, --runs >= 1, '
              '--min-depth-mm >= 0', file=sys.stderr)
        return 2
    cfg_kw = harness_kwargs(args)
    if args.closed_loop is not None:
        if not all(math.isfinite(k) and k > 0.0 for k in args.closed_loop):
            print('calibrate_clearance: --closed-loop takes k > 0', file=sys.stderr)
            return 2
        return closed_loop(args, cfg_kw)
    jobs = [(s, cfg_kw, args.min_depth_mm * 1e-3)
            for s in range(args.seed, args.seed + args.runs)]
    with ProcessPoolExecutor(max(1, args.workers)) as ex:
        results = list(ex.map(errors_of, jobs))
    rows = []
    print(f'{"L mm":>5} {"n":>6} {"mean":>7} {"rms":>6} {"q%g" % (100 * args.quantile):>6} '
          f'{"max":>6}   (|predicted - true| tip, mm)')
    for L in LOOKAHEADS_MM:
        e = np.concatenate([np.asarray(r[1][L]) for r in results]) * 1e3
        if e.size == 0:
            continue
        a = np.abs(e)
        row = {'L_mm': L, 'n': int(e.size), 'mean_mm': float(e.mean()),
               'rms_mm': float(np.sqrt(np.mean(e ** 2))),
               'q_mm': float(np.quantile(a, args.quantile)), 'max_mm': float(a.max())}
        rows.append(row)
        print(f'{L:5d} {row["n"]:6d} {row["mean_mm"]:+7.3f} {row["rms_mm"]:6.3f} '
              f'{row["q_mm"]:6.3f} {row["max_mm"]:6.3f}')
    if not rows:
        print('calibrate_clearance: no prediction reached any lookahead', file=sys.stderr)
        return 1
    # the near field (L <= 3 mm: measurement noise, the tip's lag behind the insertion, a
    # flip in progress) sets sigma0; the growth beyond it is fitted over every lookahead
    sigma0 = max(r['q_mm'] for r in rows if r['L_mm'] <= 3) / args.k * 1e-3
    growth = 0.0
    for row in rows:
        need = (row['q_mm'] * 1e-3 / args.k) ** 2 - sigma0 ** 2
        if need > 0.0:
            growth = max(growth, math.sqrt(need) / (row['L_mm'] * 1e-3))
    kink = kink_gain_fit(results, cfg_kw)
    if kink is not None:
        print(f'flip kink fit: flip_kink_gain {kink[0]:.3f} (standard error {kink[1]:.3f}, '
              f'{kink[2]} predictions across a flip; steered with '
              f'{cfg_kw.get("flip_kink_gain", 0.0):g})')
    clear = [r[2] * 1e3 for r in results if math.isfinite(r[2])]
    stopped = sum(r[3] is not None for r in results)
    print(f'fit (k = {args.k:g}, covers the q{100 * args.quantile:g} at every L): '
          f'clearance_sigma0_m {sigma0:.3g}  clearance_sigma_per_m {growth:.4g}')
    print(f'{len(results)} runs, seeds {args.seed}-{args.seed + args.runs - 1}, '
          f'{args.sensing} sensing; true clearance min {min(clear):.2f} mm, '
          f'{stopped} stopped on the depth limit')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'args': vars(args), 'rows': rows, 'sigma0_m': sigma0,
                       'sigma_per_m': growth, 'clearance_mm': clear, 'stopped': stopped,
                       'flip_kink_gain': None if kink is None else kink[0]}, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
