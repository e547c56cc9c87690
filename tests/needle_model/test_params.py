"""Parameter config: Table 1 defaults, validation naming the parameter, YAML loading."""

import math

import pytest

from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams

pytestmark = pytest.mark.core


def test_table1_defaults() -> None:
    p = NeedleParams()
    assert (p.ks_n_m2, p.cs_ns_m2, p.p_n, p.q_n) == (3.2e5, 9.6e4, 0.290, 0.798)
    assert (p.E_pa, p.length_m, p.rho_kg_m3, p.area_m2, p.inertia_m4, p.bevel_deg) == (
        200e9, 0.2, 8030.0, 4.81e-7, 7.75e-14, 20.0)
    assert p.ei_nm2 == pytest.approx(0.0155)
    # P = Q tan(alpha) holds for the identified values to 0.2 %
    assert p.p_n == pytest.approx(p.q_n * math.tan(math.radians(p.bevel_deg)), rel=2e-3)
    assert p.bevel_length_m == pytest.approx(1.27e-3 / math.tan(math.radians(20.0)))


@pytest.mark.parametrize('field,value,message', [
    ('ks_n_m2', float('nan'), 'ks_n_m2 must be finite'),
    ('q_n', float('inf'), 'q_n must be finite'),
    ('E_pa', -1.0, 'E_pa must be > 0'),
    ('length_m', 0.0, 'length_m must be > 0'),
    ('cs_ns_m2', -5.0, 'cs_ns_m2 must be >= 0'),
    ('bevel_deg', 95.0, 'bevel_deg must be in'),
    ('p_n', 5.0, 'Euler buckling load'),
    ('area_m2', 1e-5, 'area_m2'),
    ('inertia_m4', 1e-12, 'inertia_m4'),
])
def test_rejects_bad_values_naming_them(field: str, value: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        NeedleParams(**{field: value})


def test_rejects_non_numbers() -> None:
    with pytest.raises(TypeError, match='q_n'):
        NeedleParams(q_n='heavy')
    with pytest.raises(TypeError, match='ks_n_m2'):
        NeedleParams(ks_n_m2=True)


def test_immutable_and_replace() -> None:
    p = NeedleParams()
    with pytest.raises(AttributeError):
        p.q_n = 1.0  # type: ignore[misc]
    q = p.replace(q_n=1.0)
    assert q.q_n == 1.0 and p.q_n == 0.798
    with pytest.raises(ValueError, match='p_n'):
        p.replace(p_n=float('nan'))


def test_yaml_loader(tmp_path) -> None:
    f = tmp_path / 'tissue.yaml'
    f.write_text('needle:\n  ks_n_m2: 2.0e5\n  q_n: 0.5\n')
    p = NeedleParams.from_yaml(str(f))
    assert p.ks_n_m2 == 2.0e5 and p.q_n == 0.5 and p.cs_ns_m2 == 9.6e4
    bad = tmp_path / 'bad.yaml'
    bad.write_text('ks_n_m2: .nan\n')
    with pytest.raises(ValueError, match='bad.yaml.*ks_n_m2 must be finite'):
        NeedleParams.from_yaml(str(bad))
    unknown = tmp_path / 'unknown.yaml'
    unknown.write_text('stiffness: 3\n')
    with pytest.raises(ValueError, match='unknown needle parameter.*stiffness'):
        NeedleParams.from_yaml(str(unknown))


@pytest.mark.parametrize('kw,message', [
    ({'n_modes': 0}, 'n_modes'), ({'n_modes': 2.5}, 'n_modes'), ({'step_m': float('nan')},
                                                                 'step_m'),
    ({'axial_load': 'sideways'}, 'axial_load'), ({'reinit': 'guess'}, 'reinit'),
    ({'damping': 'viscous'}, 'damping'), ({'start': 'ramp'}, 'start'),
    ({'preinsert_m': 0.0}, 'preinsert_m'), ({'preinsert_m': float('inf')}, 'preinsert_m'),
    ({'bevel_ramp': 1}, 'bevel_ramp'), ({'observer_force_sd': -0.1}, 'observer_force_sd'),
    ({'observer_w0_sd_m': float('nan')}, 'observer_w0_sd_m'),
    ({'observer_tip_sd_m': 0.0}, 'observer_tip_sd_m'),
])
def test_model_options_validated(kw: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ModelOptions(**kw)


def test_preinsertion_must_fit_the_needle() -> None:
    with pytest.raises(ValueError, match='preinsert_m'):
        MechanicsModel(NeedleParams(), ModelOptions(preinsert_m=0.25))
