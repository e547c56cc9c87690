"""
Typed events of the robot driver core (ROS-free).

The cores emit these instead of log lines; a node logs ``str(event)`` at ``event.level`` and
nothing parses the text.  Robot core (``robot.RobotSim``, every control tick): ``WatchdogHalt``,
``InputsFresh``, ``FlipDropped``.  Fail-safe policy (``safety.SafetyPolicy``, every driver
cycle): ``WaitEnded``, ``StopChanged``, ``Latched``, ``ResumeRefused``, ``Resumed``,
``RunEnded``.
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
    """A planned flip depth (m) already passed by more than the late tolerance: not executed."""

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


@dataclass(frozen=True)
class StopChanged:
    """The operator stop (robot/stop) changed to ``stop``."""

    stop: bool
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return 'operator stop: insertion held' if self.stop else 'operator stop released'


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
    level: ClassVar[Level] = Level.INFO

    def __str__(self) -> str:
        return f'resumed by robot/stop false after {self.after}'


@dataclass(frozen=True)
class RunEnded:
    """The hold timed out: the run is over and never resumes (``reason``)."""

    reason: str
    level: ClassVar[Level] = Level.ERROR

    def __str__(self) -> str:
        return f'watchdog: {self.reason}'


Event = Union[WatchdogHalt, InputsFresh, FlipDropped, WaitEnded, StopChanged, Latched,
              ResumeRefused, Resumed, RunEnded]
