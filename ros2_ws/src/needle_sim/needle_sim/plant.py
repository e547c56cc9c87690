"""
Needle-tissue plant: a finite-element Euler-Bernoulli beam on a Kelvin-Voigt foundation.

The simulated "truth" the controller never sees.  It solves the same PDE as the paper's
eq. (1)/(9),

    EI w'''' + P w'' = Q_y delta_tip - [Ks(X) (w - CP(X)) + Cs(X) D/Dt (w - CP(X))]

on the inserted part, independently of the controller's 4-mode Galerkin model: cubic Hermite
beam elements (clamped base, free tip), the foundation integrated exactly over the inserted
part of each element (Gauss quadrature on the sub-interval, so it moves smoothly with depth),
backward-Euler in time (the foundation makes the problem stiff), quasi-static (the rho A w_tt
term is negligible).  The cutting path CP(X) is stored on a depth grid: the tip's lateral
position when it passed X.  The bevel force follows the actual rotation angle,
Q_y = Q cos(rotation), so partial turns matter; Ks, Cs and Q change with depth (layers and a
smooth inhomogeneity); Ks, Cs, Q and P get per-run random factors drawn from the seed.

Damping (``PlantConfig.damping``): 'material' (default) takes the Kelvin-Voigt rate D/Dt at a
fixed tissue point, semi-Lagrangian: over a sub-step that inserts by dd the tissue point at
needle coordinate s was at s + dd, so its rate is (w_new(s) - w_old(s + dd)) / dt (and
(w_new(s) - CP(X)) / dt for tissue cut during the sub-step, undeformed before).  A needle
sliding along its channel feels no damping.  'needle_frame' is the paper's printed Cs w_t,
(w_new(s) - w_old(s)) / dt at a fixed needle point.

Start (``PlantConfig.start``): 'preinserted' (default) is the paper's 5 mm hand pre-insertion:
while the insertion has not passed ``preinsert_m`` the needle is held straight (no forces, the
cutting path is zero), so a robot inserting from zero depth hands the plant the straight,
resting needle at 5 mm.  'zero' applies the forces from the entry, with Q and P ramped in over
the first bevel length (``ramp_force``) to regularise that start.

Effects the controller's model does not have (issue 12; ``PlantConfig.effects``, all on by
default, ``PlantConfig.twin()`` switches them off and leaves the model's validation oracle):

- 'stiffening': a strain-stiffening foundation, the spring force Ks x (1 + (x / x_st)^2) on the
  tissue deformation x = w - CP (soft tissue stiffens with strain, Fung's law; the cubic term
  is its lowest-order symmetric form).  ``stiffening_m`` (x_st, default 0.5 mm) is our choice:
  a 0.25 mm deformation is 25 % stiffer.  Integrated with the secant stiffness of the previous
  sub-step's deformation at each tissue point (sub-steps of 0.1 mm).
- 'torsion': the bevel at the tip follows the base rotation through the shaft's torsional
  compliance and the tissue's friction along the inserted length, a second-order lag
  theta_t'' = wn^2 (theta_b - theta_t) - 2 zeta wn theta_t' with wn = 2 pi
  ``torsion_freq_hz`` and zeta = ``torsion_zeta0`` + ``torsion_zeta_per_m`` x inserted
  length: near the entry a flip overshoots (zeta 0.6: about 10 %), deep in it lags (zeta 2 at
  140 mm: about 0.3 s, 0.6 mm of insertion).  Swensen et al. (IEEE TBME 2014, torsional
  dynamics of steerable needles) measured such tip lags growing with the inserted length; the
  figures here are ours, not fitted.  Q_y = Q cos(theta_t).
- 'inclusions': ``n_inclusions`` seeded stiffer or softer discs in the (depth, y) plane (centre
  depth 20-130 mm, y within +-4 mm, radius 3-6 mm, Ks and Cs scale 0.5-2, log-uniform), a
  Gaussian profile each: the scale at a tissue point is prod_i 1 + (s_i - 1) exp(-(r_i/R_i)^2),
  r_i its distance from centre i, the point at (X, CP(X)).  On top of the layers and the smooth
  inhomogeneity.  Drawn after the per-run factors, so the seed gives the twin's factors.

Frames: needle coordinate s from the clamp (0) to the tip (l); a needle point's depth in the
tissue is X = d - (l - s) for insertion depth d; y = w (the ``tissue`` frame's deflection).
"""

