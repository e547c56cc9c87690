"""
The simulated clock: scenario time running ``rate_factor`` times faster than wall time.

ROS-free.  A run faster (or slower) than real time needs one clock every node follows
(``use_sim_time``).  It is the simulator's, not the driver's: it belongs to the simulated stages
(``SimStages.sim_clock``), which advance with it, one control tick at a time, in the driver's
process.  The ``robot_driver`` node asks its ``Actuators`` backend for it only when
``clock_rate_factor`` > 0, advances it at each tick and publishes it on ``/clock``; a hardware
backend has none, so a real robot always runs on wall time (the driver refuses a rate then).
"""

from typing import Optional

MAX_TICK_HZ = 500.0  # wall rate of the driver ticks that advance a fast clock


class SimClock:
    """
    Scenario time (ns from 0) advanced by wall time x ``rate_factor`` at each driver tick.

    Parameters
    ----------
    rate_factor : > 0, scenario seconds per wall second.
    publish_hz : /clock messages per scenario second (each wakes every sim-time node).
    tick_hz : the driver's control rate in scenario time (``publish_rate_hz``).
    """

    def __init__(self, rate_factor: float, publish_hz: float, tick_hz: float) -> None:
        if not rate_factor > 0.0:
            raise ValueError(f'rate_factor must be > 0, got {rate_factor}')
        self.rate_factor = float(rate_factor)
        # a message at most every publish period, less half a tick so ticks do not skip one
        self._period_ns = int(1e9 / publish_hz - 0.5e9 / tick_hz)
        self.tick_period_s = 1.0 / min(tick_hz * rate_factor, MAX_TICK_HZ)  # wall s
        self.now_ns = 0
        self._t_wall: Optional[float] = None
        self._last_sent_ns: Optional[int] = None

    @property
    def started(self) -> bool:
        """True after the first tick (the clock then runs)."""
        return self._t_wall is not None

    def advance(self, wall_s: float) -> float:
        """Advance to the wall time ``wall_s`` (monotonic s); return the scenario s elapsed."""
        dt = 0.0 if self._t_wall is None else (wall_s - self._t_wall) * self.rate_factor
        self._t_wall = wall_s
        self.now_ns += int(dt * 1e9)
        return dt

    def publish_due(self) -> bool:
        """True when a /clock message is due now (then counted as sent)."""
        if self._last_sent_ns is None or self.now_ns - self._last_sent_ns >= self._period_ns:
            self._last_sent_ns = self.now_ns
            return True
        return False
