#!/usr/bin/env python3
"""
The calibration protocol in process: k insertions into one seed's tissue, fit, steer with the fit.

The protocol (``config/scenarios/calibration.yaml``, section ``launcher: calibration:``): k
insertions to ``depth_m`` with planned rotation schedules and no controller, into the same
tissue (the plant's seed fixes its Ks, Cs, Q, P factors, inhomogeneity and inclusions, so the
calibration insertions and a steered insertion of the same seed meet the same tissue).  Each
insertion runs through the harness (``HarnessConfig.planned_flips_m`` with controller 'none'),
on either sensing chain; the tracked tips and the executed flips (from the joint samples on the
ultrasound chain, as ``needle_calibrate`` reads them from a bag) go to
``needle_model.calibration.fit``.

``prediction_errors`` is the figure the evaluation reports: at every tracked sample of a run,
the open-loop prediction ``lookahead_m`` ahead (from the measured tip and cutting path, with
the flips the robot executed) of each model against the true tip there; the same points for
every model.

Bags for ``needle_calibrate``::

    needle_calibration_run --seed 900000 --out runs/calib [--sensing tip|ultrasound]
    needle_calibrate runs/calib/insertion_*/bag --out calib.yaml --plot fit.png
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
import math
from pathlib import Path
import sys
import time
from typing import Mapping, Optional, Sequence

import numpy as np
import yaml

from needle_bringup.scenarios import scenario_path
from needle_model.calibration import (
    CALIBRATION_MODES,
    CALIBRATION_REINIT,
    CalibrationError,
    CalibrationResult,
    fit,
    Insertion,
    insertion_from_samples,
    MODES_PARAM,
    PARAM_NAMES,
    prediction_tube,
    REINIT_PARAM,
)
from needle_model.mechanics import MechanicsModel, REINITS

from .harness import controller_model_params, HarnessConfig, run, RunResult, write_bag

PROTOCOL_SCENARIO = 'calibration'
LOOKAHEAD_M = 0.06
#: the models of ``pred_err_60mm_<model>_mm``: the nominal and the calibrated model with their
#: own re-initialisation, and each with the other rule (``<model>_paper``, ``<model>_observer``)
PRED_MODELS = ('nominal', 'calibrated', 'nominal_paper', 'nominal_observer', 'calibrated_paper',
               'calibrated_observer')


@dataclass(frozen=True)
class Protocol:
    """Calibration insertions: their rotation schedules [m], depth [m], the fitted names."""

    schedules: tuple[tuple[float, ...], ...]
    depth_m: float = 0.14
    fit: tuple[str, ...] = ('ks_n_m2', 'q_n', 'cs_ns_m2', 'p_n', 'preinsert_m')
    n_modes: int = CALIBRATION_MODES
    reinit: str = CALIBRATION_REINIT

    def take(self, n: int) -> tuple[tuple[float, ...], ...]:
        """The first ``n`` schedules (cycling when n exceeds them)."""
        return tuple(self.schedules[k % len(self.schedules)] for k in range(n))


def load_protocol(name_or_path: str = PROTOCOL_SCENARIO) -> Protocol:
    """The ``launcher: calibration:`` section of a scenario file (ValueError naming the fault)."""
    path = scenario_path(name_or_path)
    if not path.is_file():
        raise ValueError(f'calibration protocol {path}: no such file')
    doc = yaml.safe_load(path.read_text()) or {}
    sec = (doc.get('launcher') or {}).get('calibration')
    if not isinstance(sec, Mapping):
        raise ValueError(f'{path}: no launcher.calibration section (the protocol)')
    try:
        schedules = tuple(tuple(float(r) for r in (s or ())) for s in sec['insertions'])
        depth = float(sec.get('depth_m', 0.14))
        names = tuple(str(n) for n in sec.get('fit', Protocol.fit))
        n_modes = int(sec.get('n_modes', CALIBRATION_MODES))
        if not 1 <= n_modes <= 24:
            raise ValueError(f'n_modes must be in [1, 24], got {n_modes}')
        reinit = str(sec.get('reinit', CALIBRATION_REINIT))
        if reinit not in REINITS:
            raise ValueError(f'reinit must be one of {REINITS}, got {reinit!r}')
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f'{path}: launcher.calibration needs insertions: a list of rotation '
                         f'schedules (lists of depths in m): {exc}') from exc
    if not schedules:
        raise ValueError(f'{path}: launcher.calibration.insertions is empty')
    return Protocol(schedules, depth, names, n_modes, reinit)


def run_protocol(seed: int, schedules: Sequence[Sequence[float]], config: HarnessConfig
                 ) -> list[RunResult]:
    """The calibration insertions of one seed's tissue (controller 'none', planned flips)."""
    out = []
    for sched in schedules:
        cfg = replace(config, planned_flips_m=tuple(sorted(float(r) for r in sched)),
                      adaptation=False, model_params=None)
        out.append(run('straight', 'none', seed, cfg))
    return out


