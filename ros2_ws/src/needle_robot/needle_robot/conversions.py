"""
Message <-> Python conversions of the robot_driver node (the only place touching msgs).

Every ``*_from_msg`` raises ``ValueError`` naming what is wrong with a malformed message.
"""

import math
from typing import Sequence

from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from needle_common.contract import JOINTS
from needle_robot.actuators import JointSample


def joint_state_to_msg(sample: JointSample, stamp: object) -> JointState:
    """JointSample -> sensor_msgs/JointState with joints insertion, rotation, probe."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(JOINTS)
    msg.position = [float(sample.insertion), float(sample.rotation), float(sample.probe)]
    msg.velocity = [float(sample.insertion_vel), float(sample.rotation_vel),
                    float(sample.probe_vel)]
    return msg


def plan_from_msg(data: Sequence[float]) -> list[float]:
    """Float64MultiArray.data -> planned rotation depths (m); ValueError if any is NaN/inf."""
    out = [float(v) for v in data]
    bad = [v for v in out if not math.isfinite(v)]
    if bad:
        raise ValueError(f'planned rotation depths contain {bad[0]}')
    return out


def flips_to_msg(depths_m: Sequence[float]) -> Float64MultiArray:
    """robot/flips: the executed flip depths (m, execution order), labelled 'flip_depth_m'."""
    msg = Float64MultiArray(data=[float(d) for d in depths_m])
    msg.layout.dim = [MultiArrayDimension(label='flip_depth_m', size=len(msg.data), stride=1)]
    return msg
