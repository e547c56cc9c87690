#!/usr/bin/env python3
"""
Benchmark: the whole graph's CPU, delivered rates and latencies, against its compute floor.

Launches the graph (``needle_bringup.launcher``, recorded) at a real-time factor for a sim
duration, samples every process's CPU time and RSS from /proc once a second, and prints:

- per process: mean CPU (% of one core, over the run from the first joint sample) and peak RSS;
- every contract topic's delivered rate in the bag against its configured rate (per sim s);
- frame -> tip and frame -> next decision latency p50/p95/max (wall ms), decision compute
  p50/p95/max (the nmpc node's own ``mpc/solve_time``), frames published / turned into a tip;
- the compute floor: the per-call cost of each node's core measured in this same process after
  the run (ultrasound frame, tracker frame, plant step, prediction, robot control cycle; the
  decisions' measured compute from the bag), times the rates of the run, beside the graph's
  CPU as a ratio.

    python scripts/bench_graph.py [--rate 1] [--duration 60] [--scenario straight]
        [--busy 1] [--json out.json] [--keep]

``--busy N`` starts N processes that each keep one core busy for the whole run (the "another
job on the machine" case).  ``--duration`` is in sim seconds (0: until the insertion ends).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Optional

import numpy as np
import yaml

CLK_TCK = os.sysconf('SC_CLK_TCK')
PAGE = os.sysconf('SC_PAGE_SIZE')


def proc_times(pid: int) -> Optional[tuple[float, int]]:
    """(utime + stime in s, RSS bytes) of a process and its threads, or None if gone."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
    except OSError:
        return None
    # fields[0] is state (field 3); utime = field 14, stime = 15, rss = 24 (1-based)
    cpu = (int(fields[11]) + int(fields[12])) / CLK_TCK
    return cpu, int(fields[21]) * PAGE


def busy_loop() -> None:  # pragma: no cover - a CPU hog for --busy
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF


class Sampler(threading.Thread):
    """Samples the CPU time and RSS of named pids once a second."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.pids: dict[str, int] = {}
        self.samples: dict[str, list[tuple[float, float, int]]] = {}
        self.stop = threading.Event()
        self.lock = threading.Lock()

    def add(self, name: str, pid: int) -> None:
        with self.lock:
            self.pids[name] = pid
            self.samples.setdefault(name, [])

    def run(self) -> None:
        while not self.stop.is_set():
            now = time.monotonic()
            with self.lock:
                items = list(self.pids.items())
            for name, pid in items:
                r = proc_times(pid)
                if r is not None:
                    self.samples[name].append((now, r[0], r[1]))
            self.stop.wait(1.0)

    def cpu(self, t0: float, t1: float) -> dict[str, dict[str, float]]:
        """Mean CPU % of a core within [t0, t1] and peak RSS (MB) per process."""
        out = {}
        for name, s in self.samples.items():
            inside = [x for x in s if t0 <= x[0] <= t1]
            if len(inside) < 2:
                continue
            dt = inside[-1][0] - inside[0][0]
            out[name] = {'cpu_pct': 100.0 * (inside[-1][1] - inside[0][1]) / max(dt, 1e-9),
                         'rss_mb': max(x[2] for x in s) / 2 ** 20}
        return out


def configured_rates(params: dict[str, Any], rate: float) -> dict[str, float]:
    """Configured rate (Hz of sim time) of each periodic contract topic, from params.yaml."""
    def p(node: str, name: str, default: float) -> float:
        return float(params.get(node, {}).get('ros__parameters', {}).get(name, default))
    frames = p('us_sim', 'frame_rate_hz', 30.0)
    joints = p('robot_driver', 'publish_rate_hz', 100.0)
    rates = {'/us/image_raw': frames, '/us/image': frames, '/sim/us_truth': frames,
             '/robot/joint_states': joints,
             '/sim/tip_truth': min(p('plant', 'update_rate_hz', 30.0), joints),
             '/sim/needle_shape': p('plant', 'shape_rate_hz', 30.0),
             '/tracking/cutting_path': p('tracker', 'path_rate_hz', 5.0),
             '/model/prediction': p('predictor', 'rate_hz', 5.0),
             '/mpc/command': 1.0 / p('nmpc', 'period_s', 1.0)}
    if rate != 1.0:
        rates['/clock'] = p('robot_driver', 'clock_publish_rate_hz', 10.0)
    return rates


def bag_figures(bag: Path, params: dict[str, Any], rate: float) -> dict[str, Any]:
    """Delivered rates, latencies, frame -> tip counts from the run's bag."""
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image, JointState

    from needle_tools.bag import BagReader
    from needle_tools.latency import bag_latencies, percentiles

    reader = BagReader(str(bag))
    counts = {t: i.count for t, i in reader.info.topics.items()}
    js = [deserialize_message(m.data, JointState) for m in
          reader.messages(['/robot/joint_states'])]
    t_js = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in js])
    sim_span = float(t_js.max() - t_js.min()) if t_js.size > 1 else float('nan')
    delivered = {}
    for topic, hz in configured_rates(params, rate).items():
        if topic not in counts:
            continue  # not recorded (us/image_raw unless asked for)
        delivered[topic] = {'configured_hz': hz, 'delivered_hz': counts.get(topic, 0) / sim_span}
    frame_stamps = set()
    # the frames the tracker was given (us/image_raw is recorded only on request)
    for m in reader.messages(['/us/image']):
        h = deserialize_message(m.data, Image).header
        frame_stamps.add(h.stamp.sec * 10 ** 9 + h.stamp.nanosec)
    tip_stamps = set()
    for m in reader.messages(['/tracking/tip']):
        h = deserialize_message(m.data, PointStamped).header
        tip_stamps.add(h.stamp.sec * 10 ** 9 + h.stamp.nanosec)
    lat = bag_latencies(str(bag))
    depth = float(js[-1].position[list(js[-1].name).index('insertion')]) if js else float('nan')
    return {'sim_span_s': sim_span, 'final_depth_m': depth, 'delivered': delivered,
            'frames_recorded': len(frame_stamps), 'tips': len(tip_stamps),
            'frames_with_tip': len(frame_stamps & tip_stamps),
            'tip_ms': _ms(percentiles(lat['tip_s'])),
            'next_decision_ms': _ms(percentiles(lat['next_decision_s'])),
            'solve_ms': _ms(percentiles(lat['solve_s'])),
            'solve_total_s': float(np.sum(lat['solve_s'])) if lat['solve_s'] else 0.0,
            'n_decisions': len(lat['solve_s']), 'latency_note': lat['note']}


def _ms(p: Optional[dict[str, float]]) -> Optional[dict[str, float]]:
    if p is None:
        return None
    return {'n': p['n'], 'p50': 1e3 * p['p50'], 'p95': 1e3 * p['p95'], 'max': 1e3 * p['max']}