def synthesize_joints(result: RunResult) -> np.ndarray:
    """
    Joint samples of a tip-sensing run (ideal robot: none recorded): (N, 7) like ``joints_m``.

    At every true-path row: the insertion depth and the rotation 0 / pi, switched at each
    executed flip (the ideal robot's flip is a step, written as two samples at the flip's
    depth, before and after it), velocities 0.
    """
    t, d = result.true_m[:, 0], result.true_m[:, 1]
    flips = np.asarray(sorted(result.flips_m), dtype=float)
    t_f = np.interp(flips, d, t) if flips.size else flips
    k = np.arange(flips.size)
    tt = np.concatenate([t, t_f, t_f])
    dd = np.concatenate([d, flips, flips])
    done = np.concatenate([np.searchsorted(flips, d, side='left'), k, k + 1])  # flips so far
    order = np.lexsort((done, dd))
    tt, dd, done = tt[order], dd[order], done[order]
    rot = np.where(done % 2 == 1, math.pi, 0.0)
    z = np.zeros_like(tt)
    return np.column_stack([tt, dd, rot, z, z, z, z])


def insertion_of(result: RunResult, name: str, truth: bool = False) -> Insertion:
    """The calibration data of a run: tracked (or true) tips and the executed flips."""
    joints = result.joints_m if result.joints_m.size else synthesize_joints(result)
    if truth:
        x, y = result.true_m[:, 1], result.true_m[:, 2]
    else:
        x, y = result.tips_m[:, 1], result.tips_m[:, 2]
    ins = insertion_from_samples(name, joints[:, 0], joints[:, 1], joints[:, 2], x, y,
                                 'sim/tip_truth' if truth else 'tracking/tip')
    if not result.joints_m.size:  # the ideal robot's flips are exact
        ins = replace(ins, flips_m=tuple(sorted(result.flips_m)))
    return ins


def calibrate(seed: int, n: int, config: HarnessConfig, protocol: Optional[Protocol] = None
              ) -> tuple[CalibrationResult, list[RunResult]]:
    """N calibration insertions into seed's tissue and the fit (CalibrationError if refused)."""
    protocol = protocol if protocol is not None else load_protocol()
    cfg = replace(config, max_depth_m=protocol.depth_m)
    runs = run_protocol(seed, protocol.take(n), cfg)
    data = [insertion_of(r, f'seed {seed} insertion {k}') for k, r in enumerate(runs)]
    options = replace(controller_model_params(replace(config, model_params=None))[1],
                      n_modes=protocol.n_modes)
    return fit(data, options=options, names=protocol.fit, reinit=protocol.reinit), runs


def model_param_values(result: CalibrationResult) -> dict[str, float]:
    """The ``model_*`` values of a calibration (``HarnessConfig.model_params``)."""
    out: dict = {PARAM_NAMES[n]: float(v) for n, v in result.values.items()}
    out[MODES_PARAM] = int(result.n_modes)
    out[REINIT_PARAM] = str(result.reinit)
    return out


