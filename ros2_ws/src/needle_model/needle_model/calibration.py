"""
Calibrate the mechanics model to one's own tissue: identify Ks, Q (and Cs, P, the pre-insertion).

The paper identified Table 1 from insertions into its phantom with known rotation depths (Sec.
7.1); this module does the same for recorded insertions.  Every recorded tip sample of every
insertion is compared with the fast model's open-loop prediction of that insertion from the
fresh start (the straight pre-insertion, at rest) with the flips the robot executed, and the
parameters are found by bounded nonlinear least squares (``scipy.optimize.least_squares``) with
a robust loss (``soft_l1``: a lost or wrong tracker sample pulls with a bounded force; samples
that are not finite are dropped).

An exact property makes the fit cheap: from the fresh start every force scales with Q, so the
predicted tip path is Q times the path of the model with Q = 1 (``needle_mpc.adaptation`` uses
the same property).  The model is built once per value of the other parameters (Ks, Cs, P, the
pre-insertion), about 50 ms, and a change of Q alone costs nothing.

Identifiability (``CalibrationResult.identifiability``, docs/needle_model.md): the covariance
of the estimates is (J' W J)^-1 s^2 at the solution (J the Jacobian of the residuals in relative
parameter units, W the robust loss's weights, s^2 the weighted residual variance).  The standard
errors and correlations it gives say which parameters the data determine; ``fit(auto=True)``
holds a requested parameter other than Ks and Q at its prior value when the data determine it
worse than ``max_rel_se`` or it is almost collinear with another (|correlation| >
``max_corr``).

Parameter names of the params file (``write_params_file``): ``model_ks_n_m2``,
``model_cs_ns_m2``, ``model_p_n``, ``model_q_n``, ``model_preinsert_m`` in a ``/**`` section,
which the predictor and nmpc nodes declare (a negative value: Table 1) and the evaluation
reads (``load_params_file``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
import time
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from scipy.optimize import least_squares
import yaml

from .bevel import bevel_sign
from .mechanics import MechanicsModel, ModelOptions, REINITS
from .params import NeedleParams

#: the parameters a calibration can fit, in report order, with their unit scale (the nominal)
FIT_NAMES = ('ks_n_m2', 'q_n', 'cs_ns_m2', 'p_n', 'preinsert_m')
REQUIRED = ('ks_n_m2', 'q_n')  # a calibration that cannot determine these refuses
LABELS = {'ks_n_m2': 'Ks [N/m^2]', 'q_n': 'Q [N]', 'cs_ns_m2': 'Cs [N s/m^2]', 'p_n': 'P [N]',
          'preinsert_m': 'pre-insertion [m]'}
#: ROS parameter name of each fitted quantity (the nodes declare these; -1: Table 1)
PARAM_NAMES = {name: f'model_{name}' for name in FIT_NAMES}
#: the model's resolution the calibration was fitted with (an integer; -1: the node's own)
MODES_PARAM = 'model_n_modes'
#: Galerkin modes of the calibrated model (docs/needle_model.md, "What a calibration can fit"):
#: with the paper's 4 the fit to this plant's long bends took a 6-10x Table 1 damping and half
#: its stiffness to make up for the missing shapes; with 8 it keeps Cs and fits a Ks near the
#: tissue's own.  The controller and the predictor load it with the params file.
CALIBRATION_MODES = 8
#: the calibrated model's re-initialisation from image feedback (a string; '': the node's own)
REINIT_PARAM = 'model_reinit'
#: the calibrated model's default re-initialisation (``ModelOptions.reinit``): the paper's.
#: 'observer' (docs/needle_model.md, "The observer") halves its scenario II prediction error
#: but, steering, lets scenario II pass nearer the obstacle (the tube sized for it is
#: narrower), and does not improve scenario I; so it is an option (``--reinit observer``).
CALIBRATION_REINIT = 'paper'
MIN_SPAN_M = 0.02  # an insertion must have tips over at least this depth beyond the start
MIN_SAMPLES = 10
DEFAULT_SPEED_MPS = 0.002


class CalibrationError(ValueError):
    """The data cannot support the calibration (one line saying what is missing)."""


@dataclass(frozen=True)
class Insertion:
    """
    One recorded insertion (SI units).

    name : where it came from (a bag path); depth_m, tip_m : (N,) tip samples (x along the
    insertion, y deflection), finite, ascending x; flips_m : the executed flip depths;
    speed_mps : the insertion speed; dropped : samples dropped (not finite or out of range).
    """

    name: str
    depth_m: np.ndarray
    tip_m: np.ndarray
    flips_m: tuple[float, ...] = ()
    speed_mps: float = DEFAULT_SPEED_MPS
    dropped: int = 0

    @property
    def depth_end_m(self) -> float:
        return float(self.depth_m[-1])


def flips_from_joints(insertion_m: Sequence[float], rotation_rad: Sequence[float]
                      ) -> tuple[float, ...]:
    """
    Executed flip depths from joint samples: where the bevel sign changes.

    The depth of a flip is the mean of the insertion depths of the last sample before and the
    first after the change (``needle_model.bevel.bevel_sign``, as ``ControllerInputs``).
    """
    d = np.asarray(insertion_m, dtype=float).ravel()
    r = np.asarray(rotation_rad, dtype=float).ravel()
    ok = np.isfinite(d) & np.isfinite(r)
    d, r = d[ok], r[ok]
    if d.size < 2:
        return ()
    s = np.array([bevel_sign(float(a)) for a in r])
    k = np.flatnonzero(s[1:] != s[:-1])
    return tuple(float(0.5 * (d[i] + d[i + 1])) for i in k)


def insertion_from_samples(name: str, joint_t_s: Sequence[float], joint_insertion_m:
                           Sequence[float], joint_rotation_rad: Sequence[float],
                           tip_x_m: Sequence[float], tip_y_m: Sequence[float],
                           tip_source: str = 'tracking/tip',
                           min_span_m: float = MIN_SPAN_M) -> Insertion:
    """
    An ``Insertion`` from joint and tip samples, or CalibrationError saying what is missing.

    The speed is the median insertion velocity over the joint samples that moved; the tips are
    kept where finite and within the inserted depth (robust loss handles the rest).
    """
    t = np.asarray(joint_t_s, dtype=float).ravel()
    d = np.asarray(joint_insertion_m, dtype=float).ravel()
    x = np.asarray(tip_x_m, dtype=float).ravel()
    y = np.asarray(tip_y_m, dtype=float).ravel()
    if d.size < 2:
        raise CalibrationError(f'{name}: refused: no robot/joint_states (the depths and the '
                               f'executed flips come from the joint states)')
    if x.size == 0:
        raise CalibrationError(f'{name}: refused: no {tip_source} samples (the fit needs the '
                               f'measured tip)')
    flips = flips_from_joints(d, joint_rotation_rad)
    speed = DEFAULT_SPEED_MPS
    if t.size == d.size and t.size > 2:
        dt, dd = np.diff(t), np.diff(d)
        moving = (dt > 0) & (dd > 1e-7)
        if np.any(moving):
            speed = float(np.median(dd[moving] / dt[moving]))
    d_max = float(np.nanmax(d))
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0.0) & (x <= d_max + 2e-3)
    dropped = int(x.size - np.count_nonzero(ok))
    x, y = x[ok], y[ok]
    order = np.argsort(x, kind='stable')
    x, y = x[order], y[order]
    start = ModelOptions().preinsert_m
    beyond = x[x > start]
    span = float(beyond[-1] - start) if beyond.size else 0.0
    if beyond.size < MIN_SAMPLES or span < min_span_m:
        raise CalibrationError(
            f'{name}: refused: too short: {beyond.size} {tip_source} samples over '
            f'{span * 1e3:.1f} mm beyond the {start * 1e3:g} mm pre-insertion; at least '
            f'{MIN_SAMPLES} over {min_span_m * 1e3:g} mm are needed to determine Ks (the '
            f"tissue's response length is about 20 mm)")
    return Insertion(name, x, y, tuple(flips), speed, dropped)


# -- the model of the data ---------------------------------------------------------------------
def _scales(params: NeedleParams, options: ModelOptions) -> dict[str, float]:
    return {'ks_n_m2': params.ks_n_m2, 'q_n': params.q_n, 'cs_ns_m2': max(params.cs_ns_m2, 1.0),
            'p_n': max(params.p_n, 1e-3), 'preinsert_m': options.preinsert_m}


def _bounds(name: str, scale: float, params: NeedleParams) -> tuple[float, float]:
    """Bounds in relative units (value / scale)."""
    if name == 'p_n':
        return 0.0, 0.9 * params.euler_load_n / scale
    if name == 'preinsert_m':
        return 1e-3 / scale, 0.03 / scale
    if name == 'cs_ns_m2':
        return 1e-3, 100.0
    return 0.05, 20.0


class _PathModel:
    """Predicted tip paths of insertions for parameter vectors, the Q = 1 paths cached."""

    def __init__(self, insertions: Sequence[Insertion], params: NeedleParams,
                 options: ModelOptions) -> None:
        self.insertions = list(insertions)
        self.params = params
        self.options = options
        self._cache: dict[tuple, list[np.ndarray]] = {}
        self._base: Optional[MechanicsModel] = None
        self.builds = 0

    def values(self, names: Sequence[str], x: np.ndarray, scales: Mapping[str, float]
               ) -> dict[str, float]:
        v = {n: getattr(self.params, n) for n in FIT_NAMES if n != 'preinsert_m'}
        v['preinsert_m'] = self.options.preinsert_m
        for n, xi in zip(names, x):
            v[n] = float(xi) * scales[n]
        return v

    def unit_paths(self, v: Mapping[str, float]) -> list[np.ndarray]:
        """Tip at every sample of every insertion for Q = 1 N (the path is linear in Q)."""
        key = tuple(round(v[n], 12) if n == 'preinsert_m' else float(f'{v[n]:.12g}')
                    for n in ('ks_n_m2', 'cs_ns_m2', 'p_n', 'preinsert_m'))
        got = self._cache.get(key)
        if got is not None:
            return got
        p = self.params.replace(ks_n_m2=v['ks_n_m2'], cs_ns_m2=v['cs_ns_m2'], p_n=v['p_n'],
                                q_n=1.0)
        opts = replace(self.options, preinsert_m=v['preinsert_m'])
        if self._base is None:
            self._base = MechanicsModel(p, opts)
            model = self._base
        else:
            model = self._base.with_tissue(p, opts)
        self.builds += 1
        out = []
        d0 = model.options.preinsert_m
        for ins in self.insertions:
            end = max(ins.depth_end_m, d0 + 2 * model.options.step_m)
            end = min(end, p.length_m)
            flips = [min(max(r, d0), end) for r in ins.flips_m if r < end]
            pred = model.predict(None, end, ins.speed_mps, flips)
            y = np.interp(ins.depth_m, pred.depth_m, pred.tip_m, left=0.0)
            out.append(np.where(ins.depth_m <= d0, 0.0, y))
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = out
        return out

    def paths(self, v: Mapping[str, float]) -> list[np.ndarray]:
        return [v['q_n'] * u for u in self.unit_paths(v)]


def model_values(params: NeedleParams, options: ModelOptions) -> dict[str, float]:
    """The fit's quantities of a model (Ks, Q, Cs, P, pre-insertion)."""
    v = {n: float(getattr(params, n)) for n in FIT_NAMES if n != 'preinsert_m'}
    v['preinsert_m'] = float(options.preinsert_m)
    return v


