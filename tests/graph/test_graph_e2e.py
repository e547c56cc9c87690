"""
Tier C: the real node graph through the launcher, accelerated, recorded and replayed.

One launcher run (module fixture) of scenario I shortened to ``DEPTH_M`` at ``RATE`` times real
time on the conftest domain id.  Its bag is read back with rosbags (AnyReader): every contract
topic is present at a plausible rate in sim time, the tip ends near the desired path, every
process exited 0.  Then the bag's ``us/image`` and ``robot/joint_states`` are replayed, in the
order the recorder received them, into a fresh in-process tracker with the run's parameters,
which must reproduce the recorded ``tracking/tip``; and the bag is served over OpenIGTLink by
``needle_igtl_serve`` into the launcher's ``igtl`` scenario, whose tips must reproduce it too.
"""

import array
import json
import os
from pathlib import Path
import re
import subprocess
import sys
from typing import Any

from helpers import spin_until, wait_for_subscribers
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosbags.highlevel import AnyReader
import yaml

from needle_bringup.scenarios import scenario_path

pytestmark = pytest.mark.graph

ROOT = Path(__file__).resolve().parents[2]
RATE = 1.5        # real-time factor of the run (faster than real time, with margin under load)
DEPTH_M = 0.03    # shortened insertion: 15 s of sim time at 2 mm/s, 10 s of wall time
TIP_TOL_M = 2e-3  # "target region": within 2 mm of the desired path at the final depth
SERVE_S = 6.0     # sim seconds of the run's bag served over OpenIGTLink (issue 27), real time

# Configured rates (Hz of sim time) from the scenario file and the node defaults.  The bag must
# show each within [rate / SLOW, rate * FAST]: this 2-core machine is shared with other jobs,
# so a loaded run delivers fewer frames than configured (at 1.5x measured 18 of 30 frames/s,
# at 2x down to 6.6), never more.
SLOW, FAST = 6.0, 1.5
EXPECTED_HZ = {
    '/us/image': 30.0, '/sim/us_truth': 30.0,
    '/robot/joint_states': 30.0, '/clock': 10.0, '/sim/tip_truth': 30.0,
    '/sim/needle_shape': 30.0, '/tracking/cutting_path': 5.0, '/model/prediction': 5.0,
    '/mpc/command': 1.0,
}
# robot/status is published on every change and at least once a second: a lower bound only.
MIN_HZ = {'/robot/status': 1.0}
# tracking/tip is published once per frame while tracked: checked against us/image instead.
# robot/stop has no publisher in the graph (an operator's or supervisor's input): only its
# connection is in the bag (the recorder subscribes every contract topic).


def _scenario(tmp: Path) -> Path:
    text = scenario_path('straight').read_text()
    data = yaml.safe_load(text)
    data['launcher']['max_depth_m'] = DEPTH_M
    data['launcher']['duration_s'] = 60.0
    data['/**']['ros__parameters']['max_depth_m'] = DEPTH_M
    data['/**']['ros__parameters']['target_m'] = [DEPTH_M, 0.0]
    # this test checks the graph's data, not the driver's latch: on a loaded machine the
    # accelerated run has tracking gaps (the plant lags, the probe plane passes its needle
    # tip), and without an operator a latched halt would end the run (docs/faults.md)
    data['robot_driver']['ros__parameters']['watchdog_auto_resume'] = True
    path = tmp / 'e2e.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _stamp_s(msg: Any) -> float:
    if hasattr(msg, 'clock'):
        return msg.clock.sec + msg.clock.nanosec * 1e-9
    h = getattr(msg, 'header', None)
    return h.stamp.sec + h.stamp.nanosec * 1e-9 if h is not None else float('nan')


@pytest.fixture(scope='module')
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp('graph')
    env = dict(os.environ)  # conftest set ROS_DOMAIN_ID and localhost discovery
    out = subprocess.run([sys.executable, '-m', 'needle_bringup.launcher', '--scenario',
                          str(_scenario(tmp)), '--rate', str(RATE), '--runs-dir',
                          str(tmp / 'runs')], capture_output=True, text=True, env=env,
                         timeout=240)
    m = re.search(r'^run (\S+)$', out.stdout, re.M)
    assert m, out.stdout + out.stderr
    run_dir = Path(m.group(1))
    msgs: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([run_dir / 'bag']) as reader:
        connections = {c.topic for c in reader.connections}
        for conn, t_ns, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((t_ns, reader.deserialize(raw, conn.msgtype)))
    return {'rc': out.returncode, 'out': out.stdout + out.stderr, 'dir': run_dir,
            'report': json.loads((run_dir / 'report.json').read_text()),
            'connections': connections, 'msgs': msgs}


