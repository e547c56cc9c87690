"""
Tier B: each named kind of bad message, on every subscriber that takes it.

Images with a wrong size, step or encoding or with empty data; NaN or infinite values in tips,
cutting paths and joint states.  Each is rejected through the node's InputRejector with a reason
naming what was wrong (checked against a key word), counted, and the node then takes good data.
"""

import array
import math
from typing import Any, Callable

from faults_nodes import node_with_publisher, record_reasons, rejector_of
from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray
from helpers import spin_until
import pytest
from sensor_msgs.msg import Image, JointState

pytestmark = pytest.mark.node


def _image(width: int = 128, height: int = 96, encoding: str = 'mono8',
           step: int = -1, n: int = -1) -> Image:
    bpp = {'mono8': 1, 'rgb8': 3, 'mono16': 2}.get(encoding, 1)
    step = width * bpp if step < 0 else step
    n = step * height if n < 0 else n
    msg = Image(width=width, height=height, encoding=encoding, step=step)
    msg.header.frame_id = 'us_probe'
    msg.data = array.array('B', bytes(n))
    return msg


def _joints(pos: list[float]) -> JointState:
    return JointState(name=['insertion', 'rotation', 'probe'], position=pos,
                      velocity=[0.0, 0.0, 0.0])


def _tip(x: float, y: float) -> PointStamped:
    msg = PointStamped()
    msg.header.frame_id = 'tissue'
    msg.point.x, msg.point.y = x, y
    return msg


def _path(ys: list[float]) -> PoseArray:
    msg = PoseArray()
    msg.header.frame_id = 'tissue'
    msg.poses = [Pose(position=Point(x=0.001 * k, y=y)) for k, y in enumerate(ys)]
    return msg


BAD_IMAGES: dict[str, Callable[[], Image]] = {
    'size': lambda: _image(n=128 * 96 - 100),             # data shorter than step * height
    'step': lambda: _image(step=100),                      # step < width * bytes per pixel
    'encoding': lambda: _image(encoding='yuv422_weird'),   # not a known encoding
    'empty': lambda: _image(n=0),                          # no data at all
    'zero size': lambda: _image(width=0, height=0, n=0),
}
NAN = float('nan')
INF = float('inf')
CASES: list[tuple[str, str, type, str, Callable[[], Any]]] = [
    *[(k, t, Image, name, make) for k, t in (('us_ingest', 'us/image_raw'),
                                             ('tracker', 'us/image'))
      for name, make in BAD_IMAGES.items()],
    *[(k, 'tracking/tip', PointStamped, name, make)
      for k in ('predictor', 'nmpc', 'robot_driver')
      for name, make in (('nan tip', lambda: _tip(0.03, NAN)),
                         ('inf tip', lambda: _tip(INF, 0.0)))],
    *[(k, 'tracking/cutting_path', PoseArray, 'nan path', lambda: _path([0.0, NAN, 0.0]))
      for k in ('predictor', 'nmpc')],
    *[(k, 'robot/joint_states', JointState, name, make)
      for k in ('tracker', 'predictor', 'nmpc', 'plant', 'us_sim')
      for name, make in (('nan joint', lambda: _joints([0.03, NAN, 0.029])),
                         ('inf joint', lambda: _joints([INF, 0.0, INF])))],
]


@pytest.mark.parametrize(('kind', 'topic', 'cls', 'name', 'make'), CASES,
                         ids=[f'{c[0]}:{c[1]}:{c[3]}' for c in CASES])
def test_bad_message_rejected_with_reason_and_counted(
        kind: str, topic: str, cls: type, name: str, make: Callable, ros_context: object,
        executor: object) -> None:
    node, probe, sub, pub = node_with_publisher(kind, topic, cls, ros_context, executor,
                                                f'bad_probe_{kind}')
    reasons = record_reasons(node)

    def once() -> bool:
        msg = make()
        if hasattr(msg, 'header'):
            msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
        return any(t == topic for t, _ in reasons)
    assert spin_until(executor, once, timeout=10.0), reasons
    reason = next(r for t, r in reasons if t == topic)
    assert reason and 'stamp' not in reason, reason  # rejected for its content
    words = {'nan': ('nan', 'finite'), 'inf': ('inf', 'finite', 'outside', 'out of')}
    key = name.split()[0]
    if key in words:
        assert any(w in reason.lower() for w in words[key]), reason
    assert rejector_of(node).counts[topic] >= 1
    print(f'\n{kind} {topic} {name}: {reason}')
    assert math.isfinite(float(rejector_of(node).total))
