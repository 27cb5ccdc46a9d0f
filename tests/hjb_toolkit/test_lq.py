"""Linear-quadratic closed forms: python-control = casadi = hand formula, and V solves the HJB."""

import numpy as np
import pytest

from hjb_toolkit import LinearQuadraticProblem, problems, residual


def _lq2d(**kw):
    params = dict(A=[[0.0, 1.0], [-1.0, -0.3]], B=[[0.0], [1.0]], K=[[0.5, 0.8]], sigma=[[0.4, 0.1], [0.0, 0.3]],
                  action_cov=[[0.05]], Q=np.eye(2), R=[[0.5]], discount_rate=1.0)
    params.update(kw)
    return LinearQuadraticProblem(**params)


def test_1d_closed_form_matches_hand_derivation():
    # V = P s² + c:  2(a − bk − γ/2)P = q + k²r,  c = (σ²P − rΣ_a)/γ  (DESIGN.md §2, derived in lq.py)
    a, b, k, sig, cov, q, r, g = 0.4, 1.0, 0.5, 0.5, 0.25, 1.0, 1.0, 1.0
    lq = LinearQuadraticProblem([[a]], [[b]], [[k]], [[sig]], [[cov]], [[q]], [[r]], g)
    p = (q + k * k * r) / (2.0 * (a - b * k - g / 2))
    c = (sig ** 2 * p - r * cov) / g
    assert lq.P[0, 0] == pytest.approx(p, rel=1e-13)
    assert lq.c == pytest.approx(c, rel=1e-13)
    assert p < 0  # rewards are costs with a minus sign: V ≤ 0
    np.testing.assert_allclose(lq.value(np.array([[0.0], [2.0]])), [c, 4 * p + c], rtol=1e-13)


@pytest.mark.parametrize("name", ["ou1d", "lq2d", "lq3d"])
def test_control_equals_casadi(name):
    lq = problems.spec(name).lq
    p_cas, c_cas = lq.casadi_value_params()
    # casadi's CVODES runs at reltol 1e-12 to a stationary state: agreement to ~1e-10 relative
    np.testing.assert_allclose(p_cas, lq.P, rtol=1e-9, atol=1e-11 * np.abs(lq.P).max())
    assert c_cas == pytest.approx(lq.c, rel=1e-9, abs=1e-11)
    # P negative definite (the integral −∫ e^{Mᵀt} W e^{Mt} dt with W = Q + KᵀRK > 0)
    assert np.linalg.eigvalsh(lq.P).max() < 0


def test_closed_form_solves_lyapunov_equation():
    lq = _lq2d()
    m = lq.shifted_closed_loop
    lhs = m.T @ lq.P + lq.P @ m
    np.testing.assert_allclose(lhs, lq.Q + lq.K.T @ lq.R @ lq.K, atol=1e-13)


@pytest.mark.parametrize("name", ["ou1d", "lq2d", "lq3d"])
def test_generator_residual_of_closed_form_is_round_off(name):
    sp = problems.spec(name)
    prob = sp.make()
    pts = prob.domain.grid(9 if prob.dim < 3 else 5)
    r = residual(prob, sp.lq.value_fn(), pts)
    scale = np.abs(sp.lq.value(pts)).max()
    # (γ − L)V − ρ̄ is a sum of O(scale) terms in float64: round-off ~1e-15·scale; 1e-12 leaves room
    assert np.abs(r).max() <= 1e-12 * scale
    # a wrong constant c must show up: the test can fail
    wrong = sp.lq.value_fn()
    r_wrong = residual(prob, lambda s: wrong(s) + 1e-3, pts)
    assert np.abs(r_wrong).min() > 1e-4


def test_optimal_gain_control_equals_casadi_and_is_optimal():
    lq = _lq2d()
    k_ctrl = lq.optimal_gain()
    k_cas = lq.casadi_optimal_gain()
    np.testing.assert_allclose(k_cas, k_ctrl, rtol=1e-8)
    # V_K(s) ≤ V_{K*}(s) for every s ⇔ P_{K*} − P_K ⪰ 0 for any other stabilising gain
    p_star = lq.with_gain(k_ctrl).P
    rng = np.random.default_rng(0)
    for _ in range(5):
        p_other = lq.with_gain(k_ctrl + 0.2 * rng.standard_normal(k_ctrl.shape)).P
        assert np.linalg.eigvalsh(p_star - p_other).min() > -1e-12


def test_optimal_gain_1d_discounted_riccati_by_hand():
    # scalar CARE for ã = a − γ/2: 2ãS − S²b²/r + q = 0, S > 0; K = bS/r
    a, b, q, r, g = 0.4, 1.0, 1.0, 1.0, 1.0
    lq = LinearQuadraticProblem([[a]], [[b]], [[0.5]], [[0.5]], [[0.0]], [[q]], [[r]], g)
    at = a - g / 2
    s = (at + np.sqrt(at * at + q * b * b / r)) * r / (b * b)
    assert lq.optimal_gain()[0, 0] == pytest.approx(b * s / r, rel=1e-12)


def test_stationary_cov_and_box():
    lq = _lq2d()
    cov = lq.stationary_cov()
    a = lq.closed_loop
    np.testing.assert_allclose(a @ cov + cov @ a.T + lq.sigma @ lq.sigma.T, 0.0, atol=1e-14)
    box = lq.box(n_std=4)
    np.testing.assert_allclose(box.upper, 4 * np.sqrt(np.diag(cov)), rtol=1e-14)
    np.testing.assert_allclose(box.widths, 8 * np.sqrt(np.diag(cov)), rtol=1e-14)


def test_stationary_cov_needs_stable_closed_loop():
    # A_cl = 0.2 > 0 is unstable, but A_cl − γ/2 = −0.3 is Hurwitz: the value is finite, no stationary law
    lq = LinearQuadraticProblem([[0.2]], [[1.0]], [[0.0]], [[0.5]], [[0.0]], [[1.0]], [[1.0]], 1.0)
    assert np.isfinite(lq.c)
    with pytest.raises(ValueError, match="Hurwitz"):
        lq.stationary_cov()


def test_to_fixed_policy_coefficients():
    lq = _lq2d()
    prob = lq.to_fixed_policy()
    pts = prob.domain.grid(4)
    co = prob.coefficients(pts)
    np.testing.assert_allclose(co.drift, pts @ lq.closed_loop.T, atol=1e-15)
    np.testing.assert_allclose(co.diffusion, np.broadcast_to(lq.sigma @ lq.sigma.T, co.diffusion.shape), atol=1e-15)
    w = lq.Q + lq.K.T @ lq.R @ lq.K
    rho = -(np.einsum("mi,ij,mj->m", pts, w, pts) + lq.action_noise_cost)
    np.testing.assert_allclose(co.reward_rate, rho, atol=1e-14)
    np.testing.assert_allclose(co.div_diffusion, 0.0, atol=0.0)
