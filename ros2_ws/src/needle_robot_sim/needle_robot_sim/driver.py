"""
The robot driver's cycle: the robot core under the fail-safe policy (ROS-free).

``RobotDriver.cycle`` is what the robot_driver node does at each timer tick, with the messages
already converted: the start wait, a stop request, a tracking heartbeat and the plans go in,
the robot steps, its events pass through the ``SafetyPolicy`` (which may latch a watchdog halt
or end the run), and the joint sample, the status text and the events of the cycle come out.
The policy's ``hold`` is applied to the robot as its stop before and after the step.
"""

from dataclasses import dataclass
from typing import Optional, Sequence

from needle_robot_sim.actuators import JointSample
from needle_robot_sim.events import Event
from needle_robot_sim.robot import RobotSim
from needle_robot_sim.safety import SafetyPolicy

MAX_STEP_S = 1.0  # a longer gap between cycles (a stalled timer) is stepped as 1 s


@dataclass(frozen=True)
class DriverCycle:
    """One cycle's output: the joint sample, the driver status and the events (oldest first)."""

    sample: JointSample
    status: str
    events: tuple[Event, ...]


class RobotDriver:
    """
    The robot core (``RobotSim``, any actuators) driven under a ``SafetyPolicy``.

    Parameters
    ----------
    robot : the robot core (its watchdog enabled or not as wanted).
    policy : the fail-safe policy; while it holds (e.g. waiting for subscribers) the robot is
        stopped from the start.

    """

    def __init__(self, robot: RobotSim, policy: SafetyPolicy) -> None:
        self.robot = robot
        self.policy = policy
        self._applied_stop: Optional[bool] = None
        if policy.hold:
            robot.set_stop(True)

    def cycle(self, dt_s: float, now_s: float, *, subscribers: int = 0,
              stop: Optional[bool] = None, tracking: bool = False,
              plans: Sequence[Sequence[float]] = ()) -> DriverCycle:
        """
        Run one driver cycle.

        Parameters
        ----------
        dt_s : time since the last cycle (s); stepped as at most ``MAX_STEP_S``.
        now_s : the driver clock (s), for the hold timeout.
        subscribers : joint-state subscribers matched now (for the start wait).
        stop : the last robot/stop request since the last cycle (None: none arrived).
        tracking : a tracker output arrived since the last cycle (heartbeat).
        plans : the plans (flip depths, m) received since the last cycle, oldest first.

        """
        policy = self.policy
        robot = self.robot
        events: list[Event] = []
        events += policy.note_subscribers(subscribers)
        if stop is not None:
            events += policy.request_stop(stop)
        if tracking:
            robot.note_tracking()
        for plan in plans:
            robot.set_plan(plan)
        self._apply_stop()
        sample = robot.step(min(dt_s, MAX_STEP_S))
        for event in robot.take_events():
            events += policy.on_robot_event(event, now_s)
        events += policy.check_hold(now_s)
        self._apply_stop()
        return DriverCycle(sample, policy.status(robot.status, subscribers), tuple(events))

    def _apply_stop(self) -> None:
        stop = self.policy.hold
        if stop != self._applied_stop:
            self.robot.set_stop(stop)
            self._applied_stop = stop
