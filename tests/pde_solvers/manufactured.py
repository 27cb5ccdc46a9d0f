"""Manufactured fixed-policy problems with known V for the FEM/FD convergence tests.

Each V is a sum of products of cos(πk(s_i − lo_i)/L_i), so ∂V/∂n = 0 on every wall; the
diffusions are diagonal on the walls (an off-diagonal part, where present, vanishes there), so
the conormal condition n·(D∇V) = 0 holds too. ρ̄ = (γ − L)V is computed by autodiff.
"""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import Box, FixedPolicyProblem


def manufactured(lower, upper, value, drift, diffusion, discount_rate=1.0, name="manufactured"):
    """A FixedPolicyProblem whose exact solution is ``value``: ρ̄ = γV − μ̄·∇V − ½ D:∇²V."""

    def reward_rate(s):
        return (discount_rate * value(s) - drift(s) @ jax.grad(value)(s)
                - 0.5 * jnp.sum(diffusion(s) * jax.hessian(value)(s)))

    with jax.enable_x64(True):
        return FixedPolicyProblem(Box(lower, upper), drift, diffusion, reward_rate, discount_rate, name=name)


_JITTED = {}


def exact(value, points) -> np.ndarray:
    """value on points (m, n) in float64."""
    if value not in _JITTED:
        _JITTED[value] = jax.jit(jax.vmap(value))
    with jax.enable_x64(True):
        return np.asarray(_JITTED[value](jnp.asarray(points, dtype=jnp.float64)))


# --- 1-D: D = 0.4 + 0.2 sin(s) (div D = 0.2 cos s ≠ 0), drift 0.5 − 0.3 s ---------------------
LO1, HI1 = -1.0, 2.0


def v1(s):
    z = jnp.pi * (s[0] - LO1) / (HI1 - LO1)
    return jnp.cos(z) + 0.5 * jnp.cos(2 * z)


@lru_cache(maxsize=None)  # one construction (and jit compilation) per test session
def problem_1d():
    return manufactured([LO1], [HI1], v1, lambda s: jnp.array([0.5 - 0.3 * s[0]]),
                        lambda s: jnp.array([[0.4 + 0.2 * jnp.sin(s[0])]]), name="manufactured1d")


# --- 2-D: full, state-dependent D whose off-diagonal part vanishes on the walls ---------------
LO2, HI2 = np.array([-1.0, 0.0]), np.array([1.0, 1.5])


def v2(s):
    z = jnp.pi * (s - LO2) / (HI2 - LO2)
    return jnp.cos(z[0]) * jnp.cos(z[1]) + jnp.cos(2 * z[0]) + 0.5 * jnp.cos(z[1])


def drift2(s):
    return jnp.array([0.5 - 0.3 * s[0] + 0.2 * s[1], 0.1 - 0.4 * s[1]])


def diffusion2(s):
    z = jnp.pi * (s - LO2) / (HI2 - LO2)
    off = 0.1 * jnp.sin(z[0]) * jnp.sin(z[1])  # zero on every wall; |off| ≤ 0.1 keeps D SPD
    a = 0.4 + 0.2 * jnp.sin(s[0] + s[1])
    b = 0.3 + 0.1 * s[0] ** 2
    return jnp.array([[a, off], [off, b]])


@lru_cache(maxsize=None)
def problem_2d():
    return manufactured(LO2, HI2, v2, drift2, diffusion2, name="manufactured2d")


def l2_error(fn, value, box, points_per_axis) -> float:
    """‖fn − value‖_{L²(box)} by the mean over a uniform grid of cell centres times the volume."""
    axes = [lo + (np.arange(points_per_axis) + 0.5) * (hi - lo) / points_per_axis
            for lo, hi in zip(box.lower, box.upper)]
    pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=-1)
    err = fn(pts) - exact(value, pts)
    return float(np.sqrt(np.mean(err ** 2) * box.volume))


def fitted_order(hs, errors) -> float:
    """Slope of log(error) against log(h) by least squares."""
    return float(np.polyfit(np.log(hs), np.log(errors), 1)[0])