from dataclasses import dataclass, field
import math
from typing import Optional

import numpy as np
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dpbsv

from needle_model.mechanics import DAMPING, STARTS
from needle_sim.params import bevel_length_m, NeedleParams

_GAUSS_XI, _GAUSS_W = np.polynomial.legendre.leggauss(4)
_GAUSS_XI = 0.5 * (_GAUSS_XI + 1.0)  # on [0, 1]
_GAUSS_W = 0.5 * _GAUSS_W



EFFECTS = ('stiffening', 'torsion', 'inclusions')


def check_effects(effects: object, where: str) -> tuple[str, ...]:
    """``effects`` as a tuple of distinct ``EFFECTS`` names, else ValueError naming ``where``."""
    out = tuple(effects)  # type: ignore[call-overload]
    if any(e not in EFFECTS for e in out) or len(set(out)) != len(out):
        raise ValueError(f'{where} must be distinct names of {EFFECTS}, got {out!r}')
    return out

MAX_STEP_S = 10.0  # longest step one call integrates (bounds the sub-step count)
MAX_TURN_RAD = 100.0  # largest rotation change one call accepts

@dataclass(frozen=True)
class TissueLayer:
    """
    A tissue layer starting at depth ``start_m`` (m) along the insertion axis.

    The scales multiply the (perturbed) Ks, Cs and the cutting force (Q and P) while the point
    (Ks, Cs) or the tip (Q, P) is in the layer.
    """

    start_m: float
    ks_scale: float = 1.0
    cs_scale: float = 1.0
    q_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ('start_m', 'ks_scale', 'cs_scale', 'q_scale'):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f'TissueLayer.{name} must be finite and >= 0, got {value}')


# A soft gelatin entry layer over the tissue, as in the paper's phantom (beef in gelatin).
DEFAULT_LAYERS = (TissueLayer(0.0, 0.4, 0.4, 0.6), TissueLayer(0.010, 1.0, 1.0, 1.0))


