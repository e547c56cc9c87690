#!/usr/bin/env python3
"""
Evaluation of seeded closed-loop insertions: the paper's Table 3 columns per controller.

Each run is ``needle_evaluation.harness.run`` (in-process, no ROS; by default the full system:
robot, FE plant, ultrasound, tracker, controller in the graph's event order; ``--sensing tip``
and ``--plant model`` select the other chains).  The FE plant is the independent one: every
effect beyond the controller model's physics is on (``needle_sim.plant`` module doc);
``--no-stiffening``, ``--no-torsion``, ``--no-inclusions`` switch one off and ``--twin`` all
(the model's twin, the plant of the figures before issue 12); ``config.plant_effects`` in the
JSON lists those that were on.  Runs use seeds S, S+1, ..., S+N-1 for every
scenario and controller (the same perturbed plants for every controller), through an executor
(``needle_evaluation.executors``): ``--workers`` local processes by default, or the workers of a
Dask cluster with ``--scheduler tcp://HOST:8786``; progress on stderr, counting the work done
inside the runs (each local run reports the fraction of its insertion done through a small file;
Dask workers on other hosts count when their runs finish): a refreshing bar on a terminal,
plain lines (one per finished run and at most one per ``PLAIN_EVERY_S`` between) otherwise.
Printed per
scenario and controller: max rotations, e_max, e_mean, sigma (sample standard deviation, ddof=1)
of the targeting error and the minimum obstacle clearance, beside the paper's Table 3.

    python scripts/evaluate.py --scenario straight obstacle --controller all --runs 20 \
        --json out/evaluation.json

JSON: ``{"config": {...}, "summary": [{"scenario", "controller", "runs", "e_max_mm",
"e_mean_mm", "e_std_mm", "rotations_max", "rotations_mean", "clearance_min_mm", ...}],
"runs": [per-run summaries]}`` (lengths in mm; clearance null without an obstacle).
``--csv FILE``: the per-run table (:func:`run_table`, one row per insertion), for a paper's
tables; ``--from-json FILE --csv OUT`` writes it from an earlier ``--json`` without running.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import sys
import tempfile
import threading
import time
from typing import Callable, Optional, Sequence

import numpy as np

from needle_evaluation.calibration import (
    calibrated_run,
    calibration_summary,
    PRED_MODELS,
)
from needle_evaluation.executors import Executor, LocalExecutor, make_executor
from needle_evaluation.harness import (
    add_plant_effect_arguments,
    CONTROLLERS,
    HarnessConfig,
    plant_effects_from_args,
    PLANTS,
    resolve_scenario,
    run,
    SCENARIO_ALIASES,
    SENSING,
    set_progress_hook,
)
from needle_model.mechanics import REINITS
from needle_mpc.clearance import clearance_from_params

# Khadem et al. 2016, Table 3 (experiments): rotations, e_max, e_mean, sigma [mm], clearance
PAPER_TABLE3 = {
    'straight': {'rotations_max': 13, 'e_max_mm': 2.10, 'e_mean_mm': 1.75, 'e_std_mm': 0.61,
                 'clearance_min_mm': None},
    'obstacle': {'rotations_max': 7, 'e_max_mm': 2.85, 'e_mean_mm': 2.25, 'e_std_mm': 0.97,
                 'clearance_min_mm': 1.4},
}
SCENARIO_NAMES = ('straight', 'obstacle')


PLAIN_EVERY_S = 30.0  # progress lines to a non-terminal: at most one per this between runs


def run_job(job: tuple) -> dict:
    """
    One evaluation job -> its summary.

    ``job`` is (scenario, controller, seed, HarnessConfig fields) and optionally a progress
    file, where the fraction of the insertion done is written (rounded to 1 %) as it goes.
    """
    scen, ctrl, seed, cfg_kw = job[:4]
    progress_file = job[4] if len(job) > 4 else None
    if progress_file:
        set_progress_hook(_file_progress(Path(progress_file)))
    reinit = cfg_kw.get('calibration_reinit')
    cfg_kw, n_cal = _split_calibration(cfg_kw)
    try:
        if n_cal:  # issue 28: calibration insertions, the fit, then the steered run
            out = calibrated_run(scen, ctrl, seed, HarnessConfig(**cfg_kw), n_cal,
                                 reinit=reinit)
        else:
            out = run(scen, ctrl, seed, HarnessConfig(**cfg_kw)).summary()
    finally:
        if progress_file:
            set_progress_hook(None)
    out['scenario_name'] = scen  # the name the evaluation asked for (= 'scenario')
    return out


def _split_calibration(cfg_kw: dict) -> tuple[dict, int]:
    """The HarnessConfig fields and the calibration insertions per seed (``--calibration``)."""
    kw = dict(cfg_kw)
    kw.pop('calibration_reinit', None)
    return kw, int(kw.pop('calibration_insertions', 0) or 0)


def _file_progress(path: Path) -> Callable[[float], None]:
    last = [-1]

    def hook(fraction: float) -> None:
        pct = int(fraction * 100)
        if pct != last[0]:
            last[0] = pct
            tmp = path.with_suffix('.tmp')
            tmp.write_text(str(pct))
            os.replace(tmp, path)
    return hook


class Progress:
    """
    The evaluation's progress: finished runs plus the fractions of those running.

    Parameters
    ----------
    total : runs in the evaluation.
    stream : where to write (stderr).
    tty : refresh one line (carriage returns: a terminal), else write plain lines.
    files : directory of the runs' progress files (None: finished runs only).

    """

    def __init__(self, total: int, stream: object, tty: bool,
                 files: Optional[Path] = None) -> None:
        self.total = total
        self.done = 0
        self.label = ''
        self._stream = stream
        self._tty = tty
        self._files = files
        self._t0 = time.perf_counter()
        self._last_plain = -math.inf
        self._finished: set[str] = set()

    def running(self) -> float:
        """Runs' worth of work done inside the runs not finished yet."""
        if self._files is None:
            return 0.0
        work = 0.0
        for f in self._files.glob('*.progress'):
            if f.stem in self._finished:
                continue
            try:
                work += min(int(f.read_text() or 0), 99) / 100.0
            except (OSError, ValueError):
                continue
        return work

    def work(self) -> float:
        return min(self.done + self.running(), float(self.total))

    def line(self) -> str:
        work = self.work()
        el = time.perf_counter() - self._t0
        eta = f'{el / work * (self.total - work):5.0f} s' if work > 0 else '    ? s'
        width = 30
        k = int(width * work / max(self.total, 1))
        return (f'[{"#" * k}{"." * (width - k)}] {self.done}/{self.total} runs, '
                f'{100 * work / max(self.total, 1):5.1f} % of the work, {el:6.0f} s, '
                f'eta {eta} {self.label[:40]}')

    def finished(self, index: int, label: str) -> None:
        self.done += 1
        self._finished.add(str(index))
        self.label = label
        self.show(force=True)

    def show(self, force: bool = False) -> None:
        now = time.perf_counter()
        if self._tty:
            self._stream.write('\r' + self.line().ljust(110))
            if self.done == self.total:
                self._stream.write('\n')
        elif force or now - self._last_plain >= PLAIN_EVERY_S:
            self._stream.write(self.line().rstrip() + '\n')
            self._last_plain = now
        self._stream.flush()


