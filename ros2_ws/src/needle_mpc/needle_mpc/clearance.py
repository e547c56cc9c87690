"""
The obstacle clearance that must hold on the true tip, and where the insertion must stop if not.

The NMPC's obstacle constraint (``ProblemConfig.obstacle_margin_m``) shapes the plan; it does not
by itself say how close the *true* tip will pass: the prediction it is evaluated on comes from a
tracked tip (noise) through a model that is not the tissue (plant effects, parameter spread).
This module checks every decision against the clearance that must hold, ``required_m`` from the
obstacle's boundary, widened by how far the prediction can be wrong that far ahead:

    distance(tip(x), centre) >= radius + required_m + k * sigma(x - x_meas),
    sigma(L) = sqrt(sigma0^2 + (sigma_per_m * L)^2 + (theta_std * |dy/dtheta|(L))^2)

``sigma(L)`` is the standard deviation of the model's tip prediction ``L`` metres beyond the
measured tip: ``sigma0`` the tip measurement's, ``sigma_per_m`` the growth per metre of
lookahead (measured by ``scripts/calibrate_clearance.py`` on calibration seeds and written into
``DEFAULT_SIGMA_PER_M``; the evaluation runs on other seeds), and, with the online adaptation,
the bevel-force scale's remaining uncertainty times the path's sensitivity to it.

The check runs on the path predicted from the *measurement* (the tracked tip, the executed and
committed flips, then the new plan), so the nearer the needle gets the shorter the lookahead
and the sharper the check.  It covers the path from the needle's depth now on: the stretch
between the measured tip (the image plane lags the tip) and the tip is already cut, and a stop
cannot change it.  Where the predicted path first enters the widened disc the
insertion must stop (less ``stop_buffer_m`` for the stage's stopping distance): that depth is
the decision's ``depth_limit_m`` (``inf``: the plan clears).  The nmpc node publishes it on
``mpc/depth_limit`` and the robot driver holds the insertion there; the in-process evaluation
applies the same limit.  A limit at the current depth or before it means stop at once.
"""

from dataclasses import dataclass, fields, replace
import math
from typing import Mapping, Optional

import numpy as np

from .trajectories import Obstacle

# Prediction-error growth: std of (predicted - true) tip per metre of lookahead from the
# measured tip.  The q99 fit of scripts/calibrate_clearance.py on the independent plant, tip
# sensing, nmpc with the 8-mode model, obstacle scenario, tuning seeds 0-19 (docs/evaluation.md,
# "Issue 29, session 5"); it was 0.14 mm / 0.020 for the 4-mode model.
DEFAULT_SIGMA_PER_M = 0.0136
DEFAULT_SIGMA0_M = 8.9e-5
DEFAULT_PLAN_K = 2.0
# the plan's tube stops widening 3 mm ahead (the near field, where the up-flip beside the
# obstacle is decided) and narrows beyond it by the far prediction's mean error away from the
# obstacle, so the first flip aims at the clearance the needle will have; the check is unchanged
DEFAULT_PLAN_CAP_M = 0.003
DEFAULT_PLAN_RELIEF_PER_M = 0.006
DEFAULT_PLAN_RELIEF_MAX_M = 1.5e-4


