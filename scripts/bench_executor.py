#!/usr/bin/env python3
"""
Executor benchmark: CPU use and delivered messages of a node with the nmpc node's inputs.

A feeder process publishes ``robot/joint_states`` at 100 Hz and ``tracking/tip`` every third
tick (33 Hz), as the graph does.  This process subscribes to both (the callbacks only count),
spun in turn by rclpy's ``MultiThreadedExecutor(2)`` with a reentrant callback group (the first
nmpc design), by rclpy's ``SingleThreadedExecutor`` and by ``needle_common.executor.
LeanExecutor`` (what every node process runs), and prints for each the messages taken per
second, the CPU time of this process over the window and the CPU per message.

Usage: python scripts/bench_executor.py [--seconds 10]
(uses ROS_DOMAIN_ID from the environment, default 77; discovery limited to localhost)
"""

import argparse
import os
import resource
import subprocess
import sys
import threading
import time


def feed() -> None:
    from geometry_msgs.msg import PointStamped
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from needle_common.qos import SENSOR_QOS, STATE_QOS

    rclpy.init()
    node = Node('executor_bench_feeder')
    js = node.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    tip = node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    tick = [0]

    def on_timer() -> None:
        m = JointState(name=['insertion', 'rotation', 'probe'], position=[0.005, 0.0, 0.004])
        m.header.stamp = node.get_clock().now().to_msg()
        js.publish(m)
        tick[0] += 1
        if tick[0] % 3 == 0:
            t = PointStamped()
            t.header.stamp = m.header.stamp
            t.point.x, t.point.y = 0.004, 1e-4
            tip.publish(t)
    node.create_timer(0.01, on_timer)
    try:
        rclpy.spin(node)
    except Exception:  # shutdown by SIGTERM
        pass


def measure(kind: str, seconds: float) -> tuple[float, float]:
    """Messages taken per second and CPU % of this process for one executor kind."""
    from geometry_msgs.msg import PointStamped
    import rclpy
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from needle_common.executor import LeanExecutor
    from needle_common.qos import SENSOR_QOS, STATE_QOS

    ctx = Context()
    rclpy.init(context=ctx)
    node = Node(f'executor_bench_{kind}', context=ctx)
    count = [0]

    def cb(_msg: object) -> None:
        count[0] += 1
    group = ReentrantCallbackGroup() if kind == 'multi' else None
    node.create_subscription(JointState, 'robot/joint_states', cb, STATE_QOS,
                             callback_group=group)
    node.create_subscription(PointStamped, 'tracking/tip', cb, SENSOR_QOS, callback_group=group)
    if kind == 'multi':
        ex = MultiThreadedExecutor(num_threads=2, context=ctx)
    elif kind == 'lean':
        ex = LeanExecutor(context=ctx)
    else:
        ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    deadline = time.monotonic() + 10.0
    while node.count_publishers('robot/joint_states') < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # settle
    r0, c0, w0 = resource.getrusage(resource.RUSAGE_SELF), count[0], time.monotonic()
    time.sleep(seconds)
    r1, c1, w1 = resource.getrusage(resource.RUSAGE_SELF), count[0], time.monotonic()
    ex.shutdown(timeout_sec=2.0)
    spinner.join(timeout=5.0)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return (c1 - c0) / (w1 - w0), 100.0 * cpu / (w1 - w0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--seconds', type=float, default=10.0)
    ap.add_argument('--feed', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.feed:
        feed()
        return 0
    os.environ.setdefault('ROS_DOMAIN_ID', '77')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    feeder = subprocess.Popen([sys.executable, os.path.abspath(__file__), '--feed'])
    try:
        print(f'inputs: joint states 100/s + tips 33/s (about 133 messages/s), '
              f'{args.seconds:g} s per executor')
        per = {}
        for kind, label in (('multi', 'MultiThreadedExecutor(2), reentrant group'),
                            ('single', 'SingleThreadedExecutor'),
                            ('lean', 'needle_common LeanExecutor')):
            rate, cpu = measure(kind, args.seconds)
            per[kind] = 1e4 * cpu / max(rate, 1e-9)
            print(f'  {label:42s}: {rate:6.1f} messages/s taken, CPU {cpu:5.1f} % of a core, '
                  f'{per[kind]:6.0f} us per message')
        print(f'  LeanExecutor: {per["single"] / max(per["lean"], 1e-9):.1f}x less CPU per '
              'message than SingleThreadedExecutor')
    finally:
        feeder.terminate()
        feeder.wait(timeout=10)
    return 0


if __name__ == '__main__':
    sys.exit(main())
