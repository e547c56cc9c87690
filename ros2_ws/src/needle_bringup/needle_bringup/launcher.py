#!/usr/bin/env python3
"""
Launch the needle-steering graph: every node its own process, the run recorded to an MCAP bag.

Usage::

    needle_launch [--scenario straight|obstacle|PATH.yaml] [--rate R]
        [--nodes us_ingest,tracker] [--no-record] [--runs-dir runs] [--duration S]

(``python -m needle_bringup.launcher`` or ``python scripts/launch.py`` alike.)  Each node runs as
``python -m <module> --ros-args --params-file <run>/params.yaml -r __node:=<name>`` (plus
``-p use_sim_time:=true`` when ``--rate`` != 1).  The recorder (``needle_bag record
--contract``) writes ``runs/<timestamp>/bag`` (rosbag2 MCAP with metadata.yaml).  Start order:
the recorder; every node but the start-last ones (``robot_driver``); once they are up, the
launcher waits until the recorder has matched every publisher of the contract topics in the
graph (its ready file), then starts ``robot_driver`` (a lifecycle node: no stage moves until
activated), waits for the recorder to match its publishers too, and configures and activates
it once its joint states have as many subscribers as the graph had (the driver refuses the
activation, naming why, until then; the launcher retries
for ``ACTIVATE_TIMEOUT_S``, then ends the run with the driver's reason).  A single refreshing
line shows depth, tracked tip, distance to the desired path and rotations so far.  At the end
of the insertion (joint ``insertion`` >= ``max_depth_m``), on ``duration_s`` or on Ctrl-C,
every node gets SIGTERM (then SIGKILL if it hangs), the recorder finalises the bag, and
``report.json`` / ``report.txt`` are written.  A process that dies during the run is reported
by name with its exit code or signal, and the run stops.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
import datetime
import importlib.util
import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Optional, Sequence

import yaml

from needle_bringup.scenarios import known_scenarios, scenario_path, scenarios_dir
from needle_common.geometry import DERIVED as DERIVED_GEOMETRY
from needle_common.geometry import KEYS as GEOMETRY_KEYS
from needle_common.geometry import ScenarioGeometry
from needle_common.leave import leave
from needle_tools.rosargs import split_ros_args

# The node table of docs/CONTRACT.md: launcher name -> python module.
NODE_MODULES: dict[str, str] = {
    'us_sim': 'needle_sim.us_sim_node',
    'plant': 'needle_sim.plant_node',
    'robot_driver': 'needle_robot.robot_driver_node',
    'us_ingest': 'needle_tracking.us_ingest_node',
    'tracker': 'needle_tracking.tracker_node',
    'predictor': 'needle_model.predictor_node',
    'nmpc': 'needle_mpc.nmpc_node',
    'viz': 'needle_viz.viz_node',
    # a real lab (issue 27): OpenIGTLink in (PLUS Server) and out (3D Slicer), a video source
    'igtl_source': 'needle_igtl.igtl_source_node',
    'igtl_sink': 'needle_igtl.igtl_sink_node',
    'video_source': 'needle_igtl.video_source_node',
}
DEFAULT_NODES = ['plant', 'us_sim', 'robot_driver', 'us_ingest', 'tracker', 'predictor', 'nmpc']
# The thread-count variables of the BLAS libraries numpy and scipy load (OpenBLAS, OpenMP).
BLAS_THREAD_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS')
# The node that publishes /clock when the rate is not 1: the driver, whose process runs the
# simulated stages and so their simulated clock (``needle_sim.clock``, the ``sim_clock`` hook of
# ``SimStages``; a hardware backend has none and refuses a rate).  It gets
# ``clock_rate_factor:=rate`` and ``use_sim_time:=false``; every other node
# ``use_sim_time:=true``.
CLOCK_NODE = 'robot_driver'
# Started after every other node of this launcher is up (has its subscriptions), so the
# insertion does not begin while the tracker or the controller are still importing.
START_LAST = ('robot_driver',)
HOLD_NODE = 'robot_driver'  # takes hold_until_subscribers
# Lifecycle nodes: configured and activated by the launcher once started (no stage moves before)
MANAGED_NODES = ('robot_driver',)
ACTIVATE_TIMEOUT_S = 60.0  # wall seconds of refused activations before the run ends
# A refused activation is asked again this much later: the refusals wait on discovery (the
# driver's joint states matched by the graph, its inputs' publishers matched), which ends at
# no moment the launcher can see; 0.2 s (was 0.5) wastes on average 0.1 s after it ended.
ACTIVATE_RETRY_S = 0.2
QUIT_WAIT_S = 3.0  # after SIGQUIT (stacks dumped, default action) before SIGKILL
# Who publishes what (docs/CONTRACT.md): each node is told, for every input a node of this
# launcher publishes, the pid of that process once it is started (``pinned_publishers``
# ``topic=pid``), and before that (robot/joint_states for the nodes started before the
# driver) that only a child of this launcher may (``topic=parent:<launcher pid>``).  A
# publisher from any other process is an impostor (issue 25, docs/faults.md "Trust model").
PUBLISHERS: dict[str, tuple[str, ...]] = {
    'us_sim': ('us/image_raw', 'sim/us_truth'),
    'plant': ('sim/tip_truth', 'sim/needle_shape'),
    # /clock (rate != 1): the simulated stages' clock, published from the driver's process
    'robot_driver': ('robot/joint_states', 'robot/status', 'robot/insertion_speed',
                     'robot/flips', '/clock'),
    'igtl_source': ('us/image_raw', 'probe/pose'),
    'video_source': ('us/image_raw', 'probe/pose'),
    'us_ingest': ('us/image',),
    'tracker': ('tracking/tip', 'tracking/cutting_path'),
    'predictor': ('model/prediction',),
    'nmpc': ('mpc/command', 'mpc/solve_time', 'mpc/depth_limit', 'model/estimate'),
}
# The markers and annotated-image node, added to a simulated graph (plant, tracker and driver
# started here) unless --no-viz or the scenario names its nodes with viz already
VIZ_NODE = 'viz'
VIZ_NEEDS = ('plant', 'tracker', 'robot_driver')
# Source nodes: no subscription of their own, so they are up once they have a publisher
SOURCE_NODES = ('igtl_source', 'video_source')


# ----------------------------------------------------------------------------------------------
# Scenario files
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LaunchConfig:
    """The launcher section of a scenario file (plus the command-line overrides)."""

    scenario: str
    nodes: tuple[str, ...]
    modules: dict[str, str]
    rate: float = 1.0
    max_depth_m: float = 0.14
    duration_s: float = 0.0  # 0: no limit; else run time limit in scenario (sim) seconds
    record: bool = True
    stop_timeout_s: float = 10.0
    desired_path_coeffs: tuple[float, ...] = (0.0,)
    clock_node: str = CLOCK_NODE
    start_last: tuple[str, ...] = START_LAST
    ready_timeout_s: float = 120.0  # wall seconds for the first nodes to come up
    hold_node: str = HOLD_NODE  # the start-last node given hold_until_subscribers
    # wall seconds for the recorder to match the contract publishers before the start-last
    # nodes start anyway (with a message naming what it has not matched)
    recorder_ready_timeout_s: float = 30.0
    # the hold node holds the insertion until at least this many subscribers of its joint
    # states have matched (0: as many as this launcher sees in the graph when it starts it)
    hold_subscribers: int = 0
    end_when_driver_ends: bool = True  # stop the graph when robot/status says 'ended: ...'
    # us/image_raw is recorded only when asked, or when no us_ingest node of this launcher
    # normalises it into us/image (a mono8 simulator's raw frames are byte-identical to the
    # normalised ones: recording both doubled the bag and the recorder's CPU)
    record_raw_images: bool = False
    record_options: tuple[str, ...] = ()  # recorder options (topics, compression, splitting)
    namespace: str = ''  # every node is pushed into it
    ros_args: tuple[str, ...] = ()  # passed to every node after its own --ros-args items

    def __post_init__(self) -> None:
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ValueError(f'rate must be a finite number > 0, got {self.rate}')
        if not self.max_depth_m > 0:
            raise ValueError(f'max_depth_m must be > 0, got {self.max_depth_m}')
        if self.duration_s < 0:
            raise ValueError(f'duration_s must be >= 0, got {self.duration_s}')
        if self.stop_timeout_s <= 0:
            raise ValueError(f'stop_timeout_s must be > 0, got {self.stop_timeout_s}')
        if self.hold_subscribers < 0:
            raise ValueError(f'hold_subscribers must be >= 0, got {self.hold_subscribers}')
        if self.recorder_ready_timeout_s <= 0:
            raise ValueError('recorder_ready_timeout_s must be > 0, got '
                             f'{self.recorder_ready_timeout_s}')
        if not self.nodes:
            raise ValueError('nodes: no node selected')


def load_scenario(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Return ``(launcher_section, ros_params)``: the file minus ``launcher``, as a params file."""
    if not path.exists():
        known = ', '.join(known_scenarios())
        raise ValueError(f'scenario file {path} not found (known scenarios: {known})')
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f'{path}: top level must be a mapping')
    launcher = data.pop('launcher', {}) or {}
    if not isinstance(launcher, dict):
        raise ValueError(f'{path}: launcher section must be a mapping')
    for key, section in data.items():
        if not (isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict)):
            raise ValueError(f'{path}: section {key!r} has no ros__parameters mapping')
    return launcher, data


