"""
Compressed and split bags (``needle_tools.bag.BagWriter``, the recorder's writer).

A split bag (1 s pieces) and a compressed bag are read independently by rosbags' AnyReader (the
whole bag through metadata.yaml) and by the ``mcap`` library (every file on its own), and by
the project's tools: BagReader, ``needle_bag info``, the tracking CLI, latency, replay; a
writer that stops without closing (a SIGKILLed recorder) leaves a split, compressed bag that
BagReader recovers and ``recover`` rewrites.
"""

import csv
import io
import os
from pathlib import Path
import subprocess
import sys

from mcap.reader import make_reader
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray
import yaml

from needle_tools.bag import BagReader, BagWriter, mcap_files, recover_bag, type_definition
from needle_tools.bag_cli import info_lines
from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence

pytestmark = pytest.mark.core

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000  # 10 frames/s
N = 40


def _frames() -> list:
    seq = SyntheticSequence(SyntheticConfig(noise=0.7), seed=5)
    return [seq.frame(k) for k in range(N)]


def _image(img: np.ndarray, ns: int) -> Image:
    msg = Image(height=img.shape[0], width=img.shape[1], encoding='mono8', step=img.shape[1])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
    msg.header.frame_id = 'us_probe'
    msg.data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
    return msg


def _write(path: Path, frames: list, close: bool = True, **kw: object) -> list[tuple]:
    """Frames on /us/image and a plan per frame on /mpc/command; return (topic, t, data)."""
    w = BagWriter(path, **kw)
    w.open()
    conns = {}
    for topic, typ in (('/us/image', 'sensor_msgs/msg/Image'),
                       ('/mpc/command', 'std_msgs/msg/Float64MultiArray')):
        msgdef, digest = type_definition(typ)
        conns[topic] = w.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)
    written = []
    for k, (img, _) in enumerate(frames):
        t = T0_NS + k * PERIOD_NS
        for topic, msg in (('/us/image', _image(img, t)),
                           ('/mpc/command', Float64MultiArray(data=[0.01 * k]))):
            data = serialize_message(msg)
            w.write(conns[topic], t, data)
            written.append((topic, t, data))
    if close:
        w.close()
    else:
        w.flush()  # what a killed recorder leaves: the last flushed chunk, no footer
    return written


WRITTEN: dict[str, list[tuple]] = {}


@pytest.fixture(scope='module')
def frames() -> list:
    return _frames()


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory, frames: list) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('bags')
    out = {'split': root / 'split', 'zstd': root / 'zstd', 'lz4': root / 'lz4',
           'none': root / 'none', 'bysize': root / 'bysize'}
    # (rclpy leaves CDR padding bytes unset: each bag is compared with what was written to it)
    WRITTEN['split'] = _write(out['split'], frames, max_bag_duration_s=1.0)  # zstd, 1 s pieces
    for c in ('zstd', 'lz4', 'none'):
        _write(out[c], frames, compression=c)
    _write(out['bysize'], frames, max_bag_size=2_000_000)
    return out


def _anyreader(path: Path) -> list[tuple]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _mcap_file(file: Path) -> tuple[list[tuple], set[str]]:
    """(topic, log time, data) of one MCAP file read alone, and its chunk compressions."""
    with file.open('rb') as f:
        reader = make_reader(f)
        msgs = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]
        comp = {c.compression for c in reader.get_summary().chunk_indexes}
    return msgs, comp


