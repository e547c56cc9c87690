"""
Physics validation of the Galerkin needle model (issue: needle_model, "what it must show").

(a) cantilever limits without tissue, (b) convergence in the number of modes, (c) agreement with
an independent finite-element discretisation of the same PDE, (d) rotation reverses the bending
and mirrored schedules mirror, (e) re-initialisation continuity, (f) the tissue damping on the
material rate (issue 11): no drag on a needle sliding along its channel, a quasi-static
insertion nearly independent of the speed, and the pre-inserted start independent of the step.
Plus: the fast formulation equals the straightforward integration, batch and superposition
equal single predictions.  All under the default physics (material-rate damping, 5 mm
pre-insertion) unless a test says otherwise.
"""

import math

import numpy as np
import pytest
from scipy.integrate import simpson

from needle_model.kinematic import KinematicModel
from needle_model.mechanics import MechanicsModel, ModelOptions
from needle_model.params import NeedleParams
from needle_model.reference import fe_reference, galerkin_reference

pytestmark = pytest.mark.core

VALIDATION = ([], [0.04], [0.08], [0.04, 0.08])  # the paper's validation schedules
DEPTH, SPEED = 0.135, 0.005


def _no_tissue(**kw: float) -> NeedleParams:
    return NeedleParams().replace(ks_n_m2=0.0, cs_ns_m2=0.0, **kw)


# (a) -------------------------------------------------------------------------------------
@pytest.mark.parametrize('n_modes,rel', [(4, 2e-3), (8, 3e-4)])
def test_cantilever_tip_load_without_tissue(n_modes: int, rel: float) -> None:
    p = _no_tissue(p_n=0.0)
    tip = MechanicsModel(p, ModelOptions(n_modes=n_modes)).predict(None, 0.05, SPEED)
    expected = p.q_n * p.length_m ** 3 / (3 * p.ei_nm2)
    assert tip.final_tip_m == pytest.approx(expected, rel=rel)


@pytest.mark.parametrize('axial_load', ['follower', 'fixed'])
def test_buckling_corrected_cantilever(axial_load: str) -> None:
    p = _no_tissue()
    k = math.sqrt(p.p_n / p.ei_nm2)
    kl = k * p.length_m
    if axial_load == 'fixed':  # classical: axial load of fixed direction
        expected = p.q_n / (p.p_n * k) * (math.tan(kl) - kl)
    else:  # the cutting force turns with the tip: lateral tip force Q - P w'(l)
        expected = p.q_n / (p.p_n * k) * (math.sin(kl) - kl * math.cos(kl))
    model = MechanicsModel(p, ModelOptions(n_modes=8, axial_load=axial_load))
    tip = model.predict(None, 0.05, SPEED).final_tip_m
    assert tip == pytest.approx(expected, rel=1e-3)
    plain = p.q_n * p.length_m ** 3 / (3 * p.ei_nm2)
    # the axial load matters: +41 % (fixed) or -7 % (follower) against P = 0
    assert abs(tip / plain - 1) > 0.05


# (b) -------------------------------------------------------------------------------------
def test_convergence_in_number_of_modes() -> None:
    finals = {}
    for n in (4, 8, 12, 16):
        m = MechanicsModel(options=ModelOptions(n_modes=n))
        finals[n] = np.array([m.predict(None, DEPTH, SPEED, r).final_tip_m for r in VALIDATION])
    e4 = np.abs(finals[4] - finals[16]).max()
    e8 = np.abs(finals[8] - finals[16]).max()
    e12 = np.abs(finals[12] - finals[16]).max()
    print(f'final-deflection error against 16 modes: 4 modes {e4 * 1e3:.3f}, 8 modes '
          f'{e8 * 1e3:.3f}, 12 modes {e12 * 1e3:.3f} mm')
    assert e8 < e4 and e12 < e8  # Cauchy convergence
    # measured 0.12 / 0.58 mm (12 / 8 modes); with the paper-literal damping 0.07 / 0.35 mm
    assert e12 < 0.15e-3 and e8 < 0.75e-3
    # the paper's 4 modes: truncation error of the final deflection, measured 3.3 mm (1.9 mm
    # with the paper-literal damping, whose deflections are smaller)
    assert e4 < 3.5e-3


