"""The generator L^π and the HJB operator T applied to any ``jax.numpy`` function V, by autodiff.

For a fixed-policy problem with averaged coefficients μ̄, D, ρ̄ and discount rate γ (paper §3,
DESIGN.md §2):

    L V(s) = μ̄(s)·∇V(s) + ½ D(s):∇²V(s),      T V = (ρ̄ + L V)/γ,

and V^π is the fixed point T V = V, i.e. (γ − L)V = ρ̄. ``residual`` returns (γ − L)V − ρ̄ on points,
in float64, which is 0 for the exact value (up to round-off for a closed form).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit.problem import FixedPolicyProblem

ValueFn = Callable[[jax.Array], jax.Array]


def generator(problem: FixedPolicyProblem, V: ValueFn) -> ValueFn:
    """L V as a function of one state s (n,) → (): μ̄·∇V + ½ tr(D ∇²V) (∇V by ``jax.grad``,
    ∇²V by ``jax.hessian``)."""
    grad, hess = jax.grad(V), jax.hessian(V)

    def LV(s):
        return jnp.dot(problem.drift(s), grad(s)) + 0.5 * jnp.sum(problem.diffusion(s) * hess(s))

    return LV


def hjb_operator(problem: FixedPolicyProblem, V: ValueFn) -> ValueFn:
    """T V as a function of one state: (ρ̄ + L V)/γ."""
    LV = generator(problem, V)
    g = problem.discount_rate
    return lambda s: (problem.reward_rate(s) + LV(s)) / g


def residual(problem: FixedPolicyProblem, V: ValueFn, points) -> np.ndarray:
    """(γ − L)V − ρ̄ at points (m, n) → (m,), float64 NumPy (jit + vmap under x64)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != problem.dim:
        raise ValueError(f"points must have shape (m, {problem.dim}), got {p.shape}")
    LV = generator(problem, V)
    g = problem.discount_rate

    def r(s):
        return g * V(s) - LV(s) - problem.reward_rate(s)

    with jax.enable_x64(True):
        return np.asarray(jax.jit(jax.vmap(r))(jnp.asarray(p)), dtype=np.float64)


__all__ = ["generator", "hjb_operator", "residual"]
