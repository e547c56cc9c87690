"""
Tier C: ``needle_igtl_serve`` of a bag into the ``igtl`` scenario reproduces the bag's tips.

A short recording (tests/needle_igtl/igtl_frames.py: 40 simulated frames, the probe joint, and
the tips the tracker's core gives them) is served over OpenIGTLink by ``needle_igtl_serve``
(IMAGE Image_Reference, TRANSFORM ProbeToReference) into the launcher's ``igtl`` scenario
(igtl_source -> us_ingest -> tracker with the probe from the TRANSFORM, viz, igtl_sink, the
recorder), started with ``--set igtl_source.port=N`` as for any server.  The run's recorded
tips are the bag's, stamp for stamp.
"""

import os
from pathlib import Path
import re
import signal
import socket
import subprocess
import sys
import threading
import time

from igtl_frames import core_tips, frames, N_FRAMES, write_bag
import pytest
from rclpy.serialization import deserialize_message

from needle_common.bag import BagReader

pytestmark = pytest.mark.graph


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _tips(bag: Path) -> dict[int, tuple[float, float, float]]:
    from geometry_msgs.msg import PointStamped

    out = {}
    for m in BagReader(bag).messages(['/tracking/tip']):
        p = deserialize_message(m.data, PointStamped)
        out[p.header.stamp.sec * 1_000_000_000 + p.header.stamp.nanosec] = (
            p.point.x, p.point.y, p.point.z)
    return out


def test_a_served_bag_into_the_igtl_scenario_reproduces_its_tips(tmp_path: Path) -> None:
    imgs = frames(N_FRAMES)
    recorded = core_tips(imgs)
    bag = write_bag(tmp_path / 'recording', imgs, recorded)
    port = _free_port()
    env = dict(os.environ)  # conftest set ROS_DOMAIN_ID and localhost discovery
    launcher = subprocess.Popen(
        [sys.executable, '-m', 'needle_bringup.launcher', '--scenario', 'igtl',
         '--set', f'igtl_source.port={port}', '--set', 'igtl_sink.port=0',
         # the recording's tracker started at the needle's entry pixel
         '--set', 'tracker.roi_u=320.0', '--set', 'tracker.roi_v=240.0',
         '--set', 'igtl_source.spacing_check=check', '--runs-dir', str(tmp_path / 'runs')],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in launcher.stdout:
            lines.append(line)
            if 'recorder ready' in line or 'recorder not ready' in line:
                ready.set()
        ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert ready.wait(120), ''.join(lines)
        assert launcher.poll() is None, ''.join(lines)
        # the server comes up after the graph (igtl_source keeps reconnecting until it does);
        # half the recorded rate leaves a loaded machine's best-effort hops some room
        served = subprocess.run(
            [sys.executable, '-m', 'needle_igtl.serve', str(bag), '--port', str(port),
             '--wait-for-client', '60', '--rate', '0.5'],
            capture_output=True, text=True, env=env, timeout=120)
        assert served.returncode == 0, served.stdout + served.stderr
        assert f'served {N_FRAMES} frames, {N_FRAMES} transforms' in served.stdout
        # the last tip reaches the launcher's progress line: the graph has taken every frame
        deadline = time.monotonic() + 30
        last = recorded[max(recorded)]
        want = f'tip x {last[0] * 1e3:.1f} y {last[1] * 1e3:+.2f} mm'
        while not any(want in t for t in lines[-3:]) and time.monotonic() < deadline:
            time.sleep(0.1)  # polling the launcher's once-a-second progress line
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
        launcher.wait(60)
        reader.join(10)
    out = ''.join(lines)
    assert launcher.returncode == 0, out
    m = re.search(r'^run (\S+)$', out, re.M)
    assert m, out
    run = Path(m.group(1))
    tips = _tips(run / 'bag')
    info = BagReader(run / 'bag').info
    frames_in = info.topics['/us/image'].count
    print(f'served {N_FRAMES} frames: {frames_in} reached us/image, {len(tips)} tips of '
          f'{len(recorded)} recorded')
    assert info.topics['/probe/pose'].count == N_FRAMES
    if frames_in == N_FRAMES:
        assert tips == recorded
    else:  # a frame dropped on a loaded machine's best-effort hop: the rest still agree
        common = set(tips) & set(recorded)
        assert len(common) >= 0.9 * len(recorded)
        first_gap = min(set(recorded) - set(tips))
        assert all(tips[s] == recorded[s] for s in common if s < first_gap)
        # after it the tracker's ROI may sit a sub-pixel elsewhere: the probe depth (from the
        # TRANSFORM) is the same, the position within 3 px (the needle is 20 px across)
        for s in common:
            assert tips[s][0] == recorded[s][0]
            assert max(abs(tips[s][1] - recorded[s][1]), abs(tips[s][2] - recorded[s][2])) \
                <= 2e-4
