"""Construct each node of the graph in-process (shared by the fault tests)."""

from typing import Optional

from needle_common.guards import InputRejector

NODE_KINDS = ['predictor', 'us_ingest', 'tracker', 'nmpc', 'robot_driver', 'plant', 'us_sim']


def make_node(kind: str, ctx: object, overrides: Optional[list] = None) -> object:
    kw = {'context': ctx, 'parameter_overrides': list(overrides or [])}
    if kind == 'predictor':
        from needle_model.predictor_node import PredictorNode
        return PredictorNode(**kw)
    if kind == 'us_ingest':
        from needle_tracking.us_ingest_node import UsIngestNode
        return UsIngestNode(**kw)
    if kind == 'tracker':
        from needle_tracking.tracker_node import TrackerNode
        return TrackerNode(**kw)
    if kind == 'nmpc':
        from needle_mpc.nmpc_node import NmpcNode
        return NmpcNode(**kw)
    if kind == 'robot_driver':
        from helpers import activate_driver
        from rclpy.parameter import Parameter

        from needle_robot.robot_driver_node import RobotDriverNode
        # a lifecycle node: activated here, armed (its inputs are what the tests send)
        kw['parameter_overrides'].insert(0, Parameter('activation_requires_inputs', value=False))
        node = RobotDriverNode(**kw)
        activate_driver(node)
        return node
    if kind == 'plant':
        from needle_sim.plant_node import PlantNode
        return PlantNode(**kw)
    if kind == 'us_sim':
        from needle_sim.us_sim_node import UsSimNode
        return UsSimNode(**kw)
    raise ValueError(f'unknown node kind {kind!r}')


def rejector_of(node: object) -> InputRejector:
    """The node's InputRejector (whatever its attribute is called)."""
    found = [v for v in vars(node).values() if isinstance(v, InputRejector)]
    assert len(found) == 1
    return found[0]


def record_reasons(node: object) -> list[tuple[str, str]]:
    """Wrap the node's rejector: returns the list that collects every (topic, reason)."""
    rej = rejector_of(node)
    seen: list[tuple[str, str]] = []
    original = rej.reject

    def reject(topic: str, reason: str) -> bool:
        seen.append((topic, reason))
        return original(topic, reason)
    rej.reject = reject
    return seen


def node_with_publisher(kind: str, topic: str, cls: type, ctx: object, executor: object,
                        probe_name: str) -> tuple[object, object, object, object]:
    """
    Start node ``kind`` and a probe publishing ``cls`` on the node's subscription to ``topic``.

    The publisher matches the subscription's reliability, and is matched before returning.

    Returns
    -------
    (node, probe, subscription, publisher)

    """
    from helpers import wait_for_subscribers
    import rclpy
    from rclpy.qos import QoSProfile

    node = make_node(kind, ctx)
    probe = rclpy.create_node(probe_name, context=ctx)
    executor.add_node(node)
    executor.add_node(probe)
    sub = next(s for s in node.subscriptions if s.topic_name.endswith(topic))
    pub = probe.create_publisher(cls, topic, QoSProfile(
        depth=10, reliability=sub.qos_profile.reliability))
    assert wait_for_subscribers(executor, pub)
    return node, probe, sub, pub
