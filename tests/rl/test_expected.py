"""rl.expected: the exact expected semi-gradient Aθ − b of the real losses, checked three ways —
against a Monte-Carlo average of the same gradients on simulated successors, against closed-form
fixed points on a whole-space Ornstein–Uhlenbeck process, and against normal equations solved on
simulated transitions (written out here independently of rl.losses)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, FixedPolicyProblem, RealSpace, problems
from hjb_toolkit.simulate import simulate
from rl import expected as E
from rl import losses as L
from rl.evaluation import FitConfig



@pytest.fixture(autouse=True)
def _float64():
    """Ground truth in float64 for this module's tests only (a global switch would turn the rest of
    the session's float32 RL programs into float64 ones)."""
    with jax.enable_x64(True):
        yield


def ou_whole_space(alpha: float, sigma2: float, w: float, k: float, gamma: float) -> FixedPolicyProblem:
    """ds = αs dt + σ dB on R, ρ̄ = −(w s² + k): V^π = P s² + c, P = w/(2α − γ), c = (σ²P − k)/γ."""
    return FixedPolicyProblem(RealSpace(1), drift=lambda s: alpha * s,
                              diffusion=lambda s: jnp.full((1, 1), sigma2) + 0.0 * s[0],
                              reward_rate=lambda s: -(w * s[0] ** 2 + k), discount_rate=gamma, name="ou-R")


def _beta(name):
    return 0.5 if L.LOSSES[name].takes_beta else None


def _ou1d_near_the_walls():
    """ou1d on its box at a coarse Δt = 0.1, cubic features, and ν = 12 equal point masses spread to
    0.02 from each wall, so reflection matters: ``(problem, dt, features, points, states)``."""
    problem = problems.get("ou1d")
    lo, hi = problem.domain.lower[0], problem.domain.upper[0]
    points = np.linspace(lo + 0.02, hi - 0.02, 12)[:, None]
    states = E.StateDistribution(points, np.ones(len(points)))
    return problem, 0.1, E.polynomial_features(problem.domain, 3), points, states


# --- a local stand-in of the lagged-instrument loss (needs="previous"), for the "previous" path only -------

def iv_dtd_standin(value_fn, params, batch, *, discount):
    """sg(δ_t)·z_t: δ_t = r + ∇V̄·Δs_t + ½Δs_tᵀH̄Δs_t + log(γ_d)V̄(s_t), z_t the same expression on
    Δs_{t−1} = s_t − s_{t−1} (DESIGN.md §4.1). A TEST stand-in until iv-dtd lands in rl.losses."""
    s, ds = batch["obs"], batch["next_obs"] - batch["obs"]
    v = jax.vmap(value_fn, in_axes=(None, 0))(params, s)
    delta = batch["reward"] + L.dtd_prediction(value_fn, params, s, ds) + jnp.log(discount) * v
    z = L.dtd_prediction(value_fn, params, s, s - batch["prev_obs"]) + jnp.log(discount) * v
    mask = batch["successor"] * batch["prev_successor"]
    return jnp.sum(mask * jax.lax.stop_gradient(delta) * z) / jnp.maximum(jnp.sum(mask), 1.0), {}


IV_STANDIN = L.LossSpec("iv-dtd-standin", lambda beta: iv_dtd_standin, False, "previous", False, "test stand-in")


# --- A and b against Monte Carlo -----------------------------------------------------------------

def _mc_gradient(problem, loss_fn, theta, features, batch, dt):
    """The real loss's gradient on the whole batch, and the standard error from its rows."""
    discount = math.exp(-problem.discount_rate * dt)
    value_fn = lambda th, s: jnp.dot(th, features.fn(s))  # noqa: E731
    grad = lambda b: jax.grad(lambda th: loss_fn(value_fn, th, b, discount=discount)[0])(theta)  # noqa: E731
    full = grad(batch)
    rows = jax.vmap(lambda row: grad(jax.tree.map(lambda x: x[None], row)))(batch)
    return np.asarray(full), np.asarray(rows.std(axis=0)) / math.sqrt(rows.shape[0])


