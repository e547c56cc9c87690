"""
Message <-> numpy conversion for the nmpc node (the only place that touches message fields).

The cutting path is parsed by the one shared parser, ``needle_common.conversions
.pose_array_to_path`` (at least 2 poses, finite, strictly increasing depths); the name
``cutting_path_from_msg`` stays for the node.  The plan is only built here (``plan_to_msg``);
its consumers parse it with ``needle_common.conversions.plan_from_array``.
"""

import math
from typing import Sequence

from geometry_msgs.msg import PointStamped
from std_msgs.msg import Float64MultiArray

# re-exported for nmpc_node until it imports needle_common.conversions.pose_array_to_path
from needle_common.conversions import pose_array_to_path as cutting_path_from_msg

__all__ = ['cutting_path_from_msg', 'plan_to_msg', 'tip_from_msg']


def tip_from_msg(msg: PointStamped) -> tuple[float, float]:
    """tracking/tip -> (depth x, deflection y) [m]; ValueError if not finite."""
    x, y = float(msg.point.x), float(msg.point.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f'tip has a non-finite coordinate (x={x}, y={y})')
    return x, y


def plan_to_msg(depths_m: Sequence[float]) -> Float64MultiArray:
    """Rotation depths [m], ascending -> mpc/command."""
    msg = Float64MultiArray()
    msg.data = [float(d) for d in sorted(depths_m)]
    return msg
