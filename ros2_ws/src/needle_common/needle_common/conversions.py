"""
Message <-> numpy conversions of the topic contract: the one copy every package uses.

Every ``*_from_msg`` style parser raises ``ValueError`` naming what is wrong with a malformed
message, so a node can reject it with that reason and keep running.
"""

import math
from typing import Optional, Sequence

from geometry_msgs.msg import Pose, PoseArray
import numpy as np
from sensor_msgs.msg import JointState

from needle_common.contract import JOINTS


def path_to_pose_array(depth_m: Sequence[float], y_m: Sequence[float], frame_id: str,
                       stamp: object) -> PoseArray:
    """Sampled path (x = depth, y = deflection) as a PoseArray with identity orientations."""
    msg = PoseArray()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    for x, y in zip(depth_m, y_m):
        pose = Pose()
        pose.position.x = float(x)
        pose.position.y = float(y)
        pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def pose_array_to_path(msg: PoseArray) -> tuple[np.ndarray, np.ndarray]:
    """
    PoseArray -> (depths, deflections), validated.

    Raises
    ------
    ValueError : fewer than 2 poses, NaN/inf values, or depths not strictly increasing.
    """
    xs = np.array([p.position.x for p in msg.poses], dtype=float)
    ys = np.array([p.position.y for p in msg.poses], dtype=float)
    if xs.size < 2:
        raise ValueError(f'cutting path has {xs.size} poses, need at least 2')
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise ValueError('cutting path contains NaN or infinite coordinates')
    if np.any(np.diff(xs) <= 0):
        raise ValueError('cutting path depths (position.x) are not strictly increasing')
    return xs, ys


def joint_positions(msg: JointState, required: Sequence[str] = JOINTS
                    ) -> dict[str, tuple[float, float]]:
    """
    JointState -> {name: (position, velocity)} of the ``required`` joints, validated.

    The one robot/joint_states parser of every consumer: each asks for the joints it uses
    (default: all contract joints); a non-finite value of any contract joint in the message
    rejects the whole sample.  Velocities may be absent (then 0.0).

    Raises
    ------
    ValueError : a required joint missing, array lengths inconsistent, NaN/inf values.
    """
    names = list(msg.name)
    if len(msg.position) != len(names):
        raise ValueError(f'joint_states has {len(names)} names but {len(msg.position)} '
                         'positions')
    if len(msg.velocity) not in (0, len(names)):
        raise ValueError(f'joint_states has {len(names)} names but {len(msg.velocity)} '
                         'velocities')
    for j in required:
        if j not in names:
            raise ValueError(f'joint_states lacks joint {j!r} (has {names})')
    out = {}
    for i, j in enumerate(names):
        if j not in JOINTS:
            continue
        pos = float(msg.position[i])
        vel = float(msg.velocity[i]) if len(msg.velocity) else 0.0
        # any non-finite contract joint makes the whole sample corrupt, used or not
        if not (math.isfinite(pos) and math.isfinite(vel)):
            raise ValueError(f'joint_states {j} has a non-finite value ({pos}, {vel})')
        if j in required:
            out[j] = (pos, vel)
    return out


def plan_from_array(data: Sequence[float]) -> list[float]:
    """mpc/command payload -> sorted flip depths, validated (finite, non-negative)."""
    plan = [float(v) for v in data]
    for v in plan:
        if not math.isfinite(v) or v < 0:
            raise ValueError(f'mpc/command has an invalid rotation depth {v!r}')
    return sorted(plan)


def finite_point(x: float, y: float, z: float) -> Optional[str]:
    """Return None when all finite, else a reason string."""
    if not all(math.isfinite(v) for v in (x, y, z)):
        return f'point has non-finite coordinates ({x}, {y}, {z})'
    return None


def stamp_to_ns(stamp: object) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> object:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def all_finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for v in values)
