"""
Online adaptation of the model's bevel-force (curvature) scale from the tracked tip history.

The uncertain parameter is theta = Q_true / Q_model, the scale of the bevel's lateral cutting
force, which sets the needle's curvature in tissue (with Ks the parameter the paper's Table 1
identifies per tissue; over an insertion their effects on the tip path are nearly collinear,
so one scale stands for both).  The estimate uses an exact property of the mechanics model:
from the fresh start (the straight 5 mm pre-insertion, at rest) every force scales with Q, so
the predicted tip path with the executed flips is linear in theta,

    y(d; theta) = theta y_nominal(d),

``y_nominal`` the nominal model's open-loop prediction of the insertion so far with the flips
the robot executed.  (A re-initialised prediction would be affine in theta too, but its start
transient biases a short window by about 10 % even on the model itself; the open-loop
prediction has no such transient.)  So the tracked history is a linear measurement of theta:
weighted least squares with a Gaussian prior N(1, ``prior_std``^2) and exponential forgetting
over ``forget_m`` of depth (the tissue changes along the path), recomputed when the tip has
advanced by ``step_m``.

Safety, so that bad data never move the controller:

- samples that are not finite, lie beyond a gap longer than ``max_gap_m`` before the newest
  sample (a lost track: the history after it restarts the window), or belong to a frozen run
  (the same tip repeated over ``frozen_m`` of insertion) are not used, counted by reason;
- the estimate is clipped to [``lo``, ``hi``];
- ``max_outliers`` updates in a row whose new samples deviate from the current estimate's
  prediction by more than ``outlier_sigma`` standard deviations (the data contradict the
  model) restart the estimate from the prior, using only the data after that point;
- the controller uses the estimate only while its standard deviation is below ``use_std``
  (the data support it), else the nominal model (theta = 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Optional, Sequence

import numpy as np

from needle_model.mechanics import MechanicsModel

REASONS = ('non-finite', 'gap', 'frozen', 'uninformative', 'short')  # skipped-data counters
ESTIMATE_LABELS = ('theta', 'std', 'used_theta', 'windows', 'resets', 'skipped')  # as_array


@dataclass(frozen=True)
class AdaptationConfig:
    """
    Settings of ``CurvatureEstimator`` (SI units).

    step_m : re-estimate every this much of tip depth; min_depth_m : samples from this depth
    on; forget_m : depth scale of the exponential forgetting; prior_std : prior std of theta;
    noise_m : std of a tracked tip sample (inflated for the filtered, correlated path);
    lo, hi : bounds of theta; use_std : the controller uses theta only below this std;
    outlier_sigma, max_outliers : the restart rule; max_gap_m : a longer gap between samples
    is a lost track; frozen_m : a tip repeated over this much depth is frozen;
    min_sensitivity_m : least informative prediction (rms); quantum : theta is rounded to
    this for the controller's model cache.
    """

    step_m: float = 0.005
    min_depth_m: float = 0.01
    forget_m: float = 0.05
    prior_std: float = 0.2
    noise_m: float = 3e-4
    lo: float = 0.5
    hi: float = 2.0
    use_std: float = 0.08
    outlier_sigma: float = 5.0
    max_outliers: int = 3
    max_gap_m: float = 0.004
    frozen_m: float = 0.003
    min_sensitivity_m: float = 2e-5
    quantum: float = 0.01

    def __post_init__(self) -> None:
        for name in ('step_m', 'forget_m', 'prior_std', 'noise_m', 'use_std', 'outlier_sigma',
                     'max_gap_m', 'frozen_m', 'min_sensitivity_m', 'quantum', 'lo'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'AdaptationConfig.{name} must be finite and > 0, got {v}')
        for name in ('min_depth_m',):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'AdaptationConfig.{name} must be finite and >= 0, got {v}')
        if not (math.isfinite(self.hi) and self.lo < 1.0 < self.hi):
            raise ValueError(f'AdaptationConfig needs lo < 1 < hi, got {self.lo}, {self.hi}')
        if int(self.max_outliers) != self.max_outliers or self.max_outliers < 1:
            raise ValueError(f'AdaptationConfig.max_outliers must be an integer >= 1, '
                             f'got {self.max_outliers}')


@dataclass(frozen=True)
class Estimate:
    """theta, its std, the theta the controller uses, windows used, resets, skips by reason."""

    theta: float
    std: float
    used_theta: float
    windows: int
    resets: int
    skipped: dict = field(default_factory=dict)

    def as_array(self) -> list[float]:
        """[theta, std, used theta, windows, resets, skipped total] (the topic's layout)."""
        return [self.theta, self.std, self.used_theta, float(self.windows), float(self.resets),
                float(sum(self.skipped.values()))]


class CurvatureEstimator:
    """
    The Kalman filter on theta (module doc), fed with the controller's measurements.

    Parameters
    ----------
    model : the controller's nominal mechanics model (its Q is theta = 1).
    config : AdaptationConfig.
    """

    def __init__(self, model: MechanicsModel, config: Optional[AdaptationConfig] = None,
                 speed_mps: float = 0.002) -> None:
        self.model = model
        self.config = config if config is not None else AdaptationConfig()
        self.speed = float(speed_mps)
        self.reset()
        self.resets = 0
        self.skipped = {r: 0 for r in REASONS}
        self._models: dict[float, MechanicsModel] = {}

    def reset(self) -> None:
        """Back to the prior (theta = 1) for a new insertion."""
        self._prior()
        self._next_depth = self.config.min_depth_m
        self._restart_m = -math.inf
        self._last_gap = -math.inf
        self._last_newest = -math.inf
        self._seen = 0
        self._frozen_seen = 0

    # -- the estimate ----------------------------------------------------------------------
    @property
    def theta(self) -> float:
        return 1.0 + self.phi

    @property
    def std(self) -> float:
        return math.sqrt(self.var)

    @property
    def used_theta(self) -> float:
        """Theta for the controller: the estimate while supported, else 1 (nominal)."""
        if self.std >= self.config.use_std:
            return 1.0
        q = self.config.quantum
        return round(self.theta / q) * q

    def estimate(self) -> Estimate:
        return Estimate(self.theta, self.std, self.used_theta, self.windows, self.resets,
                        dict(self.skipped))

    def controller_model(self) -> MechanicsModel:
        """The nominal model with Q scaled by ``used_theta`` (cached per rounded theta)."""
        theta = self.used_theta
        if theta == 1.0:
            return self.model
        if theta not in self._models:
            if len(self._models) > 16:
                self._models.clear()
            self._models[theta] = self.model.with_bevel_force_scale(theta)
        return self._models[theta]

    # -- updates -----------------------------------------------------------------------------
    def update(self, history: Optional[tuple[np.ndarray, np.ndarray]],
               executed_flips_m: Sequence[float]) -> bool:
        """
        Re-estimate from the tracked history (tip depths, deflections) and the executed flips.

        Does nothing until the newest sample is ``step_m`` beyond the last update.  Returns
        whether the estimate was updated.
        """
        if history is None:
            return False
        d = np.asarray(history[0], dtype=float).ravel()
        y = np.asarray(history[1], dtype=float).ravel()
        cfg = self.config
        if d.size != y.size or d.size < 3:
            return False
        ok = np.isfinite(d) & np.isfinite(y)
        bad = int(np.count_nonzero(~ok[self._seen:])) if self._seen < d.size else 0
        self.skipped['non-finite'] += bad
        self._seen = d.size
        keep = ok & (d >= cfg.min_depth_m)
        d, y = d[keep], y[keep]
        if d.size < 3:
            return False
        order = np.argsort(d, kind='stable')
        d, y = d[order], y[order]
        newest = float(d[-1])
        if newest < self._next_depth - 1e-12:
            return False
        self._next_depth = newest + cfg.step_m
        # a lost track: only the samples after the last gap, and after a restart
        gaps = np.flatnonzero(np.diff(d) > cfg.max_gap_m)
        first = max(float(d[gaps[-1] + 1]) if gaps.size else -math.inf, self._restart_m)
        if gaps.size and float(d[gaps[-1] + 1]) > self._last_gap:
            self._last_gap = float(d[gaps[-1] + 1])
            self.skipped['gap'] += 1
        use = (d >= first) & ~self._frozen(d, y)
        if np.count_nonzero(use) < 3:
            self.skipped['short'] += 1
            return False
        try:
            pred = self.model.predict(None, newest, self.speed,
                                      [r for r in executed_flips_m if r <= newest])
        except ValueError:
            self.skipped['short'] += 1
            return False
        g = np.interp(d[use], np.asarray(pred.depth_m), np.asarray(pred.tip_m))
        z = y[use]
        if np.sqrt(np.mean(g * g)) < cfg.min_sensitivity_m:
            self.skipped['uninformative'] += 1
            return False
        # the new samples against the current estimate: the outlier rule
        new = d[use] > self._last_newest
        self._last_newest = newest
        r = cfg.noise_m ** 2
        if np.any(new) and self.windows:
            resid = z[new] - self.theta * g[new]
            sd = math.sqrt(r / np.count_nonzero(new) + (self.std * float(np.mean(
                np.abs(g[new])))) ** 2)
            if abs(float(np.mean(resid))) > cfg.outlier_sigma * sd:
                self.outliers += 1
                if self.outliers >= cfg.max_outliers:
                    self.resets += 1
                    self._restart(newest)
                return False
        self.outliers = 0
        w = np.exp(-(newest - d[use]) / cfg.forget_m)
        info = float(np.sum(w * g * g)) / r
        prior = 1.0 / cfg.prior_std ** 2
        var = 1.0 / (prior + info)
        phi = var * float(np.sum(w * g * (z - g))) / r
        self.phi = min(max(phi, cfg.lo - 1.0), cfg.hi - 1.0)
        self.var = var
        self.windows += 1
        return True

    def _frozen(self, d: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Mask of samples in runs of one repeated tip spanning ``frozen_m`` of depth."""
        mask = np.zeros(d.size, dtype=bool)
        k = 0
        while k < d.size:
            j = k
            while j + 1 < d.size and y[j + 1] == y[k]:
                j += 1
            if j > k and d[j] - d[k] >= self.config.frozen_m:
                mask[k:j + 1] = True
            k = j + 1
        n = int(np.count_nonzero(mask))
        if n > self._frozen_seen:
            self.skipped['frozen'] += n - self._frozen_seen
            self._frozen_seen = n
        return mask

    def _prior(self) -> None:
        """The estimate back to the prior (the data already seen stay counted)."""
        self.phi = 0.0  # theta - 1
        self.var = self.config.prior_std ** 2
        self.windows = 0
        self.outliers = 0

    def _restart(self, depth_m: float) -> None:
        """Back to the prior, using only the data beyond ``depth_m`` from now on."""
        self._prior()
        self._restart_m = depth_m


__all__ = ['AdaptationConfig', 'CurvatureEstimator', 'Estimate', 'ESTIMATE_LABELS', 'REASONS']
