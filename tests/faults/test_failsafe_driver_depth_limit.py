"""
Tier B, issue 12: the driver stops the insertion on the controller's ``mpc/depth_limit``.

The limit from the trusted controller stops the needle there and ends the run (a later limit
does not restart it); with ``require_depth_limit`` nothing moves until the first limit; a
second publisher on the topic is a fault (halts at once); NaN is refused with its reason.
"""

from typing import Any

from driver_rig import DriverRig
from faults_nodes import record_reasons
from helpers import wait_for_subscribers
import pytest
from std_msgs.msg import Float64

from needle_common.qos import STATE_QOS

pytestmark = pytest.mark.node


def _limit_pub(r: DriverRig, node: Any) -> Any:
    pub = node.create_publisher(Float64, 'mpc/depth_limit', STATE_QOS)
    assert wait_for_subscribers(r.ex, pub)
    return pub


def test_the_insertion_stops_on_the_limit_and_the_run_ends_there(ros_context: Any,
                                                                  executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    pub = _limit_pub(r, r.nmpc_node)
    pub.publish(Float64(data=float('inf')))  # a clear plan: no limit
    assert r.spin(lambda: r.running(2e-3))
    limit = r.depth() + 1.5e-3
    pub.publish(Float64(data=limit))
    assert r.spin(lambda: r.last_status().startswith('ended: stopped on the depth limit')
                  and r.joints[-1].velocity[0] == 0.0)
    assert r.depth() == pytest.approx(limit, abs=5e-5)
    pub.publish(Float64(data=float('inf')))  # lifting it does not restart a needle at rest
    r.spin_for(0.5)
    assert r.depth() == pytest.approx(limit, abs=2e-5)
    assert r.joints[-1].velocity[0] == 0.0
    assert r.last_status().startswith('ended: stopped on the depth limit')


def test_require_depth_limit_holds_until_the_first_limit(ros_context: Any,
                                                         executor: Any) -> None:
    r = DriverRig(ros_context, executor, require_depth_limit=True)
    pub = _limit_pub(r, r.nmpc_node)
    r.spin_for(0.5)
    assert r.depth() == 0.0 and 'no mpc/depth_limit yet' in r.last_status()
    pub.publish(Float64(data=float('inf')))
    assert r.spin(lambda: r.running(1e-3))


def test_a_nan_limit_is_refused_and_a_second_publisher_halts(ros_context: Any,
                                                             executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    reasons = record_reasons(r.driver)
    pub = _limit_pub(r, r.nmpc_node)
    pub.publish(Float64(data=float('inf')))
    assert r.spin(lambda: r.running(1e-3))
    pub.publish(Float64(data=float('nan')))
    assert r.spin(lambda: any(t == 'mpc/depth_limit' and 'inf, got nan' in why
                              for t, why in reasons))
    assert r.running()  # refused, not applied: the insertion goes on
    intruder = r._node('intruder')
    _limit_pub(r, intruder)
    assert r.spin(lambda: r.driver.latched.startswith('mpc/depth_limit untrusted: '))
    assert r.spin(lambda: r.joints[-1].velocity[0] == 0.0)
