"""Fitting a PPO critic at a fixed policy, with the PPO critic's own machinery (rl.ppo).

A fit of one seed: a fresh critic MLP (``rl.networks.Critic``, the preset's activation, the study's
widths), PPO's optimiser (:func:`rl.ppo.optimizer`: global-norm clip, Adam with eps 1e-5, the step
size annealed linearly to 0 over the fit), and U = steps_per_env/num_steps PPO critic updates
(:func:`rl.ppo.critic_update`): update u takes steps [u·num_steps, (u+1)·num_steps) of the seed's
transitions of π, computes the GAE(λ) returns under the current critic, and runs num_epochs passes
of shuffled minibatches of c_vf·critic_loss (the critic's rl.losses loss, its options bound by
:func:`rl.ppo.critic_loss_fn`). So every critic sees the same transitions of seed k (paired), in
updates of its own preset's length. Seeds (and whatever else the caller stacks) are vmapped.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rl import losses as rl_losses
from rl import networks as nets
from rl import ppo


def num_updates(cfg: ppo.PPOConfig, steps_per_env: int) -> int:
    """U = steps_per_env // num_steps (the trailing steps that fill no update are not used)."""
    return max(1, steps_per_env // cfg.num_steps)


def fit_config(cfg: ppo.PPOConfig, steps_per_env: int, num_envs: int, hidden: tuple[int, ...]) -> ppo.PPOConfig:
    """``cfg`` (a Table-3 preset) for a fit of U updates on num_envs envs: total_timesteps and
    updates_per_chunk set so that the learning-rate schedule anneals over exactly U updates; the
    minibatch capped by the batch (a small test grid)."""
    u = num_updates(cfg, steps_per_env)
    batch = num_envs * cfg.num_steps
    minibatch = cfg.minibatch_size if batch % cfg.minibatch_size == 0 else batch
    return cfg.replace(num_envs=num_envs, total_timesteps=u * batch, updates_per_chunk=u, hidden_sizes=tuple(hidden),
                       minibatch_size=minibatch, normalize_obs=False)


def make_fit(cfg: ppo.PPOConfig, obs_size: int):
    """A jitted ``fit(keys (L, 2), traj, hparams) -> critic params (L, ...)`` for ``cfg``: traj is a
    dict of (L, U·num_steps, num_envs, ...) time-major transitions (obs, final_obs, reward,
    terminated, done), one lane per seed; ``hparams`` = rl.ppo.hyperparameters(cfg) (traced)."""
    critic = nets.Critic(cfg.hidden_sizes, cfg.activation)
    loss = ppo.critic_loss_fn(cfg)
    needs_prev = rl_losses.LOSSES[cfg.critic].needs == "previous"
    u, t = cfg.num_updates, cfg.num_steps

    def fit_one(key, traj, hparams):
        k_init, k_sgd = jax.random.split(key)
        params = critic.init(k_init, jnp.zeros((obs_size,), jnp.float32))
        tx = ppo.optimizer(cfg, hparams)
        opt_state = tx.init(params)
        sliced = jax.tree.map(lambda x: x[: u * t].reshape((u, t) + x.shape[1:]), traj)
        if needs_prev:
            sliced["prev_obs"], sliced["prev_successor"] = jax.vmap(ppo.previous_states)(sliced["obs"],
                                                                                          sliced["done"])

        def one_update(carry, x):
            part, k = x
            return ppo.critic_update(*carry, part, k, critic=critic, critic_loss=loss, tx=tx, config=cfg,
                                     hparams=hparams)

        (params, _), metrics = jax.lax.scan(one_update, (params, opt_state), (sliced, jax.random.split(k_sgd, u)))
        return params, metrics["value_loss"][-1]

    return critic, jax.jit(jax.vmap(fit_one, in_axes=(0, 0, None)))


def values(critic: nets.Critic, params, states) -> jax.Array:
    """V̂ (L, m) of L fitted critics at the same states (m, n)."""
    return jax.vmap(lambda p: critic.apply(p, states))(params)


__all__ = ["fit_config", "make_fit", "num_updates", "values"]
