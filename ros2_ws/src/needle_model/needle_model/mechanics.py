"""
Mechanics-based needle steering model (Khadem et al. 2016, Sec. 4), Galerkin-reduced.

Physics (eqs. 1, 5-9, 14): the needle is an Euler-Bernoulli cantilever of length l clamped at
its base (x = 0) in a frame moving with the insertion speed V; at depth d the last d metres are
in tissue.  The bevel's cutting force has a transverse component Q at the tip and an axial
component P; both act in the tip's own frame (a follower load, which is what the paper's
Galerkin term R_ij = P int W_j'' W_i expresses).  The tissue is a Kelvin-Voigt foundation whose
springs are anchored on the cutting path CP(X) (the tip's deflection when it passed depth X):

    EI w'''' + rho A w_tt + P w'' = s(d) Q delta_l - [Ks (w - CP(X)) + Cs (w_t - V w')] H_inserted

The restoring sign of the tissue term is the physical one (the paper writes the force on the
right-hand side without its sign).  ``s(d) = +/-1`` is the bevel direction, flipped by each
180-degree rotation.

Damping on the tissue's material rate (default, ``damping='material'``).  Eq. 5 puts the
Kelvin-Voigt law on the tissue deformation x_s = w - CP(X) of a tissue point X.  That point
sits at the needle coordinate x = X + l - d(t), which moves toward the base at dx/dt = -V, so
its rate is the material derivative D x_s/Dt = w_t + w' dx/dt = w_t - V w' (CP is fixed in the
tissue).  A needle sliding along its own channel, w(x, t) = CP(x - l + d(t)), has
w_t = V CP' = V w' and feels no damping force.  The paper prints ``Cs w_t`` (eqs. 6-7), the rate
at a fixed needle point; that reading (``damping='needle_frame'``) drags such a needle sideways
with Cs V CP' per unit length, so its answers depend on the insertion speed even for a
quasi-static insertion.  Galerkin reduction of the convected term with
w = sum phi_i W_i + lambda w0 (w_t = sum phi_i' W_i, w' = sum phi_i W_i' + lambda' w0):

    int_inserted W_j Cs (w_t - V w') dx = Cs [A phi' - V (B phi + b w0)]_j,
    A_ji = int W_j W_i,  B_ji = int W_j W_i',  b_j = int W_j lambda',  lambda' = 2 x / l^2,

all over the inserted part x in [l - d, l]: a non-symmetric stiffness proportional to V and a
load on w0, both linear in the state and independent of the bevel sign (superposition holds).

Start (``start='preinserted'``, default): as in the paper's experiments (Sec. 7.2), a fresh
insertion begins from a straight hand pre-insertion of ``preinsert_m`` = 5 mm (d0 = 5 mm,
w0 = 0, the cutting path zero over it, at rest as in eq. 3).  ``start='zero'`` begins at zero
depth; the cutting forces must then build up while the bevel (length D/tan(alpha)) enters the
tissue (``bevel_ramp``), without which that start is log-singular, and the answer depends on
the ramp's length (README, "The needle model").

Reduction (eqs. 10-20): ``w = eta + lambda(x) w0`` with ``lambda = (x/l)^2`` and
``eta = sum_i phi_i W_i`` over n clamped-free modes.  The measured tip deflection w0 at depth d0
enters through lambda; the measured cutting path CP over [0, d0] anchors the initial tissue
springs (eq. 6, phase 1) and the tip's own path beyond d0 anchors the rest (eq. 7, phase 2).

Observer (``reinit='observer'``).  The paper re-initialises the model at every measurement
with eta = 0: the needle's bending state is discarded and the whole deflection is put into the
lambda(x) w0 shape, which the prediction then carries unchanged.  The needle in the tissue is
quasi-static (the damping time Cs / Ks is 0.3 s, 0.6 mm of insertion), so its state is set by
the forces it felt along the path it cut; eta = 0 is not such a state, and its relaxation
toward one differs from the tissue's (truncated modes, the persistent lambda shape).  The
observer keeps the model's own state: from the fresh start it propagates the augmented state
z with the step maps and the executed flips (the bevel sign on each step), and at each
measured tip y (the cutting-path samples and the tip, binned per model step) it corrects z by
the Kalman gain of the measurement y = tip(z) + v.  Its process noise is an unmodelled tip
force along the bevel force's own input direction, sd ``observer_force_sd`` x Q per step, the
same direction at each flip with the flip's depth uncertain by ``observer_flip_sd_m`` (where
the bevel really turns lags the robot's rotation), and a random walk of w0
(``observer_w0_sd_m`` per mm); v has sd ``observer_tip_sd_m``.  The state
at d0 is the filtered z: its modes, their previous step, w0, and the filtered tip path as the
cutting path.  A small force noise trusts the model (right for a model fitted to this tissue's
insertions from the fresh start, ``needle_model.calibration``), a large one follows the
measurements.  It needs the executed flips (``initial_state(..., flips_m=...)``).

Numerics: depth steps of ``step_m``, BDF2 in time (L-stable: the undamped part of the needle
outside the tissue is quasi-static, the inertia term is orders of magnitude below the others at
these time scales), and the cutting-path memory integral evaluated by the trapezoidal rule on
the step grid.  Because W_i(l - s) is a sum of cos, sin, exp(-b s) and exp(b s), that integral is
carried by 4n recursive accumulators, so each step is a fixed linear map of an augmented state
``z = [phi, phi_prev, J, CP_last, w0]``.  The maps are assembled for all steps at once; a
prediction is then a chain of small mat-vecs, a batch a chain of mat-mats, and the response to
the bevel-sign input is exactly linear (``transfer`` gives it as a matrix).
"""

from dataclasses import dataclass, field
import math
from typing import Callable, Optional, Sequence, Union

import numpy as np
from scipy.integrate import cumulative_simpson, simpson

from .modes import kernel_basis, kernel_shift, ModeSet
from .params import NeedleParams
from .step_maps import forward_responses, StepMapCache

DAMPING = ('material', 'needle_frame')  # ModelOptions.damping
STARTS = ('preinserted', 'zero')  # ModelOptions.start
REINITS = ('paper', 'equilibrium', 'observer')  # ModelOptions.reinit

CuttingPath = Union[None, Callable[[np.ndarray], np.ndarray], tuple[Sequence[float],
                                                                     Sequence[float]]]


