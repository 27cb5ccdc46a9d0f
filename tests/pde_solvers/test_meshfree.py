"""pde_solvers.meshfree: feature least squares and residual networks against closed forms and FEM."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import LinearQuadraticProblem, RealSpace, problems
from hjb_toolkit.errors import value_errors
from hjb_toolkit.identify import monomial_exponents
from hjb_toolkit.operators import residual
from pde_solvers import solve_fem
from pde_solvers.meshfree import (check_feature_design, exact_half_trace, feature_count, hjb_residual,
                                  hutchinson_half_trace, monomial_features, solve_features, solve_network,
                                  wall_points)

jax.config.update("jax_enable_x64", True)


def random_lq(d: int, seed: int) -> LinearQuadraticProblem:
    """A random stable LQ problem: A = −I + skew + small noise, full σ, k = d/2 noisy actuators."""
    rng = np.random.default_rng(seed)
    k = max(1, d // 2)
    skew = rng.normal(size=(d, d))
    skew = 0.5 * (skew - skew.T) / np.sqrt(d)
    a = -np.eye(d) + skew + 0.1 * rng.normal(size=(d, d)) / np.sqrt(d)
    b = rng.normal(size=(d, k)) / np.sqrt(d)
    gain = 0.3 * rng.normal(size=(k, d)) / np.sqrt(d)
    sigma = 0.3 * np.eye(d) + 0.3 * np.tril(rng.normal(size=(d, d))) / np.sqrt(d)
    return LinearQuadraticProblem(a, b, gain, sigma, 0.05 * np.eye(k), np.eye(d), np.eye(k), 1.0)


def stationary_states(lq: LinearQuadraticProblem, m: int, seed: int) -> np.ndarray:
    """m states from the policy's stationary law N(0, Σ)."""
    chol = np.linalg.cholesky(lq.stationary_cov())
    return np.random.default_rng(seed).normal(size=(m, lq.dim)) @ chol.T


def relative_l2(v, exact) -> float:
    return value_errors(v, exact)["relative"]


# ----------------------------------------------------------------------------- features

def test_monomial_features_are_the_identify_monomials():
    # the factor form must evaluate exactly the monomials of monomial_exponents, in the same order
    phi = monomial_features(4, 3)
    e = monomial_exponents(4, 3)
    assert np.array_equal(phi.exponents, e) and phi.count == feature_count(4, 3) == len(e)
    s = np.random.default_rng(0).normal(size=(7, 4))
    want = np.prod(s[:, None, :] ** e[None], axis=2)
    got = np.asarray(jax.vmap(phi)(jnp.asarray(s)))
    np.testing.assert_allclose(got, want, rtol=1e-13)


