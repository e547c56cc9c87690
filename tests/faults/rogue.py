"""
A foreign process for the issue 25 attacks: ``python rogue.py MODE NAME [ARGS]``.

Modes (each prints ``ready`` once its attack is under way, then ``done`` when finished):

- ``tips NAME Y_MM``: a node called NAME publishing plausible tips on tracking/tip (x = the
  probe joint of robot/joint_states, y = Y_MM mm, the driver's clock from the joint stamps)
  at 50 Hz, until killed.
- ``release NAME N``: once the driver's robot/stop reader has matched, publishes N x ``false`` and
  stays alive (matched) until killed.
- ``clock NAME AHEAD_S LIFE_S``: a second /clock publisher: once it has matched a reader,
  publishes /clock AHEAD_S seconds ahead of the newest /clock it saw, every 5 ms for LIFE_S
  wall seconds, then destroys its publisher and exits.
"""

import sys
import time

from geometry_msgs.msg import PointStamped
import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from needle_common.conversions import ns_to_stamp, stamp_to_ns
from needle_common.qos import SENSOR_QOS, STATE_QOS


def _spin_until(node: object, cond: object, timeout_s: float = 60.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        rclpy.spin_once(node, timeout_sec=0.01)
    return False


def tips(node: object, y_mm: float) -> None:
    joints: list[JointState] = []
    node.create_subscription(JointState, 'robot/joint_states', joints.append, STATE_QOS)
    pub = node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
    assert _spin_until(node, lambda: pub.get_subscription_count() > 0)
    print('ready', flush=True)
    last = 0
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.02)
        if not joints:
            continue
        j = joints[-1]
        stamp = max(stamp_to_ns(j.header.stamp), last + 1)
        last = stamp
        msg = PointStamped()
        msg.header.stamp = ns_to_stamp(stamp)
        msg.header.frame_id = 'tissue'
        msg.point.x = j.position[2]
        msg.point.y = y_mm * 1e-3
        pub.publish(msg)


def _driver_matched(node: object, pub: object) -> bool:
    """The robot driver's reader is in the graph and every reader there is matched."""
    readers = node.get_subscriptions_info_by_topic(pub.topic_name)
    return (any(i.node_name == 'robot_driver' for i in readers)
            and pub.get_subscription_count() >= len(readers))


def release(node: object, n: int) -> None:
    pub = node.create_publisher(Bool, 'robot/stop', STATE_QOS)
    # (not just any reader: the recorder's matches first, and its messages would miss the
    # driver, the very mistake needle_stop avoids)
    assert _spin_until(node, lambda: _driver_matched(node, pub))
    for _ in range(n):
        pub.publish(Bool(data=False))
    print('ready', flush=True)
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.1)


def clock(node: object, ahead_s: float, life_s: float) -> None:
    seen: list[int] = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
    node.create_subscription(Clock, '/clock', lambda m: seen.append(stamp_to_ns(m.clock)), qos)
    assert _spin_until(node, lambda: bool(seen))
    pub = node.create_publisher(Clock, '/clock', 10)
    assert _spin_until(node, lambda: pub.get_subscription_count() > 1)  # not only our own
    t0 = time.monotonic()
    base = seen[-1] + int(ahead_s * 1e9)
    print('ready', flush=True)
    while time.monotonic() - t0 < life_s:
        pub.publish(Clock(clock=ns_to_stamp(base + int((time.monotonic() - t0) * 1e9))))
        time.sleep(0.005)  # the burst's own pace (a real clock publisher's period)
    node.destroy_publisher(pub)
    print(f'done: /clock publisher alive {time.monotonic() - t0:.3f} s', flush=True)


def main() -> None:
    mode, name = sys.argv[1], sys.argv[2]
    rclpy.init()
    node = rclpy.create_node(name)
    try:
        if mode == 'tips':
            tips(node, float(sys.argv[3]))
        elif mode == 'release':
            release(node, int(sys.argv[3]))
        elif mode == 'clock':
            clock(node, float(sys.argv[3]), float(sys.argv[4]))
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
