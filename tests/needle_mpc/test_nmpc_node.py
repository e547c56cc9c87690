"""Tier B: the nmpc node in-process (private context, matched-count waits, no sleeps)."""

import threading

from geometry_msgs.msg import PointStamped
from helpers import spin_until, wait_for_publishers, wait_for_subscribers
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from needle_common.parameters import ParameterError
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_mpc.nmpc_node import NmpcNode

pytestmark = pytest.mark.node


def test_nmpc_publishes_plans_and_survives_bad_input(ros_context, executor):
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter('period_s', value=0.1), Parameter('t_max_s', value=0.1)])
    io = Node('nmpc_test_io', context=ros_context)
    executor.add_node(node)
    executor.add_node(io)
    got: list[list[float]] = []
    sub = io.create_subscription(Float64MultiArray, 'mpc/command',
                                 lambda m: got.append(list(m.data)), STATE_QOS)
    times: list[float] = []
    tsub = io.create_subscription(Float64, 'mpc/solve_time', lambda m: times.append(m.data),
                                  STATE_QOS)
    limits: list[float] = []
    lsub = io.create_subscription(Float64, 'mpc/depth_limit', lambda m: limits.append(m.data),
                                  STATE_QOS)
    tip_pub = io.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    js_pub = io.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_publishers(executor, sub) and wait_for_publishers(executor, tsub)
    assert wait_for_publishers(executor, lsub)
    # the pre-insertion solve: a plan arrives before any joint state
    assert spin_until(executor, lambda: len(got) >= 1)
    assert wait_for_subscribers(executor, tip_pub) and wait_for_subscribers(executor, js_pub)
    js = JointState(name=['insertion', 'rotation', 'probe'], position=[0.03, 0.0, 0.029])
    tip = PointStamped()
    tip.point.x, tip.point.y = 0.029, 1e-3
    js_pub.publish(js)
    tip_pub.publish(tip)
    n = len(got)
    assert spin_until(executor, lambda: len(got) >= n + 2)
    assert all(r > 0.03 for r in got[-1])
    assert got[-1] == sorted(got[-1]) and len(got[-1]) <= 3
    # malformed input is rejected and counted; the node keeps publishing
    bad = PointStamped()
    bad.point.x, bad.point.y = float('nan'), 0.0
    tip_pub.publish(bad)
    js_pub.publish(JointState(name=['insertion'], position=[0.03]))
    assert spin_until(executor, lambda: node.rejector.counts['tracking/tip'] >= 1
                      and node.rejector.counts['robot/joint_states'] >= 1)
    n = len(got)
    assert spin_until(executor, lambda: len(got) >= n + 1)
    # every decision also reports its computation time (wall-clock seconds)
    assert spin_until(executor, lambda: len(times) >= 3)
    assert all(0.0 < t < 60.0 for t in times)
    # scenario I has no obstacle: no depth limit (inf) with every decision
    assert spin_until(executor, lambda: len(limits) >= 3)
    assert all(v == float('inf') for v in limits)


