#!/usr/bin/env python3
"""
The CPU the live view costs: the ``foxglove_bridge`` process at 30 frames/s.

    python scripts/bench_foxglove.py [--seconds 15] [--frame-rate 30]

Starts ``python -m needle_tools.foxglove_bridge`` (port 0), publishes from this process what
the graph publishes to it at the contract's rates (us/image 640x480 mono8 and the annotated
rgb8 image at the frame rate, tracking/tip and sim/tip_truth at the frame rate, the markers,
the prediction and the cutting path at 10 Hz, /diagnostics at 1 Hz), and reads the bridge's
CPU time (user + system, /proc) over ``--seconds`` twice: with no client (the bridge
subscribes nothing), then with a Foxglove client (``websockets``) subscribed to every channel.
Prints the % of one core of each phase and the messages the client received per second.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np


def cpu_s(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def main(argv: list[str] | None = None) -> int:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PointStamped, Pose, PoseArray
    import rclpy
    from sensor_msgs.msg import Image
    from visualization_msgs.msg import Marker, MarkerArray

    from needle_common.conversions import image_cdr
    from needle_common.diagnostics import DIAGNOSTICS_QOS
    from needle_common.qos import SENSOR_QOS, STATE_QOS

    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--seconds', type=float, default=15.0)
    ap.add_argument('--frame-rate', type=float, default=30.0)
    args = ap.parse_args(argv)
    log = tempfile.NamedTemporaryFile('w+', suffix='.log', delete=False)
    bridge = subprocess.Popen([sys.executable, '-m', 'needle_tools.foxglove_bridge',
                               '--ros-args', '-p', 'port:=0'], stdout=log,
                              stderr=subprocess.STDOUT, env=os.environ)
    port = 0
    deadline = time.monotonic() + 60
    while not port and time.monotonic() < deadline and bridge.poll() is None:
        m = re.search(r'ws://[\d.]+:(\d+)', Path(log.name).read_text())
        port = int(m.group(1)) if m else 0
        time.sleep(0.1)
    if not port:
        print('bridge did not start:', Path(log.name).read_text(), file=sys.stderr)
        return 1
    rclpy.init()
    node = rclpy.create_node('bench_graph')
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    ann = Image(height=240, width=320, encoding='rgb8', step=960,
                data=rng.integers(0, 256, 240 * 960, dtype=np.uint8).tobytes())
    pubs = {
        'img': node.create_publisher(Image, 'us/image', SENSOR_QOS),
        'ann': node.create_publisher(Image, 'us/image_annotated', SENSOR_QOS),
        'tip': node.create_publisher(PointStamped, 'tracking/tip', SENSOR_QOS),
        'truth': node.create_publisher(PointStamped, 'sim/tip_truth', SENSOR_QOS),
        'markers': node.create_publisher(MarkerArray, 'viz/markers', STATE_QOS),
        'pred': node.create_publisher(PoseArray, 'model/prediction', STATE_QOS),
        'path': node.create_publisher(PoseArray, 'tracking/cutting_path', STATE_QOS),
        'diag': node.create_publisher(DiagnosticArray, '/diagnostics', DIAGNOSTICS_QOS),
    }
    markers = MarkerArray(markers=[Marker(ns=f'm{k}', id=0) for k in range(9)])
    poses = PoseArray(poses=[Pose() for _ in range(140)])
    stop = threading.Event()

    def publish() -> None:
        period = 1.0 / args.frame_rate
        k = 0
        due = time.monotonic()
        while not stop.is_set():
            t = time.time_ns()
            pubs['img'].publish(image_cdr(frame, t // 10**9, t % 10**9, 'us_probe'))
            pubs['ann'].publish(ann)
            pubs['tip'].publish(PointStamped())
            pubs['truth'].publish(PointStamped())
            if k % max(1, int(args.frame_rate / 10)) == 0:
                for name, msg in (('markers', markers), ('pred', poses), ('path', poses)):
                    pubs[name].publish(msg)
            if k % int(args.frame_rate) == 0:
                pubs['diag'].publish(DiagnosticArray(status=[DiagnosticStatus(name='x')]))
            k += 1
            due += period
            stop.wait(max(0.0, due - time.monotonic()))

    got = {'n': 0}
    client_stop = threading.Event()
    subscribed = threading.Event()

    def client() -> None:
        from websockets.sync.client import connect

        with connect(f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'], proxy=None,
                     compression=None, max_size=2**24) as ws:
            while not client_stop.is_set():
                try:
                    msg = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    doc = json.loads(msg)
                    if doc['op'] == 'advertise':
                        ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                            {'id': c['id'], 'channelId': c['id']} for c in doc['channels']]}))
                        subscribed.set()
                elif msg[0] == 0x01:
                    got['n'] += 1

    sender = threading.Thread(target=publish, daemon=True)
    sender.start()
    try:
        time.sleep(2.0)  # discovery (no client: nothing to match)
        c0 = cpu_s(bridge.pid)
        time.sleep(args.seconds)
        idle = (cpu_s(bridge.pid) - c0) / args.seconds
        watcher = threading.Thread(target=client, daemon=True)
        watcher.start()
        subscribed.wait(20)
        time.sleep(3.0)  # the bridge subscribes, the graph matches it
        c0, n0 = cpu_s(bridge.pid), got['n']
        time.sleep(args.seconds)
        busy = (cpu_s(bridge.pid) - c0) / args.seconds
        rate = (got['n'] - n0) / args.seconds
        client_stop.set()
        watcher.join(5)
    finally:
        stop.set()
        sender.join(5)
        bridge.terminate()
        bridge.wait(20)
        node.destroy_node()
        rclpy.try_shutdown()
    print(f'foxglove_bridge at {args.frame_rate:g} frames/s (640x480 mono8 us/image, 320x240 '
          f'rgb8 annotated, tips, markers, paths, diagnostics), {args.seconds:g} s each:')
    print(f'  no client:                     {100 * idle:5.1f} % of a core')
    print(f'  a client on every channel:     {100 * busy:5.1f} % of a core '
          f'({rate:.0f} messages/s received)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
