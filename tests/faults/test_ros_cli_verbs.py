"""
The ``scripts/ros.py`` verbs against a live robot driver (``needle_tools.ros_cli``).

``pub robot/stop`` resumes a latched halt (the only way to resume under the fail-safe
defaults); ``param set`` changes a running node's value and is refused out of range (the old
value stays); ``param get/list/describe/dump``, ``node list``, ``topic info -v`` and ``bw`` name
the right nodes, endpoints and QoS.  Each verb runs as its own process while the test spins the
driver and its probes (the rig waits on matched counts, never on fixed sleeps).
"""

import os
import subprocess
import sys
from typing import Any

from driver_rig import DriverRig
import pytest
import yaml

pytestmark = pytest.mark.graph


def _verb(rig: DriverRig, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run one verb while the rig is spun and fed; return its completed process."""
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.ros_cli', *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ)
    try:
        assert rig.spin(lambda: proc.poll() is not None, timeout=timeout)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_pub_resumes_a_latched_driver(ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    assert r.spin(lambda: r.running(1e-3))
    r.stop(True)
    assert r.spin(lambda: r.last_status().startswith('halted'))
    held = r.depth()
    r.spin_for(0.3)
    assert r.last_status().startswith('halted') and r.depth() == held  # latched
    out = _verb(r, 'pub', 'robot/stop', 'std_msgs/msg/Bool', '{data: false}')
    assert out.returncode == 0, out.stderr
    assert 'publishing #1: Bool(data=False)' in out.stdout
    assert r.spin(lambda: r.running(held))
    assert r.depth() > held


def test_pub_refuses_a_field_the_type_does_not_have(ros_context: Any) -> None:
    out = subprocess.run([sys.executable, '-m', 'needle_tools.ros_cli', 'pub', 'robot/stop',
                          'std_msgs/msg/Bool', '{dta: false}'], capture_output=True, text=True,
                         timeout=60, env=os.environ)
    assert out.returncode == 2
    assert out.stderr.strip() == 'pub: dta: no such field (fields: data)'


def test_param_set_changes_a_running_value_and_is_refused_out_of_range(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    name = 'tip_innovation_m'  # not read-only: applied at run time, range [0, 0.05] m
    old = r.driver.get_parameter(name).value
    out = _verb(r, 'param', 'set', 'robot_driver', name, '0.003')
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == 'Set parameter successful'
    assert r.driver.get_parameter(name).value == 0.003 != old
    out = _verb(r, 'param', 'set', 'robot_driver', name, '1.0')
    assert out.returncode == 1
    assert out.stderr.startswith('Setting parameter failed:')
    assert r.driver.get_parameter(name).value == 0.003
    out = _verb(r, 'param', 'get', 'robot_driver', name)
    assert out.stdout.strip() == 'double value is: 0.003'
    out = _verb(r, 'param', 'describe', 'robot_driver', name)
    assert 'Min value: 0' in out.stdout and 'Max value: 0.05' in out.stdout
    out = _verb(r, 'param', 'list', 'robot_driver')
    assert f'  {name}' in out.stdout.splitlines()
    out = _verb(r, 'param', 'dump', 'robot_driver')
    dump = yaml.safe_load(out.stdout)
    assert dump['/robot_driver']['ros__parameters'][name] == 0.003
    out = _verb(r, 'param', 'set', 'robot_driver', 'no_such_param', '1')
    assert out.returncode == 1
    assert out.stderr.strip() == 'param: node /robot_driver has no parameter no_such_param'


def test_node_list_topic_info_and_bw_name_the_right_endpoints(ros_context: Any,
                                                              executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    out = _verb(r, 'node', 'list')
    nodes = out.stdout.split()
    for name in ('/robot_driver', '/operator', '/tracker', '/nmpc', '/recorder_probe'):
        assert name in nodes
    out = _verb(r, 'topic', 'info', 'robot/stop', '-v')
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert text.startswith('Type: std_msgs/msg/Bool\n\nPublisher count: 1\n')
    assert 'Subscription count: 1' in text
    pub_part, sub_part = text.split('Subscription count: 1')
    assert 'Node name: operator' in pub_part and 'Endpoint type: PUBLISHER' in pub_part
    assert 'Node name: robot_driver' in sub_part and 'Endpoint type: SUBSCRIPTION' in sub_part
    assert 'Reliability: RELIABLE' in pub_part and 'Reliability: RELIABLE' in sub_part
    out = _verb(r, 'topic', 'info', 'tracking/tip')
    assert 'Publisher count: 1' in out.stdout and 'Node name' not in out.stdout
    out = _verb(r, 'bw', 'robot/joint_states', '--count', '2')
    assert out.returncode == 0, out.stderr
    assert 'B/s from' in out.stdout and 'Message size mean:' in out.stdout