@dataclass(frozen=True)
class PlantConfig:
    """
    Plant settings.

    Attributes
    ----------
    needle : nominal needle/tissue parameters (Table 1).
    n_elements : beam elements over the needle length (>= 40).
    deviation : half-width of the uniform per-run factors on Ks, Cs, Q, P (0.25 = +-25 %).
    layers : tissue layers along depth, ascending ``start_m``, the first starting at 0.
    inhomogeneity : relative amplitude of a smooth random Ks/Cs variation with depth.
    inhomogeneity_wavelength_m : its wavelength (m).
    cp_resolution_m : cutting-path depth grid spacing (m); also the largest depth sub-step.
    max_dt_s : largest internal time sub-step (s).
    max_rotation_step_rad : largest rotation change per sub-step (rad), resolves turns.
    ramp_force : ramp Q and P in over the first bevel length (regularises start='zero').
    damping : 'material' (the tissue's material rate, default) or 'needle_frame' (module doc).
    start : 'preinserted' (straight and force-free until ``preinsert_m``, default) or 'zero'.
    preinsert_m : depth of the straight hand pre-insertion (m), paper: 5 mm.
    effects : the effects beyond the model's physics that are on (module doc), a subset of
        ``EFFECTS``; () is the model's twin.
    stiffening_m : x_st of 'stiffening' (m).
    torsion_freq_hz, torsion_zeta0, torsion_zeta_per_m : the tip's torsional lag (module doc).
    n_inclusions : number of seeded inclusions of 'inclusions'.

    """

    needle: NeedleParams = field(default_factory=NeedleParams)
    n_elements: int = 60
    deviation: float = 0.25
    layers: tuple[TissueLayer, ...] = DEFAULT_LAYERS
    inhomogeneity: float = 0.1
    inhomogeneity_wavelength_m: float = 0.03
    cp_resolution_m: float = 1e-4
    max_dt_s: float = 0.02
    max_rotation_step_rad: float = 0.1
    ramp_force: bool = True
    damping: str = 'material'
    start: str = 'preinserted'
    preinsert_m: float = 5e-3
    effects: tuple[str, ...] = EFFECTS
    stiffening_m: float = 5e-4
    torsion_freq_hz: float = 2.0
    torsion_zeta0: float = 0.6
    torsion_zeta_per_m: float = 10.0
    n_inclusions: int = 3

    @classmethod
    def twin(cls, **kwargs: object) -> 'PlantConfig':
        """The plant with no effect beyond the model's physics (its validation oracle)."""
        kwargs.setdefault('effects', ())
        return cls(**kwargs)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        object.__setattr__(self, 'effects', check_effects(self.effects, 'PlantConfig.effects'))
        for name in ('stiffening_m', 'torsion_freq_hz'):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f'PlantConfig.{name} must be finite and > 0, got {value}')
        for name in ('torsion_zeta0', 'torsion_zeta_per_m'):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f'PlantConfig.{name} must be finite and >= 0, got {value}')
        if self.torsion_zeta0 <= 0.0:
            raise ValueError(f'PlantConfig.torsion_zeta0 must be > 0, got {self.torsion_zeta0}')
        if isinstance(self.n_inclusions, bool) or int(self.n_inclusions) != self.n_inclusions \
                or not 0 <= self.n_inclusions <= 20:
            raise ValueError(f'PlantConfig.n_inclusions must be an integer in [0, 20], '
                             f'got {self.n_inclusions}')
        if int(self.n_elements) != self.n_elements or self.n_elements < 40:
            raise ValueError(f'PlantConfig.n_elements must be an integer >= 40, '
                             f'got {self.n_elements}')
        if not 0.0 <= self.deviation < 1.0:
            raise ValueError(f'PlantConfig.deviation must be in [0, 1), got {self.deviation}')
        if not self.layers or self.layers[0].start_m != 0.0:
            raise ValueError('PlantConfig.layers must be non-empty and start at depth 0')
        starts = [layer.start_m for layer in self.layers]
        if starts != sorted(starts):
            raise ValueError(f'PlantConfig.layers must be in ascending start_m, got {starts}')
        if not 0.0 <= self.inhomogeneity < 1.0:
            raise ValueError(f'PlantConfig.inhomogeneity must be in [0, 1), '
                             f'got {self.inhomogeneity}')
        for name in ('inhomogeneity_wavelength_m', 'cp_resolution_m', 'max_dt_s',
                     'max_rotation_step_rad', 'preinsert_m'):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f'PlantConfig.{name} must be finite and > 0, got {value}')
        if self.damping not in DAMPING:
            raise ValueError(f'PlantConfig.damping must be one of {DAMPING}, got {self.damping!r}')
        if self.start not in STARTS:
            raise ValueError(f'PlantConfig.start must be one of {STARTS}, got {self.start!r}')
        if not self.preinsert_m < self.needle.length_m:
            raise ValueError(f'PlantConfig.preinsert_m must be below the needle length, '
                             f'got {self.preinsert_m}')


def _hermite(xi: np.ndarray, h: float) -> np.ndarray:
    """Cubic Hermite shape functions at ``xi`` in [0, 1]: shape xi.shape + (4,)."""
    xi2 = xi * xi
    xi3 = xi2 * xi
    out = np.empty(xi.shape + (4,))
    out[..., 0] = 1.0 - 3.0 * xi2 + 2.0 * xi3
    out[..., 1] = h * (xi - 2.0 * xi2 + xi3)
    out[..., 2] = 3.0 * xi2 - 2.0 * xi3
    out[..., 3] = h * (xi3 - xi2)
    return out


