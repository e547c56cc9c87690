"""
The hardware seam of the robot driver: the three axes as an ``Actuators`` protocol.

ROS-free.  The driver core (``robot.RobotDriverCore``) runs its limits, flip plan and watchdog at
every control tick and drives the axes through this protocol, in this order within one tick:

1. ``read()`` for the insertion state, then either ``hold_insertion()`` (halted) or
   ``drive_insertion(velocity_mps, h_s)`` with the speed-, acceleration- and depth-limited
   velocity the driver computed;
2. ``read()`` again: the flips whose depth the insertion has reached are executed;
3. ``drive_rotation(angle_rad, h_s)`` with the bevel angle the flip plan asks for (0, pi, ...);
4. ``drive_probe(position_m, h_s)`` with the image plane ``probe_offset_m`` behind the tip.

A backend is a class called with the driver's ``RobotConfig`` that has these five methods;
optionally ``reconfigured(config)`` (the run-time settings changed, e.g. ``max_depth_m``) and
``run_ticks`` (several quiet ticks at once, ``RobotDriverCore._run_ticks``), and, for a
simulation only, ``sim_clock(rate_factor, publish_hz, tick_hz)``: the simulated clock the
stages run on when the run is not at wall time (an object with ``advance(wall_s) -> dt_s``,
``now_ns``, ``started``, ``publish_due()`` and ``tick_period_s``, as
``needle_sim.clock.SimClock``), which the node publishes on /clock; a hardware backend has
none, and the node refuses ``clock_rate_factor`` > 0 with it.  The
``robot_driver`` node loads it by its ``actuators`` parameter (``load_actuators``: an entry
point of the ``needle_robot.actuators`` group or ``module:Class``); ``needle_sim.stages.SimStages``
is the simulated one.  ``needle_robot.contract.check_actuators`` is the contract every backend
passes (docs/architecture.md, "A hardware backend").
"""

from dataclasses import dataclass
import importlib
import importlib.metadata
import math
from typing import Any, Callable, Protocol

ENTRY_POINTS = 'needle_robot.actuators'  # entry-point group of the actuator backends
RPM_300 = 300.0 * 2.0 * math.pi / 60.0  # rad/s, the rotation speed limit


def clip(value: float, lo: float, hi: float) -> float:
    """``value`` limited to [lo, hi] (the same float as numpy.clip, without its overhead)."""
    return lo if value < lo else hi if value > hi else value


@dataclass(frozen=True)
class JointReading:
    """Positions (m, rad, m) and velocities (m/s, rad/s, m/s) of the three axes."""

    insertion: float
    rotation: float
    probe: float
    insertion_vel: float
    rotation_vel: float
    probe_vel: float


@dataclass(frozen=True)
class JointSample:
    """Joint positions (m, rad, m) and velocities at time ``t`` (s)."""

    t: float
    insertion: float
    rotation: float
    probe: float
    insertion_vel: float
    rotation_vel: float
    probe_vel: float


class Actuators(Protocol):
    """
    Insertion, rotation and probe axes, commanded and read once per control tick.

    ``h_s`` is the tick length (s).  A simulation advances its models by ``h_s``; a hardware
    backend sends the set-point (or keeps it for its next write) and returns at once, the tick
    being the time between calls.  Positions are the joint coordinates of the contract:
    insertion depth (m, 0 at the entry point), bevel angle (rad), probe position (m).
    """

    def read(self) -> JointReading:
        """Return the current positions and velocities of the three axes."""

    def hold_insertion(self) -> None:
        """Zero the insertion velocity at once and hold the position (a halt)."""

    def drive_insertion(self, velocity_mps: float, h_s: float) -> None:
        """Move the insertion axis at ``velocity_mps`` (already limited) for one tick."""

    def drive_rotation(self, angle_rad: float, h_s: float) -> None:
        """Drive the bevel rotation towards ``angle_rad`` for one tick."""

    def drive_probe(self, position_m: float, h_s: float) -> None:
        """Drive the probe stage towards ``position_m`` for one tick."""


def load_actuators(spec: str) -> Callable[[Any], Actuators]:
    """
    The backend class named by ``spec`` (entry point of needle_robot.actuators, or module:Class).

    Raises ``ValueError`` with a one-line reason when it cannot be found or loaded.
    """
    spec = spec.strip()
    found = [ep for ep in importlib.metadata.entry_points(group=ENTRY_POINTS)
             if ep.name == spec]
    target = found[0].value if found else spec
    module_name, sep, attr = target.partition(':')
    if not sep or not module_name or not attr:
        names = sorted(ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINTS))
        raise ValueError(f"actuators '{spec}': not an entry point of {ENTRY_POINTS} "
                         f'({", ".join(names) or "none installed"}) nor module:Class')
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"actuators '{spec}': cannot import {module_name} ({exc}); install "
                         'the package of the backend or name another one') from None
    obj = module
    for part in attr.split('.'):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ValueError(f"actuators '{spec}': {module_name} has no {attr}")
    missing = [m for m in ('read', 'hold_insertion', 'drive_insertion', 'drive_rotation',
                           'drive_probe') if not callable(getattr(obj, m, None))]
    if not callable(obj) or missing:
        raise ValueError(f"actuators '{spec}': {target} is no Actuators backend (lacks "
                         f'{", ".join(missing) or "a constructor"})')
    return obj
