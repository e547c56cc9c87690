"""
The rotation plan of the robot driver: planned bevel flips, their checks, the ones executed.

ROS-free.  Each executed plan depth flips the bevel by 180 degrees: the rotation target
alternates 0, pi, 0, ...  A plan replaces the pending depths.  A depth within ``same_tol_m`` of
an executed flip is that flip (a re-sent plan never repeats it); one within ``same_tol_m`` of a
pending flip is that flip, still pending (the controller re-sends its committed flips every
period).  A depth the insertion has already passed is dropped and reported (``FlipDropped``),
never executed late.

``FlipPlan.check`` is what the driver asks before a plan counts (``PlanLimits``): at most
``max_flips`` depths, all finite, strictly ascending, consecutive ones at least ``spacing_m``
apart (the depth a flip takes), and every new flip (one that is not an executed or pending
flip) in (depth now + ``lead_m``, ``max_depth_m``]; a plan failing any of these is refused as a
whole with the reason.
"""

from dataclasses import dataclass
import math
from typing import Sequence

from needle_robot.events import FlipDropped


@dataclass(frozen=True)
class PlanLimits:
    """
    What a plan must satisfy to count (SI units).

    Attributes
    ----------
    max_depth_m : no new flip beyond this depth (m).
    max_flips : most depths in one plan.
    lead_m : a new flip must lie more than this beyond the insertion now (m): the depth the
        insertion covers while a flip is carried out.
    spacing_m : consecutive plan depths at least this far apart (m).
    speed_mps : the insertion speed the lead and spacing were derived from (m/s), for reasons.

    """

    max_depth_m: float
    max_flips: int
    lead_m: float
    spacing_m: float
    speed_mps: float = 0.0


def _mm(x: float) -> str:
    return f'{x * 1e3:.3f} mm'


class FlipPlan:
    """
    Pending and executed flips (depths in m) and the rotation target they give (rad).

    Parameters
    ----------
    same_tol_m : a plan depth within this of an executed or pending flip is that flip (m).

    """

    def __init__(self, same_tol_m: float) -> None:
        self.same_tol_m = same_tol_m
        self._pending: list[float] = []
        self._executed: list[float] = []
        self._target = 0.0

    @property
    def same_tol_m(self) -> float:
        return self._same_tol_m

    @same_tol_m.setter
    def same_tol_m(self, value: float) -> None:
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f'FlipPlan: same_tol_m must be finite and >= 0, got {value}')
        self._same_tol_m = float(value)

    def _match(self, depth_m: float, flips: Sequence[float]) -> bool:
        return any(abs(depth_m - f) <= self._same_tol_m for f in flips)

    def check(self, depths_m: Sequence[float], depth_now_m: float, limits: PlanLimits) -> str:
        """
        Why the plan ``depths_m`` (m) must be refused with the insertion at ``depth_now_m``.

        Returns '' for a plan that may count.  The size is checked before anything is read,
        so a huge plan is refused at the cost of its length.
        """
        n = len(depths_m)
        if n > limits.max_flips:
            return f'{n} flips, more than max_plan_flips = {limits.max_flips}'
        vals = [float(d) for d in depths_m]
        for i, d in enumerate(vals):
            if not math.isfinite(d):
                return f'flip {i + 1} of {n} is not finite ({d})'
        for a, b in zip(vals, vals[1:]):
            if not b > a:
                return f'flips not ascending: {_mm(b)} after {_mm(a)}'
            if b - a < limits.spacing_m:
                return (f'flips at {_mm(a)} and {_mm(b)} are {_mm(b - a)} apart, less than a '
                        f'flip takes ({_mm(limits.spacing_m)} at '
                        f'{limits.speed_mps * 1e3:.2f} mm/s)')
        known = self._executed + self._pending
        for d in vals:
            if self._match(d, known):
                continue  # an executed or pending flip, re-sent
            if d > limits.max_depth_m:
                return f'flip at {_mm(d)} beyond the maximum depth {_mm(limits.max_depth_m)}'
            if d <= depth_now_m:
                return (f'new flip at {_mm(d)} is behind the insertion at {_mm(depth_now_m)} '
                        '(it cannot be delivered)')
            if d <= depth_now_m + limits.lead_m:
                return (f'new flip at {_mm(d)} is within the lead of the insertion at '
                        f'{_mm(depth_now_m)}: a flip needs {_mm(limits.lead_m)} at '
                        f'{limits.speed_mps * 1e3:.2f} mm/s (it cannot be delivered in time)')
        return ''

    def set(self, depths_m: Sequence[float], depth_now_m: float) -> list[FlipDropped]:
        """
        Replace the pending flips by ``depths_m`` (m) with the insertion at ``depth_now_m`` (m).

        Returns the dropped depths (already passed: never executed late); raises
        ``ValueError`` on a non-finite depth (and changes nothing).
        """
        vals = [float(d) for d in depths_m]
        for d in vals:
            if not math.isfinite(d):
                raise ValueError(f'planned flip depth must be finite, got {d}')
        dropped = []
        pending = []
        for d in sorted(vals):
            if self._match(d, self._executed):
                continue
            same = [p for p in self._pending if abs(d - p) <= self._same_tol_m]
            if d >= depth_now_m:
                pending.append(d)
            elif same:
                pending.append(same[0])  # the pending flip, kept where it was promised
            else:
                dropped.append(FlipDropped(d, depth_now_m))
        self._pending = sorted(pending)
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

    @property
    def next_m(self) -> float:
        """Depth of the next flip to execute (m; inf: none pending)."""
        return self._pending[0] if self._pending else math.inf
