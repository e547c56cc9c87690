"""
``predictor`` node: the model re-initialised from the measured state, predicting under the plan.

Subscribes ``tracking/tip`` (PointStamped), ``tracking/cutting_path`` (PoseArray),
``robot/joint_states`` (JointState), ``mpc/command`` (Float64MultiArray of planned flip
depths) and the driver's executed flips ``robot/flips`` (Float64MultiArray, latched: the plan
depths it executed, their one owner; the ``observer`` re-initialisation replays those behind
the measured tip, the other rules ignore them), each input through the node's ``SourceGuard``
with the launcher's pins; publishes ``model/prediction`` (PoseArray: x = depth, y = predicted
tip deflection) at ``rate_hz``.  With ``use_estimate`` (default) it also takes the nmpc's
``model/estimate`` and predicts with the bevel-force scale the nmpc plans with (its
``used_theta``, within [``estimate_min``, ``estimate_max``];
``MechanicsModel.with_bevel_force_scale``), so the prediction and the plan come from the same
model.  The insertion speed is the driver's (``robot/insertion_speed``, latched; a run-time
change applies to the next prediction).  Callbacks only validate and store; the timer computes.
"""

import math
from typing import Any, Optional

from geometry_msgs.msg import PointStamped, PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from needle_common.contract import MAX_INSERTION_SPEED_MPS
from needle_common.conversions import (
    finite_point,
    flips_from_array,
    joint_positions,
    path_to_pose_array,
    plan_from_array,
    pose_array_to_path,
)
from needle_common.diagnostics import Health, NodeDiagnostics
from needle_common.executor import drain, poll
from needle_common.guards import ClockMonitor, InputRejector, SourceGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_common.qos import LATCHED_QOS, polled, SENSOR_QOS, STATE_QOS
from needle_model.bevel import bevel_sign

from .kinematic import KinematicModel
from .mechanics import MechanicsModel, ModelOptions, STEERING_MODES
from .model_params import declare_model_params
from .params import NeedleParams
from .predictor import measured_state, Predictor

SPEED = 'robot/insertion_speed'  # the driver's insertion speed (m/s, latched)
FLIPS = 'robot/flips'  # the driver's executed flips (plan depths, m, latched)
NOMINAL_SPEED_MPS = 2e-3  # until the driver's arrives (the paper's 2 mm/s)