def _simulated_batch(problem, points, dt, n_succ, seed, needs):
    """Successors from the simulator itself (hjb_toolkit.simulate, float64), ν = equal weights on points."""
    s0 = np.repeat(points, n_succ, axis=0)
    tr = simulate(problem, dt, s0.shape[0], 2 if needs == "previous" else 1, seed=seed, initial_states=s0,
                  dtype=jnp.float64)
    b = tr.as_batch() if needs != "previous" else None
    if needs == "previous":
        obs, nxt = np.asarray(tr.obs[:, 1]), np.asarray(tr.next_obs[:, 1])
        b = {"prev_obs": np.asarray(tr.obs[:, 0]), "obs": obs, "next_obs": nxt, "reward": np.asarray(tr.reward[:, 1]),
             "terminal": np.zeros(len(obs)), "successor": np.ones(len(obs)), "prev_successor": np.ones(len(obs))}
    b = {k: jnp.asarray(v) for k, v in b.items() if k != "action"}
    return b


@pytest.mark.parametrize("loss", ["td", "naive-dtd", "dtd", "beta-dtd", IV_STANDIN])
def test_expected_gradient_matches_monte_carlo_through_the_walls(loss):
    problem, dt, features, points, states = _ou1d_near_the_walls()
    name = loss if isinstance(loss, str) else loss.name
    beta = _beta(loss) if isinstance(loss, str) else None
    A, b, _ = E.expected_system(problem, loss, dt, features, states, beta=beta)
    loss_fn = L.get(loss, beta) if isinstance(loss, str) else loss.build(None)
    needs = L.LOSSES[loss].needs if isinstance(loss, str) else loss.needs
    theta = np.random.default_rng(3).standard_normal(features.size)
    batch = _simulated_batch(problem, points, dt, 4000, seed=7, needs=needs)
    mc, se = _mc_gradient(problem, loss_fn, jnp.asarray(theta), features, batch, dt)
    exact = A @ theta - b
    # 5 standard errors per component (48k rows; the rows are independent given ν).
    assert np.all(np.abs(mc - exact) <= 5.0 * se + 1e-12), (name, mc, exact, se)


def test_gradient_is_affine_so_any_theta_agrees():
    # A and b are read off g(0) and g(e_j); g at any other θ (all rows, weighted) must equal Aθ − b.
    problem = problems.get("statediff1d")
    dt = 0.05
    features = E.polynomial_features(problem.domain, 4)
    states = E.StateDistribution(np.linspace(-0.9, 0.9, 7)[:, None], np.arange(1.0, 8.0))
    A, b, _ = E.expected_system(problem, "beta-dtd", dt, features, states, beta=0.3)
    rows, w = E.build_rows(problem, "transition", states, dt)
    loss_fn = L.get("beta-dtd", 0.3)
    theta = jnp.asarray(np.random.default_rng(0).standard_normal(features.size))
    value_fn = lambda th, s: jnp.dot(th, features.fn(s))  # noqa: E731
    discount = math.exp(-problem.discount_rate * dt)
    row_grad = lambda row: jax.grad(  # noqa: E731
        lambda th: loss_fn(value_fn, th, jax.tree.map(lambda x: x[None], row), discount=discount)[0])(theta)
    g = np.asarray(w @ jax.vmap(row_grad)({k: jnp.asarray(v) for k, v in rows.items()}))
    np.testing.assert_allclose(g, A @ np.asarray(theta) - b, rtol=1e-9, atol=1e-12 * np.abs(g).max())


# --- closed forms on the whole-space OU process ---------------------------------------------------

ALPHA, SIGMA2, W, K, GAMMA = -1.0, 0.5, 1.25, 0.25, 1.0


def _quadratic(r):
    """(a, c) of the fitted V = a s² + (linear) + c, read from values (basis-independent)."""
    s = np.array([[-1.0], [0.0], [1.0]])
    v = r.value(s)
    return 0.5 * (v[0] + v[2]) - v[1], v[1]


