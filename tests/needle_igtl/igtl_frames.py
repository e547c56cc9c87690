"""
Shared by the needle_igtl tests: a short simulated recording, as a bag and as frames.

Frames of ``needle_tracking.synthetic`` (speckle, a needle disc with a comet tail, moving),
stamped at 32 Hz from ``T0_NS`` (stamps that pyigtl's float seconds carry exactly), the probe
at ``probe_mm(k)`` (2 mm/s from 5 mm, values exact in float32, as a TRANSFORM carries them).
"""

from pathlib import Path
from typing import Optional

import numpy as np

N_FRAMES = 30
PERIOD_NS = 31_250_000  # 32 Hz
T0_NS = 1_700_000_000 * 1_000_000_000
PIXEL_MM = 0.063


def stamp_ns(k: int) -> int:
    return T0_NS + k * PERIOD_NS


def stamp_s(k: int) -> float:
    """The stamp as float seconds, exact (what pyigtl's messages take)."""
    return T0_NS // 1_000_000_000 + k * (PERIOD_NS / 1e9)


def probe_mm(k: int) -> float:
    return 5.0 + k / 16.0  # 2 mm/s at 32 Hz


def frames(n: int = N_FRAMES, seed: int = 3) -> list[np.ndarray]:
    from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence

    seq = SyntheticSequence(SyntheticConfig(noise=0.7), seed=seed)
    return [seq.frame(k)[0] for k in range(n)]


def truths(n: int = N_FRAMES, seed: int = 3) -> list[tuple[float, float]]:
    from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence

    seq = SyntheticSequence(SyntheticConfig(noise=0.7), seed=seed)
    return [seq.position(k) for k in range(n)]


def write_bag(path: Path, imgs: list[np.ndarray],
              tips: Optional[dict[int, tuple[float, float, float]]] = None) -> Path:
    """A rosbag2 MCAP bag: /robot/joint_states then /us/image per frame (and /tracking/tip)."""
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from sensor_msgs.msg import JointState

    from needle_common.conversions import image_cdr, ns_to_stamp
    from needle_tools.bag import type_definition

    writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in (('/us/image', 'sensor_msgs/msg/Image'),
                       ('/robot/joint_states', 'sensor_msgs/msg/JointState'),
                       ('/tracking/tip', 'geometry_msgs/msg/PointStamped')):
        msgdef, digest = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)
    for k, img in enumerate(imgs):
        t = stamp_ns(k)
        js = JointState(name=['insertion', 'rotation', 'probe'],
                        position=[probe_mm(k) / 1000.0 + 0.001, 0.0, probe_mm(k) / 1000.0],
                        velocity=[0.002, 0.0, 0.002])
        js.header.stamp = ns_to_stamp(t)
        writer.write(conns['/robot/joint_states'], t, serialize_message(js))
        sec, nsec = divmod(t, 1_000_000_000)
        writer.write(conns['/us/image'], t + 1_000_000, image_cdr(img, sec, nsec, 'us_probe'))
        if tips and t in tips:
            tip = PointStamped()
            tip.header.stamp = ns_to_stamp(t)
            tip.header.frame_id = 'tissue'
            tip.point.x, tip.point.y, tip.point.z = tips[t]
            writer.write(conns['/tracking/tip'], t + 2_000_000, serialize_message(tip))
    writer.close()
    return path


def core_tips(imgs: list[np.ndarray]) -> dict[int, tuple[float, float, float]]:
    """The tracker's tips of the frames (its ROS-free core, the node's defaults, ROI 320 240)."""
    from needle_tracking.geometry import ImageGeometry
    from needle_tracking.tracker import NeedleTracker, TrackerConfig

    tracker = NeedleTracker(TrackerConfig(), init_uv=(320.0, 240.0))
    geometry = ImageGeometry()
    out = {}
    for k, img in enumerate(imgs):
        r = tracker.update(img)
        if r.ok:
            out[stamp_ns(k)] = geometry.to_tissue(r.u, r.v, probe_mm(k) / 1000.0)
    return out
