"""
The robot driver's safety: the input watchdog and the fail-safe hold/resume policy (ROS-free).

Two layers, each a small state machine emitting typed events (``events.py``):

- ``Watchdog`` (every control tick, inside ``robot.RobotDriverCore``): each stream is armed by its
  first heartbeat; the insertion halts while ``tracking/tip`` is older than
  ``tracking_timeout_s`` or ``mpc/command`` older than ``command_timeout_s`` (<= 0 disables a
  check).  ``WatchdogHalt(reason)`` when a halt starts (the reason keeps the age at that
  moment, so the status text does not change every tick); with ``auto_resume``,
  ``InputsFresh`` and the halt clears once both streams are fresh again.
- ``SafetyPolicy`` (every driver cycle, in ``driver.RobotDriver``): the driver node's policy on
  top of the watchdog, fail-safe by default.

  * Armed from the start: the insertion is held (``waiting: ...``) while a required input has
    never arrived (``note_missing``; the driver says which) and until ``hold_until_subscribers``
    joint-state subscribers matched.
  * A watchdog halt latches (``Latched``) and holds until a release (robot/stop false) takes
    effect while every input is trusted and fresh (``Resumed``); otherwise the release is
    refused (``ResumeRefused``, and said so in the status).  After ``hold_timeout_s`` on hold
    the run ends (``RunEnded``; nothing resumes it).
  * A fault (``fault``: a second or changed publisher on an input, a clock fault, a run of
    implausible tips) halts at once and latches (``FaultHalt``) whatever ``auto_resume`` says.
  * ``auto_resume`` leaves the watchdog's own resume in force instead of latching, but never
    after a fault (until an explicit release) nor after a refused input (``note_refused``):
    a halt that starts within ``refusal_memory_s`` of a refused input, or during which one is
    refused, latches (``AutoResumeOff`` says so).
  * Stops cannot be lost: every ``request_stop(True)`` holds for at least ``stop_min_hold_s``
    (``StopChanged``, ``StopRepeated``); a release takes effect only after that hold
    (``ReleasePending``), a release by another publisher than the one that stopped is said so
    (``ReleaseByOther``), and a release that accepts a changed publisher
    (``PublisherReleased``) waits a further minimum hold so the new stream proves fresh first.

  ``hold`` says whether the insertion must be held; ``status`` is the robot/status text, stable
  while nothing changes (no ages in it).
"""

from dataclasses import dataclass
import math
from typing import Mapping, Optional, Sequence, Union