@pytest.mark.parametrize("dt", [0.1, 0.01])
def test_td_fixed_point_is_the_discrete_chains_value(dt):
    problem = ou_whole_space(ALPHA, SIGMA2, W, K, GAMMA)
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 21)[:, None], np.ones(21))
    r = E.analyse(problem, "td", dt, E.polynomial_features(RealSpace(1), 2), states=states)
    gd = math.exp(-GAMMA * dt)
    # V = r + γ_d E V(s′), E s′² = (1 + αΔt)² s² + σ²Δt: the issue's formula, checked.
    a = -W * dt / (1.0 - gd * (1.0 + ALPHA * dt) ** 2)
    c = (gd * a * SIGMA2 * dt - K * dt) / (1.0 - gd)
    np.testing.assert_allclose(_quadratic(r), (a, c), rtol=1e-10)
    assert r.null_dim == 0 and r.stable


@pytest.mark.parametrize("dt", [0.1, 0.01])
def test_naive_dtd_fixed_point_closed_form(dt):
    problem = ou_whole_space(ALPHA, SIGMA2, W, K, GAMMA)
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 21)[:, None], np.ones(21))
    r = E.analyse(problem, "naive-dtd", dt, E.polynomial_features(RealSpace(1), 2), states=states)
    # γΔt V = r + V′Δs + ½V″Δs² in expectation, E Δs² = α²s²Δt² + σ²Δt: a(γ − 2α − α²Δt) = −w exactly.
    P = W / (2 * ALPHA - GAMMA)
    a = -W / (GAMMA - 2 * ALPHA - ALPHA**2 * dt)
    c = (SIGMA2 * a - K) / GAMMA
    np.testing.assert_allclose(_quadratic(r), (a, c), rtol=1e-10)
    # The issue's a = P(1 − α²Δt/(2α − γ)) is the first-order expansion of a = P/(1 + α²Δt/(2α − γ)):
    # off by P x²/(1 + x), x = α²Δt/(2α − γ) — O(Δt²), resolved here at Δt = 0.1.
    x = ALPHA**2 * dt / (2 * ALPHA - GAMMA)
    issue = P * (1.0 - x)
    assert abs(issue - a) == pytest.approx(abs(P) * x * x / (1 + x), rel=1e-6)
    if dt == 0.1:
        assert abs(issue - a) > 1e-4


def test_dtd_has_the_constant_as_null_space_and_a_flat_bias():
    problem = ou_whole_space(ALPHA, SIGMA2, W, K, GAMMA)
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 21)[:, None], np.ones(21))
    exact = lambda p: (W / (2 * ALPHA - GAMMA)) * p[:, 0] ** 2 + (SIGMA2 * W / (2 * ALPHA - GAMMA) - K) / GAMMA  # noqa: E731
    P = W / (2 * ALPHA - GAMMA)
    rs = {dt: E.analyse(problem, "dtd", dt, E.polynomial_features(RealSpace(1), 2), states=states, exact=exact,
                        exact_grad=lambda p: 2.0 * P * p)
          for dt in (0.1, 0.01, 0.001)}
    for r in rs.values():
        assert r.null_dim == 1
        assert r.null_constness[0] < 1e-8  # what no gradient moves is the constant function
        assert r.residual < 1e-10
    # The Dirichlet term ½Δt E|σ∇V|² dominates as Δt → 0 (DESIGN.md §4.1): the shape error grows to 1.
    centred = [rs[dt].errors["centred"] for dt in (0.1, 0.01, 0.001)]
    assert centred[0] < centred[1] < centred[2] and centred[2] > 0.9
    assert rs[0.001].errors["h1"] > 0.9  # and so does the gradient error: dTD does not learn ∇V here


def test_previous_path_standin_is_nearly_unbiased():
    # The lagged instrument keeps the noise out of the gradient: its fixed point tends to V^π.
    problem = ou_whole_space(ALPHA, SIGMA2, W, K, GAMMA)
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 21)[:, None], np.ones(21))
    P = W / (2 * ALPHA - GAMMA)
    exact = lambda p: P * p[:, 0] ** 2 + (SIGMA2 * P - K) / GAMMA  # noqa: E731
    errs = [E.analyse(problem, IV_STANDIN, dt, E.polynomial_features(RealSpace(1), 2), states=states,
                      exact=exact).errors["relative"] for dt in (0.1, 0.01)]
    assert errs[1] < errs[0] and errs[1] < 2e-2