def test_graph_runs_to_the_end_and_every_process_exits_0(run: dict[str, Any]) -> None:
    assert run['rc'] == 0, run['out']
    rep = run['report']
    assert rep['end_reason'].startswith('insertion complete'), rep['end_reason']
    procs = {p['name']: p['returncode'] for p in rep['processes']}
    # (viz: the markers node the launcher adds to a simulated graph, issue 15)
    assert procs == {n: 0 for n in ('plant', 'us_sim', 'robot_driver', 'us_ingest', 'tracker',
                                    'predictor', 'nmpc', 'viz', 'recorder')}, run['out']
    assert rep['clean_exit']
    # each child's stop time after SIGTERM is reported (the 2 s goal is a figure, printed by
    # scripts/bench_graph.py: docs/performance.md; not asserted on a shared machine)
    stops = {p['name']: p['stop_s'] for p in rep['processes']}
    assert all(t is not None and t >= 0.0 for t in stops.values()), stops
    assert 'after SIGTERM' in run['out']
    assert (run['dir'] / 'bag' / 'metadata.yaml').exists()


def test_every_contract_topic_at_a_plausible_rate(run: dict[str, Any]) -> None:
    msgs = run['msgs']
    assert '/robot/stop' in run['connections']
    clock = np.array([_stamp_s(m) for _, m in msgs['/clock']])
    sim_span = clock.max() - clock.min()
    assert sim_span > 0.8 * DEPTH_M / 0.002, sim_span  # the whole insertion is in the bag
    wall_span = (msgs['/clock'][-1][0] - msgs['/clock'][0][0]) * 1e-9
    assert sim_span / wall_span > 1.0  # faster than real time (sim s per wall s)
    for topic, hz in EXPECTED_HZ.items():
        assert topic in msgs, f'{topic} missing from the bag'
        t = np.array([m[0] for m in msgs[topic]]) * 1e-9
        # rate per sim second: wall receive span times the run's sim/wall ratio
        rate = len(t) / max((t[-1] - t[0]) * sim_span / wall_span, 1e-9)
        assert hz / SLOW <= rate <= hz * FAST, f'{topic}: {rate:.2f} Hz (configured {hz})'
    for topic, hz in MIN_HZ.items():
        t = np.array([m[0] for m in msgs[topic]]) * 1e-9
        assert len(t) / ((t[-1] - t[0]) * sim_span / wall_span) >= hz / SLOW, topic
    n_tip, n_img = len(msgs['/tracking/tip']), len(msgs['/us/image'])
    assert 0.5 * n_img <= n_tip <= n_img  # tracked in most frames, at most one tip per frame
    # every tip carries the stamp of a frame; the recorder (best effort, like the tracker) may
    # miss a frame the tracker got, and then the middleware reports it lost
    img_stamps = {_stamp_s(m) for _, m in msgs['/us/image']}
    with_frame = sum(_stamp_s(m) in img_stamps for _, m in msgs['/tracking/tip'])
    lost = run['report']['recorder']['topics']['/us/image']['lost_in_transport']
    assert n_tip - with_frame <= lost, (n_tip, with_frame, lost)


def test_tip_reaches_the_target_region(run: dict[str, Any]) -> None:
    msgs = run['msgs']
    depth = [m.position[list(m.name).index('insertion')] for _, m in msgs['/robot/joint_states']]
    assert max(depth) == pytest.approx(DEPTH_M, abs=1e-4)
    tip = msgs['/tracking/tip'][-1][1].point
    truth = msgs['/sim/tip_truth'][-1][1].point
    # desired path of scenario I: y = 0; the image plane is 1 mm behind the tip
    assert tip.x > DEPTH_M - 3e-3, tip.x
    assert abs(tip.y) < TIP_TOL_M, tip.y
    # the plant's last truth is the depth of the joint sample it integrated last: when the
    # launcher ends the run at the final depth, a loaded plant may not have published the last
    # ~1 mm yet (measured 38.4 / 38.9 mm of 40 under a whole CI run): compare with the joint
    # depth at the truth's stamp, and require the end region like the tracked tip
    joints = {_ns(m.header.stamp): m.position[list(m.name).index('insertion')]
              for _, m in msgs['/robot/joint_states']}
    t_truth = _ns(msgs['/sim/tip_truth'][-1][1].header.stamp)
    at = joints[min(joints, key=lambda s: abs(s - t_truth))]
    assert truth.x == pytest.approx(at, abs=5e-4), (truth.x, at)
    assert truth.x > DEPTH_M - 3e-3, truth.x
    assert abs(truth.y) < TIP_TOL_M, truth.y
    assert len(msgs['/mpc/command']) > 0


