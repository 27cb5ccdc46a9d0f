"""The Brax side of the fixed-policy study: the TD-PPO checkpoint that is π, its rollouts, and
Monte-Carlo V^π at held-out states.

- :func:`load_policy`: the actor of seed 0 of the run checkpointed in a folder (``hjbtk train --out
  FOLDER``), with its PPOConfig, the checkpoint's step and a fingerprint (SHA-256 of the actor's
  parameters' bytes) that the study records in config.json, so a changed checkpoint refuses a resume.
- :func:`rollouts`: π's transitions on ``rl.envs.make_env(env, noise)`` (process noise in the physical
  state), with rl.ppo.rollout, one lane per seed.
- :func:`held_out`: M snapshot states of π's own rollouts (each at a step uniform in [0, warmup) of
  its run from reset, auto-resets included: the rollout distribution), then
  :func:`rl.critic_accuracy.monte_carlo_values`: R rollouts of H steps from each (no truncation
  inside the horizon), V_MC and its standard error per state.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rl import checkpoints, ppo
from rl import envs as rl_envs
from rl import networks as nets
from rl.critic_accuracy import monte_carlo_values


class Policy:
    """π: the actor module and parameters of a checkpoint (seed 0), its normaliser (or None)."""

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        if not checkpoints.has_checkpoint(folder):
            raise ValueError(f"policies: {str(folder)!r} holds no PPO checkpoint (make one with hjbtk train --out)")
        self.folder = folder
        self.config = checkpoints.load_config(folder)
        trainer = ppo.make_trainer(self.config)
        abstract = jax.eval_shape(trainer.init, trainer.seed_keys())
        state, meta = checkpoints.restore(folder, abstract)
        self.actor = trainer.actor
        self.params = jax.tree.map(lambda x: x[0], state.params["actor"])
        self.normalizer = jax.tree.map(lambda x: x[0], state.normalizer) if self.config.normalize_obs else None
        self.update = int(np.asarray(state.update)[0])
        self.history = meta.get("history", {})
        digest = hashlib.sha256()
        for leaf in jax.tree.leaves(self.params):
            digest.update(np.asarray(leaf).tobytes())
        self.fingerprint = digest.hexdigest()[:16]

    def record(self) -> dict:
        """What config.json records of π."""
        return {"folder": str(self.folder), "env": self.config.env, "critic": self.config.critic,
                "updates": self.update, "total_timesteps": int(self.config.total_timesteps),
                "actor_sha256": self.fingerprint}


@functools.lru_cache(maxsize=4)
def load_policy(folder: str) -> Policy:
    return Policy(folder)


@functools.lru_cache(maxsize=16)
def make_env(env: str, noise: float, episode_length: int):
    return rl_envs.make_env(env, noise=float(noise), noise_target="state", backend="generalized",
                            episode_length=int(episode_length))


def rollouts(policy: Policy, noise: float, keys: jax.Array, num_envs: int, num_steps: int) -> dict:
    """π's transitions (L, num_steps, num_envs, ...) for keys (L, 2) (rl.ppo.rollout's dict)."""
    env = make_env(policy.config.env, noise, policy.config.episode_length)

    def one(key):
        k_reset, k_roll = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        _, traj = ppo.rollout(env, policy.actor, policy.params, policy.normalizer, state, k_roll, num_steps)
        return {k: traj[k] for k in ("obs", "final_obs", "reward", "terminated", "done")}

    return jax.jit(jax.vmap(one))(keys)


def held_out(policy: Policy, noise: float, key: jax.Array, *, states: int, warmup: int, rollouts_per_state: int,
             horizon: int) -> dict:
    """{obs (M, n), mc (M,), se (M,), steps (M,)} of M snapshot states of π and V_MC ± s.e. there."""
    env = make_env(policy.config.env, noise, policy.config.episode_length)
    k_reset, k_when, k_roll, k_mc = jax.random.split(key, 4)

    @jax.jit
    def snapshots(k_reset, k_when, k_roll):
        state = jax.vmap(env.reset)(jax.random.split(k_reset, states))
        when = jax.random.randint(k_when, (states,), 0, warmup)

        def step(carry, x):
            st, snap = carry
            t, k = x
            keep = (when == t)
            snap = jax.tree.map(lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), st, snap)
            mean, log_std = policy.actor.apply(policy.params, nets.normalize(policy.normalizer, st.obs))
            action = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
            st = jax.vmap(env.step)(st, jnp.clip(action, -1.0, 1.0))
            return (st, snap), None

        (_, snap), _ = jax.lax.scan(step, (state, state), (jnp.arange(warmup), jax.random.split(k_roll, warmup)))
        return snap, when

    snap, when = snapshots(k_reset, k_when, k_roll)
    mc, se = jax.jit(functools.partial(monte_carlo_values, env, policy.actor, rollouts=rollouts_per_state,
                                       horizon=horizon, discount=policy.config.discount))(
        policy.params, policy.normalizer, snap, k_mc)
    return {"obs": np.asarray(snap.obs, np.float32), "mc": np.asarray(mc, np.float64),
            "se": np.asarray(se, np.float64), "steps": np.asarray(when)}


__all__ = ["Policy", "held_out", "load_policy", "make_env", "rollouts"]
