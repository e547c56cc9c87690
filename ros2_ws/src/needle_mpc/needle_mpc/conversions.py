"""Message <-> numpy conversion for the nmpc node (the only place that touches message fields)."""

import math
from typing import Optional, Sequence

from geometry_msgs.msg import PointStamped, PoseArray
import numpy as np
from std_msgs.msg import Float64MultiArray


def tip_from_msg(msg: PointStamped) -> tuple[float, float]:
    """tracking/tip -> (depth x, deflection y) [m]; ValueError if not finite."""
    x, y = float(msg.point.x), float(msg.point.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f'tip has a non-finite coordinate (x={x}, y={y})')
    return x, y


def cutting_path_from_msg(msg: PoseArray) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """tracking/cutting_path -> (depths, CP) arrays [m] (None if empty); ValueError on NaN."""
    if not msg.poses:
        return None
    xy = np.array([(p.position.x, p.position.y) for p in msg.poses], dtype=float)
    if not np.all(np.isfinite(xy)):
        raise ValueError('cutting path contains NaN or infinite positions')
    return xy[:, 0].copy(), xy[:, 1].copy()



def plan_to_msg(depths_m: Sequence[float]) -> Float64MultiArray:
    """Rotation depths [m], ascending -> mpc/command."""
    msg = Float64MultiArray()
    msg.data = [float(d) for d in sorted(depths_m)]
    return msg