def prediction_errors(result: RunResult, models: Mapping[str, MechanicsModel],
                      lookahead_m: float = LOOKAHEAD_M, speed_mps: float = 0.002,
                      every_m: float = 1e-3) -> dict[str, dict[str, float]]:
    """
    Open-loop prediction error ``lookahead_m`` ahead, per model, at the same points of a run.

    At tracked samples about ``every_m`` apart whose depth + lookahead the true path reached:
    the state from the measured tip and the measured cutting path (the tracked tips so far),
    predicted with the executed flips beyond it; error = predicted - true tip there.

    Returns per model ``{'mean_abs_m', 'mean_m', 'rms_m', 'n'}``.
    """
    tips = result.tips_m
    d_true, y_true = result.true_m[:, 1], result.true_m[:, 2]
    if tips.shape[0] < 2 or d_true.size < 2:
        return {k: {'mean_abs_m': math.nan, 'mean_m': math.nan, 'rms_m': math.nan, 'n': 0}
                for k in models}
    order = np.argsort(tips[:, 1], kind='stable')
    x, y = tips[order, 1], tips[order, 2]
    flips = sorted(result.flips_m)
    d_max = float(d_true.max())
    errs: dict[str, list[float]] = {k: [] for k in models}
    next_d = -math.inf
    for k in range(1, x.size):
        d0 = float(x[k])
        end = d0 + lookahead_m
        if d0 < next_d or d0 <= 0.0 or end > d_max:
            continue
        next_d = d0 + every_m
        sign = (-1) ** sum(1 for r in flips if r <= d0)
        future = [r for r in flips if d0 < r < end]
        truth = float(np.interp(end, d_true, y_true))
        for name, model in models.items():
            state = model.initial_state(d0, float(y[k]), (x[:k + 1], y[:k + 1]), int(sign),
                                        speed_mps, [r for r in flips if r <= d0])
            pred = model.predict(state, end, speed_mps, future)
            errs[name].append(float(pred.tip_m[-1]) - truth)
    out = {}
    for name, e in errs.items():
        a = np.asarray(e)
        out[name] = {'mean_abs_m': float(np.mean(np.abs(a))) if a.size else math.nan,
                     'mean_m': float(a.mean()) if a.size else math.nan,
                     'rms_m': float(np.sqrt(np.mean(a * a))) if a.size else math.nan,
                     'n': int(a.size)}
    return out


def calibrated_run(scenario: str, controller: str, seed: int, config: HarnessConfig,
                   n: int, protocol: Optional[Protocol] = None,
                   reinit: Optional[str] = None) -> dict:
    """
    ``evaluate.py --calibration N``: n calibration insertions, the fit, the steered insertion.

    ``reinit`` (``--calibration-reinit``): the calibrated model's re-initialisation instead of
    the protocol's.

    The steered run's summary plus ``calibration`` (the fitted values, relative standard errors,
    held quantities, residual rms per insertion, wall times; or ``error`` when the fit refused:
    the run then steers with the nominal model) and ``pred_err_60mm_nominal_mm`` /
    ``pred_err_60mm_calibrated_mm`` (``prediction_errors`` at the same points of the steered
    run) with their signed means.  The steered run's clearance tube is the one sized for the
    calibrated model (``needle_model.calibration.prediction_tube`` on the calibration
    insertions; ``tube`` in ``calibration``).
    """
    t0 = time.perf_counter()
    info: dict = {'insertions': n}
    values = None
    clearance = config.clearance
    try:
        if reinit is not None:
            protocol = replace(protocol if protocol is not None else load_protocol(),
                               reinit=reinit)
        cal, runs = calibrate(seed, n, config, protocol)
        values = model_param_values(cal)
        # the clearance tube sized for the calibrated model, from its predictions along the
        # calibration insertions (the nominal tube was sized on Table 1's errors)
        t1 = time.perf_counter()
        tube = prediction_tube([insertion_of(r, f'{k}') for k, r in enumerate(runs)],
                               cal.params(), cal.options())
        info['tube'] = {'sigma0_m': tube.sigma0_m, 'sigma_per_m': tube.sigma_per_m,
                        'wall_s': time.perf_counter() - t1}
        if clearance is not None:
            clearance = replace(clearance, sigma0_m=tube.sigma0_m,
                                sigma_per_m=tube.sigma_per_m)
        info.update({'values': cal.values, 'rel_std': {k: cal.rel_std(k) for k in cal.names},
                     'held': cal.held, 'rms_mm': [r * 1e3 for r in cal.rms_m],
                     'rms_prior_mm': [r * 1e3 for r in cal.rms_prior_m],
                     'flips_mm': [[f * 1e3 for f in r.flips_m] for r in runs],
                     'fit_wall_s': cal.wall_s, 'n_modes': cal.n_modes, 'reinit': cal.reinit})
    except CalibrationError as exc:
        info['error'] = str(exc)
    info['protocol_wall_s'] = time.perf_counter() - t0
    cfg = replace(config, model_params=values, clearance=clearance)
    res = run(scenario, controller, seed, cfg)
    out = res.summary()
    nominal_p, nominal_o = controller_model_params(replace(config, model_params=None))
    cal_p, cal_o = controller_model_params(cfg)
    nominal = MechanicsModel(nominal_p, nominal_o)
    calibrated = (nominal.with_tissue(cal_p, cal_o) if cal_o.n_modes == nominal_o.n_modes
                  else MechanicsModel(cal_p, cal_o))
    models = {'nominal': nominal, 'calibrated': calibrated}
    # the other re-initialisation of each model, at the same points: how much of the change
    # is the calibration and how much the re-initialisation (docs/needle_model.md)
    for name, m in (('nominal', nominal), ('calibrated', calibrated)):
        for r in ('paper', 'observer'):
            if r != m.options.reinit:
                models[f'{name}_{r}'] = m.with_tissue(m.params, replace(m.options, reinit=r))
    errs = prediction_errors(res, models)
    for k, e in errs.items():
        out[f'pred_err_60mm_{k}_mm'] = e['mean_abs_m'] * 1e3
        out[f'pred_bias_60mm_{k}_mm'] = e['mean_m'] * 1e3
    out['pred_err_60mm_points'] = errs['nominal']['n']
    out['calibration'] = info
    out['wall_s'] = time.perf_counter() - t0
    return out