def predict_insertions(insertions: Sequence[Insertion], params: NeedleParams,
                       options: Optional[ModelOptions] = None) -> list[np.ndarray]:
    """The model's open-loop tip at every sample of every insertion [m]."""
    options = options if options is not None else ModelOptions()
    pm = _PathModel(insertions, params, options)
    return pm.paths(model_values(params, options))


# -- the result --------------------------------------------------------------------------------
@dataclass
class CalibrationResult:
    """
    A calibration (SI units).

    names : the fitted quantities; values : every quantity of the calibrated model (fitted or
    held); prior : the same of the prior (nominal) model; std : standard errors of the fitted
    ones; corr : (p, p) correlation matrix of the fitted ones; held : quantities requested but
    held at the prior, with why; rms_m : residual rms per insertion (calibrated), rms_prior_m
    (the prior model); median_abs_m : median |residual| per insertion; n_samples; wall_s;
    cpu_s : its CPU time (the machine is shared); builds : model builds; success, message :
    the optimiser's; identifiability : the relative standard errors and correlations had every
    quantity of FIT_NAMES been fitted (from the Jacobian at the solution).
    """

    names: tuple[str, ...]
    values: dict[str, float]
    prior: dict[str, float]
    std: dict[str, float]
    corr: np.ndarray
    held: dict[str, str]
    rms_m: list[float]
    rms_prior_m: list[float]
    insertions: list[str]
    median_abs_m: list[float]
    n_samples: int
    wall_s: float
    cpu_s: float
    builds: int
    success: bool
    message: str
    identifiability: dict[str, Any] = field(default_factory=dict)
    n_modes: int = 4
    reinit: str = 'paper'

    def params(self, base: Optional[NeedleParams] = None) -> NeedleParams:
        base = base if base is not None else NeedleParams()
        return base.replace(**{n: self.values[n] for n in FIT_NAMES if n != 'preinsert_m'})

    def options(self, base: Optional[ModelOptions] = None) -> ModelOptions:
        base = base if base is not None else ModelOptions()
        return replace(base, preinsert_m=self.values['preinsert_m'], n_modes=self.n_modes,
                       reinit=self.reinit)

    def rel_std(self, name: str) -> float:
        return self.std[name] / abs(self.values[name]) if self.values[name] else math.inf

    def report(self) -> str:
        """The printed report: estimates, standard errors, correlations, rms per insertion."""
        lines = [f'fitted {len(self.names)} parameters of the {self.n_modes}-mode model on '
                 f'{len(self.insertions)} insertions, {self.n_samples} tip samples, in '
                 f'{self.wall_s:.2f} s wall, {self.cpu_s:.2f} s CPU ({self.builds} model builds; '
                 f'{self.message})']
        lines.append(f'{"parameter":22} {"estimate":>11} {"std err":>10} {"rel":>7} '
                     f'{"prior":>11} {"ratio":>7}')
        for n in FIT_NAMES:
            v, p0 = self.values[n], self.prior[n]
            ratio = v / p0 if p0 else math.nan
            if n in self.names:
                lines.append(f'{LABELS[n]:22} {v:11.4g} {self.std[n]:10.3g} '
                             f'{100 * self.rel_std(n):6.1f}% {p0:11.4g} {ratio:7.3f}')
            else:
                why = self.held.get(n, 'not requested')
                lines.append(f'{LABELS[n]:22} {v:11.4g} {"held":>10} {"":>7} {p0:11.4g} '
                             f'{ratio:7.3f}  ({why})')
        if len(self.names) > 1:
            lines.append('correlation of the estimates:')
            lines.append(' ' * 14 + ''.join(f'{n:>12}' for n in self.names))
            for i, n in enumerate(self.names):
                lines.append(f'{n:14}' + ''.join(f'{self.corr[i, j]:12.3f}'
                                                 for j in range(len(self.names))))
        ident = self.identifiability
        if ident:
            lines.append('identifiability had all of them been fitted (relative std err; '
                         'largest |correlation| and with what):')
            for n in FIT_NAMES:
                se = ident['rel_std'].get(n, math.inf)
                c, other = ident['max_corr'].get(n, (math.nan, ''))
                lines.append(f'  {n:14} {100 * se:9.1f} %   {c:+.3f} {other}')
        lines.append(f'{"insertion":40} {"flips [mm]":>18} {"rms prior":>10} {"rms fit":>9} '
                     f'{"median |r|":>10}')
        for k, name in enumerate(self.insertions):
            fl = ident.get('flips', [()] * len(self.insertions))[k]
            fs = ' '.join(f'{f * 1e3:.1f}' for f in fl) or '-'
            lines.append(f'{_short(name, 40):40} {fs:>18} {self.rms_prior_m[k] * 1e3:8.3f}mm '
                         f'{self.rms_m[k] * 1e3:7.3f}mm {self.median_abs_m[k] * 1e3:8.3f}mm')
        return '\n'.join(lines)