def summarise(runs: Sequence[dict]) -> dict:
    """Table 3 columns of a list of run summaries (mm)."""
    err = np.array([r['error_mm'] for r in runs], dtype=float)
    rot = np.array([r['rotations'] for r in runs], dtype=int)
    cl = [r['clearance_mm'] for r in runs if r['clearance_mm'] is not None]
    return {
        'runs': len(runs),
        'e_max_mm': float(err.max()), 'e_mean_mm': float(err.mean()),
        'e_std_mm': float(err.std(ddof=1)) if err.size > 1 else 0.0,
        'rotations_max': int(rot.max()), 'rotations_mean': float(rot.mean()),
        'clearance_min_mm': float(min(cl)) if cl else None,
        'clearance_below_1mm': int(sum(1 for c in cl if c < 1.0)),
        'late_flips': int(sum(r['late_flips'] for r in runs)),
        'lost_episodes': int(sum(r['lost_episodes'] for r in runs)),
        'tracking_rms_mm': float(np.nanmean([r['tracking_rms_mm'] for r in runs])),
        'halts': int(sum(r['halts'] for r in runs)),
        'incomplete': int(sum(1 for r in runs if not r['completed'])),
        'wall_s_mean': float(np.mean([r['wall_s'] for r in runs])),
        # runs the clearance check stopped before (or beside) the obstacle, and the errors of
        # the runs that were not stopped
        'stopped': int(sum(1 for r in runs if r.get('stopped_at_mm') is not None)),
        **_reached(runs),
    }


