#!/usr/bin/env python3
"""
Soak run: the whole graph with 100 Hz ultrasound frames for 10 simulated minutes, recorded.

Usage::

    python scripts/soak.py [--rate 0.5] [--sim-seconds 600] [--frame-rate 100]
        [--scenario straight] [--runs-dir runs] [--sample-s 5]

Writes a copy of the scenario with ``us_sim.frame_rate_hz`` = ``--frame-rate`` and the insertion
speed lowered so that the 140 mm insertion lasts ``--sim-seconds`` (sim time; at ``--rate`` R
the run takes ``sim_seconds / R`` wall seconds), runs ``scripts/launch.py`` on it and samples the
resident set size (``VmRSS`` of ``/proc/PID/status``) of every process the launcher started,
the recorder included, every ``--sample-s`` wall seconds.  At the end it prints, per process,
the RSS at the start (first sample after every node is up and ``--settle-s`` has passed) and at
the end (last sample before the launcher stops the nodes), and per topic the recorder's received
count, writer-queue drops and middleware-reported losses (``recorder.json``), with the number
of frames us_sim was configured to publish.  The figures go to ``<run>/soak.json`` too.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import re
import socket
import subprocess
import sys
import threading
import time
from typing import Any, Optional

import yaml

from needle_bringup.scenarios import scenario_path

STARTED = re.compile(r'launch: started (\S+) \(pid (\d+)\)')
RUN_DIR = re.compile(r'-> (\S+)/bag$')


def claim_domain_id() -> tuple[int, socket.socket]:
    """A ROS domain id no other local process holds (the tests' convention: bind port 22119+id)."""
    for did in range(101, 0, -1):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(('127.0.0.1', 22119 + did))
        except OSError:
            sock.close()
            continue
        return did, sock
    raise RuntimeError('no free ROS domain id on this machine (1..101 all claimed)')


def rss_kib(pid: int) -> Optional[int]:
    """VmRSS of a process in KiB, None once it has gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def soak_scenario(base: Path, out: Path, sim_seconds: float, frame_rate_hz: float) -> float:
    """Write the soak variant of scenario ``base`` to ``out``; return the insertion speed (m/s)."""
    data = yaml.safe_load(base.read_text())
    launcher = data.setdefault('launcher', {})
    common = data.setdefault('/**', {'ros__parameters': {}})['ros__parameters']
    depth = float(launcher.get('max_depth_m', common.get('max_depth_m', 0.14)))
    speed = depth / sim_seconds
    if speed < 1e-4:
        raise ValueError(f'sim_seconds {sim_seconds} gives {speed:.2e} m/s, below the '
                         'minimum insertion speed of the nodes, 1e-4 m/s')
    common['insertion_speed_mps'] = speed
    launcher['duration_s'] = sim_seconds + 30.0
    launcher['stop_timeout_s'] = 20.0
    data.setdefault('us_sim', {'ros__parameters': {}})['ros__parameters'][
        'frame_rate_hz'] = float(frame_rate_hz)
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return speed


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate', type=float, default=0.5, help='real-time factor of the run')
    parser.add_argument('--sim-seconds', type=float, default=600.0,
                        help='simulated duration of the insertion (s)')
    parser.add_argument('--frame-rate', type=float, default=100.0, help='us_sim frames/s')
    parser.add_argument('--scenario', default='straight', help='scenario name or YAML path')
    parser.add_argument('--runs-dir', default='runs', help='parent of run dirs (default: ./runs)')
    parser.add_argument('--sample-s', type=float, default=5.0, help='RSS sampling period (s)')
    parser.add_argument('--settle-s', type=float, default=10.0,
                        help='wall seconds after the last node started before the start RSS')
    args = parser.parse_args(argv)
    base = Path(args.scenario)
    if base.suffix not in ('.yaml', '.yml'):
        base = scenario_path(args.scenario)
    runs_dir = Path(args.runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    scen = runs_dir / f'soak_{os.getpid()}.yaml'
    try:
        speed = soak_scenario(base, scen, args.sim_seconds, args.frame_rate)
    except (ValueError, OSError, yaml.YAMLError) as exc:
        print(f'soak: {exc}', file=sys.stderr)
        return 2
    print(f'soak: {args.frame_rate:g} frames/s, {args.sim_seconds:g} sim s at rate {args.rate:g} '
          f'(about {args.sim_seconds / args.rate:.0f} s wall), insertion {speed * 1e3:.4f} mm/s',
          flush=True)
    cmd = [sys.executable, '-m', 'needle_bringup.launcher', '--scenario', str(scen),
           '--rate', repr(args.rate), '--runs-dir', str(runs_dir)]
    env = dict(os.environ)
    if 'ROS_DOMAIN_ID' not in env:
        did, _lock = claim_domain_id()  # held (bound) until this process exits
        env['ROS_DOMAIN_ID'] = str(did)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'soak: ROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}', flush=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    pids: dict[str, int] = {}
    state: dict[str, Any] = {'run_dir': None, 'all_started': None, 'stopping': False}
    lines: list[str] = []

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            m = STARTED.search(line)
            if m:
                pids[m.group(1)] = int(m.group(2))
                if m.group(1) == 'robot_driver':
                    state['all_started'] = time.monotonic()
            m = RUN_DIR.search(line.strip())
            if m and state['run_dir'] is None:
                state['run_dir'] = m.group(1)
            if 'stopping nodes' in line:
                state['stopping'] = True
            if 'launch: started' in line or 'died' in line or 'stopping' in line:
                print(line, end='', flush=True)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    start_rss: dict[str, int] = {}
    end_rss: dict[str, int] = {}
    peak_rss: dict[str, int] = {}
    t0 = time.monotonic()
    while proc.poll() is None:
        time.sleep(args.sample_s)
        if state['stopping']:
            continue
        started = state['all_started']
        ready = started is not None and time.monotonic() - started >= args.settle_s
        for name, pid in list(pids.items()):
            kib = rss_kib(pid)
            if kib is None:
                continue
            if ready and name not in start_rss:
                start_rss[name] = kib
            if ready:
                end_rss[name] = kib
            peak_rss[name] = max(peak_rss.get(name, 0), kib)
        if ready and int(time.monotonic() - t0) % 60 < args.sample_s:
            print(f'soak: {time.monotonic() - t0:.0f} s wall, RSS MiB '
                  + ', '.join(f'{n} {v / 1024:.0f}' for n, v in end_rss.items()), flush=True)
    t.join(timeout=10.0)
    wall = time.monotonic() - t0
    print(''.join(lines[-25:]), end='')
    run_dir = Path(state['run_dir']) if state['run_dir'] else None
    result: dict[str, Any] = {
        'rate': args.rate, 'sim_seconds': args.sim_seconds, 'frame_rate_hz': args.frame_rate,
        'insertion_speed_mps': speed, 'wall_s': round(wall, 1), 'launcher_exit': proc.returncode,
        'rss_kib': {n: {'start': start_rss.get(n), 'end': end_rss.get(n), 'peak': peak_rss.get(n)}
                    for n in pids},
    }
    print(f'\nsoak: launcher exit {proc.returncode}, {wall:.0f} s wall')
    print(f'{"process":14s} {"RSS start MiB":>14s} {"RSS end MiB":>12s} {"growth MiB":>11s} '
          f'{"peak MiB":>9s}')
    for n in pids:
        s, e, p = start_rss.get(n), end_rss.get(n), peak_rss.get(n)
        if s is None or e is None:
            print(f'{n:14s} {"(no sample)":>14s}')
            continue
        print(f'{n:14s} {s / 1024:14.1f} {e / 1024:12.1f} {(e - s) / 1024:+11.1f} '
              f'{(p or 0) / 1024:9.1f}')
    stats_path = run_dir / 'recorder.json' if run_dir else None
    if stats_path and stats_path.exists():
        stats = json.loads(stats_path.read_text())
        result['recorder'] = stats
        print(f'recorder: {stats["messages"]} messages, dropped (writer queue) '
              f'{stats["dropped_queue"]}, lost in transport {stats["lost_in_transport"]}')
        print(f'{"topic":24s} {"received":>9s} {"dropped":>8s} {"lost":>6s}')
        for topic, s in sorted(stats['topics'].items()):
            print(f'{topic:24s} {s["count"]:9d} {s["dropped_queue"]:8d} '
                  f'{s["lost_in_transport"]:6d}')
        print(f'us_sim configured to publish {args.frame_rate * args.sim_seconds:.0f} frames '
              f'in {args.sim_seconds:g} sim s')
        (run_dir / 'soak.json').write_text(json.dumps(result, indent=2))
    else:
        print('soak: recorder statistics missing', file=sys.stderr)
    return 0 if proc.returncode == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
