"""
The ``scripts/ros.py`` verbs against a live robot driver (``needle_tools.ros_cli``).

``pub robot/stop`` resumes a latched halt (the only way to resume under the fail-safe
defaults) and repeats at its rate like ros2's (``--once``, ``--times``); ``node info``,
``service list/type/call`` and ``lifecycle nodes/get/list/set`` (configuring and activating
an unconfigured driver) answer as ros2's do; ``param set`` is refused on an active driver's
safety setting (issue 25), changes it once the driver is cleaned up and is refused out of range
(the old value stays); ``param get/list/describe/dump``, ``node list``, ``topic info -v`` and
``bw`` name the right nodes, endpoints and QoS.  Each verb runs as its own process while the
test spins the driver and its probes (the rig waits on matched counts, never on fixed sleeps).
"""

import os
import subprocess
import sys
from typing import Any

from driver_rig import DriverRig
import pytest
from rclpy.lifecycle import TransitionCallbackReturn
import yaml

pytestmark = pytest.mark.graph

OK = TransitionCallbackReturn.SUCCESS


@pytest.fixture(autouse=True, scope='module')
def _daemon_stopped_after() -> Any:
    """The verbs ask the discovery daemon (started on first use): stopped after the module."""
    yield
    subprocess.run([sys.executable, '-m', 'needle_tools.ros_cli', 'daemon', 'stop'],
                   capture_output=True, timeout=60, env=os.environ)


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
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    done.pid = proc.pid  # (the process the driver names, e.g. as a release's publisher)
    return done


def test_pub_resumes_a_latched_driver(ros_context: Any, executor: Any) -> None:
    # a watchdog latch (no stop held): a release from the verb's process, the only robot/stop
    # publisher (issue 25: a release must be attributable to one publisher)
    r = DriverRig(ros_context, executor, operator=False, tracking_timeout_s=0.3)
    assert r.spin(lambda: r.running(1e-3))
    r.feed_tips = False
    assert r.spin(lambda: r.last_status().startswith('halted: tracking lost'))
    r.feed_tips = True
    r.spin_for(0.3)  # (the samples of the halt's own cycle arrive)
    held = r.depth()
    r.spin_for(0.3)
    assert r.last_status().startswith('halted') and r.depth() == held  # latched
    since = len(r.status)
    out = _verb(r, 'pub', 'robot/stop', 'std_msgs/msg/Bool', '{data: false}', '--once')
    assert out.returncode == 0, out.stderr
    assert 'publishing #1: Bool(data=False)' in out.stdout
    # the release resumed the driver: a 'running' status since the latch and a joint sample
    # past the held depth, as they came while the verb ran.  Not the state at the verb's exit:
    # the verb leaves 0.3-3 s after its release took effect (its reliable writer waits for
    # the ack), and a hole over tracking_timeout_s in this thread's spinning meanwhile (the
    # rig's tracker and the driver run here; a suite run had one as the verb's participant
    # left) is a real hole in the tip stream: the driver halts and latches again, rightly.
    assert r.spin(lambda: 'running' in [s for _, s in r.status[since:]] and r.depth() > held)
    resumed = [line for line in r.driver.log_lines if line.startswith('resumed by')]
    assert len(resumed) == 1 and f'pid {out.pid})' in resumed[0], resumed  # the verb's process


def test_pub_refuses_a_field_the_type_does_not_have(ros_context: Any) -> None:
    out = subprocess.run([sys.executable, '-m', 'needle_tools.ros_cli', 'pub', 'robot/stop',
                          'std_msgs/msg/Bool', '{dta: false}'], capture_output=True, text=True,
                         timeout=60, env=os.environ)
    assert out.returncode == 2
    assert out.stderr.strip() == 'pub: dta: no such field (fields: data)'


def test_param_set_changes_a_running_value_and_is_refused_out_of_range(
        ros_context: Any, executor: Any) -> None:
    r = DriverRig(ros_context, executor)
    name = 'tip_innovation_m'  # a safety setting, range [0, 0.05] m
    old = r.driver.get_parameter(name).value
    # issue 25: refused while the driver is active, the reason printed
    out = _verb(r, 'param', 'set', 'robot_driver', name, '0.003')
    assert out.returncode == 1
    assert 'safety settings are read-only while the driver is active' in out.stderr, out.stderr
    assert r.driver.get_parameter(name).value == old
    # through the lifecycle (cleaned up) the verb sets it; out of range is refused
    assert r.driver.trigger_deactivate() == OK and r.driver.trigger_cleanup() == OK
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
    # the daemon lists what it has discovered: the rig's participant, created an instant ago,
    # may not be yet (as with ros2's daemon); a verb naming a node waits for it
    assert _verb(r, 'node', 'info', '/operator').returncode == 0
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


