"""Tier A: the finite-element needle-tissue plant against analytic answers and physics."""

import math

import numpy as np
import pytest

from needle_robot_sim.params import NeedleParams
from needle_robot_sim.plant import Plant, PlantConfig, simulate_insertion, TissueLayer

pytestmark = pytest.mark.core

NOMINAL = PlantConfig(deviation=0.0, inhomogeneity=0.0, layers=(TissueLayer(0.0),))


@pytest.mark.parametrize('p_n', [0.0, 0.29, 0.6])
def test_no_tissue_matches_cantilever_with_axial_load(p_n: float) -> None:
    # No foundation: tip load Q on a clamped beam with compressive end load P,
    # delta = Q (tan(kl) - kl) / (P k), k = sqrt(P / EI); P = 0: Q l^3 / (3 EI).
    nd = NeedleParams(ks_n_m2=0.0, cs_ns_m2=0.0, p_n=p_n)
    plant = Plant(PlantConfig(needle=nd, deviation=0.0, inhomogeneity=0.0,
                              layers=(TissueLayer(0.0),), n_elements=40), seed=0)
    plant.step(0.01, 0.01, 0.0)  # past the bevel ramp: full Q and P
    ei = nd.E_pa * nd.inertia_m4
    length = nd.length_m
    if p_n == 0.0:
        expected = nd.q_n * length ** 3 / (3 * ei)
    else:
        k = math.sqrt(p_n / ei)
        expected = nd.q_n * (math.tan(k * length) - k * length) / (p_n * k)
    assert plant.tip()[1] == pytest.approx(expected, rel=1e-4)


def test_straight_insertion_bends_towards_plus_y_and_records_cutting_path() -> None:
    plant = Plant(NOMINAL, seed=0)
    traj = simulate_insertion(plant, 0.10, 0.005)
    y = traj[:, 1]
    assert y[-1] > 1e-3  # bends towards +y at rotation 0 (CONTRACT)
    assert y[-1] < 0.05  # and not absurdly
    assert np.all(np.diff(y[20:]) > 0.0)
    cp = plant.cutting_path()
    assert cp[-1, 0] == pytest.approx(0.10, abs=2e-4)
    # the cutting path is the tip's history: compare at recorded depths
    assert np.interp(traj[10:, 0], cp[:, 0], cp[:, 1]) == pytest.approx(traj[10:, 1],
                                                                         abs=2e-5)
    # the inserted shape lies near the cutting path (tissue restores towards it)
    shape = plant.shape()
    assert np.max(np.abs(shape[:, 1] - np.interp(shape[:, 0], cp[:, 0], cp[:, 1]))) < 1e-3


def test_flip_reverses_bending_and_half_turn_is_between() -> None:
    runs = {}
    for name, angle in (('none', 0.0), ('half', math.pi / 2), ('flip', math.pi)):
        plant = Plant(NOMINAL, seed=0)
        simulate_insertion(plant, 0.05, 0.005)
        for k in range(1, 401):  # 40 mm more at a fixed bevel angle
            plant.step(0.02, 0.05 + k * 1e-4, angle)
        runs[name] = plant.tip()[1]
    assert runs['flip'] < runs['half'] < runs['none']


def test_deflection_depends_on_speed_through_damping() -> None:
    slow = simulate_insertion(Plant(NOMINAL, seed=0), 0.08, 0.002)[-1, 1]
    fast = simulate_insertion(Plant(NOMINAL, seed=0), 0.08, 0.01)[-1, 1]
    assert abs(slow - fast) > 1e-5


def test_seeded_deviations_are_deterministic_and_bounded() -> None:
    a, b, c = Plant(seed=3), Plant(seed=3), Plant(seed=4)
    assert a.factors == b.factors
    assert a.factors != c.factors
    for seed in range(20):
        for value in Plant(seed=seed).factors.values():
            assert 0.75 <= value <= 1.25
    ta = simulate_insertion(a, 0.03, 0.005)
    tb = simulate_insertion(b, 0.03, 0.005)
    np.testing.assert_array_equal(ta, tb)


def test_mesh_refinement_converges() -> None:
    coarse = simulate_insertion(Plant(PlantConfig(n_elements=40), seed=1), 0.08, 0.005)
    fine = simulate_insertion(Plant(PlantConfig(n_elements=120), seed=1), 0.08, 0.005)
    assert abs(coarse[-1, 1] - fine[-1, 1]) < 0.02 * abs(fine[-1, 1])


def test_bad_input_raises_naming_the_field() -> None:
    with pytest.raises(ValueError, match='n_elements'):
        PlantConfig(n_elements=10)
    plant = Plant(seed=0)
    with pytest.raises(ValueError, match='insertion_m'):
        plant.step(0.01, math.nan, 0.0)
    with pytest.raises(ValueError, match='dt'):
        plant.step(0.0, 0.01, 0.0)