# (c) -------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize('damping,tol4', [('material', 3.5e-3), ('needle_frame', 2.5e-3)])
@pytest.mark.parametrize('rotations', VALIDATION)
def test_agrees_with_independent_finite_elements(rotations: list, damping: str,
                                                 tol4: float) -> None:
    """
    Galerkin vs a Hermite finite-element beam (40 elements) of the same PDE, same physics.

    Tolerances: 16 modes within 0.15 mm of the FE solution over the whole trajectory (both
    converge to the PDE; the FE's own discretisation error at 40 elements and 0.5 mm steps
    is ~0.02 mm, and 16 vs 12 modes differ by < 0.12 mm); the paper's 4-mode reduction within
    3.5 mm (material rate; its truncation error on these schedules, measured up to 3.3 mm, is
    the price of 4 modes) or 2.5 mm (paper-literal damping, measured up to 1.9 mm).
    """
    d_fe, y_fe = fe_reference(None, DEPTH, SPEED, rotations, n_elements=40, step_m=5e-4,
                              damping=damping)
    for n, tol in ((16, 0.15e-3), (4, tol4)):
        pred = MechanicsModel(options=ModelOptions(n_modes=n, damping=damping)).predict(
            None, DEPTH, SPEED, rotations)
        y = np.interp(d_fe, pred.depth_m, pred.tip_m)
        assert np.abs(y - y_fe).max() < tol, (n, np.abs(y - y_fe).max())


# (d) -------------------------------------------------------------------------------------
def test_rotation_reverses_bending_direction() -> None:
    m = MechanicsModel()
    straight = m.predict(None, DEPTH, SPEED, [])
    rotated = m.predict(None, DEPTH, SPEED, [0.04])
    slope_s = np.gradient(straight.tip_m, straight.depth_m)
    slope_r = np.gradient(rotated.tip_m, rotated.depth_m)
    assert np.all(slope_s[straight.depth_m > 0.01] > 0)  # bends toward + before any rotation
    # at the flip the reversed tip force makes the small jump the paper describes (Sec. 7.1),
    # toward -y; the path then curves the other way and the slope turns negative for good
    at = lambda d: rotated.tip_m[np.argmin(np.abs(rotated.depth_m - d))]  # noqa: E731
    assert at(0.042) < at(0.0399) - 0.1e-3
    assert np.all(np.diff(slope_r[rotated.depth_m > 0.05]) < 0)
    # ... so once it turns negative (the 4-mode model: at about 91 mm) it stays negative
    turned = np.flatnonzero(slope_r < 0)
    assert turned.size and np.all(slope_r[turned[turned > np.argmax(
        rotated.depth_m > 0.05)][0]:] < 0)
    assert rotated.final_tip_m < straight.final_tip_m - 3e-3


def test_mirrored_schedules_mirror_trajectories() -> None:
    m = MechanicsModel()
    for rot in VALIDATION:
        plus = m.predict(None, DEPTH, SPEED, rot)
        minus = m.predict(m.initial_state(bevel_sign=-1), DEPTH, SPEED, rot)
        np.testing.assert_allclose(minus.tip_m, -plus.tip_m, atol=1e-15)
    # re-initialised from a mirrored measured state as well
    cp = (np.linspace(0, 0.05, 11), 1e-3 * np.linspace(0, 1, 11) ** 2)
    a = m.predict(m.initial_state(0.05, 1e-3, cp, 1), DEPTH, SPEED, [0.07])
    b = m.predict(m.initial_state(0.05, -1e-3, (cp[0], -cp[1]), -1), DEPTH, SPEED, [0.07])
    np.testing.assert_allclose(b.tip_m, -a.tip_m, atol=1e-15)


def test_slower_insertion_deflects_more() -> None:
    m = MechanicsModel()
    assert m.predict(None, DEPTH, 0.002).final_tip_m > m.predict(None, DEPTH, 0.01).final_tip_m


