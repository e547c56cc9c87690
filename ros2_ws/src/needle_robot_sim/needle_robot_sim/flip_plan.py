"""
The rotation plan of the robot driver: planned bevel flips and the ones executed (ROS-free).

Each executed plan depth flips the bevel by 180 degrees: the rotation target alternates 0, pi,
0, ...  A plan replaces the pending depths; a depth within ``same_tol_m`` of an executed flip is
that flip (a re-sent plan never repeats it); a depth passed by at most ``late_tol_m`` is
executed at once; older ones are dropped (``FlipDropped``).
"""

import math
from typing import Sequence

from needle_robot_sim.events import FlipDropped


class FlipPlan:
    """
    Pending and executed flips (depths in m) and the rotation target they give (rad).

    Parameters
    ----------
    same_tol_m : a plan depth within this of an executed flip is that flip (m).
    late_tol_m : a plan depth passed by at most this is executed at once (m).

    """

    def __init__(self, same_tol_m: float, late_tol_m: float) -> None:
        if not (math.isfinite(same_tol_m) and same_tol_m >= 0.0):
            raise ValueError(f'FlipPlan: same_tol_m must be finite and >= 0, got {same_tol_m}')
        if not (math.isfinite(late_tol_m) and late_tol_m >= 0.0):
            raise ValueError(f'FlipPlan: late_tol_m must be finite and >= 0, got {late_tol_m}')
        self._same_tol_m = same_tol_m
        self._late_tol_m = late_tol_m
        self._pending: list[float] = []
        self._executed: list[float] = []
        self._target = 0.0

    def set(self, depths_m: Sequence[float], depth_now_m: float) -> list[FlipDropped]:
        """
        Replace the pending flips by ``depths_m`` (m) with the insertion at ``depth_now_m`` (m).

        Returns the dropped depths (passed by more than ``late_tol_m``); raises ``ValueError``
        on a non-finite depth (and changes nothing).
        """
        vals = [float(d) for d in depths_m]
        for d in vals:
            if not math.isfinite(d):
                raise ValueError(f'planned flip depth must be finite, got {d}')
        dropped = []
        pending = []
        for d in sorted(vals):
            if any(abs(d - e) <= self._same_tol_m for e in self._executed):
                continue
            if d >= depth_now_m:
                pending.append(d)
            elif depth_now_m - d <= self._late_tol_m:
                self._flip(d)
            else:
                dropped.append(FlipDropped(d, depth_now_m))
        self._pending = pending
        return dropped

    def advance(self, depth_m: float) -> None:
        """Execute the pending flips the insertion has reached at ``depth_m`` (m)."""
        while self._pending and depth_m >= self._pending[0]:
            self._flip(self._pending.pop(0))

    def _flip(self, depth_m: float) -> None:
        self._executed.append(depth_m)
        self._target = math.pi if len(self._executed) % 2 == 1 else 0.0

    @property
    def rotation_target(self) -> float:
        """Bevel angle the executed flips ask for (rad): 0 after an even number, pi after odd."""
        return self._target

    @property
    def executed(self) -> tuple[float, ...]:
        """Plan depths executed so far (m), in execution order."""
        return tuple(self._executed)

    @property
    def pending(self) -> tuple[float, ...]:
        """Plan depths still to execute (m), ascending."""
        return tuple(self._pending)
