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

from rl import envs as rl_envs
from rl import losses as rl_losses
from rl import networks as nets

#: PPOConfig fields passed to the critic loss as options (config field → loss keyword), to every
#: critic whose loss accepts the keyword.
CRITIC_OPTIONS = {"dtd_second_order": "second_order", "dtd_target_state": "target_state"}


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
        nets.check_activation(self.activation)
        # The one coercion of hidden_sizes (a JSON list, a CLI tuple): a hashable tuple of ints.
        object.__setattr__(self, "hidden_sizes", nets.check_hidden("hidden_sizes", self.hidden_sizes))
        if self.dtd_target_state not in rl_losses.TARGET_STATES:
            raise ValueError(f"unknown dtd_target_state {self.dtd_target_state!r}; "
                             f"valid: {', '.join(rl_losses.TARGET_STATES)}")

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
        chunk: TrainState → (TrainState, metrics dict of (num_seeds, chunk_updates) arrays) (jitted).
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

    The loss is ``rl.losses.get(config.critic, config.beta)``; each of :data:`CRITIC_OPTIONS`
    whose keyword the loss accepts is passed from its config field.
    """
    loss = rl_losses.get(config.critic, config.beta)
    needs = rl_losses.LOSSES[config.critic].needs
    opts = {option: getattr(config, field) for field, option in CRITIC_OPTIONS.items()
            if _accepts(loss, option, getattr(config, field), needs)}

    def bound(value_fn, params, batch):
        return loss(value_fn, params, batch, discount=config.discount, **opts)

    return bound


def value_function(critic: nets.Critic, normalizer: nets.NormalizerState | None) -> Callable:
    """V(params, s) = critic(normalise(s)) of the RAW observation s (the losses' value_fn)."""

    def value_fn(critic_params, s):
        return critic.apply(critic_params, nets.normalize(normalizer, s))

    return value_fn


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

def gae(reward, value, next_value, terminated, done, discount: float, lam: float):
    """Generalised advantage estimation over a rollout, time-major (T, E) arrays.

    δ_t = r_t + γ_d (1 − terminated_t) V(s′_t) − V(s_t);  A_t = δ_t + γ_d λ (1 − done_t) A_{t+1},
    with s′_t the successor of s_t before any auto-reset (so a truncated step bootstraps from its
    true final state), A_T = 0.

    Returns:
        (advantages (T, E), returns = advantages + value (T, E)).
    """
    delta = reward + discount * (1.0 - terminated) * next_value - value

    def backward(carry, x):
        d, end = x
        adv = d + discount * lam * (1.0 - end) * carry
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(delta[0]), (delta, done), reverse=True)
    return adv, adv + value


# ----------------------------------------------------------------------------- the loss

def clipped_surrogate_loss(ratio: jax.Array, advantage: jax.Array, clip_range: float) -> jax.Array:
    """PPO's policy loss −E[min(ρA, clip(ρ, 1 − ε, 1 + ε)A)] over a minibatch (B,) (Schulman et al. eq. 7)."""
    surrogate = jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip_range, 1.0 + clip_range) * advantage)
    return -jnp.mean(surrogate)


def approx_kl(log_ratio: jax.Array) -> jax.Array:
    """E[(ρ − 1) − log ρ] ≥ 0, an unbiased low-variance estimate of KL(π_old ‖ π) (Schulman's k3)."""
    return jnp.mean((jnp.exp(log_ratio) - 1.0) - log_ratio)


def ppo_objective(policy_loss, value_loss, entropy, vf_coef: float, ent_coef: float):
    """The minimised total: policy_loss + c_vf·value_loss − c_ent·entropy."""
    return policy_loss + vf_coef * value_loss - ent_coef * entropy


def critic_batch(minibatch: dict) -> dict:
    """The critic loss's batch (rl.losses keys) from PPO's minibatch: s, s′, r, terminal,
    successor = 1 − done, target = the GAE return, and prev_obs/prev_successor when present."""
    batch = {"obs": minibatch["obs"], "next_obs": minibatch["final_obs"], "reward": minibatch["reward"],
             "terminal": minibatch["terminated"], "successor": 1.0 - minibatch["done"],
             "target": minibatch["return"]}
    for key in ("prev_obs", "prev_successor"):
        if key in minibatch:
            batch[key] = minibatch[key]
    return batch


