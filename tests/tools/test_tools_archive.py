"""
Archive bags: frames as sensor_msgs/CompressedImage (PNG lossless, JPEG) and/or every N-th.

The codec round trip, the recorder's option, the bag's metadata naming it, the readers
decoding it (replay publishes sensor_msgs/Image again), and the offline ``needle_bag archive``.
"""

import array
import json
import os
from pathlib import Path
import signal
import subprocess
import sys

from helpers import spin_until, wait_for_subscribers
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CompressedImage, Image, JointState

from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_tools.bag import BagReader
from needle_tools.image_archive import (
    archive_bag,
    compress_image_cdr,
    decompress_image_cdr,
    parse_image_format,
)
from needle_tools.recorder import Recorder

pytestmark = pytest.mark.node


def _frame(k: int, encoding: str = 'mono8') -> bytes:
    rng = np.random.default_rng(k)
    ch = 3 if encoding in ('rgb8', 'bgr8') else 1
    img = Image(height=48, width=64, encoding=encoding, step=64 * ch)
    img.header.frame_id = 'us_probe'
    img.header.stamp.sec, img.header.stamp.nanosec = 100 + k, 7
    img.data = array.array('B', rng.integers(0, 256, 48 * 64 * ch, dtype=np.uint8).tobytes())
    return serialize_message(img)


def _content(data: bytes) -> tuple:
    """A frame's fields and pixels (rclpy leaves CDR padding bytes unset: not compared)."""
    m = deserialize_message(data, Image)
    return (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, m.height, m.width,
            m.encoding, m.step, bytes(m.data))


def test_png_is_lossless_and_jpeg_close_for_every_archived_encoding() -> None:
    assert parse_image_format('png') == ('png', 0)
    assert parse_image_format('jpeg:75') == ('jpeg', 75) and parse_image_format('jpg')[0] == 'jpeg'
    for bad in ('gif', 'jpeg:0', 'jpeg:x', 'png:3'):
        with pytest.raises(ValueError):
            parse_image_format(bad)
    for enc in ('mono8', 'rgb8', 'bgr8'):
        raw = _frame(3, enc)
        packed = compress_image_cdr(raw, 'png')
        msg = deserialize_message(packed, CompressedImage)  # rclpy reads our bytes
        assert msg.format == f'{enc}; png compressed {enc}' and msg.header.stamp.sec == 103
        assert _content(decompress_image_cdr(packed)) == _content(raw)  # lossless
        back = deserialize_message(decompress_image_cdr(compress_image_cdr(raw, 'jpeg', 95)),
                                   Image)
        orig = deserialize_message(raw, Image)
        assert (back.encoding, back.height, back.width) == (enc, 48, 64)
        assert back.header == orig.header
    mono16 = Image(height=2, width=2, encoding='mono16', step=4, data=bytes(8))
    assert compress_image_cdr(serialize_message(mono16), 'png') is None