@dataclass(frozen=True)
class ClearanceConfig:
    """
    The clearance to hold and the prediction uncertainty it is widened by (SI units).

    required_m : true clearance from the obstacle's boundary to keep [m] (the 1.0 mm goal).
    sigma0_m : std of the prediction at zero lookahead (the tip measurement) [m].
    sigma_per_m : std growth per metre of lookahead [m/m].
    k : the number of standard deviations the check widens by (2: about 97.7 % one-sided for
        a Gaussian).
    plan_k : the number the planner's constraint widens by (>= k: the tube the plan keeps is
        wider than the one the check holds it to, so the prediction may move by the
        difference as the needle approaches before the insertion has to stop).
    plan_cap_m : the planner's tube stops widening at this lookahead [m]: beyond it later
        decisions can still correct the path (a flip moves the tip about kappa D^2 within
        D), so widening the plan for it only costs accuracy.
    stop_buffer_m : the insertion stops this far before the first violating depth [m].
    stop_on_growth : the stop's widening counts only the uncertainty the prediction adds
        beyond the needle's depth now, k sqrt(sigma(L)^2 - sigma(L_now)^2) (given
        ``from_depth_m``): where the tip already is, is as uncertain whether the needle stops
        or not, so that part cannot justify a stop (it stopped needles beside the obstacle
        with 1.2-1.3 mm of true clearance); the planning tube still counts all of it.
    escape_within_m : when a decision's depth limit is closer than this ahead of the needle,
        the controller first re-plans with the check's own tube as the constraint (the
        escape plan) and takes it if it keeps the clearance (or moves the limit deeper); the
        stop stays for when no plan does [m].
    limit_from_apply : the controller checks, and limits, the path from the decision's
        application depth d_a = depth + V t_max on (True), not from the needle's depth now: a
        decision's plan and its limit reach the robot within the time offset, by d_a, so a
        limit in [depth, d_a] arrives behind the needle and stops it at once, beside the
        obstacle it has already passed, for a stretch no decision can change any more; that
        stretch was the previous decision's to limit (it checked from its own d_a, this
        decision's depth when the period is t_max).  False: from the depth now (sessions 3-10).
    plan_relief_per_m, plan_relief_max_m : beyond ``plan_cap_m`` the planner's constraint
        narrows by ``plan_relief_per_m`` per metre of further lookahead, at most
        ``plan_relief_max_m`` and never below ``required_m``: the mean error of the far
        prediction away from the obstacle (the model over-bends after a flip, so its far
        path errs on the safe side), so the plan aims at the clearance the needle will
        have on average; the check and its stop are unchanged [m/m, m].
    """

    required_m: float = 1e-3
    sigma0_m: float = DEFAULT_SIGMA0_M
    sigma_per_m: float = DEFAULT_SIGMA_PER_M
    k: float = 2.0
    plan_k: float = DEFAULT_PLAN_K
    plan_cap_m: float = DEFAULT_PLAN_CAP_M
    stop_buffer_m: float = 5e-4
    stop_on_growth: bool = True
    escape_within_m: float = 6e-3
    limit_from_apply: bool = True
    plan_relief_per_m: float = DEFAULT_PLAN_RELIEF_PER_M
    plan_relief_max_m: float = DEFAULT_PLAN_RELIEF_MAX_M

    def __post_init__(self) -> None:
        if self.plan_k < self.k:
            raise ValueError(f'ClearanceConfig.plan_k ({self.plan_k}) must be >= k ({self.k})')
        for name in ('required_m', 'sigma0_m', 'sigma_per_m', 'k', 'plan_k', 'plan_cap_m',
                     'stop_buffer_m', 'escape_within_m', 'plan_relief_per_m',
                     'plan_relief_max_m'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0.0:
                raise ValueError(f'ClearanceConfig.{name} must be a finite number >= 0, '
                                 f'got {v!r}')

    def keep_out(self, lookahead_m: np.ndarray) -> np.ndarray:
        """The clearance the check needs at lookaheads ``L``: required + k sigma(L) [m]."""
        return self.required_m + self.k * self.sigma(lookahead_m)

    def plan_keep_out(self, lookahead_m: np.ndarray) -> np.ndarray:
        """
        The planner's constraint [m]: required + plan_k sigma(min(L, plan_cap_m)).

        Beyond plan_cap_m it is narrowed by the relief (at most plan_relief_max_m, never below
        required_m).
        """
        L = np.asarray(lookahead_m, dtype=float)
        out = self.required_m + self.plan_k * self.sigma(np.minimum(L, self.plan_cap_m))
        if self.plan_relief_per_m > 0.0 and self.plan_relief_max_m > 0.0:
            relief = np.minimum(self.plan_relief_per_m * np.maximum(L - self.plan_cap_m, 0.0),
                                self.plan_relief_max_m)
            out = np.maximum(out - relief, self.required_m)
        return out

    def sigma(self, lookahead_m: np.ndarray, extra_m: Optional[np.ndarray] = None
              ) -> np.ndarray:
        """
        The prediction's std [m] at lookaheads ``L`` [m] (negative L count as 0).

        ``extra_m`` adds in quadrature (e.g. the adaptation's share).
        """
        L = np.maximum(np.asarray(lookahead_m, dtype=float), 0.0)
        var = self.sigma0_m ** 2 + (self.sigma_per_m * L) ** 2
        if extra_m is not None:
            var = var + np.asarray(extra_m, dtype=float) ** 2
        return np.sqrt(var)


# The tube of each sensing chain the evaluation and the scenario files steer with
# (``chain_tube``).  The tip chain keeps the defaults above (at a 1.0 s period; at 0.5 s its
# own k, ``PERIOD_TUBES`` below).  The ultrasound chain's is its own
# calibration (session 11): ``scripts/calibrate_clearance.py --sensing ultrasound --period 0.5
# --adaptation`` on calibration seeds 0-19 fitted sigma0 0.0729 mm and growth 0.0137 (the tip
# chain's q99 near-field error is 0.18 mm, the tracker's 0.15 mm), and its closed-loop k
# (``--closed-loop``: the least k whose insertions on those seeds keep the required clearance
# plus ``CLOSED_LOOP_RESERVE_M`` with none stopped) is 1.25: the least true clearance there
# was 1.057 mm with k = 1 and 1.089 mm with 1.25.  The reserve is 0.06 mm because a 50-seed
# batch's tail fell 0.056 mm below the 20 calibration seeds' least (k = 1: 1.057 mm there,
# 1.0009 mm on evaluation seeds 1090100-1090149); with 0.03 mm the rule chose k = 1.  The tip
# chain's seed 3 ends at 0.987 mm with any k <= 1.75 and at 1.048 mm with 2
# (docs/evaluation.md, "Issue 29, session 11").  The graph's obstacle scenario (an ultrasound
# chain) sets the same values.  A new chain (an image source, a sensor) runs its own
# calibration: these are this simulator's.
CLOSED_LOOP_RESERVE_M = 6e-5
ULTRASOUND_TUBE = ClearanceConfig(sigma0_m=7.29e-5, sigma_per_m=0.0137, k=1.25, plan_k=1.25)
CHAIN_TUBES: dict[str, ClearanceConfig] = {'tip': ClearanceConfig(),
                                           'ultrasound': ULTRASOUND_TUBE}
# A chain's tube at a controller period of its own (sensing, period [s]) -> tube, where the
# closed-loop calibration at that period chose another k; any other period takes
# ``CHAIN_TUBES``.  The tip chain at the nmpc's default period, 0.5 s (a tip sample and a
# decision every 1 mm; session 12): ``calibrate_clearance.py --seed 0 --runs 20 --sensing tip
# --period 0.5 --adaptation --closed-loop 1.0 1.25 1.5 2.0`` kept at least 1.086 mm with k = 1,
# 1.25 and 1.5 (1.147 mm with 2), none stopped, so k = 1; at 1.0 s the same rule keeps k = 2
# (seed 3: 0.987 mm with any k <= 1.75; the decision that commits the jog's flip is up to 2 mm
# before it there, 1 mm at 0.5 s).  Its sigma stays the tip chain's (the open-loop fit at
# 0.5 s: sigma0 0.0815 mm, growth 0.0152).  Untouched seeds 1100200-1100249, 1100300-1100349
# and 1100500-1100549: docs/evaluation.md, "Issue 29, session 12".
TIP_TUBE_05 = ClearanceConfig(k=1.0, plan_k=1.0)
PERIOD_TUBES: dict[tuple[str, float], ClearanceConfig] = {('tip', 0.5): TIP_TUBE_05}
#: the period a chain's tube is looked up at when none is given: the nmpc node's default
DEFAULT_TUBE_PERIOD_S = 0.5


def chain_tube(sensing: str, period_s: Optional[float] = None) -> ClearanceConfig:
    """
    The calibrated tube of a sensing chain, 'tip' or 'ultrasound', at a controller period.

    ``PERIOD_TUBES`` where the chain has one at ``period_s`` [s] (None: the nmpc's default
    0.5 s), else ``CHAIN_TUBES``.
    """
    if sensing not in CHAIN_TUBES:
        raise ValueError(f'no calibrated clearance tube for sensing {sensing!r}; known: '
                         f'{", ".join(sorted(CHAIN_TUBES))}')
    period = DEFAULT_TUBE_PERIOD_S if period_s is None else float(period_s)
    for (name, at), tube in PERIOD_TUBES.items():
        if name == sensing and abs(period - at) < 1e-9:
            return tube
    return CHAIN_TUBES[sensing]


# the nmpc node's ROS parameter of each ClearanceConfig field (``clearance_`` + the field's name;
# the node declares them all, tests/needle_mpc/test_clearance.py), so that a params file or a
# command line names the tube as the node does
CLEARANCE_PARAMS: dict[str, str] = {f'clearance_{f.name}': f.name
                                    for f in fields(ClearanceConfig)}

# the nmpc node's clearance parameters: name -> (description, lo, hi, units); the node declares
# them from here and ``clearance_from_params`` holds a value to the same range, so the
# evaluation (``--clearance-param``, a params file) refuses what the node refuses
CLEARANCE_DECLARATIONS: dict[str, tuple[str, Optional[float], Optional[float], str]] = {
    'clearance_required_m': (
        'clearance from the obstacle boundary the true tip must keep',
        0.0, 0.01, 'm'),
    'clearance_sigma0_m': (
        'std of the tip prediction at zero lookahead (the tip measurement)',
        0.0, 0.005, 'm'),
    'clearance_sigma_per_m': (
        'std growth of the tip prediction per metre of lookahead '
        '(scripts/calibrate_clearance.py)',
        0.0, 0.5, 'm/m'),
    'clearance_k': (
        'standard deviations the checked clearance is widened by',
        0.0, 10.0, ''),
    'clearance_plan_k': (
        "standard deviations the planner's constraint is widened by (>= clearance_k)",
        0.0, 10.0, ''),
    'clearance_plan_cap_m': (
        "lookahead beyond which the planner's tube stops widening",
        0.0, 0.2, 'm'),
    'clearance_stop_buffer_m': (
        'the insertion stops this far before the first depth that violates the widened '
        'clearance',
        0.0, 0.01, 'm'),
    'clearance_stop_on_growth': (
        "the stop's widening counts only the uncertainty added beyond the needle's depth "
        'now (false: the whole tube)',
        None, None, ''),
    'clearance_limit_from_apply': (
        "the check and its depth limit start at the decision's application depth "
        'd_a = depth + V t_max, where its plan and limit take effect (false: at the depth now)',
        None, None, ''),
    'clearance_escape_within_m': (
        'a depth limit closer than this ahead of the needle is first answered by '
        "re-planning with the check's own tube (the escape plan); 0: never",
        0.0, 0.05, 'm'),
    'clearance_plan_relief_per_m': (
        "the planner's constraint narrows by this per metre of lookahead beyond "
        "clearance_plan_cap_m (the far prediction's mean error away from the obstacle)",
        0.0, 0.1, 'm/m'),
    'clearance_plan_relief_max_m': (
        'at most this relief; never below clearance_required_m',
        0.0, 0.005, 'm'),
}


def clearance_from_params(values: Mapping[str, object],
                          base: Optional[ClearanceConfig] = None) -> ClearanceConfig:
    """
    ``base`` (default ``ClearanceConfig()``) with the nmpc node's ``clearance_*`` parameters.

    ``values`` maps the node's parameter names (``clearance_plan_k``, ...) to values: numbers,
    or the booleans of ``clearance_stop_on_growth``.  ValueError naming the parameter for an
    unknown name, a wrong type, a value outside the node's range (``CLEARANCE_DECLARATIONS``)
    or one the config refuses (not finite, plan_k < k).
    """
    kw: dict[str, object] = {}
    for name, value in values.items():
        field_name = CLEARANCE_PARAMS.get(name)
        if field_name is None:
            raise ValueError(f'unknown clearance parameter {name!r}; known: '
                             f'{", ".join(sorted(CLEARANCE_PARAMS))}')
        if field_name in ('stop_on_growth', 'limit_from_apply'):
            if not isinstance(value, bool):
                raise ValueError(f'{name} must be true or false, got {value!r}')
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f'{name} must be a number, got {value!r}')
        else:
            value = float(value)
            _desc, lo, hi, units = CLEARANCE_DECLARATIONS[name]
            if math.isfinite(value) and ((lo is not None and value < lo)
                                         or (hi is not None and value > hi)):
                raise ValueError(f"{name} = {value:g} is outside the nmpc node's range "
                                 f'[{lo:g}, {hi:g}]{" " + units if units else ""}')
        kw[field_name] = value
    try:
        return replace(base if base is not None else ClearanceConfig(), **kw)
    except ValueError as exc:
        raise ValueError(f'clearance parameters {dict(values)}: {exc}') from exc


