"""PPO with a pluggable critic loss (TD, β-naive-dTD, β-dTD) on Brax, in the PureJaxRL style.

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

`make_trainer` returns jitted ``init(keys)`` and ``chunk(state)`` (a ``lax.scan`` over
``updates_per_chunk`` updates), both vmapped over seeds; `rl.train_loop.run_training` drives
them and does the host-side work between chunks.

References:
  Schulman et al. (2017), PPO; Lu et al. (2022), PureJaxRL; the paper's §6 and Tables 2–3.
"""

from __future__ import annotations

import dataclasses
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
from rl import ppo_networks as nets

CRITICS = ("td", "beta-naive-dtd", "beta-dtd")
TARGET_STATES = ("next", "current")


@dataclass(frozen=True)
class PPOConfig:
    """Everything that defines a PPO run. Table 2's hyperparameters are marked (T2)."""

    env: str = "hopper"
    """Brax environment: hopper, halfcheetah, ant, humanoid."""
    critic: str = "td"
    """Critic loss: td, beta-naive-dtd, beta-dtd (rl.losses names)."""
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
    """tanh, relu, silu or gelu (relu makes the dTD Hessian term vanish)."""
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
        if self.critic not in CRITICS:
            raise ValueError(f"unknown critic {self.critic!r}; valid: {', '.join(CRITICS)}")
        if self.critic == "td":
            if self.beta is not None:
                raise ValueError(f"beta applies only to the critics beta-naive-dtd, beta-dtd; got beta={self.beta}")
        else:
            if self.beta is None:
                raise ValueError(f"critic {self.critic!r} needs beta in [0, 1]")
            if not (np.isfinite(self.beta) and 0.0 <= self.beta <= 1.0):
                raise ValueError(f"beta must be in [0, 1], got {self.beta}")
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
        if self.activation not in nets.ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; valid: {', '.join(nets.ACTIVATIONS)}")
        if not self.hidden_sizes or any(int(h) != h or h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        if self.dtd_target_state not in TARGET_STATES:
            raise ValueError(f"dtd_target_state must be one of {TARGET_STATES}, got {self.dtd_target_state!r}")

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
        d = dict(d)
        if "hidden_sizes" in d:
            d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)

    @classmethod
    def from_preset(cls, preset: str = "paper", *, env: str = "hopper", critic: str = "td",
                    **overrides) -> "PPOConfig":
        """A config from ``preset`` ("paper": Table 3 via `rl.presets.paper_preset`, or the path of a
        JSON file of fields, applied over the paper preset for env/critic), then ``overrides``.

        ``overrides`` with value None are ignored (convenient for optional CLI flags).
        """
        from rl import presets

        fields = presets.paper_preset(env, critic)
        if preset != "paper":
            fields.update(presets.load_preset(preset))
        fields.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**fields)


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


def critic_loss_fn(config: PPOConfig) -> Callable:
    """The critic loss of ``config`` with its options bound: loss(value_fn, params, batch) -> (l, m)."""
    loss = rl_losses.get(config.critic, config.beta)
    opts: dict = {}
    if config.critic in ("beta-dtd", "beta-naive-dtd"):
        opts["second_order"] = config.dtd_second_order
    if config.critic == "beta-dtd":
        opts["target_state"] = config.dtd_target_state

    def bound(value_fn, params, batch):
        return loss(value_fn, params, batch, discount=config.discount, **opts)

    return bound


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


