#!/usr/bin/env python3
"""
Accuracy of the Algorithm 5.1 tracker against ground truth, next to baselines (same frames).

Generators: the project's ultrasound simulator (``needle_sim.us_sim.UltrasoundSim``) when
it is importable, and the package's own synthetic generator (``needle_tracking.synthetic``);
each table says which one made its frames.  Sequences: several noise levels, fast lateral
motion, then clutter, gain jumps, blank frames and the needle out of view.

Per sequence: the tracker's RMS and max error (px and mm) on the frames where it reports a tip,
frames missed while the needle was visible, false reports while it was not, lost-track episodes
and how many were re-acquired; the baselines (OpenCV template matching of the 21 px disc over
the whole frame, and the brightest pixel after a Gaussian blur) on every frame with a needle.

Usage: .venv/bin/python scripts/eval_tracker.py [--frames 200] [--seeds 1]
       [--generator all|sim|synthetic]
"""

import argparse
import math
import sys
import time
from typing import Callable, Iterator, Optional

import cv2
import numpy as np

from needle_tracking.synthetic import default_sequences, SyntheticSequence
from needle_tracking.tracker import NeedleTracker, STATUS_LOST, TrackerConfig

PIXEL_MM = 0.063
Frame = tuple[np.ndarray, Optional[tuple[float, float]]]


