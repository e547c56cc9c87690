"""
Tier B, issue 15: robot_driver is a lifecycle node that moves no stage until activated.

Unconfigured it runs no control cycle (no joint state, status ``unconfigured: ...``); configured
(inactive) its cycle runs with the stages held at velocity 0; activated it inserts; deactivated
it halts and holds; an activation that cannot succeed (no trusted input publisher, the graph
not matched) is refused with the reason; the launcher's service path (``activate_managed``)
activates it.  Real RobotDriverNode in-process with the fail-safe rig's probes, fed throughout.
"""

from typing import Any

from driver_rig import DriverRig
from helpers import spin_until
import pytest
from rclpy.lifecycle import TransitionCallbackReturn

pytestmark = pytest.mark.node

SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE


def test_no_stage_moves_before_activation_it_moves_after_and_halts_on_deactivate(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, activate=False)
    assert r.driver.lifecycle_state == 'unconfigured'
    # 1 s of tips and plans (driver clock) while unconfigured: no cycle, no joint state
    r.spin_for(1.0)
    assert r.joints == []
    assert r.last_status() == 'unconfigured: waiting for configure and activate'
    assert r.driver.sim.sample.insertion == 0.0
    # configured: the cycle runs with the stages held
    assert r.driver.trigger_configure() == SUCCESS
    assert r.spin(lambda: len(r.joints) >= 100)
    assert all(m.position[0] == 0.0 and m.velocity[0] == 0.0 for m in r.joints)
    assert r.last_status() == 'inactive: configured, waiting for activation'
    # activated: the insertion starts
    assert r.driver.trigger_activate() == SUCCESS
    assert r.driver.lifecycle_state == 'active'
    assert r.spin(lambda: r.running(2e-3))
    # deactivated: halted at once and held
    t_off = r.now_ns()
    assert r.driver.trigger_deactivate() == SUCCESS
    depth = r.driver.sim.sample.insertion
    assert r.spin(lambda: r.last_status().startswith('inactive: deactivated at'))
    n = len(r.joints)
    # ~1 s of the 100 Hz joint states, held (counted, not timed: a loaded machine delivers
    # fewer per wall second; 66 in one second were seen under colcon test)
    assert r.spin(lambda: len(r.joints) - n >= 90)
    held = r.joints[n:]
    assert all(m.velocity[0] == 0.0 for m in held)
    assert max(m.position[0] for m in held) == min(m.position[0] for m in held)
    # the stop is applied in the transition: at most the step already under way (10 ms at
    # 2 mm/s) is travelled after it
    assert abs(held[0].position[0] - depth) <= 2e-3 * 0.01 + 1e-12
    zero = r.first_zero_after(t_off)
    assert zero is not None and abs(zero.position[0] - depth) <= 2e-3 * 0.01 + 1e-12
    assert r.last_status() == f'inactive: deactivated at {depth * 1e3:.2f} mm: halted, holding'
    # and activated again: the inputs stayed fresh (the cycle kept taking them), it resumes
    assert r.driver.trigger_activate() == SUCCESS
    assert r.spin(lambda: r.running(depth + 1e-4))


def test_an_activation_without_inputs_is_refused_with_the_reason(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracker=False, controller=False, activate=False,
                  activation_requires_inputs=True)
    assert r.driver.trigger_configure() == SUCCESS
    assert r.driver.trigger_activate() == FAILURE
    assert r.driver.lifecycle_state == 'inactive'
    want = ('activation refused: no trusted publisher of a required input (tracking/tip: no '
            'publisher has matched yet; mpc/command: no publisher has matched yet)')
    assert r.driver.lifecycle_note == want
    assert r.spin(lambda: r.last_status() == f'inactive: {want}')
    r.spin_for(0.5)
    assert r.joints and all(m.position[0] == 0.0 and m.velocity[0] == 0.0 for m in r.joints)
    # the inputs arrive: the same transition now succeeds and the insertion starts
    r.start_tracker()
    r.start_controller()
    assert r.spin(lambda: r.driver.guard.trusted('tracking/tip')
                  and r.driver.guard.trusted('mpc/command'))
    assert r.driver.trigger_activate() == SUCCESS
    assert r.spin(lambda: r.running(1e-4))


def test_an_activation_before_the_graph_has_matched_is_refused(ros_context: Any,
                                                               executor: Any) -> None:
    # the launcher's hold-until-matched is the activation condition
    r = DriverRig(ros_context, executor, activate=False, hold_until_subscribers=5)
    assert r.spin(lambda: r.driver.guard.trusted('tracking/tip')
                  and r.driver.guard.trusted('mpc/command'))
    assert r.driver.trigger_configure() == SUCCESS
    assert r.driver.trigger_activate() == FAILURE
    assert r.driver.lifecycle_note == (
        'activation refused: graph not matched: 1 of 5 robot/joint_states subscribers '
        '(hold_until_subscribers)')
    r.spin_for(0.3)
    assert all(m.position[0] == 0.0 for m in r.joints)


def test_the_launcher_configures_and_activates_it_through_its_services(
        ros_context: Any, executor: Any) -> None:
    from needle_bringup.launcher import activate_managed, Progress

    r = DriverRig(ros_context, executor, activate=False)
    assert r.spin(lambda: r.driver.guard.trusted('tracking/tip')
                  and r.driver.guard.trusted('mpc/command'))
    # (the rig's probes are fed by r.spin; activate_managed spins the same executor)
    why = activate_managed(r.operator, 'robot_driver', Progress(), 20.0, lambda: False)
    assert why == ''
    assert r.driver.lifecycle_state == 'active'
    assert r.spin(lambda: r.running(1e-4))


def test_the_launcher_names_a_refused_activation(ros_context: Any, executor: Any) -> None:
    from needle_bringup.launcher import activate_managed, Progress

    r = DriverRig(ros_context, executor, tracker=False, controller=False, activate=False,
                  activation_requires_inputs=True)
    progress = Progress()  # the launcher's progress node; here the rig's status recorder
    assert spin_until(executor, lambda: bool(r.status))

    def stopped() -> bool:
        progress.status = r.last_status()
        return False
    why = activate_managed(r.operator, 'robot_driver', progress, 3.0, stopped)
    assert why.startswith('robot_driver not activated (state inactive; inactive: activation '
                          'refused: no trusted publisher of a required input'), why
    assert r.driver.lifecycle_state == 'inactive'
    assert all(m.position[0] == 0.0 for m in r.joints)


def test_a_transition_the_state_does_not_have_is_refused_through_the_service(
        ros_context: Any, executor: Any) -> None:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    r = DriverRig(ros_context, executor, activate=False)
    client = r.operator.create_client(ChangeState, '/robot_driver/change_state')
    assert spin_until(executor, client.service_is_ready)

    def call(transition: int) -> bool:
        future = client.call_async(ChangeState.Request(transition=Transition(id=transition)))
        assert spin_until(executor, future.done)
        return bool(future.result().success)
    # activate while unconfigured: rclpy's service would raise and end the process
    assert not call(Transition.TRANSITION_ACTIVATE)
    assert r.driver.lifecycle_state == 'unconfigured'
    assert call(Transition.TRANSITION_CONFIGURE)
    assert not call(Transition.TRANSITION_CONFIGURE)  # configured twice: refused
    assert r.spin(lambda: r.driver.guard.trusted('tracking/tip')
                  and r.driver.guard.trusted('mpc/command'))
    assert call(Transition.TRANSITION_ACTIVATE)
    assert r.spin(lambda: r.running(1e-4))
