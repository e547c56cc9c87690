"""
Variation test bed of the needle tracker in the project's ultrasound simulator (issue 26).

Each variation changes one thing a real scanner or needle changes (the needle echo: filled
disc, hollow ring, upper arc with or without a comet tail, partial arc; display gain, dynamic
range, TGC slope, speckle size and brightness, clutter, blank and saturated frames, fast
motion) on the same scene as ``eval_tracker.sim_sequences``: a bent needle advancing at
2 mm/s, seen 1 mm behind its tip at 30 frames/s, with an in-plane sway.  The truth is always
the needle's centre.  ``run_variation`` tracks a sequence and measures, per variation, the RMS
and maximum error to the centre (px, over the frames with a reported tip), the visible frames
without a tip (``lost``, after the first), the tips reported on frames without a visible
needle (``false``: blank, saturated or out-of-view frames, where only clutter and tissue are
left), and the mean time of ``NeedleTracker.update``: wall and the thread's CPU time (on a
shared machine the wall time mostly measures the wait for a core).

ROS-free; the command is ``scripts/bench_tracker.py --variations``.
"""

from dataclasses import dataclass, replace
import math
import time
from typing import Callable, Iterator, Optional

import numpy as np

Frame = tuple[np.ndarray, Optional[tuple[float, float]]]

FPS = 30.0


@dataclass(frozen=True)
class Variation:
    """One test-bed entry: simulator settings (``UsSimConfig`` keywords) and motion."""

    name: str
    sim: dict
    faults: dict
    sway_m: float = 1.0e-3
    sway_hz: float = 0.5


RING = dict(needle_fill=0.0, comet_brightness=0.0)
ARC = dict(needle_fill=0.0, needle_arc_deg=180.0, needle_top_boost=0.6)

#: the variations, one change each from the default scene (the last few combine two)
VARIATIONS: tuple[Variation, ...] = (
    Variation('default', {}, {}),
    Variation('ring', dict(RING), {}),
    Variation('ring_bright_top', dict(RING, needle_top_boost=0.8), {}),
    Variation('ring_tail', dict(needle_fill=0.0), {}),
    Variation('arc', dict(ARC, comet_brightness=0.0), {}),
    Variation('arc_tail', dict(ARC, comet_brightness=0.5), {}),
    Variation('partial_arc', dict(ARC, needle_arc_deg=100.0, comet_brightness=0.0), {}),
    Variation('weak_echo', dict(needle_brightness=12.0), {}),
    Variation('gain_-25dB', dict(display_gain_db=-25.0), {}),
    Variation('gain_+10dB', dict(display_gain_db=10.0), {}),
    Variation('dr_40dB', dict(dynamic_range_db=40.0, floor_db=-20.0), {}),
    Variation('dr_70dB', dict(dynamic_range_db=70.0, floor_db=-40.0), {}),
    Variation('ring_60dB_-10dB', dict(RING, dynamic_range_db=60.0, display_gain_db=-10.0), {}),
    Variation('ring_60dB_-20dB', dict(RING, dynamic_range_db=60.0, display_gain_db=-20.0), {}),
    Variation('tgc_+300dB/m', dict(tgc_slope_db_per_m=300.0), {}),
    Variation('tgc_-300dB/m', dict(tgc_slope_db_per_m=-300.0), {}),
    Variation('speckle_coarse', dict(psf_axial_px=2.6, psf_lateral_px=5.0), {}),
    Variation('speckle_fine', dict(psf_axial_px=1.0, psf_lateral_px=1.8), {}),
    Variation('tissue_bright', dict(tissue_echogenicity=3.0), {}),
    Variation('tissue_dark', dict(tissue_echogenicity=0.4), {}),
    Variation('clutter_hidden', {}, dict(clutter_count=8, out_of_view=((1.5, 2.5),))),
    Variation('ring_clutter_hidden', dict(RING),
              dict(clutter_count=8, out_of_view=((1.5, 2.5),))),
    Variation('blank_saturated', {}, dict(blank_prob=0.05, saturated_prob=0.05)),
    Variation('fast_motion', {}, {}, sway_m=2.0e-3, sway_hz=1.0),
    Variation('arc_fast', dict(ARC, comet_brightness=0.3), {}, sway_m=2.0e-3, sway_hz=1.0),
)