def disc_template(d: int = 21) -> np.ndarray:
    t = np.zeros((2 * d, 2 * d), np.uint8)
    cv2.circle(t, (d, d), d // 2, 255, -1)
    return t


_TPL = disc_template()


def baseline_template(img: np.ndarray) -> tuple[float, float]:
    """OpenCV template matching (normalised correlation) of the disc over the whole frame."""
    res = cv2.matchTemplate(img, _TPL, cv2.TM_CCOEFF_NORMED)
    _, _, _, (u, v) = cv2.minMaxLoc(res)
    return u + _TPL.shape[1] / 2 - 0.5, v + _TPL.shape[0] / 2 - 0.5


def baseline_brightest(img: np.ndarray) -> tuple[float, float]:
    """Brightest pixel of the Gaussian-blurred frame (a bright-blob detector)."""
    blur = cv2.GaussianBlur(img, (0, 0), 4.0)
    _, _, _, (u, v) = cv2.minMaxLoc(blur)
    return float(u), float(v)


def synthetic_sequences(n: int, seed: int) -> Iterator[tuple[str, list[Frame]]]:
    for k, (name, cfg) in enumerate(default_sequences().items()):
        seq = SyntheticSequence(cfg, seed=100 + k + 1000 * seed)
        yield name, [seq.frame(i) for i in range(n)]


def sim_sequences(n: int, seed: int) -> Iterator[tuple[str, list[Frame]]]:
    from needle_sim.us_sim import UltrasoundSim, UsFaults, UsSimConfig

    fps = 30.0
    speed = 2e-3  # m/s insertion (docs/CONTRACT.md)

    def shape(tip_x: float, t: float, sway_m: float, sway_hz: float) -> np.ndarray:
        xs = np.linspace(0.0, tip_x, 60)
        # a bent needle with one bevel flip at 30 mm, plus in-plane tissue sway
        ys = 0.6 * xs ** 2 - 1.2 * np.clip(xs - 0.03, 0.0, None) ** 2
        return np.column_stack([xs, ys + sway_m * math.sin(2 * math.pi * sway_hz * t)])

    scenarios = {
        'sim_default': (UsSimConfig(), 0.0),
        'sim_noise_0.3': (UsSimConfig(noise_level=0.3), 0.0),
        'sim_noise_1.0': (UsSimConfig(noise_level=1.0), 0.0),
        'sim_sway_3px': (UsSimConfig(), 1.0e-3),
        'sim_clutter': (UsSimConfig(faults=UsFaults(clutter_count=6)), 0.0),
        'sim_gain_jump': (UsSimConfig(faults=UsFaults(gain_change_time_s=n / fps / 3,
                                                      gain_change_factor=0.5)), 0.0),
        'sim_dropouts': (UsSimConfig(faults=UsFaults(
            blank_prob=0.05, out_of_view=((n / fps / 2, n / fps / 2 + 0.4),))), 0.0),
        'sim_all_faults': (UsSimConfig(faults=UsFaults(
            blank_prob=0.05, clutter_count=6, gain_change_time_s=n / fps / 3,
            gain_change_factor=0.6, out_of_view=((n / fps / 2, n / fps / 2 + 0.5),))), 1.0e-3),
    }
    for k, (name, (cfg, sway)) in enumerate(scenarios.items()):
        sim = UltrasoundSim(cfg, seed=200 + k + 1000 * seed)
        frames = []
        for i in range(n):
            t = i / fps
            tip = 0.02 + speed * t
            f = sim.frame(t, tip - 1e-3, shape(tip, t, sway, 1.0))
            if f.image is not None:  # dropped frames are never delivered
                frames.append((f.image, f.truth))
        yield name, frames


def evaluate(frames: list[Frame], make: Callable[[Optional[tuple[float, float]]], NeedleTracker]
             ) -> dict[str, float]:
    first = next((t for _, t in frames if t is not None), None)
    tracker = make(first)
    err, err_tm, err_bb = [], [], []
    missed = false_reports = episodes = reacquired = 0
    in_lost = False
    t_track = 0.0
    for img, truth in frames:
        t0 = time.perf_counter()
        r = tracker.update(img)
        t_track += time.perf_counter() - t0
        if r.status == STATUS_LOST:
            if not in_lost:
                episodes += 1
            in_lost = True
        elif r.ok and in_lost:
            in_lost = False
            reacquired += 1
        if truth is None:
            false_reports += int(r.ok)
            continue
        if r.ok:
            err.append(math.hypot(r.u - truth[0], r.v - truth[1]))
        else:
            missed += 1
        for fn, out in ((baseline_template, err_tm), (baseline_brightest, err_bb)):
            u, v = fn(img)
            out.append(math.hypot(u - truth[0], v - truth[1]))

    return {'frames': len(frames), 'err': err, 'err_tm': err_tm, 'err_bb': err_bb,
            'missed': missed, 'false': false_reports, 'episodes': episodes,
            'reacquired': reacquired, 'time_s': t_track}


def summarize(runs: list[dict]) -> dict[str, float]:
    """Pool the runs of one scenario over seeds."""
    def cat(key: str) -> list[float]:
        return [e for r in runs for e in r[key]]

    def rms(e: list[float]) -> float:
        return float(np.sqrt(np.mean(np.square(e)))) if e else math.nan

    err, tm, bb = cat('err'), cat('err_tm'), cat('err_bb')
    frames = sum(r['frames'] for r in runs)
    out = {k: sum(r[k] for r in runs) for k in ('missed', 'false', 'episodes', 'reacquired')}
    out.update(frames=frames, visible=len(tm), rms=rms(err), max=max(err, default=math.nan),
               ms=1e3 * sum(r['time_s'] for r in runs) / max(frames, 1), tm_rms=rms(tm),
               tm_max=max(tm, default=math.nan), bb_rms=rms(bb), bb_max=max(bb, default=math.nan))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--frames', type=int, default=200)
    ap.add_argument('--generator', choices=('all', 'sim', 'synthetic'), default='all')
    ap.add_argument('--seeds', type=int, default=1,
                    help='independent seeds per scenario, results pooled')
    args = ap.parse_args()
    gens = []
    if args.generator in ('all', 'sim'):
        try:
            import needle_sim.us_sim  # noqa: F401
            gens.append(('needle_sim.us_sim.UltrasoundSim (project simulator)',
                         sim_sequences))
        except ImportError as exc:
            print(f'project simulator not importable ({exc}); skipped')
    if args.generator in ('all', 'synthetic') or not gens:
        gens.append(('needle_tracking.synthetic (package generator)', synthetic_sequences))

    def make(init: Optional[tuple[float, float]]) -> NeedleTracker:
        return NeedleTracker(TrackerConfig(), init_uv=init)

    head = (f'{"sequence":16s} {"frames":>6s} {"vis":>4s} | {"RMS px":>6s} {"max px":>6s} '
            f'{"RMS mm":>6s} {"max mm":>6s} {"miss":>4s} {"false":>5s} {"lost":>4s} '
            f'{"reacq":>5s} {"ms/f":>5s} | {"TM RMS":>7s} {"TM max":>7s} | '
            f'{"BB RMS":>7s} {"BB max":>7s}')
    for label, gen in gens:
        print(f'\nGenerator: {label}; {args.seeds} seed(s) x {args.frames} frames per '
              'scenario; tracker = Algorithm 5.1 (ROI 75 px, SUSAN 21 px), init at the first '
              'true position')
        print('baselines in the same run: TM = cv2.matchTemplate of the disc over the frame, '
              'BB = brightest pixel after blur (px)')
        print(head)
        print('-' * len(head))
        pooled: dict[str, list[dict]] = {}
        for seed in range(args.seeds):
            for name, frames in gen(args.frames, seed):
                pooled.setdefault(name, []).append(evaluate(frames, make))
        for name, runs in pooled.items():
            m = summarize(runs)
            print(f'{name:16s} {m["frames"]:6d} {m["visible"]:4d} | {m["rms"]:6.2f} '
                  f'{m["max"]:6.2f} {m["rms"] * PIXEL_MM:6.3f} {m["max"] * PIXEL_MM:6.3f} '
                  f'{m["missed"]:4d} {m["false"]:5d} {m["episodes"]:4d} {m["reacquired"]:5d} '
                  f'{m["ms"]:5.2f} | {m["tm_rms"]:7.2f} {m["tm_max"]:7.2f} | '
                  f'{m["bb_rms"]:7.2f} {m["bb_max"]:7.2f}')
    print('\nmiss = visible frames with no tip reported; false = tip reported while the needle '
          'was not in the frame;\nlost = lost-track episodes; reacq = episodes ended by '
          're-acquisition; errors in px are over the frames with a reported tip.')
    return 0


if __name__ == '__main__':
    sys.exit(main())
