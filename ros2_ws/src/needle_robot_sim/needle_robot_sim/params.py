"""
Needle and tissue parameters (paper Table 1) shared with the controller's model.

``needle_model.params.NeedleParams`` is used when that module exists, so the plant and the
controller read the same defaults; otherwise a frozen dataclass with the same field names
stands in.  Nothing here imports ROS.
"""

from dataclasses import dataclass
import math

try:  # pragma: no cover - depends on the other package's progress
    from needle_model.params import NeedleParams  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover
    @dataclass(frozen=True)
    class NeedleParams:  # type: ignore[no-redef]
        """
        Paper Table 1 (Khadem et al. 2016) in SI units.

        Attributes
        ----------
        E_pa : Young's modulus (Pa).  length_m : needle length l (m).  rho_kg_m3 : density.
        area_m2, inertia_m4 : cross-section area A and second moment I.
        ks_n_m2, cs_ns_m2 : Kelvin-Voigt tissue stiffness Ks (N/m^2) and damping Cs (N s/m^2).
        p_n, q_n : axial and transverse cutting-force components (N).
        bevel_deg : bevel angle alpha (deg).  diameter_m : outer diameter (m).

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
            for name in ('E_pa', 'length_m', 'rho_kg_m3', 'area_m2', 'inertia_m4',
                         'diameter_m'):
                value = getattr(self, name)
                if not math.isfinite(value) or value <= 0.0:
                    raise ValueError(f'NeedleParams.{name} must be finite and > 0, got {value}')
            for name in ('ks_n_m2', 'cs_ns_m2', 'p_n', 'q_n'):
                value = getattr(self, name)
                if not math.isfinite(value) or value < 0.0:
                    raise ValueError(f'NeedleParams.{name} must be finite and >= 0, got {value}')
            if not 0.0 < self.bevel_deg < 90.0:
                raise ValueError(f'NeedleParams.bevel_deg must be in (0, 90), '
                                 f'got {self.bevel_deg}')


def bevel_length_m(params: NeedleParams) -> float:
    """Length of the bevel along the axis, D / tan(alpha) (m): 3.5 mm for Table 1."""
    return params.diameter_m / math.tan(math.radians(params.bevel_deg))


__all__ = ['NeedleParams', 'bevel_length_m']
