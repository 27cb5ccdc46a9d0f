"""pde_solvers.meshfree: feature least squares and residual networks against closed forms and FEM."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, LinearQuadraticProblem, RealSpace, problems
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


def test_a_design_too_big_for_memory_is_refused_before_allocating(monkeypatch):
    # d = 50, degree 4: p = 316,251 features; with 10⁶ rows that is terabytes. Half of 16 GB allows
    # degree 1 (2 copies × 10⁶ × 51 × 8 B = 0.8 GB) but not degree 2 (p = 1326: 21 GB). The refusal
    # is one line naming degree and the largest degree that fits.
    with pytest.raises(ValueError) as err:
        check_feature_design(1_000_000, 0, 50, 4, max_bytes=16e9)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("degree=4") and "largest degree that fits with these states is 1" in msg
    with pytest.raises(ValueError, match="states: degree 2 in d=50 has p=1326 features"):
        check_feature_design(100, 0, 50, 2)
    # the solver refuses through the same check, here with the budget from the environment (as
    # studies.resources): 2 MB, half of it allowed; d = 10, 2000 states: degree 1 needs 0.37 MB,
    # degree 2 (p = 66) 2.1 MB.
    lq = random_lq(10, seed=3)
    monkeypatch.setenv("HJBTK_MEMORY_LIMIT", "2e6")
    with pytest.raises(ValueError, match="^degree=2 .* largest degree that fits with these states is 1$"):
        solve_features(lq.to_fixed_policy(RealSpace(10)), stationary_states(lq, 2000, 0), 2)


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
# Accuracy bars (the issue's): relative L² < 1e-2. Everything is seeded (numpy states, jax keys), so
# each test is one deterministic run; the values measured when these tests were written are quoted.

def test_network_matches_fem_in_1d_with_neumann_walls():
    # ou1d on its ±4-std box, states uniform there, the Neumann condition as a wall penalty; FEM P2
    # with 200 cells (exact to ≈ 1e-7 here) on the same box. Measured 7.4e-3 at the defaults.
    prob = problems.get("ou1d")
    box = prob.domain
    sol = solve_network(prob, box.sample(np.random.default_rng(0), 2048), key=jax.random.PRNGKey(0))
    assert sol.info["wall_points"] == 64
    test = box.sample(np.random.default_rng(7), 4000)
    assert relative_l2(sol(test), solve_fem(prob, 200, order=2)(test)) < 1e-2


def test_network_matches_fem_in_2d_where_the_walls_do_not_matter():
    # doublewell2d's drift (x − x³, −y) is confining on the whole plane: solve it there (RealSpace,
    # no walls) on states uniform in the registered box, and compare with FEM on a box 1 wider on
    # every side, on the inner 60 % of the registered box. The walls' effect there, FEM on the
    # registered box against the wider one, is measured (3.4e-4) and must stay well below the bar.
    prob = problems.get("doublewell2d")
    box = prob.domain
    wide = solve_fem(prob.replace(domain=Box(box.lower - 1.0, box.upper + 1.0)), 64, order=2)
    test = box.shrink(0.6).sample(np.random.default_rng(7), 4000)
    assert relative_l2(solve_fem(prob, 48, order=2)(test), wide(test)) < 1e-3
    whole = prob.replace(domain=RealSpace(2))
    sol = solve_network(whole, box.sample(np.random.default_rng(0), 2048), key=jax.random.PRNGKey(0))
    assert sol.info["wall_points"] == 0 and sol.trace == "exact"
    assert relative_l2(sol(test), wide(test)) < 1e-2  # measured 1.5e-3


def test_network_matches_the_lq_closed_form_at_d10():
    # a random stable LQ problem on R¹⁰, states from its stationary law; measured 1.3e-3 (without the
    # quadratic head, 3000 steps: 1.7e-2, which is why the head is the default).
    lq = random_lq(10, seed=5)
    prob = lq.to_fixed_policy(RealSpace(10))
    sol = solve_network(prob, stationary_states(lq, 4096, seed=0), key=jax.random.PRNGKey(0))
    held_out = stationary_states(lq, 2000, seed=9)
    assert relative_l2(sol(held_out), lq.value(held_out)) < 1e-2


def test_network_is_deterministic_by_key_and_reports_progress():
    prob = problems.get("ou1d")
    states = prob.domain.sample(np.random.default_rng(0), 256)
    seen = []
    kw = dict(hidden=(8,), steps=40, chunk=20, batch_size=64)
    a = solve_network(prob, states, key=jax.random.PRNGKey(3), callback=seen.append, **kw)
    b = solve_network(prob, states, key=jax.random.PRNGKey(3), **kw)
    c = solve_network(prob, states, key=jax.random.PRNGKey(4), **kw)
    x = prob.domain.sample(np.random.default_rng(1), 50)
    np.testing.assert_array_equal(a(x), b(x))
    assert not np.array_equal(a(x), c(x))
    assert [i["step"] for i in seen] == [20, 40] and all(np.isfinite(i["loss"]) for i in seen)


def test_bad_arguments_are_one_line_value_errors():
    prob = problems.get("ou1d")
    s = prob.domain.sample(np.random.default_rng(0), 16)
    for kw, name in ((dict(trace="hessian"), "trace"), (dict(activation="relu"), "activation"),
                     (dict(steps=-1), "steps"), (dict(hidden=()), "hidden")):
        with pytest.raises(ValueError, match=f"^{name} ") as err:
            solve_network(prob, s, key=jax.random.PRNGKey(0), **kw)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"^states must have shape \(m, 1\)"):
        solve_features(prob, np.zeros((5, 2)), 2)