# --- the fixed point against normal equations on simulated transitions ----------------------------

def _normal_equations(loss, problem, features, batch, dt):
    """LSTD (TD) and its naive-dTD analogue, written out from Table 1 independently of rl.losses."""
    s, s1, r = (np.asarray(batch[k]) for k in ("obs", "next_obs", "reward"))
    gd = math.exp(-problem.discount_rate * dt)
    phi, phi1 = features(s), features(s1)
    if loss == "td":
        return np.linalg.solve(phi.T @ (phi - gd * phi1), phi.T @ r)
    ds = s1 - s
    with jax.enable_x64(True):
        jac = jax.vmap(jax.jacfwd(features.fn))(jnp.asarray(s))  # (B, p, n)
        hess = jax.vmap(jax.hessian(features.fn))(jnp.asarray(s))  # (B, p, n, n)
    taylor = np.einsum("bpn,bn->bp", jac, ds) + 0.5 * np.einsum("bpnm,bn,bm->bp", hess, ds, ds)
    gdt = -math.log(gd)
    return np.linalg.solve(phi.T @ (gdt * phi - taylor), phi.T @ r)


@pytest.mark.parametrize("loss", ["td", "naive-dtd"])
def test_fixed_point_matches_normal_equations_on_simulated_transitions(loss):
    problem = problems.get("ou1d")
    dt = 0.05
    features = E.polynomial_features(problem.domain, 4)
    states = E.fit_states(problem, dt, max_points=60)
    r = E.analyse(problem, loss, dt, features, states=states)
    v_exp = r.value(states.points)
    v_ne = np.array([features(states.points) @ _normal_equations(
        loss, problem, features, _simulated_batch(problem, states.points, dt, 3000, seed=seed, needs="transition"), dt)
        for seed in range(4)])
    # Each solve uses 180k simulated successors; its sampling error (≈ 5e-3 relative, measured) is
    # estimated from the 4 seeds, and the quadrature answer must lie within 3 standard errors of
    # their mean.
    se = np.linalg.norm(v_ne.std(axis=0, ddof=1)) / 2.0
    assert se / np.linalg.norm(v_exp) < 1e-2
    assert np.linalg.norm(v_ne.mean(axis=0) - v_exp) < 3.0 * se


# --- reports and bad input ---------------------------------------------------------------------

def test_default_states_are_fit_values_and_the_report_is_complete():
    problem = problems.get("ou1d")
    lq = problems.spec("ou1d").lq
    r = E.analyse(problem, "td", 0.01, E.polynomial_features(problem.domain, 4), exact=lq.value)
    assert "fit_value states" in r.states.source and r.states.points.shape == (2000, 1)
    s = r.summary()
    for key in ("rate", "eta_max", "contraction", "null_dim", "error_relative", "error_centred", "stable"):
        assert key in s
    assert r.stable and r.eta_max > 0 and 0 < r.contraction
    assert np.all(problem.domain.contains(r.states.points))
    assert r.errors["relative"] < 0.05  # TD learns the level (DESIGN.md §4.1), up to walls and O(Δt)


