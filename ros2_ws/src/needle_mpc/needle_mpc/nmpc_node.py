"""
The ``nmpc`` node: NMPC of bevel rotation depths with delay compensation (Sec. 6).

Subscribes ``tracking/tip``, ``tracking/cutting_path`` and ``robot/joint_states`` (callbacks
only store the latest sample).  A timer (ROS clock: sim time when use_sim_time) wakes a solver
thread of the node's own, so the single-threaded executor keeps taking messages while it
computes (rclpy's MultiThreadedExecutor took twice the CPU on these topics when idle, and a
whole core, falling behind them, beside a graph run; docs/needle_mpc.md), and the solver
thread publishes
``mpc/command`` (Float64MultiArray of planned flip depths, every solve, also as a heartbeat)
and ``mpc/solve_time`` (Float64: that decision's computation time, wall-clock seconds).
The first solve runs before the insertion starts (no joint state yet, or depth 0).
"""

import math
import threading
from typing import Optional

from geometry_msgs.msg import PointStamped, PoseArray
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from needle_common.conversions import joint_positions
from needle_common.guards import InputRejector, PublisherGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import float_range as _f
from needle_common.parameters import int_range as _i
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_model.bevel import bevel_sign

from .controller import ControllerConfig, make_model, Measurement, NmpcController, scenario
from .conversions import (
    cutting_path_from_msg,
    plan_to_msg,
    tip_from_msg,
)
from .solvers import make_solver
from .trajectories import Obstacle


