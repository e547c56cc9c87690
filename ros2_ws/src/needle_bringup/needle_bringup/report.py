#!/usr/bin/env python3
"""
PNG figures of a recorded run (a rosbag2 bag of the contract topics, docs/CONTRACT.md).

    python scripts/report.py runs/<ts>/bag [--out DIR] [--frames 6]

Writes into ``--out`` (default: the run directory, i.e. the bag's parent when the bag directory
is called ``bag``, else the bag directory) and prints each path:

- ``trajectories.png``: tracked tip (``tracking/tip``), true tip (``sim/tip_truth``), desired
  path (``desired_path_coeffs`` of the run's scenario/params file), the last and earlier model
  predictions (``model/prediction``), the executed rotation depths (sign changes of
  cos(``rotation``) in ``robot/joint_states``), the last plan (``mpc/command``) and the obstacle;
- ``error.png``: distance of the true tip to the desired path against depth, the tracking error
  (tracked minus true tip at the probe plane) and the final targeting error;
- ``us_strip.png``: a strip of ultrasound frames (``us/image``, else ``us/image_raw``) with the
  tracked ROI (``--roi-size`` px around the tip tracked in that frame) and the true centroid.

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

from needle_common.bag import BagReader, resolve_msg_class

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
    'images' [(t, uint8 HxW)], 'us_truth' (N, 4: t, u, v, -), 'note' (truncation note or '').
    """
    from rclpy.serialization import deserialize_message

    reader = BagReader(bag)
    out: dict[str, Any] = {'tip': [], 'truth': [], 'joints': [], 'predictions': [], 'paths': [],
                           'commands': [], 'images': [], 'us_truth': [],
                           'note': reader.info.note if reader.info.truncated else ''}
    topics = reader.info.topics
    image_topic = '/us/image' if '/us/image' in topics else '/us/image_raw'
    classes: dict[str, Any] = {}
    for m in reader.messages():
        name = m.topic
        if name not in ('/tracking/tip', '/sim/tip_truth', '/robot/joint_states',
                        '/model/prediction', '/tracking/cutting_path', '/mpc/command',
                        image_topic, '/sim/us_truth'):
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
    """Insertion depths [m] where the bevel sign (sign of cos(rotation)) changed."""
    if joints.shape[0] < 2:
        return []
    sign = np.where(np.cos(joints[:, 2]) > 0.0, 1, -1)
    idx = np.nonzero(np.diff(sign))[0] + 1
    return [float(joints[i, 1]) for i in idx]


def scenario_geometry(bag: Path) -> dict[str, Any]:
    """Obstacle, desired path and target from the run directory's scenario/params file."""
    import yaml

    geo: dict[str, Any] = {}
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
            for key in ('obstacle_center_m', 'obstacle_radius_m', 'desired_path_coeffs',
                        'target_m'):
                if key in common and key not in geo:
                    geo[key] = common[key]
    return geo


def _run_dir(bag: Path) -> Path:
    return bag.parent if bag.name == 'bag' else (bag if bag.is_dir() else bag.parent)