def test_pub_repeats_at_its_rate_until_stopped_or_times(ros_context: Any, executor: Any) -> None:
    from std_msgs.msg import Bool

    from needle_common.qos import STATE_QOS

    r = DriverRig(ros_context, executor)
    got: list[bool] = []
    r.rec.create_subscription(Bool, 'robot/stop', lambda m: got.append(m.data), STATE_QOS)
    # -w 2: the driver and the probe above (by default the verb waits for one subscriber, and
    # the probe, matched second under load, missed the three: seen at load average 9)
    out = _verb(r, 'pub', 'robot/stop', 'std_msgs/msg/Bool', '{data: false}', '--times', '3',
                '--rate', '20', '-w', '2')
    assert out.returncode == 0, out.stderr
    assert [ln.split(':')[0] for ln in out.stdout.splitlines()] == [
        'publishing #1', 'publishing #2', 'publishing #3']
    assert r.spin(lambda: len(got) == 3)
    # no option: ros2's default, 1 Hz until Ctrl-C (here SIGTERM: a quiet exit 0)
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.ros_cli', 'pub', 'robot/stop',
                             'std_msgs/msg/Bool', 'false', '-r', '10'], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=os.environ)
    try:
        assert r.spin(lambda: len(got) >= 5, timeout=60.0)
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert 'publishing #2: Bool(data=False)' in out and err == ''


def test_node_info_and_services_of_a_live_driver(ros_context: Any, executor: Any) -> None:
    import rclpy
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger

    from needle_common.qos import STATE_QOS

    r = DriverRig(ros_context, executor)
    # node info of a node named once in the graph: a namesake of an earlier test (the rig's
    # names are every test's) can linger in the graph, and node info, as ros2's, shows one
    name = f'info_probe_{os.getpid()}'
    probe = rclpy.create_node(name, context=ros_context)
    executor.add_node(probe)
    probe.create_subscription(Bool, 'robot/stop', lambda _m: None, STATE_QOS)
    probe.create_publisher(Bool, 'robot/stop', STATE_QOS)
    probe.create_service(Trigger, f'{name}/check', lambda _q, res: res)
    out = _verb(r, 'node', 'info', f'/{name}')
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == f'/{name}' and lines[1] == '  Subscribers:'
    sub_part = lines[:lines.index('  Publishers:')]
    pub_part = lines[lines.index('  Publishers:'):lines.index('  Service Servers:')]
    srv_part = lines[lines.index('  Service Servers:'):lines.index('  Service Clients:')]
    assert '    /robot/stop: std_msgs/msg/Bool' in sub_part
    assert '    /robot/stop: std_msgs/msg/Bool' in pub_part
    assert f'    /{name}/check: std_srvs/srv/Trigger' in srv_part
    assert f'    /{name}/get_parameters: rcl_interfaces/srv/GetParameters' in srv_part
    out = _verb(r, 'service', 'list', '-t')
    assert '/robot_driver/get_state [lifecycle_msgs/srv/GetState]' in out.stdout.splitlines()
    out = _verb(r, 'service', 'type', '/robot_driver/get_state')
    assert out.stdout.strip() == 'lifecycle_msgs/srv/GetState'
    out = _verb(r, 'service', 'call', '/robot_driver/get_state')
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith('requester: making request: lifecycle_msgs.srv.GetState_'
                                 'Request()\n\nresponse:\nlifecycle_msgs.srv.GetState_Response(')
    assert "label='active'" in out.stdout
    out = _verb(r, 'node', 'info', '/no_such_node', '--spin-time', '1')
    assert out.returncode == 1 and out.stderr.startswith('node: /no_such_node not in the graph')


def test_lifecycle_verbs_configure_and_activate_the_driver(ros_context: Any,
                                                          executor: Any) -> None:
    r = DriverRig(ros_context, executor, activate=False)
    out = _verb(r, 'lifecycle', 'get', 'robot_driver')  # (waits for the node's service)
    assert out.stdout.strip() == 'unconfigured [1]'
    out = _verb(r, 'lifecycle', 'nodes')
    assert out.stdout.split() == ['/robot_driver']
    out = _verb(r, 'lifecycle', 'list', 'robot_driver')
    assert out.stdout.splitlines()[:3] == ['- configure [1]', '\tStart: unconfigured',
                                           '\tGoal: configuring']
    out = _verb(r, 'lifecycle', 'set', 'robot_driver', 'activate')
    assert out.returncode == 1
    assert out.stderr.strip() == ("lifecycle set: transition 'activate' not available now "
                                  '(available: configure, shutdown)')
    out = _verb(r, 'lifecycle', 'set', 'robot_driver', 'configure')
    assert (out.returncode, out.stdout.strip()) == (0, 'Transitioning successful'), out.stderr
    out = _verb(r, 'lifecycle', 'set', 'robot_driver', 'activate')
    assert (out.returncode, out.stdout.strip()) == (0, 'Transitioning successful'), out.stderr
    out = _verb(r, 'lifecycle', 'get', 'robot_driver')
    assert out.stdout.strip() == 'active [3]'
    assert r.spin(lambda: r.running(1e-4))