@dataclass(frozen=True)
class ClearanceCheck:
    """
    One decision's clearance verdict.

    ok : the predicted path keeps the widened clearance everywhere.
    depth_limit_m : where the insertion must stop (inf when ok).
    predicted_clearance_m : the predicted path's least distance to the obstacle boundary [m].
    needed_m : the clearance needed at that node (required + k sigma) [m].
    depth_m : the depth of that node, the closest approach [m].
    lookahead_m : its lookahead from the measured tip [m].
    """

    ok: bool
    depth_limit_m: float
    predicted_clearance_m: float
    needed_m: float
    depth_m: float
    lookahead_m: float

    def describe(self) -> str:
        """One line: what the check found (for logs and status)."""
        if self.ok:
            return (f'clears the obstacle by {self.predicted_clearance_m * 1e3:.2f} mm '
                    f'(needed {self.needed_m * 1e3:.2f} mm at {self.depth_m * 1e3:.1f} mm)')
        head = (f'no plan keeps the clearance: predicted {self.predicted_clearance_m * 1e3:.2f}'
                f' mm from the obstacle at {self.depth_m * 1e3:.1f} mm, needed '
                f'{self.needed_m * 1e3:.2f} mm; ')
        if math.isinf(self.depth_limit_m):
            return head + 'no limit: the path ahead does not come closer'
        return head + f'insertion limited to {self.depth_limit_m * 1e3:.1f} mm'


