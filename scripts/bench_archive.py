#!/usr/bin/env python3
"""
What an archive bag costs and saves: MiB per minute of run and tracking accuracy, per mode.

    python scripts/bench_archive.py runs/<stamp>/bag [--modes png jpeg:90 every:3 ...]

Each mode rewrites the (lossless) bag as ``needle_bag record --image-format/--image-every``
would have written it (``needle_tools.image_archive.archive_bag``: the same codec on the
same frames), then prints its size per minute of bag (log time), the compression CPU per
frame, and the accuracy cost: the offline tracker (``python -m needle_tracking track``, the
Algorithm 5.1 tracker on the frames as a reader decodes them) against the bag's truth
(``sim/us_truth``, the true needle centroid in each frame, px): RMS and p95 of the distance in
px and mm (0.063 mm/px), and the frames lost.  Modes: ``lossless`` (the bag as given),
``png``, ``jpeg:Q``, ``every:N`` (lossless frames, every N-th), ``png+every:N``,
``jpeg:Q+every:N``.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
from pathlib import Path
import shutil
import sys
import tempfile

import numpy as np

PIXEL_MM = 0.063
MODES = ('lossless', 'png', 'jpeg:95', 'jpeg:90', 'jpeg:75', 'every:3', 'jpeg:90+every:3')


def bag_bytes(bag: Path) -> int:
    return sum(f.stat().st_size for f in bag.glob('*.mcap'))


def truth_px(bag: Path) -> dict[int, tuple[float, float]]:
    """``sim/us_truth`` by stamp (ns): the true centroid (u, v) px (NaN: not in the image)."""
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message

    from needle_tools.bag import BagReader

    out = {}
    for m in BagReader(bag).messages(['/sim/us_truth']):
        p = deserialize_message(m.data, PointStamped)
        out[p.header.stamp.sec * 1_000_000_000 + p.header.stamp.nanosec] = (p.point.x,
                                                                            p.point.y)
    return out


def track_errors(bag: Path, truth: dict[int, tuple[float, float]]) -> dict[str, float]:
    """Track the bag's us/image offline; distances to the truth (px) where both exist."""
    from needle_tracking.cli import track_bag
    from needle_tracking.tracker import TrackerConfig

    buf = io.StringIO()
    track_bag(str(bag), '/us/image', None, TrackerConfig(), buf, io.StringIO())
    buf.seek(0)
    d, lost, n = [], 0, 0
    for row in csv.DictReader(buf):
        t = truth.get(int(row['stamp_ns']))
        if t is None or not all(math.isfinite(v) for v in t):
            continue  # the needle is not in this frame
        n += 1
        if not row['u_px']:
            lost += 1
            continue
        d.append(math.hypot(float(row['u_px']) - t[0], float(row['v_px']) - t[1]))
    a = np.asarray(d)
    return {'frames': n, 'lost': lost,
            'rms_px': float(np.sqrt(np.mean(a ** 2))) if a.size else math.nan,
            'p95_px': float(np.percentile(a, 95)) if a.size else math.nan}


def plot(rows: list[tuple[str, float, float]], title: str, out: Path) -> None:
    """A bar chart of MiB per minute per mode, each bar labelled with the tracking RMS."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    names = [r[0] for r in rows]
    ax.barh(names, [r[1] for r in rows], color=['0.4'] + ['C0'] * (len(rows) - 1))
    for k, (_, mib, rms) in enumerate(rows):
        ax.text(mib, k, f' {mib:.0f} MiB/min, tracking RMS {rms:.2f} px', va='center',
                fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, max(r[1] for r in rows) * 1.6)
    ax.set_xlabel('MiB per minute of run')
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def rows_of(table: str) -> list[tuple[str, float, float]]:
    """(mode, MiB/min, RMS px) of a table this script printed."""
    out = []
    for line in table.splitlines():
        f = line.split()
        if len(f) == 9 and f[0] != 'mode':
            out.append((f[0], float(f[1]), float(f[6])))
    return out


def main(argv: list[str] | None = None) -> int:
    from needle_tools.bag import BagReader
    from needle_tools.image_archive import archive_bag

    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('bag', type=Path)
    ap.add_argument('--modes', nargs='+', default=list(MODES))
    ap.add_argument('--plot', type=Path, metavar='PNG', help='also draw the MiB/min chart')
    ap.add_argument('--from-table', type=Path, metavar='TXT',
                    help='no run: draw --plot from the output of an earlier run')
    args = ap.parse_args(argv)
    if args.from_table is not None:
        text = args.from_table.read_text()
        plot(rows_of(text), text.splitlines()[0].split(': ', 1)[-1], args.plot)
        return 0
    printed: list[str] = []
    info = BagReader(args.bag).info
    minutes = (info.end_ns - info.start_ns) * 1e-9 / 60.0
    truth = truth_px(args.bag)
    print(f'{args.bag}: {minutes * 60:.1f} s of bag, {info.message_count} messages, '
          f'{info.topics["/us/image"].count} frames of us/image, {len(truth)} truth samples')
    print(f'{"mode":18s} {"MiB/min":>8s} {"x smaller":>9s} {"CPU ms/frame":>12s} '
          f'{"frames":>7s} {"lost":>5s} {"RMS px":>7s} {"p95 px":>7s} {"RMS mm":>7s}')
    base = None
    tmp = Path(tempfile.mkdtemp(prefix='bench_archive_'))
    try:
        for mode in args.modes:
            fmt, every = '', 1
            for part in mode.split('+'):
                if part.startswith('every:'):
                    every = int(part.split(':', 1)[1])
                elif part != 'lossless':
                    fmt = part
            if mode == 'lossless':
                bag, cpu_ms = args.bag, 0.0
            else:
                bag = tmp / mode.replace(':', '_').replace('+', '_')
                got = archive_bag(args.bag, bag, fmt, every)
                cpu_ms = 1e3 * got['compress_s'] / max(1, got['frames_out'])
            size = bag_bytes(bag)
            base = base or size
            err = track_errors(bag, truth)
            line = (f'{mode:18s} {size / 2**20 / minutes:8.1f} {base / size:9.2f} '
                    f'{cpu_ms:12.2f} {err["frames"]:7d} {err["lost"]:5d} {err["rms_px"]:7.2f} '
                    f'{err["p95_px"]:7.2f} {err["rms_px"] * PIXEL_MM:7.3f}')
            printed.append(line)
            print(line, flush=True)
            if bag != args.bag:
                shutil.rmtree(bag)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.plot is not None:
        plot(rows_of('\n'.join(printed)), f'{args.bag}', args.plot)
    return 0


if __name__ == '__main__':
    sys.exit(main())