def variation_frames(var: Variation, n: int, seed: int) -> list[Frame]:
    """The ``n`` frames (image, truth centre or None) of ``var`` for ``seed``."""
    from needle_sim.us_sim import UltrasoundSim, UsFaults, UsSimConfig

    cfg = replace(UsSimConfig(**var.sim), faults=UsFaults(**var.faults))
    sim = UltrasoundSim(cfg, seed=300 + 7919 * seed + sum(map(ord, var.name)))
    frames = []
    for i in range(n):
        t = i / FPS
        tip = 0.02 + 2e-3 * t
        xs = np.linspace(0.0, tip, 60)
        ys = 0.6 * xs ** 2 + var.sway_m * math.sin(2 * math.pi * var.sway_hz * t)
        f = sim.frame(t, tip - 1e-3, np.column_stack([xs, ys]))
        if f.image is not None:
            frames.append((f.image, f.truth))
    return frames


def run_variation(frames: list[Frame], make: Callable[[Optional[tuple[float, float]]], object],
                  repeat: int = 1) -> dict:
    """
    Track ``frames`` (init at the first true centre) and return the test-bed figures.

    The tracking is deterministic (the same work on every run); with ``repeat`` > 1 it is
    run that many times and each frame's time is its least over the runs: on a shared
    machine a frame's CPU time grows with the other jobs (caches, a sibling hardware thread),
    so the least of a few runs is the nearest to the cost on an idle machine.
    """
    best = None
    for _ in range(max(1, repeat)):
        out = _run_once(frames, make)
        if best is None:
            best = out
        else:
            best['cpu'] = np.minimum(best['cpu'], out['cpu'])
            best['times'] = np.minimum(best['times'], out['times'])
    return best


def _run_once(frames: list[Frame], make: Callable[[Optional[tuple[float, float]]], object]
              ) -> dict:
    first = next((t for _, t in frames if t is not None), None)
    tracker = make(first)
    err: list[float] = []
    lost = false = visible = 0
    times = np.empty(len(frames))
    cpu = np.empty(len(frames))
    for k, (img, truth) in enumerate(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        r = tracker.update(img)
        times[k] = time.perf_counter() - t0
        cpu[k] = time.thread_time() - c0
        if truth is None:
            false += int(r.ok)
            continue
        visible += 1
        if r.ok:
            err.append(math.hypot(r.u - truth[0], r.v - truth[1]))
        elif k > 0:
            lost += 1
    return {'err': err, 'lost': lost, 'visible': visible, 'false': false,
            'hidden': len(frames) - visible, 'times': times, 'cpu': cpu}


def pooled(runs: list[dict]) -> dict:
    """Pool the figures of several seeds."""
    err = [e for r in runs for e in r['err']]
    times = np.concatenate([r['times'] for r in runs])
    cpu = np.concatenate([r['cpu'] for r in runs])
    visible = sum(r['visible'] for r in runs)
    lost = sum(r['lost'] for r in runs)
    return {
        'rms': float(np.sqrt(np.mean(np.square(err)))) if err else math.nan,
        'max': max(err, default=math.nan),
        'lost': lost, 'visible': visible,
        'lost_pct': 100.0 * lost / max(visible, 1),
        'false': sum(r['false'] for r in runs), 'hidden': sum(r['hidden'] for r in runs),
        'ms_mean': 1e3 * float(times.mean()), 'ms_p95': 1e3 * float(np.percentile(times, 95)),
        'cpu_ms_mean': 1e3 * float(cpu.mean()),
        'cpu_ms_p95': 1e3 * float(np.percentile(cpu, 95)),
    }


def iter_variations(n: int, seeds: int, names: Optional[list[str]] = None
                    ) -> Iterator[tuple[Variation, list[list[Frame]]]]:
    """Each selected variation with its frames for seeds 0 .. seeds - 1."""
    for var in VARIATIONS:
        if names and var.name not in names:
            continue
        yield var, [variation_frames(var, n, s) for s in range(seeds)]
