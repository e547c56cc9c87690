"""
Tables for papers: ``needle_bag export BAG --csv DIR`` and ``evaluate.py --csv``.

One CSV per topic with flat columns and stamps in seconds; the evaluation's per-run table.
"""

import array
import csv
import json
import os
from pathlib import Path
import subprocess
import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState

from needle_evaluation.evaluate import main as evaluate_main
from needle_evaluation.evaluate import run_table
from needle_tools.bag import BagWriter, type_definition
from needle_tools.export import csv_name, export_csv

pytestmark = pytest.mark.core

T0 = 1_700_000_000


def _write(bag: Path) -> None:
    w = BagWriter(bag)
    w.open()
    conns = {}
    for topic, typ in (('/robot/joint_states', 'sensor_msgs/msg/JointState'),
                       ('/us/image', 'sensor_msgs/msg/Image'),
                       ('/model/prediction', 'geometry_msgs/msg/PoseArray'),
                       ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')):
        msgdef, digest = type_definition(typ)
        conns[topic] = w.add_connection(topic, typ, msgdef=msgdef, rihs01=digest)
    for k in range(3):
        t_ns = (T0 + k) * 10**9 + 250_000_000
        js = JointState(name=['insertion', 'rotation', 'probe'],
                        position=[0.001 * k, 3.0, 0.001 * k - 1e-3])
        js.header.stamp.sec, js.header.stamp.nanosec = T0 + k, 5
        w.write(conns['/robot/joint_states'], t_ns, serialize_message(js))
        img = Image(height=4, width=4, encoding='mono8', step=4)
        img.header.stamp.sec = T0 + k
        img.data = array.array('B', bytes(16))
        w.write(conns['/us/image'], t_ns + 1, serialize_message(img))
        pa = PoseArray(poses=[Pose() for _ in range(k + 1)])  # a growing sequence
        for i, p in enumerate(pa.poses):
            p.position.x = 0.01 * i
        w.write(conns['/model/prediction'], t_ns + 2, serialize_message(pa))
    diag = DiagnosticArray(status=[DiagnosticStatus(name='tracker', message='ok', values=[
        KeyValue(key='state', value='tracking')])])
    w.write(conns['/diagnostics'], (T0 + 3) * 10**9, serialize_message(diag))
    w.close()


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline='') as f:
        return list(csv.DictReader(f))


def test_bag_export_writes_one_flat_table_per_topic(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    _write(bag)
    out = subprocess.run([sys.executable, '-m', 'needle_tools.bag_cli', 'export', str(bag),
                          '--csv', str(tmp_path / 'csv')], capture_output=True, text=True,
                         timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in (tmp_path / 'csv').iterdir()) == [
        'diagnostics.csv', 'model.prediction.csv', 'robot.joint_states.csv', 'us.image.csv']
    assert f'{tmp_path / "csv" / "robot.joint_states.csv"}  3 rows  (/robot/joint_states)' \
        in out.stdout.splitlines()
    js = _read(tmp_path / 'csv' / 'robot.joint_states.csv')
    assert list(js[0])[:6] == ['time_s', 'header.stamp', 'header.frame_id', 'name[0]',
                               'name[1]', 'name[2]']
    assert [r['time_s'] for r in js] == [f'{T0 + k}.250000000' for k in range(3)]  # seconds
    assert js[2]['header.stamp'] == f'{T0 + 2}.000000005'
    assert (js[1]['name[2]'], float(js[1]['position[0]'])) == ('probe', 0.001)
    img = _read(tmp_path / 'csv' / 'us.image.csv')
    assert img[0]['data.size'] == '16' and not any(c.startswith('data[') for c in img[0])
    pred = _read(tmp_path / 'csv' / 'model.prediction.csv')
    # as many columns as the longest sequence; shorter rows leave them empty
    assert pred[0]['poses[2].position.x'] == '' and float(pred[2]['poses[2].position.x']) == 0.02
    diag = _read(tmp_path / 'csv' / 'diagnostics.csv')
    assert diag[0]['status[0].values[0].value'] == 'tracking'


def test_export_of_a_topic_subset_and_long_sequences(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    _write(bag)
    said: list[str] = []
    got = export_csv(bag / 'bag_0.mcap', tmp_path / 'out', topics=['model/prediction'],
                     max_items=2, log=said.append)
    assert got == {'/model/prediction': (tmp_path / 'out' / 'model.prediction.csv', 3)}
    assert said == ['export: poses has up to 3 items; the first 2 are in the table']
    assert 'poses[2].position.x' not in _read(got['/model/prediction'][0])[0]
    assert csv_name('/a/b_c') == 'a.b_c.csv'


def test_evaluate_writes_the_per_run_table(tmp_path: Path, capsys) -> None:
    runs = [{'scenario': 'obstacle', 'controller': 'nmpc', 'seed': 7, 'error_mm': 0.51,
             'final_tip_mm': [140.0, 0.2], 'flips_mm': [33.0, 71.5], 'clearance_mm': 1.6},
            {'scenario': 'straight', 'controller': 'nmpc', 'seed': 8, 'error_mm': 0.2,
             'final_tip_mm': [140.0, -0.1], 'flips_mm': [], 'clearance_mm': None}]
    cols, rows = run_table(runs)
    assert cols == ['scenario', 'controller', 'seed', 'error_mm', 'final_tip_mm[0]',
                    'final_tip_mm[1]', 'flips_mm', 'clearance_mm']
    assert rows[1]['flips_mm'] == '' and rows[1]['clearance_mm'] == ''
    doc = tmp_path / 'eval.json'
    doc.write_text(json.dumps({'summary': [], 'runs': runs}))
    assert evaluate_main(['--from-json', str(doc), '--csv', str(tmp_path / 'runs.csv')]) == 0
    table = _read(tmp_path / 'runs.csv')
    assert [r['seed'] for r in table] == ['7', '8']
    assert table[0]['flips_mm'] == '33.0 71.5' and table[0]['final_tip_mm[1]'] == '0.2'
    assert f'wrote {tmp_path / "runs.csv"}' in capsys.readouterr().out