def check_clearance(depths_m: np.ndarray, tips_m: np.ndarray, measured_depth_m: float,
                    obstacle: Obstacle, config: ClearanceConfig,
                    extra_sigma_m: Optional[np.ndarray] = None,
                    from_depth_m: Optional[float] = None) -> ClearanceCheck:
    """
    Check a predicted tip path (from the measured tip on) against the widened clearance.

    Parameters
    ----------
    depths_m, tips_m : (K,) the predicted path, ascending depth [m].
    measured_depth_m : depth of the measured tip the prediction starts from [m].
    obstacle : the obstacle (a disc in the steering plane).
    config : the clearance settings.
    extra_sigma_m : optional (K,) further prediction std per node [m].
    from_depth_m : check only the path from this depth on (the insertion depth now: the path
        between the measured tip and the needle's tip is already cut, and no stop can change
        it); None: the whole path.
    """
    d = np.asarray(depths_m, dtype=float).reshape(-1)
    y = np.asarray(tips_m, dtype=float).reshape(-1)
    if d.size == 0 or d.size != y.size or not (np.all(np.isfinite(d)) and np.all(np.isfinite(y))):
        raise ValueError('check_clearance: the predicted path must be finite, non-empty and '
                         'of matching lengths')
    lookahead = d - float(measured_depth_m)
    sig = config.sigma(lookahead, extra_sigma_m)
    if from_depth_m is not None and config.stop_on_growth:
        sunk = config.sigma(np.array([float(from_depth_m) - float(measured_depth_m)]))[0]
        sig = np.sqrt(np.maximum(sig ** 2 - sunk ** 2, 0.0))
    needed = config.required_m + config.k * sig
    if from_depth_m is not None:
        ahead = d >= float(from_depth_m) - 1e-9
        if not np.any(ahead):  # nothing left to cut on this path
            return ClearanceCheck(True, math.inf, math.inf, float(needed[-1]), float(d[-1]),
                                  float(lookahead[-1]))
        d, y, lookahead, needed = d[ahead], y[ahead], lookahead[ahead], needed[ahead]
    # (= config.keep_out(lookahead) without extra_sigma_m)
    clearance = np.hypot(d - obstacle.depth_m, y - obstacle.y_m) - obstacle.radius_m
    slack = clearance - needed
    i = int(np.argmin(clearance))  # the closest approach
    inside = np.flatnonzero(slack < 0.0)
    if inside.size == 0:
        return ClearanceCheck(True, math.inf, float(clearance[i]), float(needed[i]),
                              float(d[i]), float(lookahead[i]))
    # a stop keeps the needle from coming closer: only a violating node that is a new closest
    # approach (nearer than every node before it, the needle's depth now included) limits the
    # depth; a path already inside the widened disc that moves away gets no limit (the part
    # already cut cannot be undone, and stopping there would end the insertion for nothing)
    prior_min = np.minimum.accumulate(np.concatenate([[np.inf], clearance[:-1]]))
    closer = np.flatnonzero((slack < 0.0) & (clearance < prior_min) & (np.arange(d.size) > 0))
    if closer.size == 0:
        return ClearanceCheck(False, math.inf, float(clearance[i]), float(needed[i]),
                              float(d[i]), float(lookahead[i]))
    first = int(closer[0])
    # the entry into the widened disc, between the last clear node and the first violating
    # one; already inside: stop before coming closer
    s0, s1 = slack[first - 1], slack[first]
    if s0 >= 0.0:
        entry = d[first - 1] + (d[first] - d[first - 1]) * s0 / (s0 - s1)
    else:
        entry = d[first - 1]
    limit = float(entry - config.stop_buffer_m)
    return ClearanceCheck(False, limit, float(clearance[i]), float(needed[i]), float(d[i]),
                          float(lookahead[i]))