def test_feature_rows_match_the_generator_of_hjb_toolkit():
    # (γ − L)V_θ − ρ̄ from the design (jets along chol D) equals hjb_toolkit.operators.residual
    # (full jax.hessian) for a random θ, on a problem with state-dependent full D (statediff2d).
    prob = problems.get("statediff2d")
    s = prob.domain.sample(np.random.default_rng(1), 50)
    sol = solve_features(prob, s, 3, wall_points_count=0)
    theta = np.random.default_rng(2).normal(size=sol.coef.shape)
    v = sol.features
    fn = lambda x: jnp.dot(v(x), jnp.asarray(theta))  # noqa: E731
    want = residual(prob, fn, s)
    got = hjb_residual(prob, fn, s)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def test_quadratic_features_reproduce_the_lq_closed_form_at_d50():
    # V^π = sᵀPs + c lies in the span of the quadratics: the least-squares residual is 0 and θ is
    # the closed form up to round-off (measured ≈ 2e-15; 1e-8 is the bar).
    lq = random_lq(50, seed=0)
    prob = lq.to_fixed_policy(RealSpace(50))
    p = feature_count(50, 2)
    sol = solve_features(prob, stationary_states(lq, 3 * p // 2, seed=1), 2)
    assert sol.rank == p and sol.n_wall == 0
    held_out = stationary_states(lq, 2000, seed=2)
    assert relative_l2(sol(held_out), lq.value(held_out)) < 1e-8


def test_a_design_too_big_for_memory_is_refused_before_allocating():
    # d = 50, degree 4: p = 316,251 features; with 10⁶ rows that is terabytes. The refusal is one
    # line naming degree and the largest degree that fits.
    with pytest.raises(ValueError) as err:
        check_feature_design(1_000_000, 0, 50, 4, max_bytes=16e9)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("degree=4") and "largest degree that fits with these states is 2" in msg
    with pytest.raises(ValueError, match="states: degree 2 in d=50 has p=1326 features"):
        check_feature_design(100, 0, 50, 2)
    # the solver refuses through the same check (budget via the environment, as studies.resources)
    lq = random_lq(10, seed=3)
    with pytest.raises(ValueError, match="^degree=2 .* largest degree that fits with these states is 1$"):
        solve_features(lq.to_fixed_policy(RealSpace(10)), stationary_states(lq, 2000, 0), 2, max_bytes=2 * 8 * 2000 * 40)


# ----------------------------------------------------------------------------- traces

def test_exact_trace_matches_the_full_hessian_and_hutchinson_is_unbiased():
    d = 12
    rng = np.random.default_rng(4)
    w = jnp.asarray(rng.normal(size=(d, d)))
    fn = lambda x: jnp.sum(jnp.tanh(w @ x) ** 2) + jnp.sin(x[0]) * x[1]  # noqa: E731
    s = jnp.asarray(rng.normal(size=d))
    sigma = jnp.asarray(np.tril(rng.normal(size=(d, d))) + 2 * np.eye(d))
    want = 0.5 * jnp.sum((sigma @ sigma.T) * jax.hessian(fn)(s))
    _, exact = exact_half_trace(fn, s, sigma)
    assert abs(float(exact - want)) < 1e-10 * abs(float(want))
    # 4000 independent estimates: their mean lies within 4 standard errors of the exact trace
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    est = np.asarray(jax.vmap(lambda k: hutchinson_half_trace(fn, s, sigma, k, 2)[1])(keys))
    assert abs(est.mean() - float(want)) < 4 * est.std() / np.sqrt(est.size)
    assert est.std() > 0  # a Hutchinson estimate is random (the test would be vacuous otherwise)


def test_wall_points_lie_on_the_walls_with_outer_normals():
    box = problems.get("statediff2d").domain
    b, n = (np.asarray(a) for a in wall_points(box, jax.random.PRNGKey(0), 500))
    axis = np.argmax(np.abs(n), axis=1)
    on = np.where(n[np.arange(500), axis] > 0, box.upper[axis], box.lower[axis])
    assert np.allclose(b[np.arange(500), axis], on) and box.contains(b).all()
    assert np.allclose(np.abs(n).sum(axis=1), 1.0)


# ----------------------------------------------------------------------------- networks

def _fem_check(name: str, cells: int, **kw) -> float:
    prob = problems.get(name)
    box = prob.domain
    states = box.sample(np.random.default_rng(0), 2048)
    sol = solve_network(prob, states, key=jax.random.PRNGKey(0), **kw)
    fem = solve_fem(prob, cells, order=2)
    test = box.sample(np.random.default_rng(7), 4000)
    return relative_l2(sol(test), fem(test))


def test_network_matches_fem_in_1d_with_neumann_walls():
    # doublewell1d on its box [-2, 2], states uniform, the Neumann penalty on the walls. FEM P2 with
    # 200 cells is exact to ≈ 1e-7 here (pde_solvers tests), so the error is the network's.
    assert _fem_check("doublewell1d", 200) < 1e-2


def test_network_matches_fem_in_2d_with_state_dependent_diffusion():
    # statediff2d: full state-dependent D (chol D per state in the trace), div D ≠ 0, walls.
    assert _fem_check("statediff2d", 48) < 1e-2


def test_network_matches_the_lq_closed_form_at_d10_and_is_deterministic():
    lq = random_lq(10, seed=5)
    prob = lq.to_fixed_policy(RealSpace(10))
    states = stationary_states(lq, 4096, seed=0)
    kw = dict(key=jax.random.PRNGKey(1))
    sol = solve_network(prob, states, **kw)
    held_out = stationary_states(lq, 2000, seed=9)
    assert relative_l2(sol(held_out), lq.value(held_out)) < 1e-2
    again = solve_network(prob, states, steps=250, lbfgs_steps=0, **kw)
    first = solve_network(prob, states, steps=250, lbfgs_steps=0, **kw)
    np.testing.assert_array_equal(again(held_out), first(held_out))
