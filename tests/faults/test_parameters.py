"""
Parameters of every node, from each parameter's declared range.

Out-of-range values are refused at start (naming the parameter) and at run time (the old value
stays in force).
"""

import math

from faults_nodes import make_node, NODE_KINDS
import pytest
from rcl_interfaces.msg import ParameterType
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter

pytestmark = pytest.mark.node


def _ranged(node: object) -> list[tuple[str, object, float, float]]:
    """(name, kind, lo, hi) of every parameter with a declared numeric range."""
    out = []
    for name in node._parameters:
        desc = node.describe_parameter(name)
        if desc.floating_point_range:
            r = desc.floating_point_range[0]
            out.append((name, ParameterType.PARAMETER_DOUBLE, r.from_value, r.to_value))
        elif desc.integer_range:
            r = desc.integer_range[0]
            out.append((name, ParameterType.PARAMETER_INTEGER, r.from_value, r.to_value))
    return out


def _outside(kind: int, lo: float, hi: float) -> object:
    if kind == ParameterType.PARAMETER_DOUBLE:
        return float(hi) + max(1.0, abs(hi)) if math.isfinite(hi) else float(lo) - 1.0
    return int(hi) + 1


@pytest.mark.parametrize('kind', NODE_KINDS)
def test_runtime_out_of_range_keeps_old_value(kind: str, ros_context: object) -> None:
    node = make_node(kind, ros_context)
    try:
        ranged = _ranged(node)
        assert ranged, f'{kind} declares no ranged parameter'
        for name, ptype, lo, hi in ranged:
            old = node.get_parameter(name).value
            bad = _outside(ptype, lo, hi)
            res = node.set_parameters([Parameter(name, value=bad)])[0]
            assert not res.successful, (kind, name, bad)
            assert node.get_parameter(name).value == old, (kind, name)
            nan = node.set_parameters([Parameter(name, value=float('nan'))])[0] \
                if ptype == ParameterType.PARAMETER_DOUBLE else None
            if nan is not None:
                assert not nan.successful, (kind, name, 'nan')
                assert node.get_parameter(name).value == old
    finally:
        node.destroy_node()


@pytest.mark.parametrize('kind', NODE_KINDS)
def test_start_out_of_range_is_refused_naming_it(kind: str, ros_context: object) -> None:
    probe = make_node(kind, ros_context)
    ranged = _ranged(probe)
    probe.destroy_node()
    name, ptype, lo, hi = ranged[0]
    with pytest.raises(InvalidParameterValueException, match=name):
        make_node(kind, ros_context, [Parameter(name, value=_outside(ptype, lo, hi))])
