"""Coercivity constants (paper §4.2) against values worked out by hand."""

import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, FixedPolicyProblem, RealSpace, problems
from hjb_toolkit.theory import coercivity, require_coercive

S0 = 0.3141  # interior minimiser of D, deliberately off every grid


def _interior_problem(discount_rate=5.0):
    """On [0, 1.3]: D = 1 + (s − S0)², μ̄ = sin 3s, so by hand
    α = 1 (at s = S0), sup|μ̄| = 1 (at π/6), sup|div D| = 2(1.3 − S0) (at the wall)."""
    return FixedPolicyProblem(Box([0.0], [1.3]), drift=lambda s: jnp.sin(3.0 * s),
                              diffusion=lambda s: jnp.reshape(1.0 + (s[0] - S0) ** 2, (1, 1)),
                              reward_rate=lambda s: -s[0] ** 2, discount_rate=discount_rate)


def test_interior_extrema_by_hand():
    co = coercivity(_interior_problem())
    b = 1.0 + 0.5 * 2.0 * (1.3 - S0)
    # the grid misses S0 and π/6; L-BFGS-B refinement brings both within ~1e-10 (quadratic minima:
    # the value error is the square of the location error)
    assert co.alpha == pytest.approx(1.0, abs=1e-9)
    assert co.mu_sup == pytest.approx(1.0, abs=1e-9)
    assert co.div_sup == pytest.approx(2.0 * (1.3 - S0), abs=1e-12)
    assert co.b == pytest.approx(b, abs=1e-9)
    assert co.threshold == pytest.approx(b * b, rel=1e-8)
    assert co.condition_holds  # γ = 5 > b² ≈ 3.94
    assert co.c == pytest.approx(0.25, rel=1e-8)  # min(5 − b², α/4) = α/4
    assert co.paper_rate == pytest.approx(0.25 / 5.0, rel=1e-8)
    assert co.l2_bound_rate == pytest.approx((5.0 - b * b) / 5.0, rel=1e-8)
    assert "L-BFGS-B" in co.method


def test_refinement_matters_on_a_coarse_grid():
    prob = _interior_problem()
    pts = np.linspace(0.0, 1.3, 5)[:, None]
    coarse = coercivity(prob, points=pts, refine=False)
    refined = coercivity(prob, points=pts)
    # the 5 grid points miss S0 (closest 0.325) and π/6 (closest 0.65)
    assert coarse.alpha - 1.0 > 1e-4 and coarse.mu_sup < 0.95
    assert refined.alpha == pytest.approx(1.0, abs=1e-9)
    assert refined.mu_sup == pytest.approx(1.0, abs=1e-9)
    assert "5 given points" in coarse.method


def test_condition_fails_below_threshold_and_c_negative():
    co = coercivity(_interior_problem(discount_rate=1.0))
    assert not co.condition_holds
    assert co.c == pytest.approx(1.0 - co.threshold, rel=1e-12)
    assert co.c < 0 and co.paper_rate < 0


def test_lq_constants_at_box_corners():
    # μ̄ = A_cl s is linear: sup‖μ̄‖ over the box is at a corner; D = σσᵀ is constant
    sp = problems.spec("lq2d")
    prob = sp.make()
    co = coercivity(prob)
    corners = np.array([[x, y] for x in prob.domain.lower[:1].tolist() + prob.domain.upper[:1].tolist()
                        for y in [prob.domain.lower[1], prob.domain.upper[1]]])
    mu_sup = np.linalg.norm(corners @ sp.lq.closed_loop.T, axis=1).max()
    alpha = np.linalg.eigvalsh(sp.lq.sigma @ sp.lq.sigma.T)[0]
    assert co.mu_sup == pytest.approx(mu_sup, rel=1e-12)
    assert co.alpha == pytest.approx(alpha, rel=1e-12)
    assert co.div_sup == 0.0
    assert co.threshold == pytest.approx(mu_sup ** 2 / alpha, rel=1e-12)


def test_ou1d_threshold_is_eight_times_closed_loop_rate():
    # on ±4 stationary std, b = |a_cl|·4σ/√(2|a_cl|) and α = σ², so b²/α = 8|a_cl| = 0.8
    co = coercivity(problems.get("ou1d"))
    assert co.threshold == pytest.approx(0.8, rel=1e-12)
    assert co.condition_holds


def test_statediff1d_by_hand():
    # D = 0.5 + 0.25 sin 2s on [−1, 1]: α = 0.25 (s = −π/4), sup|div D| = 0.5 (s = 0), sup|μ̄| = 0.1
    co = coercivity(problems.get("statediff1d"))
    assert co.alpha == pytest.approx(0.25, abs=1e-10)
    assert co.div_sup == pytest.approx(0.5, abs=1e-10)
    assert co.mu_sup == pytest.approx(0.1, abs=1e-12)
    assert co.threshold == pytest.approx(0.35 ** 2 / 0.25, rel=1e-8)


def test_require_coercive():
    assert require_coercive(problems.get("statediff1d")).condition_holds
    with pytest.raises(ValueError, match=r"discount_rate.*threshold"):
        require_coercive(problems.get("lq2d"))


def test_realspace_is_rejected():
    prob = FixedPolicyProblem(RealSpace(1), drift=lambda s: -s, diffusion=lambda s: jnp.eye(1) + 0.0 * s[0],
                              reward_rate=lambda s: -s[0] ** 2, discount_rate=1.0)
    with pytest.raises(ValueError, match="bounded Box"):
        coercivity(prob)


def test_constants_at_another_discount_rate_equal_a_fresh_computation():
    from hjb_toolkit import problems, theory

    p = problems.get("ou1d")
    moved = theory.coercivity(p).at(0.3)
    fresh = theory.coercivity(p.replace(discount_rate=0.3))
    for name in ("alpha", "b", "threshold", "c", "paper_rate", "l2_bound_rate"):
        assert getattr(moved, name) == pytest.approx(getattr(fresh, name), rel=1e-9), name
    assert moved.condition_holds is fresh.condition_holds is False  # 0.3 < b²/α = 0.8
    with pytest.raises(ValueError, match="discount_rate"):
        theory.coercivity(p).at(-1.0)
