"""
Fault injection: the depth-limit stop stays the last resort for a true fault.

The plant's bevel loses its force at 30 mm, while the needle is still rising to pass above the
obstacle (a layer of the FE plant, ``TissueLayer(0.03, q_scale=0.0)``): the needle then goes on
along its heading towards the obstacle and no rotation can change that, so the controller must
stop the insertion before it.  Milder faults are steered around, not stopped (seed 0): a drop
to a quarter at 30 mm ends 5.4 mm from the target, a drop to half at 60 mm passes wider (the
bevel then points away from the obstacle) and ends 5.5 mm from it.
"""

import functools

import pytest

from needle_evaluation import harness
from needle_sim.plant import DEFAULT_LAYERS, PlantConfig, TissueLayer

pytestmark = pytest.mark.core


def test_a_bevel_that_loses_its_force_before_the_obstacle_still_stops_the_insertion(monkeypatch):
    layers = DEFAULT_LAYERS + (TissueLayer(0.03, 1.0, 1.0, 0.0),)
    monkeypatch.setattr(harness, 'PlantConfig', functools.partial(PlantConfig, layers=layers))
    cfg = harness.HarnessConfig(plant='fe', sensing='tip', period_s=1.0, adaptation=True)
    res = harness.run('obstacle', 'nmpc', 0, cfg)
    assert res.stopped_at_m is not None and not res.completed
    assert res.stopped_at_m < 0.07  # before it passes the obstacle
    assert res.limit_decisions > 0
    assert res.clearance_m >= 1e-3  # and the true tip kept the clearance
