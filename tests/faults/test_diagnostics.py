"""
Tier B, issue 15: every node publishes /diagnostics at 1 Hz with the listed keys.

Each node of the graph in-process (``faults_nodes.make_node``) with a probe on /diagnostics:
its status is named after the node and carries ``state``, the rejected-input counters (total,
per topic, per kind of reason), the age and timeout of every input, and the node's own keys
(tracker confidence and loss count, nmpc decision times, driver limits and halt reason).  A
watchdog halt of the driver shows in its diagnostics with the reason robot/status gives.
"""

import math
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from driver_rig import DriverRig
from faults_nodes import make_node, NODE_KINDS
from geometry_msgs.msg import PointStamped
from helpers import spin_until, wait_for_subscribers
import pytest
import rclpy

from needle_common.diagnostics import (
    DIAGNOSTICS_QOS,
    ERROR,
    Health,
    OK,
    status_values,
    summary,
    WARN,
)
from needle_common.qos import SENSOR_QOS

pytestmark = pytest.mark.node

INPUTS = {
    'predictor': ['tracking/tip', 'tracking/cutting_path', 'robot/joint_states', 'mpc/command'],
    'us_ingest': ['us/image_raw'],
    'tracker': ['us/image', 'robot/joint_states'],
    'nmpc': ['tracking/tip', 'tracking/cutting_path', 'robot/joint_states'],
    'robot_driver': ['tracking/tip', 'mpc/command', 'model/prediction', 'robot/stop'],
    'plant': ['robot/joint_states'],
    'us_sim': ['sim/needle_shape', 'robot/joint_states'],
}
OWN = {
    'predictor': ['planned flips'],
    'us_ingest': ['frames published'],
    'tracker': ['confidence', 'track losses', 'frames', 'tips'],
    'nmpc': ['decisions', 'decision time last [s]', 'decision time p50 [s]',
             'decision time p95 [s]', 'decision time max [s]'],
    'robot_driver': ['lifecycle', 'halt reason', 'insertion [m]', 'limit max_depth_m',
                     'limit max_speed_mps', 'limit max_accel_mps2',
                     'limit max_rotation_rate_rad_s', 'plans refused'],
    'plant': ['joint samples queued'],
    'us_sim': ['frames published'],
}


def _values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


class DiagProbe:
    """Collects the /diagnostics statuses of one node name."""

    def __init__(self, ctx: Any, ex: Any, name: str) -> None:
        self.node = rclpy.create_node('diag_probe', context=ctx)
        ex.add_node(self.node)
        self.name = name
        self.got: list[DiagnosticStatus] = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on, DIAGNOSTICS_QOS)

    def _on(self, msg: DiagnosticArray) -> None:
        self.got += [s for s in msg.status if s.name == self.name]

    def last(self) -> dict[str, str]:
        return _values(self.got[-1])


@pytest.mark.parametrize('kind', NODE_KINDS)
def test_every_node_publishes_its_diagnostics_with_the_listed_keys(
        kind: str, ros_context: Any, executor: Any) -> None:
    node = make_node(kind, ros_context)
    executor.add_node(node)
    probe = DiagProbe(ros_context, executor, f'/{kind}')
    assert spin_until(executor, lambda: len(probe.got) >= 2, timeout=10.0)
    keys = [kv.key for kv in probe.got[-1].values]
    assert keys[:2] == ['state', 'rejected']
    assert probe.got[-1].message.startswith(probe.last()['state'])
    assert probe.got[-1].hardware_id == 'needle_steering'
    for topic in INPUTS[kind]:
        assert f'age {topic} [s]' in keys and f'timeout {topic} [s]' in keys, (topic, keys)
        assert probe.last()[f'age {topic} [s]'] == 'never'
    for key in OWN[kind]:
        assert key in keys, (key, keys)
    assert probe.last()['rejected'] == '0'


def test_rejections_are_counted_by_reason_and_input_ages_against_their_timeouts(
        ros_context: Any, executor: Any) -> None:
    node = make_node('robot_driver', ros_context)
    executor.add_node(node)
    probe = DiagProbe(ros_context, executor, '/robot_driver')
    pub = probe.node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    assert wait_for_subscribers(executor, pub)
    bad = PointStamped()
    bad.point.x = math.nan
    for _ in range(3):
        pub.publish(bad)
    assert spin_until(executor, lambda: node.rejected == 3)
    n = len(probe.got)
    assert spin_until(executor, lambda: len(probe.got) > n + 1, timeout=10.0)
    v = probe.last()
    assert v['rejected'] == '3'
    assert v['rejected tracking/tip'] == '3'
    assert v['rejected tracking/tip: point contains NaN/inf'] == '3'
    # the tips arrived (and were refused): aged on the driver clock against tracking_timeout_s;
    # no tip follows, so the input turns stale and the status says so
    assert v['timeout tracking/tip [s]'] == '0.5'
    assert float(v['age tracking/tip [s]']) >= 0.0
    assert spin_until(executor, lambda: 'stale: tracking/tip' in probe.got[-1].message,
                      timeout=10.0)
    assert float(probe.last()['age tracking/tip [s]']) > 0.5
    assert probe.got[-1].level[0] >= WARN


def test_a_driver_halt_shows_in_its_diagnostics_with_its_reason(ros_context: Any,
                                                                 executor: Any) -> None:
    r = DriverRig(ros_context, executor, tracking_timeout_s=0.3)
    probe = DiagProbe(ros_context, executor, '/robot_driver')
    assert r.spin(lambda: r.running(1e-3))
    assert r.spin(lambda: bool(probe.got) and probe.last()['halt reason'] == ''
                  and probe.got[-1].level[0] == OK)
    assert probe.last()['lifecycle'] == 'active'
    assert float(probe.last()['limit max_depth_m']) == pytest.approx(0.14)
    r.feed_tips = False  # the tracker goes silent: the watchdog halts and latches
    assert r.spin(lambda: bool(r.driver.latched))
    reason = r.driver.latched
    assert 'tracking' in reason
    assert r.spin(lambda: probe.last()['halt reason'] == reason, timeout=10.0)
    status = probe.got[-1]
    assert status.level[0] == ERROR
    assert reason in probe.last()['state'] and reason in r.last_status()


def test_status_values_core() -> None:
    class Rejector:
        total = 3
        counts = {'a': 3}
        by_reason = {'a: bad #': 2, 'a: worse': 1}

    level, message, pairs = status_values(
        Health('running', OK, {'x': 1.5, 'flag': True, 'none': None}), Rejector(),
        {'a': 2.0, 'b': None, 'c': 0.1}, {'a': 1.0, 'b': 1.0})
    d = dict(pairs)
    assert [k for k, _ in pairs][:2] == ['state', 'rejected']
    assert d['rejected a: bad #'] == '2' and d['rejected a'] == '3'
    assert d['age a [s]'] == '2.000' and d['age b [s]'] == 'never'
    assert d['timeout c [s]'] == '0'
    assert d['x'] == '1.5' and d['flag'] == 'true' and d['none'] == 'none'
    # only a received input older than a non-zero timeout is stale
    assert level == WARN and message == 'running; stale: a 2.00 s old (timeout 1 s)'
    assert summary([0.3, 0.1, 0.2, 0.4]) == {'p50': 0.2, 'p95': 0.4, 'max': 0.4}
    assert summary([]) == {'p50': None, 'p95': None, 'max': None}
