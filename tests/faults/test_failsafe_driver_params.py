"""
Tier B, issue 16 line 5: the driver's parameters do not lie.

Each run-time parameter set on the running driver is applied to the core it configures (one
test each), and the four named in the issue change the behaviour: ``max_depth_m`` stops the
insertion there, ``watchdog_enabled`` false lets tracking go stale without a halt (true again
halts), ``tracking_timeout_s`` and ``command_timeout_s`` move the halt.  The parameters fixed
at start are read-only: a set is refused with a reason and the value stays.
"""

from typing import Any, Callable

from driver_rig import CYCLE_S, DriverRig, stamp_ns
import pytest
from rclpy.parameter import Parameter

from needle_robot.robot_driver_node import RobotDriverNode

pytestmark = pytest.mark.node


def _set(node: RobotDriverNode, name: str, value: object) -> Any:
    return node.set_parameters([Parameter(name, value=value)])[0]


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


@pytest.mark.parametrize(('name', 'value', 'applied'), RUNTIME, ids=[c[0] for c in RUNTIME])
def test_each_runtime_parameter_is_applied_to_the_running_core(
        name: str, value: object, applied: Callable, ros_context: Any, executor: Any) -> None:
    node = RobotDriverNode(context=ros_context)
    executor.add_node(node)
    executor.spin_once(timeout_sec=0.05)
    old = node.get_parameter(name).value
    assert old != pytest.approx(value)
    res = _set(node, name, value)
    assert res.successful, res.reason
    assert node.get_parameter(name).value == value
    assert applied(node) == pytest.approx(value)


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
    res = node.set_parameters_atomically([Parameter('max_depth_m', value=0.05),
                                          Parameter('max_plan_flips', value=0)])
    assert not res.successful
    assert node.sim.config.max_depth_m == 0.14 and node.sim.config.max_plan_flips == 20
    node.destroy_node()


def test_max_depth_set_at_run_time_stops_the_insertion_there(ros_context: Any,
                                                             executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(1e-3))
    limit = round(r.depth() + 1e-3, 4)
    assert _set(r.driver, 'max_depth_m', limit).successful
    assert r.spin(lambda: r.last_status() == f'done: reached maximum depth {limit * 1e3:.1f} mm')
    r.spin_for(0.3)
    assert r.depth() == pytest.approx(limit, abs=1e-9)
    # and deeper again: the stage travel follows
    assert _set(r.driver, 'max_depth_m', limit + 1e-3).successful
    assert r.spin(lambda: r.running(limit + 1e-4))


def test_watchdog_enabled_set_at_run_time_is_applied(ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracking_timeout_s=0.3)
    assert r.spin(lambda: r.running(1e-3))
    assert _set(r.driver, 'watchdog_enabled', False).successful
    r.feed_tips = False
    d = r.depth()
    r.spin_for(1.0)  # > tracking_timeout_s without a tip
    assert r.running(d)
    assert _set(r.driver, 'watchdog_enabled', True).successful
    assert r.spin(lambda: r.last_status().startswith('halted: tracking lost'))


@pytest.mark.parametrize('kind', ['tracking', 'command'])
def test_a_timeout_set_at_run_time_moves_the_halt(kind: str, ros_context: Any,
                                                  executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracking_timeout_s=0.3, command_timeout_s=0.5)
    assert r.spin(lambda: r.running(1e-3))
    timeout = 1.2
    assert _set(r.driver, f'{kind}_timeout_s', timeout).successful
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
    print(f'\n{kind}_timeout_s set to {timeout} s at run time: halt {dt:.3f} s after the last '
          'message (driver clock)')
    assert timeout <= dt <= timeout + 2 * CYCLE_S + 0.05