def apply_overrides(params: dict[str, Any], items: list[str]) -> None:
    """
    Apply ``--set NODE.PARAM=VALUE`` items to the ROS parameters (VALUE parsed as YAML).

    NODE is a node name (its section is created if the scenario has none) or ``/**`` (every
    node).  A malformed item raises ValueError naming it.
    """
    for item in items:
        key, sep, raw = item.partition('=')
        node, dot, name = key.strip().rpartition('.')
        if not sep or not dot or not node or not name or not raw.strip():
            raise ValueError(f'--set {item!r}: expected NODE.PARAM=VALUE, e.g. '
                             'nmpc.period_s=0.1')
        if node != '/**' and not node.replace('_', '').isalnum():
            raise ValueError(f'--set {item!r}: {node!r} is not a node name')
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ValueError(f'--set {item!r}: value is not valid YAML ({exc})') from None
        if isinstance(value, dict) or value is None:
            raise ValueError(f'--set {item!r}: value must be a scalar or a list')
        section = params.setdefault(node, {'ros__parameters': {}})
        section.setdefault('ros__parameters', {})[name] = value


def build_config(path: Path, launcher: dict[str, Any], params: dict[str, Any],
                 args: argparse.Namespace) -> LaunchConfig:
    common = params.get('/**', {}).get('ros__parameters', {})
    if getattr(args, 'max_depth', None) is not None:
        launcher['max_depth_m'] = float(args.max_depth)
        params.setdefault('/**', {'ros__parameters': {}})
        common = params['/**']['ros__parameters']
        common['max_depth_m'] = float(args.max_depth)
    modules = dict(NODE_MODULES)
    extra = launcher.get('modules') or {}
    if not isinstance(extra, dict):
        raise ValueError('launcher.modules must map node names to python modules')
    modules.update({str(k): str(v) for k, v in extra.items()})
    nodes = launcher.get('nodes') or DEFAULT_NODES
    if args.nodes:
        nodes = [n.strip() for n in args.nodes.split(',') if n.strip()]
    unknown = [n for n in nodes if n not in modules]
    if unknown:
        raise ValueError(f'unknown node(s) {", ".join(unknown)} (known: {", ".join(modules)})')
    coeffs = ScenarioGeometry.from_params(common).path_coeffs  # the progress line's path
    return LaunchConfig(
        scenario=str(path), nodes=tuple(nodes), modules=modules,
        rate=float(args.rate if args.rate is not None else launcher.get('rate', 1.0)),
        max_depth_m=float(launcher.get('max_depth_m', common.get('max_depth_m', 0.14))),
        duration_s=float(args.duration if args.duration is not None
                         else launcher.get('duration_s', 0.0)),
        record=not args.no_record and bool(launcher.get('record', True)),
        stop_timeout_s=float(launcher.get('stop_timeout_s', 10.0)),
        desired_path_coeffs=tuple(float(c) for c in coeffs),
        clock_node=str(launcher.get('clock_node', CLOCK_NODE)),
        start_last=tuple(str(n) for n in launcher.get('start_last', START_LAST)),
        ready_timeout_s=float(launcher.get('ready_timeout_s', 120.0)),
        hold_node=str(launcher.get('hold_node', HOLD_NODE)),
        recorder_ready_timeout_s=float(launcher.get('recorder_ready_timeout_s', 30.0)),
        hold_subscribers=int(args.hold_subscribers if getattr(args, 'hold_subscribers', None)
                             is not None else launcher.get('hold_subscribers', 0)),
        end_when_driver_ends=bool(launcher.get('end_when_driver_ends', True)),
        record_raw_images=bool(launcher.get('record_raw_images', False)))


def with_viz(cfg: LaunchConfig) -> LaunchConfig:
    """``cfg`` with the ``viz`` node added when it starts a simulated graph (``VIZ_NEEDS``)."""
    from dataclasses import replace

    if (VIZ_NODE in cfg.nodes or not set(VIZ_NEEDS) <= set(cfg.nodes)
            or not module_available(cfg.modules.get(VIZ_NODE, ''))):
        return cfg
    return replace(cfg, nodes=cfg.nodes + (VIZ_NODE,))


def record_exclude(cfg: LaunchConfig) -> list[str]:
    """
    The recorder's image options for this launch: one copy of each image stream by default.

    None with ``record_raw_images`` or without a us_ingest node here (us/image_raw is then the
    only copy); ``--exclude us/image_raw`` when this launcher also runs us_sim (its mono8 raw
    frames are byte-identical to the normalised ones); otherwise (a real probe, another
    encoding) ``--dedupe-raw``: a raw frame is recorded only where it differs.
    """
    if cfg.record_raw_images or 'us_ingest' not in cfg.nodes:
        return []
    if 'us_sim' in cfg.nodes:
        return ['--exclude', r'^/us/image_raw$']
    return ['--dedupe-raw', '/us/image_raw:/us/image']


# ----------------------------------------------------------------------------------------------
# Parameters: params files, the scenario geometry, checks against the declared parameters
# ----------------------------------------------------------------------------------------------

# The scenario geometry, given once under ``/**`` (``needle_common.geometry.KEYS``): every node
# that needs it (nmpc, viz, igtl_sink) declares these names, the progress line and the report
# read them; nobody renames them or derives the desired path a second way (GEOMETRY_KEYS).
# set by the launcher itself after the checks (run(), start())
LAUNCHER_KEYS = ('real_time_factor',)


def _node_of(section: str) -> str:
    """The node name of a params-file section: ``nmpc``, ``/nmpc``, ``/ns/nmpc``, ``/**/nmpc``."""
    return section if section == '/**' else section.rstrip('/').rsplit('/', 1)[-1]


def merge_params_file(params: dict[str, Any], path: Path) -> None:
    """
    Layer a standard ROS 2 params file over the scenario's parameters (its values win).

    Sections are matched by node name (``nmpc``, ``/nmpc``, ``/ns/nmpc`` and ``/**/nmpc`` are
    all the nmpc's); ``/**`` is every node's.  Raises ValueError naming a malformed file.
    """
    if not path.exists():
        raise ValueError(f'--params-file {path}: no such file')
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f'--params-file {path}: top level must be a mapping')
    for key, section in data.items():
        if not (isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict)):
            raise ValueError(f'--params-file {path}: section {key!r} has no ros__parameters '
                             'mapping')
        node = _node_of(str(key))
        target = params.setdefault(node, {'ros__parameters': {}})
        target.setdefault('ros__parameters', {}).update(section['ros__parameters'])


def check_geometry(params: dict[str, Any]) -> ScenarioGeometry:
    """
    The scenario geometry of ``/**`` (its one definition), checked.

    ValueError naming the key: a malformed value (``needle_common.geometry``), the derived
    ``desired_path_coeffs``, or a geometry key in a node's section (give it once, in ``/**``).
    """
    common = params.get('/**', {}).get('ros__parameters', {})
    geometry = ScenarioGeometry.from_params(common)
    for section, body in params.items():
        values = (body or {}).get('ros__parameters', {}) if section != '/**' else {}
        for key in (*GEOMETRY_KEYS, DERIVED_GEOMETRY):
            if key in values:
                raise ValueError(f'{section}.{key}: give the scenario geometry once, in '
                                 f'/**.{key} (needle_common.geometry; the desired path is '
                                 'derived from it)')
    return geometry