class PredictorNode(Node):
    def __init__(self, **kwargs: object) -> None:
        super().__init__('predictor', **kwargs)
        # applied at run time (``_on_set``): the rate, the depth and the spacing
        self._rate_hz = declare(self, 'rate_hz', 10.0, 'prediction rate', lo=0.1, hi=200.0,
                                units='Hz')
        # the insertion speed is the driver's (robot/insertion_speed, latched): the nominal
        # 2 mm/s until it arrives
        self._speed = NOMINAL_SPEED_MPS
        self._depth_end = declare(self, 'max_depth_m', 0.14, 'predict to this depth', lo=0.01,
                                  hi=0.2, units='m')
        self._sample = declare(self, 'output_spacing_m', 1e-3, 'spacing of published samples',
                               lo=1e-4, hi=0.01, units='m')
        # the model is built once: read-only
        n_modes = declare(self, 'n_modes', STEERING_MODES, 'Galerkin modes', lo=1, hi=24,
                          read_only=True)
        self._step = declare(self, 'step_m', 5e-4, 'integration depth step', lo=1e-5, hi=5e-3,
                             units='m', read_only=True)
        kind = declare(self, 'model', 'mechanics', "'mechanics' or 'kinematic'",
                       choices=('mechanics', 'kinematic'), read_only=True)
        params_file = declare(self, 'params_file', '',
                              'YAML of needle/tissue parameters (empty: Table 1)', read_only=True)
        params = NeedleParams.from_yaml(params_file) if params_file else NeedleParams()
        # a needle_calibrate params file's model_* parameters (negative: unchanged)
        params, options = declare_model_params(
            self, params, ModelOptions(n_modes=n_modes, step_m=self._step))
        self._model: Predictor[Any] = (
            MechanicsModel(params, options)
            if kind == 'mechanics' else KinematicModel(None, params, self._step))
        self._use_estimate = declare(self, 'use_estimate', True,
                                     "predict with the nmpc's model/estimate (the bevel-force "
                                     'scale it plans with); mechanics model only',
                                     read_only=True)
        self._theta_lo = declare(self, 'estimate_min', 0.5, 'smallest accepted bevel-force '
                                 'scale (a value outside is refused)', lo=0.1, hi=1.0,
                                 read_only=True)
        self._theta_hi = declare(self, 'estimate_max', 2.0, 'largest accepted bevel-force '
                                 'scale', lo=1.0, hi=10.0, read_only=True)
        self._nominal = self._model
        self.theta = 1.0  # the bevel-force scale predicted with
        self.add_on_set_parameters_callback(self._on_set)
        self.rejects = InputRejector(self)
        self._tip_stamps = StampGuard(self, 'tracking/tip', self.rejects)
        self._joint_stamps = StampGuard(self, 'robot/joint_states', self.rejects)
        self._sources = SourceGuard(self, self.rejects)
        self._clock_monitor = ClockMonitor(self)
        self._tip: Optional[tuple[float, float]] = None
        self._path: Optional[tuple] = None
        self._joints: Optional[dict] = None
        self._flips: list[float] = []  # the driver's executed flips (robot/flips; observer)
        self._plan: list[float] = []
        self.last_prediction = None
        # one identified publisher per input: a second one makes the input untrusted (refused)
        # the fast inputs are polled: taken at the start of each prediction (step)
        poll(self._sources.subscribe(PointStamped, 'tracking/tip', self._on_tip,
                                     polled(SENSOR_QOS)))
        poll(self._sources.subscribe(PoseArray, 'tracking/cutting_path', self._on_path,
                                     polled(STATE_QOS)))
        poll(self._sources.subscribe(JointState, 'robot/joint_states', self._on_joints,
                                     polled(STATE_QOS)))
        self._sources.subscribe(Float64MultiArray, 'mpc/command', self._on_plan, STATE_QOS)
        self._sources.subscribe(Float64, SPEED, self._on_speed, LATCHED_QOS)
        # the driver's executed flips (latched, its one owner): the observer re-initialisation
        # replays them (the other rules do not use them)
        self._sources.subscribe(Float64MultiArray, FLIPS, self._on_flips, LATCHED_QOS)
        if self._use_estimate and isinstance(self._model, MechanicsModel):
            self._sources.subscribe(Float64MultiArray, 'model/estimate', self._on_estimate,
                                    STATE_QOS)
        self._pub = self.create_publisher(PoseArray, 'model/prediction', LATCHED_QOS)
        self._timer = self.create_timer(1.0 / self._rate_hz, self.step)
        self._diag = NodeDiagnostics(self, self._health, self.rejects, sources=self._sources)

    def _health(self) -> Health:
        if self._joints is None:
            state = 'waiting for robot/joint_states'
        else:
            state = 'predicting' + ('' if self._tip is not None else ' (no tracked tip yet)')
        rate = float(self.get_parameter('rate_hz').value)
        return Health(state=state, values={'planned flips': len(self._plan), 'rate [Hz]': rate,
                                           'bevel-force scale': self.theta})

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        # n_modes, step_m, model and params_file are read-only: rclpy refuses them before this
        for p in params:
            if p.name == 'rate_hz':
                self._timer.cancel()
                self._timer = self.create_timer(1.0 / float(p.value), self.step)
            elif p.name == 'max_depth_m':
                self._depth_end = float(p.value)
            elif p.name == 'output_spacing_m':
                self._sample = float(p.value)
        return SetParametersResult(successful=True)

    def _on_speed(self, msg: Float64) -> None:
        speed = float(msg.data)
        if not (math.isfinite(speed) and 0.0 < speed <= MAX_INSERTION_SPEED_MPS):
            self.rejects.reject(SPEED, f'insertion speed {speed} m/s (the driver is stopped or '
                                f'it is not a speed in (0, {MAX_INSERTION_SPEED_MPS}]): '
                                f'predicting at {self._speed * 1e3:.2f} mm/s')
            return
        self._speed = speed

    def _on_tip(self, msg: PointStamped) -> None:
        bad = finite_point(msg.point.x, msg.point.y, msg.point.z)
        if bad:
            self.rejects.reject('tracking/tip', bad)
            return
        if not 0.0 <= msg.point.x < 0.2:
            self.rejects.reject('tracking/tip', f'depth x = {msg.point.x} m out of [0, 0.2)')
            return
        if not self._tip_stamps.accept(msg.header.stamp):
            return
        self._tip = (msg.point.x, msg.point.y)

    def _on_path(self, msg: PoseArray) -> None:
        try:
            self._path = pose_array_to_path(msg)
        except ValueError as exc:
            self.rejects.reject('tracking/cutting_path', str(exc))

    def _on_joints(self, msg: JointState) -> None:
        try:
            joints = joint_positions(msg)
        except ValueError as exc:
            self.rejects.reject('robot/joint_states', str(exc))
            return
        if self._joint_stamps.accept(msg.header.stamp):
            self._joints = joints

    def _on_flips(self, msg: Float64MultiArray) -> None:
        try:
            self._flips = flips_from_array(msg.data)
        except ValueError as exc:
            self.rejects.reject(FLIPS, f'{exc} (the last good list is kept)')

    def _on_plan(self, msg: Float64MultiArray) -> None:
        try:
            self._plan = plan_from_array(msg.data)
        except ValueError as exc:
            self.rejects.reject('mpc/command', str(exc))

    def _on_estimate(self, msg: Float64MultiArray) -> None:
        if len(msg.data) < 3:
            self.rejects.reject('model/estimate', f'{len(msg.data)} values, expected at least 3 '
                                '(theta, std, used theta, ...)')
            return
        used = float(msg.data[2])
        if not (math.isfinite(used) and self._theta_lo <= used <= self._theta_hi):
            self.rejects.reject('model/estimate', f'used theta {used} outside '
                                f'[{self._theta_lo}, {self._theta_hi}]')
            return
        if used != self.theta:
            assert isinstance(self._nominal, MechanicsModel)
            self._model = self._nominal.with_bevel_force_scale(used)
            self.theta = used

    def step(self) -> Optional[PoseArray]:
        """Predict from the latest measured state and publish; None until there is a state."""
        drain(self)
        if self._joints is None:
            return None
        sign = bevel_sign(self._joints['rotation'][0])
        tip_d, tip_y = self._tip if self._tip is not None else (None, None)
        if tip_d is not None and tip_d >= self._depth_end - 1e-4:
            return None
        try:
            # the controller's rule (needle_model.predictor.measured_state): the state at the
            # measured tip with the bevel's sign there, and the flips executed after it
            # replayed; the fresh start while the tip lies within the hand pre-insertion.
            # Before session 10 this node took the sign now at the tip and left out the
            # executed flips after it, and re-initialised inside the pre-insertion
            cp = self._path if tip_d is not None and tip_d > 0 else None
            state, d0, replay = measured_state(self._model, tip_d, tip_y, cp, sign,
                                               self._flips, self._speed)
            # the plan repeats a committed flip until the nmpc's next command: once the driver
            # has executed it, it is one of the flips replayed
            plan = [r for r in self._plan if r > d0
                    and not any(abs(r - e) <= 1e-9 for e in self._flips)]
            pred = self._model.predict(state, self._depth_end, self._speed,
                                       sorted(list(replay) + plan))
        except ValueError as exc:
            self.get_logger().error(f'prediction failed from the tip {self._tip}: {exc}')
            return None
        k = max(1, int(round(self._sample / max(self._step, 1e-9))))
        idx = list(range(0, pred.depth_m.size, k))
        if idx[-1] != pred.depth_m.size - 1:
            idx.append(pred.depth_m.size - 1)
        if not math.isfinite(float(pred.tip_m[-1])):
            self.get_logger().error('prediction produced non-finite values; not published')
            return None
        msg = path_to_pose_array(pred.depth_m[idx], pred.tip_m[idx], 'tissue',
                                 self.get_clock().now().to_msg())
        self.last_prediction = pred
        self._pub.publish(msg)
        return msg


def main(args: Optional[list[str]] = None) -> None:
    run_node(PredictorNode, args)


if __name__ == '__main__':
    main()
