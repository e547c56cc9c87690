"""
Tier B, issue 16 line 5 and issue 25 F1: the driver's safety settings, and nobody switches them.

Every setting that bounds motion or decides when to halt is refused by ``SetParameters`` while
the driver is configured or active, and before its first configure (a one-line reason naming
it; the value stays); it changes only through the lifecycle: deactivate, cleanup, set,
configure (applied to the core there, and logged).  The parameters fixed at start stay
read-only.  Through the lifecycle, ``max_depth_m`` stops the insertion at the new depth and a
new ``tracking_timeout_s`` / ``command_timeout_s`` moves the halt.
"""

from typing import Any, Callable

from driver_rig import CYCLE_S, DriverRig, stamp_ns
from helpers import activate_driver
import pytest
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from needle_robot.robot_driver_node import RobotDriverNode

pytestmark = pytest.mark.node

OK = TransitionCallbackReturn.SUCCESS


def _set(node: RobotDriverNode, name: str, value: object) -> Any:
    return node.set_parameters([Parameter(name, value=value)])[0]


def _through_lifecycle(node: RobotDriverNode, params: dict[str, object],
                       activate: bool = True) -> None:
    """Deactivate (if active), clean up, set ``params``, configure (and activate)."""
    if node.lifecycle_state == 'active':
        assert node.trigger_deactivate() == OK
    assert node.trigger_cleanup() == OK
    for name, value in params.items():
        res = _set(node, name, value)
        assert res.successful, res.reason
    assert node.trigger_configure() == OK
    if activate:
        res = node.trigger_activate()
        assert res == OK, node.lifecycle_note


# (parameter, new value, where the running core holds it)
RUNTIME: list[tuple[str, object, Callable[[RobotDriverNode], object]]] = [
    ('insertion_speed_mps', 0.003, lambda n: n.sim.config.insertion_speed_mps),
    ('max_depth_m', 0.09, lambda n: n.sim.config.max_depth_m),
    ('max_speed_mps', 0.004, lambda n: n.sim.config.max_speed_mps),
    ('max_accel_mps2', 0.02, lambda n: n.sim.config.max_accel_mps2),
    ('flip_same_tol_m', 2e-4, lambda n: n.sim.config.flip_same_tol_m),
    ('flip_time_s', 0.3, lambda n: n.sim.plan_limits().lead_m / n.sim.speed_mps),
    ('max_plan_flips', 7, lambda n: n.sim.plan_limits().max_flips),
    ('tracking_timeout_s', 1.5, lambda n: n.sim._watchdog._tracking_timeout_s),
    ('command_timeout_s', 4.0, lambda n: n.sim._watchdog._command_timeout_s),
    ('watchdog_enabled', False, lambda n: n.sim.watchdog_enabled),
    ('watchdog_auto_resume', True, lambda n: n.driver.policy.config.auto_resume),
    ('watchdog_hold_timeout_s', 7.0, lambda n: n.driver.policy.config.hold_timeout_s),
    ('stop_min_hold_s', 0.25, lambda n: n.driver.policy.config.stop_min_hold_s),
    ('first_tip_depth_m', 3e-3, lambda n: n.driver.policy.config.first_tip_depth_m),
    ('watchdog_refusal_memory_s', 9.0, lambda n: n.driver.policy.config.refusal_memory_s),
    ('tip_x_tol_m', 1e-3, lambda n: n.driver.gate.config.x_tol_m),
    ('tip_latency_s', 0.5, lambda n: n.driver.gate.config.latency_s),
    ('tip_innovation_m', 3e-3, lambda n: n.driver.gate.config.innovation_m),
    ('tip_implausible_halt', 9, lambda n: n.driver.gate.config.halt_after),
    ('prediction_timeout_s', 3.0, lambda n: n._prediction_timeout_s),
]