# (f) -------------------------------------------------------------------------------------
@pytest.mark.parametrize('damping', ['material', 'needle_frame'])
def test_needle_sliding_along_its_channel(damping: str) -> None:
    """
    A needle whose shape is its cutting path, advancing at V with Q = 0, along that path.

    The channel is the needle's own shape (so the springs are unloaded) and the needle moves
    along it: at a fixed tissue point nothing moves, w_t = V CP'.  In the Galerkin space that
    motion is the projection A phi' = int W V w' (computed here by independent quadrature).
    The material rate gives it no damping force (to round-off: below 1e-10 of the drag,
    measured 2e-13); the paper-literal Cs w_t gives the drag Cs V CP' per unit length, projected:
    int W_j Cs V CP'.  Its total, Cs V (CP(d) - CP(0)), is printed for the model's own
    no-rotation path at 135 mm, 5 mm/s.
    """
    p = NeedleParams()
    m = MechanicsModel(p, ModelOptions(damping=damping))
    ell, d, v = p.length_m, 0.09, SPEED
    rng = np.random.default_rng(11)
    phi, w0 = rng.uniform(-1e-3, 1e-3, m.options.n_modes), 1.2e-3
    x = np.linspace(ell - d, ell, 40001)  # the inserted part
    W = m.modes.w(x)
    cp_slope = m.modes.w(x, 1) @ phi + 2.0 * x / ell ** 2 * w0  # CP'(X) = w'(x), X = x - l + d
    A = simpson(W[:, :, None] * W[:, None, :], x=x, axis=0)
    drag = p.cs_ns_m2 * v * simpson(W * cp_slope[:, None], x=x, axis=0)  # int W_j Cs V CP'
    phi_rate = np.linalg.solve(A, drag / p.cs_ns_m2)  # sliding: w_t = V w'
    force = m.damping_force(d, v, phi, phi_rate, w0)
    print(f'{damping}: generalised damping force on the sliding needle, max |f_j| '
          f"{np.abs(force).max():.3e} N; projected drag max |int W_j Cs V CP'| "
          f'{np.abs(drag).max():.3e} N')
    if damping == 'material':
        assert np.abs(force).max() <= 1e-10 * np.abs(drag).max(), force
    else:
        np.testing.assert_allclose(force, drag, rtol=1e-9)
        path = m.predict(None, DEPTH, v).tip_m
        print(f"  total drag Cs V (CP(d) - CP(0)) on the model's own path to 135 mm: "
              f'{p.cs_ns_m2 * v * (path[-1] - path[0]):.2f} N (Q = {p.q_n} N)')


def test_speed_dependence_of_a_quasi_static_insertion() -> None:
    """No rotation to 135 mm at 2 and 5 mm/s: < 1 mm apart with the material rate."""
    finals = {}
    for damping in ('material', 'needle_frame'):
        m = MechanicsModel(options=ModelOptions(damping=damping))
        finals[damping] = [m.predict(None, DEPTH, v).final_tip_m for v in (0.002, 0.005)]
        print(f'{damping}: final deflection at 135 mm, 2 mm/s {finals[damping][0] * 1e3:.3f} '
              f'mm, 5 mm/s {finals[damping][1] * 1e3:.3f} mm')
    change = {k: abs(a - b) for k, (a, b) in finals.items()}
    assert change['material'] < 1e-3
    assert change['needle_frame'] > 1e-3 and change['needle_frame'] > change['material']


def test_preinserted_start() -> None:
    """
    A fresh insertion starts from the straight, resting needle after 5 mm (paper Sec. 7.2).

    Its result does not depend on the depth step (no rotation; steps 0.5, 0.25, 0.1 mm:
    within 0.01 mm, the model's accuracy goal; a start at zero depth without the ramp moves by
    millimetres) nor on the bevel ramp (the 3.5 mm bevel is in the tissue from the start).
    """
    m = MechanicsModel()
    st = m.initial_state()
    assert st.depth_m == m.options.preinsert_m == 5e-3
    assert st.w0_m == 0.0 and not np.any(st.phi) and not np.any(st.phi_prev)
    assert st.cp_depth_m[0] == 0.0 and st.cp_depth_m[-1] == st.depth_m and not np.any(st.cp_m)
    assert m.predict(None, DEPTH, SPEED).depth_m[0] == st.depth_m
    finals = [MechanicsModel(options=ModelOptions(step_m=h)).predict(
        None, DEPTH, SPEED).final_tip_m for h in (5e-4, 2.5e-4, 1e-4)]
    print('final at steps 0.5 / 0.25 / 0.1 mm: '
          + ' / '.join(f'{f * 1e3:.4f}' for f in finals) + ' mm')
    assert max(finals) - min(finals) < 0.01e-3
    for rot in ([], [0.04, 0.08]):
        a = m.predict(None, DEPTH, SPEED, rot)
        b = MechanicsModel(options=ModelOptions(bevel_ramp=False)).predict(None, DEPTH, SPEED,
                                                                           rot)
        np.testing.assert_array_equal(a.tip_m, b.tip_m)
    # the start at zero depth remains an option (the former default)
    zero = MechanicsModel(options=ModelOptions(start='zero'))
    assert zero.initial_state().depth_m == 0.0
    assert zero.predict(None, DEPTH, SPEED).depth_m[0] == 0.0


