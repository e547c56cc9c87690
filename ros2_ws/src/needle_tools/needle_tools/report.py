#!/usr/bin/env python3
"""
Figures of a recorded run (a rosbag2 bag of the contract topics, docs/CONTRACT.md).

    python scripts/report.py runs/<ts>/bag [--out DIR] [--frames 6] [--format png,svg,pdf]

Each figure in each ``--format`` (default png; svg and pdf are vector, for a paper).

Writes into ``--out`` (default: the run directory, i.e. the bag's parent when the bag directory
is called ``bag``, else the bag directory) and prints each path:

- ``trajectories.png``: tracked tip (``tracking/tip``), true tip (``sim/tip_truth``), desired
  path (``desired_path_coeffs`` of the run's scenario/params file), the last and earlier model
  predictions (``model/prediction``, clipped: the y-range comes from the true, tracked and
  desired paths and the obstacle), the executed rotation depths (the driver's
  ``robot/flips``; a bag without it: where ``contract.bevel_sign`` of the
  ``robot/joint_states`` rotation changed), the last plan (``mpc/command``), the obstacle
  and the target; the main axes are not to scale, so a panel beside them shows the obstacle
  region 1:1 (beside, not over them: an inset hid depths 85-140 mm, the end of the path);
- ``error.png``: two panels, the path error (true tip minus desired path against depth, with
  the final value) and the tracking error (tracked minus true tip at the probe depth, RMS);
- ``us_strip.png``: ultrasound frames (``us/image``, else ``us/image_raw``) in which the needle
  is (``sim/us_truth`` in the image, else a tracked tip), two rows, each with the tracked ROI
  (``--roi-size`` px around the tip tracked in that frame), the true centroid and a 5 mm bar.

It also appends the run's figures from the bag's truth to ``report.txt`` of the run directory
(replacing an earlier such section) and prints them: the true final error (against the desired
path and the target), the minimum obstacle clearance and where it occurred, the rotations and
their depths, the tracking RMS against the truth and the decision time p50 / p95 / max
(``mpc/solve_time``).

The bag is read with ``bagtools.BagReader`` (truncated bags are recovered up to the last complete
record).  Scenario geometry comes from ``scenario.yaml`` / ``params.yaml`` next to the bag, or
from ``--obstacle X Y R`` and ``--desired c0 c1 c2 c3`` (m).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import sys
from typing import Any, Optional, Sequence

import numpy as np

from needle_common.contract import bevel_sign
from needle_common.geometry import DERIVED as DERIVED_GEOMETRY
from needle_common.geometry import KEYS as GEOMETRY_KEYS
from needle_common.geometry import ScenarioGeometry
from needle_tools.bag import (
    bag_directory,
    BagError,
    BagReader,
    mcap_files,
    resolve_msg_class,
)

PIXEL_M = 6.3e-5
U0, V0 = 320.0, 240.0


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def load_run(bag: Path) -> dict[str, Any]:
    """
    Deserialize the contract topics of a bag into numpy arrays.

    Returns
    -------
    dict with 'tip' (N, 4: t, x, y, z), 'truth' (N, 4), 'joints' (N, 4: t, insertion, rotation,
    probe), 'predictions' [(t, (M, 2))], 'paths' [(t, (M, 2))], 'commands' [(t, depths)],
    'images' [(t, uint8 HxW)], 'us_truth' (N, 4: t, u, v, -), 'flips' (the driver's executed
    flip depths, its last ``robot/flips``; None when the bag has none), 'note' (truncation note
    or '').
    """
    from rclpy.serialization import deserialize_message

    reader = BagReader(bag)
    out: dict[str, Any] = {'tip': [], 'truth': [], 'joints': [], 'predictions': [], 'paths': [],
                           'commands': [], 'images': [], 'us_truth': [], 'solve_times': [],
                           'estimates': [], 'depth_limits': [], 'flips': None,
                           'note': reader.info.note if reader.info.truncated else ''}
    topics = reader.info.topics
    image_topic = '/us/image' if '/us/image' in topics else '/us/image_raw'
    classes: dict[str, Any] = {}
    for m in reader.messages():
        name = m.topic
        if name not in ('/tracking/tip', '/sim/tip_truth', '/robot/joint_states',
                        '/model/prediction', '/tracking/cutting_path', '/mpc/command',
                        image_topic, '/sim/us_truth', '/mpc/solve_time', '/model/estimate',
                        '/mpc/depth_limit', '/robot/flips'):
            continue
        cls = classes.get(m.msgtype) or resolve_msg_class(m.msgtype)
        if cls is None:
            continue
        classes[m.msgtype] = cls
        msg = deserialize_message(m.data, cls)
        if name in ('/tracking/tip', '/sim/tip_truth', '/sim/us_truth'):
            key = {'/tracking/tip': 'tip', '/sim/tip_truth': 'truth',
                   '/sim/us_truth': 'us_truth'}[name]
            out[key].append((_stamp(msg), msg.point.x, msg.point.y, msg.point.z))
        elif name == '/robot/joint_states':
            pos = dict(zip(msg.name, msg.position))
            if 'insertion' in pos and 'rotation' in pos:
                out['joints'].append((_stamp(msg), pos['insertion'], pos['rotation'],
                                      pos.get('probe', math.nan)))
        elif name in ('/model/prediction', '/tracking/cutting_path'):
            xy = np.array([(p.position.x, p.position.y) for p in msg.poses]).reshape(-1, 2)
            key = 'predictions' if name == '/model/prediction' else 'paths'
            out[key].append((_stamp(msg), xy))
        elif name == '/mpc/command':
            out['commands'].append((m.log_time_ns * 1e-9, list(msg.data)))
        elif name == '/robot/flips':
            out['flips'] = [float(d) for d in msg.data]  # cumulative: the last one counts
        elif name == '/mpc/solve_time':
            out['solve_times'].append(float(msg.data))
        elif name == '/model/estimate' and len(msg.data) >= 3:
            out['estimates'].append((m.log_time_ns * 1e-9, *[float(v) for v in msg.data[:3]]))
        elif name == '/mpc/depth_limit':
            out['depth_limits'].append((m.log_time_ns * 1e-9, float(msg.data)))
        elif name == image_topic:
            if msg.encoding not in ('mono8', '8UC1'):
                continue
            img = np.frombuffer(bytes(msg.data), dtype=np.uint8)
            img = img[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :msg.width]
            out['images'].append((_stamp(msg), img))
    for key in ('tip', 'truth', 'us_truth'):
        out[key] = np.array(out[key], dtype=float).reshape(-1, 4)
    out['joints'] = np.array(out['joints'], dtype=float).reshape(-1, 4)
    return out


def executed_flips(joints: np.ndarray) -> list[float]:
    """Insertion depths [m] where the bevel sign (``contract.bevel_sign``) changed."""
    if joints.shape[0] < 2:
        return []
    sign = np.array([bevel_sign(float(r)) for r in joints[:, 2]])
    idx = np.nonzero(np.diff(sign))[0] + 1
    return [float(joints[i, 1]) for i in idx]


def run_flips(run: dict[str, Any]) -> list[float]:
    """The executed flip depths [m]: the driver's (``robot/flips``), else from the joints."""
    flips = run.get('flips')
    return list(flips) if flips is not None else executed_flips(run['joints'])


