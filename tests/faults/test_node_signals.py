"""
Tier C: every node process (and the recorder) stops cleanly on SIGTERM and on SIGINT.

The whole graph's processes are started together (the scenario's parameters, so the nodes
exchange messages and the nmpc solver thread runs), each is seen in the ROS graph, then every
process gets the signal at once; each must exit with code 0.  The bound here is the launcher's
own stop stage (10 s; after it the launcher sends SIGKILL): the goal of 2 s is a figure, printed
here and by scripts/bench_graph.py, not asserted on a shared machine.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from helpers import spin_until
import pytest
from rclpy.node import Node
import yaml

from needle_bringup.launcher import NODE_MODULES
from needle_bringup.scenarios import scenario_path

pytestmark = pytest.mark.graph

STOP_BOUND_S = 10.0


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT], ids=['SIGTERM', 'SIGINT'])
def test_every_node_process_exits_0_on_the_signal(tmp_path: Path, ros_context: object,
                                                   executor: object,
                                                   sig: signal.Signals) -> None:
    params = yaml.safe_load(scenario_path('straight').read_text())
    params.pop('launcher')
    params_file = tmp_path / 'params.yaml'
    params_file.write_text(yaml.safe_dump(params))
    env = dict(os.environ)
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    try:
        for name, module in NODE_MODULES.items():
            logs[name] = open(tmp_path / f'{name}.log', 'w')
            procs[name] = subprocess.Popen(
                [sys.executable, '-m', module, '--ros-args', '--params-file', str(params_file),
                 '-r', f'__node:={name}'], stdout=logs[name], stderr=subprocess.STDOUT, env=env)
        logs['recorder'] = open(tmp_path / 'recorder.log', 'w')
        procs['recorder'] = subprocess.Popen(
            [sys.executable, '-m', 'needle_tools.bag_cli', 'record', str(tmp_path / 'bag'),
             '--name', 'sig_recorder', '--contract'], stdout=logs['recorder'],
            stderr=subprocess.STDOUT, env=env)
        probe = Node('signal_probe', context=ros_context)
        executor.add_node(probe)
        wanted = set(NODE_MODULES) | {'sig_recorder'}
        assert spin_until(executor, lambda: wanted <= set(probe.get_node_names()), timeout=90.0), \
            sorted(wanted - set(probe.get_node_names()))
        for p in procs.values():
            assert p.poll() is None
        t0 = time.monotonic()
        for p in procs.values():
            p.send_signal(sig)
        took: dict[str, float] = {}
        while len(took) < len(procs) and time.monotonic() - t0 < STOP_BOUND_S:
            for name, p in procs.items():
                if name not in took and p.poll() is not None:
                    took[name] = time.monotonic() - t0
            time.sleep(0.01)  # polling the exits, not waiting for an event
        order = sorted(took.items(), key=lambda kv: kv[1])
        print(f'{sig.name}: stop times ' + ', '.join(f'{n} {t:.2f} s' for n, t in order))
        codes = {n: p.poll() for n, p in procs.items()}
        tails = {n: (tmp_path / f'{n}.log').read_text()[-600:] for n, c in codes.items() if c}
        assert codes == {n: 0 for n in procs}, (codes, tails)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()
