"""
Fault injection: the depth-limit stop stays the last resort for a true fault.

The plant's bevel force drops to a quarter at 30 mm, while the needle is still rising to pass
above the obstacle (a layer of the FE plant, ``TissueLayer(0.03, q_scale=0.25)``): no plan can
then bring it over the obstacle with the clearance, so the controller must stop the insertion
before it.  (A drop at 60 mm, after the first flip, only makes the needle pass wider: its
bevel then points away from the obstacle.)
"""

import functools

import pytest

from needle_evaluation import harness
from needle_robot_sim.plant import DEFAULT_LAYERS, PlantConfig, TissueLayer

pytestmark = pytest.mark.core


def test_a_bevel_force_that_drops_before_the_obstacle_still_stops_the_insertion(monkeypatch):
    layers = DEFAULT_LAYERS + (TissueLayer(0.03, 1.0, 1.0, 0.25),)
    monkeypatch.setattr(harness, 'PlantConfig', functools.partial(PlantConfig, layers=layers))
    cfg = harness.HarnessConfig(plant='fe', sensing='tip', period_s=1.0, adaptation=True)
    res = harness.run('obstacle', 'nmpc', 0, cfg)
    assert res.stopped_at_m is not None and not res.completed
    assert res.stopped_at_m < 0.07 - 0.002  # before the obstacle's near edge
    assert res.limit_decisions > 0
    assert res.clearance_m >= 1e-3  # and the true tip kept the clearance
