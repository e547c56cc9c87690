"""Parameter descriptors and the one parameter-declaration helper every node uses."""

from typing import Any, Optional, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from needle_common.executor import parameter_override
from needle_common.geometry import PARAMETERS as GEOMETRY_PARAMETERS
from needle_common.geometry import ScenarioGeometry


class ParameterError(InvalidParameterValueException, InvalidParameterTypeException, ValueError):
    """
    A parameter given a value of the wrong type or out of its range, said in one line.

    Still an ``InvalidParameterValueException`` and an ``InvalidParameterTypeException``
    (what rclpy raised) and a ValueError (what a refused choice was), so callers catching those
    keep working; ``run_node`` prints the line
    and exits 2 instead of a traceback.
    """

    def __init__(self, message: str) -> None:
        Exception.__init__(self, message)


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, str):
        return 'string'
    if isinstance(value, (list, tuple)):
        inner = {_type_name(v) for v in value}
        return (inner.pop() + ' array') if len(inner) == 1 else 'array'
    return type(value).__name__


def _wanted(default: Any, lo: Optional[float], hi: Optional[float], units: str,
            choices: Optional[Sequence[str]]) -> str:
    """What a parameter accepts: ``a double in [0, 1] m``, ``a string, one of: a, b``."""
    text = f'{"an" if _type_name(default)[0] in "aeiou" else "a"} {_type_name(default)}'
    if lo is not None:
        text += f' in [{lo:g}, {hi:g}]'
    if units:
        text += f' {units}'
    if choices:
        text += ', one of: ' + ', '.join(choices)
    return text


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

    A value of the wrong type or out of range raises :class:`ParameterError` with one line
    naming the node, the parameter, the value given, its type and what is accepted.
    """
    wanted = _wanted(default, lo, hi, units, choices)
    given = parameter_override(node, name)  # what the node was given
    try:
        value = node.declare_parameter(
            name, default,
            descriptor(description, default, lo, hi, units, read_only, choices)).value
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        shown = given.value if given is not None else '?'
        raise ParameterError(
            f'{node.get_name()}: parameter {name!r} = {shown!r} ({_type_name(shown)}) refused: '
            f'expected {wanted}') from exc
    if choices and value not in choices:
        raise ParameterError(f'{node.get_name()}: parameter {name!r} = {value!r} '
                             f'({_type_name(value)}) refused: '
                             f'expected {wanted}')
    return value


def declare_geometry(node: Node, defaults: Optional[ScenarioGeometry] = None,
                     read_only: bool = True) -> dict[str, Any]:
    """
    Declare the scenario geometry's ``/**`` keys on ``node`` and return their values.

    The descriptions and ranges are ``needle_common.geometry.PARAMETERS`` (one table for every
    node that reads the geometry); the defaults are ``defaults`` (``ScenarioGeometry()``: no
    obstacle).  Build the geometry with ``ScenarioGeometry.from_params`` (it checks the keys
    together).
    """
    values = (defaults or ScenarioGeometry()).as_params()
    return {key: declare(node, key, values[key], desc, lo=lo, hi=hi, units=units,
                         read_only=read_only)
            for key, (desc, lo, hi, units) in GEOMETRY_PARAMETERS.items()}

