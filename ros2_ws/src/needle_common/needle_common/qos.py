"""QoS profiles of the topic contract, as named constants (docs/CONTRACT.md)."""

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

# Image and tip-estimate streams: newest data matters, a lost sample is not retransmitted.
SENSOR_QOS = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
)
# Robot state and commands: reliable, a short history.
STATE_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
# Latched-style plan and path topics: a late joiner gets the last value.
LATCHED_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)


def polled(profile: QoSProfile, depth: int = 100) -> QoSProfile:
    """
    ``profile`` with a history deep enough for a polled subscription (needle_common.executor).

    A polled subscription's messages wait in the middleware until the node drains them at its
    own tick, so its KEEP_LAST depth must hold a tick's worth at the fastest rate (100 covers
    30 Hz for 3 s).  Depth is a local setting: it does not affect QoS compatibility.
    """
    return QoSProfile(reliability=profile.reliability, durability=profile.durability,
                      history=HistoryPolicy.KEEP_LAST, depth=max(int(depth), profile.depth))