# The image's pixel size: the node that makes the frames (or reads them from a machine or a
# file) and the nodes that turn pixels into metres must agree, or every tip is scaled wrongly
# without an error.  ``sensor_msgs/Image`` cannot carry it, so the launcher checks it.
PIXEL_SOURCES = ('us_sim', 'igtl_source', 'video_source')
PIXEL_READERS = ('tracker',)
PIXEL_DISPLAY = 'viz'  # draws the tracker's tips on the frames: takes the tracker's when not given


def check_pixel_size(nodes: Sequence[str], params: dict[str, Any],
                     table: Optional[dict[str, dict[str, Any]]] = None) -> Optional[float]:
    """
    The one ``pixel_size_m`` of the launched image nodes (None: no image node), checked.

    Each node's value is its section's, else ``/**``'s, else its declared default.  The
    sources (``PIXEL_SOURCES``, and ``us_ingest`` with ``source: file``) and the tracker must
    agree: ValueError naming each node's value and where it came from.  The viz node, when
    not given one, is given the tracker's (set in ``params``).
    """
    table = declared_table() if table is None else table
    common = params.get('/**', {}).get('ros__parameters', {})

    def own(node: str) -> dict[str, Any]:
        return (params.get(node) or {}).get('ros__parameters', {}) or {}

    def value(node: str) -> tuple[float, str]:
        if 'pixel_size_m' in own(node):
            return float(own(node)['pixel_size_m']), f'{node}.pixel_size_m'
        if 'pixel_size_m' in common:
            return float(common['pixel_size_m']), '/**.pixel_size_m'
        return float(table[node]['parameters']['pixel_size_m']['default']), 'default'

    sources = [n for n in PIXEL_SOURCES if n in nodes]
    if 'us_ingest' in nodes and own('us_ingest').get('source', common.get('source')) == 'file':
        sources.append('us_ingest')
    checked = sources + [n for n in PIXEL_READERS if n in nodes]
    if PIXEL_DISPLAY in nodes and ('pixel_size_m' in own(PIXEL_DISPLAY)
                                   or 'pixel_size_m' in common or not checked):
        checked.append(PIXEL_DISPLAY)
    values = {n: value(n) for n in checked if n in table}
    if not values:
        return None
    first = next(iter(values.values()))[0]
    if any(not math.isclose(v, first, rel_tol=1e-9) for v, _ in values.values()):
        shown = ', '.join(f'{n} {v:g} m ({where})' for n, (v, where) in values.items())
        raise ValueError(f'pixel_size_m differs between the image nodes: {shown}; one image, '
                         'one pixel size: give it once, in /**.pixel_size_m')
    if PIXEL_DISPLAY in nodes and PIXEL_DISPLAY not in values:
        params.setdefault(PIXEL_DISPLAY, {'ros__parameters': {}}).setdefault(
            'ros__parameters', {})['pixel_size_m'] = first
    return first


def declared_table() -> dict[str, dict[str, Any]]:
    """
    The generated table of declared parameters (``scripts/gen_parameters.py``).

    A data file, ``share/needle_bringup/config/declared_parameters.json``, found through the
    ament index as the scenario files are.
    """
    path = scenarios_dir().parent / 'declared_parameters.json'
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f'{path}: cannot read the declared-parameter table ({exc}); run '
                         'python scripts/gen_parameters.py') from None


def nearest(name: str, candidates: Sequence[str]) -> Optional[str]:
    """The candidate closest to ``name`` (difflib), or None when nothing is close."""
    import difflib

    found = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.5)
    return found[0] if found else None


def yaml_type(value: Any) -> str:
    """
    The ROS parameter type rcl gives a YAML value: ``double``, ``integer_array``, ...

    As rcl's YAML parser: ``1`` is an integer, ``1.0`` a double, a list takes the type of its
    items (``mixed`` when they differ: rcl refuses such a list; ``array`` when empty).
    """
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, str):
        return 'string'
    if isinstance(value, list):
        inner = {yaml_type(v) for v in value}
        if not inner:
            return 'array'
        return f'{inner.pop()}_array' if len(inner) == 1 else 'mixed'
    return type(value).__name__


def type_error(where: str, value: Any, declared: str) -> Optional[str]:
    """
    Why rclpy would refuse ``value`` for a parameter declared ``declared``, or None.

    ros2's behaviour, kept here: no coercion.  rclpy (like rclcpp) refuses an integer for a
    double at declaration (``Trying to set parameter 'x' to '1' of type 'INTEGER', expecting
    type 'DOUBLE'``); the launcher says so before any node starts instead of the node 15 s
    into the run.  An empty list passes for any array type.
    """
    given = yaml_type(value)
    if given == declared or (given == 'array' and declared.endswith('_array')):
        return None
    hint = ''
    if declared == 'double' and given == 'integer':
        hint = f' (write {value}.0: ros2 takes no integer for a double)'
    elif declared == 'double_array' and given in ('integer_array', 'mixed'):
        hint = ' (write every item with a decimal point: ros2 takes no integer for a double)'
    elif given == 'mixed':
        hint = ' (the items of a list must all have one type)'
    return (f"parameter '{where}' = {value!r} ({given.replace('_', ' ')}) refused: declared "
            f"{'an' if declared[0] in 'aeiou' else 'a'} {declared.replace('_', ' ')}{hint}")


def check_parameters(params: dict[str, Any], modules: dict[str, str],
                     table: Optional[dict[str, dict[str, Any]]] = None) -> list[str]:
    """
    Check every parameter key against what the nodes declare; return the errors (none: ok).

    A section must name a node the launcher knows; a key of a node whose module is the one
    the table was made from must be declared by it; a ``/**`` key must be declared by some
    node (or be the scenario geometry).  Each error names the key and the nearest declared one.
    A declared key's value must have the declared type (``type_error``: no coercion, as ros2).
    Nodes of other modules (``launcher.modules`` replacements) are not checked.
    """
    table = declared_table() if table is None else table
    every = sorted({p for t in table.values() for p in t['parameters']} | set(GEOMETRY_KEYS)
                   | set(LAUNCHER_KEYS))
    errors = []
    checked = {n: t for n, t in table.items() if modules.get(n) == t['module']}
    for section, body in params.items():
        values = (body or {}).get('ros__parameters', {})
        keys = list(values)
        if section == '/**':
            for key in keys:
                if key not in every:
                    near = nearest(key, every)
                    errors.append(f"unknown parameter '/**.{key}': no node declares '{key}'"
                                  + (f" (nearest declared: '{near}')" if near else ''))
                    continue
                # every node that declares it takes it: each checks its type
                for node, entry in sorted(checked.items()):
                    row = entry['parameters'].get(key)
                    why = row and type_error(f'/**.{key}', values[key], row['type'])
                    if why:
                        errors.append(f'{why} by {node}')
                        break
            continue
        node = _node_of(section)
        if node not in modules:
            near = nearest(node, list(modules))
            errors.append(f"unknown node '{node}' (parameters {', '.join(keys) or 'none'})"
                          + (f" (nearest node: '{near}')" if near else '')
                          + f"; nodes: {', '.join(modules)}")
            continue
        entry = table.get(node)
        if entry is None or entry['module'] != modules[node]:
            continue
        for key in keys:
            if key not in entry['parameters']:
                near = nearest(key, list(entry['parameters']))
                errors.append(f"unknown parameter '{node}.{key}': {node} declares no '{key}'"
                              + (f" (nearest declared: '{near}')" if near else ''))
                continue
            why = type_error(f'{node}.{key}', values[key], entry['parameters'][key]['type'])
            if why:
                errors.append(why)
    return errors


def namespace_args(namespace: str) -> list[str]:
    """``--ros-args`` items that put a node in ``namespace`` (none for the root)."""
    ns = namespace.strip()
    if not ns or ns == '/':
        return []
    return ['-r', '__ns:=' + (ns if ns.startswith('/') else '/' + ns)]