def ppo_loss(params: dict, normalizer: nets.NormalizerState | None, minibatch: dict, *, actor: nets.Actor,
             critic: nets.Critic, critic_loss: Callable, config: PPOConfig) -> tuple[jax.Array, dict]:
    """PPO's loss on one minibatch: clipped surrogate − c_ent·entropy + c_vf·critic loss.

    Args:
        params: {"actor": ..., "critic": ...}.
        normalizer: the observation statistics (None: no normalisation).
        minibatch: (B, ...) arrays obs, action, logp (of the behaviour policy), advantage, return,
            final_obs, reward, terminated, done (and prev_obs, prev_successor if collected).
        critic_loss: ``loss(value_fn, params, batch) -> (loss, metrics)`` (`critic_loss_fn`).
        config: supplies clip_range, ent_coef, vf_coef, normalize_advantage.

    Returns:
        (total, metrics: policy_loss, value_loss, entropy, approx_kl, loss).
    """
    z = nets.normalize(normalizer, minibatch["obs"])
    mean, log_std = actor.apply(params["actor"], z)
    logp = nets.gaussian_log_prob(mean, log_std, minibatch["action"])
    log_ratio = logp - minibatch["logp"]
    ratio = jnp.exp(log_ratio)
    adv = minibatch["advantage"]
    if config.normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = clipped_surrogate_loss(ratio, adv, config.clip_range)
    entropy = jnp.mean(nets.gaussian_entropy(log_std))
    value_loss, _ = critic_loss(value_function(critic, normalizer), params["critic"], critic_batch(minibatch))
    total = ppo_objective(policy_loss, value_loss, entropy, config.vf_coef, config.ent_coef)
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
           tx: optax.GradientTransformation, config: PPOConfig) -> tuple[TrainState, dict]:
    """One PPO update of one seed: collect, normalise, advantages, ``num_epochs`` SGD epochs.

    Returns (the next TrainState, metrics averaged over the update's minibatches, plus episodes,
    return_sum, value_mean, value_std (of V over the rollout) and params_finite).
    """
    cfg = config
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
                             cfg.discount, cfg.gae_lambda)
    traj["advantage"], traj["return"] = advantage, returns

    # -- update
    flat = {k: v.reshape((cfg.batch_size,) + v.shape[2:]) for k, v in traj.items() if k != "episode_return"}
    loss_fn = functools.partial(ppo_loss, actor=actor, critic=critic, critic_loss=critic_loss, config=cfg)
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


def optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then Adam (eps 1e-5), its step size annealed linearly to 0 if anneal_lr."""
    steps_per_update = config.num_epochs * config.num_minibatches
    if config.anneal_lr:
        lr = optax.linear_schedule(config.learning_rate, 0.0, config.num_updates * steps_per_update)
    else:
        lr = config.learning_rate
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr, eps=1e-5))


def make_trainer(config: PPOConfig) -> Trainer:
    """Build the environment, networks, optimiser and the jitted, seed-vmapped init/chunk functions."""
    cfg = config
    env = rl_envs.make_env(cfg.env, noise=cfg.noise, noise_target=cfg.noise_target,
                           backend=cfg.backend, episode_length=cfg.episode_length)
    obs_size, action_size, dt = env.observation_size, env.action_size, env.dt
    actor = nets.Actor(action_size, cfg.hidden_sizes, cfg.activation)
    critic = nets.Critic(cfg.hidden_sizes, cfg.activation)
    tx = optimizer(cfg)

    def init_one(key) -> TrainState:
        k_actor, k_critic, k_env, k_rng = jax.random.split(key, 4)
        dummy = jnp.zeros((obs_size,), jnp.float32)
        params = {"actor": actor.init(k_actor, dummy), "critic": critic.init(k_critic, dummy)}
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        return TrainState(params=params, opt_state=tx.init(params), normalizer=nets.normalizer_init(obs_size),
                          env_state=env_state, rng=k_rng, update=jnp.zeros((), jnp.int32))

    step = functools.partial(update, env=env, actor=actor, critic=critic, critic_loss=critic_loss_fn(cfg), tx=tx,
                             config=cfg)

    def chunk_one(ts: TrainState):
        return jax.lax.scan(step, ts, None, cfg.chunk_updates)

    return Trainer(config=cfg, env=env, dt=dt, obs_size=obs_size, action_size=action_size,
                   init=jax.jit(jax.vmap(init_one)), chunk=jax.jit(jax.vmap(chunk_one)),
                   actor=actor, critic=critic)