class _GatedSolver:
    """Wraps a solver; each solve blocks until the test opens the gate."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.entered = threading.Event()
        self.gate = threading.Event()

    def solve(self, problem: object) -> object:
        self.entered.set()
        self.gate.wait(10.0)
        return self.inner.solve(problem)


def test_messages_are_taken_while_a_solve_runs(ros_context, executor):
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter('period_s', value=0.05), Parameter('t_max_s', value=0.1)])
    gated = _GatedSolver(node.controller.solver)
    node.controller.solver = gated
    io = Node('nmpc_test_io2', context=ros_context)
    executor.add_node(node)
    executor.add_node(io)
    js_pub = io.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    try:
        assert wait_for_subscribers(executor, js_pub)
        assert spin_until(executor, gated.entered.is_set)  # a solve is blocked in the solver
        n = node.solve_count
        js_pub.publish(JointState(name=['insertion', 'rotation', 'probe'],
                                  position=[0.02, 0.0, 0.019]))
        # the executor takes the joint state while the solver thread is still inside solve()
        assert spin_until(executor, lambda: node.inputs.depth_m == 0.02)
        assert node.solve_count == n and not gated.gate.is_set()
    finally:
        gated.gate.set()
    assert spin_until(executor, lambda: node.solve_count > n)


def test_adaptation_publishes_the_estimate_with_each_decision(ros_context, executor):
    from needle_mpc.adaptation import ESTIMATE_LABELS

    off = NmpcNode(context=ros_context)
    assert off.controller.adaptation is None and off.pub_estimate is None  # the default
    off.destroy_node()
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter('period_s', value=0.1), Parameter('t_max_s', value=0.1),
        Parameter('adaptation', value=True)])
    assert node.controller.adaptation is not None
    io = Node('nmpc_test_io_est', context=ros_context)
    executor.add_node(node)
    executor.add_node(io)
    got: list[Float64MultiArray] = []
    sub = io.create_subscription(Float64MultiArray, 'model/estimate', got.append, STATE_QOS)
    assert wait_for_publishers(executor, sub)
    assert spin_until(executor, lambda: len(got) >= 2)
    msg = got[-1]
    assert msg.layout.dim[0].label == ','.join(ESTIMATE_LABELS)
    theta, std, used, windows, resets, skipped = msg.data
    # no tracked history yet: the prior, and the nominal model planned with
    assert (theta, used, windows, resets) == (1.0, 1.0, 0.0, 0.0)
    assert std == pytest.approx(node.controller.adaptation.config.prior_std)


def test_nmpc_publishes_a_depth_limit_before_an_obstacle_no_plan_clears(ros_context, executor):
    # scenario II, no rotation allowed, the needle measured on a path straight into the
    # obstacle: each decision says where the insertion must stop, before the obstacle
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter('scenario', value='II'), Parameter('u_max', value=0),
        Parameter('obstacle_center_m', value=[0.04, 0.0]),
        Parameter('period_s', value=0.1), Parameter('t_max_s', value=0.1)])
    io = Node('nmpc_test_io_limit', context=ros_context)
    executor.add_node(node)
    executor.add_node(io)
    limits: list[float] = []
    sub = io.create_subscription(Float64, 'mpc/depth_limit', lambda m: limits.append(m.data),
                                 STATE_QOS)
    tip_pub = io.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    js_pub = io.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_publishers(executor, sub)
    assert wait_for_subscribers(executor, tip_pub) and wait_for_subscribers(executor, js_pub)
    tip = PointStamped()
    tip.point.x, tip.point.y = 0.029, -0.0005  # bevel +y: the path bends into the obstacle

    def feed() -> None:
        js_pub.publish(JointState(name=['insertion', 'rotation', 'probe'],
                                  position=[0.03, 0.0, 0.029]))
        tip_pub.publish(tip)

    feed()
    n = len(limits)
    assert spin_until(executor, lambda: (feed() or True) and len(limits) >= n + 3
                      and limits[-1] < 0.04)
    assert limits[-1] < 0.04 - 0.002  # before the obstacle's near edge
    assert node.last_clearance.startswith('no plan keeps the clearance')


def test_nmpc_plans_with_a_calibrated_model_from_its_parameters(ros_context, tmp_path):
    import yaml

    from needle_model.calibration import load_params_file

    calib = tmp_path / 'calib.yaml'
    calib.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        'model_ks_n_m2': 2.0e5, 'model_q_n': 1.1, 'model_cs_ns_m2': 5.0e5,
        'model_p_n': -1.0, 'model_preinsert_m': 0.006, 'model_n_modes': 5,
        'model_reinit': 'observer'}}}))
    values = yaml.safe_load(calib.read_text())['/**']['ros__parameters']
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()])
    try:
        model = node.controller.model
        want_p, want_o = load_params_file(str(calib))
        assert model.params == want_p and model.options.preinsert_m == want_o.preinsert_m
        assert model.options.n_modes == want_o.n_modes == 5  # model_n_modes
        assert model.options.reinit == want_o.reinit == 'observer'  # model_reinit
        assert model.params.p_n == 0.29  # negative: Table 1
    finally:
        node.destroy_node()


def test_nmpc_with_a_fixed_schedule_publishes_that_plan_and_solves_nothing(ros_context,
                                                                          executor):
    # issue 28: a calibration insertion through the launcher (no controller, planned flips)
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter('period_s', value=0.05),
        Parameter('fixed_schedule_m', value=[0.0, 0.045, 0.085])])
    solves: list[object] = []
    node.controller.step = solves.append  # before the first period: nothing may solve
    io = Node('nmpc_fixed_io', context=ros_context)
    executor.add_node(node)
    executor.add_node(io)
    got: list[list[float]] = []
    sub = io.create_subscription(Float64MultiArray, 'mpc/command',
                                 lambda m: got.append(list(m.data)), STATE_QOS)
    limits: list[float] = []
    io.create_subscription(Float64, 'mpc/depth_limit', lambda m: limits.append(m.data),
                           STATE_QOS)
    assert wait_for_publishers(executor, sub)
    assert spin_until(executor, lambda: len(got) >= 3 and len(limits) >= 3)
    assert all(p == [0.045, 0.085] for p in got)  # the 0.0 is dropped: [0.0] = no flip
    assert all(v == float('inf') for v in limits)
    assert solves == [] and node.solve_count >= 3
    assert node.fixed_plan == (0.045, 0.085)
    # read-only: a run-time change is refused
    assert not node.set_parameters([Parameter('fixed_schedule_m', value=[0.05])])[0].successful
    # not ascending: refused in one line naming the parameter
    with pytest.raises(ParameterError, match='fixed_schedule_m.*strictly ascending'):
        NmpcNode(context=ros_context, parameter_overrides=[
            Parameter('fixed_schedule_m', value=[0.08, 0.05])])


def test_scenario_ii_without_an_obstacle_is_refused_in_one_line(ros_context) -> None:
    """The geometry's shared range allows radius 0 (no obstacle); the nmpc's scenario II not."""
    with pytest.raises(ParameterError, match='scenario II needs an obstacle'):
        NmpcNode(context=ros_context, parameter_overrides=[
            Parameter('scenario', value='II'), Parameter('obstacle_radius_m', value=0.0)])
    with pytest.raises(ParameterError, match=r"'obstacle_radius_m' = 0.06 .*refused"):
        NmpcNode(context=ros_context, parameter_overrides=[
            Parameter('scenario', value='II'), Parameter('obstacle_radius_m', value=0.06)])


def test_every_clearance_setting_is_a_node_parameter_of_the_same_name(ros_context):
    # the evaluation (--clearance-param, a params file's nmpc section) names the tube by the
    # node's parameters: the two must take the same names to the same ClearanceConfig
    from needle_mpc.clearance import clearance_from_params, CLEARANCE_PARAMS

    values = {'clearance_plan_k': 1.5, 'clearance_k': 1.25, 'clearance_sigma0_m': 5e-5,
              'clearance_stop_on_growth': False, 'clearance_required_m': 1.2e-3}
    node = NmpcNode(context=ros_context, parameter_overrides=[
        Parameter('scenario', value='II')] + [Parameter(k, value=v) for k, v in values.items()])
    try:
        for name in CLEARANCE_PARAMS:
            assert node.has_parameter(name), name
        assert node.controller.config.clearance == clearance_from_params(values)
    finally:
        node.destroy_node()


def test_the_bounds_of_the_plan_are_read_only_and_out_of_range_values_refused(ros_context):
    # the rotation budget and the plan tube's relief bound the motion: no other process may
    # change them at run time, and an out-of-range value is refused at start naming it
    node = NmpcNode(context=ros_context, parameter_overrides=[Parameter('scenario', value='II')])
    try:
        assert node.controller.config.max_rotations == 7
        assert node.controller.config.clearance.plan_relief_max_m == 1.5e-4
        for name, value in (('max_rotations', 20), ('clearance_plan_relief_per_m', 0.05),
                            ('clearance_plan_relief_max_m', 0.004),
                            ('obstacle_margin_m', 0.0)):
            assert node.describe_parameter(name).read_only, name
            res = node.set_parameters([Parameter(name, value=value)])[0]
            assert not res.successful and 'read-only' in res.reason, name
        assert node.controller.config.max_rotations == 7
    finally:
        node.destroy_node()
    for name, value in (('max_rotations', -1), ('clearance_plan_relief_per_m', 1.0),
                        ('clearance_plan_relief_max_m', 0.01)):
        with pytest.raises(ParameterError, match=f"'{name}' = .* refused"):
            NmpcNode(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


def test_scenario_i_target_weight_the_nmpcs_and_the_papers(ros_context):
    # the nmpc's default puts 0.7 on the horizon's last node; the paper's solver reads the
    # paper's scenario I (path tracking, weight 0); target_weight overrides either
    cases = [([], 0.7), ([Parameter('solver', value='paper-sa')], 0.0),
             ([Parameter('solver', value='paper-sa'), Parameter('target_weight', value=0.4)],
              0.4), ([Parameter('target_weight', value=0.0)], 0.0)]
    for params, want in cases:
        node = NmpcNode(context=ros_context, parameter_overrides=params)
        try:
            assert node.controller.config.problem.target_weight == want, params
        finally:
            node.destroy_node()
