"""Networks of the project: MLP value functions, PPO's Gaussian actor and critic, one normaliser.

Every network is a flax linen MLP built by one torso (:func:`torso`, one activation table
:data:`ACTIVATIONS`, one initialisation helper :func:`dense`) behind one input normalisation, the
affine map :func:`affine` z = (s − shift)/scale of the RAW state s:

- :func:`value_network` (policy evaluation on SDE samples, `rl.evaluation`): a fixed map that sends
  the box [lower, upper] to [−1, 1]ⁿ, and a fixed output scale, V_θ(s) = out_scale·MLP_θ(z(s));
- PPO (`rl.ppo`): a running mean/variance of the observations (:class:`NormalizerState`,
  :func:`normalize`), shift = m, scale = √(v + eps), held constant (stop-gradient).

Either way V is differentiated with respect to the raw state through the map, so the dTD terms
∇V·Δs and ΔsᵀHΔs are those of the raw state (DESIGN.md §4).

The activation must be twice differentiable for the dTD Hessian term to mean anything: with ReLU
(the public code's choice) ∇²V = 0 almost everywhere and ½ΔsᵀHΔs vanishes identically. The
default is tanh.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu, "silu": jax.nn.silu, "gelu": jax.nn.gelu,
               "softplus": jax.nn.softplus}


def check_activation(activation: str) -> None:
    """ValueError naming the valid activations unless ``activation`` is one of them."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; valid: {', '.join(ACTIVATIONS)}")


def check_hidden(name: str, hidden) -> tuple[int, ...]:
    """``hidden`` as a tuple of positive ints (the one coercion); ValueError naming ``name`` otherwise."""
    try:
        widths = tuple(hidden)
    except TypeError:
        raise ValueError(f"{name} must be a non-empty sequence of positive integers, got {hidden!r}") from None
    if not widths or any(isinstance(h, bool) or int(h) != h or h < 1 for h in widths):
        raise ValueError(f"{name} must be a non-empty sequence of positive integers, got {hidden!r}")
    return tuple(int(h) for h in widths)


def dense(width: int, scale: float | None = None) -> nn.Dense:
    """A float32 Dense layer: orthogonal(scale) kernel and zero bias (PPO), or flax's default
    (LeCun normal kernel, zero bias) when ``scale`` is None (value_network)."""
    if scale is None:
        return nn.Dense(width, dtype=jnp.float32, param_dtype=jnp.float32)
    return nn.Dense(width, dtype=jnp.float32, param_dtype=jnp.float32,
                    kernel_init=nn.initializers.orthogonal(scale), bias_init=nn.initializers.zeros)


def torso(z, hidden: Sequence[int], activation: str, scale: float | None = None):
    """The hidden layers of every network here; called inside a compact ``__call__``, so the Dense
    layers are named Dense_0, Dense_1, … of the calling module."""
    act = ACTIVATIONS[activation]
    for width in hidden:
        z = act(dense(width, scale)(z))
    return z


def affine(s: jax.Array, shift, scale) -> jax.Array:
    """The one input normalisation z = (s − shift)/scale."""
    return (s - shift) / scale


# ----------------------------------------------------------------------------- value networks

class MLP(nn.Module):
    """x (..., n) → (...,): Dense layers of ``hidden`` widths with ``activation``, then Dense(1)."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        x = torso(x, self.hidden, self.activation)  # first: flax names layers in order of creation
        return dense(1)(x)[..., 0]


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
        x = affine(jnp.asarray(s, jnp.float32), jnp.asarray(self.center, jnp.float32),
                   jnp.asarray(self.half_width, jnp.float32))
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
    check_activation(activation)
    hidden = check_hidden("hidden", hidden)
    if not (np.isfinite(out_scale) and out_scale > 0):
        raise ValueError(f"out_scale must be finite and > 0, got {out_scale!r}")
    return ValueNetwork(MLP(hidden, activation), 0.5 * (lo + hi), 0.5 * (hi - lo), float(out_scale))


# ----------------------------------------------------------------------------- PPO networks

class Actor(nn.Module):
    """z (..., n) → (mean (..., m), log_std (m,)) of a diagonal Gaussian policy (PureJaxRL's
    continuous-action PPO: a state-independent, learned log standard deviation)."""

    action_size: int
    hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, z):
        z = torso(z, self.hidden, self.activation, np.sqrt(2.0))
        mean = dense(self.action_size, 0.01)(z)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_size,))
        return mean, log_std


class Critic(nn.Module):
    """z (..., n) → value (...,), a separate MLP from the actor."""

    hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, z):
        z = torso(z, self.hidden, self.activation, np.sqrt(2.0))
        return dense(1, 1.0)(z)[..., 0]


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log N(action; mean, diag(e^{2 log_std})), summed over the last axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian: Σ (log σ + ½ log 2πe)."""
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)


# ----------------------------------------------------------------------------- running normaliser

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
    return affine(obs, jax.lax.stop_gradient(state.mean), jnp.sqrt(jax.lax.stop_gradient(state.var) + eps))


__all__ = ["ACTIVATIONS", "Actor", "Critic", "MLP", "NormalizerState", "ValueNetwork", "affine", "check_activation",
           "check_hidden", "dense", "gaussian_entropy", "gaussian_log_prob", "normalize", "normalizer_init",
           "normalizer_update", "torso", "value_network"]