# (e) -------------------------------------------------------------------------------------
def test_reinitialisation_from_model_state_is_exact() -> None:
    m = MechanicsModel()
    full = m.predict(None, DEPTH, SPEED, [0.04, 0.08])
    for d in (0.03, 0.06, 0.1):
        k = int(np.argmin(np.abs(full.depth_m - d)))
        st = full.state_at(full.depth_m[k])
        rest = m.predict(st, DEPTH, SPEED, [r for r in (0.04, 0.08) if r > st.depth_m])
        np.testing.assert_allclose(rest.depth_m, full.depth_m[k:], atol=1e-12)
        np.testing.assert_allclose(rest.tip_m, full.tip_m[k:], atol=1e-12)


def test_reinitialisation_from_measurements_only() -> None:
    """From (d0, w0, CP) alone the dynamic state is lost: bounded, measured deviation."""
    m = MechanicsModel()
    full = m.predict(None, DEPTH, SPEED, [0.08])
    k = int(np.argmin(np.abs(full.depth_m - 0.06)))
    d0 = full.depth_m[k]
    st = m.initial_state(d0, full.tip_m[k], (full.depth_m[: k + 1], full.tip_m[: k + 1]), 1)
    assert st.tip_m == pytest.approx(full.tip_m[k], abs=1e-15)
    rest = m.predict(st, DEPTH, SPEED, [0.08])
    assert rest.tip_m[0] == pytest.approx(full.tip_m[k], abs=1e-15)
    assert np.abs(rest.tip_m - full.tip_m[k:]).max() < 0.5e-3


def test_the_observer_keeps_the_state_the_paper_rule_discards() -> None:
    """
    reinit='observer' on the model's twin: the filtered state predicts on, the paper's does not.

    The twin is the model itself (a different Ks and Q, so the nominal model is wrong), its
    tips every 2 mm with 0.03 mm noise.  The observer with the twin's own parameters recovers
    its state (it trusts the model); the paper's rule loses it at every re-initialisation.
    """
    twin = MechanicsModel(NeedleParams(ks_n_m2=2.6e5, q_n=0.9))
    flips = [0.02, 0.035, 0.05, 0.07, 0.085, 0.1]
    truth = twin.predict(None, DEPTH, SPEED, flips)
    x = np.arange(0.007, 0.09, 0.002)
    y = np.interp(x, truth.depth_m, truth.tip_m) + np.random.default_rng(3).normal(0, 3e-5,
                                                                                   x.size)
    obs = twin.with_tissue(twin.params, ModelOptions(reinit='observer'))
    # the paper's rule read literally: the measured path, extrapolated below its first sample
    # (7 mm) at that sample's value, within the pre-insertion too (session 6: the default takes
    # the straight pre-insertion's channel there, which removes most of this rule's error)
    literal = twin.with_tissue(twin.params, ModelOptions(straight_preinsertion=False))
    err = {'paper': [], 'observer': [], 'literal': []}
    for k in range(10, x.size - 1, 6):
        d0, done = float(x[k]), [r for r in flips if r <= x[k]]
        sign = (-1) ** len(done)
        true_end = float(np.interp(d0 + 0.04, truth.depth_m, truth.tip_m))
        for name, m in (('paper', twin), ('observer', obs), ('literal', literal)):
            st = m.initial_state(d0, float(y[k]), (x[:k + 1], y[:k + 1]), sign, SPEED, done)
            assert st.depth_m == d0 and st.bevel_sign == sign
            pred = m.predict(st, d0 + 0.04, SPEED, [r for r in flips if r > d0])
            err[name].append(abs(pred.tip_m[-1] - true_end))
    # measured: literal 0.26 mm, paper 0.05 mm, observer 0.018 mm
    assert np.mean(err['observer']) < 0.25 * np.mean(err['literal'])
    assert np.mean(err['paper']) < 0.3 * np.mean(err['literal'])
    assert np.mean(err['observer']) < 0.5 * np.mean(err['paper'])
    assert np.mean(err['observer']) < 0.03e-3
    # the flips are needed; the other rules ignore them; the fresh start is the same
    with pytest.raises(ValueError, match='flips_m'):
        obs.initial_state(0.05, 1e-4, None, 1, SPEED)
    assert obs.initial_state().depth_m == twin.initial_state().depth_m
    a = twin.initial_state(0.05, 1e-4, None, 1, SPEED, [0.02])
    b = twin.initial_state(0.05, 1e-4, None, 1, SPEED)
    np.testing.assert_array_equal(a.phi, b.phi)