def _pct(rel: float) -> str:
    """A relative standard error as a percentage (huge ones as '> 1000 %')."""
    return f'{100 * rel:.0f} %' if rel < 10.0 else '> 1000 %'


def _short(s: str, n: int) -> str:
    return s if len(s) <= n else '...' + s[-(n - 3):]


# -- the fit -----------------------------------------------------------------------------------
def fit(insertions: Sequence[Insertion], prior: Optional[NeedleParams] = None,
        options: Optional[ModelOptions] = None, names: Sequence[str] = REQUIRED,
        loss: str = 'soft_l1', f_scale_m: float = 2e-4, auto: bool = True,
        max_rel_se: float = 0.25, max_corr: float = 0.995,
        reinit: str = CALIBRATION_REINIT) -> CalibrationResult:
    """
    Fit the model's parameters ``names`` (of FIT_NAMES) to recorded insertions.

    Parameters
    ----------
    insertions : the data (``insertion_from_samples``).
    prior : the parameters the fit starts from and holds the others at (Table 1).
    options : the model's options (the pre-insertion is a fitted quantity).
    names : quantities to fit; Ks and Q always are.
    loss, f_scale_m : the robust loss of ``least_squares`` and its inlier scale [m].
    auto : hold a requested quantity other than Ks and Q at the prior when the data determine
        it worse than ``max_rel_se`` (relative standard error) or it is almost collinear with
        another (|corr| > ``max_corr``), then refit.
    reinit : the calibrated model's re-initialisation (``ModelOptions.reinit``; the fit itself
        predicts from the fresh start and does not use it).

    Raises CalibrationError when there are no insertions or Ks and Q are not determined.
    """
    if not insertions:
        raise CalibrationError('no insertion to calibrate on')
    if reinit not in REINITS:
        raise ValueError(f'reinit must be one of {REINITS}, got {reinit!r}')
    prior = prior if prior is not None else NeedleParams()
    options = options if options is not None else ModelOptions()
    unknown = [n for n in names if n not in FIT_NAMES]
    if unknown:
        raise CalibrationError(f'unknown parameter(s) {unknown}; known: {list(FIT_NAMES)}')
    want = [n for n in FIT_NAMES if n in set(names) | set(REQUIRED)]
    t0, c0 = time.perf_counter(), time.process_time()
    pm = _PathModel(insertions, prior, options)
    scales = _scales(prior, options)
    p0 = model_values(prior, options)
    y = np.concatenate([ins.tip_m for ins in insertions])
    held: dict[str, str] = {}
    x_warm = {n: p0[n] / scales[n] for n in FIT_NAMES}
    if auto and len(want) > len(REQUIRED):
        # screen: fit Ks and Q (cheap: Q costs no model build), then hold what the Jacobian
        # there says the data cannot determine at all (+-100 %: the residuals there still
        # hold the misfit of the others, so the 25 % rule is left to the full fit), before
        # the expensive fit of everything
        sol0 = _fit_only(pm, list(REQUIRED), scales, x_warm, y, loss, f_scale_m, prior)
        x_warm.update({n: float(xi) for n, xi in zip(REQUIRED, sol0.x)})
        x = np.array([x_warm[n] for n in want])
        r0 = _residuals(pm, want, x, scales, y)
        J = _jacobian(pm, want, x, scales, y, r0)
        for n, why in _screen(J, r0, want, loss, f_scale_m * 1e3, x, max(1.0, max_rel_se),
                              max_corr).items():
            held[n] = why
            want.remove(n)
    while True:
        sol, cov = _solve(pm, want, scales, x_warm, y, loss, f_scale_m, prior)
        x_warm.update({n: float(xi) for n, xi in zip(want, sol.x)})
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        rel = std / np.maximum(np.abs(sol.x), 1e-12)
        d = np.where(std > 0, std, 1.0)
        corr = cov / np.outer(d, d)
        drop = None
        if auto:
            worst = -1.0
            for i, n in enumerate(want):
                if n in REQUIRED:
                    continue
                others = [abs(corr[i, j]) for j in range(len(want)) if j != i]
                bad = rel[i] > max_rel_se or (others and max(others) > max_corr)
                if bad and rel[i] > worst:
                    worst, drop = rel[i], n
        if drop is None:
            break
        i = want.index(drop)
        held[drop] = (f'not determined by these data: +-{_pct(rel[i])}'
                      if rel[i] > max_rel_se else
                      f'collinear with another (|corr| {max(abs(corr[i, j]) for j in range(len(want)) if j != i):.3f})')  # noqa: E501
        want.remove(drop)
        x_warm[drop] = p0[drop] / scales[drop]
    for i, n in enumerate(want):
        if n in REQUIRED and rel[i] > max_rel_se:
            raise CalibrationError(
                f'refused: {n} is not determined by these insertions (relative std err '
                f'{100 * rel[i]:.0f} %): record deeper insertions, some with rotations')
    v = pm.values(want, sol.x, scales)
    fitted = pm.paths(v)
    nominal = pm.paths(p0)
    rms = [float(np.sqrt(np.mean((f - ins.tip_m) ** 2))) for f, ins in zip(fitted, insertions)]
    rms0 = [float(np.sqrt(np.mean((f - ins.tip_m) ** 2))) for f, ins in zip(nominal, insertions)]
    med = [float(np.median(np.abs(f - ins.tip_m))) for f, ins in zip(fitted, insertions)]
    ident = _identifiability(pm, scales, v, y, loss, f_scale_m)
    ident['flips'] = [ins.flips_m for ins in insertions]
    return CalibrationResult(
        names=tuple(want), values=v, prior=p0,
        std={n: float(s * scales[n]) for n, s in zip(want, std)},
        corr=corr, held=held, rms_m=rms, rms_prior_m=rms0,
        insertions=[ins.name for ins in insertions], median_abs_m=med, n_samples=int(y.size),
        wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0, builds=pm.builds,
        success=bool(sol.success),
        message=str(sol.message).rstrip('.'), identifiability=ident, n_modes=options.n_modes,
        reinit=reinit)


