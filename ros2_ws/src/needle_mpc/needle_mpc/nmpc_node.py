"""
The ``nmpc`` node: NMPC of bevel rotation depths with delay compensation (Sec. 6).

Subscribes ``tracking/tip``, ``tracking/cutting_path`` and ``robot/joint_states`` (callbacks
only store the latest sample).  A timer (ROS clock: sim time when use_sim_time) wakes a solver
thread of the node's own, so the single-threaded executor keeps taking messages while it
computes (rclpy's MultiThreadedExecutor took twice the CPU on these topics when idle, and a
whole core, falling behind them, beside a graph run; docs/needle_mpc.md), and the solver
thread publishes
``mpc/command`` (Float64MultiArray of planned flip depths, every solve, also as a heartbeat)
and ``mpc/solve_time`` (Float64: that decision's computation time, wall-clock seconds),
preceded by ``mpc/depth_limit`` (Float64: where the insertion must stop, inf when the plan
keeps the obstacle clearance; ``needle_mpc.clearance``).
The first solve runs before the insertion starts (no joint state yet, or depth 0).  What the
callbacks store and the measurement each solve uses are ``needle_mpc.inputs.ControllerInputs``
(the assembly the in-process harness uses too).  Every parameter is read once at start
(read-only).  The insertion speed is not one of them: it is the driver's, taken from
``robot/insertion_speed`` (latched; a run-time change re-plans from the next solve), the
nominal 2 mm/s of ``ProblemConfig`` until the first value arrives.  The driver's executed flips
(``robot/flips``, latched): a started turn the joints do not show yet counts as executed
(``ControllerInputs``), and the two lists are cross-checked (``flip_check``: a disagreement is
logged and in the diagnostics).

A fixed plan instead of the controller (issue 28, a calibration insertion with a planned
rotation schedule and no controller): ``fixed_schedule_m`` set to a list of flip depths makes
every period publish that plan on ``mpc/command`` (after ``mpc/depth_limit`` inf, with its
``mpc/solve_time``) instead of solving; the measurements are not used.  The robot driver
executes a re-sent plan's flips once each (``needle_robot.flip_plan``).  Depths <= 0 are
dropped, so ``[0.0]`` is the planned straight insertion (rclpy reads an empty list as not set,
which is the default: the controller solves).
"""

from collections import deque
import math
import sys
import threading
import time
from typing import Any, Optional

from geometry_msgs.msg import PointStamped, PoseArray
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from needle_common.contract import MAX_INSERTION_SPEED_MPS
from needle_common.conversions import flips_from_array, joint_positions
from needle_common.diagnostics import Health, NodeDiagnostics, summary
from needle_common.executor import drain, poll
from needle_common.geometry import ScenarioGeometry
from needle_common.guards import ClockMonitor, InputRejector, SourceGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare, declare_geometry, descriptor, ParameterError
from needle_common.qos import LATCHED_QOS, polled, SENSOR_QOS, STATE_QOS
from needle_model.mechanics import MechanicsModel
from needle_model.model_params import declare_model_params
from needle_model.params import NeedleParams

from .adaptation import CurvatureEstimator, Estimate, ESTIMATE_LABELS
from .clearance import (
    CLEARANCE_DECLARATIONS,
    clearance_from_params,
    CLEARANCE_PARAMS,
    ClearanceConfig,
)
from .controller import (
    controller_model_options,
    ControllerConfig,
    make_model,
    MODELS,
    NmpcController,
    PAPER,
    scenario,
)
from .conversions import (
    cutting_path_from_msg,
    plan_to_msg,
    tip_from_msg,
)
from .inputs import ControllerInputs
from .solvers import make_solver

SPEED = 'robot/insertion_speed'  # the driver's insertion speed (m/s, latched)
FLIPS = 'robot/flips'  # the driver's executed flips (plan depths, m, latched)

FIXED_SCHEDULE = 'fixed_schedule_m'
SCENARIO_IDS = ('I', 'II')  # needle_mpc.controller.scenario's names (the paper's)
SOLVER_NAMES = ('exact', 'annealing', 'paper-sa', 'none')  # make_solver's names