def test_no_tip_on_frames_without_the_needle(run: dict[str, Any]) -> None:
    # The operator's ROI is given before the needle reaches the image plane (1 mm ahead of
    # the tip at the start): those frames show tissue only (sim/us_truth NaN), and the tracker
    # must report nothing on them, not the best of the speckle (issue 26).
    hidden = {_ns(m.header.stamp) for _, m in run['msgs']['/sim/us_truth']
              if not np.isfinite(m.point.x)}
    assert hidden, 'the run shows the needle from its first frame'
    tips = [_ns(m.header.stamp) for _, m in run['msgs']['/tracking/tip']]
    assert tips
    false = sorted(s for s in tips if s in hidden)
    assert not false, f'{len(false)} tips on frames without the needle, first at {false[0]} ns'


def _ns(stamp: Any) -> int:
    return stamp.sec * 10**9 + stamp.nanosec


def _replay(run: dict[str, Any], ctx: object, executor: object,
            name: str) -> dict[int, tuple[float, float, float]]:
    """
    Replay the bag's us/image and robot/joint_states into a fresh in-process tracker.

    In the recorder's receive order, with the run's tracker parameters, waiting for each
    message to be taken.  Returns the tracker's tips by frame stamp (ns).
    """
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import Image, JointState

    from needle_common.qos import SENSOR_QOS, STATE_QOS
    from needle_tracking.tracker_node import TrackerNode

    params = yaml.safe_load((run['dir'] / 'params.yaml').read_text())
    overrides = [Parameter(k, value=v) for k, v in params['tracker']['ros__parameters'].items()]
    tracker = TrackerNode(context=ctx, parameter_overrides=overrides)
    tips: dict[int, tuple[float, float, float]] = {}

    def on_tip(m: Any) -> None:
        tips[_ns(m.header.stamp)] = (m.point.x, m.point.y, m.point.z)

    feeder = Node(name, context=ctx)
    executor.add_node(tracker)
    executor.add_node(feeder)
    img_pub = feeder.create_publisher(Image, 'us/image', SENSOR_QOS)
    js_pub = feeder.create_publisher(JointState, 'robot/joint_states', STATE_QOS)
    feeder.create_subscription(PointStamped, 'tracking/tip', on_tip, SENSOR_QOS)
    assert wait_for_subscribers(executor, img_pub) and wait_for_subscribers(executor, js_pub)
    stream = sorted([(t, 'img', m) for t, m in run['msgs']['/us/image']]
                    + [(t, 'js', m) for t, m in run['msgs']['/robot/joint_states']],
                    key=lambda e: e[0])
    for _, kind, m in stream:  # rosbags messages -> rclpy messages
        if kind == 'js':
            msg = JointState(name=list(m.name), position=list(m.position),
                             velocity=list(m.velocity))
            msg.header.stamp.sec, msg.header.stamp.nanosec = m.header.stamp.sec, \
                m.header.stamp.nanosec
            js_pub.publish(msg)
            probe, t_ns = tracker._probe, _ns(m.header.stamp)  # wait for this sample
            assert spin_until(executor, lambda p=probe, s=t_ns: len(p._t) > 0
                              and p._t[-1] >= s, timeout=5.0)
        else:
            msg = Image(height=m.height, width=m.width, encoding=m.encoding,
                        is_bigendian=m.is_bigendian, step=m.step)
            msg.header.stamp.sec, msg.header.stamp.nanosec = m.header.stamp.sec, \
                m.header.stamp.nanosec
            msg.header.frame_id = m.header.frame_id
            msg.data = array.array('B', m.data.tobytes())
            n = tracker.frames
            img_pub.publish(msg)
            assert spin_until(executor, lambda n=n: tracker.frames > n, timeout=5.0)
    assert spin_until(executor, lambda: len(tips) >= tracker.tips, timeout=5.0)
    assert len(tips) == tracker.tips and tracker.frames == len(run['msgs']['/us/image'])
    executor.remove_node(tracker)
    executor.remove_node(feeder)
    tracker.destroy_node()
    feeder.destroy_node()
    return tips


