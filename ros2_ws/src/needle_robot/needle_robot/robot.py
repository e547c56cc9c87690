"""
Robot driver core: insertion stage, bevel rotation and ultrasound-probe stage (paper Sec. 7).

ROS-free and deterministic; imports no simulator.  ``RobotDriverCore.step(dt)`` advances the
3-DoF robot at
``control_rate_hz``; each control tick runs three parts, each in its own module:

- safety (``safety.Watchdog``): halts the insertion when the tracker's or the controller's
  output is stale, and an operator stop (``set_stop``) halts it at once (velocity 0 in the same
  step) and holds;
- limits (here): the insertion runs at constant speed towards the maximum depth, speed and
  acceleration limited, decelerating to stop exactly there, or at the controller's depth limit
  (``set_depth_limit``: before an obstacle no plan clears), which ends the run;
- the flip plan (``flip_plan.FlipPlan``): each executed plan depth flips the bevel by 180
  degrees (target angle 0, pi, 0, ...); ``check_plan`` says why a plan must be refused
  (``plan_limits``: the lead and spacing a flip needs at the insertion speed, the maximum depth
  and count), and a flip the insertion has passed is dropped and reported, never executed late;

and drives the axes through the ``actuators.Actuators`` protocol it is given: the simulated
stages (``needle_sim.stages.SimStages``: rotation motor under a cascaded PID, probe stage under
a PID keeping the image plane ``probe_offset_m`` behind the tip) or a hardware backend, as
``RobotDriverCore(config, SimStages(config))``.  The driver node's fail-safe
latch/hold/resume policy on top of this core is ``safety.SafetyPolicy`` (``driver.py``).
``reconfigure`` applies the settings that may change at run time (limits, timeouts, plan
checks).
"""

from dataclasses import dataclass, replace
import math
from typing import Optional, Sequence

from needle_robot.actuators import Actuators, clip, JointSample, RPM_300
from needle_robot.events import Event, InputsFresh
from needle_robot.flip_plan import FlipPlan, PlanLimits
from needle_robot.safety import Watchdog

LIMIT_TOL_M = 1e-5  # the needle is at the depth limit within this [m]

__all__ = ['JointSample', 'RobotConfig', 'RobotDriverCore', 'RPM_300']


@dataclass(frozen=True)
class RobotConfig:
    """
    Driver settings (SI units).

    Attributes
    ----------
    insertion_speed_mps : commanded insertion speed (m/s), clamped to ``max_speed_mps``.
    max_depth_m : insertion stops there (m).
    max_speed_mps, max_accel_mps2 : insertion stage limits.
    max_rotation_rate_rad_s : rotation speed limit (rad/s), <= 300 rpm.
    control_rate_hz : internal loop rate of the three joint loops (Hz).
    probe_offset_m : image plane this far behind the tip (m).
    flip_same_tol_m : a plan depth within this of an executed or pending flip is that flip (an
        executed one is not repeated).
    flip_time_s : time a 180-degree flip takes (s; 0.2 s bounds the simulated stage's step
        response); the insertion covers speed x this while flipping: the lead a new flip
        needs and the least spacing of two flips.
    max_plan_flips : most flip depths one plan may hold.
    tracking_timeout_s, command_timeout_s : watchdog timeouts (s); <= 0 disables that check.
    watchdog_auto_resume : resume insertion once both streams are fresh again.

    """

    insertion_speed_mps: float = 2e-3
    max_depth_m: float = 0.14
    max_speed_mps: float = 0.01
    max_accel_mps2: float = 0.05
    max_rotation_rate_rad_s: float = RPM_300
    control_rate_hz: float = 1000.0
    probe_offset_m: float = 1e-3
    flip_same_tol_m: float = 5e-4
    flip_time_s: float = 0.2
    max_plan_flips: int = 20
    tracking_timeout_s: float = 0.5
    command_timeout_s: float = 2.0
    watchdog_auto_resume: bool = True

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, bool):
                continue
            if not math.isfinite(value):
                raise ValueError(f'RobotConfig.{name} must be finite, got {value}')
        positive = ('max_depth_m', 'max_speed_mps', 'max_accel_mps2', 'max_rotation_rate_rad_s')
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f'RobotConfig.{name} must be > 0, got {getattr(self, name)}')
        nonneg = ('insertion_speed_mps', 'probe_offset_m', 'flip_same_tol_m', 'flip_time_s')
        for name in nonneg:
            if getattr(self, name) < 0.0:
                raise ValueError(f'RobotConfig.{name} must be >= 0, got {getattr(self, name)}')
        if isinstance(self.max_plan_flips, bool) or not isinstance(self.max_plan_flips, int) \
                or self.max_plan_flips < 1:
            raise ValueError(f'RobotConfig.max_plan_flips must be an int >= 1, '
                             f'got {self.max_plan_flips!r}')
        if self.control_rate_hz < 500.0:
            raise ValueError(f'RobotConfig.control_rate_hz must be >= 500, '
                             f'got {self.control_rate_hz}')
        if self.max_rotation_rate_rad_s > RPM_300 + 1e-9:
            raise ValueError(f'RobotConfig.max_rotation_rate_rad_s must be <= {RPM_300:.4f} '
                             f'(300 rpm), got {self.max_rotation_rate_rad_s}')