def record_options(args: argparse.Namespace, launcher: dict[str, Any]) -> tuple[str, ...]:
    """The recorder's options of this launch: topics, exclude, compression, splitting."""
    out: list[str] = []
    topics = args.record_topics or launcher.get('record_topics') or []
    if topics:
        out += ['--topics', *[str(t) for t in topics]]
    exclude = args.record_exclude or launcher.get('record_exclude')
    if exclude:
        out += ['--exclude', str(exclude)]
    compression = args.compression or launcher.get('compression')
    if compression:
        out += ['--compression', str(compression)]
    size = args.max_bag_size if args.max_bag_size is not None else launcher.get('max_bag_size')
    if size:
        out += ['--max-bag-size', str(int(size))]
    dur = (args.max_bag_duration if args.max_bag_duration is not None
           else launcher.get('max_bag_duration_s'))
    if dur:
        out += ['--max-bag-duration', str(float(dur))]
    # an archive bag (frames as CompressedImage and/or every N-th); lossless by default
    image_format = getattr(args, 'record_image_format', None) or launcher.get(
        'record_image_format')
    if image_format:
        out += ['--image-format', str(image_format)]
    every = getattr(args, 'record_image_every', None) or launcher.get('record_image_every')
    if every and int(every) > 1:
        out += ['--image-every', str(int(every))]
    return tuple(out)


def record_args(cfg: LaunchConfig) -> list[str]:
    """
    The recorder's arguments of this launch: ``record_exclude`` plus the recording options.

    Two excludes (the raw images and the user's) become one regular expression.
    """
    opts = list(cfg.record_options)
    raw = record_exclude(cfg)
    if raw[:1] == ['--exclude'] and '--exclude' in opts:
        i = opts.index('--exclude')
        opts[i + 1] = f'(?:{raw[1]})|(?:{opts[i + 1]})'
        return opts + (['--namespace', cfg.namespace] if cfg.namespace else [])
    return raw + opts + (['--namespace', cfg.namespace] if cfg.namespace else [])


def add_launch_arguments(parser: argparse.ArgumentParser) -> None:
    """The launcher's recording and parameter options (beside the scenario's)."""
    parser.add_argument('--params-file', action='append', default=[], metavar='FILE',
                        help='a standard ROS 2 params YAML layered over the scenario '
                        '(repeatable; later files win; --set wins over all)')
    parser.add_argument('--namespace', default='', help='push every node into this namespace')
    parser.add_argument('--record-topics', nargs='+', metavar='TOPIC',
                        help='record only these topics')
    parser.add_argument('--record-exclude', metavar='REGEX',
                        help='do not record topics matching REGEX')
    parser.add_argument('--record-raw-images', action='store_true',
                        help='record us/image_raw as well as us/image (default: us/image only '
                        'while a us_ingest node normalises the raw frames)')
    parser.add_argument('--compression', choices=('zstd', 'lz4', 'none'),
                        help='MCAP chunk compression of the bag (default zstd)')
    parser.add_argument('--max-bag-size', type=int, metavar='BYTES',
                        help='split the bag into files of about BYTES')
    parser.add_argument('--max-bag-duration', type=float, metavar='S',
                        help='split the bag every S seconds')
    parser.add_argument('--record-image-format', metavar='png|jpeg[:Q]',
                        help='an archive bag: frames stored as CompressedImage (default: '
                        'lossless sensor_msgs/Image)')
    parser.add_argument('--record-image-every', type=int, metavar='N',
                        help='an archive bag: every N-th frame of each image topic')


def prepare_parameters(args: argparse.Namespace, params: dict[str, Any],
                       modules: dict[str, str]) -> None:
    """Params files, ``--set``, the geometry, then the check (ValueError listing errors)."""
    for f in args.params_file:
        merge_params_file(params, Path(f))
    apply_overrides(params, args.set)
    check_geometry(params)
    errors = check_parameters(params, modules)
    if errors:
        raise ValueError('\nlaunch: '.join(errors))


def launcher_modules(launcher: dict[str, Any]) -> dict[str, str]:
    """The node table with the scenario's ``launcher.modules`` (as ``build_config``)."""
    extra = launcher.get('modules') or {}
    if not isinstance(extra, dict):
        raise ValueError('launcher.modules must map node names to python modules')
    return {**NODE_MODULES, **{str(k): str(v) for k, v in extra.items()}}


def node_ros_args(cfg: LaunchConfig) -> list[str]:
    """The user's ``--ros-args ...`` items for every node (without the leading flag)."""
    return [a for a in cfg.ros_args if a != '--ros-args']


def with_launch_options(cfg: LaunchConfig, args: argparse.Namespace, launcher: dict[str, Any],
                        ros_args: Sequence[str]) -> LaunchConfig:
    """``cfg`` with the recording options, the namespace and the pass-through ROS args."""
    from dataclasses import replace

    return replace(cfg, record_options=record_options(args, launcher),
                   namespace=args.namespace, ros_args=tuple(ros_args),
                   record_raw_images=cfg.record_raw_images or args.record_raw_images)


def module_available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


# ----------------------------------------------------------------------------------------------
# Processes
# ----------------------------------------------------------------------------------------------


def pin_topics(nodes: Sequence[str], started: dict[str, int],
               launcher_pid: Optional[int] = None) -> dict[str, str]:
    """
    The pins of this launcher's graph: topic -> ``pid`` or ``parent:<launcher pid>``.

    ``nodes``: the nodes this launcher starts; ``started``: those started so far (name ->
    pid).  A topic a started node publishes (``PUBLISHERS``) is pinned to its pid; one a node
    of this launcher will publish, to this launcher's children.  Topics no node of this
    launcher publishes (another launcher's, a node started by hand) stay unpinned.
    """
    parent = f'parent:{launcher_pid or os.getpid()}'
    out: dict[str, str] = {}
    for name in nodes:
        for topic in PUBLISHERS.get(name, ()):
            key = topic.lstrip('/')
            out[key] = str(started[name]) if name in started else out.get(key, parent)
    return out


def pin_args(nodes: Sequence[str], started: dict[str, int],
             launcher_pid: Optional[int] = None) -> list[str]:
    """The ``-p pinned_publishers:=[...]`` items of ``pin_topics`` (none when empty)."""
    pins = pin_topics(nodes, started, launcher_pid)
    if not pins:
        return []
    return ['-p', 'pinned_publishers:=[' + ','.join(f'"{t}={v}"' for t, v in pins.items())
            + ']']


