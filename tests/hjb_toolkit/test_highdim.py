"""hjb_toolkit.highdim and the family names of hjb_toolkit.problems: lq:d=…, sepwell:d=… in any d."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from hjb_toolkit import RealSpace, highdim, problems
from hjb_toolkit.simulate import monte_carlo_values

jax.config.update("jax_enable_x64", True)


@pytest.mark.parametrize("d", [1, 2, 5, 20, 50])
def test_lq_family_is_stable_seeded_and_documented(d):
    sp = problems.spec(f"lq:d={d}")
    lq = sp.lq
    k = max(1, d // 2)
    assert sp.dim == d and lq.dim == d and lq.action_dim == k and isinstance(sp.domain, RealSpace)
    assert np.max(np.linalg.eigvals(lq.A).real) < 0  # A Hurwitz
    assert np.max(np.linalg.eigvals(lq.shifted_closed_loop).real) < 0  # A_cl − γ/2 I Hurwitz
    assert np.linalg.eigvalsh(lq.diffusion_matrix)[0] > 0
    if d > 1:  # a full σ: off-diagonal entries
        assert np.abs(lq.diffusion_matrix - np.diag(np.diag(lq.diffusion_matrix))).max() > 1e-3
    assert np.linalg.eigvalsh(lq.P)[-1] < 0  # V ≤ 0 (costs)
    again = highdim.random_lq(d, 0)
    np.testing.assert_array_equal(again.A, lq.A)  # seeded
    assert not np.allclose(highdim.random_lq(d, 1).B, lq.B)  # another seed, another draw
    problem = sp.make()
    assert isinstance(problem.domain, RealSpace) and problem.dim == d


def test_lq_family_stationary_states_have_the_lyapunov_covariance():
    sp = problems.spec("lq:d=5")
    x = sp.sample_states(200_000, 3)
    cov = sp.lq.stationary_cov()
    # the sample covariance of 2e5 Gaussian draws: entries within ~5 standard errors √((Σ_ii Σ_jj + Σ_ij²)/m)
    se = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov ** 2) / x.shape[0])
    assert np.all(np.abs(np.cov(x.T) - cov) < 5 * se)
    np.testing.assert_array_equal(sp.sample_states(10, 3), sp.sample_states(10, 3))


def test_lq_family_value_agrees_with_monte_carlo_at_d20():
    """V^π = sᵀPs + c inside the 99 % Monte-Carlo interval at d = 20.

    Time step: the coarse step h = 0.02 and h/2 on the same noise, Richardson 2V_{h/2} − V_h. The
    exact values of the two Euler chains (LinearQuadraticProblem.euler_chain_value, averaged
    chain) give the Richardson estimate's remaining time-step bias: asserted below a tenth of the
    standard error, so the interval tests the closed form, not the discretisation (measured
    ≈ 8e-4 against an SE ≈ 1e-2; at h = 0.025 it was 1.3e-3, too close; the coarse chain alone is
    off by ≈ 0.08, 8 SE). Horizon
    T = 10: the neglected tail weighs e^{−10} ≈ 4.5e-5 of |V| ≈ 4, ≈ 2e-4, also below SE/10."""
    sp = problems.spec("lq:d=20")
    lq, problem = sp.lq, sp.make()
    x = sp.sample_states(2, 11)
    exact = lq.value(x)
    h, r = 0.02, 3000
    mc = monte_carlo_values(problem, x, n_rollouts=r, horizon=10.0, dt=h, seed=5, noise_apply=sp.noise_apply)

    def chain(step):
        p, c = lq.euler_chain_value(step, sampled_actions=False)
        return np.einsum("mi,ij,mj->m", x, p, x) + c

    rich_bias = np.abs(2 * chain(h / 2) - chain(h) - exact)
    assert np.all(rich_bias < 0.1 * mc.se_richardson), (rich_bias, mc.se_richardson)
    assert mc.truncation * np.abs(exact).max() < 0.1 * mc.se_richardson.min()
    z99 = 2.576
    assert np.all(np.abs(mc.richardson - exact) < z99 * mc.se_richardson), (mc.richardson - exact, mc.se_richardson)
    # the coarse chain alone is measurably biased: the test could tell a wrong time step apart
    assert np.all(np.abs(chain(h) - exact) > 3 * mc.se_coarse)


def test_sepwell_family_rotates_a_separable_problem():
    sp = problems.spec("sepwell:d=6,seed=2")
    sep = sp.separable
    q = sep.rotation
    np.testing.assert_allclose(q @ q.T, np.eye(6), atol=1e-12)
    assert sep.factors == ("well", "statediff") * 3 and sep.distinct_factors == ("well", "statediff")
    problem = sp.make()
    s = sp.sample_states(7, 1)
    c = problem.coefficients(s)
    y = sep.to_y(s)
    well, sd = highdim.FACTORS["well"], highdim.FACTORS["statediff"]
    mu_y = np.where(np.arange(6) % 2 == 0, np.asarray(well.drift(y)), np.asarray(sd.drift(y)))
    d_y = np.where(np.arange(6) % 2 == 0, np.asarray(well.diffusion(y)), np.asarray(sd.diffusion(y)))
    np.testing.assert_allclose(c.drift, mu_y @ q.T, atol=1e-12)
    np.testing.assert_allclose(c.diffusion, np.einsum("ij,mj,kj->mik", q, d_y, q), atol=1e-12)
    # no coordinate of s separates: the diffusion is full
    assert np.abs(c.diffusion[0] - np.diag(np.diag(c.diffusion[0]))).max() > 1e-3


def test_sepwell_well_factor_is_the_doublewell1d_policy_average():
    base = problems.get("doublewell1d")
    pts = np.linspace(-2, 2, 41)[:, None]
    mine = highdim.FACTORS["well"].problem(2.0).coefficients(pts)
    ref = base.coefficients(pts)
    np.testing.assert_allclose(mine.drift, ref.drift, atol=1e-12)
    np.testing.assert_allclose(mine.diffusion, ref.diffusion, atol=1e-12)
    np.testing.assert_allclose(mine.reward_rate, ref.reward_rate, atol=1e-12)


def test_sepwell_stationary_states_follow_the_1d_densities():
    sep = highdim.sepwell(4, 0)
    y = sep.to_y(sep.stationary_states(100_000, 0))
    grid = np.linspace(-4, 4, 20001)
    for i, f in enumerate(sep.factors):
        p = highdim.FACTORS[f].stationary_density(grid)
        mean = np.trapezoid(grid * p, grid)
        var = np.trapezoid((grid - mean) ** 2 * p, grid)
        # the sample mean within 5 standard errors √(var/m)
        assert abs(y[:, i].mean() - mean) < 5 * np.sqrt(var / y.shape[0]), (f, y[:, i].mean(), mean)
    # the stationary density solves the 1-D Fokker–Planck equation: zero flux μp − ½(Dp)' = 0
    f = highdim.FACTORS["statediff"]
    p = f.stationary_density(grid)
    flux = np.asarray(f.drift(grid)) * p - 0.5 * np.gradient(np.asarray(f.diffusion(grid)) * p, grid)
    assert np.abs(flux).max() < 1e-6 * p.max()


@pytest.mark.parametrize("bad, match", [
    ("lq:d=0", "d must be an integer >= 1"), ("lq:d=-3", "d must be an integer >= 1"),
    ("sepwell:d=2.5", "d must be an integer >= 1"), ("lq:d=ten", "d must be an integer >= 1"),
    ("foo:d=3", "unknown problem family 'foo'"), ("lq", "needs its dimension"), ("lq:seed=1", "needs its dimension"),
    ("lq:d=3,foo=1", "unknown parameter"), ("lq:d=3,seed=-1", r"\[0, 4294967295\]"),
    ("lq:d=100000", "the largest d that fits is"), ("sepwell:d=10000000", "the largest d that fits is"),
])
def test_family_names_fail_in_one_line(bad, match):
    with pytest.raises(ValueError, match=match) as info:
        problems.spec(bad)
    assert "\n" not in str(info.value)


def test_too_big_d_is_refused_before_allocating():
    # the estimate is refused in microseconds: nothing of size d² is built
    import time

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="d=3000000"):
        problems.parse_family("lq:d=3000000")
    assert time.perf_counter() - t0 < 1.0
    assert highdim.family_bytes("lq", highdim.max_family_dim("lq", 2 ** 33)) <= 2 ** 33
    assert highdim.family_bytes("lq", highdim.max_family_dim("lq", 2 ** 33) + 1) > 2 ** 33


def test_families_are_described_and_named_apart_from_references():
    described = dict(problems.describe())
    assert "lq:d=D[,seed=K]" in described and "sepwell:d=D[,seed=K]" in described
    assert not problems.is_reference("lq:d=10") and problems.is_family("lq:d=10")
    assert problems.is_reference("examples/your_own_sde.py:make")
    assert problems.file_label("sepwell:d=10,seed=2") == "sepwell_d_10_seed_2"
    assert "lq:d=10" not in problems.names()  # names() stays the list the box solvers can take
    p = problems.get("lq:d=3", discount_rate=2.0)
    assert p.discount_rate == 2.0


def test_high_dimensional_problem_checks_its_coefficients_in_bounded_memory():
    from hjb_toolkit.problem import VALIDATION_BYTES, validation_bytes

    assert validation_bytes(50) <= VALIDATION_BYTES
    assert problems.get("lq:d=50").validation_points().shape[0] == VALIDATION_BYTES // (8 * (50 ** 3 + 50 ** 2 + 101))
    assert problems.get("ou1d").validation_points().shape[0] > 16  # low d unchanged
