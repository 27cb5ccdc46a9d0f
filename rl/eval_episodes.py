"""Evaluation episodes of the current policy on separate environments, between training chunks.

Every ``every`` chunks (`rl.train_loop.run_training`'s ``on_chunk`` hook, :class:`EvalEpisodes`)
each seed's current policy plays ``episodes`` whole episodes on fresh environments (reset from
keys apart from training's, derived from each seed's own key: `rl.critic_accuracy.check_keys`),
with the same process noise as
training (the run's environment):

- the deterministic policy a = mean(s) (``eval_return``, what Brax's trainer and MuJoCo
  Playground report), and optionally
- the stochastic one a = mean + σξ (``eval_return_stochastic``), the policy PPO trains.

The environment gets clip(a, −1, 1), as in training. An episode's return is the undiscounted sum
of its rewards up to its first end (termination or the time limit, ``episode_length``, at most);
``eval_length`` is the mean number of steps (the same for both, the deterministic one's). The
training state is not touched, so a run with evaluation trains exactly as one without. The
columns sit beside the training return in ``returns_seed<k>.csv``, TensorBoard and W&B (``train/``
names there); between evaluations they are NaN.

Cost: ``episodes``·``episode_length`` environment steps per seed and policy per evaluation (one
jitted scan, vmapped over seeds and episodes); :class:`EvalEpisodes` keeps its time in
``seconds``. Measured on hopper (generalized, noise 0.05, 1 seed, 8 episodes × 1000 steps) on a
2-core AMD EPYC at a load average of 16: 13.2 s per evaluation after a 254 s first call; the
1000 sequential steps of only 8 environments are latency-bound (0.6k steps/s).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rl import networks as nets
from rl.critic_accuracy import EVALUATION_STREAM, check_keys


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation episodes between chunks.

    Fields:
      every: chunks between two evaluations; 0 switches them off.
      episodes: episodes per seed and policy.
      stochastic: also evaluate the stochastic policy (``eval_return_stochastic``).
      seed: offset of the evaluation stream, folded into each seed's own key with the stream tag and
        the chunk number (`rl.critic_accuracy.check_keys`).
    """

    every: int = 0
    episodes: int = 8
    stochastic: bool = False
    seed: int = 2

    def __post_init__(self):
        for name, low in (("every", 0), ("episodes", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"evaluation episodes: {name} must be an integer >= {low}, got {value!r}")

    @property
    def names(self) -> tuple[str, ...]:
        return ("eval_return", "eval_length") + (("eval_return_stochastic",) if self.stochastic else ())


def episode_returns(env, actor: nets.Actor, actor_params, normalizer: nets.NormalizerState | None,
                    key: jax.Array, *, episodes: int, max_steps: int,
                    stochastic: bool) -> tuple[jax.Array, jax.Array]:
    """Undiscounted returns and lengths (episodes,) of ``episodes`` episodes from fresh resets.

    Steps ``max_steps`` times (the time limit ends every episode by then) and sums the rewards of
    each environment up to its first ``done``.
    """
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

    def step(carry, k):
        state, ret, length, running = carry
        mean, log_std = actor.apply(actor_params, nets.normalize(normalizer, state.obs))
        action = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape) if stochastic else mean
        state = jax.vmap(env.step)(state, jnp.clip(action, -1.0, 1.0))
        ret = ret + running * state.reward
        length = length + running
        running = running * (1.0 - state.done)
        return (state, ret, length, running), None

    ones = jnp.ones((episodes,), jnp.float32)
    (_, ret, length, _), _ = jax.lax.scan(step, (state, 0.0 * ones, 0.0 * ones, ones),
                                          jax.random.split(k_act, max_steps))
    return ret, length


class EvalEpisodes:
    """The ``on_chunk`` hook of `rl.train_loop.run_training` (module doc)."""

    def __init__(self, config: EvalConfig):
        if not config.every:
            raise ValueError("evaluation episodes: every must be >= 1 for a hook (0 means off: pass no hook)")
        self.config = config
        self.names = config.names
        self.seconds = 0.0
        self.evaluations = 0
        self._trainer = None
        self._run: Callable | None = None

    def _build(self, trainer) -> None:
        cfg, tc = self.config, trainer.config
        env, actor = trainer.env, trainer.actor
        max_steps = int(getattr(env, "episode_length", tc.episode_length))

        def one_seed(params, normalizer, key):
            norm = normalizer if tc.normalize_obs else None
            k_det, k_sto = jax.random.split(key)
            out = dict(zip(("eval_return", "eval_length"),
                           episode_returns(env, actor, params["actor"], norm, k_det, episodes=cfg.episodes,
                                           max_steps=max_steps, stochastic=False)))
            if cfg.stochastic:
                out["eval_return_stochastic"], _ = episode_returns(env, actor, params["actor"], norm, k_sto,
                                                                   episodes=cfg.episodes, max_steps=max_steps,
                                                                   stochastic=True)
            return {k: v.mean() for k, v in out.items()}

        self._run = jax.jit(jax.vmap(one_seed))
        self._trainer = trainer

    def __call__(self, trainer, state, chunk: int) -> dict[str, np.ndarray]:
        s = trainer.config.num_seeds
        if chunk % self.config.every:
            return {name: np.full(s, np.nan) for name in self.names}
        t0 = time.perf_counter()
        if self._trainer is not trainer:
            self._build(trainer)
        # each seed's own key, its evaluation stream (rl.critic_accuracy.check_keys: no collision with training)
        keys = check_keys(trainer.seed_keys(), EVALUATION_STREAM, chunk, self.config.seed)
        out = {k: np.asarray(v, np.float64) for k, v in jax.device_get(self._run(state.params, state.normalizer,
                                                                                   keys)).items()}
        self.seconds += time.perf_counter() - t0
        self.evaluations += 1
        return out


def combine(*hooks: Callable | None) -> Callable | None:
    """One ``on_chunk`` hook calling each of ``hooks`` (None entries skipped) and merging their
    columns; None when none is given. Two hooks may not record the same column."""
    live = [h for h in hooks if h is not None]
    if not live:
        return None
    if len(live) == 1:
        return live[0]

    def on_chunk(trainer, state, chunk: int) -> dict:
        out: dict = {}
        for hook in live:
            values = hook(trainer, state, chunk)
            clash = sorted(set(values) & set(out))
            if clash:
                raise ValueError(f"two on_chunk hooks record the same column(s): {', '.join(clash)}")
            out.update(values)
        return out

    return on_chunk


__all__ = ["EvalConfig", "EvalEpisodes", "combine", "episode_returns"]