@pytest.mark.parametrize('state', ['unconfigured', 'inactive', 'active'])
def test_every_safety_setting_is_refused_while_not_cleaned_up(state: str,
                                                              ros_context: Any) -> None:
    node = RobotDriverNode(context=ros_context, parameter_overrides=[
        Parameter('activation_requires_inputs', value=False)])
    try:
        if state != 'unconfigured':
            assert node.trigger_configure() == OK
        if state == 'active':
            assert node.trigger_activate() == OK
        before = {name: node.get_parameter(name).value for name, _, _ in RUNTIME}
        for name, value, applied in RUNTIME:
            old = applied(node)
            res = _set(node, name, value)
            assert not res.successful, name
            assert res.reason.startswith(f'{name}: safety settings are read-only while the '
                                         f'driver is {state}'), res.reason
            assert 'lifecycle (deactivate, cleanup, set, configure)' in res.reason
            assert '\n' not in res.reason
            assert node.get_parameter(name).value == before[name]
            assert applied(node) == old
        # use_sim_time would switch the driver's clock: refused the same way
        assert not _set(node, 'use_sim_time', True).successful
    finally:
        node.destroy_node()


def test_each_safety_setting_changes_through_the_lifecycle_and_is_logged(
        ros_context: Any) -> None:
    node = RobotDriverNode(context=ros_context, parameter_overrides=[
        Parameter('activation_requires_inputs', value=False)])
    try:
        activate_driver(node)
        _through_lifecycle(node, {name: value for name, value, _ in RUNTIME})
        for name, value, applied in RUNTIME:
            assert node.get_parameter(name).value == value, name
            assert applied(node) == pytest.approx(value), name
        # and read-only again once configured
        assert not _set(node, 'max_depth_m', 0.05).successful
    finally:
        node.destroy_node()


@pytest.mark.parametrize(('name', 'value'), [
    ('probe_offset_m', 2e-3), ('max_rotation_rate_rad_s', 10.0), ('publish_rate_hz', 50.0),
    ('clock_rate_factor', 2.0), ('hold_until_subscribers', 3)])
def test_start_only_parameters_are_read_only(name: str, value: object,
                                             ros_context: Any) -> None:
    node = RobotDriverNode(context=ros_context)
    old = node.get_parameter(name).value
    res = _set(node, name, value)
    assert not res.successful and 'read-only' in res.reason, res.reason
    assert node.get_parameter(name).value == old
    node.destroy_node()


def test_a_set_that_breaks_the_config_is_refused_and_nothing_changes(ros_context: Any) -> None:
    node = RobotDriverNode(context=ros_context)
    assert node.trigger_configure() == OK and node.trigger_cleanup() == OK
    res = node.set_parameters_atomically([Parameter('max_depth_m', value=0.05),
                                          Parameter('max_plan_flips', value=0)])
    assert not res.successful
    assert node.sim.config.max_depth_m == 0.14 and node.sim.config.max_plan_flips == 20
    node.destroy_node()


def test_max_depth_changed_through_the_lifecycle_stops_the_insertion_there(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(1e-3))
    limit = round(r.depth() + 1e-3, 4)
    _through_lifecycle(r.driver, {'max_depth_m': limit})
    assert r.spin(lambda: r.last_status() == f'done: reached maximum depth {limit * 1e3:.1f} mm')
    r.spin_for(0.3)
    assert r.depth() == pytest.approx(limit, abs=1e-9)


@pytest.mark.parametrize('kind', ['tracking', 'command'])
def test_a_timeout_changed_through_the_lifecycle_moves_the_halt(kind: str, ros_context: Any,
                                                                executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracking_timeout_s=0.3, command_timeout_s=0.5)
    assert r.spin(lambda: r.running(1e-3))
    timeout = 1.2
    _through_lifecycle(r.driver, {f'{kind}_timeout_s': timeout})
    held = r.depth()
    assert r.spin(lambda: r.running(held))
    if kind == 'tracking':
        r.feed_tips = False
    else:
        r.feed_plans = False
    r.spin(lambda: False, timeout=0.05)
    reason = 'tracking lost' if kind == 'tracking' else 'controller silent'
    assert r.spin(lambda: r.last_status().startswith(f'halted: {reason}'))
    # from the last message as the watchdog dates it (the start of the step of the cycle that
    # took it, driver clock; the test's executor may hold a published message back a while)
    core = r.driver.driver
    t_last = int((core.last_tip_s if kind == 'tracking' else core.last_plan_s) * 1e9)
    assert r.spin(lambda: r.first_zero_after(t_last) is not None)
    dt = (stamp_ns(r.first_zero_after(t_last)) - t_last) * 1e-9
    print(f'\n{kind}_timeout_s set to {timeout} s through the lifecycle: halt {dt:.3f} s '
          'after the last message (driver clock)')
    assert timeout <= dt <= timeout + 2 * CYCLE_S + 0.05
