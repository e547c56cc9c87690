"""
Reference solvers of the needle steering PDE, for validation and benchmarks (not for control).

``galerkin_reference``: the same Galerkin model as :mod:`needle_model.mechanics`, integrated the
straightforward way: at every step the tissue integrals of eq. 18d are assembled by quadrature
over the inserted part with the cutting path looked up in the stored history, and the step is
solved with ``numpy.linalg.solve``.  Same discrete model, so it must agree with the fast
implementation to rounding; it measures what the augmented-state formulation buys.

``fe_reference``: an independent spatial discretisation of the same PDE, a finite-element
Euler-Bernoulli beam (Hermite cubic elements) with the same Kelvin-Voigt foundation anchored on
the cutting path, the same follower cutting force and bevel ramp, BDF2 in time, and the same
physics choices as options: the damping on the tissue's material rate Cs (w_t - V w') (default;
the convected part is the element matrix -V Cs int N_i N_j') or in the needle frame, and the
start from the 5 mm straight pre-insertion (default) or from zero depth.  It converges to the
PDE's solution as elements and steps are refined, and so measures the truncation error of the
n-mode Galerkin model.
"""

import math
from typing import Optional, Sequence

import numpy as np
from scipy.integrate import simpson

from .mechanics import _sign_average, MechanicsModel, ModelOptions
from .params import NeedleParams