class NmpcNode(Node):
    def __init__(self, **kwargs: object) -> None:
        super().__init__('nmpc', **kwargs)
        dp = self.declare_parameter
        sc = dp('scenario', 'I', ParameterDescriptor(description="'I' or 'II'")).value
        target_depth = dp('target_depth_m', 0.14, _f(0.01, 0.2, 'target depth [m]')).value
        target_y = dp('target_y_m', 0.0, _f(-0.05, 0.05, 'target deflection [m]')).value
        ob_depth = dp('obstacle_depth_m', 0.07, _f(0.001, 0.2, 'obstacle centroid x [m]')).value
        ob_y = dp('obstacle_y_m', 0.0, _f(-0.05, 0.05, 'obstacle centroid y [m]')).value
        ob_r = dp('obstacle_radius_m', 0.002, _f(1e-4, 0.02, 'obstacle radius [m]')).value
        dist = dp('obstacle_distance_m', 0.003,
                  _f(1e-4, 0.05, 'desired path distance from the obstacle centroid [m]')).value
        horizon = dp('horizon_m', -1.0, _f(-1.0, 0.2,
                     'horizon in depth [m]; 0: to the target; -1: the scenario default')).value
        u_max = dp('u_max', 3, _i(0, 8, 'most rotations in the horizon')).value
        lam = dp('rotation_penalty_mm2', -1.0, _f(
            -1.0, 1e3, 'Lambda [mm^2/rotation]; -1: the scenario default')).value
        grid = dp('grid_m', 1e-3, _f(1e-4, 2e-2, 'rotation depth grid [m]')).value
        tw = dp('target_weight', -1.0, _f(-1.0, 1.0,
                'share of the cost on the final depth; -1: the scenario default')).value
        margin = dp('obstacle_margin_m', 1.25e-3, _f(0.0, 0.01, 'obstacle margin [m]')).value
        speed = dp('insertion_speed_mps', 2e-3, _f(1e-4, 0.01, 'insertion speed [m/s]')).value
        solver = dp('solver', 'exact', ParameterDescriptor(
            description="'exact', 'annealing', 'paper-sa' or 'none'")).value
        model_name = dp('model', 'mechanics', ParameterDescriptor(
            description="predictor: 'mechanics' or 'kinematic'")).value
        budget = dp('annealing_budget_s', 10.0, _f(0.01, 60.0, 'SA time budget t_c [s]')).value
        t_max = dp('t_max_s', 0.5, _f(0.0, 30.0, 'time offset of the solve [s]')).value
        period = dp('period_s', 0.5, _f(0.01, 30.0, 'solve period [s]')).value
        if sc not in ('I', 'II'):
            raise ValueError(f"parameter scenario must be 'I' or 'II', got {sc!r}")
        kw: dict = {'u_max': u_max, 'grid_m': grid, 'speed_mps': speed,
                    'obstacle_margin_m': margin}
        if lam >= 0.0:
            kw['rotation_penalty_mm2'] = lam
        if horizon >= 0.0:
            kw['horizon_m'] = horizon
        if tw >= 0.0:
            kw['target_weight'] = tw
        ob = Obstacle(ob_depth, ob_y, ob_r) if sc == 'II' else None
        pc, desired, ob = scenario(sc, target_depth, target_y, ob, dist, **kw)
        solver_obj = make_solver(solver, time_budget_s=budget) \
            if solver in ('annealing', 'paper-sa') else make_solver(solver)
        model = make_model(model_name)
        # fill the model's caches (step maps, impulse-response table) before the first decision
        model.transfer(model.initial_state(), pc.target_depth_m, pc.speed_mps)
        self.controller = NmpcController(model, solver_obj, desired,
                                         ControllerConfig(pc, t_max), ob)
        self.rejector = InputRejector(self)
        self._tip_stamps = StampGuard(self, 'tracking/tip', self.rejector)
        self._joint_stamps = StampGuard(self, 'robot/joint_states', self.rejector)
        self._pub_guard = PublisherGuard(self, self.rejector)
        self._lock = threading.Lock()
        self._tip: Optional[tuple[float, float]] = None
        self._cp = None
        self._depth: Optional[float] = None
        self._sign = 1
        self._executed: list[float] = []
        self.last_plan: Optional[tuple[float, ...]] = None
        self.solve_count = 0
        for sub in (
                self.create_subscription(PointStamped, 'tracking/tip', self._on_tip,
                                         SENSOR_QOS),
                self.create_subscription(PoseArray, 'tracking/cutting_path', self._on_cp,
                                         STATE_QOS),
                self.create_subscription(JointState, 'robot/joint_states', self._on_joints,
                                         STATE_QOS)):
            self._pub_guard.watch(sub)
        self.pub = self.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
        self.pub_time = self.create_publisher(Float64, 'mpc/solve_time', STATE_QOS)
        # the timer only wakes the solver thread (a solve longer than the period runs the next
        # one right after it, never two at once)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.timer = self.create_timer(period, self._wake.set)
        self._worker = threading.Thread(target=self._work, name='nmpc-solver', daemon=True)
        self._worker.start()
        self.get_logger().info(f'nmpc: scenario {sc}, solver {solver}, period {period:g} s: '
                               'subscribed')

    # subscription callbacks: validate and store
    def _on_tip(self, msg: PointStamped) -> None:
        try:
            tip = tip_from_msg(msg)
        except ValueError as exc:
            self.rejector.reject('tracking/tip', str(exc))
            return
        with self._lock:
            if self._tip_stamps.accept(msg.header.stamp):
                self._tip = tip

    def _on_cp(self, msg: PoseArray) -> None:
        try:
            cp = cutting_path_from_msg(msg)
        except ValueError as exc:
            self.rejector.reject('tracking/cutting_path', str(exc))
            return
        with self._lock:
            self._cp = cp

    def _on_joints(self, msg: JointState) -> None:
        try:
            joints = joint_positions(msg, ('insertion', 'rotation'))
            depth, angle = joints['insertion'][0], joints['rotation'][0]
        except ValueError as exc:
            self.rejector.reject('robot/joint_states', str(exc))
            return
        sign = bevel_sign(angle)
        with self._lock:
            if not self._joint_stamps.accept(msg.header.stamp):
                return
            if self._depth is not None and sign != self._sign:
                self._executed.append(depth)  # a flip was executed (seen at this depth)
            self._depth, self._sign = depth, sign

    def _work(self) -> None:
        while True:
            self._wake.wait()
            if self._stop.is_set():
                return
            self._wake.clear()
            try:
                self._solve()
            except Exception as exc:  # the solver thread must survive
                if self._stop.is_set() or not self.context.ok():
                    return  # shutting down: a publish on a closed context
                self.rejector.reject('nmpc solve', f'{type(exc).__name__}: {exc}')

    def destroy_node(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout=30.0)
        super().destroy_node()

    def _solve(self) -> None:
        with self._lock:
            depth = 0.0 if self._depth is None else self._depth
            tip, cp, sign = self._tip, self._cp, self._sign
            executed = tuple(self._executed)
        use_tip = tip is not None and 0.0 < tip[0] <= depth + 1e-3
        meas = Measurement(depth_m=depth, bevel_sign=sign,
                           tip_depth_m=min(tip[0], depth) if use_tip else None,
                           tip_m=tip[1] if use_tip else None, cutting_path=cp,
                           executed_flips_m=executed)
        try:
            res = self.controller.step(meas)
        except ValueError as exc:
            self.rejector.reject('nmpc solve', str(exc))
            return
        self.last_plan = res.plan_m
        self.solve_count += 1
        self.pub.publish(plan_to_msg(res.plan_m))
        self.pub_time.publish(Float64(data=float(res.wall_s)))
        if res.solution is not None and not math.isinf(res.solution.cost):
            self.get_logger().debug(
                f'depth {depth * 1e3:.1f} mm: plan {[round(r * 1e3, 1) for r in res.plan_m]} '
                f'mm, cost {res.solution.cost:.4f} mm^2, {res.wall_s * 1e3:.0f} ms')


def main(args: Optional[list[str]] = None) -> None:
    run_node(NmpcNode, args=args)


if __name__ == '__main__':
    main()
