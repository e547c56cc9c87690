"""Parameter descriptors and the one parameter-declaration helper every node uses."""

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def float_range(lo: float, hi: float, text: str) -> ParameterDescriptor:
    """Descriptor of a float parameter limited to [lo, hi]."""
    return ParameterDescriptor(description=text, floating_point_range=[
        FloatingPointRange(from_value=lo, to_value=hi)])


def int_range(lo: int, hi: int, text: str) -> ParameterDescriptor:
    """Descriptor of an integer parameter limited to [lo, hi]."""
    return ParameterDescriptor(description=text, integer_range=[
        IntegerRange(from_value=lo, to_value=hi, step=1)])