def test_replayed_frames_reproduce_the_recorded_tips(run: dict[str, Any], ros_context: object,
                                                     executor: object) -> None:
    tips = _replay(run, ros_context, executor, 'bag_feeder')
    recorded = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec:
                (m.point.x, m.point.y, m.point.z) for _, m in run['msgs']['/tracking/tip']}
    in_bag = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
              for _, m in run['msgs']['/us/image']}
    expected = sorted(s for s in recorded if s in in_bag)  # frames the recorder lost: no replay
    common = sorted(set(expected) & set(tips))
    assert common
    rec = np.array([recorded[s] for s in common])
    rep = np.array([tips[s] for s in common])
    d = np.abs(rep - rec)
    print(f'replay: {len(tips)} tips from {len(in_bag)} frames; recorded {len(recorded)} tips, '
          f'{len(expected)} with their frame in the bag, {len(common)} reproduced; '
          f'extra {len(set(tips) - set(expected))}; max |dx| {d[:, 0].max():.3g} m, '
          f'|dy| {d[:, 1].max():.3g} m, |dz| {d[:, 2].max():.3g} m; '
          f'n(|dy| > 1e-9) {(d[:, 1] > 1e-9).sum()}')
    # A replayed tip the run did not publish is a frame the live tracker never processed: its
    # best-effort reader (depth 5) drops frames when the loaded tracker falls behind, and no
    # topic says which.  The replay feeds every recorded frame and waits for each.
    # Seen: 0 to 30 of 372 (8 %) depending on the machine's load; a loose bound.
    extra = len(set(tips) - set(expected))
    assert extra <= 0.25 * len(expected), extra
    # Every recorded tip whose frame is in the bag is reproduced (same frame stamps); with
    # frames dropped on the way, a diverged ROI may miss a frame or two the run tracked.
    lost = run['report']['recorder']['topics']['/us/image']['lost_in_transport']
    missing = sorted(set(expected) - set(tips))
    assert len(missing) <= (0 if extra == 0 and lost == 0 else 0.03 * len(expected)), missing
    # y, z come from the image alone: identical for the same frame sequence.  The tracker
    # carries its ROI from frame to frame, so after the first frame that only one side saw
    # (one the live tracker dropped, or a tracked one the recorder lost) the sub-pixel
    # estimates may differ for the rest of the run (seen: 240 of 389 after 13 dropped frames,
    # up to 0.04 mm).  Before it they are identical; after it within 3 px.
    one_sided = (set(tips) - set(expected)) | (set(recorded) - in_bag)
    # Frames the recorder never got (its 'unseen': before its first message and in gaps, from
    # the publication sequence numbers) may have reached the live tracker without giving a tip,
    # so no set above holds them and where they fell is unknown: then no identity is claimed
    # from the first recorded frame on (seen twice in full-suite runs with 2 unseen frames:
    # the first 1-2 tips 1.25 px apart).
    if run['report']['recorder']['topics']['/us/image'].get('unseen'):
        one_sided.add(min(in_bag))
    first = min(one_sided) if one_sided else None
    before = np.array([first is None or s < first for s in common])
    assert np.all(d[before, 1:] <= 1e-9), (int(before.sum()), d[before, 1:].max())
    assert d[:, 1:].max() <= 2e-4  # 3 px; the needle is 20 px across
    # x is the probe joint interpolated at the frame stamp between the two joint samples that
    # bracket it; the tracker waits for the second, so the answer does not depend on which
    # message arrived first (it used to: the median differed under load).  It differs only
    # where the live tracker never got a joint sample the bag has (a loaded tracker's reliable
    # reader falls behind the writer's history: seen at start-up under CI load, up to 0.43 mm
    # on 6 tips), so: most agree exactly, 95 % within 1 mm, all within 2 mm.
    assert np.median(d[:, 0]) <= 1e-9
    assert np.percentile(d[:, 0], 95) <= 1e-3
    assert d[:, 0].max() <= 2e-3

    # The replay itself is deterministic: a second fresh tracker gives the same tips.
    again = _replay(run, ros_context, executor, 'bag_feeder_2')
    assert again == tips


