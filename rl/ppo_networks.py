"""PPO networks: a Gaussian actor and a value critic (separate MLPs), and an observation normaliser.

The actor is an MLP giving the mean of a diagonal Gaussian with a state-independent, learned log
standard deviation (PureJaxRL's continuous-action PPO). The critic is a separate MLP. Both take
the NORMALISED observation z = (s − m)/σ; the critic's value function for the losses is
``V(s) = critic(z(s))`` of the RAW observation s, so ∇V and the Hessian-vector products of the dTD
terms are taken with respect to s through the normaliser (DESIGN.md §4).

The activation must be twice differentiable for the dTD second-order term to mean anything: with
ReLU (the public code's choice) ∇²V = 0 almost everywhere and ½ΔsᵀHΔs vanishes identically.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu, "silu": jax.nn.silu, "gelu": jax.nn.gelu}


def _dense(width: int, scale: float) -> nn.Dense:
    return nn.Dense(width, kernel_init=nn.initializers.orthogonal(scale), bias_init=nn.initializers.zeros)


def _torso(z, hidden: Sequence[int], activation: str):
    """The hidden layers shared in shape by actor and critic; called inside a compact ``__call__``,
    so the Dense layers are named Dense_0, Dense_1, … of the calling module."""
    act = ACTIVATIONS[activation]
    for width in hidden:
        z = act(_dense(width, np.sqrt(2.0))(z))
    return z


class Actor(nn.Module):
    """z (..., n) → (mean (..., m), log_std (m,)) of a diagonal Gaussian policy."""

    action_size: int
    hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, z):
        z = _torso(z, self.hidden, self.activation)
        mean = _dense(self.action_size, 0.01)(z)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_size,))
        return mean, log_std


class Critic(nn.Module):
    """z (..., n) → value (...,)."""

    hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, z):
        z = _torso(z, self.hidden, self.activation)
        return _dense(1, 1.0)(z)[..., 0]


@struct.dataclass
class NormalizerState:
    """Running mean and variance of the observations (parallel/Chan update), float32.

    Attributes:
        mean: (n,); var: (n,) population variance; count: () number of observations seen.
    """

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def normalizer_init(obs_size: int) -> NormalizerState:
    return NormalizerState(jnp.zeros((obs_size,), jnp.float32), jnp.ones((obs_size,), jnp.float32),
                           jnp.zeros((), jnp.float32))


def normalizer_update(state: NormalizerState, obs: jax.Array) -> NormalizerState:
    """Fold a batch obs (..., n) into the running statistics (exact combination of two samples)."""
    x = obs.reshape(-1, obs.shape[-1])
    n_b = jnp.asarray(x.shape[0], jnp.float32)
    mean_b, var_b = jnp.mean(x, axis=0), jnp.var(x, axis=0)
    total = state.count + n_b
    delta = mean_b - state.mean
    mean = state.mean + delta * n_b / total
    # The prior var=1 at count=0 carries weight 0, so the first batch sets the statistics.
    m2 = state.var * state.count + var_b * n_b + delta**2 * state.count * n_b / total
    return NormalizerState(mean, m2 / total, total)


def normalize(state: NormalizerState | None, obs: jax.Array, eps: float = 1e-6) -> jax.Array:
    """z = (s − m)/√(v + eps); the identity when ``state`` is None. Statistics are constants."""
    if state is None:
        return obs
    mean = jax.lax.stop_gradient(state.mean)
    std = jnp.sqrt(jax.lax.stop_gradient(state.var) + eps)
    return (obs - mean) / std


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log N(action; mean, diag(e^{2 log_std})), summed over the last axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian: Σ (log σ + ½ log 2πe)."""
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)