def test_thinned_states_are_a_sample_of_every_time_not_of_a_few():
    # fit_value's rows are path-major; thinning by a stride that divides the steps per path kept
    # the same times of every path (1000 × 100 states to 1000: only the uniform initial states).
    problem = problems.get("ou1d")
    config = FitConfig(n_paths=20, n_steps=100)
    full = E.fit_states(problem, 0.05, config=config, max_points=10**6).points[:, 0]
    thin = E.fit_states(problem, 0.05, config=config, max_points=200).points[:, 0]
    assert full.shape == (2000,) and thin.shape == (200,)
    where = {x: i for i, x in enumerate(full)}
    times = np.array([where[x] % config.n_steps for x in thin])  # every kept state is one of fit_value's
    assert len(set(times.tolist())) > 60  # a stride of 10 would keep 10 times
    assert np.mean(times == 0) < 0.05  # 1 % expected; the stride kept 10 % at t = 0
    assert abs(times.mean() - 49.5) < 4 * 29 / np.sqrt(200)  # uniform over 0..99: sd 29
    np.testing.assert_array_equal(E.thinned_indices(5, 10), np.arange(5))
    picked = E.thinned_indices(1000, 10, seed=1)
    assert len(set(picked.tolist())) == 10 and np.all(np.diff(picked) > 0)
    np.testing.assert_array_equal(picked, E.thinned_indices(1000, 10, seed=1))


def test_largest_stable_step():
    assert E.largest_stable_step([1.0, 2.0]) == pytest.approx(1.0)
    assert E.largest_stable_step([1.0 + 1.0j]) == pytest.approx(1.0)
    assert E.largest_stable_step([-1.0, 2.0]) == 0.0


def test_bad_input_names_the_parameter():
    problem = problems.get("ou1d")
    features = E.polynomial_features(problem.domain, 2)
    states = E.StateDistribution(np.zeros((1, 1)), np.ones(1))
    with pytest.raises(ValueError, match="valid names"):
        E.expected_system(problem, "nope", 0.1, features, states)
    with pytest.raises(ValueError, match="dt"):
        E.expected_system(problem, "td", 0.0, features, states)
    with pytest.raises(ValueError, match="beta"):
        E.expected_system(problem, "beta-dtd", 0.1, features, states)
    with pytest.raises(ValueError, match="degree"):
        E.polynomial_features(problem.domain, 0)
    with pytest.raises(ValueError, match="features"):
        E.expected_system(problem, "td", 0.1, E.polynomial_features(Box([0, 0], [1, 1]), 2), states)
    with pytest.raises(ValueError, match="weights"):
        E.StateDistribution(np.zeros((2, 1)), np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="nodes_per_axis"):
        E.expected_system(problem, "td", 0.1, E.polynomial_features(problem.domain, 2), states, nodes_per_axis=0)


def oracle_standin(value_fn, params, batch, *, discount):
    """γΔt·V(s) → r + ∇V̄·μ̄Δt + ½ DΔt:∇²V̄ from the batch's ``drift`` and ``diffusion`` keys (a TEST
    stand-in for a needs="model" loss)."""
    s = batch["obs"]
    v = jax.vmap(value_fn, in_axes=(None, 0))(params, s)
    grad = jax.vmap(jax.grad(value_fn, argnums=1), in_axes=(None, 0))(params, s)
    hess = jax.vmap(jax.hessian(value_fn, argnums=1), in_axes=(None, 0))(params, s)
    target = batch["reward"] + jnp.sum(grad * batch["drift"], -1) + 0.5 * jnp.einsum("bij,bij->b", batch["diffusion"], hess)
    err = -jnp.log(discount) * v - jax.lax.stop_gradient(target)
    return jnp.mean(err**2), {}


ORACLE_STANDIN = L.LossSpec("oracle-standin", lambda beta: oracle_standin, False, "model", False, "test stand-in")


@pytest.mark.parametrize("dt", [0.3, 0.01])
def test_model_keys_give_the_exact_value_to_an_oracle(dt):
    # With μ̄Δt and DΔt from the batch ("model" keys), γΔtV = ρ̄Δt + Δt·LV holds at V^π for any Δt.
    problem = ou_whole_space(ALPHA, SIGMA2, W, K, GAMMA)
    states = E.StateDistribution(np.linspace(-2.0, 2.0, 21)[:, None], np.ones(21))
    r = E.analyse(problem, ORACLE_STANDIN, dt, E.polynomial_features(RealSpace(1), 2), states=states)
    P = W / (2 * ALPHA - GAMMA)
    np.testing.assert_allclose(_quadratic(r), (P, (SIGMA2 * P - K) / GAMMA), rtol=1e-10)