class NmpcNode(Node):
    def __init__(self, **kwargs: object) -> None:
        super().__init__('nmpc', **kwargs)

        def dp(name: str, default: object, description: str, **kw: object) -> object:
            # read once here: nothing is applied at run time, so every parameter is read-only
            return declare(self, name, default, description, read_only=True, **kw)

        sc = dp('scenario', 'I', "the paper's scenario (I: straight, II: obstacle)",
                choices=SCENARIO_IDS)
        # the scenario geometry: the scenario file's /** keys, by their names (one owner,
        # needle_common.geometry: it checks them and derives the desired path)
        # the defaults: the paper's scenario II (ranges and words: needle_common.geometry)
        geo_values = declare_geometry(self, PAPER)
        if sc != 'II':
            geo_values['obstacle_radius_m'] = 0.0  # scenario I has no obstacle (not checked)
        try:
            geometry = ScenarioGeometry.from_params(geo_values, where=self.get_name())
        except ValueError as exc:
            raise ParameterError(f'parameter refused: {exc}') from None
        if sc == 'II' and not geometry.has_obstacle:
            raise ParameterError(f'{self.get_name()}: parameter refused: scenario II needs an '
                                 'obstacle (obstacle_radius_m > 0)')
        horizon = dp('horizon_m', -1.0,
                     'horizon in depth; 0: to the target; -1: the scenario default',
                     lo=-1.0, hi=0.2, units='m')
        u_max = dp('u_max', 3, 'most rotations in the horizon', lo=0, hi=8)
        max_rot = dp('max_rotations', ControllerConfig.max_rotations,
                     'most rotations of the whole insertion (the paper: 7); 0: no limit',
                     lo=0, hi=100)
        lam = dp('rotation_penalty_mm2', -1.0, 'Lambda; -1: the scenario default', lo=-1.0,
                 hi=1e3, units='mm^2/rotation')
        grid = dp('grid_m', 1e-3, 'rotation depth grid', lo=1e-4, hi=2e-2, units='m')
        tw = dp('target_weight', -1.0,
                'share of the cost on the final depth; -1: the scenario default', lo=-1.0,
                hi=1.0)
        margin = dp('obstacle_margin_m', 1.0e-3, "obstacle margin of the plan (the clearance "
                    "tube adds the prediction's uncertainty)", lo=0.0, hi=0.01, units='m')
        solver = dp('solver', 'exact', 'the solver', choices=SOLVER_NAMES)
        model_name = dp('model', 'mechanics', 'the predictor', choices=MODELS)
        budget = dp('annealing_budget_s', 10.0, 'SA time budget t_c', lo=0.01, hi=60.0,
                    units='s')
        t_max = dp('t_max_s', 0.5, 'time offset of the solve', lo=0.0, hi=30.0, units='s')
        period = dp('period_s', 0.5, 'solve period', lo=0.01, hi=30.0, units='s')
        adapt = dp('adaptation', False,
                   "re-estimate the bevel-force scale from the tracked history and plan with it "
                   "(needle_mpc.adaptation; model 'mechanics' only), published on "
                   'model/estimate')
        check = dp('clearance_check', True,
                   'obstacle scenario: check each decision against the true-tip clearance '
                   '(needle_mpc.clearance) and publish where the insertion must stop on '
                   'mpc/depth_limit; false: always inf')
        # the clearance_* parameters, from needle_mpc.clearance (one table: the evaluation's
        # --clearance-param and params files are held to the same names and ranges)
        clearance = None
        if check:
            cd = ClearanceConfig()
            clearance = clearance_from_params({
                name: dp(name, getattr(cd, CLEARANCE_PARAMS[name]), desc, lo=lo, hi=hi,
                         units=units)
                for name, (desc, lo, hi, units) in CLEARANCE_DECLARATIONS.items()})
        # the insertion speed is the driver's (robot/insertion_speed, latched): the nominal
        # 2 mm/s of ProblemConfig until it arrives, then whatever the driver runs at
        kw: dict = {'u_max': u_max, 'grid_m': grid, 'obstacle_margin_m': margin}
        if lam >= 0.0:
            kw['rotation_penalty_mm2'] = lam
        if horizon >= 0.0:
            kw['horizon_m'] = horizon
        if tw >= 0.0:
            kw['target_weight'] = tw
        # the paper's solver reads the paper's cost (scenario I: path tracking; controller.py)
        pc, desired, ob = scenario(sc, geometry=geometry, literal=solver == 'paper-sa', **kw)
        solver_obj = make_solver(solver, time_budget_s=budget) \
            if solver in ('annealing', 'paper-sa') else make_solver(solver)
        # a needle_calibrate params file's model_* parameters (negative: Table 1)
        model = make_model(model_name, *declare_model_params(
            self, NeedleParams(), controller_model_options()))
        # fill the model's caches (step maps, impulse-response table) before the first decision
        model.transfer(model.initial_state(), pc.target_depth_m, pc.speed_mps)
        estimator = None
        if adapt and isinstance(model, MechanicsModel):
            estimator = CurvatureEstimator(model, speed_mps=pc.speed_mps)
        elif adapt:
            self.get_logger().warning(f"adaptation needs model 'mechanics' (got "
                                      f"{model_name!r}): planning with the nominal model")
        self.controller = NmpcController(model, solver_obj, desired,
                                         ControllerConfig(pc, t_max, clearance=clearance,
                                                          max_rotations=max_rot),
                                         ob, estimator)
        self.controller.prepare()  # the robust plan's scenario models, before the first decision
        self.fixed_plan = fixed_schedule(self, geometry.target_m[0])  # None: the controller solves
        self.rejector = InputRejector(self)
        self._tip_stamps = StampGuard(self, 'tracking/tip', self.rejector)
        self._joint_stamps = StampGuard(self, 'robot/joint_states', self.rejector)
        self._sources = SourceGuard(self, self.rejector)
        self._clock_monitor = ClockMonitor(self)
        self._lock = threading.Lock()
        self._pub_lock = threading.Lock()  # the solver thread's publishes vs destroy_node
        self.inputs = ControllerInputs()  # guarded by self._lock
        self.last_plan: Optional[tuple[float, ...]] = None
        self.solve_count = 0
        # one identified publisher per input: a second one makes the input untrusted (refused)
        # polled (needle_common.executor): taken in reception order at each period, before the
        # solver thread is woken; the depths hold a period of each stream
        poll(self._sources.subscribe(PointStamped, 'tracking/tip', self._on_tip,
                                     polled(SENSOR_QOS, 200)))
        poll(self._sources.subscribe(PoseArray, 'tracking/cutting_path', self._on_cp,
                                     polled(STATE_QOS, 200)))
        poll(self._sources.subscribe(JointState, 'robot/joint_states', self._on_joints,
                                     polled(STATE_QOS, 200)))
        self._speed: Optional[float] = None  # the driver's, guarded by self._lock
        self._sources.subscribe(Float64, SPEED, self._on_speed, LATCHED_QOS)
        # the driver's executed flips (latched): cross-checked against the joints' turns
        self._sources.subscribe(Float64MultiArray, FLIPS, self._on_flips, LATCHED_QOS)
        self.flip_note = ''  # the newest flip_check verdict ('' = agree)
        self.pub = self.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
        self.pub_time = self.create_publisher(Float64, 'mpc/solve_time', STATE_QOS)
        self.pub_limit = self.create_publisher(Float64, 'mpc/depth_limit', STATE_QOS)
        self.last_clearance = ''  # the newest check's verdict, one line
        self.pub_estimate = (self.create_publisher(Float64MultiArray, 'model/estimate',
                                                   STATE_QOS) if estimator else None)
        # the timer only wakes the solver thread (a solve longer than the period runs the next
        # one right after it, never two at once)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.timer = self.create_timer(period, self._on_period)
        # the solver thread's numpy calls release the GIL many times per solve (the 8-mode
        # model's step maps and impulse tables: hundreds of small products); with CPython's
        # 5 ms switch interval a thread busy with callbacks (a message flood) then keeps it
        # for 5 ms each time, and a 0.06 s table took over 30 s (tests/faults/test_fuzz_nodes)
        if sys.getswitchinterval() > 5e-4:
            sys.setswitchinterval(5e-4)
        self._worker = threading.Thread(target=self._work, name='nmpc-solver', daemon=True)
        self._worker.start()
        self.decision_times_s: deque[float] = deque(maxlen=200)  # the last 200 decisions
        self._solver_name = solver
        self._diag = NodeDiagnostics(self, self._health, self.rejector, sources=self._sources)
        if self.fixed_plan is not None:
            self._solver_name = 'fixed schedule'
            self.get_logger().info(
                f'nmpc: fixed schedule {[round(r * 1e3, 1) for r in self.fixed_plan]} mm (no '
                f'solve), period {period:g} s')
        else:
            self.get_logger().info(f'nmpc: scenario {sc}, solver {solver}, period {period:g} '
                                   's: subscribed')

    # subscription callbacks: validate and store
    def _on_tip(self, msg: PointStamped) -> None:
        try:
            tip = tip_from_msg(msg)
        except ValueError as exc:
            self.rejector.reject('tracking/tip', str(exc))
            return
        with self._lock:
            if self._tip_stamps.accept(msg.header.stamp):
                self.inputs.on_tip(*tip)

    def _on_cp(self, msg: PoseArray) -> None:
        try:
            cp = cutting_path_from_msg(msg)
        except ValueError as exc:
            self.rejector.reject('tracking/cutting_path', str(exc))
            return
        with self._lock:
            self.inputs.on_cutting_path(cp)

    def _on_joints(self, msg: JointState) -> None:
        try:
            joints = joint_positions(msg, ('insertion', 'rotation'))
            depth, angle = joints['insertion'][0], joints['rotation'][0]
        except ValueError as exc:
            self.rejector.reject('robot/joint_states', str(exc))
            return
        with self._lock:
            if self._joint_stamps.accept(msg.header.stamp):
                self.inputs.on_joints(depth, angle)

    def _on_speed(self, msg: Float64) -> None:
        speed = float(msg.data)
        if not (math.isfinite(speed) and 0.0 < speed <= MAX_INSERTION_SPEED_MPS):
            self.rejector.reject(SPEED, f'insertion speed {speed} m/s (the driver is stopped or '
                                 f'it is not a speed in (0, {MAX_INSERTION_SPEED_MPS}]): '
                                 'planning keeps '
                                 f'{self.controller.config.problem.speed_mps * 1e3:.2f} mm/s')
            return
        with self._lock:
            self._speed = speed

    def _on_flips(self, msg: Float64MultiArray) -> None:
        try:
            depths = flips_from_array(msg.data)
        except ValueError as exc:
            self.rejector.reject(FLIPS, f'{exc} (the cross-check keeps the last good list)')
            return
        with self._lock:
            self.inputs.on_driver_flips(depths)

    def _on_period(self) -> None:
        drain(self)  # the inputs, stored under the lock by the callbacks
        self._wake.set()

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
        # issue 25: no publish from the solver thread once this returns (a publish racing the
        # destruction of its publisher and context can hang in the middleware); a publish in
        # progress is short, a solve in progress is not waited for here
        with self._pub_lock:
            self._stop.set()
        self._wake.set()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            # a solve in progress is not interrupted: wait at most 1.5 s (a stop must take
            # under 2 s); the daemon thread then finds the context closed and returns
            self._worker.join(timeout=1.5)
        super().destroy_node()

    def _health(self) -> Health:
        times = list(self.decision_times_s)
        stats = summary(times)
        plan = self.last_plan
        state = (f'deciding: {self.solve_count} decisions' if self.solve_count
                 else 'waiting for the first decision')
        return Health(state=state, values={
            'decisions': self.solve_count, 'solver': self._solver_name,
            'decision time last [s]': times[-1] if times else None,
            'decision time p50 [s]': stats['p50'], 'decision time p95 [s]': stats['p95'],
            'decision time max [s]': stats['max'],
            'plan [m]': ', '.join(f'{d:.4f}' for d in plan) if plan else '',
            'insertion speed [m/s]': self.controller.config.problem.speed_mps,
            'clearance': self.last_clearance,
            'executed flips': self.flip_note or 'no disagreement with robot/flips'})

    def _solve(self) -> None:
        if self.fixed_plan is not None:
            self._publish_fixed(self.fixed_plan)
            return
        with self._lock:
            meas = self.inputs.measurement()
            speed = self._speed
            flip_note = self.inputs.flip_check()
        if flip_note != self.flip_note:
            # the plan counts the started and the shown turns (ControllerInputs); say a mismatch
            if flip_note:
                self.get_logger().warning(f'executed flips disagree: {flip_note}')
            else:
                self.get_logger().info('executed flips agree with robot/flips again')
            self.flip_note = flip_note
        if speed is not None and speed != self.controller.config.problem.speed_mps:
            self.controller.set_speed(speed)  # the driver's speed, changed at run time
            self.get_logger().info(f'planning for the insertion speed {speed * 1e3:.2f} mm/s '
                                   f'({SPEED})')
        depth = meas.depth_m
        try:
            res = self.controller.step(meas)
        except ValueError as exc:
            self.rejector.reject('nmpc solve', str(exc))
            return
        self.last_plan = res.plan_m
        self.solve_count += 1
        with self._pub_lock:
            if self._stop.is_set():
                return  # stopping: the node's publishers and context are being destroyed
            self._publish(res, depth)

    def _publish_fixed(self, plan: tuple[float, ...]) -> None:
        t0 = time.perf_counter()
        msg = plan_to_msg(plan)
        self.last_plan = plan
        self.solve_count += 1
        with self._pub_lock:
            if self._stop.is_set():
                return
            self.pub_limit.publish(Float64(data=math.inf))  # no obstacle check: no limit
            self.pub.publish(msg)
            wall = time.perf_counter() - t0
            self.pub_time.publish(Float64(data=wall))
            self.decision_times_s.append(wall)

    def _publish(self, res: Any, depth: float) -> None:
        # the limit first: the driver must never act on a plan without the limit it came with
        self.pub_limit.publish(Float64(data=float(res.depth_limit_m)))
        self.pub.publish(plan_to_msg(res.plan_m))
        if res.clearance is not None:
            verdict = res.clearance.describe()
            if not res.clearance.ok and (not self.last_clearance.startswith('no plan')):
                self.get_logger().warning(f'depth {depth * 1e3:.1f} mm: {verdict}')
            elif res.clearance.ok and self.last_clearance.startswith('no plan'):
                self.get_logger().info(f'depth {depth * 1e3:.1f} mm: {verdict} again')
            self.last_clearance = verdict
        self.pub_time.publish(Float64(data=float(res.wall_s)))
        self.decision_times_s.append(float(res.wall_s))
        if res.estimate is not None and self.pub_estimate is not None:
            self.pub_estimate.publish(estimate_to_msg(res.estimate))
        if res.solution is not None and not math.isinf(res.solution.cost):
            self.get_logger().debug(
                f'depth {depth * 1e3:.1f} mm: plan {[round(r * 1e3, 1) for r in res.plan_m]} '
                f'mm, cost {res.solution.cost:.4f} mm^2, {res.wall_s * 1e3:.0f} ms')


