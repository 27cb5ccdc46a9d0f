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

The fused second-order pass (issue 32): :func:`taylor_mlp` carries three streams through the MLP
in one forward pass, the value f, the first directional derivative f′ = ∇f·Δ and the second
f″ = ΔᵀH_fΔ along one direction Δ, with the activations' σ′ and σ″ in closed form
(:data:`ACTIVATION_DERIVATIVES`). :class:`MLPValueFn` is a value function ``(params, s) -> V`` of the
raw state (the affine input map and an output scale around one MLP) that offers it as its
``taylor`` method; ``rl.losses`` uses that method wherever the dTD family needs ∇V·Δs and
ΔsᵀHΔs (mode ``"auto"``), and the nested jvp otherwise or on request.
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


def _tanh_derivatives(z):
    t = jnp.tanh(z)
    d1 = 1.0 - t * t
    return t, d1, -2.0 * t * d1


def _relu_derivatives(z):
    # σ′ as jax.nn.relu's own derivative (0 at z = 0); σ″ = 0 wherever it exists (all but z = 0).
    d1 = jnp.where(z > 0, jnp.ones_like(z), jnp.zeros_like(z))
    return jax.nn.relu(z), d1, jnp.zeros_like(z)


def _silu_derivatives(z):
    # σ = z·p with p = sigmoid(z), p′ = p(1 − p): σ′ = p(1 + z(1 − p)), σ″ = p(1 − p)(2 + z(1 − 2p)).
    p = jax.nn.sigmoid(z)
    q = 1.0 - p
    return z * p, p * (1.0 + z * q), p * q * (2.0 + z * (1.0 - 2.0 * p))


_GELU_C = float(np.sqrt(2.0 / np.pi))
_GELU_A = 0.044715


def _gelu_derivatives(z):
    # jax.nn.gelu's default (tanh) form σ = ½z(1 + t), t = tanh(u), u = c(z + a z³):
    # σ′ = ½(1 + t) + ½z(1 − t²)u′, σ″ = (1 − t²)(u′ + ½z(u″ − 2t u′²)), u′ = c(1 + 3az²), u″ = 6acz.
    c = jnp.asarray(_GELU_C, z.dtype)
    u = c * (z + _GELU_A * z**3)
    t = jnp.tanh(u)
    sech2 = 1.0 - t * t
    du = c * (1.0 + 3.0 * _GELU_A * z * z)
    d2u = 6.0 * _GELU_A * c * z
    return jax.nn.gelu(z), 0.5 * (1.0 + t) + 0.5 * z * sech2 * du, sech2 * (du + 0.5 * z * (d2u - 2.0 * t * du * du))


def _softplus_derivatives(z):
    # σ = log(1 + eᶻ): σ′ = sigmoid(z) = p, σ″ = p(1 − p).
    p = jax.nn.sigmoid(z)
    return jax.nn.softplus(z), p, p * (1.0 - p)


#: (σ(z), σ′(z), σ″(z)) in closed form for every activation of :data:`ACTIVATIONS` (the fused
#: second-order pass :func:`taylor_mlp`; tests/rl/test_networks.py checks each against autodiff).
ACTIVATION_DERIVATIVES = {"tanh": _tanh_derivatives, "relu": _relu_derivatives, "silu": _silu_derivatives,
                          "gelu": _gelu_derivatives, "softplus": _softplus_derivatives}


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


# ----------------------------------------------------------------------------- the fused second-order pass

