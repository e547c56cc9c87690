"""
Tier B: the stubs of scripts/bench_transport.py have the real nodes' topology.

The transport-floor benchmark replaces every node by a stub that subscribes and publishes what
the node does (of the topics published at a rate); each real node is built here and its
subscriptions and publishers are compared with its stub's.
"""

import importlib.util
from pathlib import Path

from faults_nodes import make_node
import pytest

pytestmark = pytest.mark.node

_SPEC = importlib.util.spec_from_file_location(
    'bench_transport', Path(__file__).resolve().parents[2] / 'scripts' / 'bench_transport.py')
bench = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(bench)

RATED = {topic for pubs in bench.PUBS.values() for topic, _hz in pubs}


def _build(kind: str, ctx: object) -> object:
    if kind == 'viz':
        from needle_viz.viz_node import VizNode
        return VizNode(context=ctx)
    return make_node(kind, ctx)


def _root(name: str) -> str:
    return name if name.startswith('/') else '/' + name


@pytest.mark.parametrize('kind', ['robot_driver', 'plant', 'us_sim', 'us_ingest', 'tracker',
                                  'predictor', 'nmpc', 'viz'])
def test_a_stub_subscribes_and_publishes_what_its_node_does(kind: str,
                                                            ros_context: object) -> None:
    node = _build(kind, ros_context)
    try:
        subs = {_root(s.topic_name) for s in node.subscriptions} & RATED
        pubs = {_root(p.topic_name) for p in node.publishers} & RATED
        assert subs == set(bench.SUBS[kind]), kind
        assert pubs == {topic for topic, _hz in bench.PUBS[kind]}, kind
    finally:
        node.destroy_node()


def test_every_stub_topic_is_a_contract_topic_with_a_publisher() -> None:
    from needle_common.contract import CONTRACT_TOPICS

    assert RATED <= set(CONTRACT_TOPICS)
    for kind, topics in bench.SUBS.items():
        assert set(topics) <= RATED, kind
    assert set(bench.PUBS) == set(bench.SUBS) == {n for g in bench.LAYOUTS['grouped'] for n in g}
