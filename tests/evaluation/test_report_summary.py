"""
Tier A, issue 15: report.txt's figures agree with the bag's truth.

A synthetic bag (rosbags Writer): a true tip path passing an obstacle, tracked tips with a
known offset, joint states with two flips and solve times.  ``needle_report`` appends the
true final error, the minimum clearance and where, the rotations, the tracking RMS and the
decision times to report.txt; each is checked against the values computed here from what
was written.
"""

import math
from pathlib import Path
import re

from geometry_msgs.msg import Point, PointStamped
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from needle_tools import report

pytestmark = pytest.mark.core

T0 = 1_700_000_000
CENTER, RADIUS = (0.07, 0.0), 0.002
COEFFS = [0.0, 0.08571429, -0.6122449, 0.0]
FLIPS = (0.03, 0.09)
SOLVE = [0.10, 0.12, 0.35, 0.11, 0.13, 0.50, 0.09, 0.14, 0.12, 0.11]


def _stamp(msg: object, t: float) -> object:
    msg.header.stamp.sec = T0 + int(t)
    msg.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
    return msg


def y_true(x: float) -> float:
    # the desired path plus a bump towards the obstacle near 70 mm, and an end offset
    yd = float(np.polynomial.polynomial.polyval(x, COEFFS))
    return yd - 1.2e-3 * math.exp(-((x - 0.068) / 0.01) ** 2) + 4e-3 * x


def write_bag(path: Path) -> dict[str, np.ndarray]:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from needle_tools.bag import type_definition

    topics = {'/sim/tip_truth': 'geometry_msgs/msg/PointStamped',
              '/tracking/tip': 'geometry_msgs/msg/PointStamped',
              '/robot/joint_states': 'sensor_msgs/msg/JointState',
              '/mpc/solve_time': 'std_msgs/msg/Float64'}
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in topics.items():
        msgdef, digest = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)

    def put(topic: str, t: float, msg: object) -> None:
        writer.write(conns[topic], int((T0 + t) * 1e9) + 1000, serialize_message(msg))

    truth, tips = [], []
    for k in range(0, 701):
        t = k * 0.1
        x = 0.002 * t
        rot = math.pi * sum(x >= f for f in FLIPS)
        put('/robot/joint_states', t, _stamp(JointState(
            name=['insertion', 'rotation', 'probe'], position=[x, rot, x - 1e-3]), t))
        put('/sim/tip_truth', t, _stamp(PointStamped(point=Point(x=x, y=y_true(x))), t))
        truth.append((x, y_true(x)))
        if k % 3 == 0 and x > 2e-3:
            xp = x - 1e-3
            off = 5e-5 if k % 2 == 0 else -3e-5
            put('/tracking/tip', t, _stamp(PointStamped(point=Point(x=xp, y=y_true(xp) + off)),
                                           t))
            tips.append(off)
        if k % 70 == 0 and k // 70 < len(SOLVE):
            put('/mpc/solve_time', t, Float64(data=SOLVE[k // 70]))
    writer.close()
    return {'truth': np.array(truth), 'tip_offsets': np.array(tips)}


def _mm(line: str, label: str) -> float:
    m = re.search(label + r'\s*([-+]?[0-9.]+) mm', line)
    assert m, (label, line)
    return float(m.group(1)) * 1e-3


def test_report_txt_lists_clearance_and_final_error_that_agree_with_the_bag(
        tmp_path: Path) -> None:
    run = tmp_path / 'run'
    run.mkdir()
    written = write_bag(run / 'bag')
    (run / 'params.yaml').write_text(
        '/**:\n  ros__parameters:\n    target_m: [0.14, 0.0]\n'
        f'    obstacle_center_m: [{CENTER[0]}, {CENTER[1]}]\n'
        f'    obstacle_radius_m: {RADIUS}\n'
        f'    desired_path_coeffs: {COEFFS}\n')
    (run / 'report.txt').write_text('run x\n  scenario y\n')  # the launcher's part
    assert report.main([str(run / 'bag'), '--frames', '2']) == 0
    text = (run / 'report.txt').read_text()
    assert text.startswith('run x\n  scenario y\nfrom the bag (needle_report):\n')
    lines = {ln.split(':')[0].strip(): ln for ln in text.splitlines()}
    truth = written['truth']
    # the expected figures, from the points written (float32-free: the bag keeps float64)
    x_end, y_end = truth[-1]
    final = y_end - float(np.polynomial.polynomial.polyval(x_end, COEFFS))
    d = np.hypot(truth[:, 0] - CENTER[0], truth[:, 1] - CENTER[1]) - RADIUS
    i = int(np.argmin(d))
    rms = float(np.sqrt(np.mean(written['tip_offsets'] ** 2)))
    assert _mm(lines['true final error'], 'true final error:') == pytest.approx(final,
                                                                                abs=5e-7)
    assert _mm(lines['true final error'], 'depth,') == pytest.approx(
        math.hypot(x_end - 0.14, y_end), abs=5e-7)
    assert _mm(lines['minimum clearance'], 'minimum clearance:') == pytest.approx(d[i],
                                                                                  abs=5e-7)
    assert _mm(lines['minimum clearance'], 'at depth') == pytest.approx(truth[i, 0], abs=5e-6)
    assert lines['rotations'] == '  rotations: 2 at 30.0, 90.0 mm'
    assert _mm(lines['tracking against the truth'], 'RMS') == pytest.approx(rms, abs=5e-7)
    ordered = sorted(SOLVE)
    assert lines['decision time'] == (
        f'  decision time: p50 {ordered[4] * 1e3:.1f} ms, p95 {ordered[9] * 1e3:.1f} ms, '
        f'max {max(SOLVE) * 1e3:.1f} ms ({len(SOLVE)} decisions)')
    # run again: the section is replaced, not repeated
    assert report.main([str(run / 'bag'), '--frames', '2']) == 0
    assert (run / 'report.txt').read_text() == text


def test_summary_without_obstacle_or_truth_says_so() -> None:
    empty = {'truth': np.zeros((0, 4)), 'tip': np.zeros((0, 4)), 'joints': np.zeros((0, 4)),
             'solve_times': []}
    lines = report.format_run_summary(report.run_summary(empty, {}))
    assert lines[1:] == ['  true final error: n/a (no sim/tip_truth in the bag)',
                         '  minimum clearance: n/a (no obstacle)', '  rotations: 0',
                         '  tracking against the truth: n/a',
                         '  decision time: n/a (no mpc/solve_time)']


def test_report_lists_the_estimates_and_the_depth_limits() -> None:
    run = {'tip': np.zeros((0, 4)), 'truth': np.zeros((0, 4)), 'joints': np.zeros((0, 4)),
           'solve_times': [],
           'estimates': [(1.0, 1.10, 0.20, 1.0), (2.0, 1.08, 0.06, 1.08)],
           'depth_limits': [(1.0, math.inf), (2.0, 0.0655), (3.0, 0.0652)]}
    lines = report.format_run_summary(report.run_summary(run, {}))
    assert ('  bevel-force scale (model/estimate): theta 1.080 +- 0.060 after 2 decisions; '
            'planned with 1.000 to 1.080 (last 1.080)') in lines
    assert ('  clearance check (mpc/depth_limit): 2 of 3 decisions limited the depth, lowest '
            'limit 65.20 mm; the last decision stopped the insertion at 65.20 mm') in lines