def _reached(runs: Sequence[dict]) -> dict:
    err = np.array([r['error_mm'] for r in runs if r.get('stopped_at_mm') is None], dtype=float)
    return {'e_max_reached_mm': float(err.max()) if err.size else None,
            'e_mean_reached_mm': float(err.mean()) if err.size else None}


def _fmt(v: Optional[float], spec: str = '.2f') -> str:
    return '-' if v is None else format(v, spec)


def format_table(summary: Sequence[dict]) -> str:
    """Table 3 columns per scenario and controller, with the paper's row."""
    head = (f'{"scenario":9} {"controller":10} {"runs":>4} {"rot max":>7} {"rot mean":>8} '
            f'{"e_max":>6} {"e_mean":>6} {"sigma":>6} {"clear min":>9} {"<1mm":>4} '
            f'{"stop":>4} {"lost":>4} {"track rms":>9}')
    lines = [head, '-' * len(head)]
    for scen in SCENARIO_NAMES:
        rows = [s for s in summary if s['scenario'] == scen]
        if not rows:
            continue
        p = PAPER_TABLE3[scen]
        lines.append(f'{scen:9} {"paper T3":10} {"":>4} {p["rotations_max"]:>7} {"":>8} '
                     f'{p["e_max_mm"]:>6.2f} {p["e_mean_mm"]:>6.2f} {p["e_std_mm"]:>6.2f} '
                     f'{_fmt(p["clearance_min_mm"]):>9}')
        for s in rows:
            below = s.get('clearance_below_1mm', 0) if s['clearance_min_mm'] is not None else '-'
            lines.append(
                f'{scen:9} {s["controller"]:10} {s["runs"]:>4} {s["rotations_max"]:>7} '
                f'{s["rotations_mean"]:>8.1f} {s["e_max_mm"]:>6.2f} {s["e_mean_mm"]:>6.2f} '
                f'{s["e_std_mm"]:>6.2f} {_fmt(s["clearance_min_mm"]):>9} '
                f'{below:>4} '
                f'{s.get("stopped", 0):>4} '
                f'{s["lost_episodes"]:>4} {s["tracking_rms_mm"]:>9.3f}')
            if s.get('pred_err_60mm_nominal_mm') is not None:
                lines.append(f'{"":20} (calibrated on {s["calibration_insertions"]} insertions '
                             f'per seed, {s["calibration_refused"]} refused; 60 mm prediction '
                             f'error nominal {s["pred_err_60mm_nominal_mm"]:.2f} mm, '
                             f'calibrated {s["pred_err_60mm_calibrated_mm"]:.2f} mm)')
                other = [(k, s[f'pred_err_60mm_{k}_mm']) for k in PRED_MODELS[2:]
                         if s.get(f'pred_err_60mm_{k}_mm') is not None]
                if other:
                    lines.append(f'{"":20} (the other re-initialisation, same points: '
                                 + ', '.join(f'{k} {v:.2f} mm' for k, v in other) + ')')
            if s.get('stopped'):
                reached = s['runs'] - s['stopped']
                lines.append(f'{"":20} ({s["stopped"]} stopped on the depth limit; the {reached} '
                             f'that reached the target: e_max {_fmt(s["e_max_reached_mm"])} '
                             f'e_mean {_fmt(s["e_mean_reached_mm"])})')
    lines.append('(lengths in mm; e = |true final tip - target| at 140 mm; clearance = true tip '
                 'path to obstacle boundary; <1mm = runs with less clearance; stop = runs the '
                 'clearance check stopped; lost = lost-track episodes, all runs)')
    return '\n'.join(lines)


