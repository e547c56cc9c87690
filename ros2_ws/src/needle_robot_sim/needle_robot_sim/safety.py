"""
The robot driver's safety: the input watchdog and the fail-safe hold/resume policy (ROS-free).

Two layers, each a small state machine emitting typed events (``events.py``):

- ``Watchdog`` (every control tick, inside ``robot.RobotSim``): each stream is armed by its
  first heartbeat; the insertion halts while ``tracking/tip`` is older than
  ``tracking_timeout_s`` or ``mpc/command`` older than ``command_timeout_s`` (<= 0 disables a
  check).  ``WatchdogHalt(reason)`` when a halt starts; with ``auto_resume``, ``InputsFresh``
  and the halt clears once both streams are fresh again.
- ``SafetyPolicy`` (every driver cycle, in ``driver.RobotDriver``): the driver node's policy on
  top of the watchdog.  Fail-safe by default: a watchdog halt latches (``Latched``) and holds
  until a resume request (robot/stop false) arrives while both streams are fresh
  (``Resumed``); a request with a stale stream is refused (``ResumeRefused``, and said so in
  the status).  After ``hold_timeout_s`` on hold the run ends (``RunEnded``; nothing resumes
  it).  ``auto_resume`` leaves the watchdog's own resume in force instead.  An operator stop
  (``StopChanged``) holds independently, and ``hold_until_subscribers`` holds the insertion at
  0 until that many joint-state subscribers matched (``WaitEnded``).  ``hold`` says whether
  the insertion must be held; ``status`` is the robot/status text.
"""

from dataclasses import dataclass
import math
from typing import Optional, Union

from needle_robot_sim.events import (
    Event,
    InputsFresh,
    Latched,
    Resumed,
    ResumeRefused,
    RunEnded,
    StopChanged,
    WaitEnded,
    WatchdogHalt,
)


class Watchdog:
    """
    Freshness of the tracker's and the controller's output on the robot's clock (s).

    Parameters
    ----------
    tracking_timeout_s : halt when the last tracking heartbeat is older than this (s); <= 0: off.
    command_timeout_s : halt when the last controller heartbeat is older than this (s); <= 0:
        off.
    auto_resume : clear the halt as soon as both streams are fresh again; False: the halt stays
        (the reason frozen at its last stale value).

    """

    def __init__(self, tracking_timeout_s: float, command_timeout_s: float,
                 auto_resume: bool = True) -> None:
        for name, value in (('tracking_timeout_s', tracking_timeout_s),
                            ('command_timeout_s', command_timeout_s)):
            if not math.isfinite(value):
                raise ValueError(f'Watchdog: {name} must be finite, got {value}')
        self._tracking_timeout_s = tracking_timeout_s
        self._command_timeout_s = command_timeout_s
        self._auto_resume = bool(auto_resume)
        self._enabled = True
        self._last_tip: Optional[float] = None
        self._last_cmd: Optional[float] = None
        self._halt_reason = ''

    def note_tracking(self, t: float) -> None:
        """A tracker output arrived at ``t`` (s); arms the tracking check."""
        self._last_tip = t

    def note_command(self, t: float) -> None:
        """A controller output arrived at ``t`` (s); arms the command check."""
        self._last_cmd = t

    def set_enabled(self, enabled: bool) -> None:
        self._enabled = bool(enabled)

    def reason(self, t: float) -> str:
        """Why the inputs are stale at ``t`` (s), '' when both are fresh (or not armed)."""
        if not self._enabled:
            return ''
        if self._tracking_timeout_s > 0.0 and self._last_tip is not None:
            age = t - self._last_tip
            if age > self._tracking_timeout_s:
                return f'tracking lost for {age:.2f} s'
        if self._command_timeout_s > 0.0 and self._last_cmd is not None:
            age = t - self._last_cmd
            if age > self._command_timeout_s:
                return f'controller silent for {age:.2f} s'
        return ''

    def update(self, t: float) -> Optional[Union[WatchdogHalt, InputsFresh]]:
        """
        Evaluate the streams at control-tick time ``t`` (s).

        Returns ``WatchdogHalt`` when a halt starts, ``InputsFresh`` when it clears (auto
        resume), else None.  While stale, ``halt_reason`` follows the growing age.
        """
        reason = self.reason(t)
        if reason:
            event = None if self._halt_reason else WatchdogHalt(reason)
            self._halt_reason = reason
            return event
        if self._halt_reason and self._auto_resume:
            self._halt_reason = ''
            return InputsFresh()
        return None

    @property
    def halt_reason(self) -> str:
        """The reason the watchdog halts the insertion ('' when it does not)."""
        return self._halt_reason