from needle_robot.events import (
    AutoResumeOff,
    Event,
    FaultHalt,
    InputsArrived,
    InputsFresh,
    Latched,
    PublisherReleased,
    ReleaseByOther,
    ReleaseIgnored,
    ReleasePending,
    Resumed,
    ResumeRefused,
    RunEnded,
    StopChanged,
    StopRepeated,
    WaitEnded,
    Waiting,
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
    auto_resume : clear the halt as soon as both streams are fresh again; False: the halt stays.

    """

    def __init__(self, tracking_timeout_s: float, command_timeout_s: float,
                 auto_resume: bool = True) -> None:
        self.set_timeouts(tracking_timeout_s, command_timeout_s)
        self._auto_resume = bool(auto_resume)
        self._enabled = True
        self._last_tip: Optional[float] = None
        self._last_cmd: Optional[float] = None
        self._halt_reason = ''
        self._halt_kind = ''

    def set_timeouts(self, tracking_timeout_s: float, command_timeout_s: float) -> None:
        """Change the timeouts (s; <= 0 disables that check), e.g. at run time."""
        for name, value in (('tracking_timeout_s', tracking_timeout_s),
                            ('command_timeout_s', command_timeout_s)):
            if not math.isfinite(value):
                raise ValueError(f'Watchdog: {name} must be finite, got {value}')
        self._tracking_timeout_s = float(tracking_timeout_s)
        self._command_timeout_s = float(command_timeout_s)

    def note_tracking(self, t: float) -> None:
        """A tracker output arrived at ``t`` (s); arms the tracking check."""
        self._last_tip = t

    def note_command(self, t: float) -> None:
        """A controller output arrived at ``t`` (s); arms the command check."""
        self._last_cmd = t

    def set_enabled(self, enabled: bool) -> None:
        self._enabled = bool(enabled)

    @property
    def enabled(self) -> bool:
        return self._enabled

    def _stale(self, t: float) -> tuple[str, str]:
        if not self._enabled:
            return '', ''
        if self._tracking_timeout_s > 0.0 and self._last_tip is not None:
            age = t - self._last_tip
            if age > self._tracking_timeout_s:
                return 'tracking', f'tracking lost for {age:.2f} s'
        if self._command_timeout_s > 0.0 and self._last_cmd is not None:
            age = t - self._last_cmd
            if age > self._command_timeout_s:
                return 'controller', f'controller silent for {age:.2f} s'
        return '', ''

    def reason(self, t: float) -> str:
        """Why the inputs are stale at ``t`` (s), '' when both are fresh (or not armed)."""
        return self._stale(t)[1]

    def update(self, t: float) -> Optional[Union[WatchdogHalt, InputsFresh]]:
        """
        Evaluate the streams at control-tick time ``t`` (s).

        Returns ``WatchdogHalt`` when a halt starts, ``InputsFresh`` when it clears (auto
        resume), else None.  While stale, ``halt_reason`` keeps the text of the halt's start
        (it changes only when another stream becomes the stale one).
        """
        kind, reason = self._stale(t)
        if kind:
            event = None if self._halt_reason else WatchdogHalt(reason)
            if kind != self._halt_kind:
                self._halt_kind, self._halt_reason = kind, reason
            return event
        if self._halt_reason and self._auto_resume:
            self._halt_kind, self._halt_reason = '', ''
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
        resume), until a fault or a refused input; False: latch a watchdog halt until a
        release with fresh inputs.
    hold_timeout_s : a latched halt held this long (s, driver clock) ends the run; 0: hold
        indefinitely.
    hold_until_subscribers : hold the insertion at 0 until this many joint-state subscribers
        matched; 0: start at once.
    stop_min_hold_s : every stop request, and every halt, holds at least this long (s, driver
        clock) before a release takes effect.
    first_tip_depth_m : with a trusted tracker matched, the insertion may go this deep (m)
        before its first tip (the needle shows in the image plane only once it passes it,
        ``probe_offset_m`` behind the tip); deeper, it waits for the tip.
    refusal_memory_s : with ``auto_resume``, a halt starting within this long (s, driver
        clock) after a refused input latches all the same.

    """

    auto_resume: bool = False
    hold_timeout_s: float = 0.0
    hold_until_subscribers: int = 0
    stop_min_hold_s: float = 0.5
    first_tip_depth_m: float = 2e-3
    refusal_memory_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ('hold_timeout_s', 'stop_min_hold_s', 'first_tip_depth_m',
                     'refusal_memory_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'SafetyConfig.{name} must be finite and >= 0, got {value}')
        if self.hold_until_subscribers < 0:
            raise ValueError(f'SafetyConfig.hold_until_subscribers must be >= 0, '
                             f'got {self.hold_until_subscribers}')


class SafetyPolicy:
    """
    Start wait / latch / fault / hold / release / hold timeout / operator stop, per cycle.

    Feed it, in a cycle: ``note_subscribers``, ``note_sources`` (which inputs are untrusted
    now), ``fault`` (each new fault), ``request_stop`` (each robot/stop message, in order),
    ``note_refused`` (inputs refused in the cycle), ``note_missing`` (required inputs never
    received), then the robot core's events of the step (``on_robot_event``), then
    ``check_hold``.  Each returns the events to report, in order.  Times ``now_s`` are on the
    driver's clock (s).
    """

    def __init__(self, config: Optional[SafetyConfig] = None) -> None:
        self._config = config if config is not None else SafetyConfig()
        self._waiting = self._config.hold_until_subscribers > 0
        self._missing = ''  # the required inputs never received ('' = none missing)
        self._operator_stop = False
        self._stopped_by = ''
        self._hold_until_s = -math.inf  # no release takes effect before this (minimum hold)
        self._release: Optional[tuple[str, float]] = None  # (source, effective time)
        self._wd_reason = ''  # the watchdog's reason since its last halt ('' = inputs fresh)
        self._latched = ''  # a halt held until told (and safe) to resume
        self._latched_at_s = 0.0
        self._ended = ''
        self._refused = ''  # why the last release of this latch was refused
        self._faulted = False  # a fault since the last explicit release: no auto-resume
        self._last_refused_s = -math.inf
        self._untrusted: dict[str, str] = {}
        self._releasable: tuple[str, ...] = ()
        self._faults_active: tuple[str, ...] = ()

    @property
    def config(self) -> SafetyConfig:
        return self._config

    def reconfigure(self, config: SafetyConfig, now_s: float) -> list[Event]:
        """Apply a new config at run time (auto-resume switched off latches a halt now)."""
        self._config = config
        if self._waiting and config.hold_until_subscribers <= 0:
            self._waiting = False
        if not self._auto_applies(now_s) and self._wd_reason:
            return self._latch(self._wd_reason, now_s)
        return []

    # -- inputs -------------------------------------------------------------------------------
    def note_subscribers(self, count: int) -> list[Event]:
        """``count`` joint-state subscribers matched: ends the start wait once enough."""
        need = self._config.hold_until_subscribers
        if self._waiting and count >= need:
            self._waiting = False
            return [WaitEnded(need)]
        return []

    def note_sources(self, untrusted: Mapping[str, str], releasable: Sequence[str] = (),
                     faults_active: Sequence[str] = ()) -> None:
        """
        Note the inputs in conflict now and the faults still present.

        ``untrusted``: topic -> reason (a second publisher, a changed one); ``releasable``:
        those an explicit release would accept (a changed single publisher);
        ``faults_active``: e.g. two /clock sources.  A release is refused while any.
        """
        self._untrusted = dict(untrusted)
        self._releasable = tuple(releasable)
        self._faults_active = tuple(faults_active)

    def note_missing(self, missing: str) -> list[Event]:
        """The required inputs that never arrived ('' when every one has): holds while any."""
        was, self._missing = self._missing, missing
        if missing and missing != was:
            return [Waiting(missing)]
        if was and not missing:
            return [InputsArrived()]
        return []

    def note_refused(self, count: int, now_s: float) -> list[Event]:
        """``count`` inputs were refused this cycle: auto-resume stops applying for a while."""
        if count <= 0:
            return []
        applied = self._auto_applies(now_s)
        self._last_refused_s = now_s
        events: list[Event] = []
        if applied:
            events.append(AutoResumeOff(
                f'{count} refused input(s): a halt within {self._config.refusal_memory_s:g} s '
                'latches'))
        if self._config.auto_resume and self._wd_reason:
            events += self._latch(self._wd_reason, now_s)
        return events

    def fault(self, reason: str, now_s: float) -> list[Event]:
        """A fault: halt at once and latch (never resumed automatically)."""
        events: list[Event] = []
        if self._auto_applies(now_s):
            events.append(AutoResumeOff(reason))
        self._faulted = True
        if self._ended or self._latched:
            return events  # already held; the fault is in the status while it lasts
        self._start_latch(reason, now_s)
        events.append(FaultHalt(reason))
        return events

    def request_stop(self, stop: bool, now_s: float = 0.0, source: str = '') -> list[Event]:
        """
        Take a robot/stop message from ``source``.

        True holds (at least ``stop_min_hold_s``); False asks to release the stop and resume
        a latch once the minimum hold is over.  A resume is refused while an input is
        untrusted or stale, or after the run ended.
        """
        events: list[Event] = []
        hold = self._config.stop_min_hold_s
        if stop:
            self._release = None
            self._hold_until_s = max(self._hold_until_s, now_s + hold)
            events.append(StopRepeated(source) if self._operator_stop
                          else StopChanged(True, source, hold))
            self._operator_stop = True
            self._stopped_by = source
            return events
        if self._ended:
            return [ResumeRefused(self._ended)]
        if not (self._operator_stop or self._latched):
            return [ReleaseIgnored(source)]
        if self._operator_stop and source != self._stopped_by:
            events.append(ReleaseByOther(source, self._stopped_by))
        effective = max(self._hold_until_s, now_s)
        if self._latched and self._releasable:
            for topic in self._releasable:
                events.append(PublisherReleased(topic, source))
            self._releasable = ()
            effective = max(effective, now_s + hold)  # the new stream must prove fresh first
        self._release = (source, effective)
        if effective > now_s:
            events.append(ReleasePending(source, effective - now_s))
        else:
            events += self._apply_release(now_s)
        return events

    def on_robot_event(self, event: Event, now_s: float) -> list[Event]:
        """A robot-core event of this cycle's step: a watchdog halt latches (unless auto)."""
        events: list[Event] = [event]
        if isinstance(event, WatchdogHalt):
            self._wd_reason = event.reason
            if not self._auto_applies(now_s):
                events += self._latch(event.reason, now_s)
        elif isinstance(event, InputsFresh):
            self._wd_reason = ''
        return events

    def check_hold(self, now_s: float) -> list[Event]:
        """Apply a release whose minimum hold is over; end the run after the hold timeout."""
        events: list[Event] = []
        if self._release is not None and now_s >= self._release[1]:
            events += self._apply_release(now_s)
        timeout = self._config.hold_timeout_s
        if self._latched and timeout > 0.0 and now_s - self._latched_at_s >= timeout:
            self._ended = (f'held {timeout:g} s after {self._latched}; '
                           'run ended (watchdog_hold_timeout_s)')
            self._latched = ''
            self._release = None
            events.append(RunEnded(self._ended))
        return events

    # -- internals ----------------------------------------------------------------------------
    def _auto_applies(self, now_s: float) -> bool:
        return (self._config.auto_resume and not self._faulted
                and now_s - self._last_refused_s > self._config.refusal_memory_s)

    def _start_latch(self, reason: str, now_s: float) -> None:
        self._latched = reason
        self._latched_at_s = now_s
        self._refused = ''
        self._release = None  # a release asked before this halt does not release it
        self._hold_until_s = max(self._hold_until_s, now_s + self._config.stop_min_hold_s)

    def _latch(self, reason: str, now_s: float) -> list[Event]:
        if self._latched or self._ended:
            return []
        self._start_latch(reason, now_s)
        return [Latched(reason)]

    def blocker(self) -> str:
        """Why a release would be refused now ('' when it would resume)."""
        if self._ended:
            return self._ended
        for topic, reason in sorted(self._untrusted.items()):
            return f'{topic} untrusted ({reason})'
        if self._faults_active:
            return self._faults_active[0]
        return self._wd_reason

    def _apply_release(self, now_s: float) -> list[Event]:
        assert self._release is not None
        source = self._release[0]
        self._release = None
        events: list[Event] = []
        if self._operator_stop:
            self._operator_stop = False
            events.append(StopChanged(False, source))
        if self._latched:
            reason = self.blocker()
            if reason:
                self._refused = reason
                events.append(ResumeRefused(reason))
            else:
                events.append(Resumed(self._latched, source))
                self._latched = ''
                self._refused = ''
                self._faulted = False
        elif not self.blocker():
            self._faulted = False
        return events

    # -- state --------------------------------------------------------------------------------
    @property
    def hold(self) -> bool:
        """The insertion must be held (start wait, operator stop, latched halt, ended run)."""
        return bool(self._waiting or self._missing or self._operator_stop or self._latched
                    or self._ended)

    @property
    def waiting(self) -> bool:
        """Waiting for joint-state subscribers (``hold_until_subscribers``)."""
        return self._waiting

    @property
    def missing(self) -> str:
        """The required inputs that never arrived ('' when every one has)."""
        return self._missing

    @property
    def operator_stop(self) -> bool:
        return self._operator_stop

    @property
    def release_pending(self) -> bool:
        return self._release is not None

    @property
    def latched(self) -> str:
        """The reason the insertion is held for ('' when not latched)."""
        return self._latched

    @property
    def ended(self) -> str:
        """Why the run ended ('' while it has not)."""
        return self._ended

    def auto_resume_applies(self, now_s: float) -> bool:
        """``auto_resume`` is configured and applies at ``now_s`` (no fault, no recent refusal)."""
        return self._auto_applies(now_s)

    def status(self, robot_status: str, subscribers: int = 0) -> str:
        """
        The driver status: the robot core's ``robot_status`` unless the policy holds.

        ``ended: ...``, ``halted: <reason>; holding until robot/stop false with fresh inputs
        (...)``, ``waiting: <what>`` (start wait, ``subscribers`` matched so far, the inputs
        never received) or ``halted: stop requested``.  No ages: the text changes only when
        the state does.
        """
        pending = '; release pending (minimum hold)' if self._release is not None else ''
        if self._ended:
            return f'ended: {self._ended}'
        if self._latched:
            blocker = self.blocker()
            fresh = (f'still {blocker}' if blocker
                     else 'inputs fresh, send robot/stop false to resume')
            status = (f'halted: {self._latched}; holding until robot/stop false with fresh '
                      f'inputs ({fresh})')
            if self._refused:
                status += f'; resume refused: {self._refused}'
            if self._operator_stop:
                status += '; stop requested'
            return status + pending
        waits = []
        if self._waiting:
            waits.append(f'{subscribers} of {self._config.hold_until_subscribers} '
                         'joint-state subscribers matched')
        if self._missing:
            waits.append(self._missing)
        if waits:
            return ('waiting: ' + '; '.join(waits)
                    + ('; stop requested' if self._operator_stop else '') + pending)
        if self._operator_stop:
            return 'halted: stop requested' + pending
        return robot_status