class RobotDriverCore:
    """
    The robot driver core over its actuators (the simulated stages or a hardware backend).

    Time is the robot's own clock (``time_s``), advanced by ``step``; heartbeat times given to
    ``note_tracking``/``note_command`` are on the same clock (default: now).  Events (typed,
    ``events.py``) are queued for ``take_events``; ``messages`` keeps their text.

    Parameters
    ----------
    config : the driver settings (limits, plan tolerances, watchdog, simulated stages).
    actuators : the axes to drive (``actuators.Actuators``), e.g.
        ``needle_sim.stages.SimStages(config)``.  Its optional ``reconfigured(config)`` is
        called after ``reconfigure``, its optional ``run_ticks`` runs quiet ticks fused
        (``_run_ticks``).

    """

    def __init__(self, config: RobotConfig, actuators: Actuators) -> None:
        self.config = config
        cfg = self.config
        self._act: Actuators = actuators
        self._reconfigured = getattr(actuators, 'reconfigured', None)
        self._fused = getattr(actuators, 'run_ticks', None)
        self._plan = FlipPlan(cfg.flip_same_tol_m)
        self._watchdog = Watchdog(cfg.tracking_timeout_s, cfg.command_timeout_s,
                                  cfg.watchdog_auto_resume)
        self._t = 0.0
        self._stopped = False
        # the controller's depth limit (mpc/depth_limit): the insertion stops there, for good
        self._depth_limit = math.inf
        self._limit_reason = ''
        self._limit_reached: Optional[float] = None
        self._max_accel_seen = 0.0
        self._events: list[Event] = []
        self.messages: list[str] = []  # human-readable events (warnings), newest last

    # -- settings -----------------------------------------------------------------------------
    RUNTIME = ('insertion_speed_mps', 'max_depth_m', 'max_speed_mps', 'max_accel_mps2',
               'flip_same_tol_m', 'flip_time_s', 'max_plan_flips', 'tracking_timeout_s',
               'command_timeout_s')

    def reconfigure(self, **changes: object) -> None:
        """
        Apply new values of the ``RUNTIME`` settings now (validated as a whole first).

        Raises ``ValueError`` (nothing changed) for an invalid value or another setting.  A new
        ``max_depth_m`` also moves the end of the simulated insertion travel (the actuators'
        ``reconfigured``).
        """
        other = sorted(set(changes) - set(self.RUNTIME))
        if other:
            raise ValueError(f'RobotDriverCore.reconfigure: {other} cannot change at run time')
        cfg = replace(self.config, **changes)  # validates
        self._watchdog.set_timeouts(cfg.tracking_timeout_s, cfg.command_timeout_s)
        self._plan.same_tol_m = cfg.flip_same_tol_m
        self.config = cfg
        if self._reconfigured is not None:
            self._reconfigured(cfg)

    @property
    def speed_mps(self) -> float:
        """Insertion speed the plan checks assume (m/s): commanded, or faster if moving so."""
        cfg = self.config
        return max(min(cfg.insertion_speed_mps, cfg.max_speed_mps),
                   abs(self._act.read().insertion_vel))

    def plan_limits(self) -> PlanLimits:
        """The plan checks now: lead and spacing = speed x ``flip_time_s``, depth, count."""
        cfg = self.config
        speed = self.speed_mps
        flip_m = speed * cfg.flip_time_s
        return PlanLimits(max_depth_m=cfg.max_depth_m, max_flips=cfg.max_plan_flips,
                          lead_m=flip_m, spacing_m=flip_m, speed_mps=speed)

    def check_plan(self, depths_m: Sequence[float]) -> str:
        """Why the plan ``depths_m`` must be refused as a whole now ('' when it may count)."""
        return self._plan.check(depths_m, self._act.read().insertion, self.plan_limits())

    # -- commands -----------------------------------------------------------------------------
    def set_plan(self, depths_m: Sequence[float]) -> list[str]:
        """
        Replace the rotation plan with ``depths_m`` (m, planned 180-degree flips).

        Depths of executed flips (within ``flip_same_tol_m``) are ignored, those of pending
        ones stay pending; a depth the insertion has passed is dropped with a warning (never
        executed late).  No checks (``check_plan`` is the driver's); counts as a controller
        heartbeat.  Returns the warnings (also appended to ``messages``).
        """
        dropped = self._plan.set(depths_m, self._act.read().insertion)
        self._watchdog.note_command(self._t)
        for event in dropped:
            self._report(event)
        return [str(event) for event in dropped]

    def set_stop(self, stop: bool) -> None:
        """Emergency stop (True: halt insertion at once and hold; False: release the stop)."""
        self._stopped = bool(stop)
        if self._stopped:
            self._act.hold_insertion()

    def set_depth_limit(self, limit_m: float, reason: str = '') -> None:
        """
        The deepest insertion allowed now (m; inf: none), e.g. before an obstacle no plan clears.

        The insertion decelerates to stop at the limit (at once if it is behind the needle);
        once the needle reaches it the run ends (``status`` ``ended: ...``) whatever
        later limits say: a needle at rest cannot steer, so nothing would change.
        """
        if math.isnan(limit_m):
            raise ValueError('RobotDriverCore.set_depth_limit: the limit must not be NaN')
        if self._limit_reached is None:
            self._depth_limit = float(limit_m)
            self._limit_reason = reason

    @property
    def limit_reached_m(self) -> Optional[float]:
        """The depth at which the insertion stopped on the depth limit (None: it has not)."""
        return self._limit_reached

    def note_tracking(self, t: Optional[float] = None) -> None:
        """Record that a tracker output arrived (heartbeat) at robot time ``t`` (default now)."""
        self._watchdog.note_tracking(self._t if t is None else float(t))

    def note_command(self, t: Optional[float] = None) -> None:
        """Record a controller output (heartbeat) at robot time ``t`` (default now)."""
        self._watchdog.note_command(self._t if t is None else float(t))

    def set_watchdog_enabled(self, enabled: bool) -> None:
        self._watchdog.set_enabled(enabled)

    @property
    def watchdog_enabled(self) -> bool:
        return self._watchdog.enabled

    def take_events(self) -> list[Event]:
        """The events since the last call, oldest first (the queue is emptied)."""
        events, self._events = self._events, []
        return events

    def _report(self, event: Event) -> None:
        self._events.append(event)
        self.messages.append(str(event))

    # -- state --------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._t

    @property
    def sample(self) -> JointSample:
        r = self._act.read()
        return JointSample(self._t, r.insertion, r.rotation, r.probe, r.insertion_vel,
                           r.rotation_vel, r.probe_vel)

    @property
    def rotation_target(self) -> float:
        return self._plan.rotation_target

    @property
    def executed_flips(self) -> tuple[float, ...]:
        """Plan depths executed so far (m), in execution order."""
        return self._plan.executed

    @property
    def pending_flips(self) -> tuple[float, ...]:
        return self._plan.pending

    @property
    def max_accel_seen(self) -> float:
        """Largest insertion acceleration commanded so far (m/s^2), stops excluded."""
        return self._max_accel_seen

    @property
    def status(self) -> str:
        """``running``, ``done: reached ...``, or ``halted: <reason>``."""
        if self._stopped:
            return 'halted: stop requested'
        reason = self._watchdog.halt_reason
        if reason:
            return f'halted: {reason}'
        if self._limit_reached is not None:
            why = f' ({self._limit_reason})' if self._limit_reason else ''
            return (f'ended: stopped on the depth limit at {self._limit_reached * 1e3:.2f} mm'
                    f'{why}')
        if self._act.read().insertion >= self.config.max_depth_m - 1e-12:
            return f'done: reached maximum depth {self.config.max_depth_m * 1e3:.1f} mm'
        return 'running'

    @property
    def halted(self) -> bool:
        return (self._stopped or bool(self._watchdog.halt_reason)
                or self._limit_reached is not None)

    # -- simulation ---------------------------------------------------------------------------
    def step(self, dt: float) -> JointSample:
        """Advance ``dt`` seconds (internally at ``control_rate_hz``); return the new sample."""
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f'RobotDriverCore.step: dt must be finite and >= 0, got {dt}')
        h_max = 1.0 / self.config.control_rate_hz
        n = int(math.ceil(dt / h_max - 1e-9)) if dt > 0.0 else 0
        t_end = self._quiet_until(n, dt / n) if n else None
        if t_end is not None:
            self._run_ticks(n, dt / n, t_end)
        else:
            for _ in range(n):
                self._tick(dt / n)
        return self.sample

    def _quiet_until(self, n: int, h: float) -> Optional[float]:
        """
        The last tick's time if ``n`` ticks of ``h`` can run fused (``_run_ticks``), else None.

        They can on actuators with a ``run_ticks`` (the simulated stages), while inserting, with
        the watchdog fresh at the last tick's time.  A watchdog fresh at the last tick is fresh
        at every earlier one (the ages only grow), so none of the ticks would report an event or
        hold the insertion.  The time is summed tick by tick, as ``_tick`` advances the clock.
        """
        if self._fused is None or self._stopped or self._watchdog.halt_reason:
            return None
        t = self._t
        for _ in range(n):
            t += h
        return None if self._watchdog.reason(t) else t

    def _run_ticks(self, n: int, h: float, t_end: float) -> None:
        """
        ``n`` calls of ``_tick(h)`` with nothing to report, fused by the actuators' ``run_ticks``.

        ``t_end`` is the clock after them (``_quiet_until``).  The backend runs the same
        floating-point operations in the same order as ``_tick`` and its ``drive_*`` methods
        (``needle_sim.stages.SimStages.run_ticks``; bit-identical,
        tests/needle_robot/test_sim_robot_fused.py) and returns the largest commanded
        acceleration and the depth at which the depth limit was reached (None: not in these
        ticks).
        """
        cfg = self.config
        limit = self._depth_limit
        max_acc, reached = self._fused(
            n, h, self._plan, cfg, min(cfg.max_depth_m, limit), limit,
            self._limit_reached is None and limit < cfg.max_depth_m, self._max_accel_seen)
        self._t, self._max_accel_seen = t_end, max_acc
        if reached is not None:
            self._limit_reached = reached

    def _tick(self, h: float) -> None:
        cfg = self.config
        act = self._act
        self._t += h
        event = self._watchdog.update(self._t)
        if event is not None:
            if isinstance(event, InputsFresh) and self._stopped:
                event = InputsFresh(resumed=False)
            self._report(event)
        # insertion: constant speed, speed and acceleration limited, stopping at the max depth
        if self._stopped or self._watchdog.halt_reason:
            act.hold_insertion()
        else:
            now = act.read()
            a_max = cfg.max_accel_mps2
            v_cmd = min(cfg.insertion_speed_mps, cfg.max_speed_mps)
            end = min(cfg.max_depth_m, self._depth_limit)
            remaining = end - now.insertion
            v_cmd = min(v_cmd, math.sqrt(max(2.0 * a_max * remaining, 0.0)))
            dv = clip(v_cmd - now.insertion_vel, -a_max * h, a_max * h)
            self._max_accel_seen = max(self._max_accel_seen, abs(dv) / h)
            act.drive_insertion(float(now.insertion_vel + dv), h)
        depth = act.read().insertion
        if (self._limit_reached is None and self._depth_limit < cfg.max_depth_m
                and depth >= self._depth_limit - LIMIT_TOL_M):
            self._limit_reached = depth
        self._plan.advance(depth)  # flips due at this depth
        act.drive_rotation(self._plan.rotation_target, h)
        act.drive_probe(depth - cfg.probe_offset_m, h)  # image plane behind the tip
