"""
The simulated joint stages (paper Sec. 7): the ``Actuators`` implementation of the simulator.

ROS-free and deterministic.  Per control tick:

- insertion: moves at the commanded velocity (the driver limits speed and acceleration), stops
  at the end of its travel (the maximum depth);
- rotation: a motor (inertia + viscous friction, torque limit, speed limit <= 300 rpm) under a
  cascaded PID: outer position loop -> velocity set-point (limited) -> inner velocity loop;
- probe: a stage (mass + friction, force and speed limits) under a PID on the commanded
  position.
"""

from dataclasses import dataclass, fields
import math
from typing import Optional

from needle_robot.actuators import JointReading

RPM_300 = 300.0 * 2.0 * math.pi / 60.0  # rad/s


def clip(value: float, lo: float, hi: float) -> float:
    """``value`` limited to [lo, hi] (the same float as numpy.clip, without its overhead)."""
    return lo if value < lo else hi if value > hi else value


@dataclass(frozen=True)
class StageConfig:
    """
    The simulated stages (SI units); ``RobotConfig.stages()`` builds it from the driver's config.

    Attributes
    ----------
    travel_m : end of the insertion travel (m); the stage stops there.
    max_rotation_rate_rad_s : rotation speed limit (rad/s), <= 300 rpm.
    rot_inertia_kg_m2, rot_friction_nms, rot_max_torque_nm : rotation motor model.
    rot_kp, rot_ki, rot_kd : outer position PID (rad/s per rad, per rad s, per rad/s).
    rot_kv : inner velocity loop gain (N m per rad/s).
    probe_mass_kg, probe_friction_ns_m, probe_max_force_n, probe_max_speed_mps : probe stage.
    probe_kp, probe_ki, probe_kd : probe PID (N/m, N/(m s), N s/m).

    """

    travel_m: float = 0.14
    max_rotation_rate_rad_s: float = RPM_300
    rot_inertia_kg_m2: float = 2e-5
    rot_friction_nms: float = 1e-4
    rot_max_torque_nm: float = 0.05
    rot_kp: float = 60.0
    rot_ki: float = 5.0
    rot_kd: float = 0.0
    rot_kv: float = 0.01
    probe_mass_kg: float = 0.5
    probe_friction_ns_m: float = 5.0
    probe_max_force_n: float = 20.0
    probe_max_speed_mps: float = 0.02
    probe_kp: float = 4000.0
    probe_ki: float = 8000.0
    probe_kd: float = 100.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ValueError(f'StageConfig.{f.name} must be finite, got {value}')
        for name in ('travel_m', 'max_rotation_rate_rad_s', 'rot_inertia_kg_m2',
                     'rot_max_torque_nm', 'probe_mass_kg', 'probe_max_force_n',
                     'probe_max_speed_mps'):
            if getattr(self, name) <= 0.0:
                raise ValueError(f'StageConfig.{name} must be > 0, got {getattr(self, name)}')


class SimStages:
    """
    Simulated insertion stage, rotation motor and probe stage (satisfies ``Actuators``).

    Parameters
    ----------
    config : the stage models and loop gains.
    probe_m : initial probe position (m).

    """

    def __init__(self, config: StageConfig, probe_m: float = 0.0) -> None:
        self.config = config
        self._x = 0.0
        self._v = 0.0
        self._th = 0.0
        self._om = 0.0
        self._rot_int = 0.0
        self._p = float(probe_m)
        self._pv = 0.0
        self._p_int = 0.0
        self._p_prev_err: Optional[float] = None

    def read(self) -> JointReading:
        return JointReading(self._x, self._th, self._p, self._v, self._om, self._pv)

    def hold_insertion(self) -> None:
        self._v = 0.0

    def drive_insertion(self, velocity_mps: float, h_s: float) -> None:
        travel = self.config.travel_m
        self._v = velocity_mps
        self._x = min(self._x + self._v * h_s, travel)
        if self._x >= travel:
            self._v = 0.0

    def drive_rotation(self, angle_rad: float, h_s: float) -> None:
        # outer position PID -> velocity set-point (<= limit) -> inner velocity loop
        cfg = self.config
        err = angle_rad - self._th
        w_max = cfg.max_rotation_rate_rad_s
        w_unsat = cfg.rot_kp * err + cfg.rot_ki * self._rot_int - cfg.rot_kd * self._om
        w_set = clip(w_unsat, -w_max, w_max)
        if w_set == w_unsat:  # conditional integration (anti-windup)
            self._rot_int += err * h_s
        torque = clip(cfg.rot_kv * (w_set - self._om), -cfg.rot_max_torque_nm,
                       cfg.rot_max_torque_nm)
        alpha = (torque - cfg.rot_friction_nms * self._om) / cfg.rot_inertia_kg_m2
        self._om = clip(self._om + alpha * h_s, -w_max, w_max)  # drive speed limit
        self._th += self._om * h_s

    def drive_probe(self, position_m: float, h_s: float) -> None:
        cfg = self.config
        perr = position_m - self._p
        derr = 0.0 if self._p_prev_err is None else (perr - self._p_prev_err) / h_s
        self._p_prev_err = perr
        f_unsat = cfg.probe_kp * perr + cfg.probe_ki * self._p_int + cfg.probe_kd * derr
        force = clip(f_unsat, -cfg.probe_max_force_n, cfg.probe_max_force_n)
        if force == f_unsat:
            self._p_int += perr * h_s
        acc = (force - cfg.probe_friction_ns_m * self._pv) / cfg.probe_mass_kg
        self._pv = clip(self._pv + acc * h_s, -cfg.probe_max_speed_mps,
                         cfg.probe_max_speed_mps)
        self._p += self._pv * h_s
