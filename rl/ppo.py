"""PPO with a pluggable critic loss (any PPO critic of the rl.losses registry) on Brax, PureJaxRL style.

One update (per seed) reads top to bottom:

1. **collect**: ``num_steps`` steps of ``num_envs`` vmapped environments (`rl.envs`) under the
   Gaussian policy; each transition keeps s, a, r, s′ (= ``info["final_obs"]``, the successor
   BEFORE any auto-reset), and the terminated / truncated / reset flags;
2. **normalise** (optional): fold the rollout's observations into the running statistics;
3. **advantages**: GAE with truncation treated as truncation (paper §6, DESIGN.md §4):
   δ_t = r_t + γ_d (1 − terminated_t) V(s′_t) − V(s_t), bootstrapping from the pre-reset s′ on a
   time-limit step, and A_t = δ_t + γ_d λ (1 − done_t) A_{t+1} (the recursion stops at every
   episode end); the TD target is the return A_t + V(s_t);
4. **update**: ``num_epochs`` passes over shuffled minibatches of the clipped surrogate
   −E[min(ρA, clip(ρ, 1 ± ε)A)] − c_ent·H(π) + c_vf·critic_loss, where the critic loss is
   ``rl.losses.get(critic, beta)`` on the batch {obs: s, next_obs: s′, reward: r, terminal,
   successor: 1 − done, target: GAE return}. Its TD part regresses V(s) on the GAE return; its dTD
   part uses Δs = s′ − s, masked where s′ is not the successor of s (termination, truncation).
   V is ``critic(normalise(s))`` of the raw observation, so ∇V and ΔsᵀHΔs are taken through the
   normaliser.

Each step is a top-level pure function, tested on its own: :func:`rollout` (collect),
:func:`gae` (advantages), :func:`clipped_surrogate_loss`, :func:`ppo_objective` and
:func:`ppo_loss` (the loss), :func:`sgd_epoch` (one pass over shuffled minibatches) and
:func:`update` (one PPO update). `make_trainer` binds them to a configuration and returns jitted
``init(keys)`` and ``chunk(state)`` (a ``lax.scan`` over ``updates_per_chunk`` updates), both
vmapped over seeds; `rl.train_loop.run_training` drives them and does the host-side work between
chunks. The critic loss comes from the registry ``rl.losses.LOSSES``; a critic whose spec
``needs == "previous"`` also gets ``prev_obs`` = s_{t−1} and ``prev_successor`` in its batch
(:func:`previous_states`).

References:
  Schulman et al. (2017), PPO; Lu et al. (2022), PureJaxRL; the paper's §6 and Tables 2–3.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from hjb_toolkit.simulate import check_seed
from rl import envs as rl_envs
from rl import losses as rl_losses
from rl import networks as nets

#: PPOConfig fields passed to the critic loss as options (config field → loss keyword), to every
#: critic whose loss accepts the keyword.
CRITIC_OPTIONS = {"dtd_second_order": "second_order", "dtd_target_state": "target_state"}
#: Values of PPOConfig.dtd_target_values.
TARGET_VALUES = ("live", "rollout")
#: PPOConfig fields that are traced inputs of the compiled chunk (:func:`hyperparameters`), so
#: runs differing only in them share one compiled program. β and the discount only for the
#: critics with a fused implementation (``rl.losses.LOSSES[name].fused``, `rl.losses.fused_names`;
#: the others bake them in); total_timesteps enters through the learning-rate schedule's length
#: and through chunk_updates, which stays a shape.
RUNTIME_FIELDS = ("learning_rate", "clip_range", "ent_coef", "vf_coef", "gae_lambda", "discount", "max_grad_norm",
                  "normalize_advantage", "beta")


@dataclass(frozen=True)
class PPOConfig:
    """Everything that defines a PPO run. Table 2's hyperparameters are marked (T2)."""

    env: str = "hopper"
    """Environment, a name of the registry rl.envs.ENVS (hopper, halfcheetah, ant, humanoid)."""
    critic: str = "td"
    """Critic loss, a PPO critic of the registry rl.losses.LOSSES (rl.losses.critic_names())."""
    beta: float | None = None
    """(T2) mixture ratio β ∈ [0, 1] of the beta-* critics; None for td."""
    noise: float = 0.0
    """Process-noise coefficient: x ← x + noise·|x|·N(0, 1) at every step (paper: 0, 0.01, 0.05)."""
    noise_target: str = "state"
    """"state" (q, qd of the simulator: an SDE) or "obs" (observation only, the public code)."""
    backend: str = "generalized"
    """Brax physics backend (the paper: generalized)."""
    episode_length: int = 1000
    """Steps after which an episode is truncated."""
    num_envs: int = 64
    """(T2) Parallel environments per seed."""
    total_timesteps: int = 2_500_000
    """Environment steps per seed (rounded up to whole chunks)."""
    num_steps: int = 32
    """(T2) Environment steps per update per environment (unroll length)."""
    num_epochs: int = 7
    """(T2) Passes over the batch per update."""
    minibatch_size: int = 512
    """(T2) Transitions per gradient step; must divide num_envs·num_steps."""
    learning_rate: float = 1.18e-3
    """(T2) Adam step size (annealed linearly to 0 when anneal_lr)."""
    anneal_lr: bool = True
    """Linear learning-rate decay to 0 over the run (public code)."""
    normalize_advantage: bool = False
    """(T2) Standardise advantages per minibatch."""
    gae_lambda: float = 0.886
    """(T2) GAE λ ∈ [0, 1]."""
    clip_range: float = 0.439
    """(T2) PPO ratio clip ε ≥ 0."""
    ent_coef: float = 0.121
    """(T2) Entropy bonus weight."""
    vf_coef: float = 0.049
    """(T2) Critic loss weight."""
    discount: float = 0.99
    """Discrete discount γ_d ∈ (0, 1) per step; the continuous rate is γ = −log(γ_d)/Δt."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip (public code); inf disables it."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden widths of both the actor and the critic MLP."""
    activation: str = "tanh"
    """A name of rl.networks.ACTIVATIONS: tanh, relu, silu, gelu, softplus (relu makes the dTD Hessian term vanish)."""
    normalize_obs: bool = False
    """Running mean/variance observation normalisation (V differentiated through it)."""
    dtd_second_order: bool = True
    """Include ½ΔsᵀHΔs in the dTD terms (False: the ODE variant)."""
    dtd_target_state: str = "next"
    """dTD target V̄(s′) ("next", the paper) or V̄(s) ("current", the public code)."""
    dtd_target_values: str = "live"
    """V̄ in the dTD target: "live" (the critic being trained, one forward pass per SGD step, the
    paper's code) or "rollout" (frozen per update at the critic values the rollout computed for
    GAE, as the GAE return is); "rollout" applies only to the critics with a fused implementation
    (rl.losses.fused_names())."""
    seed: int = 0
    """Base seed; seed k of num_seeds uses fold_in(PRNGKey(seed), k)."""
    num_seeds: int = 1
    """Independent seeds, vmapped in one process."""
    updates_per_chunk: int = 10
    """Updates per jitted call; between calls the host logs, checks for NaN and checkpoints."""

    def __post_init__(self):
        rl_envs.check_env_args(self.env, self.noise, self.noise_target, self.backend, self.episode_length)
        rl_losses.spec(self.critic, among=rl_losses.critic_names(), what="critic")
        rl_losses.check_beta_for(self.critic, self.beta)
        for name in ("num_envs", "total_timesteps", "num_steps", "num_epochs", "minibatch_size",
                     "num_seeds", "updates_per_chunk"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.batch_size % self.minibatch_size:
            raise ValueError(f"minibatch_size ({self.minibatch_size}) must divide num_envs*num_steps "
                             f"({self.batch_size})")
        if not (0.0 < self.discount < 1.0):
            raise ValueError(f"discount must be in (0, 1) (γ_d per step), got {self.discount}")
        if not (0.0 <= self.gae_lambda <= 1.0):
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        for name in ("learning_rate", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("clip_range", "ent_coef", "vf_coef"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        check_seed(self.seed)
        nets.check_activation(self.activation)
        # The one coercion of hidden_sizes (a JSON list, a CLI tuple): a hashable tuple of ints.
        object.__setattr__(self, "hidden_sizes", nets.check_hidden("hidden_sizes", self.hidden_sizes))
        if self.dtd_target_state not in rl_losses.TARGET_STATES:
            raise ValueError(f"unknown dtd_target_state {self.dtd_target_state!r}; "
                             f"valid: {', '.join(rl_losses.TARGET_STATES)}")
        if self.dtd_target_values not in TARGET_VALUES:
            raise ValueError(f"unknown dtd_target_values {self.dtd_target_values!r}; valid: {', '.join(TARGET_VALUES)}")
        if self.dtd_target_values == "rollout" and self.critic not in rl_losses.fused_names():
            raise ValueError(f"dtd_target_values='rollout' applies only to the critics "
                             f"{sorted(rl_losses.fused_names())}, "
                             f"not {self.critic!r}")

    # -- derived sizes ---------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """Transitions per update per seed: num_envs·num_steps."""
        return self.num_envs * self.num_steps

    @property
    def num_minibatches(self) -> int:
        return self.batch_size // self.minibatch_size

    @property
    def chunk_updates(self) -> int:
        """Updates per jitted chunk (updates_per_chunk, capped by the run's length)."""
        return min(self.updates_per_chunk, math.ceil(self.total_timesteps / self.batch_size))

    @property
    def num_chunks(self) -> int:
        return math.ceil(math.ceil(self.total_timesteps / self.batch_size) / self.chunk_updates)

    @property
    def num_updates(self) -> int:
        """Updates per seed actually run: whole chunks covering total_timesteps."""
        return self.num_chunks * self.chunk_updates

    @property
    def steps_per_chunk(self) -> int:
        return self.chunk_updates * self.batch_size

    # -- construction ----------------------------------------------------------------------
    def replace(self, **changes) -> "PPOConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PPOConfig":
        return cls(**d)


@struct.dataclass
class TrainState:
    """Per-seed training state (a pytree; the trainer adds a leading seed axis)."""

    params: dict
    opt_state: Any
    normalizer: nets.NormalizerState
    env_state: Any
    rng: jax.Array
    update: jax.Array


@dataclass(frozen=True, eq=False)
class Trainer:
    """Jitted, seed-vmapped pieces of a PPO run (build with `make_trainer`).

    Attributes:
        config: the run's configuration.
        env: the `rl.envs.NoisyEnv`.
        dt: seconds per environment step Δt.
        obs_size, action_size: sizes of s and a.
        init: keys (num_seeds, 2) → TrainState with leading seed axis (jitted).
        chunk: (TrainState, hyperparameters(config)) → (TrainState, metrics dict of
            (num_seeds, chunk_updates) arrays) (jitted; the hyperparameters are traced, shared by
            the seeds).
        actor, critic: the flax modules.
    """

    config: PPOConfig
    env: Any
    dt: float
    obs_size: int
    action_size: int
    init: Callable
    chunk: Callable
    actor: Any
    critic: Any

    def seed_keys(self) -> jax.Array:
        base = jax.random.PRNGKey(self.config.seed)
        return jnp.stack([jax.random.fold_in(base, k) for k in range(self.config.num_seeds)])

    @property
    def discount_rate(self) -> float:
        """γ = −log(γ_d)/Δt, the continuous discount rate the dTD terms assume (paper §6.1)."""
        return -math.log(self.config.discount) / self.dt


# ----------------------------------------------------------------------------- runtime hyperparameters

def runtime_fields(config: PPOConfig) -> tuple[str, ...]:
    """The fields of :data:`RUNTIME_FIELDS` that are traced for ``config``'s critic."""
    if rl_losses.LOSSES[config.critic].fused is not None:
        return RUNTIME_FIELDS
    return tuple(f for f in RUNTIME_FIELDS if f not in ("beta", "discount"))


def hyperparameters(config: PPOConfig) -> dict:
    """The chunk's runtime inputs: a flat dict of numpy scalars (float32; the flag bool; the
    schedule length int32). Derived values (1 ± ε, 1 − β, γ_d·λ) are rounded once from Python
    floats, as the constants they replace were; a seeded run matches the baked-in program to
    float32 round-off, not bit for bit (XLA folded those constants; docs/DESIGN.md §8)."""
    cfg = config
    beta = 0.0 if cfg.beta is None else float(cfg.beta)
    f32 = np.float32
    return {"learning_rate": f32(cfg.learning_rate),
            "lr_steps": np.int32(cfg.num_updates * cfg.num_epochs * cfg.num_minibatches),
            "clip_low": f32(1.0 - cfg.clip_range), "clip_high": f32(1.0 + cfg.clip_range),
            "ent_coef": f32(cfg.ent_coef), "vf_coef": f32(cfg.vf_coef), "max_grad_norm": f32(cfg.max_grad_norm),
            "normalize_advantage": np.bool_(cfg.normalize_advantage),
            "discount": f32(cfg.discount), "discount_lambda": f32(cfg.discount * cfg.gae_lambda),
            "beta": f32(beta), "one_minus_beta": f32(1.0 - beta)}


def compile_key(config: PPOConfig) -> PPOConfig:
    """The configuration that determines the compiled chunk: ``config`` with the seed and the
    runtime fields (:func:`runtime_fields`) at fixed values and total_timesteps reduced to one
    chunk of the same length. Runs with equal keys share one trainer and one compiled program."""
    defaults = {f.name: f.default for f in dataclasses.fields(PPOConfig)}
    fixed = {name: defaults[name] for name in runtime_fields(config)}
    if "beta" in fixed and rl_losses.LOSSES[config.critic].takes_beta:
        fixed["beta"] = 0.5
    return config.replace(seed=0, total_timesteps=config.chunk_updates * config.batch_size, **fixed)


# ----------------------------------------------------------------------------- the critic loss

def _probe_batch(needs: str) -> dict:
    """Abstract shapes of the batch PPO hands its critic (one row, one dimension)."""
    row, state = jax.ShapeDtypeStruct((1,), jnp.float32), jax.ShapeDtypeStruct((1, 1), jnp.float32)
    batch = {"obs": state, "next_obs": state, "reward": row, "terminal": row, "successor": row, "target": row}
    if needs == "previous":
        batch.update(prev_obs=state, prev_successor=row)
    return batch


def _accepts(loss: rl_losses.Loss, option: str, value, needs: str) -> bool:
    """Whether ``loss`` takes the keyword ``option``: its signature says so, or, for a β-mixture
    (``**opts``, `rl.losses.mix`), one abstract trace on a one-row batch does."""
    params = inspect.signature(loss).parameters
    if option in params:
        return True
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return False
    value_fn = lambda p, s: p * jnp.sum(s)  # noqa: E731
    try:
        jax.eval_shape(lambda p, b: loss(value_fn, p, b, discount=0.5, **{option: value}),
                       jax.ShapeDtypeStruct((), jnp.float32), _probe_batch(needs))
    except TypeError as e:
        if "accepted by neither" in str(e):
            return False
        raise
    return True


def critic_loss_fn(config: PPOConfig) -> Callable:
    """The critic loss of ``config`` with its options bound: loss(value_fn, params, batch) -> (l, m).

    The loss is the fused implementation of the critic's registry entry
    (``rl.losses.LOSSES[config.critic].fused``) if it has one, else ``rl.losses.get(config.critic,
    config.beta)``; each of :data:`CRITIC_OPTIONS` whose keyword the loss accepts is passed from its
    config field: ``bound(value_fn, params, batch, hparams=None)``.

    With ``hparams`` (:func:`hyperparameters`, traced) the fused critics take β and the discount
    from it; without, from ``config``. Other critics always use ``config``'s.
    """
    fused = rl_losses.LOSSES[config.critic].fused
    loss = fused if fused is not None else rl_losses.get(config.critic, config.beta)
    needs = rl_losses.LOSSES[config.critic].needs
    opts = {option: getattr(config, field) for field, option in CRITIC_OPTIONS.items()
            if _accepts(loss, option, getattr(config, field), needs)}

    def bound(value_fn, params, batch, hparams=None):
        if fused is None:
            return loss(value_fn, params, batch, discount=config.discount, **opts)
        hp = hyperparameters(config) if hparams is None else hparams
        mixing = {} if config.critic == "td" else {"beta": hp["beta"], "one_minus_beta": hp["one_minus_beta"]}
        return loss(value_fn, params, batch, discount=hp["discount"], **mixing, **opts)

    return bound


def value_function(critic: nets.Critic, normalizer: nets.NormalizerState | None) -> nets.MLPValueFn:
    """V(params, s) = critic(normalise(s)) of the RAW observation s (the losses' value_fn).

    An ``rl.networks.MLPValueFn``: called, the plain forward pass; its ``taylor`` method is the
    fused second-order pass the dTD critics use by default (``rl.losses.MODES``), through the
    normaliser's constant affine map."""
    if normalizer is None:
        return nets.MLPValueFn(critic)
    shift, scale = nets.normalizer_map(normalizer)
    return nets.MLPValueFn(critic, shift, scale)


# ----------------------------------------------------------------------------- collect

def rollout(env, actor: nets.Actor, actor_params, normalizer: nets.NormalizerState | None, env_state,
            key: jax.Array, num_steps: int) -> tuple[Any, dict]:
    """``num_steps`` steps of the batched environments under the Gaussian policy.

    The action a = mean + σ·ξ is stored unclipped (its log-probability is the policy's), the
    environment gets clip(a, −1, 1).

    Returns:
        (env_state after the last step, trajectory: time-major dict with obs (T, E, n),
        action (T, E, m), reward, terminated, done (T, E), final_obs (T, E, n) = s′ before any
        auto-reset, episode_return (T, E)).
    """

    def env_step(env_state, key):
        obs = env_state.obs
        mean, log_std = actor.apply(actor_params, nets.normalize(normalizer, obs))
        action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        next_state = jax.vmap(env.step)(env_state, jnp.clip(action, -1.0, 1.0))
        info = next_state.info
        transition = {"obs": obs, "action": action, "reward": next_state.reward,
                      "terminated": info["terminated"], "done": next_state.done,
                      "final_obs": info["final_obs"], "episode_return": info["episode_return"]}
        return next_state, transition

    return jax.lax.scan(env_step, env_state, jax.random.split(key, num_steps))


def previous_states(obs: jax.Array, done: jax.Array) -> tuple[jax.Array, jax.Array]:
    """s_{t−1} of every transition of a time-major rollout, for the critics that need it.

    Args:
        obs: (T, E, n) states s_t; done: (T, E) 1.0 where the episode ended at step t (s_{t+1} is
            then a reset state, not the successor of s_t).

    Returns:
        (prev_obs (T, E, n) = s_{t−1} (s_0 itself at t = 0), prev_successor (T, E) = 1.0 where
        s_t is the true successor of s_{t−1}: 0 at the first step of the rollout and of every
        episode).
    """
    prev_obs = jnp.concatenate([obs[:1], obs[:-1]], axis=0)
    prev_successor = jnp.concatenate([jnp.zeros_like(done[:1]), 1.0 - done[:-1]], axis=0)
    return prev_obs, prev_successor


# ----------------------------------------------------------------------------- advantages

def gae(reward, value, next_value, terminated, done, discount: float, lam: float, *, discount_lambda=None):
    """Generalised advantage estimation over a rollout, time-major (T, E) arrays.

    δ_t = r_t + γ_d (1 − terminated_t) V(s′_t) − V(s_t);  A_t = δ_t + γ_d λ (1 − done_t) A_{t+1},
    with s′_t the successor of s_t before any auto-reset (so a truncated step bootstraps from its
    true final state), A_T = 0. ``discount_lambda`` (traced) replaces the product γ_d·λ.

    Returns:
        (advantages (T, E), returns = advantages + value (T, E)).
    """
    delta = reward + discount * (1.0 - terminated) * next_value - value
    decay = discount * lam if discount_lambda is None else discount_lambda

    def backward(carry, x):
        d, end = x
        adv = d + decay * (1.0 - end) * carry
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(delta[0]), (delta, done), reverse=True)
    return adv, adv + value


# ----------------------------------------------------------------------------- the loss

def clipped_surrogate_loss(ratio: jax.Array, advantage: jax.Array, clip_range: float) -> jax.Array:
    """PPO's policy loss −E[min(ρA, clip(ρ, 1 − ε, 1 + ε)A)] over a minibatch (B,) (Schulman et al. eq. 7)."""
    return clipped_surrogate_between(ratio, advantage, 1.0 - clip_range, 1.0 + clip_range)


def clipped_surrogate_between(ratio: jax.Array, advantage: jax.Array, low, high) -> jax.Array:
    """:func:`clipped_surrogate_loss` with the clip bounds given: −E[min(ρA, clip(ρ, low, high)A)]."""
    surrogate = jnp.minimum(ratio * advantage, jnp.clip(ratio, low, high) * advantage)
    return -jnp.mean(surrogate)


def approx_kl(log_ratio: jax.Array) -> jax.Array:
    """E[(ρ − 1) − log ρ] ≥ 0, an unbiased low-variance estimate of KL(π_old ‖ π) (Schulman's k3)."""
    return jnp.mean((jnp.exp(log_ratio) - 1.0) - log_ratio)


def ppo_objective(policy_loss, value_loss, entropy, vf_coef: float, ent_coef: float):
    """The minimised total: policy_loss + c_vf·value_loss − c_ent·entropy."""
    return policy_loss + vf_coef * value_loss - ent_coef * entropy


def critic_batch(minibatch: dict) -> dict:
    """The critic loss's batch (rl.losses keys) from PPO's minibatch: s, s′, r, terminal,
    successor = 1 − done, target = the GAE return, and prev_obs/prev_successor and bootstrap_value
    (the rollout's V̄ of the dTD target state, ``dtd_target_values="rollout"``) when present."""
    batch = {"obs": minibatch["obs"], "next_obs": minibatch["final_obs"], "reward": minibatch["reward"],
             "terminal": minibatch["terminated"], "successor": 1.0 - minibatch["done"],
             "target": minibatch["return"]}
    for key in ("prev_obs", "prev_successor", "bootstrap_value"):
        if key in minibatch:
            batch[key] = minibatch[key]
    return batch


def ppo_loss(params: dict, normalizer: nets.NormalizerState | None, minibatch: dict, *, actor: nets.Actor,
             critic: nets.Critic, critic_loss: Callable, config: PPOConfig,
             hparams: dict | None = None) -> tuple[jax.Array, dict]:
    """PPO's loss on one minibatch: clipped surrogate − c_ent·entropy + c_vf·critic loss.

    Args:
        params: {"actor": ..., "critic": ...}.
        normalizer: the observation statistics (None: no normalisation).
        minibatch: (B, ...) arrays obs, action, logp (of the behaviour policy), advantage, return,
            final_obs, reward, terminated, done (and prev_obs, prev_successor if collected).
        critic_loss: ``loss(value_fn, params, batch) -> (loss, metrics)`` (`critic_loss_fn`).
        config: supplies clip_range, ent_coef, vf_coef, normalize_advantage, unless ``hparams``
            (:func:`hyperparameters`, possibly traced) is given.

    Returns:
        (total, metrics: policy_loss, value_loss, entropy, approx_kl, loss).
    """
    z = nets.normalize(normalizer, minibatch["obs"])
    mean, log_std = actor.apply(params["actor"], z)
    logp = nets.gaussian_log_prob(mean, log_std, minibatch["action"])
    log_ratio = logp - minibatch["logp"]
    ratio = jnp.exp(log_ratio)
    hp = hyperparameters(config) if hparams is None else hparams
    adv = minibatch["advantage"]
    adv = jnp.where(hp["normalize_advantage"], (adv - adv.mean()) / (adv.std() + 1e-8), adv)
    policy_loss = clipped_surrogate_between(ratio, adv, hp["clip_low"], hp["clip_high"])
    entropy = jnp.mean(nets.gaussian_entropy(log_std))
    value_loss, _ = critic_loss(value_function(critic, normalizer), params["critic"], critic_batch(minibatch),
                                hparams=hp)
    total = ppo_objective(policy_loss, value_loss, entropy, hp["vf_coef"], hp["ent_coef"])
    return total, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
                   "approx_kl": approx_kl(log_ratio), "loss": total}


# ----------------------------------------------------------------------------- one update

def sgd_epoch(carry: tuple, key: jax.Array, *, batch: dict, loss_fn: Callable, tx: optax.GradientTransformation,
              normalizer: nets.NormalizerState | None, config: PPOConfig) -> tuple[tuple, dict]:
    """One pass over the batch (B, ...) in shuffled minibatches, one Adam step each.

    ``carry`` = (params, opt_state); ``loss_fn(params, normalizer, minibatch) -> (loss, metrics)``.
    Returns ((params, opt_state), metrics stacked over minibatches, with grad_norm).
    """
    perm = jax.random.permutation(key, config.batch_size)
    minibatches = jax.tree.map(
        lambda x: x[perm].reshape((config.num_minibatches, config.minibatch_size) + x.shape[1:]), batch)

    def sgd_step(carry, mb):
        params, opt_state = carry
        grads, metrics = jax.grad(loss_fn, has_aux=True)(params, normalizer, mb)
        updates, opt_state = tx.update(grads, opt_state, params)
        metrics["grad_norm"] = optax.global_norm(grads)
        return (optax.apply_updates(params, updates), opt_state), metrics

    return jax.lax.scan(sgd_step, carry, minibatches)


def update(ts: TrainState, _=None, *, env, actor: nets.Actor, critic: nets.Critic, critic_loss: Callable,
           tx: optax.GradientTransformation | None, config: PPOConfig,
           hparams: dict | None = None) -> tuple[TrainState, dict]:
    """One PPO update of one seed: collect, normalise, advantages, ``num_epochs`` SGD epochs.

    ``hparams`` (:func:`hyperparameters`, traced in the trainer's chunk) supplies the runtime
    hyperparameters, and then ``tx`` may be None (it is built by ``optimizer(config, hparams)``);
    without it they are ``config``'s.

    Returns (the next TrainState, metrics averaged over the update's minibatches, plus episodes,
    return_sum, value_mean, value_std (of V over the rollout) and params_finite).
    """
    cfg = config
    hp = hyperparameters(cfg) if hparams is None else hparams
    if tx is None:
        tx = optimizer(cfg, hp)
    rng, k_roll, k_sgd = jax.random.split(ts.rng, 3)

    def used(normalizer):
        return normalizer if cfg.normalize_obs else None

    # -- collect
    env_state, traj = rollout(env, actor, ts.params["actor"], used(ts.normalizer), ts.env_state, k_roll,
                              cfg.num_steps)
    if rl_losses.LOSSES[cfg.critic].needs == "previous":
        traj["prev_obs"], traj["prev_successor"] = previous_states(traj["obs"], traj["done"])

    # -- normalise, then evaluate the batch under the statistics the update will use
    normalizer = nets.normalizer_update(ts.normalizer, traj["obs"]) if cfg.normalize_obs else ts.normalizer
    norm = used(normalizer)
    values = critic.apply(ts.params["critic"], nets.normalize(norm, traj["obs"]))
    next_values = critic.apply(ts.params["critic"], nets.normalize(norm, traj["final_obs"]))
    mean, log_std = actor.apply(ts.params["actor"], nets.normalize(norm, traj["obs"]))
    traj["logp"] = nets.gaussian_log_prob(mean, log_std, traj["action"])

    # -- advantages
    advantage, returns = gae(traj["reward"], values, next_values, traj["terminated"], traj["done"],
                             hp["discount"], None, discount_lambda=hp["discount_lambda"])
    traj["advantage"], traj["return"] = advantage, returns
    if cfg.dtd_target_values == "rollout":
        traj["bootstrap_value"] = next_values if cfg.dtd_target_state == "next" else values

    # -- update
    flat = {k: v.reshape((cfg.batch_size,) + v.shape[2:]) for k, v in traj.items() if k != "episode_return"}
    loss_fn = functools.partial(ppo_loss, actor=actor, critic=critic, critic_loss=critic_loss, config=cfg,
                                hparams=hp)
    epoch = functools.partial(sgd_epoch, batch=flat, loss_fn=loss_fn, tx=tx, normalizer=norm, config=cfg)
    (params, opt_state), metrics = jax.lax.scan(epoch, (ts.params, ts.opt_state),
                                                jax.random.split(k_sgd, cfg.num_epochs))
    metrics = jax.tree.map(jnp.mean, metrics)
    ended = traj["done"]
    metrics["episodes"] = jnp.sum(ended)
    metrics["return_sum"] = jnp.sum(ended * traj["episode_return"])
    metrics["value_mean"] = jnp.mean(values)
    metrics["value_std"] = jnp.std(values)
    metrics["params_finite"] = jnp.all(jnp.stack(
        [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)])).astype(jnp.float32)
    new_ts = TrainState(params=params, opt_state=opt_state, normalizer=normalizer, env_state=env_state,
                        rng=rng, update=ts.update + 1)
    return new_ts, metrics


