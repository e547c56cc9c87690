"""
The simulated joint stages (paper Sec. 7): an ``Actuators`` backend of ``needle_robot``.

The driver's ``actuators`` parameter names it ``needle_sim.stages:SimStages`` (or the entry
point ``sim``).

ROS-free and deterministic.  Per control tick:

- insertion: moves at the commanded velocity (the driver limits speed and acceleration), stops
  at the end of its travel (the maximum depth);
- rotation: a motor (inertia + viscous friction, torque limit, speed limit <= 300 rpm) under a
  cascaded PID: outer position loop -> velocity set-point (limited) -> inner velocity loop;
- probe: a stage (mass + friction, force and speed limits) under a PID on the commanded
  position.
"""

from dataclasses import dataclass, fields, replace
import math
from typing import Optional

from needle_robot.actuators import clip, JointReading, RPM_300
from needle_robot.flip_plan import FlipPlan
from needle_robot.robot import LIMIT_TOL_M, RobotConfig
from needle_sim.clock import SimClock

__all__ = ['clip', 'RPM_300', 'SimClock', 'SimStages', 'StageConfig']


@dataclass(frozen=True)
class StageConfig:
    """
    The simulated stages (SI units).

    ``SimStages`` takes the travel and the rotation speed limit from the driver's
    ``RobotConfig`` (``max_depth_m``, ``max_rotation_rate_rad_s``).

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
    driver : the driver's settings: the insertion travel ends at ``max_depth_m``, the rotation
        speed limit is ``max_rotation_rate_rad_s``, the probe starts ``probe_offset_m`` behind
        the entry point.
    stages : the stage models and loop gains (their travel and rotation limit are the
        driver's).

    """

    def __init__(self, driver: RobotConfig, stages: Optional[StageConfig] = None) -> None:
        self._base = stages if stages is not None else StageConfig()
        self.config = self._for(driver)
        self._x = 0.0
        self._v = 0.0
        self._th = 0.0
        self._om = 0.0
        self._rot_int = 0.0
        self._p = float(-driver.probe_offset_m)
        self._pv = 0.0
        self._p_int = 0.0
        self._p_prev_err: Optional[float] = None

    def _for(self, driver: RobotConfig) -> StageConfig:
        return replace(self._base, travel_m=driver.max_depth_m,
                       max_rotation_rate_rad_s=driver.max_rotation_rate_rad_s)

    @staticmethod
    def sim_clock(rate_factor: float, publish_hz: float, tick_hz: float) -> SimClock:
        """The simulated clock these stages run on when not at wall time (``needle_sim.clock``)."""
        return SimClock(rate_factor, publish_hz, tick_hz)

    def reconfigured(self, driver: RobotConfig) -> None:
        """The driver's run-time settings changed: a new ``max_depth_m`` moves the travel end."""
        self.config = self._for(driver)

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

    def run_ticks(self, n: int, h: float, plan: FlipPlan, driver: RobotConfig, end: float,
                  limit: float, limit_armed: bool, max_acc: float
                  ) -> tuple[float, Optional[float]]:
        """
        ``n`` quiet control ticks of ``h`` of the driver core, fused (``_run_ticks``).

        The same floating-point operations in the same order as ``RobotDriverCore._tick`` and
        ``drive_*`` here, on local variables instead of attribute and method look-ups: the
        result is bit-identical (tests/needle_robot/test_sim_robot_fused.py), at a fraction
        of the Python calls (the 1 kHz loop was 9.3 us per tick).  ``end`` = min(max depth,
        depth limit); ``limit_armed``: the depth limit is not reached yet and ends the run
        when it is.  Returns the largest commanded acceleration and the depth at which the
        limit was reached (None: not in these ticks).
        """
        sc = self.config
        travel = sc.travel_m
        a_max = driver.max_accel_mps2
        v_cmd0 = min(driver.insertion_speed_mps, driver.max_speed_mps)
        offset = driver.probe_offset_m
        reached: Optional[float] = None
        w_max = sc.max_rotation_rate_rad_s
        rot_kp, rot_ki, rot_kd, rot_kv = sc.rot_kp, sc.rot_ki, sc.rot_kd, sc.rot_kv
        tq_max, rot_fr, inertia = sc.rot_max_torque_nm, sc.rot_friction_nms, sc.rot_inertia_kg_m2
        p_kp, p_ki, p_kd = sc.probe_kp, sc.probe_ki, sc.probe_kd
        f_max, p_fr, mass = sc.probe_max_force_n, sc.probe_friction_ns_m, sc.probe_mass_kg
        pv_max = sc.probe_max_speed_mps
        x, v = self._x, self._v
        th, om, rot_int = self._th, self._om, self._rot_int
        p, pv, p_int, p_prev = self._p, self._pv, self._p_int, self._p_prev_err
        target = plan.rotation_target
        next_flip = plan.next_m
        sqrt = math.sqrt
        for _ in range(n):
            # insertion (RobotDriverCore._tick, drive_insertion)
            remaining = end - x
            v_cmd = min(v_cmd0, sqrt(max(2.0 * a_max * remaining, 0.0)))
            dv = clip(v_cmd - v, -a_max * h, a_max * h)
            max_acc = max(max_acc, abs(dv) / h)
            v = float(v + dv)
            x = min(x + v * h, travel)
            if x >= travel:
                v = 0.0
            if limit_armed and x >= limit - LIMIT_TOL_M:
                reached = x
                limit_armed = False
            if x >= next_flip:
                plan.advance(x)
                target = plan.rotation_target
                next_flip = plan.next_m
            # rotation (drive_rotation)
            err = target - th
            w_unsat = rot_kp * err + rot_ki * rot_int - rot_kd * om
            w_set = clip(w_unsat, -w_max, w_max)
            if w_set == w_unsat:
                rot_int += err * h
            torque = clip(rot_kv * (w_set - om), -tq_max, tq_max)
            alpha = (torque - rot_fr * om) / inertia
            om = clip(om + alpha * h, -w_max, w_max)
            th += om * h
            # probe (drive_probe)
            perr = (x - offset) - p
            derr = 0.0 if p_prev is None else (perr - p_prev) / h
            p_prev = perr
            f_unsat = p_kp * perr + p_ki * p_int + p_kd * derr
            force = clip(f_unsat, -f_max, f_max)
            if force == f_unsat:
                p_int += perr * h
            acc = (force - p_fr * pv) / mass
            pv = clip(pv + acc * h, -pv_max, pv_max)
            p += pv * h
        self._x, self._v = x, v
        self._th, self._om, self._rot_int = th, om, rot_int
        self._p, self._pv, self._p_int, self._p_prev_err = p, pv, p_int, p_prev
        return max_acc, reached
