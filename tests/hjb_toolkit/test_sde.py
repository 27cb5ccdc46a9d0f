"""Policies and policy averaging: closed form against Gauss–Hermite quadrature and against scipy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from hjb_toolkit import Box, ControlledSDE, GaussianPolicy, LinearGaussianPolicy, problems
from hjb_toolkit.sde import gauss_hermite


def _lq_sde_2actions():
    """Linear drift, constant σ, quadratic reward with a cross term: every closed form is exact."""
    a = jnp.array([[0.0, 1.0], [-1.0, -0.2]])
    b = jnp.array([[1.0, 0.0], [0.5, 1.0]])
    r = jnp.array([[0.5, 0.1], [0.1, 0.3]])
    return ControlledSDE(drift=lambda s, u: a @ s + b @ u,
                         diffusion=lambda s, u: jnp.array([[0.3, 0.0, 0.1], [0.0, 0.4, 0.0]]) + 0.0 * s[0],
                         reward_rate=lambda s, u: -(s @ s + u @ r @ u) + jnp.sin(s[0]) * u[1])


def _coeffs_close(p1, p2, pts, atol):
    c1, c2 = p1.coefficients(pts), p2.coefficients(pts)
    for f in ("drift", "diffusion", "reward_rate", "div_diffusion"):
        np.testing.assert_allclose(getattr(c1, f), getattr(c2, f), atol=atol, err_msg=f)


def test_gauss_hermite_moments():
    nodes, w = gauss_hermite(5, 2)
    assert nodes.shape == (25, 2) and w.sum() == pytest.approx(1.0, abs=1e-15)
    # exact for degree ≤ 9 per axis: E[Z1⁴ Z2²] = 3·1
    assert np.sum(w * nodes[:, 0] ** 4 * nodes[:, 1] ** 2) == pytest.approx(3.0, abs=1e-13)


def test_closed_form_equals_quadrature_linear_gaussian():
    sde = _lq_sde_2actions()
    policy = LinearGaussianPolicy([[0.5, 1.0], [0.2, 0.3]], [[0.2, 0.05], [0.05, 0.1]])
    box = Box([-1.0, -2.0], [1.0, 2.0])
    assert sde.averaging_methods(policy, box) == dict(drift="closed_form", diffusion="closed_form",
                                                      reward_rate="closed_form")
    closed = sde.averaged(policy, 1.0, box, method="closed_form")
    quad = sde.averaged(policy, 1.0, box, method="quadrature", quadrature_order=3)
    # quadrature of order 3 is exact for quadratics: the two agree to round-off
    _coeffs_close(closed, quad, box.grid(5), atol=1e-13)


def test_closed_form_equals_quadrature_gaussian_policy_doublewell():
    sp = problems.spec("doublewell1d")
    box = sp.domain
    closed = sp.sde.averaged(sp.policy, 1.0, box, method="closed_form")
    quad = sp.sde.averaged(sp.policy, 1.0, box, method="quadrature")
    pts = box.grid(11)
    _coeffs_close(closed, quad, pts, atol=1e-13)
    # and against the formula by hand: μ̄ = s − s³ + m(s), ρ̄ = −((s−1)² + 0.1(m² + std²))
    s = pts[:, 0]
    m = 0.3 * (1.0 - s)
    co = closed.coefficients(pts)
    np.testing.assert_allclose(co.drift[:, 0], s - s ** 3 + m, atol=1e-14)
    np.testing.assert_allclose(co.reward_rate, -((s - 1.0) ** 2 + 0.1 * (m ** 2 + 0.25)), atol=1e-14)


def test_action_dependent_diffusion_by_quadrature():
    # σ = 1 + 0.5a: D = E[(1 + 0.5A)²] = (1 + 0.5m)² + 0.25·std²
    sde = ControlledSDE(drift=lambda s, a: -s + a, diffusion=lambda s, a: jnp.reshape(1.0 + 0.5 * a[0], (1, 1)),
                        reward_rate=lambda s, a: -s[0] ** 2)
    policy = GaussianPolicy(lambda s: 0.2 * s, lambda s: 0.3 + 0.1 * s ** 2)
    box = Box([-1.0], [1.0])
    assert sde.averaging_methods(policy, box)["diffusion"] == "quadrature"
    prob = sde.averaged(policy, 1.0, box)
    pts = box.grid(7)
    s = pts[:, 0]
    m, sd = 0.2 * s, 0.3 + 0.1 * s ** 2
    np.testing.assert_allclose(prob.coefficients(pts).diffusion[:, 0, 0], (1 + 0.5 * m) ** 2 + 0.25 * sd ** 2,
                               atol=1e-14)
    with pytest.raises(ValueError, match="diffusion independent of a"):
        sde.averaged(policy, 1.0, box, method="closed_form")


def test_pendulum_drift_quadrature_against_scipy():
    sp = problems.spec("pendulum")
    assert sp.sde.averaging_methods(sp.policy, sp.domain) == dict(drift="quadrature", diffusion="closed_form",
                                                                  reward_rate="closed_form")
    prob = sp.make()
    pts = np.array([[0.3, -1.0], [-2.0, 2.5], [1.0, 0.0]])
    mu = prob.coefficients(pts).drift
    for (th, om), got in zip(pts, mu):
        m, sd = -0.5 * om, 0.5
        ref, _ = integrate.quad(lambda a: 2.0 * np.tanh(0.5 * a) * stats.norm.pdf(a, m, sd), m - 12 * sd, m + 12 * sd,
                                epsabs=1e-14, epsrel=1e-13)
        # 16-node Gauss–Hermite on a smooth (analytic in a strip) integrand: error ≪ 1e-9
        assert got[1] == pytest.approx(-np.sin(th) - 0.2 * om + ref, abs=1e-9)
        assert got[0] == pytest.approx(om, abs=1e-15)


def test_structure_detection():
    box = Box([-1.0], [1.0])
    pol = GaussianPolicy(lambda s: s, lambda s: jnp.ones(1) + 0.0 * s)
    cubic = ControlledSDE(lambda s, a: a, lambda s, a: jnp.ones((1, 1)) + 0.0 * s[0],
                          lambda s, a: -a[0] ** 3 + s[0])
    st = cubic.structure(pol, box)
    assert st.drift_affine and st.diffusion_action_free and not st.reward_quadratic
    nonaffine = ControlledSDE(lambda s, a: jnp.sin(a), lambda s, a: jnp.ones((1, 1)) + 0.0 * s[0],
                              lambda s, a: -a[0] ** 2)
    assert not nonaffine.structure(pol, box).drift_affine


def test_linear_gaussian_policy_samples():
    k = np.array([[1.0, -0.5]])
    pol = LinearGaussianPolicy(k, [[0.09]])
    s = jnp.array([0.4, 2.0])
    assert pol.sample(jax.random.PRNGKey(0), s).shape == (1,)
    batch = jnp.tile(s, (20000, 1))
    a = np.asarray(pol.sample(jax.random.PRNGKey(1), batch))
    assert a.shape == (20000, 1)
    # mean −Ks = 0.6, std 0.3: 5 standard errors of the mean (0.3/√20000 ≈ 2.1e-3) and of the std
    assert a.mean() == pytest.approx(0.6, abs=5 * 0.3 / np.sqrt(20000))
    assert a.std() == pytest.approx(0.3, abs=5 * 0.3 / np.sqrt(2 * 20000))


def test_gaussian_policy_samples_and_moments():
    pol = GaussianPolicy(lambda s: jnp.stack([s[0], -s[0]]), lambda s: jnp.array([0.1, 0.2]) + 0.0 * s[0])
    s = jnp.array([0.5])
    np.testing.assert_allclose(pol.cov(s), np.diag([0.01, 0.04]), atol=1e-7)
    a = np.asarray(pol.sample(jax.random.PRNGKey(2), jnp.tile(s, (20000, 1))))
    np.testing.assert_allclose(a.mean(axis=0), [0.5, -0.5], atol=5 * 0.2 / np.sqrt(20000))
    np.testing.assert_allclose(a.std(axis=0), [0.1, 0.2], atol=5 * 0.2 / np.sqrt(2 * 20000))


def test_bad_inputs():
    box = Box([-1.0], [1.0])
    pol = LinearGaussianPolicy([[1.0]], [[0.1]])
    good = dict(drift=lambda s, a: -s + a, diffusion=lambda s, a: jnp.ones((1, 1)) + 0.0 * s[0],
                reward_rate=lambda s, a: -s[0] ** 2)
    with pytest.raises(ValueError, match=r"drift\(s, a\) must return shape \(1,\)"):
        ControlledSDE(**{**good, "drift": lambda s, a: jnp.zeros(2) + s[0]}).averaged(pol, 1.0, box)
    with pytest.raises(ValueError, match="reward_rate"):
        ControlledSDE(**{**good, "reward_rate": lambda s, a: s}).averaged(pol, 1.0, box)
    with pytest.raises(ValueError, match="method"):
        ControlledSDE(**good).averaged(pol, 1.0, box, method="exact")
    with pytest.raises(ValueError, match="quadrature_order"):
        ControlledSDE(**good).averaged(pol, 1.0, box, method="quadrature", quadrature_order=0)
    with pytest.raises(ValueError, match="discount_rate"):
        ControlledSDE(**good).averaged(pol, -1.0, box)
    with pytest.raises(ValueError, match="action_cov must be positive semi-definite"):
        LinearGaussianPolicy([[1.0]], [[-0.1]])
    with pytest.raises(ValueError, match="action_cov must have shape"):
        LinearGaussianPolicy([[1.0, 0.0]], np.eye(2))
    with pytest.raises(TypeError, match="drift"):
        ControlledSDE(None, good["diffusion"], good["reward_rate"])
