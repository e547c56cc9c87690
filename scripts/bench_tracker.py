#!/usr/bin/env python3
"""
Per-frame time of the Algorithm 5.1 ROI pipeline, offline, next to baselines in the same run.

Frames are pre-rendered (the project simulator when importable, else the package's synthetic
generator), then timed with ``time.perf_counter`` per frame:

- tracker: ``NeedleTracker.update`` (75x75 ROI: median, isodata, SUSAN by filter2D, sub-pixel,
  confidence, fast SSD search);
- tracker + decode: the same plus the mono8 validation/conversion the nodes do (rgb8 input);
- baselines: OpenCV template matching of the disc over the whole frame, and the brightest
  pixel after a Gaussian blur.

Prints median, mean and 95th-percentile ms per frame and frames/s (1 / mean).  The goal in the
issue is <= 2 ms per frame and >= 500 frames/s for the tracker.  The machine is shared: run it
when idle, and compare figures only within one run.

Usage: .venv/bin/python scripts/bench_tracker.py [--frames 500] [--repeat 3]
"""

import argparse
import sys
import time
from typing import Callable

import numpy as np

from needle_evaluation.eval_tracker import baseline_brightest, baseline_template
from needle_tracking.frames import decode_image
from needle_tracking.synthetic import SyntheticConfig, SyntheticSequence
from needle_tracking.tracker import NeedleTracker, TrackerConfig


def render(n: int) -> tuple[str, list[np.ndarray], tuple[float, float]]:
    try:
        from needle_evaluation.eval_tracker import sim_sequences
        name, frames = next(iter(sim_sequences(n, 0)))
        label = f'needle_sim.us_sim ({name})'
    except ImportError:
        seq = SyntheticSequence(SyntheticConfig(noise=0.7), seed=0)
        frames = [seq.frame(k) for k in range(n)]
        label = 'needle_tracking.synthetic (medium_noise)'
    return label, [f for f, _ in frames], frames[0][1]


def time_per_frame(fn: Callable[[int], object], n: int, repeat: int) -> np.ndarray:
    best = None
    for _ in range(repeat):
        t = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter()
            fn(k)
            t[k] = time.perf_counter() - t0
        if best is None or t.mean() < best.mean():
            best = t
    return best * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description='Tracker per-frame timing with baselines.')
    ap.add_argument('--frames', type=int, default=500)
    ap.add_argument('--repeat', type=int, default=3, help='runs per method; the fastest kept')
    args = ap.parse_args()
    label, frames, init = render(args.frames)
    n = len(frames)
    h, w = frames[0].shape
    rgb = [np.ascontiguousarray(np.repeat(f[:, :, None], 3, axis=2)).tobytes() for f in frames]

    state: dict[str, NeedleTracker] = {}

    def tracker(k: int) -> object:
        if k == 0:
            state['t'] = NeedleTracker(TrackerConfig(), init_uv=init)
        return state['t'].update(frames[k])

    def tracker_decode(k: int) -> object:
        if k == 0:
            state['d'] = NeedleTracker(TrackerConfig(), init_uv=init)
        return state['d'].update(decode_image(w, h, 3 * w, 'rgb8', rgb[k]))

    methods = [
        ('tracker (Alg. 5.1, ROI 75 px)', tracker),
        ('tracker + rgb8->mono8 decode', tracker_decode),
        ('baseline: cv2.matchTemplate, full frame', lambda k: baseline_template(frames[k])),
        ('baseline: brightest pixel after blur', lambda k: baseline_brightest(frames[k])),
    ]
    print(f'frames: {n} x {w}x{h} from {label}; best of {args.repeat} runs per method; '
          f'numpy {np.__version__}')
    print(f'{"method":42s} {"median ms":>9s} {"mean ms":>8s} {"p95 ms":>7s} {"frames/s":>9s}')
    for name, fn in methods:
        t = time_per_frame(fn, n, args.repeat)
        print(f'{name:42s} {np.median(t):9.3f} {t.mean():8.3f} {np.percentile(t, 95):7.3f} '
              f'{1e3 / t.mean():9.0f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