# --- the least-squares solvers' systems (rl.least_squares): PhiBE-1 and PhiBE-2 ----------------------

@pytest.mark.parametrize("method", ["phibe1", "phibe2"])
def test_least_squares_system_matches_monte_carlo_through_the_walls(method):
    # Unmasked: with mask_reflected the integrand jumps where the increment crosses a wall, and on
    # point masses next to a wall Gauss–Hermite is off by ≈ 2 % (40/80/160 nodes disagree); over a
    # spread ν the jumps average out (tests/rl/test_least_squares.py checks the masked systems so).
    mask = False
    from rl import least_squares as LS

    problem, dt, features, points, states = _ou1d_near_the_walls()
    # 40 nodes: across a wall the reflected (and masked) integrand is only piecewise smooth, and the
    # default 10 nodes are off by up to 0.5 % in A θ − b for these states 0.02 from a wall (measured:
    # 10 → 40 → 80 nodes moves it by 7e-3, then 4e-4), which this many rows resolve
    A, b = E.least_squares_system(problem, method, dt, features, states, mask_reflected=mask, nodes_per_axis=40)
    theta = np.random.default_rng(3).standard_normal(features.size)
    # 8 independent batches of 2-step paths from every point (rows t = 0 only for phibe2, both for phibe1
    # would change ν: take t = 0 for both)
    g = []
    for seed in range(8):
        s0 = np.repeat(points, 1500, axis=0)
        tr = simulate(problem, dt, s0.shape[0], 2, seed=seed, initial_states=s0, dtype=jnp.float64)
        if method == "phibe1":
            tr = type(tr)(obs=tr.obs[:, :1], action=tr.action[:, :1], reward=tr.reward[:, :1],
                          next_obs=tr.next_obs[:, :1], reflected=tr.reflected[:, :1], dt=tr.dt)
        fit = LS.solve(method, tr, features, discount_rate=problem.discount_rate, mask_reflected=mask)
        g.append(fit.A @ theta - fit.b)
    g = np.array(g)
    se = g.std(axis=0, ddof=1) / math.sqrt(len(g))
    exact = A @ theta - b
    # 4 standard errors per component (8 batches of 18k rows)
    assert np.all(np.abs(g.mean(axis=0) - exact) <= 4.0 * se + 1e-12), (method, g.mean(axis=0), exact, se)


def test_phibe1_is_naive_dtds_system_rescaled():
    from rl import least_squares as LS  # noqa: F401  (the scaling is documented there)

    problem = problems.get("doublewell1d")
    dt = 0.05
    features = E.polynomial_features(problem.domain, 4)
    states = E.StateDistribution(np.linspace(-1.0, 1.0, 9)[:, None], np.ones(9))
    A, b = E.least_squares_system(problem, "phibe1", dt, features, states)
    An, bn, _ = E.expected_system(problem, "naive-dtd", dt, features, states)
    c = 2.0 * problem.discount_rate * dt * dt
    np.testing.assert_allclose(A * c, An, rtol=1e-12)
    np.testing.assert_allclose(b * c, bn, rtol=1e-12)
    # and it tends to the Galerkin matrix E_ν[φ(γφ − Lφ)ᵀ] as Δt → 0
    rows, w = E.build_rows(problem, "transition", states, 1e-4)
    phi = features(rows["obs"])
    s = jnp.asarray(rows["obs"])
    jac = np.asarray(jax.vmap(jax.jacfwd(features.fn))(s))[..., 0]
    hess = np.asarray(jax.vmap(jax.hessian(features.fn))(s))[..., 0, 0]
    mu = np.asarray(jax.vmap(problem.drift)(s))[:, :1]
    d = np.asarray(jax.vmap(problem.diffusion)(s))[:, 0, :1]
    galerkin = (w[:, None] * phi).T @ (problem.discount_rate * phi - mu * jac - 0.5 * d * hess)
    A_small, _ = E.least_squares_system(problem, "phibe1", 1e-4, features, states)
    np.testing.assert_allclose(A_small, galerkin, rtol=0, atol=2e-2 * np.abs(galerkin).max())
