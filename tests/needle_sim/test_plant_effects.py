"""
Tier A: the plant's effects beyond the model's physics (issue 12).

Each changes the trajectory in its documented direction and switches off to the twin plant.
"""

import math

import numpy as np
import pytest

from needle_sim.plant import EFFECTS, Plant, PlantConfig, simulate_insertion, TissueLayer

pytestmark = pytest.mark.core

BASE = dict(deviation=0.0, inhomogeneity=0.0, layers=(TissueLayer(0.0),))


def _final(effects: tuple[str, ...], rotations: tuple[float, ...] = (), seed: int = 0,
           depth: float = 0.08, **kw: object) -> float:
    plant = Plant(PlantConfig(effects=effects, **BASE, **kw), seed=seed)
    return float(simulate_insertion(plant, depth, 0.005, rotations, dt=0.02)[-1, 1])


def test_every_effect_is_on_by_default_and_twin_switches_all_off() -> None:
    assert PlantConfig().effects == EFFECTS == ('stiffening', 'torsion', 'inclusions')
    assert PlantConfig.twin().effects == ()
    # the seed draws the twin's factors and phase first: the same with the effects on
    for seed in range(5):
        assert Plant(PlantConfig(), seed).factors == Plant(PlantConfig.twin(), seed).factors
        assert Plant(PlantConfig(), seed).inclusions.shape == (3, 4)
        assert Plant(PlantConfig.twin(), seed).inclusions.shape == (0, 4)


def test_effects_off_is_the_twin_exactly() -> None:
    # an effect's parameters do not matter while it is off
    a = Plant(PlantConfig.twin(**BASE), seed=2)
    b = Plant(PlantConfig.twin(**BASE, stiffening_m=1e-5, torsion_freq_hz=0.1,
                               n_inclusions=7), seed=2)
    ta = simulate_insertion(a, 0.06, 0.005, (0.03,), dt=0.02)
    tb = simulate_insertion(b, 0.06, 0.005, (0.03,), dt=0.02)
    np.testing.assert_array_equal(ta, tb)
    assert b.tip_angle_rad == pytest.approx(math.pi)  # the base's angle, no lag


def test_strain_stiffening_resists_deflection_more_the_smaller_its_scale() -> None:
    twin = _final(())
    soft_onset = _final(('stiffening',), stiffening_m=2e-3)
    strong = _final(('stiffening',), stiffening_m=2e-4)
    assert twin > soft_onset > strong > 0.0
    # a large x_st is the linear foundation again
    assert _final(('stiffening',), stiffening_m=1.0) == pytest.approx(twin, rel=1e-6)


def test_torsion_lags_the_flip_deep_and_overshoots_near_the_entry() -> None:
    # shallow (zeta 0.6): the tip turns past the base's pi, then settles
    plant = Plant(PlantConfig(effects=('torsion',), **BASE), seed=0)
    plant.step(0.5, 0.006, 0.0)
    angles = []
    for _ in range(100):
        plant.step(0.01, plant.depth_m, math.pi)
        angles.append(plant.tip_angle_rad)
    assert max(angles) > math.pi * 1.05
    assert angles[-1] == pytest.approx(math.pi, abs=0.02)
    # deep (zeta 0.6 + 10 x 0.1 = 1.6): overdamped; 0.1 s after the base turned it is short
    deep = Plant(PlantConfig(effects=('torsion',), **BASE), seed=0)
    deep.step(5.0, 0.1, 0.0)
    deep.step(0.1, 0.1, math.pi)
    assert deep.tip_angle_rad < 0.6 * math.pi
    for _ in range(200):
        deep.step(0.01, 0.1, math.pi)
        assert deep.tip_angle_rad <= math.pi + 1e-9  # no overshoot
    # so a flip acts later: the needle keeps bending the first way a little longer
    assert _final(('torsion',), (0.04,)) > _final((), (0.04,))


def test_inclusions_stiffer_bend_less_softer_bend_more() -> None:
    def run(scale: float) -> float:
        plant = Plant(PlantConfig(effects=('inclusions',), **BASE), seed=0)
        plant.inclusions = np.array([[0.05, 0.002, 0.006, scale]])  # on the needle's path
        return float(simulate_insertion(plant, 0.08, 0.005, dt=0.02)[-1, 1])

    twin = _final(())
    assert run(2.0) < twin < run(0.5)
    assert run(1.0) == pytest.approx(twin, rel=1e-12)
    # seeded inclusions lie in the documented ranges
    for seed in range(20):
        inc = Plant(PlantConfig(), seed).inclusions
        assert np.all((0.02 <= inc[:, 0]) & (inc[:, 0] <= 0.13))
        assert np.all(np.abs(inc[:, 1]) <= 4e-3)
        assert np.all((3e-3 <= inc[:, 2]) & (inc[:, 2] <= 6e-3))
        assert np.all((0.5 <= inc[:, 3]) & (inc[:, 3] <= 2.0))
