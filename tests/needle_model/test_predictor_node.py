"""In-process test of the predictor node: its prediction matches the core's."""

import os

from geometry_msgs.msg import PointStamped, PoseArray
from helpers import spin_until, wait_for_subscribers
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from needle_common.conversions import path_to_pose_array, pose_array_to_path
from needle_model.mechanics import MechanicsModel, ModelOptions, STEERING_MODES
from needle_model.predictor_node import PredictorNode

pytestmark = pytest.mark.node


def _joints(insertion: float, rotation: float) -> JointState:
    msg = JointState()
    msg.name = ['insertion', 'rotation', 'probe']
    msg.position = [insertion, rotation, insertion - 1e-3]
    msg.velocity = [0.002, 0.0, 0.002]
    return msg


def test_prediction_matches_core(ros_context: object, executor: object) -> None:
    import rclpy

    # robot/flips pinned to this process (as the launcher pins it to the driver's)
    node = PredictorNode(context=ros_context, parameter_overrides=[
        Parameter('rate_hz', value=20.0), Parameter('max_depth_m', value=0.14),
        Parameter('pinned_publishers', value=[f'robot/flips={os.getpid()}'])])
    probe = rclpy.create_node('probe', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    got: list[PoseArray] = []
    probe.create_subscription(PoseArray, 'model/prediction', got.append, 10)
    from needle_common.qos import LATCHED_QOS, SENSOR_QOS, STATE_QOS
    pub_tip = probe.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    pub_path = probe.create_publisher(PoseArray, 'tracking/cutting_path', STATE_QOS)
    pub_js = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    pub_cmd = probe.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
    pub_flips = probe.create_publisher(Float64MultiArray, 'robot/flips', LATCHED_QOS)
    for pub in (pub_tip, pub_path, pub_js, pub_cmd, pub_flips):
        assert wait_for_subscribers(executor, pub)
    pub_flips.publish(Float64MultiArray(data=[0.03]))  # the driver's flip (latched)
    depths = np.linspace(0.0, 0.05, 26)
    cp = 0.4 * depths ** 2
    pub_path.publish(path_to_pose_array(depths, cp, 'tissue', probe.get_clock().now().to_msg()))
    tip = PointStamped()
    tip.header.frame_id = 'tissue'
    tip.point.x, tip.point.y = 0.05, float(cp[-1])
    pub_tip.publish(tip)
    pub_js.publish(_joints(0.051, np.pi))  # bevel flipped once: sign -1
    pub_cmd.publish(Float64MultiArray(data=[0.09, 0.07]))

    def ready() -> bool:
        return bool(got) and node._plan == [0.07, 0.09] and node._tip is not None \
            and node._path is not None and node._joints is not None and \
            node._flips == [0.03] and abs(pose_array_to_path(got[-1])[0][0] - 0.05) < 1e-12
    assert spin_until(executor, ready, timeout=20.0)
    xs, ys = pose_array_to_path(got[-1])
    # the paper's rule (the default) ignores the executed flips: the same as without them
    model = MechanicsModel(options=ModelOptions(n_modes=STEERING_MODES))  # the node's default
    state = model.initial_state(0.05, float(cp[-1]), (depths, cp), -1, 0.002)
    ref = model.predict(state, 0.14, 0.002, [0.07, 0.09])
    np.testing.assert_allclose(ys, np.interp(xs, ref.depth_m, ref.tip_m), atol=1e-12)
    assert xs[-1] == 0.14
    assert ys[0] == cp[-1]


def test_bad_input_is_rejected_and_node_keeps_running(ros_context: object,
                                                      executor: object) -> None:
    import rclpy

    # robot/flips pinned to another process (the launcher's driver): this one is an impostor
    driver_pid = os.getpid() + 1
    node = PredictorNode(context=ros_context, parameter_overrides=[
        Parameter('pinned_publishers', value=[f'robot/flips={driver_pid}'])])
    probe = rclpy.create_node('probe2', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    from needle_common.qos import LATCHED_QOS, SENSOR_QOS, STATE_QOS
    pub_tip = probe.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    pub_js = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    pub_path = probe.create_publisher(PoseArray, 'tracking/cutting_path', STATE_QOS)
    pub_flips = probe.create_publisher(Float64MultiArray, 'robot/flips', LATCHED_QOS)
    for pub in (pub_tip, pub_js, pub_path):
        assert wait_for_subscribers(executor, pub)
    pub_flips.publish(Float64MultiArray(data=[0.01]))
    bad_tip = PointStamped()
    bad_tip.point.x, bad_tip.point.y = 0.05, float('nan')
    pub_tip.publish(bad_tip)
    bad_js = _joints(0.05, 0.0)
    bad_js.name = ['insertion', 'rotation']
    pub_js.publish(bad_js)
    pub_path.publish(path_to_pose_array([0.0], [0.0], 'tissue', probe.get_clock().now().to_msg()))
    assert spin_until(executor, lambda: node.rejects.total >= 3
                      and node.rejects.impostors['robot/flips'] >= 1, timeout=10.0)
    # the impostor is refused and named (node, GID, pid; logged as 'impostor on robot/flips')
    who = node.rejects.last_impostor['robot/flips']
    assert who.startswith('/probe2 (gid ') and f'pid {os.getpid() & 0xFFFF}' in who, who
    assert f'pinned pid {driver_pid}' in who
    assert node._flips == [] and not node._sources.trusted('robot/flips')
    assert node.rejects.counts['tracking/tip'] == 1
    assert node.rejects.counts['robot/joint_states'] == 1
    assert node.rejects.counts['tracking/cutting_path'] == 1
    assert node._tip is None and node._joints is None and node._path is None
    # good data afterwards is used
    pub_js.publish(_joints(0.02, 0.0))
    assert spin_until(executor, lambda: node.last_prediction is not None, timeout=10.0)
    # no tip yet: a fresh insertion, from the straight pre-insertion (ModelOptions.start)
    assert node.last_prediction.depth_m[0] == pytest.approx(ModelOptions().preinsert_m)
    # a run-time parameter change that is not allowed leaves the old value
    res = node.set_parameters([Parameter('n_modes', value=4)])
    assert not res[0].successful
    assert node.get_parameter('n_modes').value == STEERING_MODES == 8


def test_parameters_declared_with_units_the_model_ones_read_only(ros_context: object) -> None:
    import pytest

    node = PredictorNode(context=ros_context)
    try:
        ours = set(node._parameters) - {'use_sim_time', 'start_type_description_service'}
        ro = {n for n in ours if node.describe_parameter(n).read_only}
        assert ro == {'n_modes', 'step_m', 'model', 'params_file', 'use_estimate',
                      'estimate_min', 'estimate_max', 'model_ks_n_m2', 'model_q_n',
                      'model_cs_ns_m2', 'model_p_n', 'model_preinsert_m', 'model_n_modes',
                      'model_reinit', 'pinned_publishers', 'pinned_parent_pid'}
        assert node.describe_parameter('rate_hz').description == 'prediction rate [Hz]'
        assert node.describe_parameter('step_m').description == 'integration depth step [m]'
        res = node.set_parameters([Parameter('model', value='kinematic')])[0]
        assert not res.successful and 'read-only' in res.reason
        res = node.set_parameters([Parameter('rate_hz', value=20.0)])[0]
        assert res.successful and node._timer.timer_period_ns == 50_000_000
    finally:
        node.destroy_node()
    with pytest.raises(ValueError, match="'model'"):
        PredictorNode(context=ros_context, parameter_overrides=[Parameter('model', value='fe')])


def test_prediction_uses_the_nmpc_estimate_and_refuses_bad_ones(ros_context: object,
                                                                executor: object) -> None:
    import rclpy

    from needle_common.qos import SENSOR_QOS, STATE_QOS

    node = PredictorNode(context=ros_context, parameter_overrides=[
        Parameter('rate_hz', value=20.0), Parameter('max_depth_m', value=0.14)])
    probe = rclpy.create_node('probe_est', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    got: list[PoseArray] = []
    probe.create_subscription(PoseArray, 'model/prediction', got.append, 10)
    pub_tip = probe.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    pub_js = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    pub_est = probe.create_publisher(Float64MultiArray, 'model/estimate', STATE_QOS)
    for pub in (pub_tip, pub_js, pub_est):
        assert wait_for_subscribers(executor, pub)
    tip = PointStamped()
    tip.header.frame_id = 'tissue'
    tip.point.x, tip.point.y = 0.03, 1e-3
    pub_tip.publish(tip)
    pub_js.publish(_joints(0.031, 0.0))
    # [theta, std, used theta, windows, resets, skipped]: the nmpc plans with 1.3
    pub_est.publish(Float64MultiArray(data=[1.31, 0.05, 1.3, 4.0, 0.0, 0.0]))
    assert spin_until(executor, lambda: node.theta == 1.3 and bool(got)
                      and node._tip is not None, timeout=20.0)
    n = len(got)
    assert spin_until(executor, lambda: len(got) > n + 1)
    xs, ys = pose_array_to_path(got[-1])
    scaled = MechanicsModel(options=ModelOptions(n_modes=STEERING_MODES)).with_bevel_force_scale(
        1.3)
    ref = scaled.predict(scaled.initial_state(0.03, 1e-3, None, 1, 0.002), 0.14, 0.002, [])
    np.testing.assert_allclose(ys, np.interp(xs, ref.depth_m, ref.tip_m), atol=1e-12)
    # out of bounds and malformed: refused, the scale stays
    pub_est.publish(Float64MultiArray(data=[9.0, 0.01, 9.0]))
    pub_est.publish(Float64MultiArray(data=[1.0]))
    assert spin_until(executor, lambda: node.rejects.counts['model/estimate'] >= 2)
    assert node.theta == 1.3


def test_calibrated_model_parameters_are_applied(ros_context: object) -> None:
    node = PredictorNode(context=ros_context, parameter_overrides=[
        Parameter('model_ks_n_m2', value=2.5e5), Parameter('model_q_n', value=0.9),
        Parameter('model_preinsert_m', value=0.007), Parameter('model_reinit', value='observer')])
    try:
        p, o = node._model.params, node._model.options
        assert (p.ks_n_m2, p.q_n, o.preinsert_m) == (2.5e5, 0.9, 0.007)
        assert (p.cs_ns_m2, p.p_n) == (9.6e4, 0.29)  # negative: Table 1
        assert o.reinit == 'observer'  # model_reinit
        # the observer needs the executed flips: the driver's robot/flips, not the joints'
        # turns (their one owner)
        for k, (d, rot) in enumerate([(0.02, 0.0), (0.03, 0.0), (0.031, np.pi), (0.05, np.pi)]):
            msg = _joints(d, rot)
            msg.header.stamp.sec = k + 1
            node._on_joints(msg)
        assert node._flips == []
        node._on_flips(Float64MultiArray(data=[0.0305]))
        assert node._flips == [0.0305]
        # a malformed list is refused in one line; the last good one is kept
        for bad in ([0.04, 0.03], [float('nan')], [-0.01]):
            node._on_flips(Float64MultiArray(data=bad))
        assert node.rejects.counts['robot/flips'] == 3 and node._flips == [0.0305]
        assert 'm: not finite, ascending depths >= # (the last good list is kept)' in next(
            iter(node.rejects.by_reason))
        x = np.arange(0.008, 0.0495, 0.002)
        node._tip, node._path = (0.049, 2e-4), (x, 1e-4 * np.ones(x.size))
        assert node.step() is not None and node.last_prediction.depth_m[0] == 0.049
    finally:
        node.destroy_node()


def test_prediction_starts_where_the_controllers_plan_does(ros_context: object) -> None:
    # needle_model.predictor.measured_state, the nmpc's rule: the bevel's sign at the measured
    # tip (a flip executed after the image's depth undone, then replayed), and the fresh start
    # while the tip lies within the hand pre-insertion (session 10: the node took the sign now
    # at the tip, left the flip out, and re-initialised inside the pre-insertion)
    node = PredictorNode(context=ros_context, parameter_overrides=[
        Parameter('max_depth_m', value=0.14)])
    try:
        model = node._model
        x = np.arange(0.008, 0.0505, 0.002)
        cp = 1e-4 * np.ones(x.size)
        msg = _joints(0.053, np.pi)  # one flip executed, at 52 mm: the bevel is -1 now
        msg.header.stamp.sec = 1
        node._on_joints(msg)
        node._on_flips(Float64MultiArray(data=[0.052]))
        node._tip, node._path = (0.05, 1e-4), (x, cp)
        node._plan = [0.052, 0.07]  # the committed flip repeated, and the next one
        assert node.step() is not None
        got = node.last_prediction
        state = model.initial_state(0.05, 1e-4, (x, cp), 1, 0.002, [])
        ref = model.predict(state, 0.14, 0.002, [0.052, 0.07])
        assert got.depth_m[0] == 0.05
        np.testing.assert_array_equal(got.tip_m, ref.tip_m)
        old = model.predict(model.initial_state(0.05, 1e-4, (x, cp), -1, 0.002, []), 0.14,
                            0.002, [0.07])
        assert np.max(np.abs(old.tip_m - ref.tip_m)) > 1e-5  # the test tells the two apart

        # a tip within the 5 mm pre-insertion, a flip there: the fresh start, the flip from 5 mm
        msg = _joints(0.0045, np.pi)
        msg.header.stamp.sec = 2
        node._on_joints(msg)
        node._on_flips(Float64MultiArray(data=[0.004]))
        node._tip, node._path, node._plan = (0.003, 2e-5), (x[:1], cp[:1]), [0.02]
        assert node.step() is not None
        got = node.last_prediction
        start = model.options.preinsert_m
        ref = model.predict(model.initial_state(), 0.14, 0.002, [start, 0.02])
        assert got.depth_m[0] == pytest.approx(start)
        np.testing.assert_array_equal(got.tip_m, ref.tip_m)
    finally:
        node.destroy_node()
