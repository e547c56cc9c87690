"""
Tier A, issue 15: the Foxglove layout in the repo names panels and topics that exist.

Every panel of the mosaic is configured; the 3D panel shows ``viz/markers`` in ``tissue``, the
image panel ``us/image_annotated``; every plotted path is a contract topic and a field of its
message type (so the plots fill when a run's bag is opened).
"""

import json
from pathlib import Path
import re

import pytest

from needle_common.contract import CONTRACT_TOPICS
from needle_tools.bag import resolve_msg_class

pytestmark = pytest.mark.core

LAYOUT = (Path(__file__).resolve().parents[2] / 'ros2_ws' / 'src' / 'needle_bringup' / 'config'
          / 'foxglove' / 'needle_steering.json')


def _leaves(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node['first']) + _leaves(node['second'])


def _field_exists(path: str) -> bool:
    topic, _, fields = path.partition('.')
    msg = resolve_msg_class(CONTRACT_TOPICS[topic][0])()
    for part in fields.split('.'):
        m = re.fullmatch(r'(\w+)(\[\d+\])?', part)
        if not m or not hasattr(msg, m.group(1)):
            return False
        value = getattr(msg, m.group(1))
        if m.group(2):
            return isinstance(value, (list, tuple)) or hasattr(value, '__len__')
        msg = value
    return True


def test_the_layout_panels_and_their_topics_exist() -> None:
    doc = json.loads(LAYOUT.read_text())
    panels = doc['configById']
    assert sorted(_leaves(doc['layout'])) == sorted(panels)
    three_d = panels['3D!needle']
    assert three_d['topics']['/viz/markers']['visible'] and three_d['followTf'] == 'tissue'
    assert panels['Image!annotated']['imageMode']['imageTopic'] == '/us/image_annotated'
    assert panels['DiagnosticSummary!health']['topicToRender'] == '/diagnostics'
    plotted = [p['value'] for k, v in panels.items() if k.startswith('Plot!')
               for p in v['paths']]
    assert {p.split('.')[0] for p in plotted} == {'/tracking/tip', '/sim/tip_truth',
                                                  '/mpc/solve_time', '/robot/joint_states'}
    for path in plotted:
        assert _field_exists(path), path
    for topic in ('/viz/markers', '/us/image_annotated', '/diagnostics'):
        assert topic in CONTRACT_TOPICS  # recorded by default
