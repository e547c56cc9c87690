"""
Tier B: the one module with rclpy's private internals, checked both ways.

On the tested rclpy ``make_executor`` gives the ``LeanExecutor``; on any other version it gives
rclpy's public ``SingleThreadedExecutor`` with a warning, and a node with a polled subscription
still gets its messages.  No other module of ros2_ws/src touches rclpy's internals.
"""

import ast
from pathlib import Path
from typing import Any
import warnings

import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64

from needle_common.executor import (
    drain,
    LeanExecutor,
    make_executor,
    poll,
    rclpy_version,
    TESTED_RCLPY,
)
from needle_common.qos import STATE_QOS

pytestmark = pytest.mark.node

SRC = Path(__file__).resolve().parents[2] / 'ros2_ws' / 'src'
# rclpy's private names: the entity lists of Node, Executor's guard conditions and tasks, ...
PRIVATE = {'_timers', '_subscriptions', '_services', '_clients', '_guards', '_waitables',
           '_tasks', '_tasks_lock', '_sigint_gc', '_parameter_overrides', '_parameters',
           '_is_shutdown', '_callback_type'}
ALLOWED = {SRC / 'needle_common' / 'needle_common' / 'executor.py',  # the one module
           SRC / 'needle_tools' / 'needle_tools' / 'bag.py'}  # the MCAP adapter (pinned)


def test_the_tested_rclpy_gets_the_lean_executor(ros_context: Any) -> None:
    assert rclpy_version() == TESTED_RCLPY  # what constraints.txt installs
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        ex = make_executor(context=ros_context)
    try:
        assert isinstance(ex, LeanExecutor)
    finally:
        ex.shutdown()


def test_another_rclpy_falls_back_to_the_public_executor_and_still_works(
        ros_context: Any) -> None:
    with pytest.warns(RuntimeWarning, match='rclpy 7.9.0, not the tested'):
        ex = make_executor(context=ros_context, version='7.9.0')
    assert type(ex) is SingleThreadedExecutor
    got: list[float] = []
    node = Node('fallback_probe', context=ros_context)
    poll(node.create_subscription(Float64, 'fallback/x', lambda m: got.append(m.data),
                                  STATE_QOS))
    pub = node.create_publisher(Float64, 'fallback/x', STATE_QOS)
    ex.add_node(node)
    try:
        for _ in range(500):
            if pub.get_subscription_count():
                break
            ex.spin_once(timeout_sec=0.01)
        pub.publish(Float64(data=1.5))
        for _ in range(500):
            drain(node)  # nothing to drain: the public executor ran the callback
            if got:
                break
            ex.spin_once(timeout_sec=0.01)
        assert got == [1.5]
    finally:
        ex.shutdown()
        node.destroy_node()


def test_no_other_module_touches_rclpy_internals() -> None:
    found = []
    for path in sorted(SRC.rglob('*.py')):
        if path in ALLOWED or 'egg-info' in str(path):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.module
                     else [])
            found += [(path.name, n) for n in names
                      if n.startswith(('rclpy.impl', 'rclpy._'))]
            if (isinstance(node, ast.Attribute) and node.attr in PRIVATE
                    and not (isinstance(node.value, ast.Name) and node.value.id == 'self')):
                found.append((path.name, ast.unparse(node)))
    assert not found, found