def galerkin_reference(params: Optional[NeedleParams], options: Optional[ModelOptions],
                       depth_end_m: float, speed_mps: float,
                       rotations_m: Sequence[float] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Straightforward integration of the Galerkin model from a fresh insertion: (depths, tip)."""
    model = MechanicsModel(params, options)
    p, n, ell = model.params, model.options.n_modes, model.params.length_m
    start = model.initial_state()  # at rest, w0 = 0: at the entry or after the pre-insertion
    depths = model.grid(start.depth_m, depth_end_m)
    sign = _sign_average(depths, sorted(rotations_m), 1)
    phi = np.zeros(n)
    phi_prev = np.zeros(n)
    tips = np.zeros(depths.size)
    ones = np.ones(n)
    # the cutting path before the start (zero over a pre-insertion), then the tip's own path
    hist_X, hist_cp = start.cp_depth_m[:-1], start.cp_m[:-1]
    material = model.options.damping == 'material'
    for k in range(depths.size - 1):
        d = depths[k + 1]
        h = d - depths[k]
        dt = h / speed_mps
        rho = float(model.ramp(np.array([d]))[0])
        # inserted part by fine quadrature: A = int W W, on x in [l - d, l]
        xq = np.linspace(ell - d, ell, 64 + int(d / ell * 2000))
        Wq = model.modes.w(xq)
        A = simpson(Wq[:, :, None] * Wq[:, None, :], x=xq, axis=0)
        # cutting-path force: trapezoid over the history nodes, tip node implicit
        X = np.concatenate([hist_X, depths[: k + 2]])
        cp_known = np.concatenate([hist_cp, tips[: k + 1]])
        wts = np.zeros(X.size)
        wts[:-1] += 0.5 * np.diff(X)
        wts[1:] += 0.5 * np.diff(X)
        Wn = model.modes.w(ell - (d - X))  # (k+2, n)
        known = p.ks_n_m2 * (wts[:-1] * cp_known) @ Wn[:-1]
        tip_col = p.ks_n_m2 * wts[-1] * Wn[-1]  # times tip_{k+1} = 1' phi
        C = p.cs_ns_m2 * A
        lhs = (1.5 / dt * C + model.K + rho * p.p_n * model.R1 + p.ks_n_m2 * A
               - np.outer(tip_col, ones))
        if material:  # - V Cs int W_j W_i' (w0 = 0 here, so no lambda' term)
            lhs -= speed_mps * p.cs_ns_m2 * simpson(
                Wq[:, :, None] * model.modes.w(xq, 1)[:, None, :], x=xq, axis=0)
        rhs = p.q_n * rho * sign[k] * ones + known + C @ (2.0 * phi - 0.5 * phi_prev) / dt
        new = np.linalg.solve(lhs, rhs)
        phi_prev, phi = phi, new
        tips[k + 1] = phi.sum()
    return depths, tips


def _hermite(xi: np.ndarray, le: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hermite cubic shape functions on [0, 1] and their x-derivatives (element length le)."""
    N = np.stack([1 - 3 * xi ** 2 + 2 * xi ** 3, le * (xi - 2 * xi ** 2 + xi ** 3),
                  3 * xi ** 2 - 2 * xi ** 3, le * (-xi ** 2 + xi ** 3)], axis=-1)
    dN = np.stack([-6 * xi + 6 * xi ** 2, le * (1 - 4 * xi + 3 * xi ** 2),
                   6 * xi - 6 * xi ** 2, le * (-2 * xi + 3 * xi ** 2)], axis=-1) / le
    d2N = np.stack([-6 + 12 * xi, le * (-4 + 6 * xi), 6 - 12 * xi, le * (-2 + 6 * xi)],
                   axis=-1) / le ** 2
    return N, dN, d2N


def fe_reference(params: Optional[NeedleParams] = None, depth_end_m: float = 0.135,
                 speed_mps: float = 0.005, rotations_m: Sequence[float] = (),
                 n_elements: int = 80, step_m: float = 2.5e-4, bevel_ramp: bool = True,
                 follower: bool = True, damping: str = 'material', start: str = 'preinserted',
                 preinsert_m: float = 5e-3) -> tuple[np.ndarray, np.ndarray]:
    """
    Finite-element solution of the same PDE from a fresh insertion.

    ``damping``, ``start``, ``preinsert_m`` and ``bevel_ramp`` mean what they mean in
    :class:`needle_model.mechanics.ModelOptions` (and are validated by it).

    Returns
    -------
    depths : (N+1,) [m] from the start depth (0 or preinsert_m); tip : (N+1,) tip deflection [m].
    """
    ModelOptions(damping=damping, start=start, preinsert_m=preinsert_m, bevel_ramp=bevel_ramp)
    p = params if params is not None else NeedleParams()
    ell = p.length_m
    ne = n_elements
    le = ell / ne
    ndof = 2 * (ne + 1)
    gx, gw = np.polynomial.legendre.leggauss(4)
    gxi, gwi = 0.5 * (gx + 1), 0.5 * gw
    N, dN, d2N = _hermite(gxi, le)  # (4 gauss, 4)
    # global stiffness (bending) and geometric (axial) matrices, clamp dofs 0,1 removed later
    K = np.zeros((ndof, ndof))
    G = np.zeros((ndof, ndof))
    for e in range(ne):
        idx = slice(2 * e, 2 * e + 4)
        K[idx, idx] += p.ei_nm2 * le * np.einsum('g,gi,gj->ij', gwi, d2N, d2N)
        G[idx, idx] += -le * np.einsum('g,gi,gj->ij', gwi, dN, dN)  # -int w' v'
    if follower:
        G[2 * ne, 2 * ne + 1] += 1.0  # + w'(l) v(l): the axial force turns with the tip
    free = np.arange(2, ndof)
    tip_dof = 2 * ne
    lb = p.bevel_length_m
    nsteps = max(1, int(math.ceil(depth_end_m / step_m)))
    d_start = preinsert_m if start == 'preinserted' else 0.0
    if not d_start < depth_end_m:
        raise ValueError(f'depth_end_m must be beyond the start depth {d_start} m')
    # graded start as in the Galerkin model: resolve the start (the bevel entry) finely
    fine = np.linspace(d_start, min(d_start + 6 * lb, depth_end_m), 200)
    rest = np.linspace(fine[-1], depth_end_m, max(2, nsteps - int(6 * lb / step_m)))[1:]
    depths = np.concatenate([fine, rest]) if depth_end_m > fine[-1] else fine
    sign = _sign_average(depths, sorted(rotations_m), 1)
    u = np.zeros(ndof)
    u_prev = np.zeros(ndof)
    tips = np.zeros(depths.size)
    for k in range(depths.size - 1):
        d = depths[k + 1]
        h = d - depths[k]
        dt = h / speed_mps
        rho = min(1.0, d / lb) if bevel_ramp else 1.0
        # tissue integrals over the inserted part x >= l - d, all elements at once
        x_in = ell - d
        xa = np.arange(ne) * le
        a = np.maximum(xa, x_in)
        span = np.clip(xa + le - a, 0.0, None)  # (ne,) inserted length of each element
        xg = a[:, None] + span[:, None] * gxi[None]  # (ne, 4)
        wg = span[:, None] * gwi[None]
        Ng, dNg, _ = _hermite((xg - xa[:, None]) / le, le)  # (ne, 4, 4)
        X = xg - x_in
        newest = X > depths[k]
        t_new = np.clip((X - depths[k]) / h, 0.0, 1.0)
        cp_known = np.where(newest, (1 - t_new) * tips[k],
                            np.interp(X, depths[: k + 1], tips[: k + 1]))
        ke = np.einsum('eg,egi,egj->eij', wg, Ng, Ng)
        # material rate: - V int N_i N_j' (the cutting path is fixed in the tissue)
        ce = (-speed_mps * np.einsum('eg,egi,egj->eij', wg, Ng, dNg) if damping == 'material'
              else np.zeros_like(ke))
        fe = np.einsum('eg,egi,eg->ei', wg, Ng, cp_known)
        te = np.einsum('eg,egi,eg->ei', wg, Ng, np.where(newest, t_new, 0.0))
        Kt = np.zeros((ndof, ndof))
        Kc = np.zeros((ndof, ndof))
        fcp = np.zeros(ndof)
        tipc = np.zeros(ndof)
        for j in range(4):
            np.add.at(fcp, 2 * np.arange(ne) + j, fe[:, j])
            np.add.at(tipc, 2 * np.arange(ne) + j, te[:, j])
            for i in range(4):
                np.add.at(Kt, (2 * np.arange(ne) + i, 2 * np.arange(ne) + j), ke[:, i, j])
                np.add.at(Kc, (2 * np.arange(ne) + i, 2 * np.arange(ne) + j), ce[:, i, j])
        C = p.cs_ns_m2 * Kt
        lhs = 1.5 / dt * C + p.cs_ns_m2 * Kc + K + rho * p.p_n * G + p.ks_n_m2 * Kt
        lhs[:, tip_dof] -= p.ks_n_m2 * tipc
        rhs = p.ks_n_m2 * fcp + C @ (2.0 * u - 0.5 * u_prev) / dt
        rhs[tip_dof] += p.q_n * rho * sign[k]
        new = np.zeros(ndof)
        new[free] = np.linalg.solve(lhs[np.ix_(free, free)], rhs[free])
        u_prev, u = u, new
        tips[k + 1] = u[tip_dof]
    return depths, tips
