#!/usr/bin/env python3
"""
Benchmark: what the graph's messages cost without the nodes' work (the transport floor).

Every node of the graph is replaced by a stub with the same subscriptions (QoS of the contract)
and the same publications: recorded messages (serialized bytes, from a bag of a real run, so the
sizes are the graph's) published at the scenario's rates from one timer per process.  A stub
takes its messages raw and does nothing with them, drained at its timer as a polled
subscription is, so this is a lean lower bound of what the real nodes pay to exchange them.

It runs the stubs in two layouts and prints the CPU (% of a core) of every process and the total:

- ``processes``: one process per node, as the launcher runs the graph;
- ``grouped``: the same nodes in four processes (sim: robot_driver, plant, us_sim; tracking:
  us_ingest, tracker; control: predictor, nmpc; tools: recorder, viz, launcher), one executor
  each, as a component container would run them.

    python scripts/bench_transport.py BAG [--seconds 20] [--rate 1] [--layout processes grouped]

BAG is a bag of a graph run (e.g. ``runs/<stamp>/bag`` of ``scripts/launch.py``); it must hold
``/us/image`` (used for ``/us/image_raw`` too).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Any

# (topic, Hz at rate 1) each node publishes, and the topics it subscribes to, of the topics
# published at a rate: the topology of a real-time graph run (``python scripts/ros.py topic
# info`` on a live graph; tests/tools/test_bench_transport.py checks it against the nodes).
# Types and QoS are the contract's (needle_common.contract).
DIAG = ('/diagnostics', 1.0)
PUBS: dict[str, list[tuple[str, float]]] = {
    'robot_driver': [('/robot/joint_states', 30.0), ('/robot/status', 1.0), DIAG],
    'plant': [('/sim/needle_shape', 30.0), ('/sim/tip_truth', 30.0), DIAG],
    'us_sim': [('/us/image_raw', 30.0), ('/sim/us_truth', 30.0), DIAG],
    'us_ingest': [('/us/image', 30.0), DIAG],
    'tracker': [('/tracking/tip', 30.0), ('/tracking/cutting_path', 5.0), DIAG],
    'predictor': [('/model/prediction', 5.0), DIAG],
    'nmpc': [('/mpc/command', 1.0), DIAG],
    'viz': [('/viz/markers', 10.0), ('/us/image_annotated', 3.0), DIAG],
    'recorder': [],
    'launcher': [],
}
SUBS: dict[str, list[str]] = {
    'robot_driver': ['/model/prediction', '/mpc/command', '/tracking/tip'],
    'plant': ['/robot/joint_states'],
    'us_sim': ['/sim/needle_shape', '/robot/joint_states'],
    'us_ingest': ['/us/image_raw'],
    'tracker': ['/us/image', '/robot/joint_states'],
    'predictor': ['/robot/joint_states', '/tracking/tip', '/tracking/cutting_path',
                  '/mpc/command'],
    'nmpc': ['/robot/joint_states', '/tracking/tip', '/tracking/cutting_path'],
    'viz': ['/model/prediction', '/mpc/command', '/sim/needle_shape', '/tracking/tip',
            '/us/image', '/diagnostics'],
    'recorder': ['/robot/joint_states', '/robot/status', '/sim/needle_shape', '/sim/tip_truth',
                 '/sim/us_truth', '/us/image', '/tracking/tip', '/tracking/cutting_path',
                 '/model/prediction', '/mpc/command', '/viz/markers', '/us/image_annotated',
                 '/diagnostics'],
    'launcher': ['/robot/joint_states', '/robot/status', '/mpc/command', '/tracking/tip'],
}
LAYOUTS = {
    'processes': [[n] for n in PUBS],
    'grouped': [['robot_driver', 'plant', 'us_sim'], ['us_ingest', 'tracker'],
                ['predictor', 'nmpc'], ['recorder', 'viz', 'launcher']],
}
TICK_HZ = 30.0  # at rate 1


def _types() -> dict[str, tuple[str, str]]:
    """(type, QoS kind) of every published topic, from the contract."""
    from needle_common.contract import CONTRACT_TOPICS

    return {topic: CONTRACT_TOPICS[topic] for pubs in PUBS.values() for topic, _hz in pubs}


def payloads(bag: str) -> dict[str, bytes]:
    """The largest recorded message of each published topic (``/us/image`` for the raw one)."""
    from needle_tools.bag import BagReader

    want = set(_types()) - {'/us/image_raw'}
    out: dict[str, bytes] = {}
    for m in BagReader(bag).messages(sorted(want)):
        if len(m.data) > len(out.get(m.topic, b'')):
            out[m.topic] = bytes(m.data)
    missing = want - set(out)
    if missing:
        raise SystemExit(f'bench_transport: {bag} has no {", ".join(sorted(missing))}')
    out['/us/image_raw'] = out['/us/image']
    return out


def _payload_file(payload_dir: Path, topic: str) -> Path:
    """Where the master leaves a topic's recorded message for the workers."""
    return payload_dir / topic.strip('/').replace('/', '__')


