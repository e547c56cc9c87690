"""scripts/report.py on a small synthetic MCAP bag of the contract topics (rosbags Writer)."""

import array
import math

from geometry_msgs.msg import Point, PointStamped, Pose, PoseArray
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray

from needle_tools import report

pytestmark = pytest.mark.core

T0_S = 1_700_000_000


def _stamped(msg: object, t: float) -> object:
    msg.header.stamp.sec = T0_S + int(t)
    msg.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
    return msg


def _point(t: float, x: float, y: float, z: float = 0.0, frame: str = 'tissue'):
    msg = PointStamped(point=Point(x=x, y=y, z=z))
    msg.header.frame_id = frame
    return _stamped(msg, t)


def _poses(t: float, xy: np.ndarray) -> PoseArray:
    msg = PoseArray(poses=[Pose() for _ in range(len(xy))])
    for p, (x, y) in zip(msg.poses, xy):
        p.position.x, p.position.y = float(x), float(y)
    msg.header.frame_id = 'tissue'
    return _stamped(msg, t)


def _frame(t: float, u: float, v: float) -> Image:
    h, w = 120, 160
    rng = np.random.default_rng(int(t * 10))
    img = rng.integers(20, 70, size=(h, w), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    img[(xx - u) ** 2 + (yy - v) ** 2 < 36] = 250
    msg = Image(height=h, width=w, encoding='mono8', step=w)
    msg.header.frame_id = 'us_probe'
    msg.data = array.array('B', img.tobytes())
    return _stamped(msg, t)


def write_bag(path, flip_depth=0.02):
    """A 40 mm run at 2 mm/s: truth, tracked tip, joints with one flip, plans, frames."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from needle_tools.bag import type_definition

    topics = {'/sim/tip_truth': 'geometry_msgs/msg/PointStamped',
              '/tracking/tip': 'geometry_msgs/msg/PointStamped',
              '/sim/us_truth': 'geometry_msgs/msg/PointStamped',
              '/robot/joint_states': 'sensor_msgs/msg/JointState',
              '/model/prediction': 'geometry_msgs/msg/PoseArray',
              '/tracking/cutting_path': 'geometry_msgs/msg/PoseArray',
              '/mpc/command': 'std_msgs/msg/Float64MultiArray',
              '/us/image': 'sensor_msgs/msg/Image'}
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, typ in topics.items():
        msgdef, digest = type_definition(typ)
        conns[topic] = writer.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)

    def put(topic, t, msg):
        writer.write(conns[topic], int((T0_S + t) * 1e9) + 1000, serialize_message(msg))

    def y_true(x):
        if x < flip_depth:
            return 4.0 * x * x
        return 4.0 * flip_depth ** 2 - 3.0 * (x - flip_depth) ** 2

    pixel = 6.3e-5
    for k in range(0, 201):
        t = k * 0.1
        x = 0.002 * t
        rot = 0.0 if x < flip_depth else math.pi
        js = _stamped(JointState(name=['insertion', 'rotation', 'probe'],
                                 position=[x, rot, x - 1e-3]), t)
        put('/robot/joint_states', t, js)
        put('/sim/tip_truth', t, _point(t, x, y_true(x)))
        if k % 5 == 0:
            xp = max(x - 1e-3, 0.0)
            yp = y_true(xp) + 2e-5
            put('/tracking/tip', t, _point(t, xp, yp, 1e-4))
            u, v = 80.0 + yp / pixel, 60.0
            put('/us/image', t, _frame(t, u, v))
            put('/sim/us_truth', t, _point(t, u, v, frame='us_probe_px'))
        if k % 20 == 0:
            xs = np.linspace(x, 0.14, 30)
            put('/model/prediction', t, _poses(t, np.column_stack([xs, 1e-4 * np.sin(xs * 50)])))
            put('/tracking/cutting_path', t, _poses(t, np.column_stack(
                [np.linspace(0, x, 5), [y_true(a) for a in np.linspace(0, x, 5)]])))
            cmd = Float64MultiArray(data=[flip_depth, 0.07] if x < flip_depth else [0.07])
            put('/mpc/command', t, cmd)
    writer.close()


def test_report_writes_nonempty_pngs(tmp_path, capsys):
    import matplotlib.image as mpimg

    run = tmp_path / 'run'
    run.mkdir()
    bag = run / 'bag'
    write_bag(bag)
    (run / 'params.yaml').write_text(
        '/**:\n  ros__parameters:\n    target_m: [0.14, 0.0]\n'
        '    obstacle_center_m: [0.07, 0.0]\n    obstacle_radius_m: 0.002\n'
        '    desired_path_coeffs: [0.0, 0.0, 0.0, 0.0]\n')
    # a run directory stands for its bag/
    assert report.main([str(run), '--frames', '4', '--roi-size', '31',
                        '--origin', '80', '60']) == 0
    printed = capsys.readouterr().out.split()
    names = sorted(p.rsplit('/', 1)[-1] for p in printed)
    assert names == ['error.png', 'trajectories.png', 'us_strip.png']
    for p in printed:
        assert p.startswith(str(run))  # default output: the run directory
        img = mpimg.imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 400
        assert float(np.std(img[..., :3])) > 0.02  # something is drawn


def test_load_run_and_flips_from_joint_states(tmp_path):
    bag = tmp_path / 'bag'
    write_bag(bag, flip_depth=0.024)
    run = report.load_run(bag)
    assert run['truth'].shape == (201, 4) and run['tip'].shape == (41, 4)
    assert len(run['images']) == 41 and run['images'][0][1].shape == (120, 160)
    assert len(run['predictions']) == 11 and run['commands'][0][1] == [0.024, 0.07]
    flips = report.executed_flips(run['joints'])
    assert len(flips) == 1 and flips[0] == pytest.approx(0.024, abs=2e-4)
    assert report.scenario_geometry(bag) == {}


def test_report_missing_bag_is_an_error(tmp_path, capsys):
    assert report.main([str(tmp_path / 'nope')]) == 2
    assert 'no such bag' in capsys.readouterr().err


def test_report_directory_without_a_bag_is_one_line(tmp_path, capsys):
    assert report.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == f'report: {tmp_path}: no .mcap file found (this tool reads MCAP bags)\n'