def make_figures(bag: Path, out_dir: Path, n_frames: int = 6, roi_size: int = 75,
                 geometry: Optional[dict[str, Any]] = None,
                 origin_px: tuple[float, float] = (U0, V0),
                 pixel_m: float = PIXEL_M) -> list[Path]:
    """
    Write the three PNGs of a run; return their paths.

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
    flips = executed_flips(run['joints'])
    x_end = max([0.14] + [float(a[:, 1].max()) for a in (tip, truth) if a.size])

    def desired(x: np.ndarray) -> Optional[np.ndarray]:
        if coeffs is None:
            return None
        return np.polynomial.polynomial.polyval(x, np.asarray(coeffs, dtype=float))

    # 1. trajectories
    fig, ax = plt.subplots(figsize=(9, 4.5))
    xs = np.linspace(0.0, x_end, 300)
    yd = desired(xs)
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
                    label='predictions' if k == 0 else None)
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
        ax.add_patch(Circle((center[0] * 1e3, center[1] * 1e3), radius * 1e3, color='0.5',
                            alpha=0.5, label='obstacle'))
    if geo.get('target_m') is not None:
        tx, ty = geo['target_m']
        ax.plot([tx * 1e3], [ty * 1e3], 'kx', ms=9, label='target')
    ax.set_xlabel('depth x [mm]')
    ax.set_ylabel('deflection y [mm]')
    ax.set_title(f'tip trajectories ({len(flips)} rotations; axes not to scale)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc='best')
    fig.tight_layout()
    p = out_dir / 'trajectories.png'
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # 2. targeting error
    fig, ax = plt.subplots(figsize=(9, 3.8))
    final = None
    if truth.size and coeffs is not None:
        e = np.abs(truth[:, 2] - desired(truth[:, 1]))
        ax.plot(truth[:, 1] * 1e3, e * 1e3, 'C0-', label='|true tip - desired|')
        final = float(e[-1])
    if truth.size and tip.size:
        order = np.argsort(truth[:, 1])
        # the tracked cross-section is at the probe plane, behind the tip: compare it with the
        # true tip path at the same depth
        on_path = np.interp(tip[:, 1], truth[order, 1], truth[order, 2])
        ax.plot(tip[:, 1] * 1e3, np.abs(tip[:, 2] - on_path) * 1e3, 'C1.', ms=2,
                label='|tracked - true path| at the probe depth')
    if final is not None:
        ax.set_title(f'targeting error: final {final * 1e3:.2f} mm')
    ax.set_xlabel('depth x [mm]')
    ax.set_ylabel('error [mm]')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / 'error.png'
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # 3. ultrasound strip
    images = run['images']
    if images:
        n = min(n_frames, len(images))
        pick = np.linspace(0, len(images) - 1, n).round().astype(int)
        fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 2.6), squeeze=False)
        t_first = images[0][0]
        for ax, i in zip(axes[0], pick):
            t, img = images[i]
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
                    ax.plot([u], [v], '+', color='lime', ms=8)
                    title += f', x {tip[j, 1] * 1e3:.0f} mm'
                else:
                    title += ', no tip'
            ut = run['us_truth']
            if ut.size:
                j = int(np.argmin(np.abs(ut[:, 0] - t)))
                if abs(ut[j, 0] - t) < 1e-3 and np.isfinite(ut[j, 1]):
                    ax.plot([ut[j, 1]], [ut[j, 2]], 'x', color='red', ms=6)
            ax.set_title(title, fontsize=8)
            ax.axis('off')
        fig.suptitle('ultrasound frames: tracked ROI (green), true centroid (red x)', fontsize=9)
        fig.tight_layout()
        p = out_dir / 'us_strip.png'
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description='PNG figures of a recorded run.')
    ap.add_argument('bag', type=Path, help='bag directory or .mcap file')
    ap.add_argument('--out', type=Path, default=None, help='default: the run directory')
    ap.add_argument('--frames', type=int, default=6, help='ultrasound frames in the strip')
    ap.add_argument('--roi-size', type=int, default=75, help='tracker ROI side [px]')
    ap.add_argument('--origin', type=float, nargs=2, metavar=('U0', 'V0'), default=(U0, V0),
                    help='pixel of y = z = 0 (default: the contract 320 240)')
    ap.add_argument('--pixel-size', type=float, default=PIXEL_M, help='pixel size [m]')
    ap.add_argument('--obstacle', type=float, nargs=3, metavar=('X', 'Y', 'R'), default=None)
    ap.add_argument('--desired', type=float, nargs=4, metavar='C', default=None,
                    help='desired path coefficients c0..c3 [m]')
    args = ap.parse_args(argv)
    if not args.bag.exists():
        print(f'report: {args.bag}: no such bag', file=sys.stderr)
        return 2
    geo: dict[str, Any] = {}
    if args.obstacle:
        geo['obstacle_center_m'] = args.obstacle[:2]
        geo['obstacle_radius_m'] = args.obstacle[2]
    if args.desired:
        geo['desired_path_coeffs'] = args.desired
    out = args.out if args.out is not None else _run_dir(args.bag)
    for p in make_figures(args.bag, out, args.frames, args.roi_size, geo,
                          tuple(args.origin), args.pixel_size):
        print(p)
    return 0


if __name__ == '__main__':
    sys.exit(main())
