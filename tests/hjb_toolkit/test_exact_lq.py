"""The exact sampler of linear SDEs under sample-and-hold (hjb_toolkit.simulate, scheme="exact")."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from hjb_toolkit import problems
from hjb_toolkit.domain import Box, RealSpace
from hjb_toolkit.lq import LinearQuadraticProblem
from hjb_toolkit.sde import GaussianPolicy
from hjb_toolkit.simulate import exact_lq_step, make_kernel, simulate

pytestmark = pytest.mark.usefixtures("float64")  # float64 for this module only (conftest.py: not module-level x64)

A = np.array([[0.0, 1.0], [-1.0, -0.2]])
B = np.array([[0.0], [1.0]])
SIG = np.array([[0.3, 0.0], [0.4, 0.5]])
LQ2 = LinearQuadraticProblem(A, B, [[0.5, 1.0]], SIG, [[0.1]], np.eye(2), [[0.5]], 1.0)


def test_van_loan_matrices_against_quadrature():
    """Φ = e^{AΔt}, Γ = ∫e^{Aτ}dτB, W = ∫e^{Aτ}σσᵀe^{Aᵀτ}dτ against a 4001-point Simpson rule of the
    integrands (scipy expm; Simpson's error ~ h⁴ ≈ 1e-13 here)."""
    dt = 0.7
    phi, gam, w = (np.asarray(m) for m in exact_lq_step(A, B, SIG, dt))
    tau = np.linspace(0.0, dt, 4001)
    from scipy.integrate import simpson
    G = simpson(np.array([sl.expm(A * t) @ B for t in tau]), x=tau, axis=0)
    W = simpson(np.array([sl.expm(A * t) @ SIG @ SIG.T @ sl.expm(A.T * t) for t in tau]), x=tau, axis=0)
    np.testing.assert_allclose(phi, sl.expm(A * dt), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(gam, G, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(w, W, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(w, w.T, rtol=0, atol=0)


def test_one_step_moments_against_the_closed_form():
    """From a fixed state s and a fixed held action u (a policy of zero noise): the sample mean and
    covariance of 200 000 exact steps against Φs + Γu and W. Tolerances from the Monte-Carlo standard
    errors: mean √(W_ii/N), covariance √((W_iiW_jj + W_ij²)/N) (Gaussian), 5 of each."""
    dt, n = 0.5, 200_000
    s, u = np.array([0.8, -0.3]), 0.7
    pol = GaussianPolicy(mean_fn=lambda x: jnp.full((1,), u) + 0.0 * x[0], std_fn=lambda x: jnp.zeros((1,)) + 0.0 * x[0])
    tr = make_kernel(LQ2, 1, policy=pol, scheme="exact")(jax.random.PRNGKey(3), jnp.tile(jnp.asarray(s), (n, 1)), dt)
    x = np.asarray(tr.next_obs[:, 0])
    phi, gam, w = (np.asarray(m) for m in exact_lq_step(A, B, SIG, dt))
    mean = phi @ s + gam[:, 0] * u
    se_mean = np.sqrt(np.diag(w) / n)
    assert np.all(np.abs(x.mean(0) - mean) < 5 * se_mean), (x.mean(0), mean, se_mean)
    cov = np.cov(x.T)
    se_cov = np.sqrt((np.outer(np.diag(w), np.diag(w)) + w ** 2) / n)
    assert np.all(np.abs(cov - w) < 5 * se_cov), (cov, w, se_cov)
    np.testing.assert_allclose(np.asarray(tr.action[:, 0, 0]), u)
    np.testing.assert_allclose(np.asarray(tr.reward[:, 0]), -(s @ s + 0.5 * u * u) * dt, rtol=1e-12)


def test_held_actions_over_two_steps_give_the_two_step_law():
    """With hold = 2 the second step runs under the first action: s₂ | s, u ~ N(Φ²s + (Φ + I)Γu, ΦWΦᵀ + W)
    (the law of one exact step of 2Δt with u held: (Φ + I)Γ = ∫₀^{2Δt}e^{Aτ}dτB). 200 000 pairs from a
    fixed s under the registry policy's noisy actions; the sample mean of s₂ − (Φ+I)Γa₀ against Φ²s,
    5 standard errors."""
    dt, n = 0.3, 200_000
    s = np.array([0.5, 0.2])
    tr = make_kernel(LQ2, 2, scheme="exact", hold=2)(jax.random.PRNGKey(4), jnp.tile(jnp.asarray(s), (n, 1)), dt)
    a = np.asarray(tr.action[:, :, 0])
    np.testing.assert_array_equal(a[:, 0], a[:, 1])
    phi, gam, w = (np.asarray(m) for m in exact_lq_step(A, B, SIG, dt))
    phi2, gam2, w2 = (np.asarray(m) for m in exact_lq_step(A, B, SIG, 2 * dt))
    np.testing.assert_allclose((phi + np.eye(2)) @ gam, gam2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(phi @ w @ phi.T + w, w2, rtol=1e-12, atol=1e-14)
    resid = np.asarray(tr.next_obs[:, 1]) - a[:, :1] * gam2[:, 0]
    se = np.sqrt(np.diag(w2) / n)
    assert np.all(np.abs(resid.mean(0) - phi2 @ s) < 5 * se)
    assert np.all(np.abs(np.cov(resid.T) - w2) < 5 * np.sqrt((np.outer(np.diag(w2), np.diag(w2)) + w2 ** 2) / n))


def test_euler_hold_keeps_the_action_for_k_steps():
    sde, policy = LQ2.controlled_sde(), LQ2.policy()
    tr = make_kernel(sde, 7, policy=policy, domain=RealSpace(2), hold=3)(jax.random.PRNGKey(0), jnp.zeros((5, 2)) + 0.1,
                                                                         0.05)
    a = np.asarray(tr.action[..., 0])
    assert tr.hold == 3
    np.testing.assert_array_equal(a[:, 0], a[:, 2])
    np.testing.assert_array_equal(a[:, 3], a[:, 5])
    assert np.all(a[:, 2] != a[:, 3]) and np.all(a[:, 5] != a[:, 6])


def test_exact_scheme_is_refused_for_nonlinear_models_and_boxes():
    sp = problems.spec("doublewell1d")
    with pytest.raises(ValueError, match="scheme='exact' needs a linear SDE"):
        make_kernel(sp.sde, 3, policy=sp.policy, domain=sp.domain, scheme="exact")
    with pytest.raises(ValueError, match="domain must be RealSpace"):
        make_kernel(LQ2, 3, scheme="exact", domain=Box([-1, -1], [1, 1]))
    with pytest.raises(ValueError, match="scheme must be one of euler, exact"):
        make_kernel(LQ2.controlled_sde(), 3, policy=LQ2.policy(), domain=RealSpace(2), scheme="milstein")
    with pytest.raises(ValueError, match="hold must be >= 1"):
        make_kernel(LQ2.controlled_sde(), 3, policy=LQ2.policy(), domain=RealSpace(2), hold=0)
    with pytest.raises(ValueError, match="model must be a ControlledSDE"):
        make_kernel(problems.get("ou1d"), 3, hold=2)
    tr = simulate(LQ2, 0.1, 4, 3, initial_states=np.zeros(2), dtype=jnp.float64, scheme="exact")
    assert tr.obs.shape == (4, 3, 2) and tr.dt == 0.1