def _msg_class(typ: str) -> Any:
    import importlib

    pkg, _, name = typ.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def run_worker(names: list[str], payload_dir: Path, seconds: float, rate: float) -> None:
    """Run the stubs ``names`` in this process until ``seconds`` have passed."""
    import rclpy
    from rclpy.node import Node

    from needle_common.executor import drain, LeanExecutor, poll
    from needle_common.qos import polled, SENSOR_QOS, STATE_QOS

    qos = {'state': STATE_QOS, 'sensor': SENSOR_QOS}
    types = _types()
    rclpy.init()
    executor = LeanExecutor()
    nodes = []
    taken = [0]

    def count(_data: bytes) -> None:
        taken[0] += 1

    for name in names:
        node = Node(f'{name}_stub')
        for topic in SUBS[name]:
            typ, q = types[topic]
            poll(node.create_subscription(_msg_class(typ), topic, count, polled(qos[q]),
                                          raw=True))
        pubs = []
        for topic, hz in PUBS[name]:
            typ, q = types[topic]
            data = _payload_file(payload_dir, topic).read_bytes()
            pubs.append((node.create_publisher(_msg_class(typ), topic, qos[q]), data,
                         max(1, round(TICK_HZ / hz))))
        tick = [0]

        def on_tick(node: Node = node, pubs: list = pubs, tick: list = tick) -> None:
            drain(node)
            tick[0] += 1
            for pub, data, every in pubs:
                if tick[0] % every == 0:
                    pub.publish(data)

        node.create_timer(1.0 / (TICK_HZ * rate), on_tick)
        executor.add_node(node)
        nodes.append(node)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown(timeout_sec=1.0)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    print(f'taken {taken[0]}', flush=True)


def cpu_s(pid: int) -> float:
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run_layout(layout: str, payload_dir: Path, seconds: float, warmup: float,
               rate: float) -> dict[str, Any]:
    procs = []
    for group in LAYOUTS[layout]:
        cmd = [sys.executable, __file__, '--worker', ','.join(group), '--payloads',
               str(payload_dir), '--seconds', str(warmup + seconds + 2.0), '--rate', str(rate)]
        procs.append(('+'.join(group), subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)))
    time.sleep(warmup)  # discovery and matching settle
    c0 = {name: cpu_s(p.pid) for name, p in procs}
    t0 = time.monotonic()
    time.sleep(seconds)
    dt = time.monotonic() - t0
    c1 = {name: cpu_s(p.pid) for name, p in procs}
    taken = {}
    for name, p in procs:
        out, _ = p.communicate(timeout=30)
        taken[name] = out.strip()
    cpu = {name: 100.0 * (c1[name] - c0[name]) / dt for name, _ in procs}
    return {'cpu': cpu, 'total': sum(cpu.values()), 'taken': taken}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', nargs='?', help='a bag of a graph run')
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--warmup', type=float, default=8.0)
    parser.add_argument('--rate', type=float, default=1.0,
                        help='real-time factor: every rate times this')
    parser.add_argument('--layout', nargs='+', default=list(LAYOUTS), choices=list(LAYOUTS))
    parser.add_argument('--worker', help=argparse.SUPPRESS)
    parser.add_argument('--payloads', help=argparse.SUPPRESS)
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.worker:
        run_worker(args.worker.split(','), Path(args.payloads), args.seconds, args.rate)
        return 0
    if not args.bag:
        parser.error('BAG is required')
    import tempfile

    with tempfile.TemporaryDirectory(prefix='bench_transport_') as tmp:
        payload_dir = Path(tmp)
        recorded = payloads(args.bag)
        for topic, data in recorded.items():
            _payload_file(payload_dir, topic).write_bytes(data)
        sizes = ', '.join(f'{t} {len(d)} B' for t, d in sorted(recorded.items()))
        print(f'bench_transport: payloads {sizes}')
        for layout in args.layout:
            r = run_layout(layout, payload_dir, args.seconds, args.warmup, args.rate)
            print(f'layout {layout}, rate {args.rate:g}: {len(r["cpu"])} processes, total '
                  f'{r["total"]:.1f} % of a core over {args.seconds:g} s')
            for name, c in sorted(r['cpu'].items(), key=lambda kv: -kv[1]):
                print(f'  {name:32s} {c:6.1f} %   ({r["taken"][name]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
