"""
Tier B, issue 16 line 4: one trusted publisher per input, and plausible tips.

A spoofer on ``tracking/tip`` while the tracker is alive halts the driver at once (its matched
event, not the watchdog); a spoofer after the tracker is gone is a changed publisher: refused,
the driver held even with ``watchdog_auto_resume`` true, until an explicit release; a second
publisher on ``mpc/command`` halts it likewise; tips implausible against the depth or the
prediction are refused and counted, and a run of them halts.
"""

import re
from typing import Any

from driver_rig import CYCLE_S, DriverRig, stamp_ns
from faults_nodes import record_reasons
from geometry_msgs.msg import PointStamped, PoseArray
from helpers import wait_for_subscribers
import pytest
from std_msgs.msg import Float64MultiArray

from needle_common.conversions import ns_to_stamp, path_to_pose_array
from needle_common.qos import LATCHED_QOS, SENSOR_QOS, STATE_QOS

pytestmark = pytest.mark.node

TRACKING_TIMEOUT_S = 2.0  # long: a halt within it is not the watchdog's


def test_a_spoofer_while_the_tracker_is_alive_halts_at_once(ros_context: Any,
                                                            executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracking_timeout_s=TRACKING_TIMEOUT_S)
    assert r.spin(lambda: r.running(1e-3))
    reasons = record_reasons(r.driver)
    t_created = r.now_ns()
    spoofer = r._node('spoofer')
    pub = spoofer.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    assert r.spin(lambda: r.last_status().startswith('halted: tracking/tip untrusted: 2 '
                                                     'publishers matched'))
    assert r.spin(lambda: r.first_zero_after(t_created) is not None)
    t_fault = r.driver.fault_log[0][0]
    zero = stamp_ns(r.first_zero_after(t_created))
    print(f'\nspoofer publisher created -> matched event {(t_fault - t_created) * 1e-9:.3f} s '
          f'-> zero insertion velocity {(zero - t_fault) * 1e-9:.3f} s (driver clock)')
    # halted by the matched event: the next cycle's sample (2 periods + 0.05 s slack), long
    # before the watchdog could (tracking_timeout_s 2 s, tips kept coming)
    assert 0 <= zero - t_fault <= (2 * CYCLE_S + 0.05) * 1e9
    assert (zero - t_created) * 1e-9 < TRACKING_TIMEOUT_S / 2
    assert 'spoofer' in r.driver.latched and 'tracker' in r.driver.latched
    held = r.depth()
    for _ in range(20):
        pub.publish(r.tip_msg())
    r.spin_for(0.5)
    assert r.depth() == held
    assert any(t == 'tracking/tip' and 'refused' in why for t, why in reasons)
    # the spoofer leaves: the tracker is trusted again, the halt stays until released
    spoofer.destroy_publisher(pub)
    assert r.spin(lambda: r.driver.guard.trusted('tracking/tip'))
    r.spin_for(0.5)
    assert r.depth() == held
    r.stop(False)
    assert r.spin(lambda: r.running(held))


def test_a_spoofer_after_the_tracker_is_gone_is_refused_until_released_even_with_auto_resume(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, watchdog_auto_resume=True, tracking_timeout_s=0.3)
    assert r.spin(lambda: r.running(1e-3))
    r.stop_tracker()
    assert r.spin(lambda: r.last_status().startswith('halted: tracking lost'))
    reasons = record_reasons(r.driver)
    r.start_tracker('spoofer')  # a restarted tracker would look the same: a new publisher
    r.tip_y = 2.5e-3
    # (the latch is the watchdog's or the identity fault's, whichever came first; the status
    # names the changed publisher either way)
    # (each publisher named with its GID and pid, issue 25)
    changed = re.compile(r'publisher changed from /tracker \(gid [0-9a-f]+, pid \d+\) to '
                         r'/spoofer \(gid [0-9a-f]+, pid \d+\)')
    assert r.spin(lambda: 'tracking/tip untrusted' in r.last_status()
                  and changed.search(r.last_status()) is not None)
    held = r.depth()
    r.spin_for(1.5)  # fresh tips from the spoofer all along, auto-resume on
    assert r.depth() == held
    assert sum(t == 'tracking/tip' for t, _ in reasons) >= 100
    assert any('refused: publisher changed' in why and changed.search(why) for _, why in reasons)
    assert 'holding until robot/stop false' in r.last_status()
    # the explicit release accepts it; its tips must be fresh (and plausible) for a
    # minimum hold before the insertion resumes
    r.stop(False)
    assert r.spin(lambda: r.running(held))
    assert any(s.startswith(f'explicit release by {r.label("/robot/stop", "operator")}: the '
                            'new publisher of '
                            'tracking/tip is trusted') for s in r.driver.log_lines)


def test_a_second_controller_halts_the_driver(ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(1e-3))
    other = r._node('other_controller')
    pub = other.create_publisher(Float64MultiArray, 'mpc/command', STATE_QOS)
    assert wait_for_subscribers(executor, pub)
    assert r.spin(lambda: r.last_status().startswith('halted: mpc/command untrusted: 2 '
                                                     'publishers matched'))


def _prediction(r: DriverRig, y: float = 0.0) -> PoseArray:
    d = r.depth()  # anchored at a tracked tip just behind the needle (as the predictor)
    return path_to_pose_array([max(d - 2e-3, 1e-4), d + 20e-3], [y, y], 'tissue',
                              ns_to_stamp(r.now_ns()))


def test_implausible_tips_are_refused_counted_and_a_run_of_them_halts(ros_context: Any,
                                                                       executor: Any) -> None:
    r = DriverRig(ros_context, executor, tip_implausible_halt=5)
    predictor = r._node('predictor')
    pred = predictor.create_publisher(PoseArray, 'model/prediction', LATCHED_QOS)
    assert wait_for_subscribers(executor, pred)
    assert r.spin(lambda: (pred.publish(_prediction(r)), r.running(1e-3))[1])
    reasons = record_reasons(r.driver)

    def refused() -> int:
        return sum(t == 'tracking/tip' and 'implausible' in why for t, why in reasons)
    # a tip 3 mm ahead of the needle (depth gate), then tips 2.5 mm off the prediction
    # (innovation bound tip_innovation_m 2 mm): refused and counted; the 5th in a row halts
    r.feed_tips = False
    t0 = r.now_ns()
    r.tip_pub.publish(r.tip_msg(x=r.depth() + 3e-3))
    assert r.spin(lambda: refused() == 1)
    for k in range(2, 5):
        pred.publish(_prediction(r))
        r.tip_pub.publish(r.tip_msg(y=2.5e-3))
        assert r.spin(lambda n=k: refused() == n)
    assert r.last_status() == 'running'
    lines = list(r.driver.log_lines)
    assert any(s.startswith('implausible tip refused: tip x ') and 'outside' in s
               for s in lines)
    assert any('from the prediction' in s and '(bound 2.000 mm)' in s for s in lines)
    pred.publish(_prediction(r))
    r.tip_pub.publish(r.tip_msg(y=2.5e-3))
    assert r.spin(lambda: r.last_status().startswith('halted: 5 implausible tips in a row'))
    assert r.spin(lambda: r.first_zero_after(t0) is not None)
    print(f'\nfirst implausible tip -> zero velocity '
          f'{(stamp_ns(r.first_zero_after(t0)) - t0) * 1e-9:.3f} s (5 tips in a row)')
    assert r.driver.driver.gate.refused == 5 and r.driver.rejected >= 5