def calibration_summary(runs: Sequence[dict]) -> dict:
    """The calibration columns of a list of run summaries (empty without calibrated runs)."""
    cal = [r for r in runs if 'calibration' in r]
    if not cal:
        return {}
    out: dict = {'calibration_insertions': cal[0]['calibration'].get('insertions'),
                 'calibration_refused': sum(1 for r in cal if 'error' in r['calibration'])}
    for k in PRED_MODELS:
        if any(f'pred_err_60mm_{k}_mm' not in r for r in cal):
            continue
        v = [r[f'pred_err_60mm_{k}_mm'] for r in cal]
        b = [r[f'pred_bias_60mm_{k}_mm'] for r in cal]
        out[f'pred_err_60mm_{k}_mm'] = float(np.nanmean(v))
        out[f'pred_bias_60mm_{k}_mm'] = float(np.nanmean(b))
    fits = [r['calibration']['fit_wall_s'] for r in cal if 'fit_wall_s' in r['calibration']]
    out['fit_wall_s_mean'] = float(np.mean(fits)) if fits else None
    return out


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description='Run the calibration protocol in process and '
                                 'write one bag per insertion (for needle_calibrate).')
    ap.add_argument('--scenario', default=PROTOCOL_SCENARIO,
                    help='the protocol scenario file (name or path)')
    ap.add_argument('--seed', type=int, default=1, help="the plant's seed (the tissue)")
    ap.add_argument('--insertions', type=int, default=None,
                    help='how many of the protocol insertions (default: all)')
    ap.add_argument('--out', type=Path, required=True, help='directory for insertion_<k>/bag')
    ap.add_argument('--sensing', default='ultrasound', choices=('tip', 'ultrasound'))
    ap.add_argument('--frame-rate', type=float, default=30.0)
    ap.add_argument('--twin', action='store_true', help="the model's twin plant")
    args = ap.parse_args(argv)
    try:
        protocol = load_protocol(args.scenario)
    except ValueError as exc:
        print(f'needle_calibration_run: {exc}', file=sys.stderr)
        return 2
    n = args.insertions if args.insertions is not None else len(protocol.schedules)
    if n < 1:
        ap.error('--insertions must be >= 1')
    cfg = HarnessConfig(plant='fe', sensing=args.sensing, frame_rate_hz=args.frame_rate,
                        max_depth_m=protocol.depth_m, plant_effects=() if args.twin else None,
                        record_frames=0)
    for k, sched in enumerate(protocol.take(n)):
        t0 = time.perf_counter()
        res = run_protocol(args.seed, [sched], cfg)[0]
        if not res.joints_m.size:
            res.joints_m = synthesize_joints(res)
        bag = args.out / f'insertion_{k}' / 'bag'
        bag.parent.mkdir(parents=True, exist_ok=True)
        write_bag(res, bag)
        flips = ' '.join(f'{f * 1e3:.1f}' for f in res.flips_m) or 'none'
        print(f'insertion {k}: planned {list(sched)} m, executed flips {flips} mm, final tip '
              f'{res.final_tip_m[1] * 1e3:+.2f} mm, {time.perf_counter() - t0:.1f} s -> {bag}')
    return 0


__all__ = ['calibrate', 'calibrated_run', 'calibration_summary', 'CalibrationError', 'PRED_MODELS',
           'insertion_of', 'load_protocol', 'model_param_values', 'prediction_errors',
           'Protocol', 'run_protocol', 'synthesize_joints']

if __name__ == '__main__':
    sys.exit(main())