def evaluate(scenarios: Sequence[str], controllers: Sequence[str], runs: int, seed: int,
             cfg_kw: dict, workers: int = 1, progress: bool = True,
             partial: Optional[Path] = None, executor: Optional[Executor] = None,
             oracle: bool = False) -> dict:
    """
    Run every (scenario, controller, seed); return the JSON document (config, summary, runs).

    Jobs go through ``executor`` (default: ``LocalExecutor(workers)``).  With ``partial`` the
    runs finished so far are rewritten there after each run.  With ``oracle`` each job also
    computes its run's reachability oracle (``needle_evaluation.oracle``; the same task).
    """
    job_fn: Callable[[tuple], dict] = run_job
    if oracle:
        from needle_evaluation.oracle import run_job_with_oracle
        job_fn = run_job_with_oracle
    executor = executor if executor is not None else LocalExecutor(max(1, workers))
    jobs = [(sc, c, seed + k, cfg_kw) for sc in scenarios for c in controllers
            for k in range(runs)]
    # seed by seed, so that an interrupted evaluation has every cell equally filled
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i][2], jobs[i][0] != 'obstacle'))
    results: list[Optional[dict]] = [None] * len(jobs)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix='needle_eval_') as tmp:
        files = Path(tmp) if progress else None
        bar = Progress(len(jobs), sys.stderr, sys.stderr.isatty(), files)
        ordered = [jobs[i] + ((str(Path(tmp) / f'{n}.progress'),) if progress else ())
                   for n, i in enumerate(order)]
        stop = threading.Event()

        def tick() -> None:  # the work inside the runs, between finished runs
            while not stop.wait(1.0):
                bar.show()
        ticker = threading.Thread(target=tick, name='progress', daemon=True)
        if progress:
            bar.show(force=True)
            ticker.start()
        try:
            for k, r in executor.map(job_fn, ordered):
                results[order[k]] = r
                if partial is not None:
                    _write(partial, {'partial': True, 'runs': [r for r in results if r]})
                if progress:
                    bar.finished(k, f'{r["scenario_name"]} {r["controller"]} '
                                 f'seed {r["seed"]}: {r["error_mm"]:.2f} mm')
        finally:
            stop.set()
            if ticker.is_alive():
                ticker.join(timeout=2.0)
    done = [r for r in results if r is not None]
    summary = []
    for sc in scenarios:
        for c in controllers:
            rs = [r for r in done if r['scenario_name'] == sc and r['controller'] == c]
            if rs:
                summary.append({'scenario': sc, 'controller': c, **summarise(rs),
                                **calibration_summary(rs),
                                **(_oracle_columns(rs) if oracle else {})})
    return {'config': {'runs': runs, 'seed': seed, 'workers': workers, 'oracle': oracle,
                       'executor': executor.describe(),
                       'wall_s': time.perf_counter() - t0, **cfg_kw},
            'paper_table3': PAPER_TABLE3, 'summary': summary, 'runs': done}


def run_table(runs: Sequence[dict]) -> tuple[list[str], list[dict]]:
    """
    The per-run table of an evaluation: ``(columns, rows)``, one row per insertion.

    A scalar stays one column; a list that has one length in every run is spread over indexed
    columns (``final_tip_mm[0]``, ``final_tip_mm[1]``); a list whose length varies
    (``flips_mm``) is one cell of space-separated values; None is an empty cell.
    """
    columns: dict[str, None] = {}
    lengths: dict[str, set[int]] = {}
    for r in runs:
        for k, v in r.items():
            columns.setdefault(k, None)
            if isinstance(v, (list, tuple)):
                lengths.setdefault(k, set()).add(len(v))
    spread = {k for k, n in lengths.items() if len(n) == 1 and all(
        not isinstance(v, (list, tuple)) for r in runs for v in (r.get(k) or []))}
    out_cols: list[str] = []
    for k in columns:
        if k in spread:
            out_cols += [f'{k}[{i}]' for i in range(next(iter(lengths[k])))]
        else:
            out_cols.append(k)
    rows = []
    for r in runs:
        row: dict[str, object] = {}
        for k in columns:
            v = r.get(k)
            if k in spread:
                row.update({f'{k}[{i}]': x for i, x in enumerate(v or [])})
            elif isinstance(v, (list, tuple)):
                row[k] = ' '.join(str(x) for x in v)
            else:
                row[k] = '' if v is None else v
        rows.append(row)
    return out_cols, rows