def dense_layers(variables) -> list[dict]:
    """The Dense layers of an MLP's flax variables in order from input to output (Dense_0, Dense_1, …
    sorted by their number, not as strings), each {"kernel": (n_in, n_out), "bias": (n_out,)}."""
    layers = variables["params"] if "params" in variables else variables
    names = sorted((k for k in layers if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    return [layers[k] for k in names]


def taylor_mlp(variables, activation: str, x: jax.Array, dx: jax.Array, second_order: bool = True, *,
               stacked: bool = False):
    """One forward pass of an MLP with a scalar head (:class:`MLP`, :class:`Critic`) carrying the
    value and its first two directional derivatives along ``dx``.

    For f(x) = w_Lᵀh_{L−1} + b_L, h_l = σ(z_l), z_l = W_lᵀh_{l−1} + b_l, h_0 = x, the derivatives of
    every quantity along the line x + εΔ (Δ = ``dx``, a constant) are, per layer,

        z_l = W_lᵀh_{l−1} + b_l,   z_l′ = W_lᵀh_{l−1}′,   z_l″ = W_lᵀh_{l−1}″   (the bias only on the value)
        h_l = σ(z_l),              h_l′ = σ′(z_l)·z_l′,    h_l″ = σ″(z_l)·z_l′² + σ′(z_l)·z_l″

    with h_0′ = Δ and h_0″ = 0 (the input is the line itself, so z_1″ = 0 and the first layer has
    two streams), and σ′, σ″ in closed form (:data:`ACTIVATION_DERIVATIVES`). It returns
    (f, f′, f″) = (f(x), ∇f(x)·Δ, ΔᵀH_f(x)Δ): the values of the nested ``jax.jvp`` along Δ, in one
    pass whose reverse mode (``jax.grad`` with respect to ``variables``) costs ≈ 3 plain
    forward-and-backward passes (three streams through each matmul, forward and back).

    ``stacked``: the streams of a layer stacked on a leading axis, one matmul of 3× the rows per
    layer, instead of one matmul per stream (the default). Same flops and values; on the 2-core
    CPUs here the stacking and slicing cost more than the larger matmul saves
    (benchmarks/bench_critic.py measures both).

    Args:
      variables: the MLP's flax variables ({"params": {"Dense_0": …, …}}).
      activation: a name of :data:`ACTIVATIONS`.
      x, dx: (..., n) points and directions (dx a constant of the computation: stop-gradient).
      second_order: carry f″; ``False`` gives (f, f′, None) from two streams.

    Returns:
      (f (...,), f′ (...,), f″ (...,) or None).
    """
    check_activation(activation)
    sigma = ACTIVATION_DERIVATIVES[activation]
    layers = dense_layers(variables)
    dx = jax.lax.stop_gradient(dx)
    if stacked:
        return _taylor_stacked(layers, sigma, x, dx, second_order)
    h, h1, h2 = x, dx, None  # h_0, h_0′, h_0″ = 0 (None: a known zero)
    for i, layer in enumerate(layers):
        w = layer["kernel"]
        z, z1 = h @ w + layer["bias"], h1 @ w
        z2 = None if h2 is None else h2 @ w
        if i == len(layers) - 1:
            break
        h, s1, s2 = sigma(z)
        h1 = s1 * z1
        if second_order:
            h2 = s2 * z1 * z1 if z2 is None else s2 * z1 * z1 + s1 * z2
    return z[..., 0], z1[..., 0], (z2[..., 0] if second_order else None)


def _taylor_stacked(layers, sigma, x, dx, second_order: bool):
    """:func:`taylor_mlp` with the streams stacked: (k, ..., width) arrays, one matmul per layer."""
    h = jnp.stack([x, dx])  # (2, ..., n): h_0, h_0′ (h_0″ = 0)
    for i, layer in enumerate(layers):
        z = h @ layer["kernel"]
        z = jnp.concatenate([z[:1] + layer["bias"], z[1:]])  # the bias enters the value only
        if i == len(layers) - 1:
            break
        s0, s1, s2 = sigma(z[0])
        z1 = z[1]
        if not second_order:
            h = jnp.stack([s0, s1 * z1])
        elif z.shape[0] == 2:  # the first layer: z″ = 0
            h = jnp.stack([s0, s1 * z1, s2 * z1 * z1])
        else:
            h = jnp.stack([s0, s1 * z1, s2 * z1 * z1 + s1 * z[2]])
    out = z[..., 0]
    return out[0], out[1], (out[2] if second_order else None)


@dataclass(frozen=True, eq=False)
class MLPValueFn:
    """A value function of the RAW state ``V(params, s) = c·f_θ((s − shift)/scale)`` for an MLP f
    with a scalar head (:class:`MLP` or :class:`Critic`), with its fused second-order pass.

    ``shift``/``scale`` None: no input map (z = s); ``out_scale`` None: c = 1. The input map is affine
    with constant statistics (stop-gradient where they are the running normaliser's), so along a
    raw increment Δs the network's input moves by Δs/scale and (DESIGN.md §4)

        V = c·f(z),   ∇V·Δs = c·∇f(z)·(Δs/scale),   ΔsᵀH_VΔs = c·(Δs/scale)ᵀH_f(z)(Δs/scale).

    Calling it is the plain forward pass (``module.apply``), exactly as before; :meth:`taylor` is
    the three-stream pass rl.losses uses for the dTD terms.
    """

    module: nn.Module
    shift: object = None
    scale: object = None
    out_scale: object = None

    def inputs(self, s: jax.Array) -> jax.Array:
        return s if self.shift is None else affine(s, self.shift, self.scale)

    def __call__(self, params, s: jax.Array) -> jax.Array:
        v = self.module.apply(params, self.inputs(s))
        return v if self.out_scale is None else self.out_scale * v

    def taylor(self, params, s: jax.Array, ds: jax.Array, second_order: bool = True, *, stacked: bool = False):
        """(V(s), ∇V(s)·Δs, ΔsᵀH_V(s)Δs or None) for a batch s, ds (B, n) → (B,) each, in one
        forward pass (:func:`taylor_mlp`); Δs is a constant of the computation."""
        ds = jax.lax.stop_gradient(ds)
        dz = ds if self.scale is None else ds / self.scale
        out = taylor_mlp(params, self.module.activation, self.inputs(s), dz, second_order, stacked=stacked)
        if self.out_scale is None:
            return out
        return tuple(None if o is None else self.out_scale * o for o in out)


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

    def value_fn(self, scale=None) -> MLPValueFn:
        """This network as an :class:`MLPValueFn` (the same V, with the fused second-order pass),
        its output times ``scale`` (e.g. fit_value's traced value scale) when given."""
        out = jnp.float32(self.out_scale)
        return MLPValueFn(self.module, jnp.asarray(self.center, jnp.float32),
                          jnp.asarray(self.half_width, jnp.float32), out if scale is None else scale * out)

    def taylor(self, params, s: jax.Array, ds: jax.Array, second_order: bool = True):
        """(V, ∇V·Δs, ΔsᵀHΔs) for a batch (B, n) in one pass: :meth:`MLPValueFn.taylor`."""
        return self.value_fn().taylor(params, s, ds, second_order)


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
    return affine(obs, *normalizer_map(state, eps))


def normalizer_map(state: NormalizerState, eps: float = 1e-6) -> tuple[jax.Array, jax.Array]:
    """(shift, scale) = (m, √(v + eps)) of :func:`normalize`, both stop-gradient constants."""
    return jax.lax.stop_gradient(state.mean), jnp.sqrt(jax.lax.stop_gradient(state.var) + eps)


__all__ = ["ACTIVATIONS", "ACTIVATION_DERIVATIVES", "Actor", "Critic", "MLP", "MLPValueFn", "NormalizerState",
           "ValueNetwork", "affine", "check_activation", "check_hidden", "dense", "dense_layers", "gaussian_entropy",
           "gaussian_log_prob", "normalize", "normalizer_init", "normalizer_map", "normalizer_update", "taylor_mlp",
           "torso", "value_network"]