def _nearest_rank(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def run_summary(run: dict[str, Any], geo: dict[str, Any], with_floor: bool = True
                ) -> dict[str, Any]:
    """
    The run's figures from the bag's truth (SI units).

    Parameters
    ----------
    run : ``load_run``'s output.
    geo : ``desired_path_coeffs``, ``obstacle_center_m``, ``obstacle_radius_m``, ``target_m``
        (any may be missing).

    Returns
    -------
    dict with (None where the bag or the geometry lacks what it needs) ``final_depth_m``,
    ``final_path_error_m`` (true tip y minus the desired path at the final depth),
    ``final_target_error_m`` (distance of the final true tip to the target), ``clearance_m``
    (least distance of the true tip path to the obstacle's edge; < 0 inside) with
    ``clearance_at_m`` (x, y of the tip there), ``flips_m`` (executed rotation depths),
    ``tracking_rms_m`` / ``tracking_max_m`` / ``tracking_n`` (tracked tip y minus the true tip
    path at the same depth), ``decision_s`` ({'p50', 'p95', 'max', 'n'}), and with
    ``with_floor`` ``floor`` (``reach_floor_of``: the final error reachable on the calibrated
    or nominal model, None without an obstacle scenario's geometry).
    """
    truth, tip = run['truth'], run['tip']
    coeffs = geo.get('desired_path_coeffs')
    out: dict[str, Any] = {'final_depth_m': None, 'final_path_error_m': None,
                           'final_target_error_m': None, 'clearance_m': None,
                           'clearance_at_m': None, 'flips_m': run_flips(run),
                           'tracking_rms_m': None, 'tracking_max_m': None, 'tracking_n': 0,
                           'decision_s': None}
    if truth.size:
        x, y = float(truth[-1, 1]), float(truth[-1, 2])
        out['final_depth_m'] = x
        if coeffs is not None:
            yd = float(np.polynomial.polynomial.polyval(x, np.asarray(coeffs, dtype=float)))
            out['final_path_error_m'] = y - yd
        if geo.get('target_m') is not None:
            tx, ty = (float(v) for v in geo['target_m'])
            out['final_target_error_m'] = math.hypot(x - tx, y - ty)
        radius = float(geo.get('obstacle_radius_m', 0.0) or 0.0)
        center = geo.get('obstacle_center_m')
        if radius > 0.0 and center is not None:
            d = np.hypot(truth[:, 1] - float(center[0]), truth[:, 2] - float(center[1])) - radius
            i = int(np.argmin(d))
            out['clearance_m'] = float(d[i])
            out['clearance_at_m'] = (float(truth[i, 1]), float(truth[i, 2]))
    if truth.size >= 8 and tip.size:
        order = np.argsort(truth[:, 1])
        inside = (tip[:, 1] >= truth[order[0], 1]) & (tip[:, 1] <= truth[order[-1], 1])
        if inside.any():
            e = tip[inside, 2] - np.interp(tip[inside, 1], truth[order, 1], truth[order, 2])
            out['tracking_rms_m'] = float(np.sqrt(np.mean(e ** 2)))
            out['tracking_max_m'] = float(np.max(np.abs(e)))
            out['tracking_n'] = int(inside.sum())
    est = run.get('estimates') or []
    if est:
        _t, theta, std, used = est[-1]
        out['estimate'] = {'n': len(est), 'theta': theta, 'std': std, 'used': used,
                           'used_min': min(e[3] for e in est), 'used_max': max(e[3] for e in est)}
    limits = [v for _t, v in run.get('depth_limits') or []]
    if limits:
        finite = [v for v in limits if math.isfinite(v)]
        out['depth_limit'] = {'n': len(limits), 'limited': len(finite),
                              'last': limits[-1], 'lowest': min(finite) if finite else None}
    times = run.get('solve_times') or []
    if times:
        out['decision_s'] = {'p50': _nearest_rank(times, 0.5), 'p95': _nearest_rank(times, 0.95),
                             'max': max(times), 'n': len(times)}
    if with_floor:
        out['floor'] = reach_floor_of(geo, out.get('estimate'), out.get('clearance_m'))
    return out


def reach_floor_of(geo: dict[str, Any], estimate: Optional[dict[str, Any]] = None,
                   run_clearance_m: Optional[float] = None) -> Optional[dict[str, Any]]:
    """
    The run's reachability floor on a model (``needle_mpc.reach``), or None.

    The best final error any schedule of <= 3 flips reaches from the start with the true path
    1.0 mm from the obstacle's edge.  The true plant of a recorded run is unknown, so the floor
    is computed on the calibrated model (the nominal model with the last bevel-force scale the
    nmpc planned with, ``model/estimate``) when the bag has one, else on the nominal model;
    ``model`` says which.  None without an obstacle, a desired path or a target.

    With the run's true clearance (``run_clearance_m``, when it kept the 1.0 mm) the floor is
    also computed with that clearance as the requirement (``at_clearance_error_m``, on the same
    model): the regret split of ``needle_evaluation.oracle`` on the model, margin = that floor -
    the floor (what the clearance kept beyond 1.0 mm cost), control = the run's error - that
    floor.
    """
    coeffs, center = geo.get('desired_path_coeffs'), geo.get('obstacle_center_m')
    radius, target = geo.get('obstacle_radius_m'), geo.get('target_m')
    if coeffs is None or center is None or not radius or target is None:
        return None
    from needle_model.mechanics import MechanicsModel
    from needle_mpc.controller import controller_model_options
    from needle_mpc.reach import reach_floor
    from needle_mpc.trajectories import DesiredPath, Obstacle

    depth = float(target[0])
    xs = np.linspace(0.0, depth, 281)
    desired = DesiredPath(xs, np.polynomial.polynomial.polyval(xs, np.asarray(coeffs, float)))
    ob = Obstacle(float(center[0]), float(center[1]), float(radius))
    model = MechanicsModel(options=controller_model_options())  # the nmpc's model
    theta, which = 1.0, 'nominal model'
    if estimate is not None and estimate.get('used', 1.0) != 1.0:
        theta = float(estimate['used'])
        which = f'calibrated model (bevel-force scale {theta:.3f} from model/estimate)'
        model = model.with_bevel_force_scale(theta)
    f = reach_floor(model, desired, ob, depth)
    out = {'error_m': f.error_m if math.isfinite(f.error_m) else None, 'flips_m': f.flips_m,
           'clearance_m': f.clearance_m, 'model': which, 'theta': theta,
           'at_clearance_error_m': None, 'at_clearance_required_m': None}
    if run_clearance_m is not None and math.isfinite(run_clearance_m) \
            and run_clearance_m >= 1e-3:
        req = max(math.floor(run_clearance_m * 1e6) / 1e6, 1e-3)
        fa = reach_floor(model, desired, ob, depth, required_m=req)
        out['at_clearance_required_m'] = req
        out['at_clearance_error_m'] = fa.error_m if math.isfinite(fa.error_m) else None
    return out


SUMMARY_HEADER = 'from the bag (needle_report):'


def format_run_summary(s: dict[str, Any]) -> list[str]:
    """``run_summary`` as the lines of report.txt's section (mm, ms)."""
    def mm(v: Optional[float], fmt: str = '.3f') -> str:
        return 'n/a' if v is None else f'{v * 1e3:{fmt}} mm'

    lines = [SUMMARY_HEADER]
    if s['final_depth_m'] is not None:
        lines.append(f"  true final error: {mm(s['final_path_error_m'], '+.3f')} from the "
                     f"desired path at {s['final_depth_m'] * 1e3:.2f} mm depth, "
                     f"{mm(s['final_target_error_m'])} from the target")
    else:
        lines.append('  true final error: n/a (no sim/tip_truth in the bag)')
    fl = s.get('floor')
    if fl is not None:
        text = (f"  reachability floor: {mm(fl['error_m'])} (the best final error of <= 3 "
                f"rotations with the path 1.0 mm from the obstacle, on the {fl['model']}; "
                'the true plant is unknown)')
        if fl['error_m'] is not None and s['final_target_error_m'] is not None:
            text += (f"; this run: {mm(s['final_target_error_m'])}, "
                     f"{mm(s['final_target_error_m'] - fl['error_m'], '+.3f')} from the floor")
        lines.append(text)
        at = fl.get('at_clearance_error_m')
        if at is not None and fl['error_m'] is not None \
                and s['final_target_error_m'] is not None:
            lines.append(f"  the floor at this run's own clearance "
                         f"({mm(fl['at_clearance_required_m'])}): {mm(at)}; of the "
                         f"{mm(s['final_target_error_m'] - fl['error_m'], '+.3f')}, "
                         f"{mm(at - fl['error_m'], '+.3f')} is the clearance kept beyond "
                         f"1.0 mm (margin) and {mm(s['final_target_error_m'] - at, '+.3f')} "
                         'the plan at that clearance (control), on the same model')
    if s['clearance_m'] is not None:
        cx, cy = s['clearance_at_m']
        lines.append(f"  minimum clearance: {mm(s['clearance_m'])} from the obstacle's edge, "
                     f'at depth {cx * 1e3:.2f} mm (tip y {cy * 1e3:+.3f} mm)')
    else:
        lines.append('  minimum clearance: n/a (no obstacle)')
    flips = s['flips_m']
    lines.append(f'  rotations: {len(flips)}'
                 + (' at ' + ', '.join(f'{f * 1e3:.1f}' for f in flips) + ' mm' if flips else ''))
    if s['tracking_rms_m'] is not None:
        lines.append(f"  tracking against the truth: RMS {mm(s['tracking_rms_m'])}, max "
                     f"{mm(s['tracking_max_m'])} ({s['tracking_n']} tips, at the probe depth)")
    else:
        lines.append('  tracking against the truth: n/a')
    d = s['decision_s']
    if d is not None:
        lines.append(f"  decision time: p50 {d['p50'] * 1e3:.1f} ms, p95 {d['p95'] * 1e3:.1f} "
                     f"ms, max {d['max'] * 1e3:.1f} ms ({d['n']} decisions)")
    else:
        lines.append('  decision time: n/a (no mpc/solve_time)')
    e = s.get('estimate')
    if e is not None:
        lines.append(f"  bevel-force scale (model/estimate): theta {e['theta']:.3f} +- "
                     f"{e['std']:.3f} after {e['n']} decisions; planned with "
                     f"{e['used_min']:.3f} to {e['used_max']:.3f} (last {e['used']:.3f})")
    lim = s.get('depth_limit')
    if lim is not None:
        text = (f"  clearance check (mpc/depth_limit): {lim['limited']} of {lim['n']} "
                'decisions limited the depth')
        if lim['lowest'] is not None:
            text += f", lowest limit {lim['lowest'] * 1e3:.2f} mm"
        if math.isfinite(lim['last']):
            text += f"; the last decision stopped the insertion at {lim['last'] * 1e3:.2f} mm"
        lines.append(text)
    return lines


def write_run_summary(report_txt: Path, lines: Sequence[str]) -> None:
    """Append ``lines`` to ``report_txt``, replacing an earlier section of this tool."""
    old = report_txt.read_text().splitlines() if report_txt.is_file() else []
    if SUMMARY_HEADER in old:
        old = old[:old.index(SUMMARY_HEADER)]
    report_txt.write_text('\n'.join(old + list(lines)) + '\n')


def scenario_geometry(bag: Path) -> dict[str, Any]:
    """Obstacle, desired path and target from the run directory's scenario/params file."""
    import yaml

    geo: dict[str, Any] = {}
    bag = bag_directory(bag)
    for d in (bag, bag.parent):
        for fname in ('params.yaml', 'scenario.yaml'):
            f = d / fname
            if not f.is_file():
                continue
            try:
                doc = yaml.safe_load(f.read_text()) or {}
            except yaml.YAMLError:
                continue
            common = (doc.get('/**') or {}).get('ros__parameters', {}) or {}
            for key, value in _geometry_of(common).items():
                geo.setdefault(key, value)
    return geo


def _geometry_of(common: dict[str, Any]) -> dict[str, Any]:
    """The geometry of a ``/**`` section as the report's keys (needle_common.geometry)."""
    if DERIVED_GEOMETRY in common:  # a run from before the geometry had one owner: as given
        return {k: common[k] for k in ('obstacle_center_m', 'obstacle_radius_m',
                                       DERIVED_GEOMETRY, 'target_m') if k in common}
    if not any(k in common for k in GEOMETRY_KEYS):
        return {}
    try:
        g = ScenarioGeometry.from_params(common)
    except ValueError:
        return {}
    out: dict[str, Any] = {'target_m': list(g.target_m),
                           DERIVED_GEOMETRY: list(g.path_coeffs)}
    if g.has_obstacle:
        out['obstacle_center_m'] = list(g.obstacle_center_m)
        out['obstacle_radius_m'] = g.obstacle_radius_m
    return out


def _run_dir(bag: Path) -> Path:
    bag = bag_directory(bag)
    return bag.parent if bag.name == 'bag' else bag


FORMATS = ('png', 'svg', 'pdf')


def trajectory_axes(zoom: bool) -> tuple[Any, Any, Any]:
    """
    The trajectories figure's axes: ``(fig, main, zoom_axes or None)``.

    The 1:1 view of the obstacle region is a panel of its own beside the main axes, not an
    inset over them: the inset used to cover the main axes' upper right, i.e. depths
    85-140 mm, where scenario II's path ends and its final miss is read.
    """
    import matplotlib.pyplot as plt

    if not zoom:
        fig, ax = plt.subplots(figsize=(10, 5))
        return fig, ax, None
    fig, (ax, ins) = plt.subplots(1, 2, figsize=(13, 5),
                                  gridspec_kw={'width_ratios': [3.2, 1.0]})
    return fig, ax, ins


def make_figures(bag: Path, out_dir: Path, n_frames: int = 6, roi_size: int = 75,
                 geometry: Optional[dict[str, Any]] = None,
                 origin_px: tuple[float, float] = (U0, V0),
                 pixel_m: float = PIXEL_M,
                 summary_out: Optional[dict[str, Any]] = None,
                 formats: Sequence[str] = ('png',)) -> list[Path]:
    """
    Write the three figures of a run in each of ``formats``; return their paths.

    ``origin_px`` is the pixel (u0, v0) of y = z = 0 and ``pixel_m`` the pixel size [m]
    (docs/CONTRACT.md defaults), used to draw the tracked ROI into the frames.
    """
    import matplotlib

    matplotlib.use('Agg')
    from matplotlib.patches import Circle, Rectangle
    import matplotlib.pyplot as plt

    run = load_run(bag)
    geo = scenario_geometry(bag)
    geo.update(geometry or {})
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    coeffs = geo.get('desired_path_coeffs')
    radius = float(geo.get('obstacle_radius_m', 0.0) or 0.0)
    center = geo.get('obstacle_center_m')
    tip, truth = run['tip'], run['truth']
    flips = run_flips(run)
    summary = run_summary(run, geo)
    if summary_out is not None:
        summary_out.update(summary)
    x_end = max([0.14] + [float(a[:, 1].max()) for a in (tip, truth) if a.size])

    def desired(x: np.ndarray) -> Optional[np.ndarray]:
        if coeffs is None:
            return None
        return np.polynomial.polynomial.polyval(x, np.asarray(coeffs, dtype=float))

    zoom = radius > 0.0 and center is not None

    def save(fig: Any, stem: str, dpi: int) -> None:
        for fmt in formats:
            p = out_dir / f'{stem}.{fmt}'
            fig.savefig(p, dpi=dpi)
            paths.append(p)
        plt.close(fig)

    # 1. trajectories
    fig, ax, ins = trajectory_axes(zoom)
    xs = np.linspace(0.0, x_end, 300)
    yd = desired(xs)
    # the y-range from what must be read (true, tracked, desired paths, obstacle, target):
    # a runaway prediction is clipped, not allowed to squash the rest
    ys = [a[:, 2] for a in (tip, truth) if a.size] + ([yd] if yd is not None else [])
    if radius > 0.0 and center is not None:
        ys.append(np.array([center[1] - radius, center[1] + radius]))
    if geo.get('target_m') is not None:
        ys.append(np.array([float(geo['target_m'][1])]))
    y_all = np.concatenate(ys) if ys else np.array([0.0])
    y_lo, y_hi = float(np.nanmin(y_all)), float(np.nanmax(y_all))
    pad = max(0.15 * (y_hi - y_lo), 2e-4)
    if yd is not None:
        ax.plot(xs * 1e3, yd * 1e3, 'k--', lw=1.2, label='desired')
    if truth.size:
        ax.plot(truth[:, 1] * 1e3, truth[:, 2] * 1e3, 'C0-', lw=1.8, label='true tip')
    if tip.size:
        ax.plot(tip[:, 1] * 1e3, tip[:, 2] * 1e3, 'C1.', ms=2.5, label='tracked tip')
    preds = run['predictions']
    for k, (_, xy) in enumerate(preds[::max(1, len(preds) // 8)]):
        if xy.shape[0]:
            ax.plot(xy[:, 0] * 1e3, xy[:, 1] * 1e3, 'C2-', lw=0.7, alpha=0.35,
                    label='predictions (clipped)' if k == 0 else None)
    if preds and preds[-1][1].shape[0]:
        xy = preds[-1][1]
        ax.plot(xy[:, 0] * 1e3, xy[:, 1] * 1e3, 'C2-', lw=1.5, label='last prediction')
    for k, f in enumerate(flips):
        ax.axvline(f * 1e3, color='C3', lw=0.8, ls=':', label='rotations' if k == 0 else None)
    if run['commands']:
        for k, f in enumerate(run['commands'][-1][1]):
            if not any(abs(f - e) < 5e-4 for e in flips):
                ax.axvline(f * 1e3, color='C4', lw=0.8, ls='-.',
                           label='last plan' if k == 0 else None)
    if radius > 0.0 and center is not None:
        # a circle in data units: its true size, drawn on axes that are not to scale
        ax.add_patch(Circle((center[0] * 1e3, center[1] * 1e3), radius * 1e3, color='0.5',
                            alpha=0.5, label=f'obstacle ({2 * radius * 1e3:g} mm)'))
    if geo.get('target_m') is not None:
        tx, ty = geo['target_m']
        ax.plot([tx * 1e3], [ty * 1e3], 'kx', ms=9, label='target')
    ax.set_xlim(0.0, x_end * 1e3 * 1.02)
    ax.set_ylim((y_lo - pad) * 1e3, (y_hi + pad) * 1e3)
    ax.set_xlabel('depth x [mm]')
    ax.set_ylabel('deflection y [mm]')
    ax.set_title(f'tip trajectories ({len(flips)} rotations; y stretched'
                 + ('; right: the obstacle region 1:1)' if zoom else ')'))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc='lower left')
    if ins is not None:
        cx, cy = center[0] * 1e3, center[1] * 1e3
        half = max(4.0 * radius * 1e3, 4.0)
        ins.add_patch(Circle((cx, cy), radius * 1e3, color='0.5', alpha=0.5))
        if yd is not None:
            ins.plot(xs * 1e3, yd * 1e3, 'k--', lw=1.0)
        if truth.size:
            ins.plot(truth[:, 1] * 1e3, truth[:, 2] * 1e3, 'C0-', lw=1.5)
        ins.set_xlim(cx - 2 * half, cx + 2 * half)
        ins.set_ylim(cy - half, cy + half)
        ins.set_aspect('equal')
        ins.set_title('obstacle region, 1:1 [mm]', fontsize=8)
        ins.set_xlabel('depth x [mm]', fontsize=8)
        ins.tick_params(labelsize=7)
        ins.grid(alpha=0.3)
    fig.tight_layout()
    save(fig, 'trajectories', 110)

    # 2. path error and tracking error, one panel each
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    if truth.size and coeffs is not None:
        e = truth[:, 2] - desired(truth[:, 1])
        ax1.plot(truth[:, 1] * 1e3, e * 1e3, 'C0-', label='true tip - desired path')
        ax1.set_title(f'path error (true tip minus desired path): final {e[-1] * 1e3:+.3f} mm '
                      f'at {truth[-1, 1] * 1e3:.1f} mm depth', fontsize=10)
    else:
        ax1.set_title('path error: no sim/tip_truth or no desired path', fontsize=10)
    ax1.axhline(0.0, color='k', lw=0.6)
    ax1.set_ylabel('y error [mm]')
    ax1.grid(alpha=0.3)
    if truth.size and tip.size:
        order = np.argsort(truth[:, 1])
        # the tracked cross-section is at the probe plane, behind the tip: compare it with the
        # true tip path at the same depth
        on_path = np.interp(tip[:, 1], truth[order, 1], truth[order, 2])
        et = tip[:, 2] - on_path
        ax2.plot(tip[:, 1] * 1e3, et * 1e3, 'C1.', ms=2, label='tracked - true, probe depth')
        rms = summary['tracking_rms_m']
        ax2.set_title('tracking error (tracked tip minus true tip path at the probe depth)'
                      + (f': RMS {rms * 1e3:.3f} mm' if rms is not None else ''), fontsize=10)
    else:
        ax2.set_title('tracking error: no tracked or no true tip', fontsize=10)
    ax2.axhline(0.0, color='k', lw=0.6)
    ax2.set_xlabel('depth x [mm]')
    ax2.set_ylabel('y error [mm]')
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    save(fig, 'error', 110)

    # 3. ultrasound strip: frames with the needle in them, large, with a scale bar
    images = run['images']
    ut = run['us_truth']

    def has_needle(t: float) -> bool:
        if ut.size:
            j = int(np.argmin(np.abs(ut[:, 0] - t)))
            if abs(ut[j, 0] - t) < 1e-3:
                return bool(np.isfinite(ut[j, 1]))
        if tip.size:
            return bool(np.min(np.abs(tip[:, 0] - t)) < 1e-3)
        return False
    with_needle = [im for im in images if has_needle(im[0])]
    if with_needle:
        n = min(n_frames, len(with_needle))
        pick = np.linspace(0, len(with_needle) - 1, n).round().astype(int)
        cols = min(3, n)
        rows = int(math.ceil(n / cols))
        h0, w0 = with_needle[0][1].shape
        panel_in = 4.8  # inches per frame: 480 px wide at dpi 100
        fig, axes = plt.subplots(rows, cols, squeeze=False,
                                 figsize=(panel_in * cols, (panel_in * h0 / w0 + 0.4) * rows))
        t_first = images[0][0]
        bar_px = int(round(5e-3 / pixel_m))
        for k, ax in enumerate(axes.flat):
            if k >= n:
                ax.axis('off')
                continue
            t, img = with_needle[pick[k]]
            ax.imshow(img, cmap='gray', vmin=0, vmax=255)
            ax.set_xlim(-0.5, img.shape[1] - 0.5)
            ax.set_ylim(img.shape[0] - 0.5, -0.5)
            title = f't {t - t_first:.1f} s'
            if tip.size:
                j = int(np.argmin(np.abs(tip[:, 0] - t)))
                if abs(tip[j, 0] - t) < 1e-3:
                    u = origin_px[0] + tip[j, 2] / pixel_m
                    v = origin_px[1] + tip[j, 3] / pixel_m
                    ax.add_patch(Rectangle((u - roi_size / 2, v - roi_size / 2), roi_size,
                                           roi_size, fill=False, ec='lime', lw=1.2))
                    ax.plot([u], [v], '+', color='lime', ms=10)
                    title += f', probe at x {tip[j, 1] * 1e3:.1f} mm'
                else:
                    title += ', not tracked'
            if ut.size:
                j = int(np.argmin(np.abs(ut[:, 0] - t)))
                if abs(ut[j, 0] - t) < 1e-3 and np.isfinite(ut[j, 1]):
                    ax.plot([ut[j, 1]], [ut[j, 2]], 'x', color='red', ms=7)
            x0, y0 = img.shape[1] - bar_px - 15, img.shape[0] - 18
            ax.plot([x0, x0 + bar_px], [y0, y0], '-', color='white', lw=3)
            ax.text(x0 + bar_px / 2, y0 - 8, '5 mm', color='white', ha='center', va='bottom',
                    fontsize=8)
            ax.set_title(title, fontsize=9)
            ax.axis('off')
        fig.suptitle(f'ultrasound frames with the needle ({len(with_needle)} of {len(images)}):'
                     ' tracked ROI (green), true centroid (red x)', fontsize=10)
        fig.tight_layout()
        save(fig, 'us_strip', 100)
    return paths


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description='PNG figures of a recorded run.')
    ap.add_argument('bag', type=Path,
                    help='bag directory or .mcap file, or a run directory holding bag/')
    ap.add_argument('--out', type=Path, default=None, help='default: the run directory')
    ap.add_argument('--frames', type=int, default=6, help='ultrasound frames in the strip')
    ap.add_argument('--roi-size', type=int, default=75, help='tracker ROI side [px]')
    ap.add_argument('--origin', type=float, nargs=2, metavar=('U0', 'V0'), default=(U0, V0),
                    help='pixel of y = z = 0 (default: the contract 320 240)')
    ap.add_argument('--pixel-size', type=float, default=PIXEL_M, help='pixel size [m]')
    ap.add_argument('--obstacle', type=float, nargs=3, metavar=('X', 'Y', 'R'), default=None)
    ap.add_argument('--desired', type=float, nargs=4, metavar='C', default=None,
                    help='desired path coefficients c0..c3 [m]')
    ap.add_argument('--format', default='png', metavar='png,svg,pdf',
                    help='figure formats, comma-separated (default png; svg and pdf are '
                    'vector: for a paper)')
    args = ap.parse_args(argv)
    formats = [f.strip().lower() for f in args.format.split(',') if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        print(f'report: --format {args.format!r}: choose from {", ".join(FORMATS)}',
              file=sys.stderr)
        return 2
    if not args.bag.exists():
        print(f'report: {args.bag}: no such bag', file=sys.stderr)
        return 2
    if args.bag.is_dir() and not any(args.bag.glob('*.mcap')) and (args.bag / 'bag').is_dir():
        args.bag = args.bag / 'bag'  # a run directory: its bag
    try:
        mcap_files(args.bag)
    except BagError as exc:
        print(f'report: {exc}', file=sys.stderr)
        return 2
    geo: dict[str, Any] = {}
    if args.obstacle:
        geo['obstacle_center_m'] = args.obstacle[:2]
        geo['obstacle_radius_m'] = args.obstacle[2]
    if args.desired:
        geo['desired_path_coeffs'] = args.desired
    out = args.out if args.out is not None else _run_dir(args.bag)
    summary: dict[str, Any] = {}
    for p in make_figures(args.bag, out, args.frames, args.roi_size, geo,
                          tuple(args.origin), args.pixel_size, summary_out=summary,
                          formats=formats):
        print(p)
    # stdout lists the files written; the figures go to report.txt and stderr
    lines = format_run_summary(summary)
    write_run_summary(out / 'report.txt', lines)
    print('\n'.join(lines), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