# The steering nodes' model (the nmpc's and the predictor's): 8 Galerkin modes, not the paper's 4.
# With 4 the prediction 3-10 mm ahead, where the up-flip beside the obstacle is decided, erred
# +0.09 to +0.15 mm on average toward the obstacle (sd 0.07 mm) on the independent plant, with 8
# -0.03 to -0.05 mm (sd 0.04 mm); scenario I ends nearer the target too (docs/evaluation.md,
# "Issue 29, session 5").  n_modes 4 (the nodes' ``model_n_modes`` / ``n_modes``) is the paper's
# literal reading; ModelOptions itself keeps the paper's 4 as its default.
STEERING_MODES = 8

@dataclass(frozen=True)
class ModelOptions:
    """
    Numerical and modelling options of the mechanics model.

    n_modes : number of clamped-free modes (paper: 4).
    step_m : insertion-depth step of the time integration [m].
    damping : 'material' (default; Kelvin-Voigt damping on the tissue's material rate
        w_t - V w', frame-indifferent) or 'needle_frame' (the paper's printed Cs w_t, the rate
        at a fixed needle point; see the module doc).
    start : where a fresh insertion (``initial_state()`` at depth 0) starts: 'preinserted'
        (default; a straight needle at rest after a pre-insertion of ``preinsert_m``, as in the
        paper's experiments) or 'zero' (at zero depth, regularised by ``bevel_ramp``).
    preinsert_m : depth of the straight pre-insertion [m] (paper: 5 mm), below the needle length.
    straight_preinsertion : with start='preinserted', the cutting path of a re-initialisation is
        the straight pre-insertion's (zero) at depths within ``preinsert_m``, whatever was
        measured there (default; False: the measured path as given).  The hand insertion cut a
        straight channel there; an image of the needle's body there shows where the body lies
        later (on its release at the end of the pre-insertion the shaft moved 0.3 mm sideways
        in the FE plant), not where the tip cut (session 6, docs/needle_model.md).
    bevel_ramp : the cutting forces are the fraction d / (bevel length) of their value while the
        bevel enters the tissue (depths below D/tan(alpha) = 3.5 mm: matters for start='zero'
        and for re-initialisations that shallow, not for the 5 mm pre-inserted start).
    axial_load : 'follower' (the paper's P w'' term; the force turns with the tip) or 'fixed'
        (a conservative axial load of fixed direction, for comparison with the classical
        buckling-corrected cantilever).
    reinit : how the needle state is initialised from image feedback (d0, w0, CP): 'paper'
        (default; eta = 0, the shape lambda(x) w0 of eq. 10 alone), 'equilibrium' (the needle
        at rest in its channel with the tip at w0: a static solve with the measured CP) or
        'observer' (the model's own state, propagated from the fresh start with the executed
        flips and corrected by every measured tip: a Kalman filter; module doc, "Observer").
    observer_force_sd : the observer's process noise: the standard deviation of an unmodelled
        tip force, white over each model step, as a fraction of Q (the bevel force's own
        direction in the state space).
    observer_w0_sd_m : the observer's random walk of the lambda-shift amplitude w0, its
        standard deviation per millimetre of insertion [m] (a slow, unmodelled offset).
    observer_tip_sd_m : the observer's measurement noise: the standard deviation of one
        measured tip [m].
    observer_flip_sd_m : how uncertain the depth at which a flip acts at the tip is [m] (the
        bevel follows the base through the shaft's torsion, with a lag): the mean bevel sign
        of the flip's step gets the variance (2 sd / h)^2.
    """

    n_modes: int = 4
    step_m: float = 5e-4
    damping: str = 'material'
    start: str = 'preinserted'
    preinsert_m: float = 5e-3
    straight_preinsertion: bool = True
    bevel_ramp: bool = True
    axial_load: str = 'follower'
    reinit: str = 'paper'
    observer_force_sd: float = 0.03
    observer_w0_sd_m: float = 1e-5
    observer_tip_sd_m: float = 6e-5
    observer_flip_sd_m: float = 3e-4

    def __post_init__(self) -> None:
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, int) \
                or not 1 <= self.n_modes <= 24:
            raise ValueError(f'n_modes must be an integer in [1, 24], got {self.n_modes!r}')
        if not (isinstance(self.step_m, (int, float)) and math.isfinite(self.step_m)
                and 1e-6 <= self.step_m <= 5e-3):
            raise ValueError(f'step_m must be in [1e-6, 5e-3] m, got {self.step_m!r}')
        if self.damping not in DAMPING:
            raise ValueError(f'damping must be one of {DAMPING}, got {self.damping!r}')
        if self.start not in STARTS:
            raise ValueError(f'start must be one of {STARTS}, got {self.start!r}')
        if isinstance(self.preinsert_m, bool) or not (
                isinstance(self.preinsert_m, (int, float)) and math.isfinite(self.preinsert_m)
                and self.preinsert_m > 0.0):
            raise ValueError(f'preinsert_m must be a finite depth > 0 m, got {self.preinsert_m!r}')
        if not isinstance(self.bevel_ramp, bool):
            raise ValueError(f'bevel_ramp must be True or False, got {self.bevel_ramp!r}')
        if not isinstance(self.straight_preinsertion, bool):
            raise ValueError(f'straight_preinsertion must be True or False, '
                             f'got {self.straight_preinsertion!r}')
        if self.axial_load not in ('follower', 'fixed'):
            raise ValueError(f"axial_load must be 'follower' or 'fixed', got {self.axial_load!r}")
        if self.reinit not in REINITS:
            raise ValueError(f'reinit must be one of {REINITS}, got {self.reinit!r}')
        for name in ('observer_force_sd', 'observer_w0_sd_m', 'observer_flip_sd_m'):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)
                                           and v >= 0.0):
                raise ValueError(f'{name} must be a finite number >= 0, got {v!r}')
        v = self.observer_tip_sd_m
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)
                                       and v > 0.0):
            raise ValueError(f'observer_tip_sd_m must be a finite number > 0 m, got {v!r}')


@dataclass(frozen=True)
class NeedleState:
    """
    Model state at an insertion depth: enough to continue a prediction exactly.

    depth_m : insertion depth d0 [m].
    w0_m : the lambda-shift amplitude (the measured tip deflection at re-initialisation) [m].
    phi, phi_prev : modal coordinates now and one step earlier, shape (n,) [m].
    cp_depth_m, cp_m : cutting-path nodes (ascending depths from 0 to d0, last = d0) and the
        tissue-frame deflection there [m].
    bevel_sign : +1 before any rotation (bending toward +y), -1 after an odd number.
    """

    depth_m: float
    w0_m: float
    phi: np.ndarray
    phi_prev: np.ndarray
    cp_depth_m: np.ndarray
    cp_m: np.ndarray
    bevel_sign: int = 1

    @property
    def tip_m(self) -> float:
        return float(self.w0_m + np.sum(self.phi))


