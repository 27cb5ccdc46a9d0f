"""The critic's accuracy against Monte-Carlo values of the current policy, on any environment.

Every ``every`` chunks (`rl.train_loop.run_training`'s ``on_chunk`` hook, :class:`CriticAccuracy`)
the hook takes M = ``states`` environment states of every seed as the rollout left them (the first
M of the seed's ``num_envs`` environments: states the current policy visits, i.i.d. across the
environments), and from each runs R = ``rollouts`` copies of the environment forward under the
current stochastic policy π (a = mean + σξ, the environment gets clip(a, −1, 1), as in
`rl.ppo.rollout`) with fresh process noise (a new ``info["rng"]`` per copy, drawn from keys apart
from training's: :func:`check_keys`), for H = ``horizon`` steps:

    G = Σ_{t<H} γ_d^t r_t · Π_{u<t} (1 − terminated_u),     V_MC(s) = mean of G over the R copies,

with its standard error s.e.(s) = std(G)/√R. Terminations end a return; the time limit does not:
each copy's episode step counter is set to −H, so no copy is truncated within the horizon (what
the critic estimates is the time-homogeneous discounted value, the GAE target without
truncation). The neglected tail Σ_{t≥H} is at most γ_d^H·max|V|: the default horizon is the
smallest H with γ_d^H ≤ ``tail`` (10⁻³: 688 steps at γ_d = 0.99).

Recorded per seed (columns ``critic_mc_*`` of ``returns_seed<k>.csv``; NaN between evaluations):

- ``critic_mc_relative``: ‖V − V_MC‖₂ / ‖V_MC‖₂ over the M states (V = the critic, through the
  observation normaliser as PPO uses it);
- ``critic_mc_bias``: mean(V − V_MC);
- ``critic_mc_spearman``: Spearman's rank correlation of V and V_MC over the M states
  (`scipy.stats.spearmanr`; NaN when either is constant);
- ``critic_mc_value``, ``critic_mc_critic``: mean V_MC and mean V;
- ``critic_mc_relative_se``: ‖s.e.‖₂ / ‖V_MC‖₂, the Monte-Carlo noise floor of the relative
  error (a relative error well above it is the critic's, not the estimator's);
- ``critic_mc_rmse``, ``critic_mc_rmse_se``, ``critic_mc_value_rms``: ‖V − V_MC‖₂/√M, ‖s.e.‖₂/√M and
  ‖V_MC‖₂/√M, the same in reward units (the relative error is ill-conditioned where V is near 0).

The error beyond the Monte-Carlo noise (:func:`beyond_noise`): V_MC = V^π + ε with E ε = 0 and
E ε² = s.e.², independent of the critic, so E‖V − V_MC‖² = ‖V − V^π‖² + ‖s.e.‖² and
E‖V_MC‖² = ‖V^π‖² + ‖s.e.‖². Hence ‖V − V^π‖/‖V^π‖ ≈ sqrt((rel² − floor²)/(1 − floor²)) with rel and
floor as recorded (both relative to ‖V_MC‖, which the noise inflates too), and
‖V − V^π‖/√M ≈ sqrt(rmse² − rmse_se²) in reward units. A seed with rel ≤ floor is *inside its
floor* (NaN: no error beyond noise can be estimated), and floor ≥ 1 leaves ‖V^π‖ unestimated (NaN).

Keys (:func:`check_keys`): seed k's Monte-Carlo key at chunk c is
fold_in(fold_in(fold_in(key_k, stream), offset), c) of that seed's own training key key_k
(`rl.ppo.Trainer.seed_keys`), with a stream tag of 2³¹ or more. Training derives all its keys from
key_k by splits and folds with small indices (jax's split(k, n)[i] equals fold_in(k, i)), so no check
key equals a training key of any seed of any ``--seed``; the fixed base seeds used before issue 28
(PRNGKey(1) for this check) collided with ``--seed 1``'s init subkeys.

Cost: M·R·H environment steps per seed per evaluation (one jitted ``lax.scan``, vmapped over
seeds, states and copies); :class:`CriticAccuracy` keeps the time it spent in ``seconds``, and
`rl.train_loop` reports it as ``on_chunk_seconds``, outside the training rate. Measured on hopper
(generalized, noise 0.05, 1 seed, M = 16, R = 8, H = 688: 88k steps) on a 2-core AMD EPYC with a
load average of 16 from other jobs: 28.8 s per evaluation (3.1k steps/s) after a 248 s first call
(compilation); at K = 5 chunks of the paper's hopper preset (102k steps per seed) that is 0.86
rollout steps per training step, at TD's training rate (rollouts without SGD) about as long again
as TD's training and a fifth to a quarter of β-dTD's (committed hopper rates).

The same code runs on the ``sde:`` environments (`rl.sde_env`), where V^π is known by FEM:
tests/rl/test_critic_accuracy.py checks that V_MC agrees with it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from rl import networks as nets

#: The columns the hook records (module doc).
NAMES = ("critic_mc_relative", "critic_mc_bias", "critic_mc_spearman", "critic_mc_value", "critic_mc_critic",
         "critic_mc_relative_se", "critic_mc_rmse", "critic_mc_rmse_se", "critic_mc_value_rms")

#: Stream tags of the between-chunk checks (:func:`check_keys`): at 2³¹ and above, far beyond any index
#: training splits or folds its keys with (4 init subkeys, num_envs reset keys, 3 per update, ...).
MONTE_CARLO_STREAM = 0x8000_0C0A
EVALUATION_STREAM = 0x8000_0E0A


def check_keys(seed_keys: jax.Array, stream: int, chunk: int, offset: int = 0) -> jax.Array:
    """The keys (seeds, 2) of a between-chunk check after ``chunk`` chunks: for seed k,
    fold_in(fold_in(fold_in(seed_keys[k], stream), offset), chunk), derived from the seed's own
    training key (module doc: no collision with training's keys, for any seed)."""
    if not 0 <= int(stream) < 2**32 or not 0 <= int(offset) < 2**32 or not 0 <= int(chunk) < 2**32:
        raise ValueError("check_keys: stream, offset and chunk must lie in [0, 2**32)")
    fold = jax.random.fold_in
    return jax.vmap(lambda k: fold(fold(fold(k, stream), offset), chunk))(seed_keys)


def beyond_noise(relative, relative_se):
    """‖V − V^π‖/‖V^π‖ estimated from the recorded relative error and noise floor (both relative to
    ‖V_MC‖): sqrt((rel² − floor²)/(1 − floor²)) (module doc). NaN where rel ≤ floor (the seed is inside
    its floor) or floor ≥ 1; works elementwise on arrays."""
    rel, se = np.asarray(relative, np.float64), np.asarray(relative_se, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sqrt((rel**2 - se**2) / (1.0 - se**2))
        out = np.where((rel > se) & (se < 1.0), out, np.nan)
    return out if out.ndim else float(out)


def beyond_noise_rmse(rmse, rmse_se):
    """‖V − V^π‖/√M in reward units, sqrt(rmse² − rmse_se²) (module doc); NaN where rmse ≤ rmse_se."""
    e, se = np.asarray(rmse, np.float64), np.asarray(rmse_se, np.float64)
    with np.errstate(invalid="ignore"):
        out = np.where(e > se, np.sqrt(e**2 - se**2), np.nan)
    return out if out.ndim else float(out)


@dataclass(frozen=True)
class CriticAccuracyConfig:
    """How often and how finely the critic is checked against Monte-Carlo values.

    Fields:
      every: chunks between two evaluations (K); 0 switches the check off.
      states: M, snapshot states per seed (≤ the run's num_envs).
      rollouts: R, Monte-Carlo copies per state.
      horizon: H, steps per copy; 0: the smallest H with γ_d^H ≤ ``tail``.
      tail: the neglected discounted weight γ_d^H that fixes the default horizon, in (0, 1).
      seed: offset of the Monte-Carlo noise stream, folded into each seed's own key with the stream
        tag and the chunk number (:func:`check_keys`); changing it draws other Monte-Carlo noise.
    """

    every: int = 0
    states: int = 16
    rollouts: int = 16
    horizon: int = 0
    tail: float = 1e-3
    seed: int = 1

    def __post_init__(self):
        for name, low in (("every", 0), ("states", 2), ("rollouts", 2), ("horizon", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"critic accuracy: {name} must be an integer >= {low}, got {value!r}")
        if not (0.0 < self.tail < 1.0):
            raise ValueError(f"critic accuracy: tail must be in (0, 1), got {self.tail!r}")

    def horizon_for(self, discount: float) -> int:
        """H: ``horizon``, or the smallest H with discount^H ≤ tail."""
        if self.horizon:
            return int(self.horizon)
        return int(math.ceil(math.log(self.tail) / math.log(discount)))

    def env_steps(self, discount: float, num_seeds: int = 1) -> int:
        """Environment steps of one evaluation: seeds·M·R·H."""
        return num_seeds * self.states * self.rollouts * self.horizon_for(discount)


def discounted_returns(rewards: jax.Array, terminated: jax.Array, discount) -> jax.Array:
    """G = Σ_t γ_d^t r_t Π_{u<t}(1 − terminated_u) of time-major (H, ...) arrays → (...)."""
    alive = jnp.cumprod(1.0 - terminated, axis=0)
    alive = jnp.concatenate([jnp.ones_like(alive[:1]), alive[:-1]], axis=0)  # alive before step t
    weights = discount ** jnp.arange(rewards.shape[0], dtype=rewards.dtype)
    return jnp.einsum("t,t...->...", weights, alive * rewards)


def monte_carlo_values(env, actor: nets.Actor, actor_params, normalizer: nets.NormalizerState | None, env_states,
                       key: jax.Array, *, rollouts: int, horizon: int, discount) -> tuple[jax.Array, jax.Array]:
    """V_MC ± s.e. at M environment states of one seed (module doc).

    Args:
        env: an `rl.envs` environment (Brax `NoisyEnv` or `rl.sde_env.SDEEnv`).
        env_states: a batch of M environment states (leading axis M).
        key: PRNG key of the copies' process noise and actions.
        rollouts, horizon: R and H.
        discount: γ_d.

    Returns:
        (V_MC (M,), s.e. (M,)).
    """
    m = jax.tree.leaves(env_states)[0].shape[0]
    k_env, k_act = jax.random.split(key)
    copies = jax.tree.map(lambda x: jnp.repeat(x, rollouts, axis=0), env_states)  # (M·R, ...), state-major
    info = dict(copies.info)
    info["rng"] = jax.random.split(k_env, m * rollouts)
    info["steps"] = jnp.full_like(info["steps"], -float(horizon))  # no truncation within the horizon
    copies = copies.replace(info=info)

    def step(state, k):
        mean, log_std = actor.apply(actor_params, nets.normalize(normalizer, state.obs))
        action = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
        nxt = jax.vmap(env.step)(state, jnp.clip(action, -1.0, 1.0))
        return nxt, (nxt.reward, nxt.info["terminated"])

    _, (rewards, terminated) = jax.lax.scan(step, copies, jax.random.split(k_act, horizon))
    g = discounted_returns(rewards, terminated, discount).reshape(m, rollouts)
    return g.mean(axis=1), g.std(axis=1, ddof=1) / math.sqrt(rollouts)


def accuracy_metrics(critic_values: np.ndarray, mc_values: np.ndarray, mc_se: np.ndarray) -> dict[str, float]:
    """The recorded numbers (module doc) of one seed from V, V_MC and s.e. at its M states."""
    v, ref, se = (np.asarray(a, np.float64) for a in (critic_values, mc_values, mc_se))
    norm = float(np.linalg.norm(ref))
    if np.ptp(v) > 0 and np.ptp(ref) > 0:
        rho = float(stats.spearmanr(v, ref).statistic)
    else:
        rho = float("nan")
    return {"critic_mc_relative": float(np.linalg.norm(v - ref)) / norm if norm > 0 else float("nan"),
            "critic_mc_bias": float(np.mean(v - ref)),
            "critic_mc_spearman": rho,
            "critic_mc_value": float(ref.mean()),
            "critic_mc_critic": float(v.mean()),
            "critic_mc_relative_se": float(np.linalg.norm(se)) / norm if norm > 0 else float("nan"),
            "critic_mc_rmse": float(np.linalg.norm(v - ref)) / math.sqrt(v.size),
            "critic_mc_rmse_se": float(np.linalg.norm(se)) / math.sqrt(v.size),
            "critic_mc_value_rms": norm / math.sqrt(v.size)}


class CriticAccuracy:
    """The ``on_chunk`` hook of `rl.train_loop.run_training` (module doc); NaN columns between evaluations.

    Attributes:
        seconds: time spent in evaluations (compilation included), evaluations: how many ran.
    """

    names = NAMES

    def __init__(self, config: CriticAccuracyConfig):
        if not config.every:
            raise ValueError("critic accuracy: every must be >= 1 for a hook (0 means off: pass no hook)")
        self.config = config
        self.seconds = 0.0
        self.evaluations = 0
        self._trainer = None
        self._values: Callable | None = None

    def _build(self, trainer) -> None:
        cfg, tc = self.config, trainer.config
        if cfg.states > tc.num_envs:
            raise ValueError(f"critic accuracy: states ({cfg.states}) must be <= num_envs ({tc.num_envs})")
        horizon, rollouts, m = cfg.horizon_for(tc.discount), cfg.rollouts, cfg.states
        env, actor, critic = trainer.env, trainer.actor, trainer.critic

        def one_seed(params, normalizer, env_state, key):
            norm = normalizer if tc.normalize_obs else None
            snapshot = jax.tree.map(lambda x: x[:m], env_state)
            mc, se = monte_carlo_values(env, actor, params["actor"], norm, snapshot, key, rollouts=rollouts,
                                        horizon=horizon, discount=tc.discount)
            v = critic.apply(params["critic"], nets.normalize(norm, snapshot.obs))
            return {"obs": snapshot.obs, "mc": mc, "se": se, "critic": v}

        self._values = jax.jit(jax.vmap(one_seed))
        self._trainer = trainer

    def values(self, trainer, state, chunk: int) -> dict[str, np.ndarray]:
        """obs (seeds, M, n), mc, se, critic (seeds, M) of the state after ``chunk`` chunks."""
        if self._trainer is not trainer:
            self._build(trainer)
        keys = check_keys(trainer.seed_keys(), MONTE_CARLO_STREAM, chunk, self.config.seed)
        out = self._values(state.params, state.normalizer, state.env_state, keys)
        return {k: np.asarray(v, np.float64) for k, v in jax.device_get(out).items()}

    def __call__(self, trainer, state, chunk: int) -> dict[str, np.ndarray]:
        s = trainer.config.num_seeds
        if chunk % self.config.every:
            return {name: np.full(s, np.nan) for name in NAMES}
        t0 = time.perf_counter()
        v = self.values(trainer, state, chunk)
        rows = [accuracy_metrics(v["critic"][k], v["mc"][k], v["se"][k]) for k in range(s)]
        self.seconds += time.perf_counter() - t0
        self.evaluations += 1
        return {name: np.asarray([r[name] for r in rows]) for name in NAMES}


__all__ = ["EVALUATION_STREAM", "MONTE_CARLO_STREAM", "NAMES", "CriticAccuracy", "CriticAccuracyConfig",
           "accuracy_metrics", "beyond_noise", "beyond_noise_rmse", "check_keys", "discounted_returns",
           "monte_carlo_values"]
