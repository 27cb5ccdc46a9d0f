"""System identification (hjb_toolkit.identify): coverage of the standard errors, the 1/√N rate,
the Δt-order of the bias of the one- and two-step estimators, the walls, and PSD clipping."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import expm_multiply

from hjb_toolkit import Box, FixedPolicyProblem, problems
from hjb_toolkit.identify import (coefficient_errors, fit_drift_diffusion, model_from_coefficients,
                                  monomial_exponents, project_on_class)
from hjb_toolkit.simulate import Transitions, simulate
from hjb_toolkit.sde import ControlledSDE

DT = 0.01
# (problem, class, degree). ou1d and lq2d: the linear-Gaussian class contains μ̄ = A_cl s and the
# constant D. statediff1d: μ̄ = −0.1 s is in the degree-5 class; D = 0.5 + 0.25 sin 2s is not, so
# its coefficients are compared with the class's best fit of the true D on the states used (the
# pseudo-true value least squares converges to; within 3·10⁻⁴ of sin's Taylor polynomial).
CASES = [("ou1d", "linear-gaussian", 1), ("lq2d", "linear-gaussian", 1), ("statediff1d", "polynomial", 5)]


def _simulate(problem, n_paths, n_steps, seed, dt=DT):
    with jax.enable_x64(True):
        return simulate(problem, dt, n_paths, n_steps, seed=seed, dtype=jnp.float64)


_GROUPS, _GROUP_PATHS = 8, 1600  # independent groups of paths ("seeds") of one simulation


_problem = functools.lru_cache(maxsize=None)(problems.get)  # building a problem jit-compiles its checks


@functools.lru_cache(maxsize=None)
def _data(name):
    """8 × 1600 paths of 100 steps of a registered problem, uniform initial states (one compilation)."""
    tr = _simulate(_problem(name), _GROUPS * _GROUP_PATHS, 100, seed=1)
    return jax.tree_util.tree_map(np.asarray, tr)


def _paths(tr, start, stop):
    return Transitions(obs=tr.obs[start:stop], action=tr.action[start:stop], reward=tr.reward[start:stop],
                       next_obs=tr.next_obs[start:stop], reflected=tr.reflected[start:stop], dt=tr.dt)


@functools.lru_cache(maxsize=None)
def _truth(name):
    """The true μ̄ and D at every state of _data(name), path-major (one jitted evaluation)."""
    tr = _data(name)
    c = _problem(name).coefficients(tr.obs.reshape(-1, tr.obs.shape[-1]), check=False)
    return c.drift, c.diffusion


def _pseudo_truth(name, start, stop, model):
    """The class's least-squares fit of the true μ̄ and D on the states the fit of paths
    [start, stop) used (the exact coefficients where the class contains the truth)."""
    problem, tr = _problem(name), _data(name)
    steps = tr.obs.shape[1]
    s = tr.obs[start:stop].reshape(-1, problem.dim)
    lo, hi = problem.domain.lower, problem.domain.upper
    used = np.all((s - lo >= model.wall_margin) & (hi - s >= model.wall_margin), axis=1)
    if model.walls == "drop":  # "unmirror" keeps every row
        used &= ~tr.reflected[start:stop].reshape(-1)
    drift, diffusion = (x[start * steps:stop * steps][used] for x in _truth(name))
    pts = s[used]
    iu = np.triu_indices(problem.dim)

    def project(values, exponents):
        phi = np.prod(pts[:, None, :] ** exponents[None], axis=-1)
        return np.linalg.lstsq(phi, values, rcond=None)[0]

    return project(drift, model.drift_exponents), project(diffusion[:, iu[0], iu[1]], model.diffusion_exponents)


@pytest.mark.parametrize("walls", ["unmirror", "drop"])
@pytest.mark.parametrize("name,model_class,degree", CASES)
def test_coefficients_lie_within_three_standard_errors(name, model_class, degree, walls):
    # Euler–Maruyama data: the one-step estimator is unbiased for the simulator's μ̄ and D (module
    # docstring), so there is no Δt bias to mind at order 1. The walls: "unmirror" (default) keeps
    # every row, the reflected end points mirrored back (exactly the free Euler end point on one
    # Euler step, up to corners in 2-D); "drop" drops the reflected rows and the wall margin.
    # 2·10⁵ rows; one fixed seed, so the test is deterministic.
    problem = _problem(name)
    tr = _paths(_data(name), 0, 2000)
    if walls == "drop":
        with pytest.warns(UserWarning, match=r"dropped \d+ of 200000 rows \(\d+\.\d %\)"):
            model = fit_drift_diffusion(tr, model_class=model_class, degree=degree, domain=problem.domain,
                                        walls="drop")
    else:
        model = fit_drift_diffusion(tr, model_class=model_class, degree=degree, domain=problem.domain)
    mu, d = _pseudo_truth(name, 0, 2000, model)
    assert model.n_rows_used + model.n_dropped == model.n_rows_total == 200_000
    if walls == "drop":
        assert 0 < model.n_dropped < 0.5 * model.n_rows_total and model.wall_margin > 0
    else:
        assert model.n_dropped == 0 and model.wall_margin == 0 and model.walls == "unmirror"
        # a flagged row is un-mirrored when it starts within reach 4σ√Δt of a wall: one that starts
        # farther took a > 4σ step (measured: 1 of 4566 on statediff1d); allow 0.1 %
        flagged = int(np.sum(tr.reflected))
        assert 0.999 * flagged <= model.n_unmirrored <= flagged
    z_mu = (model.drift_coef - mu) / model.drift_se
    z_d = (model.diffusion_coef - d) / model.diffusion_se
    assert np.all(np.abs(z_mu) < 3.0), z_mu
    assert np.all(np.abs(z_d) < 3.0), z_d
    assert model.clipping.fraction == 0.0 and model.clipping.clipped_lower is None


def test_dropping_only_reflected_rows_leaves_the_wall_bias():
    # Selection on the response: on statediff1d (walls ±1, D ≈ 0.5) the fit without a wall margin
    # is many standard errors off, with or without the reflected rows (identify's module docstring).
    problem = _problem("statediff1d")
    tr = _paths(_data("statediff1d"), 0, 2000)
    for drop in (True, False):
        model = fit_drift_diffusion(tr, degree=5, domain=problem.domain, wall_margin=None, drop_reflected=drop,
                                    walls="drop")
        mu, _ = _pseudo_truth("statediff1d", 0, 2000, model)
        assert np.max(np.abs((model.drift_coef - mu) / model.drift_se)) > 10.0
        assert (model.n_reflected_dropped > 0) == drop


def test_unmirror_returns_the_free_euler_end_point():
    # One Euler step folded by the simulator's mirror (hjb_toolkit.simulate.reflect) is undone
    # exactly: free end x outside [−1, 1] ↦ reflect(x) ↦ x. A step that stayed inside, a flagged
    # step's coordinate far from every wall, and an unflagged step are left alone.
    from hjb_toolkit.identify import unmirror
    from hjb_toolkit.simulate import reflect

    start = np.array([[0.95, 0.0], [-0.97, 0.5], [0.2, 0.1], [0.99, 0.99]])
    free = np.array([[1.08, 0.03], [-1.05, 0.45], [0.25, 0.12], [1.02, 1.01]])
    flagged = np.array([True, True, False, True])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    with jax.enable_x64(True):
        folded = np.asarray(reflect(jnp.asarray(free), jnp.asarray(lo), jnp.asarray(hi)))
    back, changed = unmirror(start, folded, flagged, lo, hi, reach=0.3)
    np.testing.assert_allclose(back, free, rtol=0, atol=1e-12)
    assert changed.tolist() == [True, True, False, True]


def test_bridge_weights_are_the_gaussian_posterior_of_a_crossing():
    # walls="bridge": a row's end point at distance b from the nearest wall, its start at distance a,
    # a Gaussian step of variance d̄Δt (d̄ the mean of Δ²/Δt): the free end was across (−b) rather
    # than inside (+b) with posterior 1/(1 + exp(2ab/(d̄Δt))). Two rows, Δ = 0.05 each, Δt = 0.01:
    # d̄Δt = 0.0025. Row 0 (0.9 → 0.95 by the wall at 1): q = 1/(1 + e⁴), mirrored increment 0.15;
    # row 1 (0 → 0.05, a = 1, b = 0.95): q = 0 to round-off. The split rows carry weights 1 − q and q.
    from hjb_toolkit.identify import _bridge, _split_rows
    s = np.array([[[0.9], [0.0]]])
    observed = np.array([[[0.05], [0.05]]])
    mirrored, q = _bridge(s, observed, Box([-1.0], [1.0]), 0.01)
    np.testing.assert_allclose(q, [[1.0 / (1.0 + np.exp(4.0)), 0.0]], rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(mirrored[0, 0], [0.15], rtol=1e-12)
    rows = _split_rows(s, np.zeros((1, 2, 0)), observed, mirrored, q > 0, 1, q)
    np.testing.assert_allclose(rows[4], [[1 - q[0, 0], 1.0, q[0, 0], 0.0]], rtol=1e-12)
    np.testing.assert_allclose(rows[2][0, :, 0], [0.05, 0.05, 0.15, 0.05 - 0.05 + mirrored[0, 1, 0]], rtol=1e-12)


@pytest.mark.parametrize("name,model_class,degree", [CASES[0]] + [pytest.param(*c, marks=pytest.mark.slow)
                                                                  for c in CASES[1:]])
def test_coefficient_errors_shrink_like_one_over_root_n(name, model_class, degree):
    # RMS error over 8 independent groups of paths at N = 2.5·10³ … 1.6·10⁵ rows (the first P of
    # each group's 1600 paths). With ≈ 8·(coefficients) squared errors per point the log-RMS has a standard deviation
    # of ≈ 0.15 and the fitted slope ≈ 0.05; ±0.15 is three of those.
    problem = _problem(name)
    paths = np.array([25, 100, 400, 1600])
    errors = np.zeros((len(paths), 2))
    for g in range(_GROUPS):
        for i, p in enumerate(paths):
            sub = _paths(_data(name), g * _GROUP_PATHS, g * _GROUP_PATHS + p)
            model = fit_drift_diffusion(sub, model_class=model_class, degree=degree, domain=problem.domain)
            mu, d = _pseudo_truth(name, g * _GROUP_PATHS, g * _GROUP_PATHS + p, model)
            errors[i] += [np.sum((model.drift_coef - mu) ** 2), np.sum((model.diffusion_coef - d) ** 2)]
    rms = np.sqrt(errors / _GROUPS)
    n = paths * 100
    for j, what in enumerate(("drift", "diffusion")):
        slope = np.polyfit(np.log(n), np.log(rms[:, j]), 1)[0]
        assert abs(slope + 0.5) < 0.15, (what, slope, rms[:, j])


# --- the order of the bias in Δt (noise-free) ----------------------------------------------------

_D_CUBIC = 0.49  # σ = 0.7, the double well's noise


def _cubic_moments():
    """E[X_h − x] and Var(X_h) of dX = (X − X³)dt + 0.7 dB on R, exactly in time (expm of the
    generator's finite-difference matrix on [−4, 4], 1601 nodes; the drift confines the process, so
    the far ends do not reach the states |x| ≤ 1.5 in h ≤ 0.1), at the nodes |x| ≤ 1.5."""
    x = np.linspace(-4.0, 4.0, 1601)
    h = x[1] - x[0]
    m = x - x ** 3
    a = sp.diags([(-m / (2 * h) + _D_CUBIC / (2 * h * h))[1:], np.full(x.size, -_D_CUBIC / (h * h)),
                  (m / (2 * h) + _D_CUBIC / (2 * h * h))[:-1]], [-1, 0, 1], format="lil")
    a[0, :] = 0
    a[-1, :] = 0
    a = a.tocsr()
    inner = np.abs(x) <= 1.5 + 1e-12

    def moments(t):
        u1, u2 = expm_multiply(t * a, x)[inner], expm_multiply(t * a, x * x)[inner]
        return u1 - x[inner], u2 - u1 * u1

    return x[inner], moments


def _moment_matched(xs, moments, dt):
    """Transitions of two pseudo-paths per state x whose increments Δ₁, Δ₂ = mean ± standard
    deviation of the true X_Δt − x, X_2Δt − x: every estimator target is linear (drift) or quadratic
    with no Δ₁Δ₂ cross term (diffusion) in the increments, so a fit on them is the N → ∞ limit of
    the fit on these states (its bias, without noise)."""
    m1, v1 = moments(dt)
    m2, v2 = moments(2 * dt)
    paths = []
    for sign in (1.0, -1.0):
        s1, s2 = xs + m1 + sign * np.sqrt(v1), xs + m2 + sign * np.sqrt(v2)
        paths.append((np.stack([xs, s1], 1), np.stack([s1, s2], 1)))
    obs = np.concatenate([p[0] for p in paths])[..., None]
    nxt = np.concatenate([p[1] for p in paths])[..., None]
    return Transitions(obs=obs, action=np.zeros(obs.shape[:2] + (0,)), reward=np.zeros(obs.shape[:2]), next_obs=nxt,
                       reflected=np.zeros(obs.shape[:2], bool), dt=dt)


def _first_step(tr):
    return Transitions(obs=tr.obs[:, :1], action=tr.action[:, :1], reward=tr.reward[:, :1],
                       next_obs=tr.next_obs[:, :1], reflected=tr.reflected[:, :1], dt=tr.dt)


def test_bias_falls_like_dt_for_order_one_and_dt_squared_for_order_two():
    # Continuous-time data (not Euler–Maruyama, on which order 1 is exact), noise-free. The class
    # (cubic polynomials) contains μ = s − s³ and D = 0.49. Slopes of log‖bias‖ against log Δt over
    # Δt = 0.05, 0.025, 0.0125 (measured: drift 0.95 / 1.97, diffusion 0.88 / 1.82 for order 1 / 2;
    # the next term of the expansion is one power of Δt higher and still shows at these Δt, most
    # in D); ±0.25 around the theoretical 1 and 2 separates the orders by 4 of those margins.
    xs, moments = _cubic_moments()
    truth_mu, truth_d = np.array([0.0, 1.0, 0.0, -1.0]), np.array([_D_CUBIC, 0.0, 0.0, 0.0])
    dts = np.array([0.05, 0.025, 0.0125])
    bias = np.zeros((2, 2, dts.size))
    for i, dt in enumerate(dts):
        tr = _moment_matched(xs, moments, dt)
        for o, data in ((0, _first_step(tr)), (1, tr)):
            model = fit_drift_diffusion(data, model_class="polynomial", degree=3, order=o + 1)
            bias[o, 0, i] = np.linalg.norm(model.drift_coef.ravel() - truth_mu)
            bias[o, 1, i] = np.linalg.norm(model.diffusion_coef.ravel() - truth_d)
    for o, expected in ((0, 1.0), (1, 2.0)):
        for j, what in enumerate(("drift", "diffusion")):
            slope = np.polyfit(np.log(dts), np.log(bias[o, j]), 1)[0]
            assert abs(slope - expected) < 0.25, (f"order {o + 1}", what, slope, bias[o, j])
    assert np.all(bias[1] < bias[0])  # order 2 is also the smaller bias at every Δt here


def test_order_one_is_exact_on_euler_maruyama_increments_and_order_two_is_not():
    # On the simulator's own EM chain E[Δ₁ | s] = μ(s)Δt exactly, while the two-step EM chain has
    # E[Δ₂ | s] = 2μΔt + (μ'μ + ½Dμ'')Δt² + …, so order 2 is biased by −½(Lμ)Δt (module docstring).
    # Checked noise-free with moment-matched EM increments of the cubic drift at Δt = 0.05.
    dt, d = 0.05, _D_CUBIC
    xs = np.linspace(-1.5, 1.5, 301)
    mu = lambda x: x - x ** 3
    m1 = mu(xs) * dt
    # two EM steps: Δ₂ = μ(x)Δt + μ(x + μΔt + σ√Δt ξ)Δt + σ√Δt(ξ + ξ'); its mean by 40-point Gauss–Hermite
    z, w = np.polynomial.hermite_e.hermegauss(40)
    w = w / w.sum()
    x1 = xs[:, None] + m1[:, None] + np.sqrt(d * dt) * z[None]
    m2 = m1 + (w * mu(x1)).sum(1) * dt
    tr = _moment_matched(xs, lambda t: (m1, d * dt) if t == dt else (m2, 2 * d * dt), dt)
    one = fit_drift_diffusion(_first_step(tr), degree=3, order=1)
    two = fit_drift_diffusion(tr, degree=3, order=2)
    np.testing.assert_allclose(one.drift_coef.ravel(), [0.0, 1.0, 0.0, -1.0], atol=1e-10)
    assert np.linalg.norm(two.drift_coef.ravel() - [0.0, 1.0, 0.0, -1.0]) > 0.1


# --- actions, classes, clipping -----------------------------------------------------------------

def test_ou1d_with_actions_recovers_a_b_and_d_and_builds_a_controlled_sde():
    spec = problems.spec("ou1d")
    box = spec.domain
    with jax.enable_x64(True):
        tr = simulate(spec.sde, DT, 1000, 100, seed=3, policy=spec.policy, domain=box, dtype=jnp.float64)
    model = fit_drift_diffusion(tr, model_class="linear-gaussian", domain=box)
    assert model.action_dim == 1
    # exponents of (s, a) at degree 1: 1, s, a; truth μ = 0.4 s + a, D = σ² = 0.25
    truth = np.array([0.0, 0.4, 1.0])
    assert np.all(np.abs(model.drift_coef.ravel() - truth) < 3 * model.drift_se.ravel())
    assert abs(model.diffusion_coef[0, 0] - 0.25) < 3 * model.diffusion_se[0, 0]
    sde = model.controlled_sde(spec.sde.reward_rate)
    assert isinstance(sde, ControlledSDE)
    averaged = sde.averaged(spec.policy, 1.0, box)
    s = np.linspace(-2, 2, 5)[:, None]
    np.testing.assert_allclose(averaged.coefficients(s).drift, model.drift(s, -0.5 * s), rtol=1e-12)
    with pytest.raises(ValueError, match="order 2 with actions"):
        fit_drift_diffusion(tr, order=2, domain=box)
    with pytest.raises(ValueError, match="states only"):
        model.fixed_policy_problem(lambda s: -s[0] ** 2, 1.0, box)
    # on states only it is the policy-averaged drift −0.1 s
    averaged_fit = fit_drift_diffusion(tr, model_class="linear-gaussian", domain=box, use_actions=False)
    assert abs(averaged_fit.drift_coef[1, 0] + 0.1) < 3 * averaged_fit.drift_se[1, 0]


def test_indefinite_fit_is_clipped_and_reported():
    # D(s) = 0.01 + (s − 0.8)² on [−1, 1] fitted by a line: the projection is ≈ 0.98 − 1.6 s, negative
    # for s ≳ 0.61, so roughly the upper fifth of the box must be clipped.
    box = Box([-1.0], [1.0])
    problem = FixedPolicyProblem(box, drift=lambda s: 0.0 * s, diffusion=lambda s: jnp.reshape(0.01 + (s[0] - 0.8) ** 2, (1, 1)),
                                 reward_rate=lambda s: -s[0] ** 2, discount_rate=1.0)
    tr = _simulate(problem, 2000, 50, seed=0)
    model = fit_drift_diffusion(tr, model_class="polynomial", degree=1, domain=box, clip_floor=0.05)
    rep = model.clipping
    assert rep.floor == 0.05 and rep.points == 4096
    assert 0.1 < rep.fraction < 0.35 and rep.min_eigenvalue < -0.2
    assert rep.max_shortfall == pytest.approx(0.05 - rep.min_eigenvalue)
    assert rep.clipped_upper == (1.0,) and 0.4 < rep.clipped_lower[0] < 0.8
    assert model.raw_diffusion(np.array([1.0]))[0, 0] < 0
    assert model.diffusion(np.array([1.0]))[0, 0] == pytest.approx(0.05)
    assert model.diffusion(np.array([-1.0]))[0, 0] == model.raw_diffusion(np.array([-1.0]))[0, 0]
    fitted = model.fixed_policy_problem(problem.reward_rate, 1.0, box)  # validates: D̂ is positive definite
    assert np.all(fitted.coefficients(box.grid(101)).diffusion > 0)


def test_clipping_in_two_dimensions_keeps_derivatives_finite():
    # An indefinite constant 2×2 D̂ (given coefficients): clipped to floor on its negative
    # eigenvector; div D stays finite (and 0) through the eigen-decomposition.
    model = model_from_coefficients(np.zeros((3, 2)), [[1.0, 0.0, -0.5]], state_dim=2, model_class="linear-gaussian",
                                    clip_floor=0.1)
    d = model.diffusion(np.zeros(2))
    np.testing.assert_allclose(np.linalg.eigvalsh(d), [0.1, 1.0], atol=1e-12)
    fitted = model.fixed_policy_problem(lambda s: -s @ s, 1.0, Box([-1, -1], [1, 1]))
    c = fitted.coefficients(np.array([[0.3, -0.2]]))
    assert np.all(np.isfinite(c.div_diffusion)) and np.allclose(c.div_diffusion, 0.0)


def test_coefficient_errors_of_the_truth_are_zero_and_monomials_are_graded():
    np.testing.assert_array_equal(monomial_exponents(2, 2), [[0, 0], [1, 0], [0, 1], [2, 0], [1, 1], [0, 2]])
    problem = _problem("ou1d")
    truth = model_from_coefficients([[0.0], [-0.1]], [[0.25]], state_dim=1, model_class="linear-gaussian")
    errs = coefficient_errors(truth, problem.drift, problem.diffusion, problem.domain.grid(51))
    assert errs["drift"] < 1e-14 and errs["diffusion"] < 1e-14


def test_bad_arguments_are_refused_with_the_valid_values():
    tr = _paths(_data("ou1d"), 0, 10)
    with pytest.raises(ValueError, match="model_class must be one of polynomial, linear-gaussian"):
        fit_drift_diffusion(tr, model_class="cubic")
    with pytest.raises(ValueError, match="order must be one of 1, 2"):
        fit_drift_diffusion(tr, order=3)
    with pytest.raises(ValueError, match="degree must be an integer >= 0"):
        fit_drift_diffusion(tr, degree=-1)
    with pytest.raises(ValueError, match="rank deficient"):
        fit_drift_diffusion(tr, degree=40)


def test_project_on_class_recovers_a_member():
    pts = np.linspace(-1, 1, 50)[:, None]
    coef = project_on_class(lambda s: jnp.stack([1.0 - 2.0 * s[0] + 0.5 * s[0] ** 3]), pts, monomial_exponents(1, 3))
    np.testing.assert_allclose(coef.ravel(), [1.0, -2.0, 0.0, 0.5], atol=1e-12)
