#!/usr/bin/env python3
"""
Throughput of igtl_source: 640x480 frames over OpenIGTLink at 30 frames/s, and its CPU cost.

Usage::

    python scripts/bench_igtl.py [--seconds 20] [--rate 30] [--dtype uint8|uint16]
        [--width 640 --height 480]

An OpenIGTLink server in this process (needle_igtl.transport.IgtlServer) sends IMAGE
``Image_Reference`` frames (speckle-like noise, the spacing of the contract) at ``--rate`` to an
``igtl_source`` process (fixed probe); a subscriber here counts what arrives on
``us/image_raw``.  Printed: frames sent and received, the received rate, and igtl_source's CPU
over the streaming window (from /proc: user + system time), as a share of one core and in ms
per frame.  Not a test: the machine's load sets the figures.
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--rate', type=float, default=30.0)
    parser.add_argument('--dtype', choices=('uint8', 'uint16'), default='uint8')
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=480)
    args = parser.parse_args()

    from needle_igtl.conversions import image_message
    from needle_igtl.transport import IgtlServer
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    env = dict(os.environ)
    env.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    server = IgtlServer(port=0, host='127.0.0.1')
    window = ['-p', 'window_min:=0.0', '-p', 'window_max:=4095.0'] if args.dtype == 'uint16' \
        else []
    proc = subprocess.Popen(
        [sys.executable, '-m', 'needle_igtl.igtl_source_node', '--ros-args', '-p',
         f'port:={server.port}', '-p', "probe_device:=''", '-p', 'reconnect_period_s:=0.05',
         *window], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node('bench_igtl')
    received = [0]
    node.create_subscription(Image, 'us/image_raw', lambda _: received.__setitem__(
        0, received[0] + 1), QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                                        reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)
    try:
        deadline = time.monotonic() + 60
        while (server.clients == 0 or node.count_publishers('us/image_raw') == 0) \
                and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if server.clients == 0:
            print('bench_igtl: igtl_source did not connect', file=sys.stderr)
            return 1
        rng = np.random.default_rng(0)
        top = 255 if args.dtype == 'uint8' else 4095
        frames = [rng.integers(0, top, (args.height, args.width)).astype(args.dtype)
                  for _ in range(8)]
        n = int(args.seconds * args.rate)
        c0, t0 = cpu_s(proc.pid), time.monotonic()
        for k in range(n):
            due = t0 + k / args.rate
            while time.monotonic() < due:
                rclpy.spin_once(node, timeout_sec=max(0.0, due - time.monotonic()))
            server.send(image_message('Image_Reference', frames[k % len(frames)],
                                      time.time_ns(), 0.063, (args.width / 2, args.height / 2)))
        server.flush()
        end = time.monotonic() + 2.0
        while received[0] < n and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        wall = time.monotonic() - t0
        cpu = cpu_s(proc.pid) - c0
        print(f'bench_igtl: {args.width}x{args.height} {args.dtype} at {args.rate:g} frames/s '
              f'for {args.seconds:g} s: sent {n}, received {received[0]} on us/image_raw '
              f'({received[0] / (n / args.rate):.1f} frames/s), dropped by the server '
              f'{server.dropped}; igtl_source CPU {cpu:.2f} s in {wall:.1f} s = '
              f'{100 * cpu / wall:.0f} % of one core, {1e3 * cpu / max(received[0], 1):.2f} ms '
              f'per frame; load average {os.getloadavg()[0]:.1f}')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.terminate()
        proc.wait(10)
        server.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
