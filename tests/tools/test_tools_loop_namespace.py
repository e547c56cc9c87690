"""
``replay --loop`` with fresh stamps into a live us_ingest, and the recorder in a namespace.

Issue 30: a looped bag repeated its stamps, so us_ingest refused 30 of 31 frames; with
``--namespace /lab1`` the recorder subscribed a dead ``/lab1/diagnostics``.
"""

import array
import os
from pathlib import Path
import signal
import subprocess
import sys

from helpers import spin_until
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image

from needle_common.conversions import stamp_to_ns
from needle_tools.bag import BagWriter, type_definition
from needle_tools.recorder import Recorder
from needle_tools.replay import LoopStamps

pytestmark = pytest.mark.node

N_FRAMES = 5


def _frame(k: int) -> bytes:
    img = Image(height=8, width=8, encoding='mono8', step=8)
    img.header.frame_id = 'us_probe'
    img.header.stamp.sec = 100
    img.header.stamp.nanosec = k * 100_000_000
    img.data = array.array('B', bytes([k]) * 64)
    return serialize_message(img)


def _frames_bag(path: Path) -> Path:
    w = BagWriter(path)
    w.open()
    msgdef, digest = type_definition('sensor_msgs/msg/Image')
    conn = w.add_connection('/us/image_raw', 'sensor_msgs/msg/Image', msgdef=msgdef,
                            rihs01=digest)
    for k in range(N_FRAMES):
        w.write(conn, 10**18 + k * 100_000_000, _frame(k))
    w.close()
    return path


def test_loop_stamps_follow_the_previous_pass() -> None:
    loop = LoopStamps()
    frames = [_frame(k) for k in range(N_FRAMES)]
    first = [loop.shift(f) for f in frames]
    loop.next_pass()
    second = [loop.shift(f) for f in frames]
    stamps = [stamp_to_ns(deserialize_message(d, Image).header.stamp) for d in first + second]
    assert first == frames  # the first pass as recorded
    assert stamps == sorted(set(stamps))  # strictly increasing over both passes
    # one mean interval (0.1 s) between the passes, the bag's own spacing kept
    assert stamps[N_FRAMES] - stamps[N_FRAMES - 1] == 100_000_000
    assert deserialize_message(second[2], Image).data.tobytes() == bytes([2]) * 64


def test_us_ingest_takes_every_looped_frame(ros_context, executor, tmp_path) -> None:
    from needle_tracking.us_ingest_node import UsIngestNode

    bag = _frames_bag(tmp_path / 'bag')
    ingest = UsIngestNode(context=ros_context)
    executor.add_node(ingest)
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.replay', str(bag), '--loop',
                             '--rate', '4', '--wait-for-subscribers', '30', '--no-progress'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ)
    try:
        # three passes: the first frame of each later pass was the one refused
        assert spin_until(executor, lambda: ingest.published + ingest.rejected >= 3 * N_FRAMES
                          or proc.poll() is not None, timeout=60.0)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert out.count('replayed /us/image_raw: 5') >= 2
    assert ingest.rejected == 0
    assert ingest.published >= 3 * N_FRAMES


def test_recorder_resolves_its_topics_in_the_namespace(ros_context, tmp_path) -> None:
    import rclpy

    node = rclpy.create_node('recorder_ns', context=ros_context)
    rec = Recorder(node, tmp_path / 'bag', contract=True, namespace='/lab1')
    try:
        subscribed = set(rec._subs)
        assert {'/lab1/us/image', '/lab1/robot/joint_states', '/lab1/tracking/tip',
                '/diagnostics', '/clock'} <= subscribed
        assert '/lab1/diagnostics' not in subscribed and '/lab1/clock' not in subscribed
        assert not any(t.startswith('/us/') for t in subscribed)
    finally:
        rec.close()
        node.destroy_node()
    node = rclpy.create_node('recorder_ns2', context=ros_context)
    rec = Recorder(node, tmp_path / 'bag2', contract=True, namespace='lab1',
                   topics=['us/image', '/diagnostics'])
    try:
        assert set(rec._subs) == {'/lab1/us/image', '/diagnostics'}
    finally:
        rec.close()
        node.destroy_node()