def critic_objective(critic_params, normalizer: nets.NormalizerState | None, minibatch: dict, *,
                     critic: nets.Critic, critic_loss: Callable, hparams: dict) -> tuple[jax.Array, dict]:
    """The critic's part of :func:`ppo_loss` on one minibatch, alone: c_vf·critic_loss, with the batch
    of :func:`critic_batch` and V = critic(normalise(s)) (:func:`value_function`), exactly the term
    PPO adds to its surrogate. Its gradient with respect to the critic's parameters is the one PPO's
    joint loss gives them (the surrogate and the entropy do not depend on the critic).

    Returns (c_vf·value_loss, {"value_loss": value_loss})."""
    value_loss, _ = critic_loss(value_function(critic, normalizer), critic_params, critic_batch(minibatch),
                                hparams=hparams)
    return hparams["vf_coef"] * value_loss, {"value_loss": value_loss}


def critic_update(critic_params, opt_state, traj: dict, key: jax.Array, *, critic: nets.Critic,
                  critic_loss: Callable, tx: optax.GradientTransformation, config: PPOConfig,
                  hparams: dict | None = None,
                  normalizer: nets.NormalizerState | None = None) -> tuple[tuple, dict]:
    """One PPO update of the critic alone, on a given rollout of a FIXED policy (the policy-evaluation
    half of :func:`update`, same steps, same order):

    1. V(s_t), V(s′_t) under the current critic (:func:`value_function` of the raw observations);
    2. the GAE return A_t + V(s_t) (:func:`gae`, γ_d and γ_d·λ of ``hparams``), and, for
       ``dtd_target_values="rollout"``, the rollout's V̄ of the dTD target state;
    3. ``num_epochs`` passes of :func:`sgd_epoch` over shuffled minibatches of ``minibatch_size``,
       each step one ``tx`` step on ∇ c_vf·critic_loss (:func:`critic_objective`).

    Args:
        traj: time-major (num_steps, num_envs, ...) arrays obs, final_obs, reward, terminated, done
            (and prev_obs, prev_successor for a critic that needs them), as :func:`rollout` returns.
        key: the SGD shuffling key of this update.

    :func:`update` does not call this (PPO's programs are unchanged): it is the same composition of
    the same pure functions without the actor. Returns ((critic_params, opt_state), metrics averaged
    over the update's minibatches)."""
    cfg = config
    hp = hyperparameters(cfg) if hparams is None else hparams
    traj = dict(traj)
    values = critic.apply(critic_params, nets.normalize(normalizer, traj["obs"]))
    next_values = critic.apply(critic_params, nets.normalize(normalizer, traj["final_obs"]))
    _, traj["return"] = gae(traj["reward"], values, next_values, traj["terminated"], traj["done"],
                            hp["discount"], None, discount_lambda=hp["discount_lambda"])
    if cfg.dtd_target_values == "rollout":
        traj["bootstrap_value"] = next_values if cfg.dtd_target_state == "next" else values
    flat = {k: v.reshape((cfg.batch_size,) + v.shape[2:]) for k, v in traj.items() if k != "episode_return"}
    loss_fn = functools.partial(critic_objective, critic=critic, critic_loss=critic_loss, hparams=hp)
    epoch = functools.partial(sgd_epoch, batch=flat, loss_fn=loss_fn, tx=tx, normalizer=normalizer, config=cfg)
    (critic_params, opt_state), metrics = jax.lax.scan(epoch, (critic_params, opt_state),
                                                       jax.random.split(key, cfg.num_epochs))
    return (critic_params, opt_state), jax.tree.map(jnp.mean, metrics)


