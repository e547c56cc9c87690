"""
The hardware seam of the robot driver: the three axes as an ``Actuators`` protocol.

ROS-free.  The driver core (``robot.RobotSim``) runs its limits, flip plan and watchdog at every
control tick and drives the axes through this protocol, in this order within one tick:

1. ``read()`` for the insertion state, then either ``hold_insertion()`` (halted) or
   ``drive_insertion(velocity_mps, h_s)`` with the speed-, acceleration- and depth-limited
   velocity the driver computed;
2. ``read()`` again: the flips whose depth the insertion has reached are executed;
3. ``drive_rotation(angle_rad, h_s)`` with the bevel angle the flip plan asks for (0, pi, ...);
4. ``drive_probe(position_m, h_s)`` with the image plane ``probe_offset_m`` behind the tip.

``stages.SimStages`` (motor and stage models under their PIDs) is the simulated implementation;
a hardware backend (e.g. a serial motion controller) is another class with these five methods,
passed as ``RobotSim(config, actuators=...)`` (see docs/needle_robot_sim.md).
"""

from dataclasses import dataclass
from typing import Protocol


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
