"""
Typed events of the robot driver core (ROS-free).

The cores emit these instead of log lines; a node logs ``str(event)`` at ``event.level`` and
nothing parses the text.  Robot core (``robot.RobotDriverCore``, every control tick):
``WatchdogHalt``, ``InputsFresh``, ``FlipDropped``.  Fail-safe policy (``safety.SafetyPolicy``,
every driver cycle): ``WaitEnded``, ``Waiting``, ``InputsArrived``, ``StopChanged``,
``StopRepeated``, ``ReleasePending``, ``ReleaseIgnored``, ``ReleaseByOther``, ``Latched``,
``FaultHalt``, ``AutoResumeOff``, ``PublisherReleased``, ``ResumeRefused``, ``Resumed``,
``RunEnded``.
Driver cycle (``driver.RobotDriver``): ``PlanRefused``, ``TipRefused``.
"""

from dataclasses import dataclass
import enum
from typing import ClassVar, Union


class Level(enum.Enum):
    """Severity of an event (a node maps it to its logger)."""

    INFO = 'info'
    WARNING = 'warning'
    ERROR = 'error'


@dataclass(frozen=True)
class WatchdogHalt:
    """A stream went stale: the insertion halts (``reason``, e.g. 'tracking lost for 0.52 s')."""

    reason: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return f'watchdog: {self.reason}; insertion halted'


@dataclass(frozen=True)
class InputsFresh:
    """
    Both streams fresh again after a watchdog halt.

    ``resumed`` is False when the insertion stays held all the same (the driver policy latched
    the halt, or a stop holds it).
    """

    resumed: bool = True
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        if self.resumed:
            return 'watchdog: inputs fresh again; insertion resumed'
        return 'watchdog: inputs fresh again; insertion still held'


@dataclass(frozen=True)
class FlipDropped:
    """A planned flip depth (m) the insertion has already passed: never executed late."""

    depth_m: float
    at_m: float
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return (f'dropped rotation planned at {self.depth_m * 1e3:.2f} mm: already at '
                f'{self.at_m * 1e3:.2f} mm')


@dataclass(frozen=True)
class WaitEnded:
    """Enough joint-state subscribers matched (``subscribers``): the insertion may start."""

    subscribers: int
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return f'{self.subscribers} subscribers of robot/joint_states: insertion starts'


def _by(source: str) -> str:
    return f' by {source}' if source else ''


@dataclass(frozen=True)
class StopChanged:
    """
    The operator stop (robot/stop) changed to ``stop``, requested by ``source``.

    ``hold_s`` is the minimum hold a stop starts; a release is reported when it takes effect.
    """

    stop: bool
    source: str = ''
    hold_s: float = 0.0
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        if self.stop:
            hold = f' (at least {self.hold_s:g} s)' if self.hold_s > 0.0 else ''
            return f'operator stop{_by(self.source)}: insertion held{hold}'
        return f'operator stop released{_by(self.source)}'


@dataclass(frozen=True)
class StopRepeated:
    """A stop request while already stopped (``source``): the minimum hold starts again."""

    source: str = ''
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return f'operator stop{_by(self.source)} again: minimum hold restarted'


@dataclass(frozen=True)
class ReleasePending:
    """A release (robot/stop false) by ``source`` takes effect ``wait_s`` later (minimum hold)."""

    source: str = ''
    wait_s: float = 0.0
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return (f'release{_by(self.source)} requested: takes effect after the minimum hold '
                f'({self.wait_s:.3f} s from now)')


@dataclass(frozen=True)
class ReleaseIgnored:
    """A release (robot/stop false) by ``source`` while nothing was held."""

    source: str = ''
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return f'release{_by(self.source)}: nothing held'


@dataclass(frozen=True)
class ReleaseByOther:
    """A release by ``source`` of a stop requested by another publisher, ``stopped_by``."""

    source: str
    stopped_by: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return (f'release by {self.source or "an unknown publisher"} of a stop by '
                f'{self.stopped_by or "an unknown publisher"} (another publisher): it waits '
                'for the minimum hold')


@dataclass(frozen=True)
class Latched:
    """A watchdog halt is latched: held until an explicit resume with fresh inputs."""

    reason: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return (f'watchdog halt latched ({self.reason}): holding until robot/stop false with '
                'fresh inputs')


@dataclass(frozen=True)
class ResumeRefused:
    """A resume request was refused (a stale input, or the run has ended): ``reason``."""

    reason: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return f'resume refused: {self.reason}'


@dataclass(frozen=True)
class Resumed:
    """A latched watchdog halt was released by a resume request (``after`` its reason)."""

    after: str
    source: str = ''
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        frm = f' from {self.source}' if self.source else ''
        return f'resumed by robot/stop false{frm} after {self.after}'


@dataclass(frozen=True)
class FaultHalt:
    """
    A fault halts the insertion at once and latches (``reason``).

    An untrusted input (a second publisher, a changed publisher), a clock fault, a run of
    implausible tips: never resumed automatically, only by robot/stop false with trusted,
    fresh inputs.
    """

    reason: str
    level: ClassVar[Level] = Level.ERROR

    def __str__(self) -> str:
        return (f'halted: {self.reason}; latched until robot/stop false with trusted, fresh '
                'inputs')


@dataclass(frozen=True)
class AutoResumeOff:
    """``watchdog_auto_resume`` no longer applies (``reason``) until an explicit release."""

    reason: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return (f'auto-resume disabled ({self.reason}): a halt now needs robot/stop false with '
                'fresh inputs')


@dataclass(frozen=True)
class PublisherReleased:
    """An explicit release accepts the new single publisher of ``topic`` (``source`` asked)."""

    topic: str
    source: str = ''
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return (f'explicit release{_by(self.source)}: the new publisher of {self.topic} is '
                'trusted from now on')


@dataclass(frozen=True)
class Waiting:
    """Required inputs have not arrived yet (``missing``, e.g. 'no mpc/command yet')."""

    missing: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return f'waiting: {self.missing}; insertion held'


@dataclass(frozen=True)
class InputsArrived:
    """Every required input has arrived (fresh) at least once: the insertion may start."""

    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return 'every required input has arrived: insertion may start'


@dataclass(frozen=True)
class PlanRefused:
    """A plan was refused as a whole (``reason``): not executed, not a controller heartbeat."""

    reason: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return f'plan refused: {self.reason} (not executed, not a controller heartbeat)'


@dataclass(frozen=True)
class TipRefused:
    """A tip failed a plausibility gate (``reason``): not a tracking heartbeat."""

    reason: str
    level: ClassVar[Level] = Level.WARNING

    def __str__(self) -> str:
        return f'implausible tip refused: {self.reason}'


@dataclass(frozen=True)
class RunEnded:
    """The hold timed out: the run is over and never resumes (``reason``)."""

    reason: str
    level: ClassVar[Level] = Level.ERROR

    def __str__(self) -> str:
        return f'watchdog: {self.reason}'


Event = Union[WatchdogHalt, InputsFresh, FlipDropped, WaitEnded, Waiting, InputsArrived,
              StopChanged, StopRepeated, ReleasePending, ReleaseIgnored, ReleaseByOther,
              Latched, FaultHalt, AutoResumeOff, PublisherReleased, ResumeRefused, Resumed,
              RunEnded, PlanRefused, TipRefused]