def optimizer(config: PPOConfig, hparams: dict | None = None) -> optax.GradientTransformation:
    """Global-norm clipping, then Adam (eps 1e-5), its step size annealed linearly to 0 if anneal_lr.

    With ``hparams`` (:func:`hyperparameters`, possibly traced) the step size, the schedule's
    length and the clipping norm come from it; the state's structure depends on anneal_lr only.
    """
    if hparams is None:
        hparams = hyperparameters(config)
    if config.anneal_lr:
        lr = linear_decay(hparams["learning_rate"], hparams["lr_steps"])
    else:
        lr = hparams["learning_rate"]
    return optax.chain(optax.clip_by_global_norm(hparams["max_grad_norm"]), optax.adam(lr, eps=1e-5))


def linear_decay(init_value, steps) -> Callable:
    """``optax.linear_schedule(init_value, 0, steps)`` (steps > 0) with traceable arguments, the
    same arithmetic: init·(1 − clip(count, 0, steps)/steps)."""

    def schedule(count):
        count = jnp.clip(count, 0, steps)
        frac = 1 - count / steps
        return (init_value - 0.0) * (frac**1) + 0.0

    return schedule


def make_trainer(config: PPOConfig) -> Trainer:
    """Build the environment, networks, optimiser and the jitted, seed-vmapped init/chunk functions."""
    cfg = config
    env = rl_envs.make_env(cfg.env, noise=cfg.noise, noise_target=cfg.noise_target,
                           backend=cfg.backend, episode_length=cfg.episode_length)
    obs_size, action_size, dt = env.observation_size, env.action_size, env.dt
    actor = nets.Actor(action_size, cfg.hidden_sizes, cfg.activation)
    critic = nets.Critic(cfg.hidden_sizes, cfg.activation)
    tx = optimizer(cfg)  # for its state's structure; the chunk builds its own from the hyperparameters

    def init_one(key) -> TrainState:
        k_actor, k_critic, k_env, k_rng = jax.random.split(key, 4)
        dummy = jnp.zeros((obs_size,), jnp.float32)
        params = {"actor": actor.init(k_actor, dummy), "critic": critic.init(k_critic, dummy)}
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        return TrainState(params=params, opt_state=tx.init(params), normalizer=nets.normalizer_init(obs_size),
                          env_state=env_state, rng=k_rng, update=jnp.zeros((), jnp.int32))

    loss = critic_loss_fn(cfg)

    def chunk_one(ts: TrainState, hparams: dict):
        step = functools.partial(update, env=env, actor=actor, critic=critic, critic_loss=loss, tx=None, config=cfg,
                                 hparams=hparams)
        return jax.lax.scan(step, ts, None, cfg.chunk_updates)

    return Trainer(config=cfg, env=env, dt=dt, obs_size=obs_size, action_size=action_size,
                   init=jax.jit(jax.vmap(init_one)), chunk=jax.jit(jax.vmap(chunk_one, in_axes=(0, None))),
                   actor=actor, critic=critic)