def _die_with_parent() -> None:
    """Child preexec: get SIGTERM if the launcher dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        import ctypes

        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:
        pass


def describe_exit(code: Optional[int]) -> str:
    if code is None:
        return 'still running'
    if code < 0:
        try:
            return f'killed by signal {signal.Signals(-code).name}'
        except ValueError:
            return f'killed by signal {-code}'
    return f'exited with code {code}'


@dataclass
class Child:
    name: str
    cmd: list[str]
    log_path: Path
    proc: Optional[subprocess.Popen] = None
    returncode: Optional[int] = None
    died_during_run: bool = False
    escalation: str = ''  # '', 'SIGTERM', 'SIGKILL': what it took to stop it
    stop_s: Optional[float] = None  # wall s from the SIGTERM to its exit

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open('wb')
        self.proc = subprocess.Popen(self.cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_die_with_parent)
        log.close()

    def poll(self) -> Optional[int]:
        if self.proc is not None and self.returncode is None:
            self.returncode = self.proc.poll()
        return self.returncode

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(errors='replace').rstrip().splitlines()
        except OSError:
            return ''
        return '\n'.join('    | ' + t for t in text[-lines:])

    def report(self) -> dict[str, Any]:
        return {'name': self.name, 'pid': self.proc.pid if self.proc else None,
                'returncode': self.returncode, 'how': describe_exit(self.returncode),
                'died_during_run': self.died_during_run, 'escalation': self.escalation,
                'stop_s': self.stop_s, 'log': str(self.log_path)}


def stop_children(children: Sequence[Child], timeout_s: float) -> None:
    """
    SIGTERM every live child; SIGQUIT what is alive after ``timeout_s``; SIGKILL last.

    SIGTERM, not SIGINT: rclpy's SIGTERM handler shuts the context down and ``spin`` returns
    (the node exits 0), whereas SIGINT raises KeyboardInterrupt asynchronously, which can land
    inside rclpy's C++ message take and end the process with a RuntimeError (seen once in the
    tracker while frames were arriving).  A node that ignores SIGTERM (issue 25: blocked in a
    C call) gets SIGQUIT: faulthandler (``needle_common.node.arm_stop_watchdogs``) writes every
    thread's stack into its log and the default action ends it, without the GIL; SIGKILL only
    if even that fails (a process that is not one of our nodes).
    """
    live = [c for c in children if c.proc is not None and c.poll() is None]
    t0 = time.monotonic()
    for sig, label, wait_s in ((signal.SIGTERM, '', timeout_s),
                               (signal.SIGQUIT, 'SIGQUIT', QUIT_WAIT_S),
                               (signal.SIGKILL, 'SIGKILL', 5.0)):
        if not live:
            return
        for c in live:
            if label:
                c.escalation = label
            try:
                c.proc.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while live and time.monotonic() < deadline:
            time.sleep(0.01)  # polling the exits (no event to wait on for several children)
            still = [c for c in live if c.poll() is None]
            for c in live:
                if c not in still:
                    c.stop_s = time.monotonic() - t0
            live = still


# ----------------------------------------------------------------------------------------------
# Progress
# ----------------------------------------------------------------------------------------------


@dataclass
class Progress:
    """What the launcher's small node has seen of the run."""

    coeffs: tuple[float, ...] = (0.0,)
    depth_m: Optional[float] = None
    rotation_rad: Optional[float] = None
    turned_rad: float = 0.0
    tip: Optional[tuple[float, float, float]] = None
    plan: Optional[list[float]] = None
    status: str = ''
    counts: dict[str, int] = field(default_factory=dict)

    def on_joints(self, names: Sequence[str], positions: Sequence[float]) -> None:
        self.counts['joint_states'] = self.counts.get('joint_states', 0) + 1
        pos = dict(zip(names, positions))
        if 'insertion' in pos and math.isfinite(pos['insertion']):
            self.depth_m = float(pos['insertion'])
        if 'rotation' in pos and math.isfinite(pos['rotation']):
            r = float(pos['rotation'])
            if self.rotation_rad is not None:
                self.turned_rad += abs(r - self.rotation_rad)
            self.rotation_rad = r

    @property
    def rotations(self) -> int:
        """Bevel flips (180 degrees each) performed so far."""
        return int(math.floor(self.turned_rad / math.pi + 0.5))

    def path_error_m(self) -> Optional[float]:
        if self.tip is None:
            return None
        x, y = self.tip[0], self.tip[1]
        desired = sum(c * x ** i for i, c in enumerate(self.coeffs))
        return abs(y - desired)

    def line(self, elapsed_s: float) -> str:
        def mm(v: Optional[float], fmt: str = '6.2f') -> str:
            return '--' if v is None else format(v * 1e3, fmt)

        tip = ('--' if self.tip is None
               else f'x {self.tip[0] * 1e3:.1f} y {self.tip[1] * 1e3:+.2f} mm')
        plan = '--' if self.plan is None else '[' + ' '.join(
            f'{d * 1e3:.0f}' for d in self.plan[:4]) + ('..' if len(self.plan) > 4 else '') + ']'
        text = (f't {elapsed_s:6.1f} s | depth {mm(self.depth_m)} mm | tip {tip} | '
                f'path err {mm(self.path_error_m(), ".2f")} mm | rotations {self.rotations} | '
                f'plan mm {plan}')
        return text + (f' | {self.status}' if self.status else '')

    def summary(self) -> dict[str, Any]:
        return {'depth_m': self.depth_m, 'tip_m': list(self.tip) if self.tip else None,
                'path_error_m': self.path_error_m(), 'rotations': self.rotations,
                'last_plan_m': self.plan, 'status': self.status, 'counts': dict(self.counts)}


def make_progress_node(progress: Progress, nodes: Sequence[str] = ()) -> Any:
    from geometry_msgs.msg import PointStamped
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from needle_common.executor import poll
    from needle_common.guards import InputRejector, Pins, SourceGuard

    # Best effort matches reliable and best-effort publishers alike.
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                     reliability=ReliabilityPolicy.BEST_EFFORT)
    node = rclpy.create_node(f'launcher_{os.getpid()}')

    def on_tip(m: PointStamped) -> None:
        progress.counts['tip'] = progress.counts.get('tip', 0) + 1
        p = (m.point.x, m.point.y, m.point.z)
        if all(math.isfinite(v) for v in p):
            progress.tip = p

    def on_cmd(m: Float64MultiArray) -> None:
        progress.counts['command'] = progress.counts.get('command', 0) + 1
        progress.plan = list(m.data)

    def on_status(m: String) -> None:
        progress.status = m.data

    # the progress line, the end of the insertion and the driver's 'ended' come from the one
    # identified publisher of each topic (a second one is refused, and said so)
    # (the two fast streams are polled: taken at each spin_once below, not one wake-up each)
    # pinned to the processes this launcher starts (its children), issue 25
    sources = SourceGuard(node, InputRejector(node), pins=Pins.parse(
        [f'{t}={v}' for t, v in pin_topics(nodes, {}).items()]))
    poll(sources.subscribe(JointState, 'robot/joint_states',
                           lambda m: progress.on_joints(m.name, m.position), qos))
    poll(sources.subscribe(PointStamped, 'tracking/tip', on_tip, qos))
    sources.subscribe(Float64MultiArray, 'mpc/command', on_cmd, qos)
    sources.subscribe(String, 'robot/status', on_status, qos)
    node.sources = sources  # kept with the node (the guard holds the subscriptions' state)
    return node


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------


def spin_once(node: Any, timeout_sec: float) -> None:
    """Spin the launcher's node once on the executor ``run`` added it to (a LeanExecutor)."""
    from needle_common.executor import drain

    node.executor.spin_once(timeout_sec=timeout_sec)
    drain(node)


def make_run_dir(runs_dir: Path) -> Path:
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    run = runs_dir / stamp
    k = 1
    while run.exists():
        run = runs_dir / f'{stamp}-{k}'
        k += 1
    run.mkdir(parents=True)
    return run