def core_costs(params: dict[str, Any]) -> dict[str, float]:
    """Per-call wall time (s) of each node's core, measured here on one thread."""
    import cv2

    from needle_model.mechanics import MechanicsModel, ModelOptions
    from needle_model.params import NeedleParams
    from needle_sim.plant import Plant, PlantConfig
    from needle_sim.us_sim import UltrasoundSim, UsSimConfig
    from needle_tracking.tracker import NeedleTracker, TrackerConfig

    cv2.setNumThreads(1)
    out: dict[str, float] = {}
    plant = Plant(PlantConfig(), seed=1)
    speed, dt = 0.002, 0.01
    depth = 0.005
    for _ in range(300):  # warm up to 11 mm
        depth += speed * dt
        plant.step(dt, depth, 0.0)
    n = 300
    t0 = time.perf_counter()
    for _ in range(n):
        depth += speed * dt
        plant.step(dt, depth, 0.0)
    out['plant_step'] = (time.perf_counter() - t0) / n
    # frames as the graph makes them: the probe plane 1 mm behind a tip advancing at 2 mm/s
    sim = UltrasoundSim(UsSimConfig(), seed=1)
    shapes = []
    for _ in range(120):
        for _ in range(3):
            depth += speed * dt
            plant.step(dt, depth, 0.0)
        shapes.append((depth - 1e-3, plant.shape()))
    t0 = time.perf_counter()
    frames = [sim.render(x, shape) for x, shape in shapes]
    out['us_frame'] = (time.perf_counter() - t0) / len(frames)
    tracker = NeedleTracker(TrackerConfig(reacquire_confidence=0.4), init_uv=frames[0][1])
    t0 = time.perf_counter()
    ok = sum(tracker.update(f).ok for f, _ in frames)
    out['tracker_frame'] = (time.perf_counter() - t0) / len(frames)
    if ok < 0.9 * len(frames):
        print(f"bench_graph: the floor's tracker tracked only {ok} of {len(frames)} frames",
              file=sys.stderr)
    n_modes = int(params.get('predictor', {}).get('ros__parameters', {}).get('n_modes', 4))
    model = MechanicsModel(NeedleParams(), ModelOptions(n_modes=n_modes))
    n = 10
    t0 = time.perf_counter()
    for k in range(n):
        d0 = 0.02 + 0.005 * k
        state = model.initial_state(d0, 0.0, None, 1, speed)
        model.predict(state, 0.14, speed, [])
    out['prediction'] = (time.perf_counter() - t0) / n
    # the driver's core: one control cycle of RobotDriverCore
    # (its 1 kHz stage ticks), heartbeats fresh
    from needle_robot.robot import RobotConfig, RobotDriverCore
    from needle_sim.stages import SimStages

    robot = RobotDriverCore(RobotConfig(), SimStages(RobotConfig()))
    robot.set_plan([0.03, 0.06])
    cycle = 1.0 / float(params.get('robot_driver', {}).get('ros__parameters', {}).get(
        'publish_rate_hz', 30.0))
    n = 300
    t0 = time.perf_counter()
    for _ in range(n):
        robot.note_tracking()
        robot.note_command()
        robot.step(cycle)
    out['robot_cycle'] = (time.perf_counter() - t0) / n
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--rate', type=float, default=1.0, help='real-time factor')
    ap.add_argument('--duration', type=float, default=60.0,
                    help='sim seconds of insertion to run (0: to the scenario end)')
    ap.add_argument('--scenario', default='straight')
    ap.add_argument('--busy', type=int, default=0, help='processes keeping a core busy')
    ap.add_argument('--json', help='write the figures here')
    ap.add_argument('--keep', action='store_true', help='keep the run directory')
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='passed to the launcher')
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix='bench_graph_'))
    cmd = [sys.executable, '-m', 'needle_bringup.launcher', '--scenario', args.scenario,
           '--rate', repr(args.rate), '--runs-dir', str(tmp)]
    if args.duration > 0:
        # the run ends on its duration: the insertion starts after the graph is up
        cmd += ['--duration', repr(args.duration)]
    for s in args.set:
        cmd += ['--set', s]
    hogs = [multiprocessing.Process(target=busy_loop, daemon=True) for _ in range(args.busy)]
    for h in hogs:
        h.start()
    sampler = Sampler()
    sampler.start()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sampler.add('launcher', proc.pid)
    run_dir: Optional[Path] = None
    moving_t: Optional[float] = None
    end_reason = ''
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        m = re.match(r'launch: started (\S+) \(pid (\d+)\)', line)
        if m:
            sampler.add(m.group(1), int(m.group(2)))
        m = re.match(r'^run (\S+)$', line.strip())
        if m:
            run_dir = Path(m.group(1))
        if moving_t is None and re.search(r'depth\s+[0-9.]+ mm', line):
            moving_t = time.monotonic()
        m = re.match(r'launch: (.*); stopping nodes', line)
        if m:
            end_reason = m.group(1)
            t_end = time.monotonic()
    rc = proc.wait()
    sampler.stop.set()
    for h in hogs:
        h.terminate()
    if run_dir is None or not end_reason:
        sys.stdout.write(''.join(lines[-40:]))
        print(f'bench_graph: the launcher failed (exit {rc})', file=sys.stderr)
        return 1
    report = json.loads((run_dir / 'report.json').read_text())
    driver_log = run_dir / 'logs' / 'robot_driver.log'
    halts = [ln.split(']: ', 1)[-1].strip() for ln in
             (driver_log.read_text().splitlines() if driver_log.exists() else [])
             if 'insertion halted' in ln]
    params = yaml.safe_load((run_dir / 'params.yaml').read_text())
    # CPU over the run from the last node's start (the graph is up) to the end of the run
    starts = [s[0][0] for s in sampler.samples.values() if s]
    t_start = max(starts) + 2.0 if moving_t is None else moving_t
    cpu = sampler.cpu(t_start, t_end)
    total = sum(v['cpu_pct'] for v in cpu.values())
    figs = bag_figures(run_dir / 'bag', params, args.rate)
    costs = core_costs(params)
    rates = configured_rates(params, args.rate)
    floor = args.rate * (rates['/us/image'] * (costs['us_frame'] + costs['tracker_frame'])
                         + rates['/sim/tip_truth'] * costs['plant_step']
                         + rates['/model/prediction'] * costs['prediction']
                         + rates['/robot/joint_states'] * costs['robot_cycle'])
    wall = max(t_end - t_start, 1e-9)
    floor += args.rate * figs['solve_total_s'] / max(figs['sim_span_s'], 1e-9)
    result = {'rate': args.rate, 'busy': args.busy, 'scenario': args.scenario,
              'end_reason': end_reason, 'wall_s': wall, 'cpu': cpu, 'cpu_total_pct': total,
              'core_costs_ms': {k: 1e3 * v for k, v in costs.items()},
              'floor_pct': 100.0 * floor, 'report_end': report.get('end_reason'),
              'halts': halts,
              'recorder': {k: report.get('recorder', {}).get(k) for k in
                           ('messages', 'lost_in_transport', 'dropped_queue', 'unseen')},
              **figs}
    print(f'bench_graph: scenario {args.scenario}, rate {args.rate:g}, busy cores {args.busy}, '
          f'{os.cpu_count()} cores; {end_reason}; final depth {figs["final_depth_m"] * 1e3:.1f} mm'
          f'; sampled {wall:.1f} s wall')
    print(f'{"process":14s} {"CPU % core":>10s} {"RSS MB":>8s}')
    for name, v in sorted(cpu.items(), key=lambda kv: -kv[1]['cpu_pct']):
        print(f'{name:14s} {v["cpu_pct"]:10.1f} {v["rss_mb"]:8.0f}')
    print(f'{"total":14s} {total:10.1f}')
    print('topic                      configured Hz  delivered Hz (per sim s)')
    for topic, d in figs['delivered'].items():
        print(f'{topic:26s} {d["configured_hz"]:13.1f} {d["delivered_hz"]:13.1f}')
    tracked = figs['frames_with_tip'] / max(figs['frames_recorded'], 1)
    print(f'frames recorded {figs["frames_recorded"]}, with a tip {figs["frames_with_tip"]} '
          f'({100 * tracked:.1f} %); recorder lost {result["recorder"]["lost_in_transport"]}, '
          f'unseen {result["recorder"]["unseen"]}')

    def pr(label: str, p: Optional[dict[str, float]]) -> None:
        if p is None:
            print(f'{label:28s} n/a')
        else:
            print(f'{label:28s} p50 {p["p50"]:7.1f}  p95 {p["p95"]:7.1f}  max {p["max"]:7.1f} ms'
                  f'  (n {p["n"]})')
    pr('frame -> tip (wall)', figs['tip_ms'])
    pr('frame -> next decision', figs['next_decision_ms'])
    pr('decision compute', figs['solve_ms'])
    print('core costs (one thread, this process): ' + ', '.join(
        f'{k} {v:.3f} ms' for k, v in result['core_costs_ms'].items()))
    print(f'compute floor {result["floor_pct"]:.1f} % of a core; graph {total:.1f} %: '
          f'{total / max(result["floor_pct"], 1e-9):.1f}x the floor')
    stops = {p['name']: p.get('stop_s') for p in report.get('processes', [])
             if p.get('stop_s') is not None}
    result['stop_s'] = stops
    if stops:
        slow = max(stops, key=stops.get)
        print(f'stop on SIGTERM: every process within {stops[slow]:.2f} s (slowest {slow}); '
              + ', '.join(f'{n} {t:.2f}' for n, t in sorted(stops.items(), key=lambda kv: kv[1])))
    print(f'insertion halts: {len(halts)}' + (' (' + '; '.join(halts[:4]) + ')' if halts else ''))
    if figs['latency_note']:
        print(f'note: {figs["latency_note"]}')
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    if args.keep:
        print(f'run directory kept: {run_dir}')
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