@dataclass(frozen=True)
class SafetyConfig:
    """
    The driver's fail-safe policy.

    Attributes
    ----------
    auto_resume : True: resume as soon as both inputs are fresh again (the watchdog's own
        resume); False: latch a watchdog halt until a resume request with fresh inputs.
    hold_timeout_s : a latched halt held this long (s, driver clock) ends the run; 0: hold
        indefinitely.
    hold_until_subscribers : hold the insertion at 0 until this many joint-state subscribers
        matched; 0: start at once.

    """

    auto_resume: bool = False
    hold_timeout_s: float = 0.0
    hold_until_subscribers: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hold_timeout_s) and self.hold_timeout_s >= 0.0):
            raise ValueError(f'SafetyConfig.hold_timeout_s must be finite and >= 0, '
                             f'got {self.hold_timeout_s}')
        if self.hold_until_subscribers < 0:
            raise ValueError(f'SafetyConfig.hold_until_subscribers must be >= 0, '
                             f'got {self.hold_until_subscribers}')


class SafetyPolicy:
    """
    Latch / hold / resume / hold timeout / operator stop / start wait, once per driver cycle.

    Feed it, in a cycle: ``note_subscribers``, ``request_stop`` (a robot/stop message), then the
    robot core's events of the step (``on_robot_event``), then ``check_hold``.  Each returns the
    events to report, in order.  Times ``now_s`` are on the driver's clock (s).
    """

    def __init__(self, config: Optional[SafetyConfig] = None) -> None:
        self.config = config if config is not None else SafetyConfig()
        self._waiting = self.config.hold_until_subscribers > 0
        self._operator_stop = False
        self._wd_reason = ''  # the watchdog's reason since its last halt ('' = inputs fresh)
        self._latched = ''  # a watchdog halt held until told (and safe) to resume
        self._latched_at_s = 0.0
        self._ended = ''
        self._refused = ''  # why the last resume request of this latch was refused

    # -- inputs -------------------------------------------------------------------------------
    def note_subscribers(self, count: int) -> list[Event]:
        """``count`` joint-state subscribers matched: ends the start wait once enough."""
        need = self.config.hold_until_subscribers
        if self._waiting and count >= need:
            self._waiting = False
            return [WaitEnded(need)]
        return []

    def request_stop(self, stop: bool) -> list[Event]:
        """
        An operator stop request: True holds; False releases and asks to resume a latch.

        A resume is refused while a stream is stale or after the run ended.
        """
        events: list[Event] = []
        stop = bool(stop)
        if stop != self._operator_stop:
            events.append(StopChanged(stop))
        self._operator_stop = stop
        if stop:
            return events
        if self._ended:
            events.append(ResumeRefused(self._ended))
        elif self._latched and self._wd_reason:
            self._refused = self._wd_reason
            events.append(ResumeRefused(self._wd_reason))
        elif self._latched:
            events.append(Resumed(self._latched))
            self._latched = ''
            self._refused = ''
        return events

    def on_robot_event(self, event: Event, now_s: float) -> list[Event]:
        """A robot-core event of this cycle's step: a watchdog halt latches (unless auto)."""
        events: list[Event] = [event]
        if isinstance(event, WatchdogHalt):
            self._wd_reason = event.reason
            if not self.config.auto_resume and not self._latched and not self._ended:
                self._latched = event.reason
                self._latched_at_s = now_s
                self._refused = ''
                events.append(Latched(event.reason))
        elif isinstance(event, InputsFresh):
            self._wd_reason = ''
        return events

    def check_hold(self, now_s: float) -> list[Event]:
        """End the run when a latched halt has been held ``hold_timeout_s``."""
        timeout = self.config.hold_timeout_s
        if self._latched and timeout > 0.0 and now_s - self._latched_at_s >= timeout:
            self._ended = (f'held {timeout:g} s after {self._latched}; '
                           'run ended (watchdog_hold_timeout_s)')
            self._latched = ''
            return [RunEnded(self._ended)]
        return []

    # -- state --------------------------------------------------------------------------------
    @property
    def hold(self) -> bool:
        """The insertion must be held (start wait, operator stop, latched halt, ended run)."""
        return bool(self._waiting or self._operator_stop or self._latched or self._ended)

    @property
    def waiting(self) -> bool:
        return self._waiting

    @property
    def operator_stop(self) -> bool:
        return self._operator_stop

    @property
    def latched(self) -> str:
        """The watchdog reason the insertion is held for ('' when not latched)."""
        return self._latched

    @property
    def ended(self) -> str:
        """Why the run ended ('' while it has not)."""
        return self._ended

    def status(self, robot_status: str, subscribers: int = 0) -> str:
        """
        The driver status: the robot core's ``robot_status`` unless the policy holds.

        ``waiting: k of n ...`` (start wait, ``subscribers`` matched so far), ``ended: ...``,
        or ``halted: <reason>; holding until robot/stop false with fresh inputs (...)``.
        """
        status = robot_status
        if self._ended:
            status = f'ended: {self._ended}'
        elif self._latched:
            fresh = ('inputs fresh, send robot/stop false to resume' if not self._wd_reason
                     else f'still {self._wd_reason}')
            status = (f'halted: {self._latched}; holding until robot/stop false with fresh '
                      f'inputs ({fresh})')
            if self._refused:
                status += f'; resume refused: {self._refused}'
            if self._operator_stop:
                status += '; stop requested'
        if self._waiting:
            status = (f'waiting: {subscribers} of {self.config.hold_until_subscribers} '
                      'joint-state subscribers matched')
        return status
