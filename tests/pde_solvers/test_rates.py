"""Rates of ∂V/∂t = TV − V (pde_solvers.rates) against spectra known in closed form.

The matrices of the toy tests come from a 1-D P1 finite-element discretisation written out by
hand below (uniform mesh, consistent mass, constant coefficients): independent of the package's
assembler, and with a discrete spectrum known exactly for pure diffusion.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from hjb_toolkit import Box, FixedPolicyProblem, problems
from hjb_toolkit.theory import coercivity
from pde_solvers import rates as R
from pde_solvers.fem import assemble_fem


def p1_matrices(cells: int, length: float = 1.0, diffusion: float = 1.0, discount_rate: float = 1.0,
                drift: float = 0.0):
    """K = γM + ½D·S − μG and M for P1 on [0, length] with Neumann walls (row = test function)."""
    h = length / cells
    n = cells + 1
    e = np.ones(n - 1)
    S = sp.diags([-e, np.r_[1.0, 2.0 * np.ones(n - 2), 1.0], -e], [-1, 0, 1]) / h
    M = sp.diags([e, np.r_[2.0, 4.0 * np.ones(n - 2), 2.0], e], [-1, 0, 1]) * (h / 6.0)
    G = sp.diags([-0.5 * e, np.r_[-0.5, np.zeros(n - 2), 0.5], 0.5 * e], [-1, 0, 1])  # G_ij = ∫φ_j'φ_i
    K = discount_rate * M + 0.5 * diffusion * S - drift * G
    return sp.csr_matrix(K), sp.csr_matrix(M), h


def exact_p1_eigenvalues(k, cells, length, diffusion, discount_rate):
    """Eigenvalues of (K, M)/γ for P1 pure diffusion: 1 + ½D·(6/h²)(1 − cos θ)/(2 + cos θ)/γ, θ = kπh/L."""
    h = length / cells
    th = np.asarray(k) * np.pi * h / length
    return 1.0 + 0.5 * diffusion * (6.0 / h**2) * (1.0 - np.cos(th)) / (2.0 + np.cos(th)) / discount_rate


def diffusion_problem(length=2.0, d=0.3, gamma=0.5):
    return FixedPolicyProblem(Box([0.0], [length]), drift=lambda s: 0.0 * s,
                              diffusion=lambda s: jnp.full((1, 1), d) + 0.0 * s[0],
                              reward_rate=lambda s: 1.0 + jnp.cos(np.pi * s[0] / length) + s[0] ** 2,
                              discount_rate=gamma, name="diffusion1d")


# --- pure diffusion: both abscissae known exactly ---------------------------------------------

@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_pure_diffusion_spectra_match_the_exact_discrete_and_continuous_ones(method):
    cells, length, d, g = 80, 2.0, 0.3, 0.5
    K, M, _ = p1_matrices(cells, length, d, g)
    k = np.arange(5)
    exact = exact_p1_eigenvalues(k, cells, length, d, g)
    sym = R.symmetric_spectrum(K, M, g, n_eigs=5, method=method)
    eig = R.spectrum(K, M, g, n_eigs=5, method=method)
    # K is symmetric here, so both spectra are the discrete Neumann spectrum; 1e-9 = solver round-off.
    np.testing.assert_allclose(sym, exact, rtol=1e-9)
    np.testing.assert_allclose(eig.real, exact, rtol=1e-9)
    np.testing.assert_allclose(eig.imag, 0.0, atol=1e-8)
    # The continuous spectrum 1 + D k²π²/(2γL²); P1 overestimates by (kπh/L)²/12 relative.
    cont = 1.0 + d * (k * np.pi / length) ** 2 / (2.0 * g)
    np.testing.assert_allclose(eig.real, cont, rtol=1.1 * ((4 * np.pi / cells) ** 2 / 12.0))
    assert eig[0].real == pytest.approx(1.0, abs=1e-12)  # the constant mode: rate exactly 1


def test_pure_diffusion_rates_through_the_fem_assembler():
    p = diffusion_problem(length=2.0, d=0.3, gamma=0.5)
    r = R.convergence_rates(p, 64, t_final=30.0, steps=600, n_random=3)
    assert r.numerical_abscissa == pytest.approx(1.0, abs=1e-9)
    assert r.spectral_abscissa == pytest.approx(1.0, abs=1e-9)
    # The next eigenvalues: P1 with quadrature exact for constant coefficients = the closed form.
    np.testing.assert_allclose(r.eigenvalues.real[:4], exact_p1_eigenvalues(np.arange(4), 64, 2.0, 0.3, 0.5), rtol=1e-8)
    # α = D, b = 0: l2 bound 1, paper c = min(γ, D/4).
    assert r.l2_bound_rate == pytest.approx(1.0)
    assert r.paper_rate == pytest.approx(min(0.5, 0.3 / 4) / 0.5)
    assert r.paper_condition_holds
    # Second mode 1 + 0.3π²/(2·0.5·4) ≈ 1.74: by t = 15 it is e^{-11} below; the fit is the slowest mode.
    assert r.empirical_rate == pytest.approx(1.0, abs=1e-5)
    assert r.trajectory_start == "zero"
    t, err = r.trajectory
    assert t.shape == err.shape == r.envelope.shape == (601,)


def test_abscissae_converge_like_h2_under_refinement():
    # First nonzero mode of pure diffusion: P1 error ∝ h², so the error drops 4× per halving.
    errs = []
    for cells in (16, 32, 64):
        K, M, _ = p1_matrices(cells, 2.0, 0.3, 0.5)
        lam2 = R.spectrum(K, M, 0.5, n_eigs=3, method="sparse")[1].real
        errs.append(lam2 - (1.0 + 0.3 * (np.pi / 2.0) ** 2 / (2.0 * 0.5)))
    slope = np.polyfit(np.log([16, 32, 64]), np.log(errs), 1)[0]
    assert slope == pytest.approx(-2.0, abs=0.05)
    # With drift (ou1d) the numerical abscissa settles too: successive differences shrink ≥ 3×.
    p = problems.get("ou1d")
    om = [R.symmetric_spectrum(s.K, s.M, 1.0, n_eigs=2)[0] for s in (assemble_fem(p, c) for c in (32, 64, 128))]
    assert abs(om[2] - om[1]) < abs(om[1] - om[0]) / 3.0
    assert abs(om[2] - om[1]) < 2e-3


# --- sparse (shift-invert) against dense on a non-symmetric problem -----------------------------

def test_sparse_shift_invert_matches_dense_with_drift():
    K, M, _ = p1_matrices(150, 1.0, 0.5, 2.0, drift=3.0)
    for fn in (R.symmetric_spectrum, R.spectrum):
        np.testing.assert_allclose(fn(K, M, 2.0, n_eigs=4, method="sparse"), fn(K, M, 2.0, n_eigs=4, method="dense"),
                                   rtol=1e-8, atol=1e-9)
    top_s = R.top_spectrum(K, M, 2.0, n_eigs=1, method="sparse")[0]
    top_d = R.top_spectrum(K, M, 2.0, n_eigs=1, method="dense")[0]
    assert abs(top_s - top_d) / abs(top_d) < 1e-3  # the documented loose tolerance for the top


# --- the ordering paper ≤ l2 ≤ numerical ≤ spectral ≈ empirical ≤ 1 ----------------------------

@pytest.mark.parametrize("name,cells,gammas", [("ou1d", 48, (0.3, 1.0, 20.0)), ("statediff1d", 48, (0.2, 1.0, 20.0)),
                                               ("doublewell1d", 64, (1.0, 200.0)), ("statediff2d", 16, (1.0, 50.0))])
def test_rates_are_ordered(name, cells, gammas):
    p = problems.get(name)
    system = assemble_fem(p, cells)
    co = coercivity(p)
    for g in gammas:
        r = R.convergence_rates(p, cells, discount_rate=g, system=system, coercivity=co, n_random=2, step_size=0.1)
        tol = 1e-9
        assert r.paper_rate <= r.l2_bound_rate + tol
        # The Galerkin Rayleigh quotient ≥ γ − b²/(2α) ≥ γ − b²/α (module docstring).
        assert r.l2_bound_rate <= r.numerical_abscissa + tol
        assert r.numerical_abscissa <= r.spectral_abscissa + tol
        assert r.spectral_abscissa <= 1.0 + 1e-9  # the constant mode is an eigenvector with rate exactly 1
        assert r.numerical_abscissa <= 1.0 + 1e-9
        # Late-time slope = spectral abscissa up to the next modes' contamination of the window
        # (measured ≤ 4e-3 on these meshes; relative to a rate ≈ 1).
        assert abs(r.empirical_rate - r.spectral_abscissa) < 1e-2
        assert r.paper_condition_holds == (g > co.threshold)


def test_envelope_respects_the_numerical_abscissa_bound():
    # ‖e(t)‖_M ≤ e^{−ωt}‖e(0)‖_M for the exact flow; checked with the dense matrix exponential
    # and for the integrated envelope up to the scheme's O(τ²) error.
    K, M, _ = p1_matrices(30, 1.0, 0.5, 2.0, drift=2.0)
    r = R.rates_from_matrices(K, M, 2.0, M @ np.linspace(0.0, 1.0, 31), t_final=3.0, steps=300,
                              n_random=6, method="dense")
    omega = r.numerical_abscissa
    assert omega < 0.5  # a case where the bound is far from the asymptotic rate 1
    assert np.all(r.envelope <= np.exp(-omega * r.times) * (1 + 1e-3))
    A = np.linalg.solve(M.toarray(), K.toarray() / 2.0)
    Lm = np.linalg.cholesky(M.toarray())
    for t in (0.1, 0.5, 2.0):
        worst = np.linalg.norm(Lm.T @ sla.expm(-A * t) @ np.linalg.inv(Lm.T), 2)  # ‖exp(−tA)‖_M
        assert worst <= np.exp(-omega * t) * (1 + 1e-9)


def test_integrator_matches_the_matrix_exponential_to_second_order():
    K, M, _ = p1_matrices(20, 1.0, 0.5, 2.0, drift=1.0)
    e0 = np.random.default_rng(1).standard_normal(21)
    A = np.linalg.solve(M.toarray(), K.toarray() / 2.0)
    v = sla.expm(-4.0 * A) @ e0
    exact = 0.5 * np.log((v @ M @ v) / (e0 @ M @ e0))
    errs = [abs(R.integrate_error(K, M, 2.0, e0, 4.0, n)[1][-1, 0] - exact) for n in (40, 80)]
    assert errs[1] < errs[0] / 3.5  # second order: 4× per halving of τ


# --- the discrete iteration V_{k+1} = V_k + η(TV_k − V_k) -------------------------------------

def test_step_bound_is_exact_for_pure_diffusion():
    cells, d, g = 40, 0.3, 0.5
    K, M, h = p1_matrices(cells, 1.0, d, g)
    b = R.step_bound_from_matrices(K, M, g, method="sparse")
    # λ_max(A) = 1 + ½D·12/h²/γ (the k = N Neumann mode), η_max = 2/λ_max.
    assert b.eta_max == pytest.approx(2.0 / (1.0 + 6.0 * d / (g * h**2)), rel=1e-4)


def test_step_bound_against_direct_simulation_with_drift():
    p = problems.get("ou1d")
    s = assemble_fem(p, 40)
    b = R.step_bound_from_matrices(s.K, s.M, p.discount_rate)
    below = R.iterate(s.K, s.M, 1.0, 0.98 * b.eta_max, 1500, F=s.F)
    above = R.iterate(s.K, s.M, 1.0, 1.02 * b.eta_max, 1500, F=s.F)
    # Just below: the fastest mode contracts by |1 − ηλ| ≈ 0.96 per step; just above it grows by ≈ 1.04.
    assert below[-1] < 1.0 and np.all(below[200:] <= below[200])
    assert above[-1] > 1e10
    demo = R.demonstrate_step_bound(p, 40, factors=(0.95, 1.05), iterations=600)
    assert demo.stable.tolist() == [True, False]
    assert demo.bound.eta_max == pytest.approx(b.eta_max, rel=1e-6)


def test_step_bound_scales_like_h_squared():
    sc = R.step_bound_scaling(problems.get("ou1d"), [32, 64, 128, 256])
    assert sc.exponent == pytest.approx(2.0, abs=0.05)
    assert np.all(np.diff(sc.eta_max) < 0)


# --- bad input -------------------------------------------------------------------------------

def test_bad_inputs_name_the_parameter():
    K, M, _ = p1_matrices(10)
    with pytest.raises(ValueError, match="t_final"):
        R.rates_from_matrices(K, M, 1.0, t_final=0.0)
    with pytest.raises(ValueError, match="t_final"):
        R.integrate_error(K, M, 1.0, np.ones(11), -1.0, 10)
    with pytest.raises(ValueError, match="steps"):
        R.rates_from_matrices(K, M, 1.0, steps=0)
    with pytest.raises(ValueError, match="steps"):
        R.integrate_error(K, M, 1.0, np.ones(11), 1.0, 0)
    with pytest.raises(ValueError, match="discount_rate"):
        R.spectrum(K, M, -1.0)
    with pytest.raises(ValueError, match="n_eigs"):
        R.spectrum(K, M, 1.0, n_eigs=10)
    with pytest.raises(ValueError, match="fit_fraction"):
        R.rates_from_matrices(K, M, 1.0, fit_fraction=0.0)
    with pytest.raises(ValueError, match="eta"):
        R.iterate(K, M, 1.0, 0.0, 10)
    p = problems.get("ou1d")
    with pytest.raises(ValueError, match=r"n_eigs.*cells=3"):
        R.convergence_rates(p, 3, n_eigs=6)
    with pytest.raises(ValueError, match="discount_rate"):
        R.convergence_rates(p, 8, discount_rate=0.0)
    with pytest.raises(ValueError, match="cells_list"):
        R.step_bound_scaling(p, [16])


# --- the paper's bound judged by the numerical abscissa (issue 11) ------------------------------

def test_verdicts_and_tightness():
    assert R.bound_verdict(0.1, True, 0.5) == "bound holds"
    assert R.bound_verdict(0.6, True, 0.5) == "bound fails"
    assert R.bound_verdict(-3.0, False, -1.0) == "condition fails"
    assert R.bound_tightness(0.1, True, 0.5) == pytest.approx(5.0)
    assert np.isnan(R.bound_tightness(-3.0, False, 0.5))
    with pytest.raises(ValueError, match="condition_holds"):
        R.bound_verdict(0.1, None, 0.5)
    assert set(R.VERDICTS) == {"bound holds", "bound fails", "condition fails"}


def test_worst_case_decay_is_the_m_norm_of_the_matrix_exponential():
    K, M, _ = p1_matrices(30, 1.0, 0.5, 2.0, drift=2.0)
    times = np.linspace(0.0, 2.0, 21)
    curve = R.worst_case_decay(K, M, 2.0, times)
    A = np.linalg.solve(M.toarray(), K.toarray() / 2.0)
    Lm = np.linalg.cholesky(M.toarray())
    for j in (0, 1, 5, 20):
        exact = np.linalg.norm(Lm.T @ sla.expm(-A * times[j]) @ np.linalg.inv(Lm.T), 2)
        assert curve[j] == pytest.approx(exact, rel=1e-8)
    omega = R.symmetric_spectrum(K, M, 2.0, n_eigs=1, method="dense")[0]
    assert np.all(curve <= np.exp(-omega * times) * (1 + 1e-9))
    # At t = 0 the worst case decays at exactly ω (the definition of the numerical abscissa).
    tiny = R.worst_case_decay(K, M, 2.0, np.array([0.0, 1e-6]))
    assert -np.log(tiny[1]) / 1e-6 == pytest.approx(omega, rel=1e-4)
    with pytest.raises(ValueError, match="equally spaced"):
        R.worst_case_decay(K, M, 2.0, np.array([0.0, 1.0, 3.0]))
    with pytest.raises(ValueError, match="start at 0"):
        R.worst_case_decay(K, M, 2.0, np.array([1.0, 2.0]))


def _hidden_cases():
    """Problems built to stress the bound: strong drift, small diffusion, div D ≠ 0, full D, 2-D
    rotation; each at γ just above b²/α, at 2·b²/α and at 10·b²/α."""
    box1 = Box([-1.0], [1.0])
    box2 = Box([-1.0, -1.0], [1.0, 1.0])
    one = lambda v: (lambda s: jnp.full((1, 1), v) + 0.0 * s[0])  # noqa: E731
    cases = {
        "strong-drift": FixedPolicyProblem(box1, lambda s: -5.0 * s, one(0.5), lambda s: -s[0] ** 2, 1.0),
        "small-diffusion": FixedPolicyProblem(box1, lambda s: 0.3 * jnp.sin(3.0 * s), one(0.01),
                                              lambda s: jnp.cos(2.0 * s[0]), 1.0),
        "outward-drift": FixedPolicyProblem(box1, lambda s: 2.0 * s, one(0.2), lambda s: s[0], 1.0),
        "div-D": FixedPolicyProblem(box1, lambda s: 0.5 * s,
                                    lambda s: jnp.reshape(0.3 + 0.25 * jnp.sin(3.0 * s[0]), (1, 1)),
                                    lambda s: -s[0] ** 2, 1.0),
        "rotation-2d": FixedPolicyProblem(box2, lambda s: jnp.stack([3.0 * s[1] - s[0], -3.0 * s[0]]),
                                          lambda s: jnp.array([[0.2 + 0.1 * s[0] ** 2, 0.05], [0.05, 0.1]]),
                                          lambda s: -(s[0] ** 2 + s[1] ** 2), 1.0),
    }
    return cases


@pytest.mark.parametrize("name", ["strong-drift", "small-diffusion", "outward-drift", "div-D", "rotation-2d"])
def test_paper_rate_is_below_the_numerical_abscissa_on_hidden_style_cases(name):
    p = _hidden_cases()[name]
    cells = 40 if p.dim == 1 else 10
    system = assemble_fem(p, cells)
    co = coercivity(p)
    for factor in (1.0001, 1.01, 2.0, 10.0):
        g = factor * co.threshold
        K = system.K + (g - p.discount_rate) * system.M
        omega = R.symmetric_spectrum(K, system.M, g, n_eigs=1)[0]
        c = co.at(g)
        assert c.condition_holds
        # The theorem on the Galerkin subspace: ω_h ≥ (γ − b²/(2α))/γ ≥ c/γ (module docstring).
        assert c.paper_rate <= omega + 1e-9, (name, factor, c.paper_rate, omega)
        assert R.bound_verdict(c.paper_rate, True, omega) == "bound holds"


def test_paper_rate_is_below_the_numerical_abscissa_on_the_registry():
    for name in problems.names():
        p = problems.get(name)
        cells = {1: 32, 2: 8, 3: 4}[p.dim]
        system = assemble_fem(p, cells)
        co = coercivity(p)
        for g in (1.001 * co.threshold, 3.0 * co.threshold, max(co.threshold * 30.0, 1.0)):
            K = system.K + (g - p.discount_rate) * system.M
            omega = R.symmetric_spectrum(K, system.M, g, n_eigs=1)[0]
            assert co.at(g).paper_rate <= omega + 1e-9, (name, g)
        # Where the condition fails the verdict says so (and claims nothing about ω).
        g = 0.5 * co.threshold
        assert R.bound_verdict(co.at(g).paper_rate, co.at(g).condition_holds, 0.0) == "condition fails"


def test_convergence_rates_report_verdict_structural_and_shape_rates():
    p = problems.get("ou1d")
    r = R.convergence_rates(p, 32, n_random=2, step_size=0.2)
    assert r.verdict == "bound holds" and r.tightness == pytest.approx(r.numerical_abscissa / r.paper_rate)
    assert r.structural_rate == r.spectral_abscissa == pytest.approx(1.0, abs=1e-9)
    assert r.shape_rate == pytest.approx(r.eigenvalues[1].real) and r.shape_rate > 1.0
    s = r.summary()
    assert s["verdict"] == "bound holds" and not s["errors_grow"]
    bare = R.rates_from_matrices(*p1_matrices(10)[:2], 1.0, n_random=1, method="dense")
    assert bare.verdict is None
