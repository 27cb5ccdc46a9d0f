"""Generator, HJB operator and residual by autodiff, against formulas worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_toolkit import Box, FixedPolicyProblem, generator, hjb_operator, problems, residual


def _problem_2d(discount_rate=0.7):
    """μ̄ = (−x + y, −y), D = [[1 + x², 0.2], [0.2, 1]], ρ̄ = −x²."""
    return FixedPolicyProblem(
        Box([-1.0, -1.0], [1.0, 1.0]),
        drift=lambda s: jnp.stack([-s[0] + s[1], -s[1]]),
        diffusion=lambda s: jnp.array([[1.0 + s[0] ** 2, 0.2], [0.2, 1.0]]),
        reward_rate=lambda s: -s[0] ** 2, discount_rate=discount_rate)


def _V(s):
    return s[0] ** 2 * s[1] + jnp.sin(s[1])


def _LV_by_hand(x, y):
    # ∇V = (2xy, x² + cos y), ∇²V = [[2y, 2x], [2x, −sin y]]
    drift = (-x + y) * 2 * x * y + (-y) * (x ** 2 + np.cos(y))
    trace = (1 + x ** 2) * 2 * y + 2 * 0.2 * 2 * x + 1.0 * (-np.sin(y))
    return drift + 0.5 * trace


def test_generator_matches_hand_formula():
    prob = _problem_2d()
    LV = jax.jit(generator(prob, _V))
    with jax.enable_x64(True):
        for x, y in [(0.3, -0.7), (-1.0, 1.0), (0.5, 0.25)]:
            assert float(LV(jnp.array([x, y]))) == pytest.approx(_LV_by_hand(x, y), abs=1e-13)


def test_hjb_operator_and_residual_consistent():
    prob = _problem_2d()
    pts = prob.domain.grid(5)
    x, y = pts[:, 0], pts[:, 1]
    V = x ** 2 * y + np.sin(y)
    expected = prob.discount_rate * V - _LV_by_hand(x, y) + x ** 2  # (γ − L)V − ρ̄
    r = residual(prob, _V, pts)
    assert r.dtype == np.float64 and r.shape == (25,)
    np.testing.assert_allclose(r, expected, atol=1e-13)
    with jax.enable_x64(True):
        tv = jax.jit(jax.vmap(hjb_operator(prob, _V)))(jnp.asarray(pts))
    # T V = (ρ̄ + LV)/γ, so γ(V − TV) is the residual
    np.testing.assert_allclose(prob.discount_rate * (V - np.asarray(tv)), r, atol=1e-13)


def test_closed_form_is_fixed_point_of_T():
    sp = problems.spec("lq2d")
    prob = sp.make()
    pts = prob.domain.grid(6)
    with jax.enable_x64(True):
        tv = np.asarray(jax.jit(jax.vmap(hjb_operator(prob, sp.lq.value_fn())))(jnp.asarray(pts)))
    np.testing.assert_allclose(tv, sp.lq.value(pts), rtol=1e-12, atol=1e-13)


def test_residual_rejects_bad_points():
    with pytest.raises(ValueError, match=r"points must have shape \(m, 2\)"):
        residual(_problem_2d(), _V, np.zeros((3, 3)))
