"""
The controller's inputs and the ``Measurement`` built from them (ROS-free).

The one assembly of what the controller knows at a sample, used by ``nmpc_node`` (its
subscription callbacks feed it, its solver thread reads it) and by the in-process harness
(``needle_evaluation.harness``), so both give the controller the same measurement from the same
samples:

- joint states (insertion depth, rotation angle): the bevel sign is
  ``needle_model.bevel.bevel_sign`` of the angle; a change of sign since the previous sample is
  an executed flip, recorded at the depth of the sample that shows it;
- the latest tracked tip (x = probe-plane depth, y) and the latest cutting path;
- ``measurement()``: the depth now (0 before any joint state), the bevel sign, the tip when it
  lies in (0, depth + 1 mm] (at most at the depth now), the cutting path and the executed flips;
- the driver's executed flips (``robot/flips``, the plan depths it started each turn at).  The
  model needs the depth from which the bevel force has its new sign, where the joints' bevel
  sign changed (0.122 mm after the plan depth in the harness, docs/architecture.md), so a flip
  the joints show counts at that depth.  A flip the driver has started that the joints do not
  show yet (the turn takes about 60 ms) is in progress and cannot be undone: the measurement
  counts it executed at its plan depth, with the bevel sign after it (before, a decision in
  that window forgot the flip and planned a new one).  ``flip_check`` cross-checks the two.
"""

import math
from typing import Optional, Sequence

import numpy as np

from needle_model.bevel import bevel_sign

from .controller import Measurement

TIP_AHEAD_TOL_M = 1e-3  # a tip further ahead of the insertion depth is not used [m]
FLIP_CHECK_M = 1e-3  # a driver's flip shows as a bevel-sign change within this depth [m]

CuttingPathSamples = Optional[tuple[np.ndarray, np.ndarray]]


class ControllerInputs:
    """
    The latest samples of the controller's three inputs.

    Attributes
    ----------
    depth_m : insertion depth of the latest joint state [m] (None before the first).
    bevel_sign : bevel direction of the latest joint state (+1 before the first).
    executed_flips_m : depths of the flips seen so far [m], in the order seen.
    tip_m : the latest tracked tip (x, y) [m], or None.
    cutting_path : the latest cutting path (depths, deflections) [m], or None.
    """

    def __init__(self) -> None:
        self.depth_m: Optional[float] = None
        self.bevel_sign = 1
        self.executed_flips_m: list[float] = []
        self.tip_m: Optional[tuple[float, float]] = None
        self.cutting_path: CuttingPathSamples = None
        self.driver_flips_m: Optional[tuple[float, ...]] = None  # robot/flips (None: none yet)

    def on_joints(self, insertion_m: float, rotation_rad: float) -> None:
        """Take one joint-state sample (insertion [m], rotation [rad])."""
        sign = bevel_sign(rotation_rad)
        if self.depth_m is not None and sign != self.bevel_sign:
            self.executed_flips_m.append(insertion_m)  # a flip was executed (seen here)
        self.depth_m, self.bevel_sign = insertion_m, sign

    def on_tip(self, x_m: float, y_m: float) -> None:
        """Take the latest tracked tip (x = probe-plane depth, y) [m]."""
        self.tip_m = (x_m, y_m)

    def on_cutting_path(self, path: CuttingPathSamples) -> None:
        """Take the latest cutting path (depths, deflections) [m], or None."""
        self.cutting_path = path

    def on_driver_flips(self, depths_m: Sequence[float]) -> None:
        """Take the driver's executed flips (``robot/flips``, plan depths [m])."""
        self.driver_flips_m = tuple(float(d) for d in depths_m)

    def flip_check(self) -> str:
        """
        Why the driver's flips and the turns the joints show disagree ('' when they agree).

        Judged only for flips at least ``FLIP_CHECK_M`` behind the depth now (a turn takes time,
        and the two topics arrive apart): each such driver flip must show as a bevel-sign change
        within ``FLIP_CHECK_M`` after it, and no such change may lack a driver flip.
        """
        driver, depth = self.driver_flips_m, self.depth_m
        if driver is None or depth is None:
            return ''
        settled = depth - FLIP_CHECK_M
        due = [d for d in driver if d <= settled]  # each must have shown by now
        seen = self.executed_flips_m
        unmatched = sum(1 for s in seen[len(driver):] if s <= settled)  # turns nobody ordered
        if (len(seen) < len(due) or unmatched
                or any(not 0.0 <= s - d <= FLIP_CHECK_M for d, s in zip(due, seen))):
            return (f'robot/flips reports flips at {_mm(driver)} mm, the joints turned the '
                    f'bevel at {_mm(seen)} mm (at {depth * 1e3:.1f} mm)')
        return ''

    def measurement(self) -> Measurement:
        """The controller's ``Measurement`` from the latest samples."""
        depth = 0.0 if self.depth_m is None else self.depth_m
        tip = self.tip_m
        use_tip = tip is not None and 0.0 < tip[0] <= depth + TIP_AHEAD_TOL_M
        flips, sign = list(self.executed_flips_m), self.bevel_sign
        for d in self.in_progress_flips():
            flips.append(d)
            sign = -sign
        return Measurement(depth_m=depth, bevel_sign=sign,
                           tip_depth_m=min(tip[0], depth) if use_tip else None,
                           tip_m=tip[1] if use_tip else None, cutting_path=self.cutting_path,
                           executed_flips_m=tuple(flips))

    def in_progress_flips(self) -> list[float]:
        """
        The driver's flips the joints do not show yet: started within ``FLIP_CHECK_M`` [m].

        The driver's flips after as many as the joints showed, at most ``FLIP_CHECK_M`` behind
        the depth now (an older one the joints never showed is a disagreement, ``flip_check``).
        """
        driver, depth = self.driver_flips_m, self.depth_m
        seen = self.executed_flips_m
        if driver is None or depth is None or len(driver) <= len(seen):
            return []
        last = seen[-1] if seen else -math.inf
        out = []
        for d in driver[len(seen):]:
            if not (depth - FLIP_CHECK_M <= d <= depth and d > last):
                return []  # not a turn in progress: the cross-check says what is wrong
            out.append(d)
            last = d
        return out


def _mm(depths_m: Sequence[float]) -> str:
    return '[' + ', '.join(f'{d * 1e3:.3f}' for d in depths_m) + ']'


__all__ = ['ControllerInputs', 'FLIP_CHECK_M', 'TIP_AHEAD_TOL_M']
