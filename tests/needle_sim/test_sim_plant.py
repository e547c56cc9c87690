"""Tier A: the finite-element needle-tissue plant against analytic answers and physics."""

import copy
from dataclasses import replace
import math

import numpy as np
import pytest

from needle_sim.params import NeedleParams
from needle_sim.plant import Plant, PlantConfig, simulate_insertion, TissueLayer

pytestmark = pytest.mark.core

NOMINAL = PlantConfig.twin(deviation=0.0, inhomogeneity=0.0, layers=(TissueLayer(0.0),))


@pytest.mark.parametrize('p_n', [0.0, 0.29, 0.6])
def test_no_tissue_matches_cantilever_with_axial_load(p_n: float) -> None:
    # No foundation: tip load Q on a clamped beam with compressive end load P,
    # delta = Q (tan(kl) - kl) / (P k), k = sqrt(P / EI); P = 0: Q l^3 / (3 EI).
    nd = NeedleParams(ks_n_m2=0.0, cs_ns_m2=0.0, p_n=p_n)
    plant = Plant(PlantConfig.twin(needle=nd, deviation=0.0, inhomogeneity=0.0,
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
    inserted = Plant(NOMINAL, seed=0)
    simulate_insertion(inserted, 0.05, 0.005)  # the shared first 50 mm, once
    for name, angle in (('none', 0.0), ('half', math.pi / 2), ('flip', math.pi)):
        plant = copy.deepcopy(inserted)  # (the same state as a fresh plant inserted again)
        for k in range(1, 401):  # 40 mm more at a fixed bevel angle
            plant.step(0.02, 0.05 + k * 1e-4, angle)
        runs[name] = plant.tip()[1]
    assert runs['flip'] < runs['half'] < runs['none']


def test_deflection_depends_on_speed_through_damping() -> None:
    slow = simulate_insertion(Plant(NOMINAL, seed=0), 0.08, 0.002)[-1, 1]
    fast = simulate_insertion(Plant(NOMINAL, seed=0), 0.08, 0.01)[-1, 1]
    assert abs(slow - fast) > 1e-5


@pytest.mark.slow
def test_speed_dependence_with_the_material_rate() -> None:
    """No rotation to 135 mm at 2 and 5 mm/s: < 1 mm apart with the default material rate."""
    change = {}
    for damping in ('material', 'needle_frame'):
        cfg = replace(NOMINAL, damping=damping)
        slow, fast = (simulate_insertion(Plant(cfg, seed=0), 0.135, v, dt=0.02)[-1, 1]
                      for v in (0.002, 0.005))
        print(f'plant, {damping}: final at 135 mm, 2 mm/s {slow * 1e3:.3f} mm, 5 mm/s '
              f'{fast * 1e3:.3f} mm')
        change[damping] = abs(slow - fast)
    assert change['material'] < 1e-3 < change['needle_frame']


@pytest.mark.slow
@pytest.mark.parametrize('damping', ['material', 'needle_frame'])
def test_plant_equals_the_fe_reference_of_the_same_physics(damping: str) -> None:
    """
    Two independent discretisations of the same PDE agree: the plant and fe_reference.

    Nominal tissue, P = 0 (the plant's axial load has a fixed direction, the reference's
    follows the tip).  The plant takes the material rate semi-Lagrangian with backward Euler
    on 0.1 mm sub-steps, the reference as -V w' in the element matrices with BDF2 on 0.25 mm
    steps: within 0.05 mm over the whole trajectory (measured 0.02 mm for both options).
    """
    from needle_model.reference import fe_reference

    nd = NeedleParams(p_n=0.0)
    cfg = replace(NOMINAL, needle=nd, damping=damping)
    traj = simulate_insertion(Plant(cfg, seed=0), 0.135, 0.005, dt=0.01)
    d, y = fe_reference(nd, 0.135, 0.005, (), n_elements=60, step_m=2.5e-4, damping=damping)
    diff = np.abs(np.interp(d, traj[:, 0], traj[:, 1]) - y).max()
    print(f'plant - fe_reference ({damping}): max {diff * 1e3:.3f} mm, finals '
          f'{traj[-1, 1] * 1e3:.3f} / {y[-1] * 1e3:.3f} mm')
    assert diff < 0.05e-3


def test_preinserted_start_is_straight_and_needs_no_ramp() -> None:
    """The default start: held straight to 5 mm (paper Sec. 7.2), then the physics."""
    plant = Plant(NOMINAL, seed=0)
    for k in range(1, 11):  # to 5 mm in 0.5 mm steps
        plant.step(0.25, 5e-4 * k, 0.0)
        assert plant.tip()[1] == 0.0
        assert np.all(plant.full_shape()[:, 1] == 0.0)
    assert np.all(plant.cutting_path()[:, 1] == 0.0)
    assert plant.cutting_path()[-1, 0] == pytest.approx(0.005)
    after = simulate_insertion(plant, 0.03, 0.005, start_depth_m=0.005)
    assert after[-1, 1] > 1e-4
    # the same as inserting from zero in one go, with or without the bevel ramp
    for cfg in (NOMINAL, replace(NOMINAL, ramp_force=False)):
        again = simulate_insertion(Plant(cfg, seed=0), 0.03, 0.005)
        np.testing.assert_allclose(again[-1, 1], after[-1, 1], rtol=1e-9)
    zero = simulate_insertion(Plant(replace(NOMINAL, start='zero'), seed=0), 0.03, 0.005)
    assert abs(zero[-1, 1] - after[-1, 1]) > 1e-5  # the start at zero depth is another start


def test_both_damping_forms_agree_at_a_fixed_depth() -> None:
    """Without insertion a tissue point stays at its needle point: the two rates coincide."""
    material = Plant(NOMINAL, seed=0)
    simulate_insertion(material, 0.02, 0.005)
    frame = copy.deepcopy(material)
    frame.config = replace(frame.config, damping='needle_frame')
    for plant in (material, frame):
        for _ in range(50):  # relax at 20 mm with the bevel flipped
            plant.step(0.02, 0.02, math.pi)
    moved = material.tip()[1] - simulate_insertion(Plant(NOMINAL, seed=0), 0.02, 0.005)[-1, 1]
    assert abs(moved) > 1e-5
    np.testing.assert_allclose(frame.full_shape(), material.full_shape(), rtol=0, atol=1e-15)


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


def test_layer_lookup_of_the_tip_and_the_tissue_agree_at_the_boundaries() -> None:
    """The tip's layer scale (one lookup per sub-step) is the layer table's, at every edge."""
    layers = (TissueLayer(0.0, 0.4, 0.5, 0.6), TissueLayer(0.01, 1.0, 1.0, 1.0),
              TissueLayer(0.05, 2.0, 1.5, 1.3))
    plant = Plant(PlantConfig(layers=layers, inhomogeneity=0.0), seed=2)
    depths = [-1e-3, 0.0, 0.005, 0.01 - 1e-9, 0.01, 0.02, 0.05, 0.12]
    expected = [0.6, 0.6, 0.6, 0.6, 1.0, 1.0, 1.3, 1.3]
    for d, q in zip(depths, expected):
        assert plant._tip_q_scale(d) == q
        assert plant._layer_scales(np.array([max(d, 0.0)]))[2][0] == q
    ks = plant.tissue_at(np.array(depths[1:]))['ks_n_m2'] / plant.tissue_at(np.array([0.0]))[
        'ks_n_m2'][0]
    np.testing.assert_allclose(ks, [1.0, 1.0, 1.0, 2.5, 2.5, 5.0, 5.0])


def test_mesh_refinement_converges() -> None:
    coarse = simulate_insertion(Plant(PlantConfig(n_elements=40), seed=1), 0.08, 0.005)
    fine = simulate_insertion(Plant(PlantConfig(n_elements=120), seed=1), 0.08, 0.005)
    assert abs(coarse[-1, 1] - fine[-1, 1]) < 0.02 * abs(fine[-1, 1])


def test_bad_input_raises_naming_the_field() -> None:
    with pytest.raises(ValueError, match='n_elements'):
        PlantConfig(n_elements=10)
    with pytest.raises(ValueError, match='damping'):
        PlantConfig(damping='viscous')
    with pytest.raises(ValueError, match='start'):
        PlantConfig(start='ramp')
    with pytest.raises(ValueError, match='preinsert_m'):
        PlantConfig(preinsert_m=-1e-3)
    with pytest.raises(ValueError, match="effects must be distinct names of .*'friction'"):
        PlantConfig(effects=('torsion', 'friction'))
    with pytest.raises(ValueError, match='effects'):
        PlantConfig(effects=('torsion', 'torsion'))
    for name, value in (('stiffening_m', 0.0), ('torsion_freq_hz', math.nan),
                        ('torsion_zeta0', 0.0), ('torsion_zeta_per_m', -1.0),
                        ('n_inclusions', 2.5)):
        with pytest.raises(ValueError, match=name):
            PlantConfig(**{name: value})
    plant = Plant(seed=0)
    with pytest.raises(ValueError, match='insertion_m'):
        plant.step(0.01, math.nan, 0.0)
    with pytest.raises(ValueError, match='dt'):
        plant.step(0.0, 0.01, 0.0)
