#!/usr/bin/env python3
"""
Compare the tracked tips of two bags stamp by stamp (a recording and its replay or serving).

Usage::

    python scripts/compare_tips.py RECORDED_BAG REPLAYED_BAG

Prints the frames and tips of each, the tips with the same stamp in both, how many of them
have identical y, z, the largest differences, and the recorded tips the replay misses.
Used for docs/real_hardware.md (a main-job bag served by needle_igtl_serve into the igtl
scenario).
"""

import sys

from geometry_msgs.msg import PointStamped
import numpy as np
from rclpy.serialization import deserialize_message

from needle_common.conversions import image_view_from_cdr
from needle_tools.bag import BagReader


def tips(bag: str) -> dict[int, tuple[float, float, float]]:
    out = {}
    for m in BagReader(bag).messages(['/tracking/tip']):
        p = deserialize_message(m.data, PointStamped)
        out[p.header.stamp.sec * 10**9 + p.header.stamp.nanosec] = (p.point.x, p.point.y,
                                                                    p.point.z)
    return out


def frames(bag: str) -> set[int]:
    out = set()
    for m in BagReader(bag).messages(['/us/image']):
        v = image_view_from_cdr(m.data)
        out.add(v.sec * 10**9 + v.nanosec)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = tips(argv[0]), tips(argv[1])
    fa, fb = frames(argv[0]), frames(argv[1])
    common = sorted(set(a) & set(b))
    if not common:
        print('no tip with the same stamp in both bags')
        return 1
    d = np.array([np.abs(np.subtract(a[s], b[s])) for s in common])
    same_yz = int((d[:, 1:].max(axis=1) == 0).sum())
    print(f'recorded: {len(fa)} frames, {len(a)} tips; replayed: {len(fb)} frames, {len(b)} '
          f'tips; same stamp: {len(common)} (recorded tips missing {len(set(a) - set(b))}, '
          f'extra {len(set(b) - set(a))})')
    print(f'y, z identical in {same_yz} of {len(common)}; max |dx| {d[:, 0].max():.3g} m, '
          f'|dy| {d[:, 1].max():.3g} m ({d[:, 1].max() / 6.3e-5:.2f} px), |dz| '
          f'{d[:, 2].max():.3g} m; median |dx| {np.median(d[:, 0]):.3g} m')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
