"""hjb_toolkit.identify in d dimensions: the linear-Gaussian class with its closed form, the memory
check of the polynomial class, the neural drift class; and the learned simulator's error parts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import RealSpace, highdim, problems
from hjb_toolkit.errors import value_errors
from hjb_toolkit.identify import (fit_drift_diffusion, fit_linear_gaussian, fit_neural_drift, linear_gaussian_lq,
                                  n_monomials, polynomial_fit_bytes)
from hjb_toolkit.simulate import Transitions, learned_simulator_value, simulate

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def lq10_data():
    """300 stationary paths of 2000 steps (Δt = 0.05) of lq:d=10 with sampled actions, as 3 seeds of
    100 paths (one compilation)."""
    sp = problems.spec("lq:d=10")
    tr = simulate(sp.sde, 0.05, 300, 2000, seed=0, policy=sp.policy, domain=RealSpace(10),
                  initial_states=sp.sample_states(300, 1000), dtype=jnp.float64)
    return sp, tr


def _part(tr: Transitions, paths: slice, steps: int) -> Transitions:
    return Transitions(obs=tr.obs[paths, :steps], action=tr.action[paths, :steps], reward=tr.reward[paths, :steps],
                       next_obs=tr.next_obs[paths, :steps], reflected=tr.reflected[paths, :steps], dt=tr.dt)


def test_linear_gaussian_class_recovers_the_lq_system(lq10_data):
    sp, tr = lq10_data
    model = fit_linear_gaussian(tr)
    n, k = 10, 5
    assert model.drift_coef.shape == (n + k, n) and model.diffusion_coef.shape == (1, n * (n + 1) // 2)
    a_b = np.hstack([sp.lq.A, sp.lq.B])
    z = (model.drift_coef.T - a_b) / model.drift_se.T
    # Euler data: the estimator is unbiased, so the standardised errors are ≈ N(0, 1): 150 of them,
    # all within 4.5 (P(max > 4.5) ≈ 150·6.8e-6 = 1e-3) and their RMS within [0.7, 1.3]
    assert np.abs(z).max() < 4.5 and 0.7 < np.sqrt(np.mean(z ** 2)) < 1.3, (np.abs(z).max(), np.sqrt(np.mean(z ** 2)))
    iu, ju = np.triu_indices(n)
    zd = (model.diffusion_coef[0] - sp.lq.diffusion_matrix[iu, ju]) / model.diffusion_se[0]
    assert np.abs(zd).max() < 4.5 and 0.7 < np.sqrt(np.mean(zd ** 2)) < 1.3


def test_model_based_closed_form_error_falls_with_n_at_d10(lq10_data):
    """The fitted linear-Gaussian model as an LQ problem (closed form) against the true V^π on 500
    held-out stationary states, N = 2·10³, 2·10⁴, 2·10⁵ transitions, 3 seeds (disjoint paths).
    Expected rate N^{-1/2} (parametric); measured mean errors 0.050, 0.0094, 0.0028 (a slope of
    −0.63 in log-log), asserted: every seed improves from the smallest to the largest N, the mean
    falls at each step, and the slope lies in [−0.9, −0.35]."""
    sp, tr = lq10_data
    test = sp.sample_states(500, 99)
    exact = sp.lq.value(test)
    ns = (2_000, 20_000, 200_000)
    errors = np.empty((3, len(ns)))
    for seed in range(3):
        for j, n_rows in enumerate(ns):
            part = _part(tr, slice(100 * seed, 100 * (seed + 1)), n_rows // 100)
            fitted = linear_gaussian_lq(fit_linear_gaussian(part, standard_errors=False), sp.lq)
            errors[seed, j] = value_errors(fitted.value(test), exact)["relative"]
    assert np.all(errors[:, -1] < errors[:, 0]), errors
    mean = errors.mean(axis=0)
    assert np.all(np.diff(mean) < 0), mean
    slope = np.polyfit(np.log(ns), np.log(mean), 1)[0]
    assert -0.9 < slope < -0.35, (slope, mean)


def test_states_only_fit_is_the_closed_loop(lq10_data):
    sp, tr = lq10_data
    model = fit_linear_gaussian(_part(tr, slice(0, 100), 2000), use_actions=False)
    lq_hat = linear_gaussian_lq(model, sp.lq)
    assert model.action_dim == 0
    # Â_cl from 2·10⁵ rows: entries within a few standard errors (≈ 0.03 here) of A − BK
    assert np.abs(lq_hat.closed_loop - sp.lq.closed_loop).max() < 0.15
    test = sp.sample_states(200, 5)
    assert value_errors(lq_hat.value(test), sp.lq.value(test))["relative"] < 0.02


def test_polynomial_class_checks_memory_before_allocating():
    from hjb_toolkit.identify import check_polynomial_memory

    # d = 50 state + 25 action variables, degree 3: C(78, 3) = 76076 monomials per coefficient
    assert n_monomials(75, 3) == 76076
    assert polynomial_fit_bytes(10 ** 5, 100, 50, 25, 3) > 10 ** 12
    with pytest.raises(ValueError, match=r"^degree=3 in 75 variables .* the largest degree that fits is \d$") as info:
        check_polynomial_memory(10 ** 4, 100, 50, 25, 3)
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="no degree fits at 100000000 rows"):
        check_polynomial_memory(10 ** 8, 100, 50, 25, 2)
    # a real call is refused before the design is built: 4·10⁴ rows at degree 6 in 75 variables
    big = np.zeros((1, 40_000, 50))
    fake = Transitions(obs=big, action=np.zeros((1, 40_000, 25)), reward=np.zeros((1, 40_000)), next_obs=big,
                       reflected=np.zeros((1, 40_000), bool), dt=0.01)
    with pytest.raises(ValueError, match="degree=6"):
        fit_drift_diffusion(fake, degree=6)


def test_polynomial_fit_runs_in_high_dimension():
    """Degree 2 in d = 6 (no actions) on lq:d=6 data: the check grid no longer needs 2^d·… points,
    and the drift, in the class, is recovered: relative error below 0.1 at 2·10⁵ rows (the
    statistical error: 0.12 measured at 4·10⁴ rows, so ≈ 0.055 expected here)."""
    sp = problems.spec("lq:d=6")
    problem = sp.make()
    tr = simulate(problem, 0.05, 100, 2000, seed=1, initial_states=sp.sample_states(100, 2), dtype=jnp.float64)
    model = fit_drift_diffusion(tr, degree=2, use_actions=False)
    x = sp.sample_states(300, 3)
    err = np.linalg.norm(model.drift(x) - x @ sp.lq.closed_loop.T) / np.linalg.norm(x @ sp.lq.closed_loop.T)
    assert err < 0.1, err


def _rotated_wells(d: int, seed: int = 0):
    """d rotated double wells (all factors "well"): a nonlinear drift in every coordinate of s and a
    constant D = 0.49 I."""
    return highdim.SeparableProblem(dim=d, seed=seed, discount_rate=1.0, factors=("well",) * d,
                                    rotation=highdim.haar_orthogonal(d, seed))


def test_neural_drift_recovers_a_nonlinear_drift_in_d3():
    """An MLP drift on 2·10⁵ transitions (Δt = 0.1) of 3 rotated double wells: the relative L² error
    of μ̂ on held-out stationary states is below 0.25, and below a third of the best linear fit's.

    Why 0.25: the targets Δs/Δt carry noise of size √(D/Δt) ≈ 2.2 per coordinate against an RMS
    drift of 0.66, so the fit is noise-limited: measured 0.14 (2000 steps, batch 4096) and 0.18
    (1500, 2048); the cubic polynomial class, which contains this drift, reaches 0.03 on the same
    data and the linear class 0.79. The constant D̂ is within 5 % of 0.49 I."""
    sep = _rotated_wells(3)
    problem = sep.to_fixed_policy()
    tr = simulate(problem, 0.1, 200, 1000, seed=4, initial_states=sep.stationary_states(200, 1), dtype=jnp.float64)
    model = fit_neural_drift(tr, steps=2000, batch=2048, seed=0)
    x = sep.stationary_states(2000, 7)
    true = np.asarray(jax.vmap(problem.drift)(jnp.asarray(x)))
    err = np.linalg.norm(np.asarray(model.drift(jnp.asarray(x))) - true) / np.linalg.norm(true)
    linear = fit_drift_diffusion(tr, degree=1, use_actions=False)
    linear_err = np.linalg.norm(linear.drift(x) - true) / np.linalg.norm(true)
    assert err < 0.25 and err < linear_err / 3, (err, linear_err)
    np.testing.assert_allclose(model.diffusion_const, 0.49 * np.eye(3), atol=0.05 * 0.49)


def test_neural_cholesky_diffusion_follows_a_state_dependent_d():
    """The MLP Cholesky factor on sepwell:d=2 (D(s) = Q diag(0.49, 0.5 + 0.25 sin 2y₂) Qᵀ): relative
    Frobenius error of D̂ below 0.15 on held-out states, and clearly better than the best constant
    (whose error is the spread of D, ≈ 0.3)."""
    sp = problems.spec("sepwell:d=2")
    problem = sp.make()
    tr = simulate(problem, 0.05, 100, 1000, seed=2, initial_states=sp.sample_states(100, 1), dtype=jnp.float64)
    model = fit_neural_drift(tr, diffusion="mlp", steps=1500, batch=2048, seed=1)
    x = sp.sample_states(2000, 8)
    true = np.asarray(jax.vmap(problem.diffusion)(jnp.asarray(x)))
    got = np.asarray(model.diffusion(jnp.asarray(x)))
    err = np.linalg.norm(got - true) / np.linalg.norm(true)
    const_err = np.linalg.norm(true - true.mean(axis=0)) / np.linalg.norm(true)
    assert err < 0.15 and err < 0.6 * const_err, (err, const_err)
    fitted = model.fixed_policy_problem(problem.reward_rate, 1.0, RealSpace(2))
    assert fitted.dim == 2


def test_learned_simulator_reports_its_error_parts():
    """The learned simulator on a fitted lq:d=5 (linear-Gaussian class): the model part measured on
    common random numbers matches the closed-form difference of the two models within 4 paired
    standard errors, the Monte-Carlo part is √(mean se²)/‖V‖, and the time-step part is positive."""
    sp = problems.spec("lq:d=5")
    problem = sp.make()
    tr = simulate(problem, 0.05, 20, 200, seed=1, initial_states=sp.sample_states(20, 2), dtype=jnp.float64)
    lq_hat = linear_gaussian_lq(fit_linear_gaussian(tr), sp.lq)
    fitted = lq_hat.to_fixed_policy(RealSpace(5))
    x = sp.sample_states(4, 3)
    exact = sp.lq.value(x)
    out = learned_simulator_value(fitted, x, n_rollouts=500, horizon=8.0, dt=0.05, seed=0, truth=problem,
                                  exact=exact)
    scale = np.sqrt(np.mean(exact ** 2))
    closed_form_model = np.sqrt(np.mean((lq_hat.value(x) - exact) ** 2)) / scale
    assert abs(out["model"] - closed_form_model) < 4 * out["model_se"] + 0.01 * closed_form_model, (out, closed_form_model)
    assert np.isclose(out["mc"], np.sqrt(np.mean(out["se"] ** 2)) / scale)
    assert out["time_step"] > 0 and out["total"] > 0