def _residuals(pm: _PathModel, names: Sequence[str], x: np.ndarray,
               scales: Mapping[str, float], y: np.ndarray) -> np.ndarray:
    v = pm.values(names, x, scales)
    return (np.concatenate(pm.paths(v)) - y) * 1e3  # mm


def _weights(r_mm: np.ndarray, loss: str, f_scale_mm: float) -> np.ndarray:
    """IRLS weights rho'(z) of the robust loss at residuals r (z = (r / f_scale)^2)."""
    z = (r_mm / f_scale_mm) ** 2
    if loss == 'linear':
        return np.ones_like(z)
    if loss == 'soft_l1':
        return 1.0 / np.sqrt(1.0 + z)
    if loss == 'huber':
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss == 'cauchy':
        return 1.0 / (1.0 + z)
    if loss == 'arctan':
        return 1.0 / (1.0 + z * z)
    raise CalibrationError(f'unknown loss {loss!r}')


def _jacobian(pm: _PathModel, names: Sequence[str], x: np.ndarray, scales: Mapping[str, float],
              y: np.ndarray, r0: np.ndarray, step: float = 1e-3) -> np.ndarray:
    J = np.empty((r0.size, len(names)))
    for i in range(len(names)):
        xp = x.copy()
        h = step * max(abs(x[i]), 1e-2)
        xp[i] += h
        J[:, i] = (_residuals(pm, names, xp, scales, y) - r0) / h
    return J


