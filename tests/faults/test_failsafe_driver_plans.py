"""
Tier B, issue 16 line 2: plans are checked before they count.

A flip behind the insertion from a short-lived second publisher is never executed (refused
with a reason); a plan of 10^5 flips 1 um apart from the trusted controller is refused as a
whole with its reason, in robot/status and counted; a refused plan is no controller heartbeat
(the watchdog halts on it); the controller's re-sent plan holding the flip the robot is about
to make stays valid (nmpc re-sends its committed flips every period).
"""

import math
from typing import Any

from driver_rig import CYCLE_S, DriverRig, stamp_ns
from faults_nodes import record_reasons
from helpers import spin_until, wait_for_subscribers
import pytest
from std_msgs.msg import Float64MultiArray

from needle_common.qos import STATE_QOS

pytestmark = pytest.mark.node


def test_a_flip_behind_the_depth_from_a_short_lived_second_publisher_is_not_executed(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(3e-3))
    reasons = record_reasons(r.driver)
    n_rejected = r.driver.rejected
    intruder = r._node('intruder')
    pub = intruder.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
    assert wait_for_subscribers(executor, pub)  # matched by the driver (and the others)
    depth = r.depth()
    pub.publish(Float64MultiArray(data=[depth - 0.5e-3]))
    intruder.destroy_publisher(pub)
    assert r.spin(lambda: r.driver.rejected > n_rejected)
    r.spin_for(0.3)
    assert r.driver.sim.executed_flips == () and r.driver.sim.rotation_target == 0.0
    assert max(abs(m.position[1]) for m in r.joints) == 0.0
    # refused by its sequence number (a new writer), its matched event (a second publisher:
    # the driver halts) or the plan check (behind the insertion), whichever comes first
    said = [why for topic, why in reasons if topic == 'mpc/command']
    print(f'\nrefused: {said}; halted: {r.driver.latched}')
    assert said and all('refused' in why or 'untrusted' in why for why in said)
    # and a second publisher on mpc/command, however briefly matched, halts the driver
    assert r.driver.latched.startswith('mpc/command untrusted: ')


def test_a_plan_of_1e5_flips_1_um_apart_is_refused_with_its_reason(ros_context: Any,
                                                                    executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(1e-3))
    depth = r.depth()
    huge = [depth + 2e-3 + 1e-6 * k for k in range(100000)]
    r.cmd_pub.publish(Float64MultiArray(data=huge))
    why = '100000 flips, more than max_plan_flips = 20'
    # the rig's controller keeps sending good plans: a later status may already replace the
    # refusal's, so look for it among every status received (not only the newest)
    n = len(r.status)
    assert r.spin(lambda: any(s.endswith(f'; plan refused: {why}') for _, s in r.status[n:]))
    assert r.driver.driver.plans_refused >= 1
    assert any(line.startswith(f'plan refused: {why}') for line in r.driver.log_lines)
    # within the count, the spacing check refuses flips closer than a flip takes
    n = len(r.status)
    r.cmd_pub.publish(Float64MultiArray(data=huge[:15]))
    assert r.spin(lambda: any('less than a flip takes' in s for _, s in r.status[n:]))
    assert r.driver.sim.executed_flips == () and r.driver.sim.pending_flips == ()
    r.spin_for(0.5)
    assert max(abs(m.position[1]) for m in r.joints) == 0.0  # no rotation at all


def test_a_refused_plan_is_no_heartbeat(ros_context: Any, executor: Any) -> None:
    timeout = 0.5
    r = DriverRig(ros_context, executor, command_timeout_s=timeout)
    assert r.spin(lambda: r.running(1e-3))
    r.feed_plans = False
    reasons = record_reasons(r.driver)
    bad = Float64MultiArray(data=[0.001, 0.0005])  # not ascending

    def refused_only() -> bool:
        r.cmd_pub.publish(bad)
        return r.last_status().startswith('halted: controller silent')
    assert spin_until(executor, lambda: (r.feed(), refused_only())[1], timeout=10.0)
    assert sum(t == 'mpc/command' and 'not ascending' in why for t, why in reasons) >= 5
    t_last_good = int(r.driver.driver.last_plan_s * 1e9)  # as the watchdog dates it
    assert r.spin(lambda: r.first_zero_after(t_last_good) is not None)
    zero = r.first_zero_after(t_last_good)
    dt = (stamp_ns(zero) - t_last_good) * 1e-9
    print(f'\nlast accepted plan -> zero insertion velocity {dt:.3f} s (command_timeout_s '
          f'{timeout}, driver clock), refused plans meanwhile')
    # the halt comes from the watchdog on the last accepted plan: timeout + 2 control periods
    # (the plan is noted at the next cycle, the halt is in the sample of the cycle after)
    # + 0.05 s slack for a late timer
    assert timeout <= dt <= timeout + 2 * CYCLE_S + 0.05


def test_a_re_sent_plan_with_the_pending_flip_inside_the_lead_stays_valid(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(1e-3))
    reasons = record_reasons(r.driver)
    flip = round(r.depth() + 1.5e-3, 4)
    r.plan = [flip]  # re-sent every 0.1 s of driver clock, as nmpc re-sends committed flips
    r._plan_every_ns = 20_000_000
    assert r.spin(lambda: r.driver.sim.executed_flips == (flip,))
    assert r.spin(lambda: r.depth() > flip + 1e-3)
    assert not [why for t, why in reasons if t == 'mpc/command']  # none refused
    assert r.driver.sim.executed_flips == (flip,)  # once
    assert r.last_status() == 'running'
    assert abs(r.joints[-1].position[1] - math.pi) < 0.05