@dataclass(frozen=True)
class Prediction:
    """
    Predicted insertion from a state.

    depth_m : (N+1,) depth grid [m]; tip_m : (N+1,) tip deflection [m]; phi : (N+1, n);
    sign : (N,) mean bevel sign on each step; states can be continued with ``state_at``.
    """

    depth_m: np.ndarray
    tip_m: np.ndarray
    phi: np.ndarray
    sign: np.ndarray
    w0_m: float
    model: 'MechanicsModel' = field(repr=False)
    start: NeedleState = field(repr=False)
    rotations_m: tuple = ()

    @property
    def final_tip_m(self) -> float:
        return float(self.tip_m[-1])

    def index_of(self, depth_m: float) -> int:
        k = int(np.argmin(np.abs(self.depth_m - depth_m)))
        if abs(self.depth_m[k] - depth_m) > 1e-9 + 1e-6 * self.model.options.step_m:
            raise ValueError(f"depth {depth_m} m is not a node of this prediction's grid")
        return k

    def state_at(self, depth_m: float) -> NeedleState:
        """Return the model state at a grid depth, to continue the prediction from there."""
        k = self.index_of(depth_m)
        st = self.start
        d = self.depth_m[: k + 1]
        cp_d = np.concatenate([st.cp_depth_m[:-1], d])
        cp = np.concatenate([st.cp_m[:-1], self.tip_m[: k + 1]])
        # bevel direction at this depth: one flip per rotation at or before it
        flips = sum(1 for r in self.rotations_m if r <= self.depth_m[k] + 1e-12)
        sign_now = st.bevel_sign * (-1) ** flips
        return NeedleState(depth_m=float(self.depth_m[k]), w0_m=self.w0_m,
                           phi=self.phi[k].copy(),
                           phi_prev=self.phi[k - 1].copy() if k > 0 else st.phi_prev.copy(),
                           cp_depth_m=cp_d, cp_m=cp, bevel_sign=sign_now)

    def shape_at(self, depth_m: float, points: int = 201) -> tuple[np.ndarray, np.ndarray]:
        """
        Needle shape at a grid depth.

        Returns
        -------
        X : (points,) tissue depth coordinate of needle points [m] (negative: outside tissue,
            between the clamp and the entry point); the last is the tip, X = depth.
        w : (points,) deflection [m].
        """
        k = self.index_of(depth_m)
        return self.model.shape(self.phi[k], self.w0_m, float(self.depth_m[k]), points)


def _sign_average(depths: np.ndarray, rotations: Sequence[float], s0: int) -> np.ndarray:
    """Mean bevel sign over each step [depths[k], depths[k+1]] for the given flip depths."""
    r = np.sort(np.asarray([x for x in rotations], dtype=float))
    d0, d1 = depths[0], depths[-1]
    # a flip at the start depth acts from the start; one at (or beyond) the end has no effect
    r = np.clip(r[(r >= d0) & (r < d1)], d0, d1)
    # cumulative integral of s over depth, piecewise linear with breakpoints at the flips
    bp = np.concatenate([[d0], r, [d1]])
    seg_sign = s0 * (-1.0) ** np.arange(bp.size - 1)
    f_bp = np.concatenate([[0.0], np.cumsum(seg_sign * np.diff(bp))])
    f = np.interp(depths, bp, f_bp)
    return np.diff(f) / np.diff(depths)