def _covariance(J: np.ndarray, r: np.ndarray, loss: str, f_scale_mm: float) -> np.ndarray:
    w = _weights(r, loss, f_scale_mm)
    n, p = J.shape
    s2 = float(np.sum(w * r * r)) / max(n - p, 1)
    JW = J * w[:, None]
    return np.linalg.pinv(J.T @ JW) * s2


def _screen(J: np.ndarray, r: np.ndarray, names: Sequence[str], loss: str, f_scale_mm: float,
            x: np.ndarray, max_rel_se: float, max_corr: float) -> dict[str, str]:
    """Quantities (not Ks, Q) to hold, worst first, from the Jacobian's columns (no builds)."""
    keep = list(range(len(names)))
    held: dict[str, str] = {}
    while True:
        cov = _covariance(J[:, keep], r, loss, f_scale_mm)
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        rel = std / np.maximum(np.abs(x[keep]), 1e-12)
        d = np.where(std > 0, std, 1.0)
        corr = cov / np.outer(d, d)
        worst, drop, why = -1.0, None, ''
        for i, k in enumerate(keep):
            if names[k] in REQUIRED:
                continue
            others = [abs(corr[i, j]) for j in range(len(keep)) if j != i]
            c = max(others) if others else 0.0
            if (rel[i] > max_rel_se or c > max_corr) and rel[i] > worst:
                worst, drop = rel[i], i
                why = (f'not determined by these data: +-{_pct(rel[i])}'
                       if rel[i] > max_rel_se else f'collinear with another (|corr| {c:.3f})')
        if drop is None:
            return held
        held[names[keep[drop]]] = why
        keep.pop(drop)