def write_runs_csv(path: Path, runs: Sequence[dict]) -> None:
    """Write :func:`run_table` of ``runs`` as CSV (header, one row per insertion)."""
    import csv

    cols, rows = run_table(runs)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open('w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=cols, restval='')
        w.writeheader()
        w.writerows(rows)


def _oracle_columns(runs: Sequence[dict]) -> dict:
    from needle_evaluation.oracle import summarise_oracle
    return summarise_oracle(runs)


def format_oracle_table(summary: Sequence[dict]) -> str:
    """The oracle's columns per cell that has them ('' when none has)."""
    rows = [s for s in summary if s.get('oracle_mean_mm') is not None]
    if not rows:
        return ''
    head = (f'{"scenario":9} {"controller":10} {"e_mean":>6} {"oracle":>6} {"regret":>6} '
            f'{"reg max":>7} {"control":>7} {"ctl max":>7} {"margin":>6} {"beaten":>6} '
            f'{"oracle s":>8} {"sims":>5}')
    lines = [head, '-' * len(head)]
    for s in rows:
        lines.append(f'{s["scenario"]:9} {s["controller"]:10} {s["e_mean_mm"]:>6.2f} '
                     f'{s["oracle_mean_mm"]:>6.2f} {_fmt(s["regret_median_mm"]):>6} '
                     f'{_fmt(s["regret_max_mm"]):>7} '
                     f'{_fmt(s.get("regret_control_median_mm")):>7} '
                     f'{_fmt(s.get("regret_control_max_mm")):>7} '
                     f'{_fmt(s.get("regret_margin_median_mm")):>6} {s["oracle_beaten"]:>6} '
                     f'{_fmt(s["oracle_wall_s_mean"], ".0f"):>8} '
                     f'{_fmt(s["oracle_sims_mean"], ".1f"):>5}')
    lines.append("(oracle = mean over runs of the best final error reachable on the run's true "
                 'plant with >= 1.0 mm true clearance and <= U_max flips; regret = error - '
                 'oracle, median and max; control / ctl max / margin = its split, median and '
                 "max of error - the oracle under the run's own true clearance, median of that "
                 'oracle - oracle (what the clearance kept beyond 1.0 mm cost); '
                 'beaten = runs that kept the clearance and ended '
                 'below their oracle (a bug); oracle s / sims = its mean wall time and plant '
                 'simulations per run)')
    return '\n'.join(lines)


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + '.tmp')
    tmp.write_text(json.dumps(doc, indent=1, default=_json_default))
    os.replace(tmp, path)


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--scenario', nargs='+', default=['straight'],
                    choices=list(SCENARIO_NAMES) + sorted(SCENARIO_ALIASES) + ['all'])
    ap.add_argument('--controller', nargs='+', default=['nmpc'],
                    choices=list(CONTROLLERS) + ['all'])
    ap.add_argument('--runs', type=int, default=20, help='seeds per scenario and controller')
    ap.add_argument('--seed', type=int, default=0, help='first seed')
    ap.add_argument('--json', type=Path, default=None, help='write the results here')
    ap.add_argument('--csv', type=Path, default=None,
                    help='write the per-run table here (one row per insertion)')
    ap.add_argument('--from-json', type=Path, default=None, metavar='FILE',
                    help='no runs: print the summary of an earlier --json file (and write '
                    'its --csv table)')
    ap.add_argument('--workers', type=int, default=min(2, os.cpu_count() or 1),
                    help='local worker processes (without --scheduler)')
    ap.add_argument('--scheduler', default=None, metavar='tcp://HOST:8786',
                    help="run the jobs on this Dask scheduler's workers instead")
    ap.add_argument('--plant', default='fe', choices=list(PLANTS),
                    help="'fe' (finite elements) or 'model' (perturbed mechanics model)")
    ap.add_argument('--sensing', default='ultrasound', choices=list(SENSING),
                    help="'ultrasound' (robot, US sim, tracker) or 'tip' (true tip + noise)")
    ap.add_argument('--frame-rate', type=float, default=30.0, help='ultrasound frames/s')
    ap.add_argument('--depth', type=float, default=0.14, help='insertion depth [m]')
    ap.add_argument('--sa-max-iter', type=int, default=HarnessConfig.sa_max_iter,
                    help='paper-sa iterations per solve')
    ap.add_argument('--robot-rate', type=float, default=1000.0,
                    help='robot joint-loop rate [Hz] (>= 500)')
    ap.add_argument('--joint-dt', type=float, default=0.01,
                    help='joint-state tick robot -> plant -> controller [s]')
    ap.add_argument('--period', type=float, default=0.5,
                    help="nmpc / kinematic period = t_max [s] (paper-sa: the paper's 10 s; "
                    'tip sensing: also the sample period)')
    ap.add_argument('--rotation-penalty', type=float, default=None,
                    help="Lambda of eq. 23 [mm^2 per rotation] (default: the scenario's)")
    ap.add_argument('--target-weight', type=float, default=None,
                    help="share of the nmpc cost on the horizon's final depth, in [0, 1] "
                    "(default: the scenario's)")
    ap.add_argument('--no-watchdog', action='store_true',
                    help="disable the robot's watchdog (a needle leaving the image halts it)")
    ap.add_argument('--no-progress', action='store_true')
    ap.add_argument('--adaptation', action='store_true',
                    help='nmpc and paper-sa re-estimate the bevel-force scale online '
                    '(needle_mpc.adaptation)')
    ap.add_argument('--oracle', action='store_true',
                    help="each obstacle run's reachability oracle on its true plant and the "
                    'regret (needle_evaluation.oracle; about a minute per run)')
    add_plant_effect_arguments(ap)
    add_calibration_arguments(ap)
    args = ap.parse_args(argv)
    if args.from_json is not None:
        try:
            doc = json.loads(args.from_json.read_text())
        except (OSError, ValueError) as exc:
            print(f'evaluate: --from-json {args.from_json}: {exc}', file=sys.stderr)
            return 2
        if doc.get('summary'):
            print(format_table(doc['summary']))
        if args.csv is not None:
            write_runs_csv(args.csv, doc.get('runs') or [])
            print(f'wrote {args.csv}')
        return 0
    if args.runs < 1:
        ap.error('--runs must be >= 1')
    scenarios = list(SCENARIO_NAMES) if 'all' in args.scenario else list(dict.fromkeys(
        resolve_scenario(sc).name for sc in args.scenario))
    controllers = list(CONTROLLERS) if 'all' in args.controller else list(dict.fromkeys(
        args.controller))
    cfg_kw = {'plant': args.plant, 'sensing': args.sensing, 'frame_rate_hz': args.frame_rate,
              'max_depth_m': args.depth, 'sa_max_iter': args.sa_max_iter,
              'robot_rate_hz': args.robot_rate, 'joint_dt_s': args.joint_dt,
              'period_s': args.period, 'watchdog': not args.no_watchdog,
              'rotation_penalty_mm2': args.rotation_penalty,
              'target_weight': args.target_weight,
              'plant_effects': list(plant_effects_from_args(args)),
              'adaptation': args.adaptation}
    try:
        cfg_kw.update(calibration_config(args))
        HarnessConfig(**_split_calibration(cfg_kw)[0])  # validate before starting workers
    except ValueError as exc:
        ap.error(str(exc))
    executor = make_executor(args.workers, args.scheduler)
    doc = evaluate(scenarios, controllers, args.runs, args.seed, cfg_kw,
                   workers=max(1, args.workers), progress=not args.no_progress,
                   partial=args.json.with_suffix('.partial.json') if args.json else None,
                   executor=executor, oracle=args.oracle)
    print(format_table(doc['summary']))
    if args.oracle:
        print(format_oracle_table(doc['summary']))
    chain = (f'{args.frame_rate:g} frames/s' if args.sensing == 'ultrasound'
             else f'{args.sensing} sensing, {args.plant} plant')
    if args.plant == 'fe':
        effects = cfg_kw['plant_effects']
        chain += ', plant effects ' + (' '.join(effects) if effects else 'none (twin)')
    print(f'{len(doc["runs"])} insertions in {doc["config"]["wall_s"]:.0f} s wall '
          f'({executor.describe()}, {chain})')
    if args.json is not None:
        _write(args.json, doc)
        print(f'wrote {args.json}')
    if args.csv is not None:
        write_runs_csv(args.csv, doc['runs'])
        print(f'wrote {args.csv}')
    return 0


