"""
Random and malformed ROS messages for fuzz tests, built by introspecting the message class.

Floats are drawn from NaN, +-inf, huge, negative, zero and ordinary values; integers from the
type's edges and small values; sequences get random lengths (often empty or mismatched); strings
are random or empty; nested messages recurse.  Images also get an encoding from a list of valid
and invalid ones and a data buffer whose length rarely matches width x height.
"""

import array
import importlib
from typing import Any

import numpy as np

_FLOATS = (float('nan'), float('inf'), -float('inf'), 1e300, -1e300, -1.0, 0.0, 1e-3, 0.05,
           3.0)
_INT_RANGES = {
    'int8': (-2 ** 7, 2 ** 7 - 1), 'uint8': (0, 255), 'int16': (-2 ** 15, 2 ** 15 - 1),
    'uint16': (0, 2 ** 16 - 1), 'int32': (-2 ** 31, 2 ** 31 - 1), 'uint32': (0, 2 ** 32 - 1),
    'int64': (-2 ** 63, 2 ** 63 - 1), 'uint64': (0, 2 ** 64 - 1), 'octet': (0, 255),
    'char': (0, 255), 'byte': (0, 255),
}
_ENCODINGS = ('mono8', 'mono16', 'rgb8', 'bgr8', 'rgba8', '32FC1', 'yuv422', '', 'garbage')


def _rand_float(rng: np.random.Generator) -> float:
    if rng.random() < 0.5:
        return float(_FLOATS[rng.integers(len(_FLOATS))])
    return float(rng.normal(0.0, 0.1))


def _rand_int(rng: np.random.Generator, kind: str) -> int:
    lo, hi = _INT_RANGES[kind]
    choice = rng.integers(5)
    if choice == 0:
        return lo
    if choice == 1:
        return hi
    return int(np.clip(rng.integers(-3, 2000), lo, hi))


def _element_class(slot: Any) -> Any:
    ns = getattr(slot, 'namespaces', None)
    if ns is None:
        return None
    mod = importlib.import_module('.'.join(ns))
    return getattr(mod, slot.name)


def _value(rng: np.random.Generator, slot: Any, depth: int) -> Any:
    from rosidl_parser import definition as d

    if isinstance(slot, d.BasicType):
        t = slot.typename
        if t in ('float', 'double', 'long double'):
            return _rand_float(rng)
        if t == 'boolean':
            return bool(rng.integers(2))
        return _rand_int(rng, t)
    if isinstance(slot, (d.UnboundedString, d.BoundedString)):
        return ''.join(chr(c) for c in rng.integers(32, 127, rng.integers(0, 12)))
    if isinstance(slot, d.NamespacedType):
        return random_message(_element_class(slot), rng, depth + 1)
    if isinstance(slot, d.Array):
        return [_value(rng, slot.value_type, depth) for _ in range(slot.size)]
    if isinstance(slot, (d.UnboundedSequence, d.BoundedSequence)):
        n = int(rng.choice([0, 1, 2, 3, 5, 30]))
        if isinstance(slot, d.BoundedSequence):
            n = min(n, slot.maximum_size)
        if depth > 3:
            n = min(n, 2)
        vt = slot.value_type
        if isinstance(vt, d.BasicType) and vt.typename in ('uint8', 'octet', 'char', 'byte'):
            return array.array('B', rng.integers(0, 256, n * 97).astype(np.uint8).tobytes())
        return [_value(rng, vt, depth) for _ in range(n)]
    raise TypeError(f'unsupported slot type {slot!r}')


def random_message(cls: Any, rng: np.random.Generator, depth: int = 0) -> Any:
    """Build a random, usually malformed, instance of the rosidl message class ``cls``."""
    msg = cls()
    for (name, _), slot in zip(cls.get_fields_and_field_types().items(), cls.SLOT_TYPES):
        try:
            setattr(msg, name, _value(rng, slot, depth))
        except (AssertionError, ValueError, TypeError, OverflowError):
            pass  # rclpy refused the value (e.g. a bounded type): keep the default
    if cls.__name__ == 'Image' and cls.__module__.startswith('sensor_msgs'):
        msg.encoding = _ENCODINGS[rng.integers(len(_ENCODINGS))]
        if rng.random() < 0.4:  # plausible geometry, data length right or off by a little
            msg.width, msg.height = int(rng.integers(1, 700)), int(rng.integers(1, 500))
            bpp = {'mono8': 1, 'mono16': 2, 'rgb8': 3, 'bgr8': 3, 'rgba8': 4}.get(msg.encoding, 1)
            msg.step = msg.width * bpp + int(rng.choice([0, 0, 1, -1]))
            n = max(0, msg.step * msg.height + int(rng.choice([0, 0, -5, 7])))
            msg.data = array.array('B', rng.integers(0, 256, n).astype(np.uint8).tobytes())
    if cls.__name__ == 'JointState' and rng.random() < 0.4:
        msg.name = ['insertion', 'rotation', 'probe']
        k = int(rng.choice([3, 3, 2, 4]))
        msg.position = [_rand_float(rng) for _ in range(k)]
        msg.velocity = [_rand_float(rng) for _ in range(int(rng.choice([0, 3, 1])))]
    return msg
