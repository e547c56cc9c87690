"""
The robot driver as a real process, with this test process as its pinned tracker and controller.

``ProcessRig`` starts ``python -m needle_robot.robot_driver_node`` with its inputs pinned to
this process (``pinned_publishers``: tracking/tip, mpc/command, mpc/depth_limit,
model/prediction = this pid) and this process as the operator identity (``operator_pids``),
then runs probe nodes here, as ``driver_rig.DriverRig`` does in-process: a ``tracker``
publishing tips where the image plane cuts the needle, a ``nmpc`` publishing an empty plan
every 0.1 s (a heartbeat), an ``operator`` on robot/stop, and a probe of robot/status and
robot/joint_states.  Foreign processes (``rogue.py``) are started with ``rogue``.  Everything
waits on the graph or on log lines, never on fixed sleeps.  The driver clock is read from its
joint-state stamps (its own clock, or the sim clock it publishes).
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Optional

from geometry_msgs.msg import PointStamped
from helpers import spin_until
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from needle_common.conversions import ns_to_stamp, stamp_to_ns
from needle_common.qos import SENSOR_QOS, STATE_QOS

HERE = Path(__file__).resolve().parent
ROGUE = HERE / 'rogue.py'
STOP_BOUND_S = 10.0  # the launcher's stop stage: SIGKILL after it


class Proc:
    """A child process with its log file."""

    def __init__(self, name: str, cmd: list[str], log: Path, stdin: Any = None) -> None:
        self.name = name
        self.log = log
        self._fh = log.open('wb')
        # unbuffered logs: the tests wait on log lines
        env = dict(os.environ, RCUTILS_LOGGING_BUFFERED_STREAM='0', PYTHONUNBUFFERED='1')
        self.p = subprocess.Popen(cmd, stdout=self._fh, stderr=subprocess.STDOUT,
                                  stdin=stdin, env=env)

    @property
    def pid(self) -> int:
        return self.p.pid

    def text(self) -> str:
        return self.log.read_text(errors='replace')

    def wait_line(self, text: str, executor: Any = None, timeout: float = 60.0) -> bool:
        """Wait for ``text`` in the log; spinning ``executor`` (a ``ProcessRig``: feeding)."""
        def seen() -> bool:
            return text in self.text()
        if isinstance(executor, ProcessRig):
            return executor.spin(seen, timeout=timeout)
        if executor is not None:
            return spin_until(executor, seen, timeout=timeout, step=0.02)
        end = time.monotonic() + timeout
        while time.monotonic() < end and not seen():
            time.sleep(0.02)  # polling a log file (no event to wait on)
        return seen()

    def stop(self, sig: int = signal.SIGTERM, timeout: float = STOP_BOUND_S) -> Optional[float]:
        """Signal it; the seconds it took to exit (None: still alive after ``timeout``)."""
        if self.p.poll() is not None:
            return 0.0
        t0 = time.monotonic()
        self.p.send_signal(sig)
        try:
            self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        return time.monotonic() - t0

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        self._fh.close()


class ReplyLost(AssertionError):
    """A service request was taken but its reply did not arrive within the timeout."""


class ProcessRig:
    """The driver process and the probes (see the module docstring)."""

    def __init__(self, ctx: Any, ex: Any, tmp: Path, tracker: bool = True,
                 controller: bool = True, **params: Any) -> None:
        self.ctx, self.ex, self.tmp = ctx, ex, tmp
        self.procs: list[Proc] = []
        self.probe = self._node('probe')
        self.status: list[tuple[float, str]] = []  # (monotonic at receipt, text)
        self.joints: list[JointState] = []
        self._joint_at: list[float] = []
        self.probe.create_subscription(
            String, 'robot/status', lambda m: self.status.append((time.monotonic(), m.data)),
            STATE_QOS)
        self.probe.create_subscription(JointState, 'robot/joint_states', self._on_joints,
                                       STATE_QOS)
        self.operator = self._node('operator')
        self.stop_pub = None  # created at the first stop (a robot/stop publisher is a candidate)
        self.tip_pub = self.cmd_pub = None
        if tracker:
            self.start_tracker()
        if controller:
            self.cmd_pub = self._node('nmpc').create_publisher(Float64MultiArray, 'mpc/command',
                                                                STATE_QOS)
        me = os.getpid()
        pins = [f'{t}={me}' for t in ('tracking/tip', 'mpc/command', 'mpc/depth_limit',
                                       'model/prediction')]
        args = ['-p', 'pinned_publishers:=[' + ','.join(f'"{p}"' for p in pins) + ']',
                '-p', f'operator_pids:="{me}"']
        # timeouts long enough for this test process's feed on a loaded machine
        params = {'tracking_timeout_s': 2.0, 'command_timeout_s': 3.0, **params}
        for k, v in params.items():
            args += ['-p', f'{k}:={v}']
        self.driver = self.start('robot_driver', [sys.executable, '-m',
                                                  'needle_robot.robot_driver_node',
                                                  '--ros-args', *args])
        self._last_tip_stamp = 0
        self._last_plan = 0.0
        self.feed_tips = tracker
        self.feed_plans = controller
        self.tip_y = 0.0

    # -- processes --------------------------------------------------------------------------
    def start(self, name: str, cmd: list[str], stdin: Any = None) -> Proc:
        proc = Proc(name, cmd, self.tmp / f'{name}.log', stdin)
        self.procs.append(proc)
        return proc

    def rogue(self, mode: str, name: str, *args: object) -> Proc:
        return self.start(f'rogue_{mode}_{name}', [sys.executable, str(ROGUE), mode, name,
                                                   *map(str, args)])

    def close(self) -> None:
        for proc in self.procs:
            proc.kill()

    def _node(self, name: str) -> Node:
        node = Node(name, context=self.ctx)
        self.ex.add_node(node)
        return node

    def start_tracker(self) -> None:
        self.tip_pub = self._node('tracker').create_publisher(PointStamped, 'tracking/tip',
                                                              SENSOR_QOS)
        self.feed_tips = True

    # -- the driver's services ----------------------------------------------------------------
    def call(self, srv: Any, name: str, request: Any, timeout: float = 30.0) -> Any:
        client = self.probe.create_client(srv, name)
        try:
            assert spin_until(self.ex, client.service_is_ready, timeout=timeout), name
            future = client.call_async(request)
            if not spin_until(self.ex, future.done, timeout=timeout):
                raise ReplyLost(name)
            return future.result()
        finally:
            self.probe.destroy_client(client)

    def set_params(self, **values: object) -> Any:
        req = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return self.call(SetParameters, '/robot_driver/set_parameters', req).results

    def state(self) -> str:
        # get_state is idempotent, so a lost reply is asked again: a client made for the call
        # is 'ready' once its request reaches the server, which may not have matched the
        # client's reply reader yet (Fast DDS then drops the reply; seen once under colcon test)
        for attempt in range(6):
            try:
                return self.call(GetState, '/robot_driver/get_state', GetState.Request(),
                                 timeout=30.0 if attempt == 0 else 5.0).current_state.label
            except ReplyLost:
                continue
        raise AssertionError('/robot_driver/get_state: no reply to 6 requests')

    def transition(self, tid: int) -> bool:
        return self.call(ChangeState, '/robot_driver/change_state',
                         ChangeState.Request(transition=Transition(id=tid))).success

    def configure(self) -> bool:
        return self.transition(Transition.TRANSITION_CONFIGURE)

    def activate(self) -> bool:
        return self.transition(Transition.TRANSITION_ACTIVATE)

    # -- feeding ------------------------------------------------------------------------------
    def _on_joints(self, msg: JointState) -> None:
        self.joints.append(msg)
        self._joint_at.append(time.monotonic())

    def now_ns(self) -> int:
        """The driver clock (ns), from its newest joint sample."""
        if not self.joints:
            return 0
        return stamp_to_ns(self.joints[-1].header.stamp) + int(
            (time.monotonic() - self._joint_at[-1]) * 1e9)

    def feed(self) -> None:
        if not self.joints:
            return
        if self.feed_tips and self.tip_pub is not None:
            stamp = max(self.now_ns(), self._last_tip_stamp + 1)
            self._last_tip_stamp = stamp
            msg = PointStamped()
            msg.header.stamp = ns_to_stamp(stamp)
            msg.header.frame_id = 'tissue'
            msg.point.x = self.joints[-1].position[2]
            msg.point.y = self.tip_y
            self.tip_pub.publish(msg)
        now = time.monotonic()
        if self.feed_plans and self.cmd_pub is not None and now - self._last_plan >= 0.1:
            self.cmd_pub.publish(Float64MultiArray(data=[]))
            self._last_plan = now

    def spin(self, cond: Callable[[], bool], timeout: float = 30.0) -> bool:
        def step() -> bool:
            self.feed()
            return cond()
        return spin_until(self.ex, step, timeout=timeout, step=0.02)

    def spin_for(self, seconds: float) -> None:
        """Spin (feeding) for ``seconds`` of the driver's clock."""
        assert self.spin(lambda: bool(self.joints))
        end = self.now_ns() + int(seconds * 1e9)
        assert self.spin(lambda: self.now_ns() >= end, timeout=seconds * 10 + 30)

    # -- readings -----------------------------------------------------------------------------
    def depth(self) -> float:
        return self.joints[-1].position[0] if self.joints else 0.0

    def depth_since_status(self) -> float:
        """
        The depth where the needle stopped after the newest status (a halt).

        The driver publishes each cycle's joint sample before its status, but the two topics
        are not ordered against each other: the halting cycle's sample can arrive after its
        status, and so can a few before it, already waiting when the executor took the status.
        The suite once read the sample before the halt (0.04 mm short of where the needle
        stopped), and once, waiting for one more sample than had arrived, a sample 0.036 mm
        short (session 9: 18 ms of insertion, several cycles).  So this waits for the first
        sample received after the status whose depth equals the one before it: the stage has
        stopped (while it inserts, each sample is deeper than the last).
        """
        n = len(self.joints)

        def first_still() -> Optional[float]:
            for i in range(max(n, 1), len(self.joints)):
                if self.joints[i].position[0] == self.joints[i - 1].position[0]:
                    return float(self.joints[i].position[0])
            return None

        assert self.spin(lambda: first_still() is not None), self.status[-3:]
        return first_still()

    def last_status(self) -> str:
        return self.status[-1][1] if self.status else ''

    def max_depth_since(self, t_mono: float) -> float:
        return max((j.position[0] for j, t in zip(self.joints, self._joint_at) if t >= t_mono),
                   default=0.0)

    def stop(self, value: bool) -> None:
        if self.stop_pub is None:
            self.stop_pub = self.operator.create_publisher(Bool, 'robot/stop', STATE_QOS)
            assert spin_until(self.ex, lambda: self.stop_pub.get_subscription_count() > 0)
        self.stop_pub.publish(Bool(data=value))

    def log(self) -> str:
        return self.driver.text()
