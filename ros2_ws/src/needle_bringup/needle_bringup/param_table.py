"""
The parameters the graph's nodes declare, read from their ParameterDescriptors.

``collect()`` constructs each node of the launcher's node table in a private rclpy context
(no spinning, no publishing) and reads every declared parameter: type, default, range, units
(the ``[units]`` suffix ``needle_common.parameters.descriptor`` appends), description,
read-only flag and choices.  ``scripts/gen_parameters.py`` writes the result twice: the
table the launcher checks scenario files and ``--set`` against (a data file,
``config/declared_parameters.json``, installed as
``share/needle_bringup/config/declared_parameters.json``) and ``docs/parameters.md``; a test
regenerates both and fails when either is stale.  This module imports the launcher (its node
table); the launcher reads only the data file, so they do not import each other.
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
import re
from typing import Any, Optional

from needle_bringup.launcher import NODE_MODULES

TYPE_NAMES = {1: 'bool', 2: 'integer', 3: 'double', 4: 'string', 5: 'byte_array',
              6: 'bool_array', 7: 'integer_array', 8: 'double_array', 9: 'string_array'}
_UNITS = re.compile(r'^(.*) \[([^\[\]]+)\]$', re.S)


def node_class(module: str) -> type:
    """The rclpy Node subclass a node module defines (the one its ``main`` runs)."""
    from rclpy.node import Node

    mod = importlib.import_module(module)
    found = [c for _, c in inspect.getmembers(mod, inspect.isclass)
             if issubclass(c, Node) and c is not Node and c.__module__ == module]
    if len(found) != 1:
        raise ValueError(f'{module}: expected one Node subclass, found {len(found)}')
    return found[0]


def _plain(value: Any) -> Any:
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return [_plain(v) for v in (value.tolist() if hasattr(value, 'tolist') else value)]
    return value


def describe_node(node: Any) -> dict[str, dict[str, Any]]:
    """Every declared parameter of a live node object: name -> row (see module docstring)."""
    rows = {}
    from rclpy.exceptions import ParameterUninitializedException

    for name in sorted(node.list_parameters([], 0).names):  # every declared one
        desc = node.describe_parameter(name)
        try:
            param = node.get_parameter(name)
            value, type_id = param.value, int(param.type_.value)
        except ParameterUninitializedException:  # declared without a default (not set)
            value, type_id = None, 0
        m = _UNITS.match(desc.description)
        text, units = (m.group(1), m.group(2)) if m else (desc.description, '')
        lo = hi = None
        if desc.floating_point_range:
            lo, hi = desc.floating_point_range[0].from_value, desc.floating_point_range[0].to_value
        elif desc.integer_range:
            lo, hi = desc.integer_range[0].from_value, desc.integer_range[0].to_value
        choices = desc.additional_constraints
        rows[name] = {
            # a parameter without a default (not set) has the type its descriptor declares
            'type': TYPE_NAMES.get(type_id or int(desc.type), 'not set'),
            'default': _plain(value),
            'range': None if lo is None else [lo, hi],
            'units': units,
            'description': text,
            'read_only': bool(desc.read_only),
            'choices': (choices[len('one of: '):].split(', ')
                        if choices.startswith('one of: ') else []),
        }
    return rows


def collect(nodes: dict[str, str]) -> dict[str, dict[str, Any]]:
    """
    Construct every node (name -> module) in a private context; return their parameters.

    Returns ``{node: {'module': module, 'parameters': {name: row}}}``.
    """
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, args=['param_table', '--ros-args', '--log-level', 'warn'])
    out: dict[str, dict[str, Any]] = {}
    try:
        for name, module in nodes.items():
            cls = node_class(module)
            # a node that opens a device, a file or a port takes describe_only: it declares its
            # parameters and opens nothing (the needle_igtl nodes)
            extra = ({'describe_only': True}
                     if 'describe_only' in inspect.signature(cls.__init__).parameters else {})
            node = cls(context=ctx, **extra)
            try:
                out[name] = {'module': module, 'parameters': describe_node(node)}
            finally:
                node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        ctx.destroy()
    return out


def table_json(table: dict[str, dict[str, Any]]) -> str:
    """The text of ``config/declared_parameters.json`` for ``table`` (sorted, one key a line)."""
    return json.dumps(table, indent=1, sort_keys=True) + '\n'


def _fmt(value: Any) -> str:
    if value is None:
        return 'not set'
    if isinstance(value, float):
        return f'{value:g}' if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return f"'{value}'"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return '[' + ', '.join(_fmt(v) for v in value) + ']'
    return str(value)


def markdown(table: dict[str, dict[str, Any]]) -> str:
    """``docs/parameters.md``: one table per node (name, type, default, range, units, text)."""
    out = ['# Node parameters', '', (
        "Generated from the nodes' ParameterDescriptors by `python scripts/gen_parameters.py` "
        '(do not edit; `tests/tools/test_tools_parameters.py` fails when it is stale).  Set '
        'them in a scenario file (`NODE: ros__parameters:`), with `--params-file`, or with '
        '`--set NODE.PARAM=VALUE`; the launcher refuses a name no node declares (exit 2, '
        'naming the nearest declared one).  Read-only parameters apply at start only; '
        '`python scripts/ros.py param set` refuses them, and any value out of range, on a '
        'running node.  The scenario geometry (`/**`: `target_m`, `obstacle_center_m`, '
        '`obstacle_radius_m`, `desired_path_coeffs`) is described in docs/tools.md.'), '']
    for node in sorted(table):
        out += [f'## {node} (`{table[node]["module"]}`)', '',
                '| name | type | default | range | units | description |',
                '|---|---|---|---|---|---|']
        for name, r in table[node]['parameters'].items():
            rng = f'[{_fmt(r["range"][0])}, {_fmt(r["range"][1])}]' if r['range'] else ''
            if r['choices']:
                rng = 'one of ' + ', '.join(f"'{c}'" for c in r['choices'])
            text = r['description'].replace('|', '\\|').replace('\n', ' ')
            if r['read_only']:
                text += ' (read-only)'
            out.append(f'| {name} | {r["type"]} | {_fmt(r["default"])} | {rng} | {r["units"]} '
                       f'| {text} |')
        out.append('')
    return '\n'.join(out)


def outputs(root: Any) -> dict[Any, str]:
    """The generated files under the repository ``root`` and their current content."""
    from pathlib import Path

    table = collect(NODE_MODULES)
    root = Path(root)
    pkg = root / 'ros2_ws' / 'src' / 'needle_bringup'
    return {pkg / 'config' / 'declared_parameters.json': table_json(table),
            root / 'docs' / 'parameters.md': markdown(table)}


def gen_main(argv: Optional[list[str]] = None) -> int:
    """Write (or with ``--check`` compare) the generated files; 1 when one is stale."""
    import argparse
    from pathlib import Path

    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--root', default='.', help='repository root (default: .)')
    parser.add_argument('--check', action='store_true', help='only say whether they are stale')
    args = parser.parse_args(argv)
    stale = []
    for path, text in outputs(Path(args.root)).items():
        if path.exists() and path.read_text() == text:
            continue
        stale.append(path)
        if not args.check:
            path.write_text(text)
            print(f'wrote {path}')
    if args.check and stale:
        print('stale: ' + ', '.join(map(str, stale)) + ' (run python scripts/gen_parameters.py)')
        return 1
    return 0
