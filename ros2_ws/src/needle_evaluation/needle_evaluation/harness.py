#!/usr/bin/env python3
"""
In-process full-system closed loop: the node graph's cores and event order, without ROS.

One seeded insertion, advanced on a fixed joint-state tick (``joint_dt_s``, the driver's 100 Hz
``robot/joint_states``), in the order the graph runs:

1. ``RobotSim.step`` (insertion at 2 mm/s, rotation PID executing the plan's flips, probe PID
   keeping the image plane 1 mm behind the tip, watchdog);
2. ``Plant.step`` with the joint values (FE needle-tissue plant, seeded +-25 % Ks, Cs, Q, P,
   gelatin entry layer, inhomogeneity);
3. the controller's joint-state callback: depth, bevel sign from cos(rotation), executed flips
   from sign changes (as ``nmpc_node`` infers them);
4. at the frame rate: ``UltrasoundSim.frame`` at the probe plane with the plant's true shape,
   ``needle_tracking.frames.decode_image`` (the ``us_ingest`` mono8 conversion), the tracker core
   (Algorithm 5.1), pixel -> ``tissue`` with the probe position, the cutting-path cubic fit; a
   tip is a tracking heartbeat for the robot's watchdog; nothing while the track is lost;
5. at the cutting-path rate (5 Hz, as ``tracker_node``): the sampled cubic is what the
   controller holds;
6. at the controller period: ``NmpcController.step`` from the latest tip, cutting path and joint
   state (the same ``Measurement`` the node builds; while the track is lost the controller has no
   new tip and uses the last one it received); the plan reaches ``RobotSim.set_plan`` ``t_max``
   later (the delay compensation assumes exactly that).

Controllers: ``nmpc`` (exact solver on the 4-mode mechanics model), ``kinematic`` (exact solver on
``needle_model.kinematic.KinematicModel`` with its default curvature, fitted to the nominal
mechanics model; wrapped here so the controller can continue its predictions), ``paper-sa``
(the paper's simulated annealing, Algorithm 6.2, evaluated through the exact superposition
map, with an iteration budget instead of the wall-clock t_c so runs are deterministic; the
paper's t_max = period = 10 s) and ``none`` (no rotation ever planned).

Figures: targeting error = distance from the true final tip (plant) to the target at 140 mm;
clearance = smallest distance from the true tip path (plant, every tick) to the obstacle's
boundary (tip centreline; the needle radius is 0.635 mm).

Usage (one run, prints a JSON summary)::

    python scripts/sim_loop.py --scenario straight --controller nmpc --seed 0
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time
from typing import Optional

import numpy as np

from needle_bringup.scenarios import scenario_path
from needle_model.kinematic import KinematicModel, KinematicState
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_mpc.controller import ControllerConfig, Measurement, NmpcController, scenario
from needle_mpc.solvers import AnnealingConfig, ExactSolver, SimulatedAnnealing
from needle_robot_sim.plant import Plant, PlantConfig
from needle_robot_sim.robot import RobotConfig, RobotSim
from needle_robot_sim.us_sim import UltrasoundSim, UsSimConfig
from needle_tracking.cutting_path import CuttingPath, CuttingPathConfig
from needle_tracking.frames import decode_image
from needle_tracking.geometry import ImageGeometry
from needle_tracking.tracker import NeedleTracker, TrackerConfig

CONTROLLERS = ('nmpc', 'paper-sa', 'kinematic', 'none')
SCENARIOS = {'straight': 'I', 'obstacle': 'II', 'I': 'I', 'II': 'II'}


@dataclass(frozen=True)
class SimConfig:
    """
    Settings of one in-process insertion (SI units).

    Attributes
    ----------
    frame_rate_hz : ultrasound frame rate (the graph's 30 Hz default).
    joint_dt_s : joint-state tick (robot -> plant -> controller), 0.01 s = the driver's 100 Hz.
    path_rate_hz : rate at which the controller gets a new cutting path (tracker_node: 5 Hz).
    period_s, t_max_s : period and solve offset of nmpc / kinematic; None = nmpc_node's 0.5 s
        (t_max defaults to the period); paper-sa always uses the paper's 10 s and 10 s.
    sa_max_iter : simulated-annealing iteration budget per solve (paper-sa).
    obstacle_margin_m : the controllers' obstacle constraint margin beyond the radius (scenario
        II); needle_mpc's default is 0.75 mm, this loop uses 1.25 mm (see docs/evaluation.md).
    deviation : plant parameter spread (+-25 %).
    robot_rate_hz : the robot's internal joint-loop rate (RobotConfig.control_rate_hz, >= 500).
    watchdog : the robot's watchdog (halts while tracking is lost > 0.5 s).
    max_time_s : give up after this much simulated time.
    record_frames : keep every k-th frame (0: none) with its ROI, for figures.
    rotation_penalty_mm2 : Lambda of eq. 23 for nmpc / kinematic / paper-sa (None: the
        scenario's default).

    """

    frame_rate_hz: float = 30.0
    joint_dt_s: float = 0.01
    path_rate_hz: float = 5.0
    period_s: Optional[float] = None
    t_max_s: Optional[float] = None
    sa_max_iter: int = 3000
    obstacle_margin_m: float = 1.25e-3
    robot_rate_hz: float = 1000.0
    deviation: float = 0.25
    max_depth_m: float = 0.14
    watchdog: bool = True
    max_time_s: float = 200.0
    record_frames: int = 0
    rotation_penalty_mm2: Optional[float] = None

    def __post_init__(self) -> None:
        for name in ('frame_rate_hz', 'joint_dt_s', 'path_rate_hz', 'max_depth_m', 'max_time_s',
                     'robot_rate_hz'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'SimConfig.{name} must be finite and > 0, got {v}')
        for name in ('period_s', 't_max_s'):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'SimConfig.{name} must be finite and >= 0, got {v}')
        if self.period_s is not None and self.period_s <= 0.0:
            raise ValueError(f'SimConfig.period_s must be > 0, got {self.period_s}')
        if not (math.isfinite(self.obstacle_margin_m) and self.obstacle_margin_m >= 0.0):
            raise ValueError(f'SimConfig.obstacle_margin_m must be finite and >= 0, '
                             f'got {self.obstacle_margin_m}')
        if self.sa_max_iter < 1:
            raise ValueError(f'SimConfig.sa_max_iter must be >= 1, got {self.sa_max_iter}')
        if not 0.0 <= self.deviation < 1.0:
            raise ValueError(f'SimConfig.deviation must be in [0, 1), got {self.deviation}')
        if self.record_frames < 0:
            raise ValueError(f'SimConfig.record_frames must be >= 0, got {self.record_frames}')


@dataclass
class SimResult:
    """
    Outcome of one insertion.

    Arrays: ``true_m`` (N, 3) columns t [s], depth x [m], true tip y [m] every tick;
    ``tracked_m`` (M, 4) t, probe x, tracked y, true y at the probe plane [m];
    ``frames`` (t, probe x, image, roi, ok, (u, v), truth) kept for figures; ``joints_m``
    (N, 4) t, insertion, rotation, probe; ``tips_m`` (M, 4) t, x, y, z published tips;
    ``predictions`` [(t, depths, tips)] per solve; ``commands`` [(t delivered, plan)].
    ``lost_frames`` counts frames without a tip once the needle was in view;
    ``lost_episodes`` the lost-track episodes (status 'lost'); ``halts`` the robot's halts
    (watchdog); ``completed`` whether the insertion reached its depth before ``max_time_s``.
    """

    scenario: str
    controller: str
    seed: int
    final_error_m: float
    final_tip_m: tuple[float, float]
    target_m: tuple[float, float]
    clearance_m: float
    rotations: int
    flips_m: list[float]
    plans: int
    late_flips: int
    tracking_rms_m: float
    tracking_max_m: float
    lost_frames: int
    lost_episodes: int
    frames_total: int
    halts: int
    completed: bool
    sim_time_s: float
    wall_s: float
    solve_s: list[float] = field(default_factory=list)
    true_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tracked_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    frames: list = field(default_factory=list)
    joints_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    tips_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    predictions: list = field(default_factory=list)
    commands: list = field(default_factory=list)

    def summary(self) -> dict:
        """JSON-ready scalars (mm for lengths)."""
        return {
            'scenario': self.scenario, 'controller': self.controller, 'seed': self.seed,
            'error_mm': self.final_error_m * 1e3,
            'final_tip_mm': [v * 1e3 for v in self.final_tip_m],
            'target_mm': [v * 1e3 for v in self.target_m],
            'clearance_mm': None if math.isinf(self.clearance_m) else self.clearance_m * 1e3,
            'rotations': self.rotations, 'flips_mm': [f * 1e3 for f in self.flips_m],
            'plans': self.plans, 'late_flips': self.late_flips,
            'tracking_rms_mm': self.tracking_rms_m * 1e3,
            'tracking_max_mm': self.tracking_max_m * 1e3,
            'lost_frames': self.lost_frames, 'lost_episodes': self.lost_episodes,
            'frames': self.frames_total, 'halts': self.halts, 'completed': self.completed,
            'sim_time_s': self.sim_time_s, 'wall_s': self.wall_s,
            'solve_mean_ms': float(np.mean(self.solve_s) * 1e3) if self.solve_s else 0.0,
            'solve_max_ms': float(np.max(self.solve_s) * 1e3) if self.solve_s else 0.0,
        }


# -- the kinematic predictor, continued the way NmpcController needs it ----------------------
@dataclass(frozen=True)
class _KinPrediction:
    depth_m: np.ndarray
    tip_m: np.ndarray
    heading_rad: np.ndarray
    rotations_m: tuple[float, ...]
    start_sign: int

    @property
    def final_tip_m(self) -> float:
        return float(self.tip_m[-1])

    def state_at(self, depth_m: float) -> KinematicState:
        k = int(np.argmin(np.abs(self.depth_m - depth_m)))
        flips = sum(1 for r in self.rotations_m if r <= self.depth_m[k] + 1e-12)
        return KinematicState(float(self.depth_m[k]), float(self.tip_m[k]),
                              float(self.heading_rad[k]), self.start_sign * (-1) ** flips)


class KinematicPredictor(KinematicModel):
    """
    ``KinematicModel`` whose predictions have ``state_at`` (continuation), for NmpcController.

    needle_mpc's ``advance_state`` continues a prediction through ``pred.state_at``; the
    kinematic model's prediction has no such method yet, so this wrapper adds it (the state is
    depth, tip, heading and bevel sign).
    """

    def predict(self, state: Optional[KinematicState], depth_end_m: float, speed_mps: float,
                rotations_m: tuple = ()) -> _KinPrediction:
        state = state or KinematicState()
        p = super().predict(state, depth_end_m, speed_mps, rotations_m)
        return _KinPrediction(p.depth_m, p.tip_m, p.heading_rad,
                              tuple(float(r) for r in rotations_m), int(state.bevel_sign))


def make_controller(name: str, scen: str, cfg: SimConfig
                    ) -> tuple[Optional[NmpcController], float, float, object, object]:
    """
    Build a controller: (controller or None, period [s], t_max [s], desired path, obstacle).

    ``name`` is one of CONTROLLERS; ``scen`` 'I' or 'II'.
    """
    if name not in CONTROLLERS:
        raise ValueError(f'controller must be one of {CONTROLLERS}, got {name!r}')
    kw: dict = {'obstacle_margin_m': cfg.obstacle_margin_m} if scen == 'II' else {}
    if cfg.rotation_penalty_mm2 is not None:
        kw['rotation_penalty_mm2'] = cfg.rotation_penalty_mm2
    pc, desired, obstacle = scenario(scen, **kw)
    if name == 'paper-sa':
        period, t_max = 10.0, 10.0  # the paper's t_c = t_max = 10 s
    else:
        period = cfg.period_s if cfg.period_s is not None else 0.5
        t_max = cfg.t_max_s if cfg.t_max_s is not None else period
    if name == 'none':
        return None, period, t_max, desired, obstacle
    if name == 'kinematic':
        model: object = KinematicPredictor()
    else:
        model = MechanicsModel(NeedleParams(), ModelOptions(n_modes=4, step_m=5e-4))
    if name == 'paper-sa':
        solver: object = SimulatedAnnealing(AnnealingConfig(
            time_budget_s=60.0, max_iter=cfg.sa_max_iter, evaluation='superposition', seed=0))
    else:
        solver = ExactSolver()
    ctrl = NmpcController(model, solver, desired, ControllerConfig(pc, t_max), obstacle)
    return ctrl, period, t_max, desired, obstacle


def run_insertion(scenario_name: str = 'straight', controller: str = 'nmpc', seed: int = 0,
                  config: Optional[SimConfig] = None) -> SimResult:
    """
    One seeded closed-loop insertion through robot, plant, ultrasound, tracker and controller.

    Parameters
    ----------
    scenario_name : 'straight' / 'I' or 'obstacle' / 'II'.
    controller : 'nmpc', 'paper-sa', 'kinematic' or 'none'.
    seed : seeds the plant (parameter factors, inhomogeneity) and the ultrasound simulator.
    config : SimConfig.

    Returns
    -------
    SimResult (deterministic for the arguments, apart from wall times).

    """
    if scenario_name not in SCENARIOS:
        raise ValueError(f'scenario must be one of {sorted(SCENARIOS)}, got {scenario_name!r}')
    cfg = config if config is not None else SimConfig()
    scen = SCENARIOS[scenario_name]
    wall0 = time.perf_counter()
    ctrl, period, t_max, desired, obstacle = make_controller(controller, scen, cfg)
    target = (cfg.max_depth_m, float(desired(np.array([cfg.max_depth_m]))[0]))

    # the driver's controller watchdog must outlast the controller period (as a graph run with
    # the paper's 10 s period would configure it): 2 s or two periods
    robot = RobotSim(RobotConfig(max_depth_m=cfg.max_depth_m, control_rate_hz=cfg.robot_rate_hz,
                                 command_timeout_s=max(2.0, 2.0 * period)))
    robot.set_watchdog_enabled(cfg.watchdog)
    plant = Plant(PlantConfig(deviation=cfg.deviation), seed=seed)
    us = UltrasoundSim(UsSimConfig(), seed=seed)
    geom = ImageGeometry(pixel_size_m=us.config.pixel_size_m, origin_u=us.config.u0,
                         origin_v=us.config.v0)
    tracker = NeedleTracker(TrackerConfig(), init_uv=None)
    path = CuttingPath(CuttingPathConfig())

    # controller-side state (what nmpc_node holds from its subscriptions)
    c_depth: Optional[float] = None
    c_sign = 1
    c_executed: list[float] = []
    c_tip: Optional[tuple[float, float]] = None
    c_cp: Optional[tuple[np.ndarray, np.ndarray]] = None
    pending_plans: list[tuple[float, tuple[float, ...]]] = []
    solve_s: list[float] = []
    plans = 0
    late = 0

    def solve(t_now: float) -> None:
        nonlocal plans
        depth = 0.0 if c_depth is None else c_depth
        use_tip = c_tip is not None and 0.0 < c_tip[0] <= depth + 1e-3
        meas = Measurement(depth_m=depth, bevel_sign=c_sign,
                           tip_depth_m=min(c_tip[0], depth) if use_tip else None,
                           tip_m=c_tip[1] if use_tip else None, cutting_path=c_cp,
                           executed_flips_m=tuple(c_executed))
        res = ctrl.step(meas)
        solve_s.append(res.wall_s)
        if res.predicted_depth_m.size:
            predictions.append((t_now, res.predicted_depth_m.copy(), res.predicted_tip_m.copy()))
        pending_plans.append((t_now + t_max, res.plan_m))
        plans += 1

    predictions: list = []
    commands: list = []
    joint_rows: list[tuple[float, float, float, float]] = []
    tip_rows: list[tuple[float, float, float, float]] = []
    true_rows = [(0.0, 0.0, 0.0)]
    tracked_rows: list[tuple[float, float, float, float]] = []
    frames: list = []
    frame_dt = 1.0 / cfg.frame_rate_hz
    path_dt = 1.0 / cfg.path_rate_hz
    dt = cfg.joint_dt_s
    k_tick = 0
    next_frame = 0.0
    next_path = path_dt
    next_solve = period
    n_frames = 0
    lost_frames = 0
    lost_episodes = 0
    was_lost = False
    seen_needle = False
    halts = 0
    was_halted = False
    if ctrl is not None:
        solve(0.0)  # the solve before the insertion starts
    t = 0.0
    while True:
        k_tick += 1
        t = k_tick * dt
        # deliveries due: mpc/command reaches the driver
        due = [p for td, p in pending_plans if td <= t + 1e-9]
        pending_plans = [(td, p) for td, p in pending_plans if td > t + 1e-9]
        for p in due:
            late += len(robot.set_plan(p))
            commands.append((t, p))
        s = robot.step(dt)
        joint_rows.append((t, s.insertion, s.rotation, s.probe))
        if robot.halted and not was_halted:
            halts += 1
        was_halted = robot.halted
        plant.step(dt, s.insertion, s.rotation)
        tip = plant.tip()
        true_rows.append((t, float(tip[0]), float(tip[1])))
        # controller's joint-state callback
        sign = 1 if math.cos(s.rotation) > 0.0 else -1
        if c_depth is not None and sign != c_sign:
            c_executed.append(s.insertion)
        c_depth, c_sign = s.insertion, sign
        # ultrasound frame -> ingest -> tracker
        if t >= next_frame - 1e-9:
            next_frame += frame_dt
            fr = us.frame(t, s.probe, plant.shape())
            if fr.image is not None:
                img = fr.image
                mono = decode_image(img.shape[1], img.shape[0], img.shape[1], 'mono8',
                                    img.tobytes())
                res = tracker.update(mono)
                n_frames += 1
                seen_needle = seen_needle or fr.truth is not None
                if res.ok:
                    x, y, z = geom.to_tissue(res.u, res.v, s.probe)
                    tip_rows.append((t, x, y, z))
                    c_tip = (x, y)
                    robot.note_tracking()
                    path.add(x, y)
                    y_true = (float(np.interp(s.probe, *plant.shape().T))
                              if fr.truth is not None else math.nan)
                    tracked_rows.append((t, x, y, y_true))
                elif seen_needle:
                    lost_frames += 1
                is_lost = res.status == 'lost'
                if is_lost and not was_lost and seen_needle:
                    lost_episodes += 1
                was_lost = is_lost
                if cfg.record_frames and (n_frames - 1) % cfg.record_frames == 0:
                    frames.append((t, s.probe, mono.copy(), res.roi, res.ok,
                                   (res.u, res.v), fr.truth))
        if t >= next_path - 1e-9:
            next_path += path_dt
            samples = path.sample(s.probe) if len(path) else np.zeros((0, 2))
            if samples.shape[0] >= 2:
                c_cp = (samples[:, 0].copy(), samples[:, 1].copy())
        if robot.status.startswith('done') or t > cfg.max_time_s:
            break
        if ctrl is not None and t >= next_solve - 1e-9:
            next_solve += period
            solve(t)
    true_m = np.array(true_rows)
    tracked_m = np.array(tracked_rows) if tracked_rows else np.zeros((0, 4))
    final = (float(true_m[-1, 1]), float(true_m[-1, 2]))
    err = math.hypot(final[0] - target[0], final[1] - target[1])
    clearance = (obstacle.clearance_m(true_m[:, 1], true_m[:, 2]) if obstacle is not None
                 else math.inf)
    good = tracked_m[np.isfinite(tracked_m[:, 3])] if tracked_m.size else tracked_m
    terr = np.abs(good[:, 2] - good[:, 3]) if good.size else np.zeros(0)
    return SimResult(
        scenario=scen, controller=controller, seed=seed, final_error_m=err, final_tip_m=final,
        target_m=target, clearance_m=clearance, rotations=len(robot.executed_flips),
        flips_m=list(robot.executed_flips), plans=plans, late_flips=late,
        tracking_rms_m=float(np.sqrt(np.mean(terr ** 2))) if terr.size else math.nan,
        tracking_max_m=float(terr.max()) if terr.size else math.nan,
        lost_frames=lost_frames, lost_episodes=lost_episodes, frames_total=n_frames,
        halts=halts, completed=robot.status.startswith('done'), sim_time_s=t,
        wall_s=time.perf_counter() - wall0, solve_s=solve_s,
        true_m=true_m, tracked_m=tracked_m, frames=frames,
        joints_m=np.array(joint_rows).reshape(-1, 4), tips_m=np.array(tip_rows).reshape(-1, 4),
        predictions=predictions, commands=commands)


def write_bag(result: SimResult, bag_dir: Path, scenario_file: Optional[Path] = None) -> Path:
    """
    Write an in-process run as a rosbag2 MCAP bag of the contract topics (for report.py).

    Stamps and log times are the run's simulated time [s].  Topics: ``/robot/joint_states``,
    ``/sim/tip_truth``, ``/tracking/tip``, ``/model/prediction``, ``/mpc/command`` and, for the
    recorded frames (``SimConfig.record_frames``), ``/us/image`` and ``/sim/us_truth``.  The
    scenario's ``/**`` parameters go to ``params.yaml`` beside the bag directory.
    """
    import array

    from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import Float64MultiArray
    import yaml

    from needle_common.bag import type_definition

    def stamp(msg: object, t: float, frame: str) -> object:
        msg.header.stamp.sec = int(t)
        msg.header.stamp.nanosec = int(round((t - int(t)) * 1e9)) % 1_000_000_000
        msg.header.frame_id = frame
        return msg

    topics = {'/robot/joint_states': 'sensor_msgs/msg/JointState',
              '/sim/tip_truth': 'geometry_msgs/msg/PointStamped',
              '/tracking/tip': 'geometry_msgs/msg/PointStamped',
              '/sim/us_truth': 'geometry_msgs/msg/PointStamped',
              '/model/prediction': 'geometry_msgs/msg/PoseArray',
              '/mpc/command': 'std_msgs/msg/Float64MultiArray',
              '/us/image': 'sensor_msgs/msg/Image'}
    events: list[tuple[float, str, object]] = []
    for t, ins, rot, probe in result.joints_m[::2]:
        events.append((t, '/robot/joint_states', stamp(JointState(
            name=['insertion', 'rotation', 'probe'], position=[ins, rot, probe]), t, 'tissue')))
    for t, x, y in result.true_m[::5]:
        events.append((t, '/sim/tip_truth', stamp(PointStamped(point=Point(x=x, y=y)), t,
                                                  'tissue')))
    for t, x, y, z in result.tips_m:
        events.append((t, '/tracking/tip', stamp(PointStamped(point=Point(x=x, y=y, z=z)), t,
                                                 'tissue')))
    for t, depths, tips in result.predictions:
        msg = PoseArray(poses=[Pose() for _ in depths[::4]])
        for pose, d, y in zip(msg.poses, depths[::4], tips[::4]):
            pose.position.x, pose.position.y = float(d), float(y)
        events.append((t, '/model/prediction', stamp(msg, t, 'tissue')))
    for t, plan in result.commands:
        events.append((t, '/mpc/command', Float64MultiArray(data=[float(r) for r in plan])))
    for t, _probe, img, _roi, _ok, _uv, truth in result.frames:
        msg = Image(height=img.shape[0], width=img.shape[1], encoding='mono8', step=img.shape[1])
        msg.data = array.array('B', img.tobytes())
        events.append((t, '/us/image', stamp(msg, t, 'us_probe')))
        u, v = truth if truth is not None else (math.nan, math.nan)
        events.append((t, '/sim/us_truth', stamp(PointStamped(point=Point(x=u, y=v)), t,
                                                 'us_probe_px')))
    events.sort(key=lambda e: e[0])
    bag_dir = Path(bag_dir)
    writer = Writer(bag_dir, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in topics.items():
        msgdef, digest = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)
    for t, topic, msg in events:
        writer.write(conns[topic], int(round(t * 1e9)), serialize_message(msg))
    writer.close()
    if scenario_file is not None and scenario_file.is_file():
        doc = yaml.safe_load(scenario_file.read_text()) or {}
        common = {'/**': doc.get('/**', {})}
        (bag_dir.parent / 'params.yaml').write_text(yaml.safe_dump(common))
    return bag_dir


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description='One in-process full-system insertion.')
    ap.add_argument('--scenario', default='straight', choices=['straight', 'obstacle'])
    ap.add_argument('--controller', default='nmpc', choices=list(CONTROLLERS))
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--frame-rate', type=float, default=30.0, help='ultrasound frames/s')
    ap.add_argument('--depth', type=float, default=0.14, help='insertion depth [m]')
    ap.add_argument('--period', type=float, default=None, help='controller period [s]')
    ap.add_argument('--t-max', type=float, default=None, help='solve offset t_max [s]')
    ap.add_argument('--bag', type=Path, default=None,
                    help='write the run as an MCAP bag here (for scripts/report.py)')
    ap.add_argument('--bag-frame-every', type=int, default=10,
                    help='record every k-th ultrasound frame into the bag')
    args = ap.parse_args(argv)
    cfg = SimConfig(frame_rate_hz=args.frame_rate, max_depth_m=args.depth,
                    period_s=args.period, t_max_s=args.t_max,
                    record_frames=args.bag_frame_every if args.bag else 0)
    res = run_insertion(args.scenario, args.controller, args.seed, cfg)
    print(json.dumps(res.summary(), indent=1))
    if args.bag is not None:
        write_bag(res, args.bag, scenario_path(args.scenario))
        print(f'wrote {args.bag}')
    return 0


__all__ = ['CONTROLLERS', 'KinematicPredictor', 'make_controller', 'run_insertion',
           'SimConfig', 'SimResult', 'write_bag']

if __name__ == '__main__':
    sys.exit(main())