def test_the_bag_served_over_openigtlink_into_the_igtl_scenario_reproduces_its_tips(
        run: dict[str, Any], tmp_path: Path) -> None:
    """
    ``needle_igtl_serve`` of the run's bag into ``--scenario igtl --set igtl_source.port=N``.

    The frames go out as IMAGE ``Image_Reference``, the probe joint as TRANSFORM
    ``ProbeToReference`` (mm, float32 as the protocol has it), paced by their stamps in real
    time (the first ``SERVE_S`` seconds of the run's sim time), through igtl_source, us_ingest
    and a tracker whose probe position is the TRANSFORM.  The run's tips come back as the replay
    test above has them.
    """
    import signal
    import socket
    import threading
    import time

    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    env = dict(os.environ)
    launcher = subprocess.Popen(
        [sys.executable, '-m', 'needle_bringup.launcher', '--scenario', 'igtl', '--set',
         f'igtl_source.port={port}', '--set', 'igtl_sink.port=0', '--set',
         'igtl_source.spacing_check=check', '--set', 'tracker.roi_u=320.0', '--set',
         'tracker.roi_v=240.0', '--runs-dir', str(tmp_path / 'runs')],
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
        # the server comes up after the graph: igtl_source keeps reconnecting until it does
        served = subprocess.run(
            [sys.executable, '-m', 'needle_igtl.serve', str(run['dir'] / 'bag'), '--port',
             str(port), '--wait-for-client', '60', '--duration', str(SERVE_S)],
            capture_output=True, text=True, env=env, timeout=180)
        assert served.returncode == 0, served.stdout + served.stderr
        n = re.search(r'served (\d+) frames', served.stdout)
        assert n, served.stdout
        # the frames served: the bag's first n (it is sent in the bag's order)
        in_bag = {_ns(f.header.stamp) for _, f in run['msgs']['/us/image'][:int(n.group(1))]}
        assert len(in_bag) >= SERVE_S * EXPECTED_HZ['/us/image'] / SLOW, len(in_bag)
        # the graph has taken the last frames once the launcher shows the last tip's depth
        last = max((t for _, t in run['msgs']['/tracking/tip']
                    if _ns(t.header.stamp) <= max(in_bag)), key=lambda t: _ns(t.header.stamp))
        want = f'tip x {last.point.x * 1e3:.1f}'
        deadline = time.monotonic() + 20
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
    msgs: dict[str, list[Any]] = {}
    with AnyReader([Path(m.group(1)) / 'bag']) as bag:
        for conn, _, raw in bag.messages():
            msgs.setdefault(conn.topic, []).append(bag.deserialize(raw, conn.msgtype))
    tips = {_ns(t.header.stamp): (t.point.x, t.point.y, t.point.z)
            for t in msgs.get('/tracking/tip', [])}
    got_frames = {_ns(f.header.stamp) for f in msgs.get('/us/image', [])}
    recorded = {_ns(t.header.stamp): (t.point.x, t.point.y, t.point.z)
                for _, t in run['msgs']['/tracking/tip'] if _ns(t.header.stamp) <= max(in_bag)}
    expected = {s for s in recorded if s in in_bag}
    common = sorted(expected & set(tips))
    d = np.array([np.abs(np.subtract(tips[s], recorded[s])) for s in common])
    print(f'served {len(in_bag)} frames: {len(got_frames)} reached us/image, {len(tips)} tips; '
          f'{len(expected)} recorded tips with their frame, {len(common)} reproduced; max |dx| '
          f'{d[:, 0].max():.3g} m, |dy| {d[:, 1].max():.3g} m, |dz| {d[:, 2].max():.3g} m; '
          f'y, z identical in {int((d[:, 1:].max(axis=1) == 0).sum())}')
    # frames lost on a best-effort hop (here or in the live run) leave their tips out: on
    # this loaded 2-core machine up to a tenth of them (seen: 388 of 442 when the bag was
    # served at its receive times, in the recorder's bursts; paced by the stamps, fewer)
    assert len(common) >= 0.8 * len(expected), (len(common), len(expected))
    # y, z come from the image alone: identical until the first frame only one side saw (one
    # this graph lost, one the live tracker never took, one the recorder missed), then within
    # 3 px (the tracker carries its ROI, the replay test above says why)
    one_sided = (in_bag - got_frames) | (set(tips) ^ expected) | (set(recorded) - in_bag)
    if run['report']['recorder']['topics']['/us/image'].get('unseen'):
        one_sided.add(min(in_bag))
    first = min(one_sided) if one_sided else None
    before = np.array([first is None or s < first for s in common])
    assert np.all(d[before, 1:] == 0.0), d[before, 1:].max()
    assert d[:, 1:].max() <= 2e-4
    # x is the TRANSFORM's probe depth (float32 mm: about 4e-9 m at 40 mm) where the live
    # tracker interpolated the joint samples: as in the replay test, most agree to that, all
    # within 2 mm
    assert np.median(d[:, 0]) <= 1e-8
    assert np.percentile(d[:, 0], 95) <= 1e-3
    assert d[:, 0].max() <= 2e-3