class Plant:
    """
    The needle-tissue plant, stepped with the robot's joint values.

    Parameters
    ----------
    config : PlantConfig
    seed : int
        Draws the per-run parameter factors and the inhomogeneity phase (deterministic).

    """

    def __init__(self, config: Optional[PlantConfig] = None, seed: int = 0) -> None:
        self.config = config if config is not None else PlantConfig()
        cfg = self.config
        nd = cfg.needle
        rng = np.random.default_rng(seed)
        dev = cfg.deviation
        factors = rng.uniform(1.0 - dev, 1.0 + dev, size=4)
        #: per-run factors actually used, keyed by NeedleParams field name
        self.factors = {'ks_n_m2': float(factors[0]), 'cs_ns_m2': float(factors[1]),
                        'q_n': float(factors[2]), 'p_n': float(factors[3])}
        self._ks = nd.ks_n_m2 * factors[0]
        self._cs = nd.cs_ns_m2 * factors[1]
        self._q = nd.q_n * factors[2]
        self._p = nd.p_n * factors[3]
        self._phase = float(rng.uniform(0.0, 2.0 * math.pi))
        # the layers' starts and scales as arrays (``_layer_scales``, ``_tip_q_scale``)
        self._layer_start = np.array([layer.start_m for layer in cfg.layers])
        self._layer_ks = np.array([layer.ks_scale for layer in cfg.layers])
        self._layer_cs = np.array([layer.cs_scale for layer in cfg.layers])
        self._layer_qs = np.array([layer.q_scale for layer in cfg.layers])
        # the inclusions, drawn after the twin's draws: (depth, y, radius, scale) rows
        k = int(cfg.n_inclusions) if 'inclusions' in cfg.effects else 0
        self.inclusions = np.column_stack([
            rng.uniform(0.02, 0.13, k), rng.uniform(-4e-3, 4e-3, k), rng.uniform(3e-3, 6e-3, k),
            np.exp(rng.uniform(math.log(0.5), math.log(2.0), k))]) if k else np.zeros((0, 4))
        self._stiffening = 'stiffening' in cfg.effects
        self._torsion = 'torsion' in cfg.effects
        self._bevel_m = bevel_length_m(nd)
        self._length = nd.length_m
        ne = int(cfg.n_elements)
        self._ne = ne
        self._h = nd.length_m / ne
        h = self._h
        self._s_nodes = np.linspace(0.0, nd.length_m, ne + 1)
        ndof = 2 * (ne + 1)
        self._ndof = ndof
        ei = nd.E_pa * nd.inertia_m4
        kb = ei / h ** 3 * np.array([[12, 6 * h, -12, 6 * h],
                                     [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                                     [-12, -6 * h, 12, -6 * h],
                                     [6 * h, 2 * h * h, -6 * h, 4 * h * h]])
        kg = 1.0 / (30.0 * h) * np.array([[36, 3 * h, -36, 3 * h],
                                          [3 * h, 4 * h * h, -3 * h, -h * h],
                                          [-36, -3 * h, 36, -3 * h],
                                          [3 * h, -h * h, -3 * h, 4 * h * h]])
        dofs = 2 * np.arange(ne)[:, None] + np.arange(4)[None, :]
        self._dofs = dofs
        # lower banded storage (solveh_banded, lower=True): ab[i - j, j] for i >= j
        li, lj = np.tril_indices(4)
        self._li, self._lj = li, lj
        self._band_flat = (li - lj)[None, :] * ndof + dofs[:, lj]  # (ne, 10)
        self._kb = self._assemble(np.broadcast_to(kb, (ne, 4, 4)), np.arange(ne))
        self._kgeo = self._assemble(np.broadcast_to(kg, (ne, 4, 4)), np.arange(ne))
        n_cp = int(math.ceil(nd.length_m / cfg.cp_resolution_m)) + 2
        self._cp_x = np.arange(n_cp) * cfg.cp_resolution_m
        self._cp_y = np.zeros(n_cp)
        self._cp_filled = 0  # grid points [0, _cp_filled) hold the cutting path
        self._u = np.zeros(ndof)
        # held straight and force-free until the pre-insertion depth is passed (start doc)
        self._guided_to = cfg.preinsert_m if cfg.start == 'preinserted' else 0.0
        self._depth = 0.0
        self._rotation = 0.0
        self._tip_angle = 0.0  # the bevel's angle at the tip (= the base's without torsion)
        self._tip_rate = 0.0
        self._time = 0.0

    # -- assembly helpers ---------------------------------------------------------------------
    def _assemble(self, elem: np.ndarray, elems: np.ndarray) -> np.ndarray:
        """Sum symmetric element matrices (k, 4, 4) of elements ``elems`` into (4, ndof) bands."""
        vals = elem[:, self._li, self._lj]
        return np.bincount(self._band_flat[elems].ravel(), weights=vals.ravel(),
                           minlength=4 * self._ndof).reshape(4, self._ndof)

    def _assemble_vec(self, elem: np.ndarray, elems: np.ndarray) -> np.ndarray:
        return np.bincount(self._dofs[elems].ravel(), weights=elem.ravel(),
                           minlength=self._ndof)

    def _layer_scales(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ks, Cs and Q scales at depths ``x`` (m): arrays shaped like ``x``."""
        starts = self._layer_start
        idx = np.maximum(np.searchsorted(starts, x, side='right') - 1, 0)  # <= len - 1
        ks = self._layer_ks[idx]
        cs = self._layer_cs[idx]
        qs = self._layer_qs[idx]
        cfg = self.config
        wobble = 1.0 + cfg.inhomogeneity * np.sin(
            2.0 * math.pi * x / cfg.inhomogeneity_wavelength_m + self._phase)
        return ks * wobble, cs * wobble, qs

    def _tip_q_scale(self, depth: float) -> float:
        """The cutting force's layer scale at the tip's depth (``_layer_scales``'s qs)."""
        i = int(np.searchsorted(self._layer_start, max(depth, 0.0), side='right')) - 1
        return float(self._layer_qs[max(i, 0)])

    def tissue_at(self, depth_m: np.ndarray) -> dict[str, np.ndarray]:
        """
        Effective tissue parameters at depths ``depth_m`` (m), shape (N,).

        Returns a dict with ``ks_n_m2``, ``cs_ns_m2`` and ``q_n`` arrays (shape (N,)).
        """
        x = np.asarray(depth_m, dtype=float)
        ks, cs, qs = self._layer_scales(x)
        return {'ks_n_m2': self._ks * ks, 'cs_ns_m2': self._cs * cs, 'q_n': self._q * qs}

    def _cp_at(self, x: np.ndarray) -> np.ndarray:
        """Cutting path at depths ``x`` (only the filled part of the grid; beyond = last)."""
        n = max(self._cp_filled, 1)
        return np.interp(x, self._cp_x[:n], self._cp_y[:n])

    def _foundation(self, depth: float, d_old: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Foundation element matrices for a sub-step from depth ``d_old`` to ``depth`` (m).

        Returns the indices of the (partly) inserted elements (k,), their stiffness and damping
        matrices (k, 4, 4), cutting-path loads (k, 4) and the damping loads of the old state
        (k, 4): int Cs N_i w_old, with w_old taken where each tissue point was (module doc).
        """
        s_in = self._length - depth
        elems = np.nonzero(self._s_nodes[1:] > s_in)[0]
        s_a = self._s_nodes[elems]
        lo = np.maximum(s_a, s_in)
        span = np.minimum(np.maximum(self._s_nodes[elems + 1] - lo, 0.0), self._h)
        sg = lo[:, None] + span[:, None] * _GAUSS_XI[None, :]  # (k, ng)
        wg = span[:, None] * _GAUSS_W[None, :]
        shp = _hermite((sg - s_a[:, None]) / self._h, self._h)  # (k, ng, 4)
        xg = np.maximum(sg - s_in, 0.0)
        ks, cs, _ = self._layer_scales(xg)
        cp = self._cp_at(xg)
        if self.inclusions.shape[0]:
            inc = self._inclusion_scale(xg, cp)
            ks, cs = ks * inc, cs * inc
        material = self.config.damping != 'needle_frame'
        w_old = None
        if material or self._stiffening:  # the old deflection where each tissue point was
            s_old = sg + (depth - d_old)
            w_old = np.where(s_old <= self._length, self.deflection_at(s_old.ravel()).reshape(
                s_old.shape), cp)
        if self._stiffening:  # secant stiffness of the last deformation (module doc)
            ks = ks * (1.0 + ((w_old - cp) / self.config.stiffening_m) ** 2)
        wk = wg * ks * self._ks
        wc = wg * cs * self._cs
        kf = np.einsum('egi,egj->eij', shp * wk[:, :, None], shp)
        cf = np.einsum('egi,egj->eij', shp * wc[:, :, None], shp)
        fcp = np.einsum('eg,egi->ei', wk * cp, shp)
        if not material:
            fcu = np.einsum('eij,ej->ei', cf, self._u[self._dofs[elems]])
        else:
            fcu = np.einsum('eg,egi->ei', wc * w_old, shp)
        return elems, kf, cf, fcp, fcu

    def _inclusion_scale(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Product of the inclusions' Ks/Cs scales at tissue points (x, y) (m), shape of x."""
        out = np.ones_like(x)
        for xc, yc, r, scale in self.inclusions:
            out *= 1.0 + (scale - 1.0) * np.exp(-((x - xc) ** 2 + (y - yc) ** 2) / r ** 2)
        return out

    def _turn_tip(self, dt: float, base: float) -> None:
        """Advance the tip's bevel angle towards the base's over ``dt`` (module doc)."""
        if not self._torsion:
            self._tip_angle, self._tip_rate = base, 0.0
            return
        cfg = self.config
        wn = 2.0 * math.pi * cfg.torsion_freq_hz
        zeta = cfg.torsion_zeta0 + cfg.torsion_zeta_per_m * max(self._depth, 0.0)
        n = max(1, int(math.ceil(dt * wn * max(zeta, 1.0) / 0.1)))
        h = dt / n
        for _ in range(n):  # semi-implicit Euler, h wn zeta <= 0.1
            self._tip_rate += h * (wn * wn * (base - self._tip_angle)
                                   - 2.0 * zeta * wn * self._tip_rate)
            self._tip_angle += h * self._tip_rate

    def _record_cp(self, d_old: float, d_new: float, y_old: float, y_new: float) -> None:
        """Store the tip's lateral position for cutting-path grid points newly passed."""
        res = self.config.cp_resolution_m
        last = min(int(math.floor(d_new / res + 1e-9)) + 1, len(self._cp_x))
        if last <= self._cp_filled:
            return
        xs = self._cp_x[self._cp_filled:last]
        if d_new > d_old:
            frac = np.minimum(np.maximum((xs - d_old) / (d_new - d_old), 0.0), 1.0)
            self._cp_y[self._cp_filled:last] = y_old + frac * (y_new - y_old)
        else:
            self._cp_y[self._cp_filled:last] = y_new
        self._cp_filled = last

    # -- public API ---------------------------------------------------------------------------
    def step(self, dt: float, insertion_m: float, rotation_rad: float) -> None:
        """
        Advance the plant by ``dt`` seconds to the joint values at the end of the step.

        The joints are interpolated linearly from the previous values; the step is divided so
        each sub-step moves the tip at most ``cp_resolution_m``, lasts at most ``max_dt_s``
        and turns the bevel at most ``max_rotation_step_rad``.

        Parameters
        ----------
        dt : float
            Time step (s), > 0.
        insertion_m : float
            Insertion depth d at the end of the step (m), in [0, needle length].
        rotation_rad : float
            Bevel angle at the end of the step (rad); 0 pushes the tip towards +y.

        """
        for name, value in (('dt', dt), ('insertion_m', insertion_m),
                            ('rotation_rad', rotation_rad)):
            if not math.isfinite(value):
                raise ValueError(f'Plant.step: {name} must be finite, got {value}')
        if dt <= 0.0:
            raise ValueError(f'Plant.step: dt must be > 0, got {dt}')
        if not 0.0 <= insertion_m <= self._length:
            raise ValueError(f'Plant.step: insertion_m must be in [0, {self._length}], '
                             f'got {insertion_m}')
        cfg = self.config
        if dt > MAX_STEP_S:
            raise ValueError(f'Plant.step: dt = {dt} s exceeds {MAX_STEP_S} s; step in pieces')
        turn = abs(rotation_rad - self._rotation)
        if turn > MAX_TURN_RAD:
            raise ValueError(f'Plant.step: rotation change {turn} rad in one step exceeds '
                             f'{MAX_TURN_RAD} rad')
        n = max(1, int(math.ceil(abs(insertion_m - self._depth) / cfg.cp_resolution_m)),
                int(math.ceil(dt / cfg.max_dt_s)),
                int(math.ceil(turn / cfg.max_rotation_step_rad)))
        d0, r0 = self._depth, self._rotation
        for k in range(1, n + 1):
            f = k / n
            self._substep(dt / n, d0 + f * (insertion_m - d0), r0 + f * (rotation_rad - r0))
        self._time += dt

    def _substep(self, dt: float, depth: float, rotation: float) -> None:
        self._turn_tip(dt, rotation)
        d_old = self._depth
        if d_old < self._guided_to:  # the straight hand pre-insertion
            d_hand = min(depth, self._guided_to)
            self._record_cp(d_old, d_hand, 0.0, 0.0)
            self._depth = d_hand
            self._rotation = rotation
            if depth <= self._guided_to:
                return
            self._guided_to = 0.0
            dt *= (depth - d_hand) / (depth - d_old)  # the part of the sub-step beyond it
            d_old = d_hand
        y_old = float(self._u[-2])
        # anchor the newly cut tissue at the old tip position, solve, then refine the anchors
        first_new = self._cp_filled
        self._record_cp(d_old, depth, y_old, y_old)
        elems, kf, cf, fcp, fcu = self._foundation(depth, d_old)
        tip_layer_q = self._tip_q_scale(depth)
        ramp = min(depth / self._bevel_m, 1.0) if self.config.ramp_force else 1.0
        q_y = self._q * tip_layer_q * ramp * math.cos(self._tip_angle)
        p_ax = self._p * tip_layer_q * ramp
        band = self._kb - p_ax * self._kgeo
        b = np.zeros(self._ndof)
        if len(elems):
            band = band + self._assemble(kf + cf / dt, elems)
            b += self._assemble_vec(fcp + fcu / dt, elems)
        b[-2] += q_y
        u = np.zeros(self._ndof)
        # LAPACK's banded Cholesky solve, the routine scipy.linalg.solveh_banded calls
        _c, x, info = dpbsv(band[:, 2:], b[2:], lower=1, overwrite_ab=1, overwrite_b=1)
        if info > 0:
            raise LinAlgError(f'{info}th leading minor not positive definite')
        u[2:] = x
        self._u = u
        if self._cp_filled > first_new and depth > d_old:
            xs = self._cp_x[first_new:self._cp_filled]
            frac = np.minimum(np.maximum((xs - d_old) / (depth - d_old), 0.0), 1.0)
            self._cp_y[first_new:self._cp_filled] = y_old + frac * (float(u[-2]) - y_old)
        self._depth = depth
        self._rotation = rotation

    @property
    def time_s(self) -> float:
        """Simulated time (s)."""
        return self._time

    @property
    def tip_angle_rad(self) -> float:
        """The bevel's angle at the tip (rad); the base's rotation without 'torsion'."""
        return self._tip_angle

    @property
    def depth_m(self) -> float:
        """Insertion depth d (m)."""
        return self._depth

    def tip(self) -> np.ndarray:
        """Return the true tip position in ``tissue``: array (3,) = (x depth, y, z) in m."""
        return np.array([self._depth, float(self._u[-2]), 0.0])

    def deflection_at(self, s: np.ndarray) -> np.ndarray:
        """Return the deflection w(s) (m) at needle coordinates ``s`` (m from the clamp), (N,)."""
        s = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self._length)
        e = np.minimum((s / self._h).astype(int), self._ne - 1)
        xi = (s - e * self._h) / self._h
        shp = _hermite(xi, self._h)
        return np.einsum('ni,ni->n', shp, self._u[self._dofs[e]])

    def shape(self, spacing_m: float = 1e-3) -> np.ndarray:
        """
        Return the true shape of the inserted part, from the entry point to the tip.

        Returns
        -------
        ndarray, shape (N, 2)
            Columns (x depth, y deflection) in m, ascending depth, N >= 2 once inserted
            (a single point at depth 0 before insertion).

        """
        if spacing_m <= 0.0:
            raise ValueError(f'Plant.shape: spacing_m must be > 0, got {spacing_m}')
        d = self._depth
        if d <= 0.0:
            return np.array([[0.0, float(self._u[-2])]])
        n = max(2, int(math.ceil(d / spacing_m)) + 1)
        x = np.linspace(0.0, d, n)
        return np.column_stack([x, self.deflection_at(self._length - d + x)])

    def full_shape(self, n_points: int = 201) -> np.ndarray:
        """Whole needle: (N, 2) columns (s from the clamp, w) in m."""
        s = np.linspace(0.0, self._length, n_points)
        return np.column_stack([s, self.deflection_at(s)])

    def cutting_path(self) -> np.ndarray:
        """Return the cutting path: (N, 2) columns (x depth, CP) in m, from 0 to the deepest."""
        n = self._cp_filled
        return np.column_stack([self._cp_x[:n], self._cp_y[:n]])


def simulate_insertion(plant: Plant, depth_end_m: float, speed_mps: float,
                       rotations_m: tuple[float, ...] = (), turn_time_s: float = 0.15,
                       dt: float = 0.01, start_depth_m: float = 0.0,
                       record_every_m: float = 1e-3) -> np.ndarray:
    """
    Insert at constant speed with instant-ish bevel flips (linear turns of ``turn_time_s``).

    Returns
    -------
    ndarray, shape (N, 2)
        Tip trajectory (depth, y) in m, sampled about every ``record_every_m``.

    """
    if speed_mps <= 0.0:
        raise ValueError(f'simulate_insertion: speed_mps must be > 0, got {speed_mps}')
    flips = sorted(rotations_m)
    t = 0.0
    depth = start_depth_m
    out = [plant.tip()[:2].copy()]
    next_rec = depth + record_every_m
    while depth < depth_end_m - 1e-12:
        t += dt
        depth = min(start_depth_m + speed_mps * t, depth_end_m)
        angle = 0.0
        for k, fd in enumerate(flips):
            t_flip = (fd - start_depth_m) / speed_mps
            frac = min(max((t - t_flip) / turn_time_s, 0.0), 1.0)
            angle += math.pi * frac if k % 2 == 0 else -math.pi * frac
        plant.step(dt, depth, angle)
        if depth >= next_rec - 1e-12 or depth >= depth_end_m - 1e-12:
            out.append(plant.tip()[:2].copy())
            next_rec += record_every_m
    return np.array(out)
