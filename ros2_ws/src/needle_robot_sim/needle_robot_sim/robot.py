"""
Robot driver core: insertion stage, bevel rotation and ultrasound-probe stage (paper Sec. 7).

ROS-free and deterministic.  ``RobotSim.step(dt)`` advances a simulated 3-DoF robot:

- insertion: constant speed towards a maximum depth, acceleration and speed limited; a stop
  halts it at once (velocity set to 0 in the same step) and holds;
- rotation: a motor (inertia + viscous friction, torque limit, speed limit 300 rpm) under a
  cascaded PID position loop run at ``control_rate_hz`` (>= 500 Hz); each executed plan depth
  flips the bevel by 180 degrees (target angle 0, pi, 0, ...);
- probe: a stage (mass + friction, force and speed limits) under a PID keeping the image plane
  ``probe_offset_m`` behind the tip;
- a watchdog halting insertion when the tracker's or the controller's output is stale.
"""

from dataclasses import dataclass
import math
from typing import Optional, Sequence

import numpy as np

RPM_300 = 300.0 * 2.0 * math.pi / 60.0  # rad/s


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
    rot_inertia_kg_m2, rot_friction_nms, rot_max_torque_nm : rotation motor model.
    rot_kp, rot_ki, rot_kd : outer position PID (rad/s per rad, per rad s, per rad/s).
    rot_kv : inner velocity loop gain (N m per rad/s).
    probe_offset_m : image plane this far behind the tip (m).
    probe_mass_kg, probe_friction_ns_m, probe_max_force_n, probe_max_speed_mps : probe stage.
    probe_kp, probe_ki, probe_kd : probe PID (N/m, N/(m s), N s/m).
    flip_same_tol_m : a plan depth within this of an executed flip is that flip (not repeated).
    flip_late_tol_m : a plan depth passed by less than this is executed at once; older dropped.
    tracking_timeout_s, command_timeout_s : watchdog timeouts (s); <= 0 disables that check.
    watchdog_auto_resume : resume insertion once both streams are fresh again.

    """

    insertion_speed_mps: float = 2e-3
    max_depth_m: float = 0.14
    max_speed_mps: float = 0.01
    max_accel_mps2: float = 0.05
    max_rotation_rate_rad_s: float = RPM_300
    control_rate_hz: float = 1000.0
    rot_inertia_kg_m2: float = 2e-5
    rot_friction_nms: float = 1e-4
    rot_max_torque_nm: float = 0.05
    rot_kp: float = 60.0
    rot_ki: float = 5.0
    rot_kd: float = 0.0
    rot_kv: float = 0.01
    probe_offset_m: float = 1e-3
    probe_mass_kg: float = 0.5
    probe_friction_ns_m: float = 5.0
    probe_max_force_n: float = 20.0
    probe_max_speed_mps: float = 0.02
    probe_kp: float = 4000.0
    probe_ki: float = 8000.0
    probe_kd: float = 100.0
    flip_same_tol_m: float = 5e-4
    flip_late_tol_m: float = 1e-3
    tracking_timeout_s: float = 0.5
    command_timeout_s: float = 2.0
    watchdog_auto_resume: bool = True

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, bool):
                continue
            if not math.isfinite(value):
                raise ValueError(f'RobotConfig.{name} must be finite, got {value}')
        positive = ('max_depth_m', 'max_speed_mps', 'max_accel_mps2', 'max_rotation_rate_rad_s',
                    'rot_inertia_kg_m2', 'rot_max_torque_nm', 'rot_kp', 'rot_kv',
                    'probe_mass_kg', 'probe_max_force_n', 'probe_max_speed_mps', 'probe_kp')
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f'RobotConfig.{name} must be > 0, got {getattr(self, name)}')
        nonneg = ('insertion_speed_mps', 'rot_friction_nms', 'rot_ki', 'rot_kd',
                  'probe_offset_m', 'probe_friction_ns_m', 'probe_ki', 'probe_kd',
                  'flip_same_tol_m', 'flip_late_tol_m')
        for name in nonneg:
            if getattr(self, name) < 0.0:
                raise ValueError(f'RobotConfig.{name} must be >= 0, got {getattr(self, name)}')
        if self.control_rate_hz < 500.0:
            raise ValueError(f'RobotConfig.control_rate_hz must be >= 500, '
                             f'got {self.control_rate_hz}')
        if self.max_rotation_rate_rad_s > RPM_300 + 1e-9:
            raise ValueError(f'RobotConfig.max_rotation_rate_rad_s must be <= {RPM_300:.4f} '
                             f'(300 rpm), got {self.max_rotation_rate_rad_s}')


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


class RobotSim:
    """
    The simulated robot and its driver logic.

    Time is the robot's own clock (``time_s``), advanced by ``step``; heartbeat times given to
    ``note_tracking``/``note_command`` are on the same clock (default: now).
    """

    def __init__(self, config: Optional[RobotConfig] = None) -> None:
        self.config = config if config is not None else RobotConfig()
        self._t = 0.0
        self._x = 0.0
        self._v = 0.0
        self._th = 0.0
        self._om = 0.0
        self._th_target = 0.0
        self._rot_int = 0.0
        self._p = -self.config.probe_offset_m
        self._pv = 0.0
        self._p_int = 0.0
        self._p_prev_err: Optional[float] = None
        self._stopped = False
        self._halt_reason = ''
        self._pending: list[float] = []
        self._executed: list[float] = []
        self._flips_done = 0
        self._last_tip: Optional[float] = None
        self._last_cmd: Optional[float] = None
        self._watchdog_enabled = True
        self._max_accel_seen = 0.0
        self.messages: list[str] = []  # human-readable events (warnings), newest last

    # -- commands -----------------------------------------------------------------------------
    def set_plan(self, depths_m: Sequence[float]) -> list[str]:
        """
        Replace the rotation plan with ``depths_m`` (m, planned 180-degree flips).

        Depths already executed (within ``flip_same_tol_m``) are ignored; a depth passed by at
        most ``flip_late_tol_m`` is executed at once; older ones are dropped with a warning.
        Counts as a controller heartbeat.  Returns the warnings (also appended to ``messages``).
        """
        vals = [float(d) for d in depths_m]
        for d in vals:
            if not math.isfinite(d):
                raise ValueError(f'RobotSim.set_plan: depth must be finite, got {d}')
        cfg = self.config
        self._last_cmd = self._t
        warnings = []
        pending = []
        for d in sorted(vals):
            if any(abs(d - e) <= cfg.flip_same_tol_m for e in self._executed):
                continue
            if d >= self._x:
                pending.append(d)
            elif self._x - d <= cfg.flip_late_tol_m:
                self._flip(d)
            else:
                warnings.append(f'dropped rotation planned at {d * 1e3:.2f} mm: already at '
                                f'{self._x * 1e3:.2f} mm')
        self._pending = pending
        self.messages.extend(warnings)
        return warnings

    def set_stop(self, stop: bool) -> None:
        """Emergency stop (True: halt insertion at once and hold; False: resume if safe)."""
        self._stopped = bool(stop)
        if self._stopped:
            self._v = 0.0

    def note_tracking(self, t: Optional[float] = None) -> None:
        """Record that a tracker output arrived (heartbeat) at robot time ``t`` (default now)."""
        self._last_tip = self._t if t is None else float(t)

    def note_command(self, t: Optional[float] = None) -> None:
        """Record a controller output (heartbeat) at robot time ``t`` (default now)."""
        self._last_cmd = self._t if t is None else float(t)

    def set_watchdog_enabled(self, enabled: bool) -> None:
        self._watchdog_enabled = bool(enabled)

    def _flip(self, depth: float) -> None:
        self._executed.append(depth)
        self._flips_done += 1
        self._th_target = math.pi if self._flips_done % 2 == 1 else 0.0

    # -- state --------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._t

    @property
    def sample(self) -> JointSample:
        return JointSample(self._t, self._x, self._th, self._p, self._v, self._om, self._pv)

    @property
    def rotation_target(self) -> float:
        return self._th_target

    @property
    def executed_flips(self) -> tuple[float, ...]:
        """Plan depths executed so far (m), in execution order."""
        return tuple(self._executed)

    @property
    def pending_flips(self) -> tuple[float, ...]:
        return tuple(self._pending)

    @property
    def max_accel_seen(self) -> float:
        """Largest insertion acceleration used so far (m/s^2), stops excluded."""
        return self._max_accel_seen

    def _watchdog_reason(self) -> str:
        if not self._watchdog_enabled:
            return ''
        cfg = self.config
        if cfg.tracking_timeout_s > 0.0 and self._last_tip is not None:
            age = self._t - self._last_tip
            if age > cfg.tracking_timeout_s:
                return f'tracking lost for {age:.2f} s'
        if cfg.command_timeout_s > 0.0 and self._last_cmd is not None:
            age = self._t - self._last_cmd
            if age > cfg.command_timeout_s:
                return f'controller silent for {age:.2f} s'
        return ''

    @property
    def status(self) -> str:
        """``running``, ``done: reached ...``, or ``halted: <reason>``."""
        if self._stopped:
            return 'halted: stop requested'
        if self._halt_reason:
            return f'halted: {self._halt_reason}'
        if self._x >= self.config.max_depth_m - 1e-12:
            return f'done: reached maximum depth {self.config.max_depth_m * 1e3:.1f} mm'
        return 'running'

    @property
    def halted(self) -> bool:
        return self._stopped or bool(self._halt_reason)

    # -- simulation ---------------------------------------------------------------------------
    def step(self, dt: float) -> JointSample:
        """Advance ``dt`` seconds (internally at ``control_rate_hz``); return the new sample."""
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f'RobotSim.step: dt must be finite and >= 0, got {dt}')
        h_max = 1.0 / self.config.control_rate_hz
        n = int(math.ceil(dt / h_max - 1e-9)) if dt > 0.0 else 0
        for _ in range(n):
            self._tick(dt / n)
        return self.sample

    def _tick(self, h: float) -> None:
        cfg = self.config
        self._t += h
        # watchdog
        reason = self._watchdog_reason()
        if reason:
            if not self._halt_reason:
                self.messages.append(f'watchdog: {reason}; insertion halted')
                self._v = 0.0
            self._halt_reason = reason
        elif self._halt_reason and cfg.watchdog_auto_resume:
            self.messages.append('watchdog: inputs fresh again; insertion resumed')
            self._halt_reason = ''
        # insertion stage
        if self.halted:
            self._v = 0.0
        else:
            v_cmd = min(cfg.insertion_speed_mps, cfg.max_speed_mps)
            remaining = cfg.max_depth_m - self._x
            # decelerate to stop exactly at the maximum depth
            v_cmd = min(v_cmd, math.sqrt(max(2.0 * cfg.max_accel_mps2 * remaining, 0.0)))
            dv = np.clip(v_cmd - self._v, -cfg.max_accel_mps2 * h, cfg.max_accel_mps2 * h)
            self._max_accel_seen = max(self._max_accel_seen, abs(dv) / h)
            self._v = float(self._v + dv)
            self._x = min(self._x + self._v * h, cfg.max_depth_m)
            if self._x >= cfg.max_depth_m:
                self._v = 0.0
        # flips due at this depth
        while self._pending and self._x >= self._pending[0]:
            self._flip(self._pending.pop(0))
        # rotation: outer position PID -> velocity set-point (<= limit) -> inner velocity loop
        err = self._th_target - self._th
        w_max = cfg.max_rotation_rate_rad_s
        w_unsat = cfg.rot_kp * err + cfg.rot_ki * self._rot_int - cfg.rot_kd * self._om
        w_set = float(np.clip(w_unsat, -w_max, w_max))
        if w_set == w_unsat:  # conditional integration (anti-windup)
            self._rot_int += err * h
        torque = float(np.clip(cfg.rot_kv * (w_set - self._om),
                               -cfg.rot_max_torque_nm, cfg.rot_max_torque_nm))
        alpha = (torque - cfg.rot_friction_nms * self._om) / cfg.rot_inertia_kg_m2
        self._om = float(np.clip(self._om + alpha * h, -w_max, w_max))  # drive speed limit
        self._th += self._om * h
        # probe stage PID on the image-plane target
        target = self._x - cfg.probe_offset_m
        perr = target - self._p
        derr = 0.0 if self._p_prev_err is None else (perr - self._p_prev_err) / h
        self._p_prev_err = perr
        f_unsat = cfg.probe_kp * perr + cfg.probe_ki * self._p_int + cfg.probe_kd * derr
        force = float(np.clip(f_unsat, -cfg.probe_max_force_n, cfg.probe_max_force_n))
        if force == f_unsat:
            self._p_int += perr * h
        acc = (force - cfg.probe_friction_ns_m * self._pv) / cfg.probe_mass_kg
        self._pv = float(np.clip(self._pv + acc * h, -cfg.probe_max_speed_mps,
                                 cfg.probe_max_speed_mps))
        self._p += self._pv * h
