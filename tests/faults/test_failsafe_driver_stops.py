"""
Tier B, issue 16 line 3: stops cannot be lost.

``robot/stop`` true then false within one control step holds the insertion (zero-velocity
samples) for at least ``stop_min_hold_s`` and both are logged with the publisher; 100 such
pairs in a burst all arrive (reliable, keep-all) and hold; a release by another publisher than
the one that stopped is logged as such and waits for the minimum hold.
"""

import os
import re
from typing import Any

from driver_rig import CYCLE_S, DriverRig, stamp_ns
from helpers import spin_until, wait_for_subscribers
import pytest
from std_msgs.msg import Bool

from needle_common.qos import STATE_QOS

pytestmark = pytest.mark.node

HOLD_S = 0.5


def _zero_span_s(r: DriverRig, t_ns: int) -> tuple[float, int]:
    """
    Measure the run of zero-velocity samples from the first one at/after ``t_ns``.

    Returns its span (s) and the delay (ns) of its first sample; (0, -1) when there is none.
    """
    after = r.samples_after(t_ns)
    k0 = next((i for i, m in enumerate(after) if m.velocity[0] == 0.0), None)
    if k0 is None:
        return 0.0, -1
    k1 = next((i for i in range(k0, len(after)) if after[i].velocity[0] != 0.0), len(after))
    return (stamp_ns(after[k1 - 1]) - stamp_ns(after[k0])) * 1e-9, stamp_ns(after[k0]) - t_ns


def test_stop_true_then_false_within_one_control_step_holds_for_the_minimum_hold(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor, stop_min_hold_s=HOLD_S)
    assert r.spin(lambda: r.running(1e-3))
    t0 = r.now_ns()
    r.stop(True)
    r.stop(False)  # no spin in between: both arrive before the next control step
    r.spin_for(HOLD_S + 0.3)
    held = r.depth()
    assert r.spin(lambda: r.running(held))
    span, delay_ns = _zero_span_s(r, t0)
    print(f'\nstop+release in one step: zero insertion velocity for {span:.3f} s '
          f'(stop_min_hold_s {HOLD_S}), first zero sample {delay_ns * 1e-9:.3f} s after it')
    assert span >= HOLD_S - CYCLE_S  # sample stamps are one period apart
    assert 0 <= delay_ns * 1e-9 <= 2 * CYCLE_S + 0.05  # the next cycle (+ a late timer)
    lines = list(r.driver.log_lines)
    op = r.label('/robot/stop', 'operator')
    assert f'operator stop by {op}: insertion held (at least 0.5 s)' in lines
    assert any(s.startswith(f'release by {op} requested: takes effect after the minimum '
                            'hold') for s in lines)
    assert f'operator stop released by {op}' in lines


def test_a_burst_of_100_stop_release_pairs_is_not_lost(ros_context: Any,
                                                       executor: Any) -> None:
    r = DriverRig(ros_context, executor, stop_min_hold_s=HOLD_S)
    assert r.spin(lambda: r.running(1e-3))
    t0 = r.now_ns()
    for _ in range(100):
        r.stop(True)
        r.stop(False)
    r.spin_for(HOLD_S + 0.3)
    held = r.depth()
    assert r.spin(lambda: r.running(held))
    span, _ = _zero_span_s(r, t0)
    print(f'\n100 pairs: zero insertion velocity for {span:.3f} s')
    assert span >= HOLD_S - CYCLE_S
    assert [s for _, s, _ in r.driver.stop_log] == [True, False] * 100  # all 200 received


def _stop_then_leave(r: DriverRig, executor: Any) -> tuple[int, Any]:
    """The operator stops and leaves; ``someone_else`` (a new publisher) is matched."""
    t_stop = r.now_ns()
    r.stop(True)
    assert r.spin(lambda: r.first_zero_after(t_stop) is not None)
    r.operator.destroy_publisher(r.stop_pub)
    sub = next(s for s in r.driver.subscriptions if s.topic_name == '/robot/stop')
    assert spin_until(executor, lambda: sub.get_publisher_count() == 0)
    other = r._node('someone_else')
    pub = other.create_publisher(Bool, 'robot/stop', STATE_QOS)
    assert wait_for_subscribers(executor, pub)
    return t_stop, pub


def test_a_release_by_another_publisher_is_refused_and_named(ros_context: Any,
                                                            executor: Any) -> None:
    r = DriverRig(ros_context, executor, stop_min_hold_s=HOLD_S)
    assert r.spin(lambda: r.running(1e-3))
    _, pub = _stop_then_leave(r, executor)
    held = r.depth()
    pub.publish(Bool(data=False))
    assert r.spin(lambda: any(line.startswith('release refused') for line in r.driver.log_lines))
    r.spin_for(2 * HOLD_S + 0.5)
    assert r.depth() == held and r.last_status() == 'halted: stop requested'
    line = next(x for x in r.driver.log_lines if x.startswith('release refused'))
    print(f'\n{line}')
    # each publisher named on its own, with its GID and pid: the release came within
    # STOP_DEPARTED_S of the operator leaving (both candidates), or later (someone_else alone,
    # not the issuer)
    who = r'/{} \(gid [0-9a-f]{{32}}, pid \d+\)'
    assert (re.search(r'from an unattributed publisher \(candidates: ' + who.format('operator')
                      + '; ' + who.format('someone_else') + r'\)', line)
            or re.search(r'from ' + who.format('someone_else') + r': not the issuer of the stop '
                         r'\(' + who.format('operator') + r'\)', line)), line
    assert 'one of' not in line


def test_an_operator_identity_may_release_another_publishers_stop(ros_context: Any,
                                                                  executor: Any) -> None:
    # in-process every node is this pid: someone_else is then an operator identity
    r = DriverRig(ros_context, executor, stop_min_hold_s=HOLD_S, operator_pids=str(os.getpid()))
    assert r.spin(lambda: r.running(1e-3))
    t_stop, pub = _stop_then_leave(r, executor)
    pub.publish(Bool(data=False))
    held = r.depth()
    assert r.spin(lambda: r.running(held))
    span, _ = _zero_span_s(r, t_stop)
    print(f'\nstop by /operator, release by the operator identity /someone_else: held '
          f'{span:.3f} s')
    assert span >= HOLD_S - CYCLE_S
    # named alone, or (the operator left within STOP_DEPARTED_S) as the operator process
    pid = os.getpid() & 0xFFFF
    assert r.driver.stop_log[1][2].startswith(('/someone_else (gid ',
                                               f'the operator identity pid {pid} ('))
    assert any(x.startswith(('operator stop released by /someone_else (gid ',
                             f'operator stop released by the operator identity pid {pid}'))
               for x in r.driver.log_lines)