# implementation equivalences ---------------------------------------------------------------
@pytest.mark.parametrize('options', [ModelOptions(), ModelOptions(damping='needle_frame',
                                                                 start='zero')])
def test_fast_equals_straightforward_integration(options: ModelOptions) -> None:
    m = MechanicsModel(options=options)
    for rot in ([], [0.04, 0.08]):
        d, y = galerkin_reference(None, options, DEPTH, SPEED, rot)
        pred = m.predict(None, DEPTH, SPEED, rot)
        np.testing.assert_allclose(d, pred.depth_m)
        assert np.abs(y - pred.tip_m).max() < 1e-3 * 1e-3  # 10x below the 0.01 mm goal


def test_batch_and_superposition_equal_single_predictions() -> None:
    m = MechanicsModel()
    st = m.initial_state(0.03, 0.8e-3, None, 1)
    schedules = [[], [0.05], [0.0501, 0.09], [0.04, 0.07, 0.1]]
    depths, tips = m.predict_batch(st, 0.14, 0.002, schedules)
    for sched, row in zip(schedules, tips):
        np.testing.assert_allclose(row, m.predict(st, 0.14, 0.002, sched).tip_m, atol=1e-13)
    cand = np.array([0.04, 0.05, 0.07, 0.1])
    d2, base, G = m.rotation_responses(st, 0.14, 0.002, cand)
    sched = [0.04, 0.07, 0.1]
    signs = [1, -1, 1]
    combo = base + sum(-2 * s * G[list(cand).index(r)] for r, s in zip(sched, signs))
    np.testing.assert_allclose(combo, tips[3], atol=1e-13)


def test_cached_transfer_equals_forward_propagation() -> None:
    """The absolute-grid table path of ``transfer`` = the O(N^2) forward loop, any start/end."""
    rng = np.random.default_rng(3)
    for opts in (ModelOptions(n_modes=4, step_m=5e-4), ModelOptions(n_modes=6, step_m=1e-3)):
        m = MechanicsModel(options=opts)
        a = m.absolute_nodes
        cases = [(0.0, 0.14), (0.005, 0.14), (0.0123, 0.0323), (float(a[40]), float(a[200])),
                 (0.001, float(a[-1]))]
        cases += [tuple(sorted(float(x) for x in rng.uniform(0.0, 0.2, 2))) for _ in range(20)]
        used = 0
        for d0, d1 in cases:
            if d1 - d0 < 2e-3:
                continue
            st = m.initial_state(d0, float(rng.uniform(-2e-3, 2e-3)) if d0 > 0 else 0.0,
                                 None, int(rng.choice([-1, 1])))
            depths = m.grid(st.depth_m, d1)  # a fresh insertion starts at the pre-insertion
            Phi, Gam = m.transitions(depths, SPEED)
            z0 = m.pack(st)
            free_ref, T_ref = m._transfer_loop(Phi, Gam, z0, m._out_row())
            fast = m._transfer_on_grid(depths, Phi, Gam, z0, SPEED, m._out_row())
            assert fast is not None, (d0, d1)
            used += 1
            np.testing.assert_allclose(fast[0], free_ref, rtol=0, atol=1e-12 * max(
                1e-3, np.abs(free_ref).max()))
            np.testing.assert_allclose(fast[1], T_ref, rtol=0, atol=1e-12 * np.abs(T_ref).max())
            d, free, T = m.transfer(st, d1, SPEED)  # the public call takes the same path
            np.testing.assert_array_equal(free, fast[0])
            np.testing.assert_array_equal(T, fast[1])
        assert used >= 20


def test_shape_output() -> None:
    m = MechanicsModel()
    pred = m.predict(None, DEPTH, SPEED, [0.04])
    k = int(np.argmin(np.abs(pred.depth_m - 0.1)))
    X, w = pred.shape_at(pred.depth_m[k])
    assert X[-1] == pytest.approx(pred.depth_m[k]) and w[-1] == pytest.approx(pred.tip_m[k])
    assert X[0] == pytest.approx(pred.depth_m[k] - 0.2) and w[0] == pytest.approx(0.0, abs=1e-12)
    # the inserted part of the needle lies close to its own cutting path (< 0.5 mm)
    inside = X > 0.005
    cp = np.interp(X[inside], pred.depth_m[: k + 1], pred.tip_m[: k + 1])
    assert np.abs(w[inside] - cp).max() < 0.5e-3