def _fit_only(pm: _PathModel, names: Sequence[str], scales: Mapping[str, float],
              x_warm: Mapping[str, float], y: np.ndarray, loss: str, f_scale_m: float,
              prior: NeedleParams) -> Any:
    lo, hi = zip(*(_bounds(n, scales[n], prior) for n in names))
    x0 = np.clip([x_warm[n] for n in names], np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    return least_squares(lambda x: _residuals(pm, names, x, scales, y), x0, bounds=(lo, hi),
                         loss=loss, f_scale=f_scale_m * 1e3, diff_step=1e-3, x_scale=1.0,
                         xtol=1e-4, ftol=1e-5, max_nfev=200)


def _solve(pm: _PathModel, names: Sequence[str], scales: Mapping[str, float],
           x_warm: Mapping[str, float], y: np.ndarray, loss: str, f_scale_m: float,
           prior: NeedleParams) -> tuple[Any, np.ndarray]:
    sol = _fit_only(pm, names, scales, x_warm, y, loss, f_scale_m, prior)
    J = _jacobian(pm, names, sol.x, scales, y, sol.fun)
    return sol, _covariance(J, sol.fun, loss, f_scale_m * 1e3)


def _identifiability(pm: _PathModel, scales: Mapping[str, float], v: Mapping[str, float],
                     y: np.ndarray, loss: str, f_scale_m: float) -> dict[str, Any]:
    """Relative standard errors and largest correlations had every FIT_NAMES been fitted."""
    x = np.array([v[n] / scales[n] for n in FIT_NAMES])
    r0 = _residuals(pm, FIT_NAMES, x, scales, y)
    J = _jacobian(pm, FIT_NAMES, x, scales, y, r0)
    cov = _covariance(J, r0, loss, f_scale_m * 1e3)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    d = np.where(std > 0, std, 1.0)
    corr = cov / np.outer(d, d)
    out_corr = {}
    for i, n in enumerate(FIT_NAMES):
        j = max((k for k in range(len(FIT_NAMES)) if k != i), key=lambda k: abs(corr[i, k]))
        out_corr[n] = (float(corr[i, j]), FIT_NAMES[j])
    return {'rel_std': {n: float(std[i] / abs(x[i])) for i, n in enumerate(FIT_NAMES)},
            'max_corr': out_corr, 'corr': corr.tolist(), 'names': list(FIT_NAMES)}


#: lookaheads of the prediction tube [mm] (scripts/calibrate_clearance.py's)
TUBE_LOOKAHEADS_MM = (1, 2, 3, 5, 7, 10, 15, 20, 30, 40, 60)


@dataclass(frozen=True)
class PredictionTube:
    """
    How wrong a model's prediction L ahead is on recorded insertions (``prediction_tube``).

    sigma0_m, sigma_per_m : the clearance tube (``needle_mpc.clearance.ClearanceConfig``) that
    covers the ``quantile`` of |error| at every lookahead with ``k`` standard deviations,
    k sqrt(sigma0^2 + (sigma_per_m L)^2) >= q(L); rows : per lookahead (L_mm, n, rms_mm, q_mm).
    """

    sigma0_m: float
    sigma_per_m: float
    k: float
    quantile: float
    rows: tuple[tuple[int, int, float, float], ...]


def prediction_tube(insertions: Sequence[Insertion], params: NeedleParams,
                    options: ModelOptions, k: float = 2.0, quantile: float = 0.99,
                    every_m: float = 2e-3) -> PredictionTube:
    """
    The clearance tube a model needs, from its predictions along recorded insertions.

    At tip samples about ``every_m`` apart, the model is re-initialised as the controller does
    (the measured tip, the measured tips so far as the cutting path, the bevel after the
    executed flips) and predicts up to 60 mm ahead with the flips executed there; the error at
    each lookahead L is the prediction minus the measured tip at d + L.  The tube is fitted as
    ``scripts/calibrate_clearance.py`` fits it to closed-loop runs: sigma0 from the
    lookaheads up to 3 mm, sigma_per_m the smallest growth that covers every L.  The measured
    tip's noise is in both the start and the reference, so the tube errs wide by about it.
    """
    model = MechanicsModel(params, options)
    errs: dict[int, list[float]] = {L: [] for L in TUBE_LOOKAHEADS_MM}
    d_first = options.preinsert_m + 2 * options.step_m
    for ins in insertions:
        x, y = ins.depth_m, ins.tip_m
        nxt = -math.inf
        for i in range(1, x.size):
            d0 = float(x[i])
            if d0 < nxt or d0 < d_first or d0 + 1e-3 > x[-1]:
                continue
            nxt = d0 + every_m
            end = min(d0 + TUBE_LOOKAHEADS_MM[-1] * 1e-3, float(x[-1]), params.length_m - 1e-9)
            sign = -1 if sum(1 for r in ins.flips_m if r <= d0) % 2 else 1
            state = model.initial_state(d0, float(y[i]), (x[:i + 1], y[:i + 1]), sign,
                                        ins.speed_mps, [r for r in ins.flips_m if r <= d0])
            pred = model.predict(state, end, ins.speed_mps,
                                 [r for r in ins.flips_m if d0 < r < end])
            for L in TUBE_LOOKAHEADS_MM:
                d = d0 + L * 1e-3
                if d <= end:
                    errs[L].append(float(np.interp(d, pred.depth_m, pred.tip_m)
                                         - np.interp(d, x, y)))
    rows = []
    for L in TUBE_LOOKAHEADS_MM:
        if errs[L]:
            a = np.abs(np.asarray(errs[L]))
            rows.append((L, int(a.size), float(np.sqrt(np.mean(a * a))),
                         float(np.quantile(a, quantile))))
    near = [q for L, _, _, q in rows if L <= 3]
    if not near:
        raise CalibrationError('refused: the insertions are too short for a prediction tube')
    sigma0 = max(near) / k
    growth = 0.0
    for L, _, _, q in rows:
        need = (q / k) ** 2 - sigma0 ** 2
        if need > 0.0:
            growth = max(growth, math.sqrt(need) / (L * 1e-3))
    return PredictionTube(sigma0, growth, k, quantile, tuple(rows))


def leave_one_out(insertions: Sequence[Insertion], prior: Optional[NeedleParams] = None,
                  options: Optional[ModelOptions] = None, **kw: Any) -> list[dict[str, float]]:
    """
    Leave-one-insertion-out prediction error: fit on the others, predict the one left out.

    Returns per insertion ``{'name', 'rms_nominal_m', 'rms_calibrated_m'}`` (the open-loop
    prediction of the whole insertion from the fresh start, every sample).
    """
    prior = prior if prior is not None else NeedleParams()
    options = options if options is not None else ModelOptions()
    out = []
    for i, ins in enumerate(insertions):
        rest = [o for k, o in enumerate(insertions) if k != i]
        if not rest:
            break
        try:
            res = fit(rest, prior, options, **kw)
        except CalibrationError as exc:
            out.append({'name': ins.name, 'rms_nominal_m': math.nan,
                        'rms_calibrated_m': math.nan, 'error': str(exc)})
            continue
        yc = predict_insertions([ins], res.params(prior), res.options(options))[0]
        yn = predict_insertions([ins], prior, options)[0]
        out.append({'name': ins.name,
                    'rms_nominal_m': float(np.sqrt(np.mean((yn - ins.tip_m) ** 2))),
                    'rms_calibrated_m': float(np.sqrt(np.mean((yc - ins.tip_m) ** 2)))})
    return out


# -- the params file ---------------------------------------------------------------------------
def params_file_text(result: CalibrationResult, header: str = '',
                     tube: Optional[PredictionTube] = None) -> str:
    """
    A ROS 2 params file (``/**`` section) with the calibrated model's parameters.

    With ``tube``: an ``nmpc`` section with the clearance tube sized for this model
    (``clearance_sigma0_m``, ``clearance_sigma_per_m``).
    """
    values: dict[str, Any] = {PARAM_NAMES[n]: float(f'{result.values[n]:.6g}')
                              for n in FIT_NAMES}
    values[MODES_PARAM] = int(result.n_modes)
    values[REINIT_PARAM] = str(result.reinit)
    lines = ['# needle_calibrate: the mechanics model fitted to recorded insertions',
             '# (docs/needle_model.md, "Calibrating the model").  ROS 2 params file: the',
             '# predictor and nmpc nodes load it with --params-file, the evaluation with',
             '# --model-params.  Fitted: ' + ', '.join(result.names) + '; held: '
             + (', '.join(f'{n} ({w})' for n, w in result.held.items()) or 'none') + '.']
    for n in result.names:
        lines.append(f'#   {n}: {result.values[n]:.6g} +- {result.std[n]:.3g}')
    lines.append('#   insertions: ' + ', '.join(result.insertions))
    if header:
        lines.extend('# ' + h for h in header.splitlines())
    doc: dict[str, Any] = {'/**': {'ros__parameters': values}}
    if tube is not None:
        lines.append(f"#   clearance tube from the calibrated model's predictions along these "
                     f'insertions (q{100 * tube.quantile:g}, k = {tube.k:g})')
        doc['nmpc'] = {'ros__parameters': tube_params(tube)}
    return '\n'.join(lines) + '\n' + yaml.safe_dump(doc, sort_keys=False)


# the nmpc's clearance parameters a prediction tube sets (needle_mpc.clearance's names)
TUBE_PARAMS = ('clearance_sigma0_m', 'clearance_sigma_per_m')


def tube_params(tube: PredictionTube) -> dict[str, float]:
    """The nmpc's clearance parameters of a prediction tube."""
    return dict(zip(TUBE_PARAMS, (float(f'{tube.sigma0_m:.4g}'),
                                  float(f'{tube.sigma_per_m:.4g}'))))


def write_params_file(result: CalibrationResult, path: str, header: str = '',
                      tube: Optional[PredictionTube] = None) -> None:
    with open(path, 'w', encoding='utf-8') as fh:
        fh.write(params_file_text(result, header, tube))


def apply_values(values: Mapping[str, Any], params: Optional[NeedleParams] = None,
                 options: Optional[ModelOptions] = None) -> tuple[NeedleParams, ModelOptions]:
    """
    The model with the ``model_*`` ROS parameters of ``values`` applied (negative: unchanged).

    Raises ValueError naming a value that is not a number or makes the parameters invalid.
    """
    params = params if params is not None else NeedleParams()
    options = options if options is not None else ModelOptions()
    change: dict[str, float] = {}
    pre = None
    if MODES_PARAM in values:
        m = values[MODES_PARAM]
        if isinstance(m, bool) or not isinstance(m, int) or not (m < 0 or 1 <= m <= 24):
            raise ValueError(f'{MODES_PARAM} must be an integer in [1, 24] (or -1), got {m!r}')
        if m > 0:
            options = replace(options, n_modes=int(m))
    if values.get(REINIT_PARAM, ''):
        r = values[REINIT_PARAM]
        if r not in REINITS:
            raise ValueError(f"{REINIT_PARAM} must be one of {REINITS} (or ''), got {r!r}")
        options = replace(options, reinit=r)
    for n, key in PARAM_NAMES.items():
        if key not in values:
            continue
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f'{key} must be a finite number, got {v!r}')
        if v < 0:
            continue
        if n == 'preinsert_m':
            pre = float(v)
        else:
            change[n] = float(v)
    params = params.replace(**change) if change else params
    if pre is not None:
        options = replace(options, preinsert_m=pre)
    return params, options


