"""Value networks: a flax linen MLP behind a fixed affine input/output normalisation (float32).

    V_θ(s) = out_scale · MLP_θ((s − center) / half_width)

The input map sends the box [lower, upper] to [−1, 1]ⁿ; it is a fixed (not learned) affine map,
so V is still differentiated with respect to the raw state s through it (DESIGN.md §4), and the
dTD terms ∇V·Δs, ΔsᵀHΔs are those of the raw state. ``out_scale`` sets the typical magnitude of V
(e.g. |ρ|/γ from the data) so that the network's raw output is O(1).

The activation must be twice differentiable for the dTD Hessian term to mean anything: with ReLU
(the public code's critic) ∇²V = 0 almost everywhere and ½ΔsᵀHΔs vanishes identically. The
default is tanh.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"tanh": jnp.tanh, "silu": jax.nn.silu, "softplus": jax.nn.softplus, "gelu": jax.nn.gelu,
               "relu": jax.nn.relu}


class MLP(nn.Module):
    """x (..., n) → (...,): Dense layers of ``hidden`` widths with ``activation``, then Dense(1)."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width, dtype=jnp.float32, param_dtype=jnp.float32)(x))
        return nn.Dense(1, dtype=jnp.float32, param_dtype=jnp.float32)(x)[..., 0]


@dataclass(frozen=True, eq=False)
class ValueNetwork:
    """A value function ``apply(params, s (n,)) -> ()`` (the signature rl.losses expects).

    Build with :func:`value_network`.
    """

    module: MLP
    center: np.ndarray  # (n,)
    half_width: np.ndarray  # (n,)
    out_scale: float

    @property
    def dim(self) -> int:
        return int(self.center.size)

    def init(self, key: jax.Array):
        return self.module.init(key, jnp.zeros((self.dim,), jnp.float32))

    def apply(self, params, s: jax.Array) -> jax.Array:
        """V_θ(s) for one state s (n,) → () (also works on (m, n) → (m,))."""
        x = (jnp.asarray(s, jnp.float32) - jnp.asarray(self.center, jnp.float32)) / jnp.asarray(self.half_width, jnp.float32)
        return jnp.float32(self.out_scale) * self.module.apply(params, x)

    __call__ = apply


def value_network(lower, upper, hidden: Sequence[int] = (64, 64), activation: str = "tanh",
                  out_scale: float = 1.0) -> ValueNetwork:
    """An MLP value network normalised to the box [lower, upper].

    Args:
      lower, upper: (n,) corners of the region the states live in (for R^n: a few stds).
      hidden: hidden layer widths (e.g. (256, 256) for the Brax-sized benchmark).
      activation: one of :data:`ACTIVATIONS` (twice differentiable unless ``"relu"``).
      out_scale: fixed output scale, > 0.
    """
    lo = np.atleast_1d(np.asarray(lower, np.float64))
    hi = np.atleast_1d(np.asarray(upper, np.float64))
    if lo.shape != hi.shape or lo.ndim != 1 or not np.all(hi > lo):
        raise ValueError(f"lower and upper must be (n,) with upper > lower, got {lo.tolist()} and {hi.tolist()}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    hidden = tuple(int(h) for h in hidden)
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {hidden}")
    if not (np.isfinite(out_scale) and out_scale > 0):
        raise ValueError(f"out_scale must be finite and > 0, got {out_scale!r}")
    return ValueNetwork(MLP(hidden, activation), 0.5 * (lo + hi), 0.5 * (hi - lo), float(out_scale))


__all__ = ["ACTIVATIONS", "MLP", "ValueNetwork", "value_network"]