def test_a_split_bag_is_read_whole_by_anyreader_and_file_by_file_by_mcap(bags, frames):
    bag = bags['split']
    written = WRITTEN['split']
    files = mcap_files(bag)
    assert [f.name for f in files] == [f'split_{k}.mcap' for k in range(4)]
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == [f.name for f in files]
    assert [f['path'] for f in meta['files']] == [f.name for f in files]
    assert [f['message_count'] for f in meta['files']] == [20, 20, 20, 20]
    assert meta['message_count'] == 2 * N
    whole = _anyreader(bag)
    assert sorted(whole) == sorted(written)
    assert [t for _, t, _ in whole] == sorted(t for _, t, _ in written)  # in time order
    pieces = []
    for k, file in enumerate(files):
        msgs, comp = _mcap_file(file)
        assert comp == {'zstd'}
        # every piece on its own: 1 s of frames and plans, in its own time window
        assert {t for _, t, _ in msgs} == {T0_NS + (10 * k + j) * PERIOD_NS for j in range(10)}
        pieces += msgs
    assert sorted(pieces) == sorted(written)


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_a_compressed_bag_is_read_by_anyreader_and_by_mcap(bags, compression):
    bag = bags[compression]
    (file,) = mcap_files(bag)
    msgs, comp = _mcap_file(file)
    assert comp == ({''} if compression == 'none' else {compression})
    assert len(msgs) == 2 * N
    assert sorted(_anyreader(bag)) == sorted(msgs)
    lines = info_lines(BagReader(bag))
    want = 'none' if compression == 'none' else compression
    assert any(line.startswith(f'Compression:       {want} (') for line in lines)
    assert 'Storage id:        mcap' in lines


def test_compression_makes_the_bag_smaller_and_size_splits_it(bags):
    size = {c: mcap_files(bags[c])[0].stat().st_size for c in ('zstd', 'lz4', 'none')}
    assert size['zstd'] < 0.9 * size['none']  # (lz4 gains nothing on these noisy frames)
    files = mcap_files(bags['bysize'])
    assert len(files) >= 2
    assert all(f.stat().st_size < 2_000_000 + 2**21 for f in files)  # a chunk past the limit
    assert sum(len(_mcap_file(f)[0]) for f in files) == 2 * N


def test_info_lists_files_sizes_times_and_rates(bags):
    lines = info_lines(BagReader(bags['split']))
    assert lines[0].startswith('Files:             4, ')
    assert [line.split()[0] for line in lines[1:5]] == [f'split_{k}.mcap' for k in range(4)]
    assert 'Duration:          3.900 s' in lines
    assert any(line.startswith('Start:             2023-11-14 22:13:20.000 UTC')
               for line in lines)
    topic = next(line for line in lines if line.strip().startswith('/us/image'))
    assert topic.split()[2:] == ['40', '10.26', 'Hz']


def test_the_tools_read_split_and_compressed_bags(bags, frames):
    from needle_tools.latency import bag_latencies

    u0, v0 = frames[0][1]
    env = dict(os.environ)
    rows = {}
    for name in ('split', 'zstd', 'none'):
        out = subprocess.run([sys.executable, '-m', 'needle_tracking', 'track', str(bags[name]),
                              '--topic', '/us/image', '--roi', f'{u0:.1f}', f'{v0:.1f}'],
                             capture_output=True, text=True, timeout=120, env=env)
        assert out.returncode == 0, out.stderr
        rows[name] = list(csv.DictReader(io.StringIO(out.stdout)))
        assert len(rows[name]) == N
        bag_latencies(bags[name])  # reads it without error
    assert rows['split'] == rows['zstd'] == rows['none']  # the same tips from every storage


def test_an_unclosed_split_compressed_bag_is_recovered(tmp_path, frames):
    bag = tmp_path / 'killed'
    written = _write(bag, frames, close=False, max_bag_duration_s=1.0)
    assert not (bag / 'metadata.yaml').exists()
    reader = BagReader(bag)
    assert reader.info.truncated and reader.info.note.startswith('bag truncated: recovered 80')
    assert [(m.topic, m.log_time_ns, m.data) for m in reader.messages()] == written
    fixed = recover_bag(bag, tmp_path / 'fixed')
    assert fixed.message_count == 2 * N
    assert sorted(_anyreader(tmp_path / 'fixed')) == sorted(written)
    img = deserialize_message(written[0][2], Image)
    assert img.width == frames[0][0].shape[1]