def params_file_values(path: str, names: Sequence[str], nodes: Sequence[str]) -> dict[str, Any]:
    """
    The parameters ``names`` of a params file's ``/**`` section and its ``nodes``' sections.

    A section is a node's when its key ends in the node's name.  The values are applied in
    file order, as a node started with ``--params-file`` takes them.  Raises ValueError with
    the path for a file that is not a mapping of node sections.
    """
    with open(path, encoding='utf-8') as fh:
        doc = yaml.safe_load(fh) or {}
    if not isinstance(doc, Mapping):
        raise ValueError(f'{path}: a params file must be a mapping of node sections')
    wanted = set(names)
    found: dict[str, Any] = {}
    for key, section in doc.items():
        if key != '/**' and not str(key).endswith(tuple(nodes)):
            continue
        rp = section.get('ros__parameters', {}) if isinstance(section, Mapping) else {}
        found.update({k: v for k, v in (rp or {}).items() if k in wanted})
    return found


def load_params_file(path: str, params: Optional[NeedleParams] = None,
                     options: Optional[ModelOptions] = None
                     ) -> tuple[NeedleParams, ModelOptions]:
    """
    The model of a params file written by ``write_params_file`` (any section's ``model_*``).

    Sections are applied in file order (``/**`` first as written, then ``nmpc``/``predictor``).
    Raises ValueError with the path for a file without any ``model_*`` parameter.
    """
    found = params_file_values(path, (*PARAM_NAMES.values(), MODES_PARAM, REINIT_PARAM),
                               ('nmpc', 'predictor'))
    if not found:
        raise ValueError(f'{path}: no model parameter ({", ".join(PARAM_NAMES.values())}) '
                         f'in a /**, nmpc or predictor section')
    try:
        return apply_values(found, params, options)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from exc


__all__ = ['apply_values', 'CalibrationError', 'CalibrationResult', 'fit', 'FIT_NAMES',
           'flips_from_joints', 'Insertion', 'insertion_from_samples', 'leave_one_out',
           'load_params_file', 'model_values', 'MODES_PARAM', 'PARAM_NAMES', 'params_file_text',
           'params_file_values', 'TUBE_PARAMS',
           'predict_insertions', 'prediction_tube', 'PredictionTube', 'REINIT_PARAM',
           'REQUIRED', 'tube_params', 'write_params_file']