def fixed_schedule(node: Node, max_depth_m: float) -> Optional[tuple[float, ...]]:
    """
    Declare ``fixed_schedule_m`` (read-only, a double array, not set by default) and check it.

    Returns None (not set: the controller solves) or the plan: the depths > 0, which must be
    finite, strictly ascending and at most ``max_depth_m`` (ParameterError in one line).
    """
    desc = descriptor('a fixed plan instead of the controller: these flip depths are published '
                      'on mpc/command every period and nothing is solved (a calibration '
                      'insertion); depths <= 0 are dropped, [0.0] = no flip; not set: solve',
                      None, units='m', read_only=True)
    desc.type = Parameter.Type.DOUBLE_ARRAY.value
    try:
        value = node.declare_parameter(FIXED_SCHEDULE, Parameter.Type.DOUBLE_ARRAY, desc).value
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        raise ParameterError(f'{node.get_name()}: parameter {FIXED_SCHEDULE!r} refused: '
                             f'expected a double array [m] ({exc})') from exc
    if value is None:
        return None
    depths = [float(v) for v in value]
    plan = tuple(d for d in depths if not d <= 0.0)
    bad = [d for d in plan if not math.isfinite(d) or d > max_depth_m]
    if bad or any(b <= a for a, b in zip(plan, plan[1:])):
        raise ParameterError(
            f'{node.get_name()}: parameter {FIXED_SCHEDULE!r} = {depths} refused: expected '
            f'finite flip depths, strictly ascending, in (0, {max_depth_m:g}] m')
    return plan


def estimate_to_msg(estimate: Estimate) -> Float64MultiArray:
    """``model/estimate``: [theta, std, used theta, windows, resets, skipped], labelled."""
    msg = Float64MultiArray(data=[float(v) for v in estimate.as_array()])
    msg.layout.dim = [MultiArrayDimension(label=','.join(ESTIMATE_LABELS),
                                          size=len(ESTIMATE_LABELS),
                                          stride=len(ESTIMATE_LABELS))]
    return msg


def main(args: Optional[list[str]] = None) -> None:
    run_node(NmpcNode, args=args)


if __name__ == '__main__':
    main()
