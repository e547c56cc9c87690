"""
Tier A: the MCAP writer adapter (``needle_tools.bag._mcap_file_writer``) is rosbags' own writer.

rosbags' ``McapWriter`` takes a bag directory and two compression modes; the recorder needs a
file per split and zstd at its level or lz4, so ``bag.py`` builds the writer itself.  Pinned here:
the adapter sets exactly the attributes rosbags' constructor sets, to the same values, and
writes the same file header, on the tested rosbags.
"""

import importlib.metadata
from pathlib import Path

import pytest
from rosbags.rosbag2 import storage_mcap as sm

from needle_tools.bag import _mcap_file_writer, TESTED_ROSBAGS

pytestmark = pytest.mark.core


def test_the_adapter_builds_what_rosbags_constructor_builds(tmp_path: Path) -> None:
    assert importlib.metadata.version('rosbags') == TESTED_ROSBAGS
    ref_dir = tmp_path / 'ref'
    ref_dir.mkdir()
    ref = sm.McapWriter(ref_dir, sm.CompressionMode.NONE)
    ours = _mcap_file_writer(tmp_path / 'ours.mcap', 'none')
    try:
        assert set(vars(ours)) == set(vars(ref))
        for name in ('schemas', 'channels', 'chunks', 'compression', 'message_start_time',
                     'message_end_time', 'channel_stats'):
            assert getattr(ours, name) == getattr(ref, name), name
        assert (ours.chunk.message_start_time, ours.chunk.message_end_time, ours.chunk.msgs) == (
            ref.chunk.message_start_time, ref.chunk.message_end_time, ref.chunk.msgs)
        assert ours.compressor(b'abc') == ref.compressor(b'abc')
        ref.bio.flush()
        ours.bio.flush()
        assert ours.path.read_bytes() == ref.path.read_bytes()  # the same header record
    finally:
        ref.bio.close()
        ours.bio.close()
