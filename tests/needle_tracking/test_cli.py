"""The acceptance interface: ``python -m needle_tracking track BAG --topic T --roi U V``."""

import csv
import io
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence
from needle_tracking.tracker import NeedleTracker, TrackerConfig

pytestmark = pytest.mark.core

TS = get_typestore(Stores.ROS2_JAZZY)
IMAGE = 'sensor_msgs/msg/Image'
N_FRAMES = 24
T0_NS = 1_700_000_000_000_000_000


def _image(img: np.ndarray, ns: int, encoding: str = 'mono8') -> object:
    img_t = TS.types[IMAGE]
    hdr = TS.types['std_msgs/msg/Header']
    stamp = TS.types['builtin_interfaces/msg/Time'](sec=ns // 10 ** 9, nanosec=ns % 10 ** 9)
    if encoding == 'rgb8':
        img = np.repeat(img[:, :, None], 3, axis=2)
    ch = 1 if img.ndim == 2 else img.shape[2]
    return img_t(header=hdr(stamp=stamp, frame_id='us_probe'), height=img.shape[0],
                 width=img.shape[1], encoding=encoding, is_bigendian=0,
                 step=img.shape[1] * ch, data=np.ascontiguousarray(img).reshape(-1))


def _write_bag(path: Path, plugin: StoragePlugin, frames: list, extra: bool = True) -> None:
    with Writer(path, version=8, storage_plugin=plugin) as writer:
        conn = writer.add_connection('/us/image', IMAGE, typestore=TS)
        other = writer.add_connection('/robot/stop', 'std_msgs/msg/Bool', typestore=TS)
        for k, (img, _) in enumerate(frames):
            ns = T0_NS + k * 33_333_333
            enc = 'rgb8' if k % 5 == 4 else 'mono8'  # mixed encodings, as a raw topic
            writer.write(conn, ns, TS.serialize_cdr(_image(img, ns, enc), IMAGE))
            if extra:
                msg = TS.types['std_msgs/msg/Bool'](data=False)
                writer.write(other, ns, TS.serialize_cdr(msg, 'std_msgs/msg/Bool'))


@pytest.fixture(scope='module')
def frames() -> list:
    seq = SyntheticSequence(SyntheticConfig(noise=0.7, blank_frames=(12,)), seed=5)
    return [seq.frame(k) for k in range(N_FRAMES)]


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory, frames: list) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('bags')
    out = {}
    for name, plugin in (('mcap', StoragePlugin.MCAP), ('sqlite3', StoragePlugin.SQLITE3)):
        _write_bag(root / name, plugin, frames)
        out[name] = root / name
    return out


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[2] / 'ros2_ws' / 'src' / 'needle_tracking')
    env['PYTHONPATH'] = src + os.pathsep + env.get('PYTHONPATH', '')
    return subprocess.run([sys.executable, '-m', 'needle_tracking', *args], env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_cli_tracks_a_bag_and_matches_the_core(bags: dict, frames: list, storage: str) -> None:
    u0, v0 = frames[0][1]
    proc = _cli('track', str(bags[storage]), '--topic', '/us/image', '--roi', f'{u0:.1f}',
                f'{v0:.1f}')
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(io.StringIO(proc.stdout)))
    assert len(rows) == N_FRAMES
    assert {'stamp_ns', 'u_px', 'v_px', 'confidence'} <= set(rows[0])
    assert [int(r['stamp_ns']) for r in rows] == [T0_NS + k * 33_333_333
                                                  for k in range(N_FRAMES)]
    # The same core on the same frames (rgb8 frames are gray replicated, luma == gray).
    core = NeedleTracker(TrackerConfig(), init_uv=(round(u0, 1), round(v0, 1)))
    for row, (img, truth) in zip(rows, frames):
        r = core.update(img)
        if r.ok:
            assert float(row['u_px']) == pytest.approx(r.u, abs=1.5e-3)
            assert float(row['v_px']) == pytest.approx(r.v, abs=1.5e-3)
            assert float(row['confidence']) == pytest.approx(r.confidence, abs=1.5e-3)
            assert math.hypot(r.u - truth[0], r.v - truth[1]) < 3.0
        else:
            assert row['u_px'] == '' and row['v_px'] == ''
    assert rows[12]['u_px'] == '' and rows[12]['status'] == 'miss'  # the blank frame


def test_cli_without_roi_initialises_automatically(bags: dict, frames: list) -> None:
    proc = _cli('track', str(bags['mcap']), '--topic', 'us/image')
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(io.StringIO(proc.stdout)))
    t = frames[0][1]
    assert math.hypot(float(rows[0]['u_px']) - t[0], float(rows[0]['v_px']) - t[1]) < 2.0


def _assert_clean_error(proc: subprocess.CompletedProcess, text: str) -> None:
    assert proc.returncode == 2
    assert 'Traceback' not in proc.stderr
    assert text in proc.stderr
    assert proc.stdout == ''


def test_cli_missing_topic(bags: dict) -> None:
    _assert_clean_error(_cli('track', str(bags['mcap']), '--topic', '/nope'), 'not in bag')


def test_cli_wrong_type(bags: dict) -> None:
    _assert_clean_error(_cli('track', str(bags['sqlite3']), '--topic', '/robot/stop'),
                        'expected sensor_msgs/msg/Image')


def test_cli_missing_bag(tmp_path: Path) -> None:
    _assert_clean_error(_cli('track', str(tmp_path / 'none')), 'does not exist')


def test_cli_reads_truncated_and_unfinished_bags_like_replay(tmp_path: Path,
                                                             frames: list) -> None:
    """A bag cut mid-file, or without metadata.yaml (a SIGKILLed recorder), is recovered."""
    bag = tmp_path / 'trunc'
    _write_bag(bag, StoragePlugin.MCAP, frames[:6], extra=False)
    mcap = next(bag.glob('*.mcap'))
    whole = mcap.read_bytes()
    # unfinished: no metadata.yaml (the recorder never closed the bag); the file is complete
    (bag / 'metadata.yaml').unlink()
    proc = _cli('track', str(bag), '--roi', '1', '1')
    assert proc.returncode == 0, proc.stderr
    assert 'metadata.yaml missing' in proc.stderr
    assert len(list(csv.DictReader(io.StringIO(proc.stdout)))) == 6
    # truncated: the second half of the file is gone; the frames before the cut are tracked
    mcap.write_bytes(whole[:len(whole) // 2])
    proc = _cli('track', str(bag), '--roi', '1', '1')
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    assert 'bag truncated: recovered' in proc.stderr
    rows = list(csv.DictReader(io.StringIO(proc.stdout)))
    assert 1 <= len(rows) < 6


def test_cli_junk_file_is_a_clean_error(tmp_path: Path) -> None:
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not a bag at all' * 10)
    _assert_clean_error(_cli('track', str(junk)), 'cannot open bag')


def test_cli_bad_roi(bags: dict) -> None:
    _assert_clean_error(_cli('track', str(bags['mcap']), '--roi', 'nan', '3'), '--roi')


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_reader_gives_nothing_for_a_topic_the_bag_lacks(bags: dict, storage: str) -> None:
    # rosbags reads every connection when given an empty list: a topic the bag lacks (e.g.
    # us/image_raw, recorded only on request) must give no messages, not the whole bag
    from needle_tools.bag import BagReader

    reader = BagReader(str(bags[storage]))
    assert list(reader.messages(['/us/image_raw'])) == []
    assert {m.topic for m in reader.messages(['/robot/stop'])} == {'/robot/stop'}
    assert len(list(reader.messages(['/us/image']))) == N_FRAMES
