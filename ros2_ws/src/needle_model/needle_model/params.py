"""
Needle and tissue parameters (Khadem et al. 2016, Table 1) as a validated, immutable config.

All values are SI.  Identified parameters: tissue stiffness ``ks_n_m2`` and damping
``cs_ns_m2`` of the Kelvin-Voigt foundation (force per unit needle length per metre of
deformation, resp. per m/s), the axial ``p_n`` and transverse ``q_n`` components of the cutting
force.  Known parameters: Young's modulus, needle length, density, cross-section area, second
moment of area, bevel angle, outer diameter.
"""

from dataclasses import asdict, dataclass, fields, replace
import math
from typing import Any, Mapping

import yaml


def _number(value: Any) -> Any:
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


@dataclass(frozen=True)
class NeedleParams:
    """
    Needle and tissue parameters (Table 1 defaults).

    ``ks_n_m2 = cs_ns_m2 = 0`` is allowed and means "no tissue" (the validation of the
    beam against the cantilever formula uses it); every other value must be finite and
    positive, the bevel angle in (0, 90) degrees, and the axial load below the Euler load of
    the cantilever, pi^2 E I / (4 l^2), beyond which the beam model is meaningless.
    """

    E_pa: float = 200e9
    length_m: float = 0.2
    rho_kg_m3: float = 8030.0
    area_m2: float = 4.81e-7
    inertia_m4: float = 7.75e-14
    ks_n_m2: float = 3.2e5
    cs_ns_m2: float = 9.6e4
    p_n: float = 0.290
    q_n: float = 0.798
    bevel_deg: float = 20.0
    diameter_m: float = 1.27e-3

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f'needle parameter {f.name} must be a number, got {value!r}')
            if not math.isfinite(value):
                raise ValueError(f'needle parameter {f.name} must be finite, got {value!r}')
            object.__setattr__(self, f.name, float(value))
        for name in ('E_pa', 'length_m', 'rho_kg_m3', 'area_m2', 'inertia_m4', 'q_n',
                     'diameter_m'):
            if getattr(self, name) <= 0.0:
                raise ValueError(f'needle parameter {name} must be > 0, got {getattr(self, name)}')
        for name in ('ks_n_m2', 'cs_ns_m2', 'p_n'):
            if getattr(self, name) < 0.0:
                raise ValueError(
                    f'needle parameter {name} must be >= 0, got {getattr(self, name)}')
        if not 0.0 < self.bevel_deg < 90.0:
            raise ValueError(
                f'needle parameter bevel_deg must be in (0, 90), got {self.bevel_deg}')
        if self.p_n >= self.euler_load_n:
            raise ValueError(
                f'needle parameter p_n = {self.p_n} N is at or above the Euler buckling load '
                f'{self.euler_load_n:.4g} N of the {self.length_m} m cantilever')
        if self.diameter_m >= self.length_m:
            raise ValueError('needle parameter diameter_m must be much smaller than length_m')
        # A hollow round needle of this diameter cannot have a larger section than a solid one.
        if self.area_m2 > math.pi * self.diameter_m ** 2 / 4.0 * (1.0 + 1e-6):
            raise ValueError(
                f'needle parameter area_m2 = {self.area_m2} exceeds the area of a solid '
                f'{self.diameter_m} m disc')
        if self.inertia_m4 > math.pi * self.diameter_m ** 4 / 64.0 * (1.0 + 1e-6):
            raise ValueError(
                f'needle parameter inertia_m4 = {self.inertia_m4} exceeds that of a solid '
                f'{self.diameter_m} m disc')

    @property
    def ei_nm2(self) -> float:
        """Bending stiffness E I [N m^2]."""
        return self.E_pa * self.inertia_m4

    @property
    def rho_a_kg_m(self) -> float:
        """Mass per unit length rho A [kg/m]."""
        return self.rho_kg_m3 * self.area_m2

    @property
    def euler_load_n(self) -> float:
        """Euler buckling load of the clamped-free needle, pi^2 E I / (4 l^2) [N]."""
        return math.pi ** 2 * self.ei_nm2 / (4.0 * self.length_m ** 2)

    @property
    def bevel_length_m(self) -> float:
        """Axial length of the bevel face, D / tan(alpha) [m]."""
        return self.diameter_m / math.tan(math.radians(self.bevel_deg))

    def replace(self, **changes: Any) -> 'NeedleParams':
        return replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'NeedleParams':
        if not isinstance(data, Mapping):
            raise TypeError(f'needle parameters must be a mapping, got {type(data).__name__}')
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f'unknown needle parameter(s): {", ".join(unknown)}; '
                             f'known: {", ".join(sorted(known))}')
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: str) -> 'NeedleParams':
        """Load from a YAML mapping of field names (a top-level ``needle:`` key is accepted)."""
        with open(path, encoding='utf-8') as fh:
            data = yaml.safe_load(fh) or {}
        if isinstance(data, Mapping) and set(data) == {'needle'}:
            data = data['needle']
        if isinstance(data, Mapping):
            # YAML 1.1 reads 2.5e5 (no dot) as a string: accept numeric strings
            data = {k: _number(v) for k, v in data.items()}
        try:
            return cls.from_dict(data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f'{path}: {exc}') from exc
