"""Parameter descriptors and the one parameter-declaration helper every node uses."""

from typing import Any, Optional, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node


def float_range(lo: float, hi: float, text: str) -> ParameterDescriptor:
    """Descriptor of a float parameter limited to [lo, hi]."""
    return ParameterDescriptor(description=text, floating_point_range=[
        FloatingPointRange(from_value=lo, to_value=hi)])


def int_range(lo: int, hi: int, text: str) -> ParameterDescriptor:
    """Descriptor of an integer parameter limited to [lo, hi]."""
    return ParameterDescriptor(description=text, integer_range=[
        IntegerRange(from_value=lo, to_value=hi, step=1)])


def descriptor(description: str, default: object, lo: Optional[float] = None,
               hi: Optional[float] = None, units: str = '', read_only: bool = False,
               choices: Optional[Sequence[str]] = None) -> ParameterDescriptor:
    """
    The ParameterDescriptor of one parameter: description with units, range, read-only flag.

    A range (``lo``, ``hi``) becomes a floating-point range for a float default and an integer
    range for an int default; ``choices`` of a string parameter are listed in
    ``additional_constraints`` (and checked by ``declare``).
    """
    text = f'{description} [{units}]' if units else description
    d = ParameterDescriptor(description=text, read_only=read_only)
    if (lo is None) != (hi is None):
        raise ValueError('give both lo and hi, or neither')
    if lo is not None:
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            raise TypeError(f'a range needs a numeric default, got {default!r}')
        if isinstance(default, int):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi))]
    if choices:
        d.additional_constraints = 'one of: ' + ', '.join(choices)
    return d


def declare(node: Node, name: str, default: Any, description: str, *,
            lo: Optional[float] = None, hi: Optional[float] = None, units: str = '',
            read_only: bool = False, choices: Optional[Sequence[str]] = None) -> Any:
    """
    Declare one parameter of ``node`` and return its value (the helper every node uses).

    The range is enforced by rclpy (an out-of-range default or override raises
    ``InvalidParameterValueException`` at declaration, a later set is refused); ``choices``
    are checked here (ValueError naming the parameter and the choices).  ``read_only``
    parameters cannot be set at run time (rclpy refuses with a reason).
    """
    value = node.declare_parameter(
        name, default, descriptor(description, default, lo, hi, units, read_only, choices)).value
    if choices and value not in choices:
        raise ValueError(f'parameter {name!r} is {value!r}, must be one of {list(choices)}')
    return value
