"""
Tier B: the tracker node loses the needle and re-acquires it.

Blank frames (probe dropout) and frames without the needle in the image plane (out of view,
e.g. probe lag) are fed through the node.
While the needle is not in the frame the node publishes no tip (nothing false), declares the
track lost (``status == 'lost'``, a warning), and once the needle is back it re-acquires and
publishes accurate tips again.  The frames from the needle's return to the first tip are
printed (``pytest -s``).
"""

import array
import math

from geometry_msgs.msg import PointStamped
from helpers import spin_until, wait_for_subscribers
import numpy as np
import pytest
from sensor_msgs.msg import Image, JointState

from needle_common.conversions import ns_to_stamp
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence
from needle_tracking.tracker_node import TrackerNode

pytestmark = pytest.mark.node

N_FRAMES = 110
BLANK = tuple(range(30, 38))      # probe dropout: 8 blank frames
OUT_OF_VIEW = ((60, 75),)         # needle out of the image plane (e.g. probe lag): 15 frames


def test_tracker_declares_loss_publishes_nothing_false_and_reacquires(
        ros_context: object, executor: object) -> None:
    import rclpy

    node = TrackerNode(context=ros_context)
    probe = rclpy.create_node('loss_probe', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    tips: dict[int, PointStamped] = {}
    probe.create_subscription(
        PointStamped, 'tracking/tip',
        lambda m: tips.__setitem__(m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec, m),
        SENSOR_QOS)
    img_pub = probe.create_publisher(Image, 'us/image', SENSOR_QOS)
    js_pub = probe.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, js_pub)
    seq = SyntheticSequence(SyntheticConfig(blank_frames=BLANK, out_of_view=OUT_OF_VIEW),
                            seed=5)
    t0 = node.get_clock().now().nanoseconds - 10 ** 9
    truth: dict[int, object] = {}
    status: list[str] = []
    for k in range(N_FRAMES):
        frame, tr = seq.frame(k)
        stamp_ns = t0 + k * 1_000_000
        truth[stamp_ns] = tr
        js = JointState(name=['insertion', 'rotation', 'probe'], position=[0.03, 0.0, 0.029])
        js.header.stamp = ns_to_stamp(stamp_ns)
        js_pub.publish(js)
        img = Image(width=frame.shape[1], height=frame.shape[0], encoding='mono8',
                    step=frame.shape[1])
        img.header.stamp = ns_to_stamp(stamp_ns)
        img.data = array.array('B', frame.tobytes())
        n = node.frames
        img_pub.publish(img)
        assert spin_until(executor, lambda n=n: node.frames > n, timeout=5.0), k
        status.append(node.last_result.status)
    spin_until(executor, lambda: False, timeout=0.5)  # deliver the last tips
    stamps = sorted(truth)
    absent = [i for i, s in enumerate(stamps) if truth[s] is None]
    assert len(absent) == len(BLANK) + 15
    # nothing false: no tip for a frame without the needle; every tip near the truth
    assert not [i for i in absent if stamps[i] in tips]
    errors = []
    for s, m in tips.items():
        u = node._geometry.origin_u + m.point.y / node._geometry.pixel_size_m
        v = node._geometry.origin_v + m.point.z / node._geometry.pixel_size_m
        errors.append(math.hypot(u - truth[s][0], v - truth[s][1]))
    assert max(errors) < 5.0, sorted(errors)[-5:]
    assert np.median(errors) < 2.0
    # declared lost in both gaps, re-acquired after each
    assert 'lost' in status[BLANK[0]:BLANK[-1] + 1]
    assert 'lost' in status[OUT_OF_VIEW[0][0]:OUT_OF_VIEW[0][1]]
    assert node.lost_events >= 2
    back = []
    for end in (BLANK[-1] + 1, OUT_OF_VIEW[0][1]):
        first = next((i for i in range(end, N_FRAMES) if stamps[i] in tips), None)
        assert first is not None and first - end < 20, (end, first, status[end:end + 25])
        back.append(first - end)
    lost_after = [status[BLANK[0]:].index('lost'), status[OUT_OF_VIEW[0][0]:].index('lost')]
    print(f'\ntrack declared lost {lost_after[0]} / {lost_after[1]} frames into the blank / '
          f'out-of-view run (miss frames before: no tip either)')
    print(f'track re-acquired {back[0]} frames after the blank run, {back[1]} frames after '
          f'the out-of-view run; {len(tips)} tips on {N_FRAMES - len(absent)} frames with a '
          f'needle, max error {max(errors):.2f} px')
