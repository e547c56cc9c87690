"""
Recorder (readiness, unseen counts), bag reading with truncation recovery, replay, unknown types.

The tools run as ``python -m needle_bringup.<module>`` (bag_cli, replay, latency).
"""

import array
import json
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys
import time

from geometry_msgs.msg import PointStamped
from helpers import spin_until, wait_for_subscribers
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Bool

from needle_common.contract import CONTRACT_TOPICS
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_tools.bag import BagReader, recover_bag, resolve_msg_class
from needle_tools.recorder import format_matches, format_summary, Recorder, write_ready_file

pytestmark = pytest.mark.graph

ROOT = Path(__file__).resolve().parents[2]


def _image(k: int, width: int = 640, height: int = 480) -> Image:
    img = Image(height=height, width=width, encoding='mono8', step=width)
    img.header.frame_id = 'us_probe'
    img.header.stamp.sec = k
    img.data = array.array('B', bytes([k % 256]) * (width * height))
    return img


def _tip(k: int) -> PointStamped:
    msg = PointStamped()
    msg.header.frame_id = 'tissue'
    msg.header.stamp.sec = k
    msg.point.x = 0.001 * k
    msg.point.y = 0.0002 * k
    return msg


def _write_rosbags_bag(path: Path, n_images: int = 12, n_tips: int = 10,
                       period_ns: int = 100_000_000) -> list[tuple[str, int, bytes]]:
    """Write a bag with the rosbags Writer (no ROS graph); return (topic, t, data) in order."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from needle_tools.bag import type_definition

    written = []
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in (('/us/image', 'sensor_msgs/msg/Image'),
                       ('/tracking/tip', 'geometry_msgs/msg/PointStamped')):
        msgdef, digest = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)
    t0 = 1_700_000_000_000_000_000
    for k in range(max(n_images, n_tips)):
        t = t0 + k * period_ns
        if k < n_images:
            data = serialize_message(_image(k))
            writer.write(conns['/us/image'], t, data)
            written.append(('/us/image', t, data))
        if k < n_tips:
            data = serialize_message(_tip(k))
            writer.write(conns['/tracking/tip'], t + 1000, data)
            written.append(('/tracking/tip', t + 1000, data))
    writer.close()
    return written


def test_recorder_records_topics_and_bag_reads_back(ros_context, executor, tmp_path):
    import rclpy
    from rosbags.highlevel import AnyReader

    rec_node = rclpy.create_node('test_recorder', context=ros_context)
    pub_node = rclpy.create_node('test_publisher', context=ros_context)
    executor.add_node(rec_node)
    executor.add_node(pub_node)
    pubs = {
        '/us/image': pub_node.create_publisher(Image, 'us/image', SENSOR_QOS),
        '/tracking/tip': pub_node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS),
        '/robot/joint_states': pub_node.create_publisher(JointState, 'robot/joint_states',
                                                         STATE_QOS),
    }
    bag = tmp_path / 'bag'
    recorder = Recorder(rec_node, bag, topics=list(pubs), poll_s=0.1, chunk_interval_s=0.2)
    for pub in pubs.values():
        assert wait_for_subscribers(executor, pub)
    n = 6
    for k in range(n):
        msgs = {'/us/image': _image(k), '/tracking/tip': _tip(k),
                '/robot/joint_states': JointState(name=['insertion'], position=[0.001 * k])}
        for topic, msg in msgs.items():
            pubs[topic].publish(msg)
            # wait for this one to be recorded: exact counts without relying on timing
            assert spin_until(executor, lambda t=topic, c=k + 1: recorder.stats[t].count == c)
    summary = recorder.close()
    assert summary['writer_error'] is None
    assert summary['messages'] == 3 * n
    assert summary['dropped_queue'] == 0
    assert (bag / 'metadata.yaml').exists()
    with AnyReader([bag]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {'/us/image': 'sensor_msgs/msg/Image',
                         '/tracking/tip': 'geometry_msgs/msg/PointStamped',
                         '/robot/joint_states': 'sensor_msgs/msg/JointState'}
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {t: n for t in pubs}
        images = [deserialize_message(bytes(raw), Image) for c, _, raw in
                  reader.messages([c for c in reader.connections if c.topic == '/us/image'])]
    assert [im.header.stamp.sec for im in images] == list(range(n))
    assert images[3].width == 640 and images[3].data[0] == 3


def test_recorder_keeps_raw_frames_only_where_they_differ(ros_context, executor, tmp_path):
    """Raw mono8 frames equal to the normalised ones are dropped; rgb8 raw frames are kept."""
    import rclpy
    from rosbags.highlevel import AnyReader

    rec_node = rclpy.create_node('test_recorder', context=ros_context)
    pub_node = rclpy.create_node('test_publisher', context=ros_context)
    executor.add_node(rec_node)
    executor.add_node(pub_node)
    raw_pub = pub_node.create_publisher(Image, 'us/image_raw', SENSOR_QOS)
    norm_pub = pub_node.create_publisher(Image, 'us/image', SENSOR_QOS)
    bag = tmp_path / 'bag'
    recorder = Recorder(rec_node, bag, topics=['/us/image_raw', '/us/image'], poll_s=0.1,
                        dedupe_raw=('/us/image_raw', '/us/image'))
    for pub in (raw_pub, norm_pub):
        assert wait_for_subscribers(executor, pub)
    for k in range(6):
        norm = _image(k, width=64, height=48)
        raw = norm
        if k >= 4:  # another encoding: the raw frame differs from the normalised one
            raw = Image(header=norm.header, height=48, width=64, encoding='rgb8', step=192)
            raw.data = array.array('B', bytes([k]) * (64 * 48 * 3))
        n = recorder.received
        raw_pub.publish(raw)
        assert spin_until(executor, lambda m=n: recorder.received == m + 1)
        norm_pub.publish(norm)
        assert spin_until(executor, lambda c=k + 1: recorder.stats['/us/image'].count == c)
    summary = recorder.close()
    assert summary['topics']['/us/image_raw']['count'] == 2
    assert summary['topics']['/us/image_raw']['deduplicated'] == 4
    with AnyReader([bag]) as reader:
        raws = [deserialize_message(bytes(d), Image) for c, _, d in reader.messages(
            [c for c in reader.connections if c.topic == '/us/image_raw'])]
        assert sum(c.msgcount for c in reader.connections if c.topic == '/us/image') == 6
    assert [(m.header.stamp.sec, m.encoding) for m in raws] == [(4, 'rgb8'), (5, 'rgb8')]


def test_image_content_ignores_the_cdr_padding():
    from needle_tools.recorder import image_content

    a = bytearray(serialize_message(_image(3, width=8, height=2)))
    b = bytearray(a)
    # the padding bytes (rclpy leaves them unset): 3 after frame_id 'us_probe', 1 after
    # is_bigendian (offsets from the 4-byte encapsulation header)
    b[25:28] = b'\xff\xfe\xfd'
    b[47] = 0xfc
    assert a != b and image_content(bytes(a)) == image_content(bytes(b))
    assert image_content(bytes(a))[:5] == (2, 8, b'mono8\x00', 0, 8)
    assert image_content(bytes(a))[5] == bytes([3]) * 16
    assert image_content(b'\x00\x01\x00\x00') is None


def test_recorder_reports_the_contract_publishers_it_has_matched(ros_context, executor,
                                                                 tmp_path):
    """The readiness handshake: a report on start and whenever the matched publishers change."""
    import rclpy

    rec_node = rclpy.create_node('test_ready_recorder', context=ros_context)
    pub_node = rclpy.create_node('test_ready_publisher', context=ros_context)
    executor.add_node(rec_node)
    executor.add_node(pub_node)
    reports: list[dict[str, tuple[int, int]]] = []
    recorder = Recorder(rec_node, tmp_path / 'bag', contract=True, exclude='^/us/',
                        on_matches=reports.append, match_period_s=0.05)
    try:
        # at once, every contract topic but the excluded ones
        assert reports
        assert set(reports[0]) == {t for t in CONTRACT_TOPICS if not t.startswith('/us/')}
        assert format_matches(reports[0]) == 'recorder: ready: matched 0/0 contract topics'
        pub = pub_node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS)
        assert spin_until(executor, lambda: reports[-1]['/tracking/tip'] == (1, 1))
        assert pub.get_subscription_count() == 1
        line = format_matches(reports[-1])
        assert line == 'recorder: ready: matched 1/1 contract topics (/tracking/tip 1/1)'
        # a publisher the graph shows but the subscription has not matched: not ready
        waiting = dict(reports[-1], **{'/robot/status': (0, 1)})
        assert format_matches(waiting) == ('recorder: matching: matched 1/2 contract topics '
                                           '(/robot/status 0/1, /tracking/tip 1/1)')
        write_ready_file(tmp_path / 'ready.json', waiting)
        data = json.loads((tmp_path / 'ready.json').read_text())
        assert data['ready'] is False
        assert data['topics']['/robot/status'] == {'matched': 0, 'in_graph': 1}
        n = len(reports)
        pub_node.destroy_publisher(pub)  # the publisher leaves: reported too
        assert spin_until(executor, lambda: reports[-1]['/tracking/tip'] == (0, 0))
        assert len(reports) > n
    finally:
        recorder.close()


@pytest.fixture
def other_node(ros_domain_id):
    """A node in a second context: its own DDS participant, as another process would have."""
    from conftest import close_context
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    node = rclpy.create_node('audit_other_process', context=ctx)
    try:
        yield node
    finally:
        node.destroy_node()
        close_context(ctx)


def _stops_from_bag(bag: Path) -> list[bool]:
    return [deserialize_message(m.data, Bool).data
            for m in BagReader(bag).messages(['/robot/stop'])]


def _stop(k: int) -> Bool:
    return Bool(data=k % 3 == 0)


def test_recorder_counts_the_stops_it_could_not_have_seen(ros_context, executor, other_node,
                                                          tmp_path):
    """
    Issue 16 (6): a publisher appears mid-run and publishes 204 robot/stop messages at once.

    main's recorder subscribed at its next 0.5 s graph poll, kept 100 of the burst that
    followed (its queue depth) and reported lost 0.  Now: the first 100, published before the
    recorder could have subscribed, are reported unseen from the sequence numbers, and the 104
    published once its subscription has matched are all in the bag.
    """
    import rclpy

    rec_node = rclpy.create_node('audit_recorder', context=ros_context)
    executor.add_node(rec_node)
    bag = tmp_path / 'bag'
    recorder = Recorder(rec_node, bag, chunk_interval_s=0.2)  # topics discovered, no contract
    try:
        pub = other_node.create_publisher(Bool, 'robot/stop', STATE_QOS)
        for k in range(100):  # the recorder's executor has not run: it cannot have subscribed
            pub.publish(_stop(k))
        assert '/robot/stop' not in recorder.stats
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1 and (
            '/robot/stop' in recorder.stats
            and recorder.stats['/robot/stop'].publishers_matched == 1), timeout=30.0)
        for k in range(100, 204):  # at once; the recorder does not spin meanwhile
            pub.publish(_stop(k))
        assert spin_until(executor, lambda: recorder.stats['/robot/stop'].count == 104,
                          timeout=30.0), recorder.stats['/robot/stop']
    finally:
        summary = recorder.close()
    st = summary['topics']['/robot/stop']
    assert (st['count'], st['unseen'], st['unseen_exact']) == (104, 100, True), st
    assert (st['dropped_queue'], st['lost_in_transport']) == (0, 0)
    assert st['count'] + st['unseen'] == 204
    assert _stops_from_bag(bag) == [_stop(k).data for k in range(100, 204)]
    text = format_summary(summary)
    assert re.search(r'^  /robot/stop +std_msgs/msg/Bool +104 dropped 0 lost 0 unseen 100 '
                     r'publishers matched 1 of 1$', text, re.M), text
    # /rosout and /parameter_events: publishers, nothing received, so the total is a bound
    assert 'lost in transport 0, unseen >= 100 (published, never received' in text
    assert re.search(r'^  /rosout .* 0 dropped 0 lost 0 unseen unknown .*\(nothing received: '
                     r'what its publishers sent is unknown\)$', text, re.M), text


def test_recorder_records_every_stop_of_a_publisher_it_has_matched(ros_context, executor,
                                                                   other_node, tmp_path):
    """
    The handshake case: robot/stop subscribed at start (contract, RELIABLE VOLATILE).

    A publisher that waits for the match, then publishes 204 at once: every one is in the bag,
    none unseen (main's depth-100 subscription kept the last 100 and reported lost 0).
    """
    import rclpy

    rec_node = rclpy.create_node('audit_recorder', context=ros_context)
    executor.add_node(rec_node)
    bag = tmp_path / 'bag'
    recorder = Recorder(rec_node, bag, contract=True, exclude='^/us/', chunk_interval_s=0.2)
    try:
        pub = other_node.create_publisher(Bool, 'robot/stop', STATE_QOS)
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1 and (
            recorder.contract_matches()['/robot/stop'] == (1, 1)), timeout=30.0)
        for k in range(204):
            pub.publish(_stop(k))
        assert spin_until(executor, lambda: recorder.stats['/robot/stop'].count == 204,
                          timeout=30.0), recorder.stats['/robot/stop']
    finally:
        summary = recorder.close()
    st = summary['topics']['/robot/stop']
    assert (st['count'], st['unseen'], st['unseen_exact']) == (204, 0, True), st
    assert st['dropped_queue'] == 0
    assert _stops_from_bag(bag) == [_stop(k).data for k in range(204)]


def test_recorder_process_reports_unseen_stops_of_a_late_publisher(ros_context, executor,
                                                                   tmp_path):
    """
    The issue's case through ``needle_bag record --contract`` (a process, as the launcher runs it).

    A publisher appears once the recorder is ready and publishes 100 robot/stop at once (most
    before the recorder's process has matched it), then, matched, 104 more: the stats account
    for all 204 (recorded + unseen), exactly.
    """
    import rclpy
    from rclpy.duration import Duration

    bag = tmp_path / 'bag'
    ready = tmp_path / 'ready.json'
    stats = tmp_path / 'stats.json'
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.bag_cli', 'record', str(bag),
                             '--contract', '--exclude', '^/us/', '--ready-file', str(ready),
                             '--stats', str(stats)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=os.environ)
    try:
        node = rclpy.create_node('late_stop_publisher', context=ros_context)
        executor.add_node(node)
        assert spin_until(executor, ready.exists, timeout=30.0)
        pub = node.create_publisher(Bool, 'robot/stop', STATE_QOS)
        before_match = 0
        for k in range(100):
            pub.publish(_stop(k))
            before_match += pub.get_subscription_count() == 0  # no reader when it was sent

        def matched() -> bool:
            topics = json.loads(ready.read_text())['topics']
            return topics['/robot/stop']['matched'] == 1 and pub.get_subscription_count() == 1

        assert spin_until(executor, matched, timeout=30.0)
        for k in range(100, 204):
            pub.publish(_stop(k))
        assert pub.wait_for_all_acked(Duration(seconds=20))
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    st = json.loads(stats.read_text())['topics']['/robot/stop']
    assert st['count'] + st['unseen'] == 204, (st, out)
    assert st['unseen_exact'], st
    assert st['count'] >= 104 and st['unseen'] >= before_match, (st, before_match)
    assert len(_stops_from_bag(bag)) == st['count']
    assert re.search(rf'^  /robot/stop .* {st["count"]} dropped 0 lost \d+ unseen '
                     rf'{st["unseen"]} ', out, re.M), out


@pytest.mark.parametrize('fraction', [0.03, 0.3, 0.62, 0.999])
def test_truncated_bag_recovers_complete_prefix(tmp_path, fraction):
    full = tmp_path / 'full'
    written = _write_rosbags_bag(full)
    mcap = next(full.glob('*.mcap'))
    size = mcap.stat().st_size
    cut = tmp_path / 'cut'
    cut.mkdir()
    with mcap.open('rb') as f:
        (cut / 'cut.mcap').write_bytes(f.read(int(size * fraction)))
    reader = BagReader(cut)
    assert reader.info.truncated
    assert reader.info.note.startswith('bag truncated: recovered')
    got = [(m.topic, m.log_time_ns, m.data) for m in reader.messages()]
    assert reader.info.message_count == len(got)
    assert len(got) < len(written)
    # what is recovered is exactly a prefix (per topic) of what was written, intact
    for topic in ('/us/image', '/tracking/tip'):
        mine = [g for g in got if g[0] == topic]
        assert mine == [w for w in written if w[0] == topic][:len(mine)]
    if fraction > 0.5:
        assert len(got) > 0
        assert deserialize_message(got[-1][2], resolve_msg_class(
            reader.info.topics[got[-1][0]].msgtype)) is not None


def test_complete_bag_and_recover_rewrite(tmp_path):
    full = tmp_path / 'full'
    written = _write_rosbags_bag(full, n_images=3, n_tips=3)
    reader = BagReader(full)
    assert not reader.info.truncated
    assert [(m.topic, m.log_time_ns, m.data) for m in reader.messages()] == written
    # cut, then rewrite into a complete bag with metadata.yaml
    cut = tmp_path / 'cut'
    cut.mkdir()
    data = next(full.glob('*.mcap')).read_bytes()
    (cut / 'cut.mcap').write_bytes(data[:len(data) - 200])
    info = recover_bag(cut, tmp_path / 'fixed')
    fixed = BagReader(tmp_path / 'fixed')
    assert not fixed.info.truncated
    assert fixed.info.message_count == info.message_count
    assert fixed.info.message_count > 0


@pytest.mark.parametrize('split', [False, True])
def test_recorder_process_sigkill_leaves_readable_bag(ros_context, executor, tmp_path, split):
    """SIGKILL the (zstd, optionally split) recorder mid-run: the bag is recovered."""
    import rclpy

    bag = tmp_path / 'bag'
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.bag_cli', 'record', str(bag),
                             '--chunk-interval', '0.2', '--topics', '/robot/joint_states']
                            + (['--max-bag-duration', '0.3'] if split else []),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=os.environ)
    try:
        node = rclpy.create_node('sigkill_pub', context=ros_context)
        executor.add_node(node)
        pub = node.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
        assert wait_for_subscribers(executor, pub, timeout=20.0)
        for k in range(30):
            pub.publish(JointState(name=['insertion'], position=[0.001 * k]))
            spin_until(executor, lambda: False, timeout=0.02)
        # the chunk interval is 0.2 s: wait until the file holds a complete chunk
        mcap = bag / 'bag_0.mcap'
        assert spin_until(executor, lambda: mcap.exists() and mcap.stat().st_size > 600,
                          timeout=10.0)
        spin_until(executor, lambda: False, timeout=0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    assert not (bag / 'metadata.yaml').exists()
    reader = BagReader(bag)
    assert reader.info.truncated
    msgs = list(reader.messages())
    assert len(msgs) >= 1
    positions = [deserialize_message(m.data, JointState).position[0] for m in msgs]
    assert positions == pytest.approx([0.001 * k for k in range(len(positions))])
    out = subprocess.run([sys.executable, '-m', 'needle_tools.replay', str(bag)],
                         capture_output=True, text=True, timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert f'bag truncated: recovered {len(msgs)} messages' in out.stdout
    if split:  # 30 samples 20+ ms apart, pieces of 0.3 s: the closed pieces are complete
        assert len(list(bag.glob('bag_*.mcap'))) >= 2
        assert reader.info.note.count('.mcap') >= 3  # the cut file and the list of files


def test_recorder_process_splits_and_compresses(ros_context, executor, tmp_path):
    """A zstd recorder split every 0.3 s, stopped by SIGINT: every piece complete, listed."""
    from mcap.reader import make_reader
    import rclpy
    from rclpy.duration import Duration
    import yaml

    bag = tmp_path / 'bag'
    proc = subprocess.Popen([sys.executable, '-m', 'needle_tools.bag_cli', 'record', str(bag),
                             '--topics', '/robot/joint_states', '--max-bag-duration', '0.3',
                             '--compression', 'zstd'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=os.environ)
    try:
        node = rclpy.create_node('split_pub', context=ros_context)
        executor.add_node(node)
        pub = node.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
        assert wait_for_subscribers(executor, pub, timeout=20.0)
        for k in range(30):
            pub.publish(JointState(name=['insertion'], position=[0.001 * k]))
            spin_until(executor, lambda: False, timeout=0.03)
        assert pub.wait_for_all_acked(Duration(seconds=20))
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    files = meta['relative_file_paths']
    assert len(files) >= 2 and sorted(p.name for p in bag.glob('*.mcap')) == sorted(files)
    positions = []
    for name in files:  # each piece alone, with the mcap library
        with (bag / name).open('rb') as f:
            reader = make_reader(f)
            assert {c.compression for c in reader.get_summary().chunk_indexes} == {'zstd'}
            positions += [deserialize_message(m.data, JointState).position[0]
                          for _, _, m in reader.iter_messages()]
    assert positions == pytest.approx([0.001 * k for k in range(30)])
    summary = json.loads((tmp_path / 'bag_recorder.json').read_text())
    assert summary['compression'] == 'zstd' and summary['files'] == files


def test_replay_timing_and_remap_into_subscriber(ros_context, executor, tmp_path):
    import rclpy

    bag = tmp_path / 'bag'
    _write_rosbags_bag(bag, n_images=0, n_tips=10, period_ns=100_000_000)
    node = rclpy.create_node('replay_sink', context=ros_context)
    executor.add_node(node)
    got: list[tuple[float, PointStamped]] = []
    node.create_subscription(PointStamped, 'replayed/tip',
                             lambda m: got.append((time.monotonic(), m)), STATE_QOS)
    proc = subprocess.Popen(
        [sys.executable, '-m', 'needle_tools.replay', str(bag), '--rate', '2',
         '--topics', '/tracking/tip', '--remap', '/tracking/tip:=/replayed/tip',
         '--wait-for-subscribers', '20'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ)
    try:
        assert spin_until(executor, lambda: len(got) == 10, timeout=40.0)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read()
    assert 'replayed /replayed/tip: 10' in out
    assert [m.point.x for _, m in got] == pytest.approx([0.001 * k for k in range(10)])
    assert got[4][1].header.frame_id == 'tissue'
    gaps = sorted(b[0] - a[0] for a, b in zip(got[:-1], got[1:]))
    # recorded 0.1 s apart, played at rate 2: about 0.05 s apart (loose bounds, no speed claim)
    assert 0.02 < gaps[len(gaps) // 2] < 0.15


def test_replay_start_offset_duration_clock_and_progress(ros_context, executor, tmp_path):
    """Tips 0.1 s apart: --start-offset 0.3 --duration 0.45 plays tips 3..7, with /clock."""
    import rclpy
    from rosgraph_msgs.msg import Clock

    from needle_common.conversions import stamp_to_ns

    bag = tmp_path / 'bag'
    written = _write_rosbags_bag(bag, n_images=0, n_tips=10, period_ns=100_000_000)
    t0 = written[0][1]
    node = rclpy.create_node('replay_sink', context=ros_context)
    executor.add_node(node)
    got: list[PointStamped] = []
    clock: list[int] = []
    node.create_subscription(PointStamped, 'tracking/tip', got.append, STATE_QOS)
    node.create_subscription(Clock, '/clock', lambda m: clock.append(stamp_to_ns(m.clock)), 10)
    proc = subprocess.Popen(
        [sys.executable, '-m', 'needle_tools.replay', str(bag), '--start-offset', '0.3',
         '--duration', '0.45', '--clock', '50', '--wait-for-subscribers', '20'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ)
    try:
        assert spin_until(executor, lambda: proc.poll() is not None, timeout=40.0)
        assert spin_until(executor, lambda: len(got) == 5, timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert 'replayed /tracking/tip: 5' in out
    assert [m.point.x for m in got] == pytest.approx([0.001 * k for k in range(3, 8)])
    assert clock and all(t0 + 300_000_000 <= t <= t0 + 760_000_000 for t in clock)
    assert clock == sorted(clock)
    assert err.strip().splitlines()[-1] == 'replay:     0.45 / 0.45 s (100.0 %), 5 messages'


def test_replay_says_unknown_type(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg('float64 level\nstring label', 'fake_msgs/msg/Thing'))
    Thing = store.types['fake_msgs/msg/Thing']
    bag = tmp_path / 'bag'
    with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/thing', 'fake_msgs/msg/Thing', typestore=store)
        for k in range(3):
            writer.write(conn, 1000 + k, store.serialize_cdr(Thing(level=k, label='x'),
                                                             'fake_msgs/msg/Thing'))
    assert resolve_msg_class('fake_msgs/msg/Thing') is None
    out = subprocess.run([sys.executable, '-m', 'needle_tools.replay', str(bag)],
                         capture_output=True, text=True, timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert 'type fake_msgs/msg/Thing unknown' in out.stdout
    assert 'topic /thing skipped (3 messages)' in out.stdout
    info = subprocess.run([sys.executable, '-m', 'needle_tools.bag_cli', 'info', str(bag)],
                          capture_output=True, text=True, timeout=60)
    assert '(type unknown here)' in info.stdout
    shutil.rmtree(bag)


def test_latency_figures_from_bag(tmp_path):
    """Tips received 20 ms after their frame stamp, commands 50 ms after: p50s match."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from std_msgs.msg import Float64, Float64MultiArray

    from needle_tools.bag import type_definition
    from needle_tools.latency import bag_latencies

    bag = tmp_path / 'bag'
    writer = Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    tip_def = type_definition('geometry_msgs/msg/PointStamped')
    tip_c = writer.add_connection('/tracking/tip', 'geometry_msgs/msg/PointStamped',
                                  msgdef=tip_def[0], rihs01=tip_def[1])
    cmd_def = type_definition('std_msgs/msg/Float64MultiArray')
    cmd_c = writer.add_connection('/mpc/command', 'std_msgs/msg/Float64MultiArray',
                                  msgdef=cmd_def[0], rihs01=cmd_def[1])
    time_def = type_definition('std_msgs/msg/Float64')
    time_c = writer.add_connection('/mpc/solve_time', 'std_msgs/msg/Float64',
                                   msgdef=time_def[0], rihs01=time_def[1])
    t0 = 1_700_000_000 * 10**9
    for k in range(20):
        stamp = t0 + k * 100_000_000
        tip = _tip(0)
        tip.header.stamp.sec, tip.header.stamp.nanosec = divmod(stamp, 10**9)
        writer.write(tip_c, stamp + 20_000_000, serialize_message(tip))
        if k % 2 == 0:
            writer.write(cmd_c, stamp + 50_000_000,
                         serialize_message(Float64MultiArray(data=[0.05])))
            writer.write(time_c, stamp + 50_000_000,
                         serialize_message(Float64(data=0.004 + 0.001 * (k // 2))))
    writer.close()
    res = bag_latencies(str(bag))
    assert res['note'] == '' and res['rate'] == 1.0
    assert res['tip_s'] == pytest.approx([0.02] * 20)
    # the first command after each tip: 30 ms later for even frames, 130 ms for odd ones (the
    # next command comes with the next even frame), none after the last tip
    assert res['next_decision_s'] == pytest.approx([0.05, 0.15] * 9 + [0.05])
    assert res['decision_age_s'] == pytest.approx([0.05] * 10)
    assert res['solve_s'] == pytest.approx([0.004 + 0.001 * k for k in range(10)])
    out = subprocess.run([sys.executable, '-m', 'needle_tools.latency', str(bag)],
                         capture_output=True, text=True, timeout=60)
    assert 'frame stamp -> tip estimate: n 20, p50 20.0 ms, p95 20.0 ms' in out.stdout
    assert 'frame stamp -> next decision: n 19, p50 50.0 ms' in out.stdout
    assert 'decision age (newest tip): n 10, p50 50.0 ms' in out.stdout
    assert 'decision compute (mpc/solve_time): n 10, p50 8.5 ms, p95 12.6 ms, max 13.0 ms' \
        in out.stdout


def test_latency_in_sim_time_maps_stamps_through_clock(tmp_path):
    """A 2x run: sim stamps -> wall through the recorded /clock; tips 20 ms (wall) late."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosgraph_msgs.msg import Clock

    from needle_tools.bag import type_definition
    from needle_tools.latency import bag_latencies

    bag = tmp_path / 'bag'
    writer = Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in (('/tracking/tip', 'geometry_msgs/msg/PointStamped'),
                       ('/clock', 'rosgraph_msgs/msg/Clock')):
        d = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=d[0], rihs01=d[1])
    t0 = 1_700_000_000 * 10**9
    for k in range(300):  # /clock every 10 ms wall, sim time twice as fast, from sim 0
        wall = t0 + k * 10_000_000
        c = Clock()
        c.clock.sec, c.clock.nanosec = divmod(2 * k * 10_000_000, 10**9)
        writer.write(conns['/clock'], wall, serialize_message(c))
    for k in range(1, 20):
        sim = k * 250_000_000  # sim stamp; its wall time is t0 + sim / 2
        tip = _tip(0)
        tip.header.stamp.sec, tip.header.stamp.nanosec = divmod(sim, 10**9)
        writer.write(conns['/tracking/tip'], t0 + sim // 2 + 20_000_000, serialize_message(tip))
    writer.close()
    res = bag_latencies(str(bag))
    assert res['rate'] == pytest.approx(2.0)
    assert res['tip_s'] == pytest.approx([0.02] * 19)
    out = subprocess.run([sys.executable, '-m', 'needle_tools.latency', str(bag)],
                         capture_output=True, text=True, timeout=60)
    assert ('frame stamp -> tip estimate: n 19, p50 20.0 ms, p95 20.0 ms, max 20.0 ms wall '
            '(sim: p50 40.0 ms, p95 40.0 ms)') in out.stdout
