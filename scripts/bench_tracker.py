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

With ``--variations`` it runs the variation test bed instead
(``needle_evaluation.tracker_variations``: needle echo, gain, dynamic range, TGC, speckle,
clutter, blank and saturated frames, fast motion in the project simulator) and prints per
variation the RMS and maximum error to the needle centre (px), the visible frames without a
tip, the tips on frames without a visible needle (false locks) and the ms per frame.

Usage: .venv/bin/python scripts/bench_tracker.py [--frames 500] [--repeat 3]
       .venv/bin/python scripts/bench_tracker.py --variations [--frames 150] [--seeds 2]
           [--only NAME ...]
"""

import argparse
import math
import sys
import time
from typing import Callable

import cv2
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


def variations(n: int, seeds: int, only: list[str], repeat: int) -> int:
    from needle_evaluation.tracker_variations import iter_variations, pooled, run_variation

    def make(init: object) -> NeedleTracker:
        return NeedleTracker(TrackerConfig(), init_uv=init)

    print(f'variation test bed: {seeds} seed(s) x {n} frames per variation (30 frames/s, '
          'init at the first true centre); errors to the needle centre over the frames with '
          f'a tip; times: per frame the least of {repeat} runs')
    head = (f'{"variation":20s} {"RMS px":>6s} {"max px":>6s} {"lost":>9s} {"lost %":>6s} '
            f'{"false":>9s} {"cpu ms":>6s} {"cpu p95":>7s} {"wall ms":>7s}')
    print(head)
    print('-' * len(head))
    worst = {'rms': 0.0, 'max': 0.0, 'lost_pct': 0.0, 'false': 0, 'cpu_ms_mean': 0.0,
             'ms_mean': 0.0}
    for var, seqs in iter_variations(n, seeds, only):
        m = pooled([run_variation(frames, make, repeat) for frames in seqs])
        print(f'{var.name:20s} {m["rms"]:6.2f} {m["max"]:6.2f} '
              f'{m["lost"]:4d}/{m["visible"]:<4d} {m["lost_pct"]:6.1f} '
              f'{m["false"]:4d}/{m["hidden"]:<4d} {m["cpu_ms_mean"]:6.3f} {m["cpu_ms_p95"]:7.3f} '
              f'{m["ms_mean"]:7.3f}')
        for k in worst:
            val = m[k]
            worst[k] = max(worst[k], val if math.isfinite(val) else math.inf)
    print('-' * len(head))
    print(f'{"worst":20s} {worst["rms"]:6.2f} {worst["max"]:6.2f} {"":9s} '
          f'{worst["lost_pct"]:6.1f} {worst["false"]:9d} {worst["cpu_ms_mean"]:6.3f} '
          f'{"":7s} {worst["ms_mean"]:7.3f}')
    print('lost = visible frames (after the first) with no tip; false = tips on frames with '
          'no visible needle (blank, saturated, out of view: tissue and clutter only) / those '
          "frames;\ncpu = the thread's CPU time per update, wall = elapsed (with the wait for "
          'a core on a shared machine); goals: RMS <= 1.5, max <= 4, lost <= 2 %, false 0, '
          '<= 2 ms per frame')
    return 0


def main() -> int:
    # as the nodes run (needle_common.node): OpenCV's kernels on the calling thread only, so
    # the thread's CPU time is the whole cost (a second OpenCV thread would not be counted,
    # and on a shared machine it mostly waits)
    cv2.setNumThreads(1)
    ap = argparse.ArgumentParser(description='Tracker per-frame timing with baselines.')
    ap.add_argument('--frames', type=int, default=None,
                    help='frames per sequence (500; 150 with --variations)')
    ap.add_argument('--repeat', type=int, default=3, help='runs per method; the fastest kept')
    ap.add_argument('--variations', action='store_true',
                    help='run the variation test bed (accuracy, losses, false locks, time)')
    ap.add_argument('--seeds', type=int, default=2, help='seeds per variation')
    ap.add_argument('--only', nargs='+', default=[], metavar='NAME',
                    help='only these variations')
    args = ap.parse_args()
    if args.variations:
        return variations(args.frames or 150, args.seeds, args.only, args.repeat)
    args.frames = args.frames or 500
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
