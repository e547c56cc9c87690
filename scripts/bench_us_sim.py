#!/usr/bin/env python3
"""
Benchmark: ultrasound frame generation rate (640x480 by default) on one core.

Prints the frames/s of ``UltrasoundSim.render`` (precomputed speckle textures) and, as a
baseline measured in the same run, of simulating the speckle from scratch for every frame
(scatterers * PSF, Hilbert envelope, log compression).  Goal: >= 60 frames/s.

    python scripts/bench_us_sim.py [--frames 300] [--width 640 --height 480]
"""

import argparse
import math
import os
import time

os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import cv2
import numpy as np

from needle_sim.us_sim import speckle_texture, UltrasoundSim, UsSimConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--frames', type=int, default=300)
    ap.add_argument('--baseline-frames', type=int, default=20)
    ap.add_argument('--width', type=int, default=640)
    ap.add_argument('--height', type=int, default=480)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    cfg = UsSimConfig(width=args.width, height=args.height, u0=args.width / 2,
                      v0=args.height / 2, texture_rows=max(1024, args.height + 64),
                      texture_cols=max(1024, args.width + 64))
    t0 = time.perf_counter()
    sim = UltrasoundSim(cfg, seed=0)
    t_init = time.perf_counter() - t0
    shape = np.column_stack([np.linspace(0.0, 0.14, 141), np.linspace(0.0, 5e-3, 141)])
    sim.render(0.05, shape)  # warm-up
    t0 = time.perf_counter()
    for k in range(args.frames):
        sim.render(0.02 + k * 2e-3 / 30.0, shape)  # probe moving at 2 mm/s, 30 Hz
    fps = args.frames / (time.perf_counter() - t0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(args.baseline_frames):
        env = np.abs(speckle_texture(args.height, args.width, cfg, cfg.scatterers_per_px, rng))
        cv2.convertScaleAbs(cv2.log(np.maximum(env, 1e-6)), alpha=40.0, beta=100.0)
    fps_base = args.baseline_frames / (time.perf_counter() - t0)
    print(f'image {args.width}x{args.height}, one thread (cv2.setNumThreads(1))')
    print(f'simulator init (two {cfg.texture_rows}x{cfg.texture_cols} textures): '
          f'{t_init:.2f} s')
    print(f'UltrasoundSim.render, precomputed textures: {fps:8.1f} frames/s '
          f'({1e3 / fps:.2f} ms/frame), goal >= 60')
    print(f'baseline, speckle simulated per frame:      {fps_base:8.1f} frames/s '
          f'({1e3 / fps_base:.2f} ms/frame)')
    print(f'speed-up: {fps / fps_base:.1f}x; real time at 30 Hz uses '
          f'{100.0 * 30.0 / fps:.0f} % of one core' if math.isfinite(fps) else '')


if __name__ == '__main__':
    main()