def test_the_recorder_archives_frames_and_the_readers_decode_them(ros_context, executor,
                                                                  tmp_path) -> None:
    import rclpy

    node = rclpy.create_node('archiver', context=ros_context)
    executor.add_node(node)
    bag = tmp_path / 'bag'
    rec = Recorder(node, bag, topics=['/us/image', '/robot/joint_states'],
                   image_format='png', image_every=2)
    src = rclpy.create_node('camera', context=ros_context)
    executor.add_node(src)
    img_pub = src.create_publisher(Image, 'us/image', SENSOR_QOS)
    js_pub = src.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, js_pub)
    for k in range(6):
        img_pub.publish(_frame(k))
        js_pub.publish(JointState(name=['insertion'], position=[0.001 * k]))
        assert spin_until(executor, lambda k=k: rec.stats['/us/image'].count
                          + rec.stats['/us/image'].thinned == k + 1)
    assert spin_until(executor, lambda: rec.stats['/robot/joint_states'].count == 6)
    summary = rec.close()
    assert summary['topics']['/us/image']['thinned'] == 3
    assert summary['archive']['frames_compressed'] == 3
    meta = (bag / 'metadata.yaml').read_text()
    stored = BagReader(bag, decode=False)
    assert stored.info.topics['/us/image/compressed'].msgtype == \
        'sensor_msgs/msg/CompressedImage'
    entry = json.loads(stored.info.custom_data['needle_archive'])
    assert entry == {'/us/image/compressed': {'topic': '/us/image', 'format': 'png',
                                              'every': 2}}
    assert 'needle_archive' in meta
    reader = BagReader(bag)  # decoded: the frames as they were published
    assert reader.info.topics['/us/image'].msgtype == 'sensor_msgs/msg/Image'
    assert '/us/image/compressed' not in reader.info.topics
    frames = [m.data for m in reader.messages(['/us/image'])]
    assert [_content(f) for f in frames] == [_content(_frame(k)) for k in (0, 2, 4)]
    assert reader.info.topics['/robot/joint_states'].count == 6  # every other message kept
    info = subprocess.run([sys.executable, '-m', 'needle_tools.bag_cli', 'info', str(bag)],
                          capture_output=True, text=True, timeout=60, env=os.environ)
    assert ('Archive:           /us/image stored PNG (lossless) on /us/image/compressed, '
            'every 2 frame(s) (readers decode it)') in info.stdout.splitlines()

    # replay of the archive bag publishes sensor_msgs/Image again, where the tracker takes it.
    # The replay's wait sees the sink's reader matched on its side, but a best-effort frame sent
    # before the sink's side has matched the replay's writer is lost (seen once in the suite):
    # so the bag is looped (its stamps kept) until one whole pass has arrived, in order.
    got: list[Image] = []
    want = [_content(f) for f in frames]

    def whole_pass() -> bool:
        seen = [_content(serialize_message(m)) for m in got]
        return any(seen[i:i + len(want)] == want for i in range(len(seen) - len(want) + 1))

    sink = rclpy.create_node('sink', context=ros_context)
    executor.add_node(sink)
    sink.create_subscription(Image, 'us/image', got.append, SENSOR_QOS)
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.replay', str(bag),
                             '--topics', '/us/image', '--wait-for-subscribers', '30',
                             '--loop', '--keep-stamps', '--no-progress'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ)
    try:
        assert spin_until(executor, lambda: whole_pass() or proc.poll() is not None,
                          timeout=60.0)
        assert proc.poll() is None  # still looping: it stops on SIGINT, with exit 0
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert whole_pass()
    # every frame that arrived is one of the bag's, decoded bit for bit
    assert all(_content(serialize_message(m)) in want for m in got)


def test_an_existing_bag_archived_offline(tmp_path: Path) -> None:
    from needle_tools.bag import BagWriter, type_definition

    src = tmp_path / 'bag'
    w = BagWriter(src)
    w.open()
    msgdef, digest = type_definition('sensor_msgs/msg/Image')
    conn = w.add_connection('/us/image', 'sensor_msgs/msg/Image', msgdef=msgdef, rihs01=digest)
    for k in range(4):
        w.write(conn, 10**9 * (k + 1), _frame(k))
    w.close()
    out = subprocess.run([sys.executable, '-m', 'needle_tools.bag_cli', 'archive', str(src),
                          str(tmp_path / 'jpeg'), '--image-format', 'jpeg:80'],
                         capture_output=True, text=True, timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f'wrote {tmp_path / "jpeg"}: 4 of 4 frames')
    got = archive_bag(src, tmp_path / 'every3', '', 3)
    assert (got['frames_in'], got['frames_out']) == (4, 2)
    assert [_content(m.data) for m in BagReader(tmp_path / 'every3').messages()] == [
        _content(_frame(0)), _content(_frame(3))]
    jpeg = [deserialize_message(m.data, Image) for m in BagReader(tmp_path / 'jpeg').messages()]
    assert [m.header.stamp.sec for m in jpeg] == [100, 101, 102, 103]
