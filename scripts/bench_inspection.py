#!/usr/bin/env python3
"""
What looking costs the graph: CPU of the graph's processes per verb, by how the verb asks.

    python scripts/bench_inspection.py [--verbs 10] [--window 8]

Part 1, a participant joining.  The launcher starts the graph without the robot driver
(plant, us_sim, us_ingest, tracker, predictor, nmpc; nothing moves, so the processes are
nearly idle and what a join costs them stands out).  Then ``--verbs`` verbs run one after the
other, three ways, and the CPU time (user + system, /proc) the graph's processes (the nodes
and the launcher) spend meanwhile, minus their idle rate, is divided by the number of verbs:

- ``participant, default node`` (before issue 30): a process with rclpy's default node (its
  parameter and type-description services, /rosout) that discovers the graph for 1.5 s and
  leaves, as ``needle_ros node list`` did;
- ``participant, lean node``: the same with the verbs' node now (``rosargs.verb_node``), as
  ``--no-daemon`` and the data verbs (``echo``, ``hz``, ``bw``, ``pub``) still do;
- ``daemon``: ``needle_ros node list`` asking the discovery daemon (no participant joins).

Part 2, an echo on the frames: a stub publishes 640x480 mono8 frames at 30 Hz on
``/bench/image``; its CPU without a subscriber and with ``needle_echo hz /bench/image``
subscribed, and the hz process's own CPU.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import time

PARTICIPANT = """
import sys, time, rclpy
rclpy.init()
if sys.argv[1] == 'lean':
    from needle_tools.rosargs import verb_node
    node = verb_node('bench_verb')
else:
    node = rclpy.create_node('bench_verb')
end = time.monotonic() + 1.5
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
    node.get_node_names_and_namespaces()