class MechanicsModel:
    """
    The Galerkin-reduced needle steering model.

    Examples
    --------
    >>> m = MechanicsModel()
    >>> p = m.predict(None, depth_end_m=0.135, speed_mps=0.005, rotations_m=[0.04, 0.08])
    >>> p.final_tip_m  # doctest: +SKIP
    """

    name = 'mechanics'

    def __init__(self, params: Optional[NeedleParams] = None,
                 options: Optional[ModelOptions] = None) -> None:
        self.params = params if params is not None else NeedleParams()
        self.options = options if options is not None else ModelOptions()
        self.modes = ModeSet(self.options.n_modes, self.params.length_m)
        if not self.options.preinsert_m < self.params.length_m:
            raise ValueError(f'preinsert_m = {self.options.preinsert_m} m must be below the '
                             f'needle length {self.params.length_m} m')
        self._abs_nodes: Optional[np.ndarray] = None
        self._precompute()
        #: the step maps of all predictions (per speed), see needle_model.step_maps
        self.step_maps = StepMapCache(self._assemble_maps, self.absolute_nodes, self._out_row())

    def with_bevel_force_scale(self, theta: float) -> 'MechanicsModel':
        """
        Return this model with the bevel force Q scaled by ``theta``.

        ``theta`` is the online adaptation's estimate (``needle_mpc.adaptation``); the nmpc and
        the predictor node apply it alike.
        """
        if not (math.isfinite(theta) and theta > 0.0):
            raise ValueError(f'bevel-force scale must be finite and > 0, got {theta}')
        if theta == 1.0:
            return self
        # Q enters neither the integral tables nor the step maps' matrices: share the tables
        # (with_tissue, bit-identical to a fresh model; 8 modes: a fresh build took 0.15 s)
        return self.with_tissue(self.params.replace(q_n=self.params.q_n * theta))

    def with_tissue(self, params: NeedleParams, options: Optional[ModelOptions] = None
                    ) -> 'MechanicsModel':
        """
        This model with other tissue and cutting-force parameters, sharing its integral tables.

        The tables of ``_precompute`` depend on the needle (E, I, rho, A, length) and the modes
        only, so a model that differs in Ks, Cs, P, Q, the bevel-independent options or the
        pre-insertion is built without them (the calibration's many models,
        ``needle_model.calibration``).  ValueError when the needle or the modes differ.
        """
        options = options if options is not None else self.options
        same = ('E_pa', 'length_m', 'rho_kg_m3', 'area_m2', 'inertia_m4', 'bevel_deg',
                'diameter_m')
        if any(getattr(params, f) != getattr(self.params, f) for f in same) or (
                options.n_modes, options.step_m, options.axial_load) != (
                self.options.n_modes, self.options.step_m, self.options.axial_load):
            raise ValueError('with_tissue: only Ks, Cs, P, Q and the start, damping, ramp and '
                             'reinit options may differ')
        if not options.preinsert_m < params.length_m:
            raise ValueError(f'preinsert_m = {options.preinsert_m} m must be below the '
                             f'needle length {params.length_m} m')
        other = object.__new__(MechanicsModel)
        other.__dict__.update(self.__dict__)
        other.params, other.options = params, options
        other.step_maps = StepMapCache(other._assemble_maps, other.absolute_nodes,
                                       other._out_row())
        return other

    # ------------------------------------------------------------------ assembly
    def _precompute(self) -> None:
        p, n, ell = self.params, self.options.n_modes, self.params.length_m
        # fine grid in s = distance behind the tip, for depth-dependent integrals
        npts = 4001 + 200 * n
        s = np.linspace(0.0, ell, npts)
        x = ell - s
        W = self.modes.w(x)
        lam = (x / ell) ** 2
        self._s_grid = s
        # A(d) = int_{l-d}^{l} W_i W_j dx, a(d) = int lambda W_i: cumulative in s
        prod = (W[:, :, None] * W[:, None, :]).reshape(npts, n * n)
        self._A_tab = np.concatenate(
            [np.zeros((1, n * n)), cumulative_simpson(prod, x=s, axis=0)]).reshape(npts, n, n)
        self._a_tab = np.concatenate(
            [np.zeros((1, n)), cumulative_simpson(lam[:, None] * W, x=s, axis=0)])
        # convected damping (module doc): B(d) = int W_j W_i', b(d) = int W_j lambda'
        prod_b = (W[:, :, None] * self.modes.w(x, 1)[:, None, :]).reshape(npts, n * n)
        self._B_tab = np.concatenate(
            [np.zeros((1, n * n)), cumulative_simpson(prod_b, x=s, axis=0)]).reshape(npts, n, n)
        self._b_tab = np.concatenate([np.zeros((1, n)), cumulative_simpson(
            (2.0 * x / ell ** 2)[:, None] * W, x=s, axis=0)])
        xs = np.linspace(0.0, ell, npts)
        Wx, W1, W2 = self.modes.w(xs), self.modes.w(xs, 1), self.modes.w(xs, 2)
        lx, l1, l2 = (xs / ell) ** 2, 2 * xs / ell ** 2, np.full_like(xs, 2 / ell ** 2)
        integ = lambda f: simpson(f, x=xs, axis=0)  # noqa: E731
        b4 = self.modes.b ** 4
        self.M = p.rho_a_kg_m * integ(Wx[:, :, None] * Wx[:, None, :])
        self.K = p.ei_nm2 * b4[None, :] * integ(Wx[:, :, None] * Wx[:, None, :])  # strong form
        self.K = 0.5 * (self.K + self.K.T)
        self.K_lam = p.ei_nm2 * integ(l2[:, None] * W2)  # weak form: the tip moment of lambda
        if self.options.axial_load == 'follower':
            self.R1 = integ(Wx[:, :, None] * W2[:, None, :])  # per newton of P: int W_j'' W_i
            self.R1_lam = integ(l2[:, None] * Wx)
        else:
            self.R1 = -integ(W1[:, :, None] * W1[:, None, :])  # -int W_i' W_j'
            self.R1_lam = -integ(l1[:, None] * W1)
        del lx
        self.coef, self.b = self.modes.tip_kernel()

    def _depth_table(self, tab: np.ndarray, d: np.ndarray) -> np.ndarray:
        """A table cumulative in the distance behind the tip, at depths d (linear interp.)."""
        d = np.atleast_1d(np.asarray(d, dtype=float))
        idx = np.clip(d / self.params.length_m * (self._s_grid.size - 1), 0,
                      self._s_grid.size - 1)
        i0 = np.minimum(idx.astype(int), self._s_grid.size - 2)
        t = (idx - i0).reshape((-1,) + (1,) * (tab.ndim - 1))
        return (1 - t) * tab[i0] + t * tab[i0 + 1]

    def A(self, d: np.ndarray) -> np.ndarray:
        """Int over the inserted part of W_i W_j, for depths d: (len(d), n, n)."""
        return self._depth_table(self._A_tab, d)

    def a_lam(self, d: np.ndarray) -> np.ndarray:
        """Int over the inserted part of lambda W_i, for depths d: (len(d), n)."""
        return self._depth_table(self._a_tab, d)

    def damping_terms(self, d: np.ndarray, speed_mps: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Generalised damping force on the modes at depths d: ``C phi' + Cv phi + cv w0``.

        The step maps are assembled from these terms.

        Returns
        -------
        C : (len(d), n, n) = Cs A [N s/m]; Cv : (len(d), n, n) = -V Cs B and cv : (len(d), n)
        = -V Cs b [N/m], the convected part of the material rate (zero for 'needle_frame').
        """
        cs = self.params.cs_ns_m2
        C = cs * self.A(d)
        if self.options.damping == 'needle_frame':
            return C, np.zeros_like(C), np.zeros(C.shape[:2])
        v = float(speed_mps)
        return (C, -v * cs * self._depth_table(self._B_tab, d),
                -v * cs * self._depth_table(self._b_tab, d))

    def damping_force(self, depth_m: float, speed_mps: float, phi: np.ndarray,
                      phi_rate: np.ndarray, w0_m: float) -> np.ndarray:
        """
        Generalised Kelvin-Voigt damping force on the modes, int_inserted W_j Cs r dx: (n,) [N].

        r is the deformation rate of ``options.damping`` (material: w_t - V w'; needle frame:
        w_t) of the needle ``sum phi_i W_i + lambda w0_m`` moving at ``phi_rate`` (n,) [m/s]
        while it is inserted at ``speed_mps``, at insertion depth ``depth_m``.
        """
        C, Cv, cv = self.damping_terms(np.array([float(depth_m)]), speed_mps)
        return (C[0] @ np.asarray(phi_rate, dtype=float) + Cv[0] @ np.asarray(phi, dtype=float)
                + cv[0] * float(w0_m))

    def ramp(self, d: np.ndarray) -> np.ndarray:
        """Fraction of the cutting forces developed at depth d (bevel entering the tissue)."""
        d = np.asarray(d, dtype=float)
        if not self.options.bevel_ramp:
            return np.ones_like(d)
        return np.clip(d / self.params.bevel_length_m, 0.0, 1.0)

    @property
    def absolute_nodes(self) -> np.ndarray:
        """
        The fixed depth grid from the entry to the needle length: ``step_m`` apart, finer first.

        While the bevel enters the tissue the forces build up over a few millimetres and the
        damping acts on a short inserted length, so the first six bevel lengths are resolved
        with steps of step_m/8 (up to two bevel lengths) and step_m/2 (up to six).  Every
        prediction uses these nodes (plus its own start and end), so the step maps of all
        predictions at one speed are computed once and shared.
        """
        if self._abs_nodes is None:
            h = self.options.step_m
            lb = self.params.bevel_length_m
            ell = self.params.length_m
            edges = [(min(2.0 * lb, ell), h / 8.0), (min(6.0 * lb, ell), h / 2.0), (ell, h)]
            nodes = [0.0]
            d = 0.0
            for edge, step in edges:
                if edge <= d + 1e-12:
                    continue
                k = max(1, int(math.ceil((edge - d) / step - 1e-9)))
                nodes.extend(d + (edge - d) * np.arange(1, k + 1) / k)
                d = edge
            self._abs_nodes = np.asarray(nodes)
            self._abs_nodes.setflags(write=False)
        return self._abs_nodes

    def grid(self, depth_start_m: float, depth_end_m: float) -> np.ndarray:
        """Depth nodes of a prediction: start, the absolute nodes strictly between, end."""
        a = self.absolute_nodes
        tol = 1e-9 * self.options.step_m
        inner = a[(a > depth_start_m + tol) & (a < depth_end_m - tol)]
        return np.concatenate([[depth_start_m], inner, [depth_end_m]])

    @property
    def dim(self) -> int:
        return 6 * self.options.n_modes + 2

    def transitions(self, depths: np.ndarray, speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
        """
        Step maps of the augmented state for a depth grid.

        Steps between consecutive absolute nodes come from one cached assembly per speed; only
        a partial first or last step (a start or end between nodes) is assembled anew.

        Returns
        -------
        Phi : (N, D, D) and Gam : (N, D): z[k+1] = Phi[k] z[k] + Gam[k] * sign[k].

        """
        return self.step_maps.transitions(depths, speed_mps)

    def _assemble_maps(self, depths: np.ndarray, speed: float) -> tuple[np.ndarray, np.ndarray]:
        """Step maps of the steps between consecutive ``depths`` (uncached; see StepMapCache)."""
        p, n = self.params, self.options.n_modes
        N = depths.size - 1
        h = np.diff(depths)  # (N,) depth steps
        dt = (h / speed)[:, None, None]
        hc = h[:, None]
        d1 = depths[1:]
        A1 = self.A(d1)  # (N, n, n)
        rho = self.ramp(d1)  # (N,)
        C, Cv, cv = self.damping_terms(d1, speed)  # Cv, cv: the convected (material) part
        Kt = self.K[None] + (rho * p.p_n)[:, None, None] * self.R1[None] + p.ks_n_m2 * A1
        e0 = kernel_basis(self.b, np.array([0.0]))[0]  # (4n,)
        ksc = p.ks_n_m2 * self.coef  # (n, 4n)
        # the grid has a handful of distinct steps: kernel maps once per distinct step
        h_u, inv = np.unique(np.round(h, 15), return_inverse=True)
        eh_u = kernel_basis(self.b, h_u)  # (U, 4n)
        Lam_u = kernel_shift(self.b, h_u)  # (U, 4n, 4n)
        eh, Lam, kscLam = eh_u[inv], Lam_u[inv], (ksc[None] @ Lam_u)[inv]
        ones = np.ones(n)
        lhs = (1.5 / dt * C + Cv + Kt
               - 0.5 * h[:, None, None] * (ksc @ e0)[None, :, None] * ones[None, None, :])
        S = np.linalg.inv(lhs)  # (N, n, n)
        D = self.dim
        iphi, iprev = slice(0, n), slice(n, 2 * n)
        iJ, icp, iw0 = slice(2 * n, 6 * n), 6 * n, 6 * n + 1
        # right-hand side as a linear map of z: rhs = B z + g * sign
        B = np.zeros((N, n, D))
        B[:, :, iphi] = 2.0 / dt * C
        B[:, :, iprev] = -0.5 / dt * C
        B[:, :, iJ] = kscLam
        B[:, :, icp] = 0.5 * hc * (eh @ ksc.T)
        w0col = (-self.K_lam[None] - (rho * p.p_n)[:, None] * self.R1_lam[None]
                 - p.ks_n_m2 * self.a_lam(d1) + 0.5 * hc * (ksc @ e0)[None] - cv)
        B[:, :, iw0] = w0col
        g = (p.q_n * rho)[:, None] * ones[None]  # (N, n)
        Phi = np.zeros((N, D, D))
        Gam = np.zeros((N, D))
        Phi[:, iphi, :] = S @ B
        Gam[:, iphi] = np.einsum('kij,kj->ki', S, g)
        Phi[:, iprev, iphi] = np.eye(n)[None]
        # CP_new = 1' phi_new + w0
        cp_row = ones @ Phi[:, iphi, :]  # (N, D)
        cp_row[:, iw0] += 1.0
        cp_g = Gam[:, iphi] @ ones
        Phi[:, icp, :] = cp_row
        Gam[:, icp] = cp_g
        # J_new = Lam J + h/2 eh CP + h/2 e0 CP_new
        Phi[:, iJ, iJ] = Lam
        Phi[:, iJ, icp] += 0.5 * hc * eh
        nz = np.flatnonzero(e0)  # e0 = [1, 0, 1, 1] per mode: skip the zero rows
        Phi[:, 2 * n + nz, :] += 0.5 * hc[:, :, None] * e0[None, nz, None] * cp_row[:, None, :]
        Gam[:, iJ] = 0.5 * hc * e0[None] * cp_g[:, None]
        Phi[:, iw0, iw0] = 1.0
        return Phi, Gam

    # ------------------------------------------------------------------ states
    def initial_state(self, depth_m: float = 0.0, tip_m: float = 0.0,
                      cutting_path: CuttingPath = None, bevel_sign: int = 1,
                      speed_mps: float = 0.002,
                      flips_m: Optional[Sequence[float]] = None) -> NeedleState:
        """
        State from image feedback: insertion depth d0, measured tip deflection w0, cutting path.

        ``depth_m = 0`` is a fresh insertion: with ``start='preinserted'`` the straight needle
        at rest after the pre-insertion (d0 = preinsert_m, w0 = 0, the cutting path zero over
        [0, d0]; tip_m and cutting_path are not used), with ``start='zero'`` the needle at the
        entry point.

        Parameters
        ----------
        depth_m : d0 [m], 0 <= d0 < l.
        tip_m : measured tip deflection w0 at d0 [m].
        cutting_path : None (a straight path from the entry to w0), a callable CP(X) [m] of
            depth X [m], or (depths, deflections) samples; it is resampled on the step grid
            and its last node is set to w0 (the tip is where it cuts).
        bevel_sign : +1 or -1, the current bevel direction.
        speed_mps : used by reinit='equilibrium' to place the previous step, and by
            'observer' for its step maps.
        flips_m : the depths of the flips executed so far [m] (those beyond d0 are ignored);
            needed by reinit='observer' (ValueError without them), unused by the others.
        """
        for name, v in (('depth_m', depth_m), ('tip_m', tip_m), ('speed_mps', speed_mps)):
            if not math.isfinite(float(v)):
                raise ValueError(f'{name} must be finite, got {v!r}')
        if not 0.0 <= depth_m < self.params.length_m:
            raise ValueError(f'depth_m must be in [0, {self.params.length_m}) m, got {depth_m}')
        if bevel_sign not in (1, -1):
            raise ValueError(f'bevel_sign must be +1 or -1, got {bevel_sign!r}')
        n = self.options.n_modes
        if depth_m <= 0.0 and self.options.start == 'zero':
            return NeedleState(0.0, 0.0, np.zeros(n), np.zeros(n), np.array([0.0]),
                               np.array([0.0]), bevel_sign)
        if depth_m <= 0.0:  # the straight pre-insertion, at rest
            d0 = float(self.options.preinsert_m)
            nodes = self._history_nodes(d0)
            return NeedleState(d0, 0.0, np.zeros(n), np.zeros(n), nodes, np.zeros(nodes.size),
                               bevel_sign)
        if self.options.reinit == 'observer' and depth_m > self.options.preinsert_m + 1e-12:
            if flips_m is None:
                raise ValueError("reinit='observer' needs the executed flips (flips_m)")
            return self._observer_state(float(depth_m), float(tip_m), cutting_path,
                                        bevel_sign, float(speed_mps), flips_m)
        nodes = self._history_nodes(depth_m)
        cp = self._eval_cp(cutting_path, nodes, depth_m, tip_m)
        if self.options.start == 'preinserted' and self.options.straight_preinsertion:
            cp[:-1][nodes[:-1] <= self.options.preinsert_m + 1e-12] = 0.0
        w0 = float(tip_m)
        if self.options.reinit in ('paper', 'observer'):
            phi = np.zeros(n)
        else:
            phi = self._equilibrium_phi(depth_m, w0, nodes, cp, bevel_sign)
        return NeedleState(float(depth_m), w0, phi, phi.copy(), nodes, cp, bevel_sign)

    def _observer_state(self, d0: float, tip: float, cutting_path: CuttingPath, s_now: int,
                        speed: float, flips_m: Sequence[float]) -> NeedleState:
        """The filtered model state at d0 (reinit='observer', module doc)."""
        o, n = self.options, self.options.n_modes
        start = self.initial_state(0.0, bevel_sign=1)
        d_start = start.depth_m
        flips = []
        for r in flips_m:
            if not math.isfinite(float(r)):
                raise ValueError(f'flip depth must be finite, got {r!r}')
            if d_start - 1e-12 <= float(r) <= d0 + 1e-12:
                flips.append(float(r))
        s_start = s_now * (-1) ** len(flips)  # the bevel at d_start, before these flips
        depths = self.grid(d_start, d0)
        Phi, Gam = self.transitions(depths, speed)
        sign = _sign_average(depths, flips, s_start)
        # the measurements: the cutting-path samples before d0, and the tip at d0
        if cutting_path is None:
            xs, ys = np.zeros(0), np.zeros(0)
        elif callable(cutting_path):
            xs = np.arange(d_start + 1e-3, d0 - 1e-9, 1e-3)
            ys = np.asarray(cutting_path(xs), dtype=float).reshape(-1)
            if ys.shape != xs.shape:
                raise ValueError('cutting_path callable must return one value per depth')
        else:
            xs, ys = (np.asarray(a, dtype=float).reshape(-1) for a in cutting_path)
            if xs.size != ys.size:
                raise ValueError('cutting_path samples must be two equal-length sequences '
                                 '(depths, deflections)')
        keep = np.isfinite(xs) & np.isfinite(ys) & (xs > d_start + 1e-12) & (xs < d0 - 1e-9)
        xs = np.concatenate([xs[keep], [d0]])
        ys = np.concatenate([ys[keep], [tip]])
        # bin them per model step: node k takes the samples in (depths[k-1], depths[k]]
        node = np.clip(np.searchsorted(depths, xs - 1e-12, side='left'), 1, depths.size - 1)
        count = np.bincount(node, minlength=depths.size)
        total = np.bincount(node, weights=ys, minlength=depths.size)
        z = self.pack(start)
        D = z.size
        P = np.zeros((D, D))
        c = self._out_row()
        iw0 = 6 * n + 1
        q2 = (o.observer_force_sd) ** 2
        w2 = (o.observer_w0_sd_m) ** 2
        r2 = (o.observer_tip_sd_m) ** 2
        path = np.empty(depths.size)
        path[0] = c @ z
        # a flip's effect at the tip is uncertain in depth (the bevel's torsional lag): the
        # mean sign of its step is uncertain by 2 sd / h
        f2 = np.zeros(depths.size - 1)
        for r in flips:
            k = int(np.clip(np.searchsorted(depths, r, side='right') - 1, 0, depths.size - 2))
            f2[k] += (2.0 * o.observer_flip_sd_m / (depths[k + 1] - depths[k])) ** 2
        for k in range(depths.size - 1):
            z = Phi[k] @ z + Gam[k] * sign[k]
            P = Phi[k] @ P @ Phi[k].T + (q2 + f2[k]) * np.outer(Gam[k], Gam[k])
            P[iw0, iw0] += w2 * (depths[k + 1] - depths[k]) / 1e-3
            if count[k + 1]:
                Pc = P @ c
                gain = Pc / (c @ Pc + r2 / count[k + 1])
                z = z + gain * (total[k + 1] / count[k + 1] - c @ z)
                P = P - np.outer(gain, Pc)
                P = 0.5 * (P + P.T)
            path[k + 1] = c @ z
        cp_d = np.concatenate([start.cp_depth_m[:-1], depths])
        cp = np.concatenate([start.cp_m[:-1], path])
        return NeedleState(d0, float(z[iw0]), z[:n].copy(), z[n:2 * n].copy(), cp_d, cp, s_now)

    def _history_nodes(self, d0: float) -> np.ndarray:
        """Cutting-path nodes of a state at d0: step_m apart back from d0, and the entry."""
        h = self.options.step_m
        k = int(math.floor(d0 / h + 1e-9))
        nodes = d0 - h * np.arange(k + 1)[::-1]
        if nodes[0] > 1e-12:
            nodes = np.concatenate([[0.0], nodes])
        return nodes

    @staticmethod
    def _eval_cp(cutting_path: CuttingPath, nodes: np.ndarray, d0: float,
                 w0: float) -> np.ndarray:
        if cutting_path is None:
            cp = w0 * nodes / d0
        elif callable(cutting_path):
            cp = np.asarray(cutting_path(nodes), dtype=float).reshape(-1)
            if cp.shape != nodes.shape:
                raise ValueError('cutting_path callable must return one value per depth')
        else:
            xs, ys = (np.asarray(a, dtype=float).reshape(-1) for a in cutting_path)
            if xs.size == 0 or xs.size != ys.size:
                raise ValueError('cutting_path samples must be two equal-length, non-empty '
                                 'sequences (depths, deflections)')
            if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
                raise ValueError('cutting_path samples contain NaN or infinite values')
            order = np.argsort(xs)
            cp = np.interp(nodes, xs[order], ys[order])
        if not np.all(np.isfinite(cp)):
            raise ValueError('cutting_path evaluates to NaN or infinite values')
        cp = cp.copy()
        cp[-1] = w0
        return cp

    def _history_J(self, nodes: np.ndarray, cp: np.ndarray, d0: float) -> np.ndarray:
        """Trapezoid-weighted memory accumulators of a cutting-path history at depth d0."""
        if nodes.size < 2:
            return np.zeros(4 * self.options.n_modes)
        w = np.zeros(nodes.size)
        dx = np.diff(nodes)
        w[:-1] += 0.5 * dx
        w[1:] += 0.5 * dx
        return (w * cp) @ kernel_basis(self.b, d0 - nodes)

    def _equilibrium_phi(self, d0: float, w0: float, nodes: np.ndarray, cp: np.ndarray,
                         s0: int) -> np.ndarray:
        """Solve the static shape in the channel with the tip held at w0 (Lagrange multiplier)."""
        p, n = self.params, self.options.n_modes
        A = self.A(np.array([d0]))[0]
        rho = float(self.ramp(np.array([d0]))[0])
        Kt = self.K + rho * p.p_n * self.R1 + p.ks_n_m2 * A
        J = self._history_J(nodes, cp, d0)
        rhs = (s0 * p.q_n * rho * np.ones(n) + p.ks_n_m2 * self.coef @ J
               - w0 * (self.K_lam + rho * p.p_n * self.R1_lam + p.ks_n_m2 * self.a_lam(
                   np.array([d0]))[0]))
        # [Kt 1; 1' 0] [phi; mu] = [rhs; 0]  (eta(l) = 0, i.e. the tip at w0)
        big = np.zeros((n + 1, n + 1))
        big[:n, :n] = Kt
        big[:n, n] = 1.0
        big[n, :n] = 1.0
        sol = np.linalg.solve(big, np.concatenate([rhs, [0.0]]))
        return sol[:n]

    def pack(self, state: NeedleState) -> np.ndarray:
        n = self.options.n_modes
        if state.phi.shape != (n,):
            raise ValueError(f'state has {state.phi.shape} modal coordinates, model uses {n}')
        z = np.zeros(self.dim)
        z[:n] = state.phi
        z[n:2 * n] = state.phi_prev
        z[2 * n:6 * n] = self._history_J(state.cp_depth_m, state.cp_m, state.depth_m)
        z[6 * n] = state.cp_m[-1]
        z[6 * n + 1] = state.w0_m
        return z

    # ------------------------------------------------------------------ prediction
    def _check(self, state: Optional[NeedleState], depth_end_m: float,
               speed_mps: float) -> NeedleState:
        if state is None:
            state = self.initial_state()
        for name, v in (('depth_end_m', depth_end_m), ('speed_mps', speed_mps)):
            if not math.isfinite(float(v)):
                raise ValueError(f'{name} must be finite, got {v!r}')
        if not speed_mps > 0:
            raise ValueError(f'speed_mps must be > 0, got {speed_mps}')
        if not state.depth_m < depth_end_m <= self.params.length_m:
            raise ValueError(f'depth_end_m must be in ({state.depth_m}, '
                             f'{self.params.length_m}] m, got {depth_end_m}')
        return state

    @staticmethod
    def _check_rotations(rotations_m: Sequence[float], d0: float) -> list[float]:
        rot = [float(r) for r in rotations_m]
        for r in rot:
            if not math.isfinite(r):
                raise ValueError(f'rotation depth must be finite, got {r!r}')
            if r < d0:
                raise ValueError(f'rotation depth {r} m is before the start depth {d0} m')
        return sorted(rot)

    def predict(self, state: Optional[NeedleState], depth_end_m: float, speed_mps: float,
                rotations_m: Sequence[float] = ()) -> Prediction:
        """
        Predict the tip trajectory from ``state`` (None: fresh insertion) to ``depth_end_m``.

        Parameters
        ----------
        rotations_m : depths [m] of 180-degree bevel rotations (any number, any order).
        """
        state = self._check(state, depth_end_m, speed_mps)
        rot = self._check_rotations(rotations_m, state.depth_m)
        depths = self.grid(state.depth_m, depth_end_m)
        sign = _sign_average(depths, rot, state.bevel_sign)
        Phi, Gam = self.transitions(depths, speed_mps)
        n = self.options.n_modes
        G = Gam * sign[:, None]
        zs = np.empty((depths.size, self.dim))
        zs[0] = self.pack(state)
        buf = np.empty(self.dim)
        matmul, add = np.matmul, np.add
        for k in range(depths.size - 1):
            matmul(Phi[k], zs[k], out=buf)
            add(buf, G[k], out=zs[k + 1])
        phi = zs[:, :n]
        return Prediction(depths, phi.sum(axis=1) + state.w0_m, phi, sign, state.w0_m, self,
                          state, tuple(rot))

    def sign_inputs(self, depths: np.ndarray, schedules: Sequence[Sequence[float]],
                    s0: int) -> np.ndarray:
        """Mean bevel sign per step for each schedule: (B, N)."""
        return np.stack([_sign_average(depths, self._check_rotations(r, depths[0]), s0)
                         for r in schedules]) if len(schedules) else np.zeros(
            (0, depths.size - 1))

    def transfer(self, state: Optional[NeedleState], depth_end_m: float,
                 speed_mps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Exact linear input-output map of a prediction from ``state``.

        ``tip = free + T @ sign`` for any bevel-sign input ``sign`` (N,) of mean signs per step.

        Returns
        -------
        depths : (N+1,) [m]; free : (N+1,) tip with zero cutting force [m];
        T : (N+1, N) tip response to a unit mean sign on each step [m].
        """
        state = self._check(state, depth_end_m, speed_mps)
        depths = self.grid(state.depth_m, depth_end_m)
        Phi, Gam = self.transitions(depths, speed_mps)
        out_row = self._out_row()
        z0 = self.pack(state)
        fast = self._transfer_on_grid(depths, Phi, Gam, z0, float(speed_mps), out_row)
        if fast is not None:
            return depths, fast[0], fast[1]
        return (depths, *self._transfer_loop(Phi, Gam, z0, out_row))

    def _out_row(self) -> np.ndarray:
        """The tip deflection as a row on the augmented state (sum of the modes + w0)."""
        n = self.options.n_modes
        out_row = np.zeros(self.dim)
        out_row[:n] = 1.0
        out_row[6 * n + 1] = 1.0
        return out_row

    #: free response and impulse responses by forward propagation: O(N^2 D^2)
    _transfer_loop = staticmethod(forward_responses)

    def _transfer_on_grid(self, depths: np.ndarray, Phi: np.ndarray, Gam: np.ndarray,
                          z0: np.ndarray, speed_mps: float, out_row: np.ndarray
                          ) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """
        ``transfer`` from the cached impulse responses of the absolute grid, or None.

        The impulse responses do not depend on the state: between absolute nodes they are a
        block of the absolute grid's table T_abs (computed once per speed).  Only the first
        column (the possibly partial first step), the free response (forward passes of two
        vectors) and, when the end lies between nodes, the last row (one backward pass of a
        row vector) are computed here: O(N D^2) instead of O(N^2 D^2).
        """
        N = depths.size - 1
        if N < 3:
            return None
        a = self.absolute_nodes
        i1 = int(np.searchsorted(a, depths[1]))
        last = N if abs(a[min(i1 + N - 1, a.size - 1)] - depths[-1]) <= 1e-12 else N - 1
        if i1 + last - 1 >= a.size or abs(a[i1] - depths[1]) > 1e-12 \
                or abs(a[i1 + last - 2] - depths[last - 1]) > 1e-12:
            return None
        Tabs = self.step_maps.impulse_table(speed_mps)
        T = np.zeros((N + 1, N))
        # node i <-> absolute node i1 - 1 + i, step j <-> absolute step i1 - 1 + j (i, j >= 1)
        o = i1 - 1
        T[1:last + 1, 1:last] = Tabs[o + 1:o + last + 1, o + 1:o + last]
        # forward: the free response and the first step's impulse response
        Vs = np.empty((N + 1, z0.size, 2))  # states of the two responses at each node
        Vs[0, :, 0], Vs[0, :, 1] = z0, 0.0
        Vs[1, :, 0], Vs[1, :, 1] = Phi[0] @ z0, Gam[0]
        for k in range(1, N):
            np.matmul(Phi[k], Vs[k], out=Vs[k + 1])
        out = np.einsum('d,kdc->kc', out_row, Vs)
        free = out[:, 0].copy()
        T[1:, 0] = out[1:, 1]
        if last == N - 1:  # the end between nodes: row N by a backward pass
            R = np.empty((N - 2, z0.size))  # R[j - 1]: node N's row on the state at node j + 1
            R[N - 3] = out_row @ Phi[N - 1]
            for j in range(N - 2, 1, -1):
                np.matmul(R[j - 1], Phi[j], out=R[j - 2])
            T[N, 1:N - 1] = np.einsum('jd,jd->j', R, Gam[1:N - 1])
            T[N, N - 1] = out_row @ Gam[N - 1]
        return free, T

    def predict_batch(self, state: Optional[NeedleState], depth_end_m: float, speed_mps: float,
                      schedules: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
        """
        Many rotation schedules from the same state in one vectorised call.

        Returns
        -------
        depths : (N+1,) [m]; tips : (B, N+1) [m].
        """
        state = self._check(state, depth_end_m, speed_mps)
        depths, free, T = self.transfer(state, depth_end_m, speed_mps)
        U = self.sign_inputs(depths, schedules, state.bevel_sign)
        return depths, free[None, :] + U @ T.T

    def rotation_responses(self, state: Optional[NeedleState], depth_end_m: float,
                           speed_mps: float, candidate_depths_m: Sequence[float]
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Superposition basis for rotation planning.

        With no rotation the tip is ``base``; a schedule of flips at r_1 < ... < r_m (each a
        candidate depth) gives ``base + sum_j (-2 s_{j-1}) G[idx(r_j)]`` where s_{j-1} is the
        bevel sign before flip j (s_0 = state.bevel_sign, alternating).

        Returns
        -------
        depths : (N+1,); base : (N+1,); G : (R, N+1), the tip response to switching the
            cutting force on (+1) from each candidate depth to the end.
        """
        state = self._check(state, depth_end_m, speed_mps)
        depths, free, T = self.transfer(state, depth_end_m, speed_mps)
        s0 = state.bevel_sign
        base = free + T @ np.full(depths.size - 1, float(s0))
        cand = np.asarray(candidate_depths_m, dtype=float)
        U = np.stack([_sign_average(depths, [r], 1) for r in cand]) if cand.size else \
            np.zeros((0, depths.size - 1))
        # a step from +1 to -1 at r is ones - 2 H_r; H_r = (ones - u_r)/2
        H = 0.5 * (1.0 - U)
        return depths, base, H @ T.T

    # ------------------------------------------------------------------ shape
    def shape(self, phi: np.ndarray, w0: float, depth_m: float,
              points: int = 201) -> tuple[np.ndarray, np.ndarray]:
        ell = self.params.length_m
        x = np.linspace(0.0, ell, points)
        w = self.modes.w(x) @ phi + w0 * (x / ell) ** 2
        return x - (ell - depth_m), w
