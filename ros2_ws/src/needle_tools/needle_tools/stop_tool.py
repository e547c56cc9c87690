"""
needle_stop: the operator's stop, confirmed by the robot driver itself (issue 25).

Usage::

    needle_stop [--release] [--driver robot_driver] [--timeout 30] [--ros-args ...]

1. Waits until the robot driver's own ``robot/stop`` reader is in the graph and matched to this
   tool's publisher (every reader the graph shows on ``robot/stop`` matched, the driver's among
   them): a recorder or any other subscriber matching first is not enough (a volatile stop sent
   then would never reach the driver).
2. Sends ``robot/stop`` true (reliable, keep-all).
3. Confirms the halt from ``robot/status`` published by the driver (its only publisher): a
   status naming the stop (``... stop requested``) received after the stop was sent.
4. Exits 0 only when confirmed; 1 on a timeout, naming what it waited for.

With ``--release`` it then waits for a line on stdin (Enter; or stdin closed), sends
``robot/stop`` false from the same publisher (the driver accepts a release only from the stop's
issuer or an operator identity, attributed to it alone), again every second until the driver's
status no longer holds the stop, and exits 0 then.
"""

import argparse
import os
import sys
import threading
import time
from typing import Any, Callable, Optional

from needle_common.leave import leave
from needle_tools.rosargs import split_ros_args

STOP_TOPIC = 'robot/stop'
STATUS_TOPIC = 'robot/status'
RESEND_S = 1.0  # the release is sent again this often until the driver confirms it


def _full(namespace: str, name: str) -> str:
    return f'{namespace.rstrip("/")}/{name}'


class StopTool:
    """The tool's node, publisher and checks (``run`` is the sequence)."""

    def __init__(self, driver: str, timeout_s: float) -> None:
        import rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Bool, String

        from needle_common.qos import STATE_QOS

        self.driver = driver
        self.timeout_s = timeout_s
        self.node = rclpy.create_node(f'needle_stop_{os.getpid()}')
        self.pub = self.node.create_publisher(
            Bool, STOP_TOPIC, QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.VOLATILE,
                                         history=HistoryPolicy.KEEP_ALL))
        self.statuses: list[tuple[float, str]] = []
        self.sub = self.node.create_subscription(
            String, STATUS_TOPIC, lambda m: self.statuses.append((time.monotonic(), m.data)),
            STATE_QOS)
        self._bool = Bool

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        import rclpy

        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if cond():
                return True
            rclpy.spin_once(self.node, timeout_sec=0.05)
        return cond()

    def _is_driver(self, info: Any) -> bool:
        return info.node_name == self.driver.rsplit('/', 1)[-1] and (
            '/' not in self.driver.strip('/')
            or _full(info.node_namespace, info.node_name) == '/' + self.driver.strip('/'))

    def driver_matched(self) -> tuple[bool, str]:
        """The driver's reader is in the graph and matched (with every other one); what not."""
        readers = self.node.get_subscriptions_info_by_topic(self.pub.topic_name)
        names = [_full(i.node_namespace, i.node_name) for i in readers]
        matched = self.pub.get_subscription_count()
        theirs = [i for i in readers if self._is_driver(i)]
        ok = bool(theirs) and matched >= len(readers)
        why = (f'{matched} reader(s) matched, graph: {", ".join(names) or "none"}; '
               f'{self.driver} {"present" if theirs else "not in the graph yet"}')
        return ok, why

    def status_from_driver(self) -> bool:
        infos = self.node.get_publishers_info_by_topic(self.sub.topic_name)
        return len(infos) == 1 and self._is_driver(infos[0])

    def confirmed(self, since: float, check: Callable[[str], bool]) -> Optional[str]:
        if not self.status_from_driver():
            return None
        for t, text in self.statuses:
            if t >= since and check(text):
                return text
        return None

    def send(self, stop: bool) -> float:
        t = time.monotonic()
        self.pub.publish(self._bool(data=stop))
        return t

    def run(self, release: bool, wait_release: Callable[[], None]) -> int:
        print(f'needle_stop: waiting for {self.driver} to match {STOP_TOPIC} '
              f'(timeout {self.timeout_s:g} s)', flush=True)
        last = ['']

        def matched() -> bool:
            ok, why = self.driver_matched()
            if why != last[0]:
                last[0] = why
                print(f'needle_stop: {why}', flush=True)
            return ok
        if not self.spin_until(matched, self.timeout_s):
            print(f'needle_stop: {self.driver} has not matched {STOP_TOPIC}: {last[0]}; '
                  'no stop sent', file=sys.stderr, flush=True)
            return 1
        t_stop = self.send(True)
        print(f'needle_stop: stop sent to {self.driver}', flush=True)
        got: list[str] = []

        def halted() -> bool:
            text = self.confirmed(t_stop, lambda s: 'stop requested' in s)
            if text:
                got.append(text)
            return bool(text)
        if not self.spin_until(halted, self.timeout_s):
            seen = self.statuses[-1][1] if self.statuses else 'no robot/status received'
            print(f'needle_stop: halt NOT confirmed within {self.timeout_s:g} s (last status: '
                  f'{seen!r}; robot/status from {self.driver} only: '
                  f'{self.status_from_driver()})', file=sys.stderr, flush=True)
            return 1
        print(f'needle_stop: halt confirmed: {got[0]!r}', flush=True)
        if not release:
            return 0
        print('needle_stop: press Enter (or close stdin) to release this stop', flush=True)
        done = threading.Event()

        def waiter() -> None:
            wait_release()
            done.set()
        threading.Thread(target=waiter, daemon=True).start()
        self.spin_until(done.is_set, 1e9)
        t_rel = self.send(False)
        print('needle_stop: release sent', flush=True)
        released: list[str] = []
        sent = [t_rel]

        def free() -> bool:
            text = self.confirmed(t_rel, lambda s: 'stop requested' not in s
                                  and 'release pending' not in s)
            if text:
                released.append(text)
                return True
            if time.monotonic() - sent[-1] >= RESEND_S:
                # refused while it cannot be attributed to this tool alone (another robot/stop
                # publisher matched, or left within the driver's window): the same again
                sent.append(self.send(False))
                print(f'needle_stop: release sent again ({len(sent)})', flush=True)
            return False
        if not self.spin_until(free, self.timeout_s):
            seen = self.statuses[-1][1] if self.statuses else 'no robot/status received'
            print(f'needle_stop: release NOT confirmed within {self.timeout_s:g} s (last '
                  f'status: {seen!r})', file=sys.stderr, flush=True)
            return 1
        print(f'needle_stop: release confirmed: {released[0]!r}', flush=True)
        return 0


def main(argv: Optional[list[str]] = None) -> int:
    import rclpy

    argv = list(sys.argv[1:] if argv is None else argv)
    own, ros = split_ros_args(argv)
    parser = argparse.ArgumentParser(prog='needle_stop', description=__doc__.split('\n\n')[0])
    parser.add_argument('--release', action='store_true',
                        help='after the confirmed stop, release it on Enter (or stdin closed)')
    parser.add_argument('--driver', default='robot_driver',
                        help='the robot driver node name (default robot_driver)')
    parser.add_argument('--timeout', type=float, default=30.0,
                        help='seconds to wait for each step (default 30)')
    args = parser.parse_args(own)
    rclpy.init(args=['needle_stop', *ros])
    tool = None
    try:
        tool = StopTool(args.driver, args.timeout)
        return tool.run(args.release, lambda: sys.stdin.readline())
    except KeyboardInterrupt:
        return 1
    finally:
        leave(tool.node if tool is not None else None)


if __name__ == '__main__':
    sys.exit(main())
