"""
Tier B, issue 16 line 6 (the driver's part): clock faults halt, robot/status does not flood.

Issue 25: a clock fault another (sim-time) node's ClockMonitor sees is reported on
clock/fault, and the driver halts and holds on the report.

Under ``use_sim_time`` a /clock that jumps back 10 s halts the driver in the next cycle, said
in words; a second /clock source beside the driver's own (``clock_rate_factor`` > 0) halts it
within the publisher-count period; while halted, robot/status is published on change plus a
1 Hz heartbeat, not every control step.
"""

import re
from typing import Any

from driver_rig import CYCLE_S, DriverRig, stamp_ns
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from needle_common.parameters import ParameterError
from needle_robot.robot_driver_node import RobotDriverNode
from needle_sim.stages import SimStages

pytestmark = pytest.mark.node

CLOCK_CHECK_S = 0.2  # robot_driver_node.CLOCK_CHECK_S: the /clock publisher count period


def test_clock_jumping_back_halts_the_driver(ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, sim_clock=True)
    assert r.spin(lambda: r.running(1e-3))
    n = len(r.joints)
    r.clock_ns -= 10 * 10 ** 9  # the next tick jumps 10 s back
    assert r.spin(lambda: r.last_status().startswith('halted: clock: /clock jumped back'))
    back_s = float(re.search(r'jumped back ([0-9.]+) s', r.last_status()).group(1))
    assert 9.9 <= back_s <= 10.0
    assert r.spin(lambda: len(r.joints) > n + 20)
    after = r.joints[n:]
    back = next(i for i in range(1, len(after)) if stamp_ns(after[i]) < stamp_ns(after[i - 1]))
    jump_s = (stamp_ns(after[back - 1]) - stamp_ns(after[back])) * 1e-9
    print(f'\n/clock back {jump_s:.3f} s between two samples: the first sample on the new '
          'clock and every later one hold the insertion')
    assert jump_s > 9.0
    assert all(m.velocity[0] == 0.0 for m in after[back:])
    held = r.depth()
    r.spin_for(0.5)
    assert r.depth() == held


def test_a_second_clock_source_halts_the_driver(ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, clock_rate_factor=1.0)
    assert r.spin(lambda: r.running(1e-3))
    other = r._node('second_clock')
    pub = other.create_publisher(Clock, '/clock', 10)
    t_created = r.now_ns()
    del pub  # kept by its node; its presence in the graph is the fault
    assert r.spin(lambda: r.last_status().startswith('halted: clock: 2 publishers on /clock'))
    assert 'second_clock' in r.last_status()
    assert r.spin(lambda: r.first_zero_after(t_created) is not None)
    dt = (stamp_ns(r.first_zero_after(t_created)) - t_created) * 1e-9
    print(f'\nsecond /clock publisher created -> zero insertion velocity {dt:.3f} s '
          f'(graph count every {CLOCK_CHECK_S} s, driver clock)')
    # the count runs every CLOCK_CHECK_S (steady clock), + discovery, + 2 control periods
    assert dt <= CLOCK_CHECK_S + 0.3 + 2 * CYCLE_S
    # still two sources: a release is refused
    r.stop(False)
    assert r.spin(lambda: 'resume refused: 2 publishers on /clock' in r.last_status())


@pytest.mark.parametrize('auto_resume', [False, True], ids=['latched', 'auto-resume'])
def test_status_while_halted_is_published_on_change_plus_1_hz(
        auto_resume: bool, ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracking_timeout_s=0.3,
                  watchdog_auto_resume=auto_resume)
    assert r.spin(lambda: r.running(1e-3))
    r.feed_tips = False
    assert r.spin(lambda: r.last_status().startswith('halted: tracking lost'))
    k0 = len(r.status)
    t0 = r.now_ns()
    seconds = 3.0
    r.spin_for(seconds)
    window = r.status[k0:]
    changes = sum(1 for a, b in zip(r.status[k0 - 1:], window) if a[1] != b[1])
    print(f'\nhalted {seconds:g} s: {len(window)} status messages, {changes} changes '
          f'({(r.now_ns() - t0) * 1e-9:.2f} s of driver clock)')
    # nothing changes while it holds: one text (no ages in it), the 1 Hz heartbeat only
    assert changes == 0, {s for _, s in window}
    assert len(window) <= changes + seconds * 1.0 + 1


def test_a_clock_fault_another_node_reports_halts_and_holds_the_driver(ros_context: Any,
                                                                       executor: Any) -> None:
    # issue 25: the driver (clock owner, not on sim time) cannot see a fault of the others'
    # clock; a sim-time node's ClockMonitor reports it on clock/fault
    from rclpy.clock import ClockType
    from rclpy.parameter import Parameter
    from rclpy.time import Time
    from std_msgs.msg import String

    from needle_common.guards import CLOCK_FAULT_TOPIC, ClockMonitor

    r = DriverRig(ros_context, executor, clock_rate_factor=1.0)
    assert r.spin(lambda: r.running(1e-3))
    # a sim-time node with a ClockMonitor (as every node has): its clock jumps back
    plant = r._node('plant')
    plant.set_parameters([Parameter('use_sim_time', value=True)])
    monitor = ClockMonitor(plant)
    seen: list[str] = []
    watcher = r._node('fault_watcher')
    watcher.create_subscription(String, CLOCK_FAULT_TOPIC, lambda m: seen.append(m.data), 10)
    assert r.spin(lambda: r.driver.count_subscribers(CLOCK_FAULT_TOPIC) >= 1
                  and r.driver.count_publishers(CLOCK_FAULT_TOPIC) >= 1)
    clock = plant.get_clock()
    assert clock.clock_type == ClockType.ROS_TIME and clock.ros_time_is_active
    clock.set_ros_time_override(Time(seconds=500))
    clock.set_ros_time_override(Time(seconds=170))  # 330 s back
    assert monitor.jumps == 1
    assert r.spin(lambda: r.last_status().startswith('halted: clock: /clock jumped back 330.000'))
    assert 'reported by /plant (gid ' in r.last_status()
    assert r.spin(lambda: bool(seen)) and seen[0].startswith('/clock jumped back 330.000 s')
    held = r.depth()
    r.spin_for(0.5)
    assert r.depth() == held and 'holding until robot/stop false' in r.last_status()


class WallOnly(SimStages):
    sim_clock = None  # as a hardware backend: no simulated clock


def test_a_backend_without_a_simulated_clock_refuses_a_rate(ros_context: Any) -> None:
    # /clock is the simulator's (SimStages.sim_clock): a hardware backend runs on wall time
    over = [Parameter('actuators', value=f'{__name__}:WallOnly'),
            Parameter('clock_rate_factor', value=2.0)]
    with pytest.raises(ParameterError, match=r"clock_rate_factor 2.0 refused: the actuators "
                       r"'.*:WallOnly' have no simulated clock"):
        RobotDriverNode(context=ros_context, parameter_overrides=over)
