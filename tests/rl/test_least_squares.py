"""rl.least_squares: the sample systems are the losses' normal equations (exactly, on one batch), and
as N grows each θ̂ reaches rl.expected's fixed point (least_squares_system), with ν the exact law of
the sample's states (the reflected chain's marginals, propagated on a grid)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from hjb_toolkit import problems
from hjb_toolkit.simulate import simulate
from rl import expected as E
from rl import least_squares as LS
from rl import losses as L


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def chain_states(problem, dt: float, first: int, last: int, cells: int = 2000) -> E.StateDistribution:
    """ν = the mean over t = first … last of the law of s_t of the reflected Euler–Maruyama chain
    started uniformly in a 1-D box: the cell-to-cell kernel of one step (Gaussian cell
    probabilities through every mirror fold) applied to the uniform law, cell midpoints as points."""
    lo, hi = float(problem.domain.lower[0]), float(problem.domain.upper[0])
    width = hi - lo
    edges = np.linspace(lo, hi, cells + 1)
    x = 0.5 * (edges[1:] + edges[:-1])
    xs = jnp.asarray(x[:, None])
    mean = x + np.asarray(jax.vmap(problem.drift)(xs))[:, 0] * dt
    sd = np.sqrt(np.asarray(jax.vmap(problem.diffusion)(xs))[:, 0, 0] * dt)
    cdf = lambda y: norm.cdf((y[None, :] - mean[:, None]) / sd[:, None])  # noqa: E731
    a, b = edges[:-1], edges[1:]
    K = np.zeros((cells, cells))
    for k in range(-3, 4):  # reflect() folds with period 2·width: y lands in the cell or its mirror image
        K += cdf(b + 2 * k * width) - cdf(a + 2 * k * width)
        K += cdf(2 * lo - a + 2 * k * width) - cdf(2 * lo - b + 2 * k * width)
    nu, total = np.full(cells, 1.0 / cells), np.zeros(cells)
    for t in range(last + 1):
        if t >= first:
            total += nu
        nu = nu @ K
    return E.StateDistribution(x[:, None], total, source=f"chain marginals t={first}…{last}")


# --- the sample systems are the losses' normal equations ------------------------------------------

#: method → (loss, c): the loss's gradient on a batch is c·(Âθ − b̂) (rl.least_squares docstring).
LOSS_OF = {"lstd": ("td", lambda g, dt: 2 * dt), "phibe1": ("naive-dtd", lambda g, dt: 2 * g * dt * dt),
           "iv-dtd": ("iv-dtd", lambda g, dt: dt * dt), "ds-dtd": ("ds-dtd", lambda g, dt: 2 * dt * dt)}


@pytest.mark.parametrize("method", list(LOSS_OF))
def test_sample_system_is_the_losss_gradient_on_the_same_batch(method):
    problem = problems.get("ou1d")
    dt = 0.1
    features = E.polynomial_features(problem.domain, 4)
    tr = simulate(problem, dt, 300, 6, seed=1, dtype=jnp.float64, branch=True)
    fit = LS.solve(method, tr, features, discount_rate=problem.discount_rate, mask_reflected=True)
    loss_name, c = LOSS_OF[method]
    loss = L.get(loss_name)
    opts = {} if loss_name == "td" else {"mask_reflected": True}
    batch = {k: v for k, v in tr.as_batch().items() if k != "action"}
    theta = jnp.asarray(np.random.default_rng(0).standard_normal(features.size))
    value_fn = lambda th, s: jnp.dot(th, features.fn(s))  # noqa: E731
    grad = jax.grad(lambda th: loss(value_fn, th, batch, discount=math.exp(-problem.discount_rate * dt), **opts)[0])
    g = np.asarray(grad(theta))
    expect = c(problem.discount_rate, dt) * (fit.A @ np.asarray(theta) - fit.b)
    np.testing.assert_allclose(g, expect, rtol=1e-9, atol=1e-11 * np.abs(expect).max())
    if method == "lstd":
        assert fit.n_masked == 0  # TD's rows are never masked
    else:
        assert fit.n_masked > 0  # the walls were hit: the masks were exercised


def test_phibe2_is_the_richardson_combination_of_one_and_two_step_increments():
    problem = problems.get("doublewell1d")
    dt = 0.05
    features = E.polynomial_features(problem.domain, 5)
    tr = simulate(problem, dt, 40, 5, seed=2, dtype=jnp.float64)
    fit = LS.solve("phibe2", tr, features, discount_rate=problem.discount_rate, mask_reflected=False)
    s, s1, s2 = (np.asarray(x).reshape(-1, 1) for x in (tr.obs[:, :-1], tr.next_obs[:, :-1], tr.next_obs[:, 1:]))
    r = np.asarray(tr.reward[:, :-1]).reshape(-1)
    phi = features(s)
    jac = np.asarray(jax.vmap(jax.jacfwd(features.fn))(jnp.asarray(s)))[..., 0]  # (R, p)
    hess = np.asarray(jax.vmap(jax.hessian(features.fn))(jnp.asarray(s)))[..., 0, 0]
    d1, d2 = s1 - s, s2 - s
    # μ̂₂ = (4Δ₁ − Δ₂)/(2Δt), Σ̂₂ = (4Δ₁² − Δ₂²)/(2Δt): L̂₂φ = μ̂₂φ′ + ½Σ̂₂φ″
    mu2, sig2 = (4 * d1 - d2) / (2 * dt), (4 * d1**2 - d2**2) / (2 * dt)
    gen = mu2 * jac + 0.5 * sig2 * hess
    A = phi.T @ (problem.discount_rate * phi - gen) / len(r)
    np.testing.assert_allclose(fit.A, A, rtol=1e-10, atol=1e-12 * np.abs(A).max())
    np.testing.assert_allclose(fit.b, phi.T @ (r / dt) / len(r), rtol=1e-12)
    assert fit.n_rows == 40 * 4 and fit.n_masked == 0


# --- θ̂ → rl.expected's fixed point as N grows --------------------------------------------------

def _agreement(problem, dt, degree, methods, n_paths, n_steps, seeds, nodes=None, mask=False):
    """(values of θ̂ per method and seed on a grid, exact fixed-point values per method)."""
    features = E.polynomial_features(problem.domain, degree)
    grid = problem.domain.grid(101)
    branch = "ds-dtd" in methods
    samples = {m: [] for m in methods}
    for seed in seeds:
        tr = simulate(problem, dt, n_paths, n_steps, seed=seed, dtype=jnp.float64, branch=branch)
        for m in methods:
            samples[m].append(LS.solve(m, tr, features, discount_rate=problem.discount_rate,
                                       mask_reflected=mask).value(grid))
    # ν: the law of each method's first state, s_t for t = 0 … T − 1 (T − 2 for phibe2 and, as the law
    # of s_{t−1}, for iv-dtd)
    nus = {k: chain_states(problem, dt, 0, n_steps - k) for k in (1, 2)}
    exact = {}
    for m in methods:
        A, b = E.least_squares_system(problem, m, dt, features, nus[2 if m in ("phibe2", "iv-dtd") else 1],
                                      nodes_per_axis=nodes, mask_reflected=mask)
        exact[m] = features(grid) @ LS.solve_system(A, b)
    return {m: np.array(v) for m, v in samples.items()}, exact


def test_lstd_and_phibe_reach_the_expected_fixed_point():
    # ou1d, degree 4, Δt = 0.1: 6 seeds × 1000 paths × 100 steps (10⁵ transitions each), walls masked
    # (the harder case for the quadrature: the mask is discontinuous in the increment).
    problem = problems.get("ou1d")
    samples, exact = _agreement(problem, 0.1, 4, ("lstd", "phibe1", "phibe2"), 1000, 100, range(6), mask=True)
    for m, v in samples.items():
        se = np.linalg.norm(v.std(axis=0, ddof=1)) / math.sqrt(len(v))
        gap = np.linalg.norm(v.mean(axis=0) - exact[m])
        # measured: gap/se ≈ 0.5–1.6 (the se from 6 seeds is itself uncertain by ≈ 30 %)
        assert se < 0.01 * np.linalg.norm(exact[m]), (m, se)
        assert gap < 3.0 * se, (m, gap, se)
    # and the test can tell the methods apart: PhiBE-2's samples are far from PhiBE-1's fixed point
    v2 = samples["phibe2"]
    se2 = np.linalg.norm(v2.std(axis=0, ddof=1)) / math.sqrt(len(v2))
    assert np.linalg.norm(v2.mean(axis=0) - exact["phibe1"]) > 3.0 * se2


@pytest.mark.slow
@pytest.mark.parametrize("problem_name", ["ou1d", "doublewell1d"])
@pytest.mark.parametrize("mask", [False, True])
def test_every_method_reaches_the_expected_fixed_point_at_dt_0_01(problem_name, mask):
    problem = problems.get(problem_name)
    samples, exact = _agreement(problem, 0.01, 6, LS.METHODS, 2000, 100, range(6), mask=mask)
    for m, v in samples.items():
        se = np.linalg.norm(v.std(axis=0, ddof=1)) / math.sqrt(len(v))
        gap = np.linalg.norm(v.mean(axis=0) - exact[m])
        assert gap < 3.0 * se, (m, gap, se)


# --- input ------------------------------------------------------------------------------------

def test_bad_input_names_the_parameter():
    problem = problems.get("ou1d")
    features = E.polynomial_features(problem.domain, 2)
    from hjb_toolkit.simulate import make_kernel

    tr = make_kernel(problem, 3)(jax.random.PRNGKey(0), jnp.zeros((4, 1)), 0.1)  # dt not carried
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        LS.solve("nope", tr, features, discount_rate=1.0, dt=0.1)
    with pytest.raises(ValueError, match="dt is required"):
        LS.solve("lstd", tr, features, discount_rate=1.0)
    with pytest.raises(ValueError, match="branch=True"):
        LS.solve("ds-dtd", tr, features, discount_rate=1.0, dt=0.1)
    with pytest.raises(ValueError, match="ridge"):
        LS.solve("lstd", tr, features, discount_rate=1.0, dt=0.1, ridge=-1.0)
    fit = LS.solve("phibe1", tr, features, discount_rate=1.0, dt=0.1, ridge=1e-3)
    assert fit.value(np.zeros((3, 1))).shape == (3,) and fit.value_grad(np.zeros((3, 1))).shape == (3, 1)


# --- value gradients trace once (issue 32) -----------------------------------------------------

def test_value_grad_traces_once_per_shape_and_is_the_gradient():
    """A second value_grad call with the same shapes (and another fit of the same features) does
    not re-trace, a new points shape traces once; the result is ∇(θ·φ), checked against a central
    difference of fit.value (float64, step 1e-6: truncation O(1e-12) for this quadratic's O(1)
    coefficients, round-off ≈ 1e-16/1e-6 = 1e-10)."""
    problem = problems.get("ou1d")
    features = E.polynomial_features(problem.domain, 2)
    from hjb_toolkit.simulate import make_kernel

    tr = make_kernel(problem, 3)(jax.random.PRNGKey(0), jnp.zeros((4, 1)), 0.1)
    fit = LS.solve("phibe1", tr, features, discount_rate=1.0, dt=0.1, ridge=1e-3)
    other = LS.solve("lstd", tr, features, discount_rate=1.0, dt=0.1, ridge=1e-3)
    pts = np.linspace(-0.9, 0.9, 5)[:, None] * float(problem.domain.upper[0])
    g1 = fit.value_grad(pts)
    before = LS.value_grad_trace_count()
    g2 = fit.value_grad(pts + 0.1)
    other.value_grad(pts)
    assert LS.value_grad_trace_count() == before  # same shapes: no new trace
    eps = 1e-6
    numeric = (fit.value(pts + eps) - fit.value(pts - eps)) / (2 * eps)
    np.testing.assert_allclose(g1[:, 0], numeric, rtol=1e-6, atol=1e-8)  # central difference: O(eps²) + round-off/eps
    assert g2.shape == (5, 1)
    fit.value_grad(np.zeros((7, 1)))
    assert LS.value_grad_trace_count() == before + 1  # a new points shape traces once
