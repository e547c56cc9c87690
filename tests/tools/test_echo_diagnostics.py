"""Tier A, issue 15: ``needle_echo echo /diagnostics`` prints each node's status readably."""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import pytest

from needle_tools.echo import format_diagnostics

pytestmark = pytest.mark.core


def _array() -> DiagnosticArray:
    msg = DiagnosticArray(status=[
        DiagnosticStatus(level=b'\x02', name='/robot_driver', message='active: halted: x',
                         values=[KeyValue(key='state', value='active: halted: x'),
                                 KeyValue(key='halt reason', value='tracking lost 0.52 s')]),
        DiagnosticStatus(level=b'\x00', name='/tracker', message='tracking',
                         values=[KeyValue(key='confidence', value='0.91')])])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 500_000_000
    return msg


def test_one_block_per_status_level_name_message_then_aligned_keys() -> None:
    assert format_diagnostics(_array()) == [
        '[ERROR] /robot_driver: active: halted: x  (t 12.500 s)',
        '    state        active: halted: x',
        '    halt reason  tracking lost 0.52 s',
        '[OK] /tracker: tracking  (t 12.500 s)',
        '    confidence  0.91',
    ]


@pytest.mark.parametrize('node', ['tracker', '/tracker'])
def test_node_keeps_one_status(node: str) -> None:
    assert format_diagnostics(_array(), node) == ['[OK] /tracker: tracking  (t 12.500 s)',
                                                  '    confidence  0.91']
    assert format_diagnostics(_array(), 'nmpc') == []