def add_calibration_arguments(ap: argparse.ArgumentParser) -> None:
    """Issue 28: ``--calibration N`` and ``--model-params FILE``."""
    g = ap.add_argument_group('calibration (docs/needle_model.md, "Calibrating the model")')
    g.add_argument('--calibration', type=int, default=0, metavar='N',
                   help='per seed, N insertions of the calibration protocol '
                   "(config/scenarios/calibration.yaml) into that seed's tissue, fit, then the "
                   'steered insertion with the fitted model')
    g.add_argument('--model-params', type=Path, default=None, metavar='FILE',
                   help='the controller model from a needle_calibrate params file, and its '
                   "nmpc section's clearance_* tube (as the nmpc node takes the file)")
    g.add_argument('--clearance-param', nargs='+', default=[], metavar='NAME=VALUE',
                   help="the nmpc node's clearance_* parameters for the tube and the check "
                   '(e.g. clearance_plan_k=1.5 clearance_k=1.5; after --model-params; '
                   'docs/needle_mpc.md); the oracle keeps clearance_required_m')
    g.add_argument('--calibration-reinit', default=None, choices=REINITS,
                   help="with --calibration: the calibrated model's re-initialisation "
                   "(default: the protocol's, 'paper'; docs/needle_model.md)")


def calibration_config(args: argparse.Namespace) -> dict:
    """The cfg_kw items of the calibration arguments (ValueError for a bad file or N)."""
    from needle_model.calibration import (
        load_params_file,
        model_values,
        MODES_PARAM,
        PARAM_NAMES,
        REINIT_PARAM,
        TUBE_PARAMS,
    )

    out: dict = {}
    if args.calibration < 0:
        raise ValueError('--calibration must be >= 0')
    if args.calibration and args.model_params is not None:
        raise ValueError('--calibration and --model-params exclude each other')
    if args.calibration:
        out['calibration_insertions'] = int(args.calibration)
        if args.calibration_reinit:
            out['calibration_reinit'] = args.calibration_reinit
    elif args.calibration_reinit:
        raise ValueError('--calibration-reinit needs --calibration N')
    clearance: dict = {}
    if args.model_params is not None:
        params, options = load_params_file(str(args.model_params))
        out['model_params'] = {PARAM_NAMES[k]: v
                               for k, v in model_values(params, options).items()}
        out['model_params'][MODES_PARAM] = int(options.n_modes)
        out['model_params'][REINIT_PARAM] = options.reinit
        from_file = clearance_params_of_file(str(args.model_params))
        try:
            clearance_from_params(from_file)
        except ValueError as exc:
            raise ValueError(f'{args.model_params}: {exc}') from exc
        clearance.update(from_file)
    for item in getattr(args, 'clearance_param', None) or []:
        name, sep, text = item.partition('=')
        if not sep or not name:
            raise ValueError(f'--clearance-param takes NAME=VALUE, got {item!r}')
        clearance[name.strip()] = _scalar(text.strip())
    if clearance:
        clearance_from_params(clearance)  # a bad name or value is refused here, naming it
        sized = sorted(set(clearance) & set(TUBE_PARAMS))  # what --calibration N sizes
        if args.calibration and sized:
            raise ValueError(f'--calibration N sizes the tube for each calibrated model; '
                             f'{", ".join(sized)} would be overwritten: give one or the other')
        out['clearance'] = clearance
    return out


def _scalar(text: str) -> object:
    """A command-line value: true/false, a number, else the text (refused by the config)."""
    if text.lower() in ('true', 'false'):
        return text.lower() == 'true'
    try:
        return float(text)
    except ValueError:
        return text


def clearance_params_of_file(path: str) -> dict:
    """
    The ``clearance_*`` parameters of a params file's ``/**`` and nmpc sections, in file order.

    As the nmpc node started with ``--params-file`` takes them (``needle_calibrate --out``
    writes the tube sized for the calibrated model there).  ValueError with the path for a
    file that is not a mapping of node sections.
    """
    from needle_model.calibration import params_file_values
    from needle_mpc.clearance import CLEARANCE_PARAMS

    return params_file_values(path, tuple(CLEARANCE_PARAMS), ('nmpc',))


def _json_default(o: object) -> object:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and math.isinf(o):
        return None
    raise TypeError(f'not JSON serialisable: {type(o).__name__}')


if __name__ == '__main__':
    sys.exit(main())