def test_kinematic_baseline_interface() -> None:
    km = KinematicModel(curvature_per_m=1.0)
    pred = km.predict(None, 0.1, SPEED, [])
    assert pred.final_tip_m == pytest.approx(1.0 - math.cos(math.asin(0.1)), rel=6e-3)
    assert pred.final_tip_m == pytest.approx(0.5 * 0.1 ** 2, rel=1e-12)  # small-angle arc
    flip = km.predict(None, 0.1, SPEED, [0.05])
    # S-curve: the heading returns to zero and the offset is half the plain arc's
    assert flip.heading_rad[-1] == pytest.approx(0.0, abs=1e-12)
    assert flip.final_tip_m == pytest.approx(0.5 * pred.final_tip_m, rel=2e-3)
    depths, tips = km.predict_batch(None, 0.1, SPEED, [[], [0.05]])
    np.testing.assert_allclose(tips[1], flip.tip_m, atol=1e-15)
    fitted = KinematicModel()
    assert 0.1 < fitted.curvature_per_m < 5.0
    # linear in the bevel-sign input: the transfer map reproduces predictions
    st = fitted.initial_state(0.02, 0.5e-3, None, -1)
    d, free, T = fitted.transfer(st, 0.1, SPEED)
    for sched in ([], [0.05], [0.03, 0.0712]):
        p = fitted.predict(st, 0.1, SPEED, sched)
        u = fitted.predict_batch(st, 0.1, SPEED, [sched])[1][0]
        from needle_model.mechanics import _sign_average
        np.testing.assert_allclose(free + T @ _sign_average(d, sched, -1), p.tip_m, atol=1e-15)
        np.testing.assert_allclose(u, p.tip_m, atol=1e-15)


def test_bad_inputs_raise_value_error() -> None:
    m = MechanicsModel()
    with pytest.raises(ValueError, match='speed_mps'):
        m.predict(None, DEPTH, 0.0)
    with pytest.raises(ValueError, match='depth_end_m'):
        m.predict(None, 0.3, SPEED)
    with pytest.raises(ValueError, match='rotation depth'):
        m.predict(None, DEPTH, SPEED, [float('nan')])
    with pytest.raises(ValueError, match='before the start'):
        m.predict(m.initial_state(0.05, 0.0), DEPTH, SPEED, [0.01])
    with pytest.raises(ValueError, match='cutting_path samples contain NaN'):
        m.initial_state(0.05, 0.0, ([0.0, 0.05], [0.0, float('nan')]))
    with pytest.raises(ValueError, match='bevel_sign'):
        m.initial_state(0.05, 0.0, None, 0)


def test_the_cutting_path_within_the_preinsertion_is_straight() -> None:
    # session 6: through the ultrasound chain the tracked "cutting path" within the 5 mm hand
    # pre-insertion is the body's image after its release (0.3 mm off in the FE plant), not
    # the straight channel the hand insertion cut; the model takes that channel
    m = MechanicsModel()
    full = m.predict(None, DEPTH, SPEED, [0.04])
    k = int(np.argmin(np.abs(full.depth_m - 0.03)))
    d0, w0 = full.depth_m[k], full.tip_m[k]
    xs = np.concatenate([np.linspace(0.0, 0.005, 11), full.depth_m[1: k + 1]])
    clean = np.concatenate([np.zeros(11), full.tip_m[1: k + 1]])
    imaged = clean + np.where(xs <= 0.005, 3e-4 * xs / 0.005, 0.0)
    a = m.initial_state(d0, w0, (xs, imaged), 1)
    b = m.initial_state(d0, w0, (xs, clean), 1)
    inside = a.cp_depth_m <= 0.005
    assert inside.sum() >= 5 and np.all(a.cp_m[inside] == 0.0)
    np.testing.assert_array_equal(a.cp_m, b.cp_m)
    np.testing.assert_array_equal(m.predict(a, DEPTH, SPEED, [0.04]).tip_m,
                                  m.predict(b, DEPTH, SPEED, [0.04]).tip_m)
    literal = MechanicsModel(options=ModelOptions(straight_preinsertion=False))
    c = literal.initial_state(d0, w0, (xs, imaged), 1)
    assert c.cp_m[inside].max() > 2e-4  # as measured
    with pytest.raises(ValueError, match='straight_preinsertion'):
        ModelOptions(straight_preinsertion=1)
