"""
Plausibility gates of the robot driver on tracked tips (ROS-free).

A tracked tip (``tracking/tip``: x along the insertion axis, y the in-plane deflection, m) is a
tracking heartbeat only if it agrees with what the driver knows:

- depth: the tracker reports the needle where the image plane cuts it, ``probe_offset_m``
  behind the tip, in a frame taken at most ``latency_s`` ago, so
  ``depth - probe_offset_m - speed * latency_s - x_tol_m <= x <= depth + x_tol_m``
  (depth and speed of the insertion now);
- prediction: when a fresh model prediction (``model/prediction``: y against depth, from the
  predictor) anchored at a tracked tip is at hand, ``|y - y_predicted(x)| <= innovation_m``
  (the prediction is held constant beyond its ends).  The predictor starts its prediction at
  the depth of the last tip it used; one starting at depth 0 is the open-loop prediction
  before any tip (the first tracked tips may be 1 mm or more off it) and is not used.

A refused tip is counted; ``halt_after`` refused in a row is a fault (the driver halts).
"""

from dataclasses import dataclass
import math
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class TipGateConfig:
    """
    Bounds of the tip gates (SI units).

    Attributes
    ----------
    x_tol_m : tolerance of the depth gate beyond the image-plane geometry (m).
    latency_s : oldest frame a tip may come from (s): the depth gate reaches speed x this
        further back.
    innovation_m : largest |tip y - predicted y| accepted (m) when a prediction is fresh.
    halt_after : this many refused tips in a row halt the driver (a fault).

    """

    x_tol_m: float = 5e-4
    latency_s: float = 2.0
    innovation_m: float = 2e-3
    halt_after: int = 5

    def __post_init__(self) -> None:
        for name in ('x_tol_m', 'latency_s', 'innovation_m'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'TipGateConfig.{name} must be finite and >= 0, got {value}')
        if self.halt_after < 1:
            raise ValueError(f'TipGateConfig.halt_after must be >= 1, got {self.halt_after}')


def _mm(x: float) -> str:
    return f'{x * 1e3:.3f} mm'


class TipGate:
    """
    The depth and innovation gates, with the count of refused tips (total and in a row).

    Parameters
    ----------
    config : the bounds.

    """

    def __init__(self, config: Optional[TipGateConfig] = None) -> None:
        self.config = config if config is not None else TipGateConfig()
        self.refused = 0
        self.in_row = 0

    def x_window(self, depth_m: float, probe_offset_m: float,
                 speed_mps: float) -> tuple[float, float]:
        """The accepted range of tip x (m) with the insertion at ``depth_m`` (m)."""
        cfg = self.config
        lo = depth_m - probe_offset_m - speed_mps * cfg.latency_s - cfg.x_tol_m
        return lo, depth_m + cfg.x_tol_m

    def reason(self, x_m: float, y_m: float, depth_m: float, probe_offset_m: float,
               speed_mps: float,
               prediction: Optional[tuple[np.ndarray, np.ndarray]] = None) -> str:
        """Why the tip (x, y) (m) is implausible ('' when it passes every gate)."""
        lo, hi = self.x_window(depth_m, probe_offset_m, speed_mps)
        if not lo <= x_m <= hi:
            return (f'tip x {_mm(x_m)} outside [{_mm(lo)}, {_mm(hi)}] for the insertion at '
                    f'{_mm(depth_m)} (probe offset, speed x latency)')
        if prediction is not None and prediction[0][0] > 0.0:  # anchored at a tip
            depths, ys = prediction
            y_pred = float(np.interp(x_m, depths, ys))
            if abs(y_m - y_pred) > self.config.innovation_m:
                return (f'tip y {_mm(y_m)} is {_mm(abs(y_m - y_pred))} from the prediction '
                        f'{_mm(y_pred)} at x {_mm(x_m)} (bound {_mm(self.config.innovation_m)})')
        return ''

    def check(self, x_m: float, y_m: float, depth_m: float, probe_offset_m: float,
              speed_mps: float,
              prediction: Optional[tuple[np.ndarray, np.ndarray]] = None) -> str:
        """``reason``, counted: a refusal adds to ``refused`` and ``in_row``; a pass resets it."""
        why = self.reason(x_m, y_m, depth_m, probe_offset_m, speed_mps, prediction)
        if why:
            self.refused += 1
            self.in_row += 1
        else:
            self.in_row = 0
        return why

    @property
    def halting(self) -> bool:
        """``halt_after`` or more tips refused in a row."""
        return self.in_row >= self.config.halt_after