node.destroy_node()
rclpy.shutdown()
"""

FRAMES = """
import time, numpy as np, rclpy
from sensor_msgs.msg import Image
from needle_common.conversions import image_cdr
from needle_common.qos import SENSOR_QOS
rclpy.init()
node = rclpy.create_node('bench_frames')
pub = node.create_publisher(Image, '/bench/image', SENSOR_QOS)
frame = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
due = time.monotonic()
while rclpy.ok():
    t = time.time_ns()
    pub.publish(image_cdr(frame, t // 10**9, t % 10**9, 'us_probe'))
    due += 1 / 30
    time.sleep(max(0.0, due - time.monotonic()))
"""


def cpu_s(pid: int) -> float:
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def total(pids: list[int]) -> float:
    return sum(cpu_s(p) for p in pids)


def by_thread(pids: list[int]) -> tuple[float, float]:
    """CPU of the processes' main threads (Python: the executor) and of their other threads."""
    main = other = 0.0
    for pid in pids:
        try:
            tids = os.listdir(f'/proc/{pid}/task')
        except OSError:
            continue
        for tid in tids:
            try:
                f = Path(f'/proc/{pid}/task/{tid}/stat').read_text().rsplit(')', 1)[1].split()
            except OSError:
                continue
            t = (int(f[11]) + int(f[12])) / os.sysconf('SC_CLK_TCK')
            if int(tid) == pid:
                main += t
            else:
                other += t
    return main, other


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--verbs', type=int, default=10)
    ap.add_argument('--window', type=float, default=8.0, help='idle window, s')
    args = ap.parse_args(argv)
    py = sys.executable
    runs = Path(tempfile.mkdtemp(prefix='bench_inspection_'))
    log = runs / 'launch.log'
    launch = subprocess.Popen(
        [py, '-m', 'needle_bringup.launcher', '--scenario', 'straight', '--nodes',
         'plant,us_sim,us_ingest,tracker,predictor,nmpc', '--no-record', '--no-viz',
         '--runs-dir', str(runs), '--duration', '3600'], stdout=log.open('w'),
        stderr=subprocess.STDOUT, env=os.environ)
    try:
        deadline = time.monotonic() + 180
        while 'up' not in log.read_text().split('launch: ')[-1] and time.monotonic() < deadline:
            if launch.poll() is not None:
                print(log.read_text(), file=sys.stderr)
                return 1
            time.sleep(0.5)
        pids = [launch.pid] + [int(p) for p in re.findall(r'\(pid (\d+)\)', log.read_text())]
        subprocess.run([py, '-m', 'needle_tools.ros_cli', 'daemon', 'start'],
                       capture_output=True, env=os.environ)
        time.sleep(3.0)  # the graph settles after the daemon joined (once)
        c0, bt0 = total(pids), by_thread(pids)
        time.sleep(args.window)
        idle = (total(pids) - c0) / args.window
        bt1 = by_thread(pids)
        m_idle = [(b - a) / args.window for a, b in zip(bt0, bt1)]
        print(f'graph of {len(pids)} processes (no driver: nothing moves), idle '
              f'{100 * idle:.1f} % of a core; {args.verbs} verbs each way:')
        modes = {
            'participant, default node (before)': [py, '-c', PARTICIPANT, 'default'],
            'participant, lean node (--no-daemon)': [py, '-c', PARTICIPANT, 'lean'],
            'daemon (needle_ros node list)': [py, '-m', 'needle_tools.ros_cli', 'node',
                                              'list'],
        }
        names = dict(re.findall(r'started (\w+) \(pid (\d+)\)', log.read_text()))
        by_pid = {int(v): k for k, v in names.items()}
        by_pid[launch.pid] = 'launcher'
        for name, cmd in modes.items():
            t0, c0, t_main = time.monotonic(), total(pids), by_thread(pids)
            per = {p: cpu_s(p) for p in pids}
            for _ in range(args.verbs):
                subprocess.run(cmd, capture_output=True, env=os.environ, timeout=120)
            time.sleep(2.0)  # the last one leaves: the graph drops it
            span = time.monotonic() - t0
            extra = total(pids) - c0 - idle * span
            main, other = by_thread(pids)
            d_main = main - t_main[0] - m_idle[0] * span
            d_other = other - t_main[1] - m_idle[1] * span
            print(f'  {name:40s} {1e3 * extra / args.verbs:7.1f} ms of graph CPU per verb '
                  f'({span / args.verbs:.2f} s each): main (Python) threads '
                  f'{1e3 * d_main / args.verbs:.1f} ms, middleware threads '
                  f'{1e3 * d_other / args.verbs:.1f} ms', flush=True)
            print('      by process (ms per verb, with its idle share): ' + ', '.join(
                f'{by_pid.get(p, p)} {1e3 * (cpu_s(p) - per[p]) / args.verbs:.1f}'
                for p in pids))
        # part 2: an echo on the frames
        frames = subprocess.Popen([py, '-c', FRAMES], env=os.environ)
        time.sleep(3.0)
        c0 = cpu_s(frames.pid)
        time.sleep(args.window)
        alone = (cpu_s(frames.pid) - c0) / args.window
        hz = subprocess.Popen([py, '-m', 'needle_tools.echo', 'hz', '/bench/image'],
                              stdout=subprocess.DEVNULL, env=os.environ)
        time.sleep(4.0)
        c0, h0 = cpu_s(frames.pid), cpu_s(hz.pid)
        time.sleep(args.window)
        watched = (cpu_s(frames.pid) - c0) / args.window
        hz_cpu = (cpu_s(hz.pid) - h0) / args.window
        hz.terminate()
        hz.wait(20)
        frames.terminate()
        frames.wait(20)
        print(f'frames at 30 Hz (640x480 mono8): publisher {100 * alone:.1f} % of a core '
              f'alone, {100 * watched:.1f} % with echo hz subscribed; the hz process '
              f'{100 * hz_cpu:.1f} %')
    finally:
        subprocess.run([py, '-m', 'needle_tools.ros_cli', 'daemon', 'stop'],
                       capture_output=True, env=os.environ)
        launch.terminate()
        launch.wait(60)
    return 0


if __name__ == '__main__':
    sys.exit(main())