def wait_for_line(path: Path, text: str, child: Child, timeout_s: float,
                  cancelled: Callable[[], bool] = lambda: False) -> bool:
    """True once ``text`` is in ``path``; False if ``child`` exits, on a timeout or cancel."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not cancelled():
        if child.poll() is not None:
            return False
        try:
            if text in path.read_text(errors='replace'):
                return True
        except OSError:
            pass
        time.sleep(0.05)
    return False


_STANDARD_TOPICS = ('/rosout', '/parameter_events')


def _own_endpoints(node: Any, children: Sequence[Child], timeout_s: float, cancelled: Any,
                   namespace: str, publishers: bool,
                   tick: Optional[Callable[[], None]] = None) -> tuple[list[str], set[str]]:
    """
    Spin ``node`` until every child's node has a subscription (or a publisher) of its own.

    Returns the names still without one (a child that exited is not waited for) and the topics
    of the endpoints found.  ``tick`` (if given) is called after every spin.
    """
    pending = {c.name: c for c in children}
    topics: set[str] = set()
    deadline = time.monotonic() + timeout_s
    while pending and time.monotonic() < deadline and not cancelled():
        for name, c in list(pending.items()):
            if c.poll() is not None:
                del pending[name]
                continue
            try:
                ends = (node.get_publisher_names_and_types_by_node(name, namespace) if publishers
                        else node.get_subscriber_names_and_types_by_node(name, namespace))
            except Exception:  # noqa: BLE001 - the node is not in the graph yet
                continue
            own = {t for t, _ in ends if t not in _STANDARD_TOPICS}
            if own:
                topics |= own
                del pending[name]
        spin_once(node, timeout_sec=0.1)
        if tick is not None:
            tick()
    return sorted(pending), topics


def wait_until_up(node: Any, children: Sequence[Child], timeout_s: float,
                  cancelled: Any, namespace: str = '/',
                  tick: Optional[Callable[[], None]] = None) -> list[str]:
    """
    Spin ``node`` until every child's node has a subscription of its own in the graph.

    A node subscribes its inputs at the end of its constructor (after building its model or
    tracker), so this says it is ready; a source node (``SOURCE_NODES``, no input topic) is
    ready once it has a publisher of its own.  Returns the names still not up (empty: all up); a
    child that exited is not waited for (the run loop reports it).  ``tick`` (if given) is
    called after every spin.
    """
    subs = [c for c in children if c.name not in SOURCE_NODES]
    sources = [c for c in children if c.name in SOURCE_NODES]
    waiting = _own_endpoints(node, subs, timeout_s, cancelled, namespace, False, tick)[0]
    if sources:
        pending = {c.name for c in sources}
        deadline = time.monotonic() + timeout_s
        while pending and time.monotonic() < deadline and not cancelled():
            for c in sources:
                if c.name in pending and (c.poll() is not None or any(
                        t not in _STANDARD_TOPICS for t, _ in _publishers_of(node, c.name,
                                                                              namespace))):
                    pending.discard(c.name)
            spin_once(node, timeout_sec=0.1)
            if tick is not None:
                tick()
        waiting += sorted(pending)
    return waiting


def _publishers_of(node: Any, name: str, namespace: str) -> list[Any]:
    try:
        return node.get_publisher_names_and_types_by_node(name, namespace)
    except Exception:  # noqa: BLE001 - the node is not in the graph yet
        return []


def published_topics(node: Any, children: Sequence[Child], timeout_s: float, cancelled: Any,
                     namespace: str = '/') -> set[str]:
    """
    Spin until every child's node has a publisher of its own in the graph; their topics.

    For the start-last nodes, which publish from construction (a held driver's joint states):
    the recorder must have matched these before anything is activated.  A child that exited or
    does not show within ``timeout_s`` adds nothing.
    """
    return _own_endpoints(node, children, timeout_s, cancelled, namespace, True)[1]


def _read_json(path: Path) -> Optional[dict[str, Any]]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def recorder_shortfall(node: Any, state: dict[str, Any]) -> dict[str, tuple[int, int]]:
    """
    Contract topics whose publishers the recorder has not all matched: ``(matched, expected)``.

    ``state`` is the recorder's ready file, which lists the contract topics it subscribes.  A
    topic's expected publishers are the most that this launcher's node or the recorder sees in
    the graph: either may have discovered a publisher the other has not yet.
    """
    short: dict[str, tuple[int, int]] = {}
    for topic, rec in (state.get('topics') or {}).items():
        matched = int(rec.get('matched', 0))
        expected = max(int(rec.get('in_graph', 0)), node.count_publishers(topic))
        if matched < expected:
            short[topic] = (matched, expected)
    return short


def wait_recorder_ready(node: Any, ready_file: Path, recorder: Child, quiet_s: float,
                        timeout_s: float, cancelled: Any,
                        topics: Optional[set[str]] = None,
                        tick: Optional[Callable[[], None]] = None) -> dict[str, Any]:
    """
    Spin ``node`` until the recorder has matched every contract publisher, for ``quiet_s``.

    The readiness handshake: the recorder rewrites ``ready_file`` whenever the publishers its
    contract subscriptions have matched change (``needle_bag record --ready-file``).  A
    publisher it has not matched is one whose messages would not be recorded, so the insertion
    must not start before.  Returns ``{'ready': bool, 'matched': {topic: [matched,
    expected]}, 'missing': {topic: [matched, expected]}, 'waited_s': s}``; ``missing`` is
    ``{'(no ready file)': [0, 1]}`` if the recorder never wrote it.  ``topics`` limits the wait
    to those contract topics (None: all).  ``tick`` (if given) is called after every spin.
    """
    t0 = time.monotonic()
    ok_since: Optional[float] = None
    state: Optional[dict[str, Any]] = None
    short: dict[str, tuple[int, int]] = {'(no ready file)': (0, 1)}
    while time.monotonic() - t0 < timeout_s and not cancelled() and recorder.poll() is None:
        spin_once(node, timeout_sec=0.05)
        if tick is not None:
            tick()
        state = _read_json(ready_file) or state
        if state is None:
            continue
        short = recorder_shortfall(node, state)
        if topics is not None:
            short = {t: v for t, v in short.items() if t in topics}
        now = time.monotonic()
        if short:
            ok_since = None
        elif ok_since is None:
            ok_since = now
        elif now - ok_since >= quiet_s:
            break
    matched = {}
    for topic, rec in ((state or {}).get('topics') or {}).items():
        m, e = short.get(topic, (rec['matched'], rec['in_graph']))
        if m or e:
            matched[topic] = [m, e]
    return {'ready': not short and ok_since is not None, 'matched': matched,
            'missing': {t: list(v) for t, v in short.items()},
            'waited_s': round(time.monotonic() - t0, 3)}


class SubscriberWatch:
    """
    The subscriber count of ``topic`` in ``node``'s graph and when it last changed.

    ``sample`` is called after every spin of the start-up's waits (their ``tick``), from the
    moment the first nodes are started: the quiet period ``settled_count`` asks for then runs
    during those waits instead of after them.
    """

    def __init__(self, node: Any, topic: str) -> None:
        self.node, self.topic = node, topic
        self.count = node.count_subscribers(topic)
        self.since = time.monotonic()

    def sample(self) -> None:
        m = self.node.count_subscribers(self.topic)
        if m != self.count:
            self.count, self.since = m, time.monotonic()


def settled_count(node: Any, topic: str, quiet_s: float, timeout_s: float,
                  watch: Optional[SubscriberWatch] = None) -> int:
    """
    Spin until the subscriber count of ``topic`` has not changed for ``quiet_s`` seconds.

    A node's subscriptions appear in the graph one after another, so the count seen the moment
    the node is up can still be short by one.  With ``watch`` (the same topic, sampled during
    the waits before) the time it has already been unchanged counts: the count returned has
    not changed for ``quiet_s`` either way, the time since this call began may be shorter.
    """
    if watch is None:
        watch = SubscriberWatch(node, topic)
    watch.sample()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() - watch.since < quiet_s and time.monotonic() < deadline:
        spin_once(node, timeout_sec=0.05)
        watch.sample()
    return watch.count


def activate_managed(node: Any, name: str, progress: Progress, timeout_s: float,
                     stopped: Any) -> str:
    """
    Configure, then activate the lifecycle node ``name``; '' when active, else why not.

    Driven by the node's state (``get_state``) rather than by the responses alone, so a lost
    response or a refused transition is retried: unconfigured -> configure, inactive ->
    activate, every ``ACTIVATE_RETRY_S`` for ``timeout_s`` wall seconds.  The node names why it
    refuses an activation (its joint states not yet matched by the graph, an input without a
    publisher) in robot/status, which is printed when it changes.
    """
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    change = node.create_client(ChangeState, f'/{name}/change_state')
    get = node.create_client(GetState, f'/{name}/get_state')
    deadline = time.monotonic() + timeout_s

    def call(client: Any, request: Any, wait_s: float = 3.0) -> Any:
        """The response, or None (no server, no response within ``wait_s``, stopped)."""
        end = min(deadline, time.monotonic() + wait_s)
        while not client.service_is_ready():
            if stopped() or time.monotonic() > end:
                return None
            spin_once(node, timeout_sec=0.05)
        future = client.call_async(request)
        while not future.done():
            if stopped() or time.monotonic() > end:
                client.remove_pending_request(future)
                return None
            spin_once(node, timeout_sec=0.05)
        return future.result()

    said = ''
    state = 'unknown (no get_state response)'
    try:
        while not stopped() and time.monotonic() < deadline:
            got = call(get, GetState.Request())
            if got is not None:
                state = got.current_state.label
            if state == 'active':
                print(f'launch: {name} activated', flush=True)
                return ''
            if state in ('unconfigured', 'inactive'):
                transition = (Transition.TRANSITION_CONFIGURE if state == 'unconfigured'
                              else Transition.TRANSITION_ACTIVATE)
                res = call(change, ChangeState.Request(transition=Transition(id=transition)))
                if res is not None and res.success:
                    continue  # the next state is asked for at once
            elif got is not None:
                return f'{name} is {state}, cannot be activated'
            t_retry = time.monotonic() + ACTIVATE_RETRY_S
            while time.monotonic() < t_retry and not stopped():
                spin_once(node, timeout_sec=0.05)
            if progress.status and progress.status != said:
                said = progress.status
                print(f'launch: {name} not active yet ({state}): {said}; retrying', flush=True)
        return f'{name} not activated (state {state}; {progress.status or "no status"})'
    finally:
        node.destroy_client(change)
        node.destroy_client(get)


def run(cfg: LaunchConfig, params: dict[str, Any], runs_dir: Path) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from needle_common.executor import make_executor

    missing = [(n, cfg.modules[n]) for n in cfg.nodes if not module_available(cfg.modules[n])]
    if missing:
        for name, module in missing:
            print(f'launch: node {name} not available (module {module} not importable)',
                  file=sys.stderr)
        print('launch: refusing to start an incomplete graph '
              '(choose available nodes with --nodes)', file=sys.stderr)
        return 2

    run_dir = make_run_dir(runs_dir)
    common = params.setdefault('/**', {'ros__parameters': {}})['ros__parameters']
    common['use_sim_time'] = cfg.rate != 1.0
    common['real_time_factor'] = cfg.rate
    params_file = run_dir / 'params.yaml'
    params_file.write_text(yaml.safe_dump(params, sort_keys=False))
    Path(run_dir / 'scenario.yaml').write_text(Path(cfg.scenario).read_text())
    env = dict(os.environ)
    env.setdefault('PYTHONUNBUFFERED', '1')
    # one BLAS thread per node (unless the user says otherwise): the nodes' matrices are small,
    # and a graph of ~8 processes each with OpenBLAS's spinning worker threads oversubscribes
    # the cores (docs/performance.md, 'One BLAS thread per process')
    for var in BLAS_THREAD_VARS:
        env.setdefault(var, '1')

    children: list[Child] = []
    recorder: Optional[Child] = None
    ready_file = run_dir / 'recorder_ready.json'
    recorder_ready: Optional[dict[str, Any]] = None
    if cfg.record:
        recorder = Child('recorder', [sys.executable, '-m', 'needle_tools.bag_cli', 'record',
                                      str(run_dir / 'bag'), '--stats',
                                      str(run_dir / 'recorder.json'),
                                      '--name', f'recorder_{os.getpid()}', '--contract',
                                      '--ready-file', str(ready_file), *record_args(cfg)],
                         run_dir / 'logs' / 'recorder.log')
        recorder.start(env)
        print(f'launch: started recorder (pid {recorder.proc.pid}) -> {run_dir / "bag"}',
              flush=True)
        # (its 'recording to' line is awaited once the first nodes are started, below: the
        # recorder's start-up then runs beside theirs instead of before them)
    stop_requested: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        stop_requested.append(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    ns_args = namespace_args(cfg.namespace)
    rclpy.init(args=['launch'] + (['--ros-args', *ns_args] if ns_args else []),
               signal_handler_options=SignalHandlerOptions.NO)
    progress = Progress(coeffs=cfg.desired_path_coeffs)
    node = make_progress_node(progress, cfg.nodes)
    executor = make_executor()
    executor.add_node(node)  # held here: node.executor is a weak reference

    def start(name: str, extra: Sequence[str] = ()) -> Child:
        cmd = [sys.executable, '-m', cfg.modules[name], '--ros-args',
               '--params-file', str(params_file), '-r', f'__node:={name}',
               *namespace_args(cfg.namespace), *extra,
               *pin_args(cfg.nodes, {c.name: c.proc.pid for c in children
                                     if c.proc is not None}),
               *node_ros_args(cfg)]
        if cfg.rate != 1.0 and name == cfg.clock_node:
            cmd += ['-p', 'use_sim_time:=false', '-p', f'clock_rate_factor:={cfg.rate!r}']
        elif cfg.rate != 1.0:
            cmd += ['-p', 'use_sim_time:=true']
        child = Child(name, cmd, run_dir / 'logs' / f'{name}.log')
        child.start(env)
        children.append(child)
        print(f'launch: started {name} (pid {child.proc.pid}): python -m {cfg.modules[name]}',
              flush=True)
        return child

    first = [n for n in cfg.nodes if n not in cfg.start_last]
    last = [n for n in cfg.nodes if n in cfg.start_last]
    for name in first:
        start(name)
    if recorder is not None and not wait_for_line(
            recorder.log_path, 'recording to', recorder, 30.0,
            lambda: bool(stop_requested)) and not stop_requested:
        # no bag (e.g. it exists): nothing moves; the nodes started so far are stopped
        print(f'launch: recorder failed to start ({describe_exit(recorder.poll())})\n'
              f'{recorder.tail()}', file=sys.stderr, flush=True)
        executor.shutdown(timeout_sec=1.0)
        leave(node)
        stop_children(list(reversed(children)) + [recorder], cfg.stop_timeout_s)
        return 1
    # the joint-state subscribers counted for the held start (below), watched from now on
    joint_subs = SubscriberWatch(node, 'robot/joint_states')
    if first and (last or recorder is not None):
        waiting = wait_until_up(node, [c for c in children], cfg.ready_timeout_s,
                                lambda: bool(stop_requested), node.get_namespace(),
                                tick=joint_subs.sample)
        if waiting:
            print(f'launch: not up after {cfg.ready_timeout_s:g} s: {", ".join(waiting)}; '
                  'starting the rest anyway', file=sys.stderr, flush=True)
        else:
            print(f'launch: {", ".join(first)} up', flush=True)
    if recorder is not None:
        # The readiness handshake: nothing that moves starts before the recorder has matched
        # every publisher of the contract topics in the graph (a best-effort publisher sends
        # only to the readers it has matched; under load discovery takes seconds).
        recorder_ready = wait_recorder_ready(node, ready_file, recorder, 0.5,
                                             cfg.recorder_ready_timeout_s,
                                             lambda: bool(stop_requested),
                                             tick=joint_subs.sample)
        topics = recorder_ready['matched']
        detail = ', '.join(f'{t} {m}/{e}' for t, (m, e) in topics.items())
        if recorder_ready['ready']:
            print(f'launch: recorder ready: matched {len(topics)}/{len(topics)} contract '
                  f'topics' + (f' ({detail})' if detail else ''), flush=True)
        elif recorder.poll() is None and not stop_requested:
            missing = ', '.join(f'{t} {m} of {e}' for t, (m, e) in
                                recorder_ready['missing'].items())
            print(f'launch: recorder not ready after {cfg.recorder_ready_timeout_s:g} s: '
                  f'publishers matched {missing}; starting anyway (the bag misses what they '
                  'publish until the recorder matches them)', file=sys.stderr, flush=True)
    # The robot holds the insertion until every subscriber of its joint states seen now (these
    # nodes, the recorder, the progress node, nodes of other launchers) has matched it, or as
    # many as --hold-subscribers says (another host's processes may not be discovered yet).
    # (settled for 1 s: counted from the last change seen during the waits above)
    n_subs = (max(settled_count(node, 'robot/joint_states', 1.0, 15.0, joint_subs),
                  cfg.hold_subscribers) if last else 0)
    if last and not stop_requested:
        hold = (f' ({cfg.hold_node} holds the insertion until {n_subs} subscribers of '
                'robot/joint_states have matched)' if cfg.hold_node in last and n_subs else '')
        print(f'launch: starting {", ".join(last)}{hold}', flush=True)
    for name in last if not stop_requested else []:
        start(name, ['-p', f'hold_until_subscribers:={n_subs}']
              if name == cfg.hold_node and n_subs > 0 else ())

    if recorder is not None and last and not stop_requested:
        # The start-last nodes publish from construction (a held driver's joint states and
        # status): the handshake again, for their publishers, before anything is activated.
        theirs = published_topics(node, [c for c in children if c.name in last], 10.0,
                                  lambda: bool(stop_requested), node.get_namespace())
        again = wait_recorder_ready(node, ready_file, recorder, 0.2,
                                    cfg.recorder_ready_timeout_s, lambda: bool(stop_requested),
                                    topics=theirs)
        if not again['ready'] and recorder.poll() is None and not stop_requested:
            missing = ', '.join(f'{t} {m} of {e}' for t, (m, e) in again['missing'].items())
            print(f'launch: recorder has not matched {", ".join(last)}: publishers matched '
                  f'{missing}; activating anyway', file=sys.stderr, flush=True)
        elif again['ready'] and recorder_ready is not None and recorder_ready['ready']:
            recorder_ready['matched'].update(again['matched'])
    end_reason = ''
    for name in (n for n in last if n in MANAGED_NODES and not stop_requested):
        why = activate_managed(node, name, progress, ACTIVATE_TIMEOUT_S,
                               lambda: bool(stop_requested) or any(
                                   c.poll() is not None for c in children))
        # (a process that died meanwhile is reported by the loop below, by name)
        if why and not stop_requested and all(c.poll() is None for c in children):
            print(f'launch: {why}; ending the run', file=sys.stderr, flush=True)
            end_reason = why
    tty = sys.stdout.isatty()
    t0 = time.monotonic()
    wall_limit = cfg.duration_s / cfg.rate if cfg.duration_s > 0 else math.inf
    last_print = 0.0
    died: list[Child] = []
    try:
        while not end_reason:
            spin_once(node, timeout_sec=0.05)
            now = time.monotonic()
            for c in children + ([recorder] if recorder else []):
                if c.poll() is not None and not c.died_during_run:
                    c.died_during_run = True
                    died.append(c)
            if died:
                end_reason = 'process died: ' + ', '.join(
                    f'{c.name} {describe_exit(c.returncode)}' for c in died)
            elif stop_requested:
                end_reason = f'stopped by {stop_requested[0]}'
            elif progress.depth_m is not None and progress.depth_m >= cfg.max_depth_m - 1e-6:
                end_reason = f'insertion complete (depth {progress.depth_m * 1e3:.2f} mm)'
            elif cfg.end_when_driver_ends and progress.status.startswith('ended'):
                # the driver ended the run (a watchdog hold timed out): stop the graph
                end_reason = f'robot driver {progress.status}'
            elif now - t0 >= wall_limit:
                end_reason = f'duration limit {cfg.duration_s:g} s reached'
            if now - last_print >= (0.2 if tty else 1.0) or end_reason:
                line = progress.line(now - t0)
                print(('\r' + line[:200].ljust(120)) if tty else line, end='' if tty else '\n',
                      flush=True)
                last_print = now
        if tty:
            print()
        for c in died:
            print(f'launch: process {c.name} (pid {c.proc.pid}) died during the run: '
                  f'{describe_exit(c.returncode)}\n{c.tail()}', file=sys.stderr, flush=True)
        print(f'launch: {end_reason}; stopping nodes', flush=True)
    finally:
        executor.shutdown(timeout_sec=1.0)
        leave(node)
        stop_children(list(reversed(children)), cfg.stop_timeout_s)
        if recorder is not None:
            stop_children([recorder], max(cfg.stop_timeout_s, 30.0))
    return write_report(cfg, run_dir, end_reason, children, recorder, progress, t0,
                        recorder_ready)


def write_report(cfg: LaunchConfig, run_dir: Path, end_reason: str, children: list[Child],
                 recorder: Optional[Child], progress: Progress, t0: float,
                 recorder_ready: Optional[dict[str, Any]] = None) -> int:
    procs = [c.report() for c in children + ([recorder] if recorder else [])]
    report: dict[str, Any] = {
        'run_dir': str(run_dir), 'scenario': cfg.scenario, 'rate': cfg.rate,
        'nodes': list(cfg.nodes), 'end_reason': end_reason,
        'wall_time_s': round(time.monotonic() - t0, 3), 'processes': procs,
        'progress': progress.summary(), 'config': asdict(cfg),
    }
    if recorder is not None:
        stats = run_dir / 'recorder.json'
        report['recorder'] = json.loads(stats.read_text()) if stats.exists() else None
        report['recorder_ready'] = recorder_ready
        report['bag'] = str(run_dir / 'bag')
    clean = all(p['returncode'] == 0 and not p['escalation'] for p in procs)
    died = [p for p in procs if p['died_during_run']]
    report['clean_exit'] = clean
    (run_dir / 'report.json').write_text(json.dumps(report, indent=2, default=str))
    lines = [f'run {run_dir}', f'  scenario {cfg.scenario}, rate {cfg.rate:g}, '
             f'{report["wall_time_s"]:.1f} s wall, {end_reason}']
    s = progress.summary()
    if s['depth_m'] is not None:
        lines.append(f"  final depth {s['depth_m'] * 1e3:.2f} mm, rotations {s['rotations']}")
    if s['tip_m'] is not None:
        lines.append(f"  last tracked tip x {s['tip_m'][0] * 1e3:.2f} mm, "
                     f"y {s['tip_m'][1] * 1e3:+.3f} mm, "
                     f"distance to desired path {s['path_error_m'] * 1e3:.3f} mm")
    for p in procs:
        extra = f" (needed {p['escalation']})" if p['escalation'] else ''
        took = f" {p['stop_s']:.2f} s after SIGTERM" if p.get('stop_s') is not None else ''
        lines.append(f"  {p['name']:14s} pid {p['pid']}: {p['how']}{took}{extra}")
    rec = report.get('recorder')
    if rec:
        lines.append(f"  bag {report['bag']}: {rec['messages']} messages on "
                     f"{len(rec['topics'])} topics, dropped {rec['dropped_queue']}, "
                     f"lost in transport {rec['lost_in_transport']}")
    elif recorder is not None:
        lines.append('  recorder statistics missing (the recorder did not finish)')
    text = '\n'.join(lines)
    (run_dir / 'report.txt').write_text(text + '\n')
    print(text, flush=True)
    if died:
        return 1
    return 0 if clean else 1


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description='Launch the needle-steering graph.')
    parser.add_argument('--scenario', default='straight',
                        help='scenario name in config/scenarios or a YAML path')
    parser.add_argument('--rate', type=float, help='real-time factor (default from scenario)')
    parser.add_argument('--nodes', help='comma-separated subset of nodes to start here')
    parser.add_argument('--no-record', action='store_true', help='do not record a bag')
    parser.add_argument('--runs-dir', default='runs', help='parent of run dirs (default: ./runs)')
    parser.add_argument('--duration', type=float, help='run time limit, scenario seconds')
    parser.add_argument('--max-depth', type=float,
                        help='end the insertion at this depth, m (sets max_depth_m of the nodes)')
    parser.add_argument('--hold-subscribers', type=int, metavar='N',
                        help='the robot holds the insertion until at least N subscribers of '
                        'robot/joint_states have matched (default: as many as the graph has '
                        'when it starts; on a second host give the count of the whole graph)')
    parser.add_argument('--no-viz', action='store_true',
                        help='do not add the viz node (markers, annotated image) to the graph')
    parser.add_argument('--list-nodes', action='store_true',
                        help='print the node table and which modules are importable')
    parser.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                        help='override a node parameter of the scenario (repeatable), e.g. '
                        '--set nmpc.period_s=0.1 --set nmpc.t_max_s=0.1')
    add_launch_arguments(parser)
    argv, ros_args = split_ros_args(argv, 'launch')
    args = parser.parse_args(argv)
    try:
        path = scenario_path(args.scenario)
        launcher, params = load_scenario(path)
        prepare_parameters(args, params, launcher_modules(launcher))
        cfg = build_config(path, launcher, params, args)
        cfg = with_launch_options(cfg, args, launcher, ros_args)
        if not args.no_viz:
            cfg = with_viz(cfg)
        check_pixel_size(cfg.nodes, params)
    except (ValueError, yaml.YAMLError) as exc:
        print(f'launch: {exc}', file=sys.stderr)
        return 2
    if args.list_nodes:
        for name, module in cfg.modules.items():
            ok = 'available' if module_available(module) else 'NOT importable'
            print(f'{name:14s} {module:40s} {ok}')
        return 0
    return run(cfg, params, Path(args.runs_dir))


if __name__ == '__main__':
    sys.exit(main())