def make_trainer(config: PPOConfig) -> Trainer:
    """Build the environment, networks, optimiser and the jitted init/chunk functions."""
    cfg = config
    env = rl_envs.make_env(cfg.env, noise=cfg.noise, noise_target=cfg.noise_target,
                           backend=cfg.backend, episode_length=cfg.episode_length)
    obs_size, action_size, dt = env.observation_size, env.action_size, env.dt
    actor = nets.Actor(action_size, tuple(cfg.hidden_sizes), cfg.activation)
    critic = nets.Critic(tuple(cfg.hidden_sizes), cfg.activation)
    critic_loss = critic_loss_fn(cfg)

    steps_per_update = cfg.num_epochs * cfg.num_minibatches
    if cfg.anneal_lr:
        lr = optax.linear_schedule(cfg.learning_rate, 0.0, cfg.num_updates * steps_per_update)
    else:
        lr = cfg.learning_rate
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=1e-5))

    def norm_state(ts_normalizer):
        return ts_normalizer if cfg.normalize_obs else None

    def value_fn_for(normalizer):
        def value_fn(critic_params, s):
            return critic.apply(critic_params, nets.normalize(normalizer, s))

        return value_fn

    # ---------------------------------------------------------------- init (one seed)
    def init_one(key) -> TrainState:
        k_actor, k_critic, k_env, k_rng = jax.random.split(key, 4)
        dummy = jnp.zeros((obs_size,), jnp.float32)
        params = {"actor": actor.init(k_actor, dummy), "critic": critic.init(k_critic, dummy)}
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        return TrainState(params=params, opt_state=tx.init(params), normalizer=nets.normalizer_init(obs_size),
                          env_state=env_state, rng=k_rng, update=jnp.zeros((), jnp.int32))

    # ---------------------------------------------------------------- one update (one seed)
    def ppo_loss(params, normalizer, mb):
        z = nets.normalize(normalizer, mb["obs"])
        mean, log_std = actor.apply(params["actor"], z)
        logp = nets.gaussian_log_prob(mean, log_std, mb["action"])
        log_ratio = logp - mb["logp"]
        ratio = jnp.exp(log_ratio)
        adv = mb["advantage"]
        if cfg.normalize_advantage:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - cfg.clip_range, 1.0 + cfg.clip_range) * adv)
        policy_loss = -jnp.mean(surrogate)
        entropy = jnp.mean(nets.gaussian_entropy(log_std))
        batch = {"obs": mb["obs"], "next_obs": mb["final_obs"], "reward": mb["reward"],
                 "terminal": mb["terminated"], "successor": 1.0 - mb["done"], "target": mb["return"]}
        value_loss, _ = critic_loss(value_fn_for(normalizer), params["critic"], batch)
        total = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
        approx_kl = jnp.mean((ratio - 1.0) - log_ratio)
        return total, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
                       "approx_kl": approx_kl, "loss": total}

    def update(ts: TrainState, _):
        rng, k_roll, k_sgd = jax.random.split(ts.rng, 3)
        behaviour_norm = norm_state(ts.normalizer)

        # -- collect
        def env_step(env_state, key):
            obs = env_state.obs
            mean, log_std = actor.apply(ts.params["actor"], nets.normalize(behaviour_norm, obs))
            action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
            next_state = jax.vmap(env.step)(env_state, jnp.clip(action, -1.0, 1.0))
            info = next_state.info
            transition = {"obs": obs, "action": action, "reward": next_state.reward,
                          "terminated": info["terminated"], "done": next_state.done,
                          "final_obs": info["final_obs"], "episode_return": info["episode_return"]}
            return next_state, transition

        env_state, traj = jax.lax.scan(env_step, ts.env_state, jax.random.split(k_roll, cfg.num_steps))

        # -- normalise, then evaluate the batch under the statistics the update will use
        normalizer = nets.normalizer_update(ts.normalizer, traj["obs"]) if cfg.normalize_obs else ts.normalizer
        norm = norm_state(normalizer)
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

        def epoch(carry, key):
            params, opt_state = carry
            perm = jax.random.permutation(key, cfg.batch_size)
            minibatches = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size) + x.shape[1:]), flat)

            def sgd_step(carry, mb):
                params, opt_state = carry
                grads, metrics = jax.grad(ppo_loss, has_aux=True)(params, norm, mb)
                updates, opt_state = tx.update(grads, opt_state, params)
                metrics["grad_norm"] = optax.global_norm(grads)
                return (optax.apply_updates(params, updates), opt_state), metrics

            return jax.lax.scan(sgd_step, (params, opt_state), minibatches)

        (params, opt_state), metrics = jax.lax.scan(epoch, (ts.params, ts.opt_state),
                                                    jax.random.split(k_sgd, cfg.num_epochs))
        metrics = jax.tree.map(jnp.mean, metrics)
        ended = traj["done"]
        metrics["episodes"] = jnp.sum(ended)
        metrics["return_sum"] = jnp.sum(ended * traj["episode_return"])
        metrics["value_mean"] = jnp.mean(values)
        metrics["params_finite"] = jnp.all(jnp.stack(
            [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)])).astype(jnp.float32)
        new_ts = TrainState(params=params, opt_state=opt_state, normalizer=normalizer, env_state=env_state,
                            rng=rng, update=ts.update + 1)
        return new_ts, metrics

    def chunk_one(ts: TrainState):
        return jax.lax.scan(update, ts, None, cfg.chunk_updates)

    return Trainer(config=cfg, env=env, dt=dt, obs_size=obs_size, action_size=action_size,
                   init=jax.jit(jax.vmap(init_one)), chunk=jax.jit(jax.vmap(chunk_one)),
                   actor=actor, critic=critic)
