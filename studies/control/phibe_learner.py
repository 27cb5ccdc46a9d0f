"""Optimal-PhiBE in the control study: model-free policy iteration from N env steps (issue 29, item 2).

The third learner beside PPO and the model-based one (`studies.control.learned`), on the same env,
the same budgets N (``LearnerConfig.budgets``), the same behaviour policy (PD gain plus noise,
``learned.behaviour_policy``), and scored the same way: its feedback π̂_N is evaluated exactly
on the TRUE problem (FEM on the reference grid), J(π̂_N)/J* and the normalised regret.

For a budget N (`rl.optimal_phibe`):

1. **Q data**: ⌈q_fraction·N⌉ env steps of the behaviour policy (exploration in the actions);
2. **policy iteration**, ``iterations`` rounds; each spends ⌊(N − N_Q)/iterations⌋ env steps of the
   current deterministic feedback (PhiBE's on-policy evaluation data), V^π from PhiBE on quadratic
   bases, the Q-function (Hamiltonian) ρ + μ̂·∇V fitted on quadratic bases in (s, a) from the
   Q data, the greedy policy its maximiser: an affine feedback a = clip(Gs + g, −1, 1) (agent
   units; for one action dimension, which every control problem here has, clipping the
   unconstrained maximiser of a concave quadratic is the maximiser on [−1, 1]);
3. **evaluate** the last feedback on the true problem.

Everything the learner sees comes from the env: (s, a, r = ρΔt, s′); it is not given the reward
function nor the model. The row's ``x`` is the env steps it used (N_Q + iterations·N_V ≤ N).
Order 2 collects its own data with each action held for two steps (``hold=2``, PhiBE's convention)
and uses hold-aligned triples; order 1 (the default) resamples every step. The env's walls reflect:
a reflected increment is not an SDE increment, and nothing here corrects for it (as in the
authors' method, which assumes the whole space).

Every budget of a seed is an independent collection (its own key), as the model-based learner's.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import GaussianPolicy
from hjb_toolkit.simulate import make_kernel
from pde_solvers.optimal import feedback_evaluator
from rl import envs as rl_envs
from rl import optimal_phibe as op
from studies.control.config import OPTIMAL_PHIBE, LearnerConfig
from studies.control.learned import behaviour_policy


@dataclass(frozen=True)
class PhiBELearnerConfig:
    """Optimal-PhiBE's own settings (the budgets, behaviour noise and FEM cells are the
    model-based learner's ``LearnerConfig``).

    Fields:
      order: PhiBE's order, 1 or 2 (2: actions held two steps, hold-aligned triples).
      iterations: policy-iteration rounds (each spends its share of on-policy env steps).
      q_fraction: the share of N spent on the exploratory Q data, in (0, 1).
      homogeneous: bases without the linear monomials (the authors' LQ bases: policy a = Gs).
      diffusion: keep the Σ̂ terms (the authors' "stochastic" PhiBE; False: "deterministic").
    """

    order: int = 1
    iterations: int = 6
    q_fraction: float = 0.5
    homogeneous: bool = False
    diffusion: bool = False

    def __post_init__(self):
        op.check_order(self.order)
        if isinstance(self.iterations, bool) or int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"iterations must be an integer >= 1, got {self.iterations!r}")
        if not (math.isfinite(self.q_fraction) and 0 < self.q_fraction < 1):
            raise ValueError(f"q_fraction must be in (0, 1), got {self.q_fraction!r}")


def _paths_steps(env, n_steps: int) -> tuple[int, int]:
    """(paths, steps): ⌈N/episode length⌉ episodes of ⌊N/paths⌋ steps (≥ 2), so paths·steps ≤ N."""
    paths = int(math.ceil(n_steps / env.episode_length))
    return paths, int(max(2, n_steps // paths))


def _behaviour_sampler(env, policy, n_steps: int, hold: int):
    """``key -> Transitions`` of ≈ n_steps env steps under ``policy``; action = clip(a, −1, 1)."""
    paths, steps = _paths_steps(env, n_steps)
    kernel = make_kernel(env.agent_sde, steps, policy=policy, domain=env.domain, hold=hold)

    @jax.jit
    def sample(key):
        k0, k1 = jax.random.split(key)
        s0 = jnp.asarray(env.initial_states(k0, (paths,)), jnp.float64)
        tr = kernel(k1, s0, env.dt, 1.0, static_dt=env.dt)
        return dataclasses.replace(tr, action=jnp.clip(tr.action, -1.0, 1.0))

    return sample


def _feedback_sampler(env, n_steps: int, hold: int):
    """``(G, g, key) -> Transitions`` of ≈ n_steps env steps of the feedback a = clip(Gs + g, −1, 1):
    one compilation for every (G, g) of a budget."""
    paths, steps = _paths_steps(env, n_steps)
    k = env.action_size

    @jax.jit
    def sample(G, g, key):
        pol = GaussianPolicy(mean_fn=lambda s: jnp.clip(G @ s + g, -1.0, 1.0),
                             std_fn=lambda s: jnp.zeros((k,), s.dtype))
        k0, k1 = jax.random.split(key)
        s0 = jnp.asarray(env.initial_states(k0, (paths,)), jnp.float64)
        return make_kernel(env.agent_sde, steps, policy=pol, domain=env.domain, hold=hold)(k1, s0, env.dt, 1.0,
                                                                                         static_dt=env.dt)

    return sample


def initial_policy(env, behaviour, states: np.ndarray) -> op.AffinePolicy:
    """π₀: the least-squares affine fit of the behaviour policy's mean action over ``states``."""
    with jax.enable_x64(True):
        mean = np.asarray(jax.vmap(behaviour.mean)(jnp.asarray(states)), np.float64)
    X = np.concatenate([states, np.ones((states.shape[0], 1))], axis=1)
    coef = np.linalg.lstsq(X, mean, rcond=None)[0]  # (n + 1, k)
    return op.AffinePolicy(G=coef[:-1].T.copy(), g=coef[-1].copy())


def learn(env, config: LearnerConfig, phibe: PhiBELearnerConfig, n: int, key) -> tuple[op.OptimalPhiBEResult, int]:
    """Optimal-PhiBE from a budget of ``n`` env steps (module doc): (its result, env steps used)."""
    hold = 2 if phibe.order == 2 else 1
    n_q = int(math.ceil(phibe.q_fraction * n))
    n_v = max(2, (n - n_q) // phibe.iterations)
    behaviour = behaviour_policy(env, config.behaviour_std)
    with jax.enable_x64(True):
        q_tr = _behaviour_sampler(env, behaviour, n_q, hold)(jax.random.fold_in(key, 10_000))
        q_data = op.phibe_data(q_tr, phibe.order, dt=env.dt)
        sample = _feedback_sampler(env, n_v, hold)
        used = [int(np.prod(q_tr.reward.shape))]

        def on_policy(pi, it):
            tr = sample(jnp.asarray(pi.G), jnp.asarray(pi.g), jax.random.fold_in(key, it))
            used.append(int(np.prod(tr.reward.shape)))
            return op.phibe_data(dataclasses.replace(tr, action=jnp.clip(tr.action, -1.0, 1.0)), phibe.order, dt=env.dt)

        start = initial_policy(env, behaviour, q_data.obs)
        result = op.optimal_phibe(q_data, on_policy, start, discount_rate=env.discount_rate,
                                  iterations=phibe.iterations, homogeneous=phibe.homogeneous,
                                  diffusion=phibe.diffusion)
    return result, int(sum(used))


def feedback_table(policy: op.AffinePolicy, axes) -> np.ndarray:
    """clip(Gs + g, −1, 1) at the grid nodes of ``axes``: (*nodes, k)."""
    nodes = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=-1)
    return np.clip(policy(nodes), -1.0, 1.0).reshape(tuple(len(a) for a in axes) + (policy.G.shape[0],))


def learning_curve(env_name: str, reference, s0: np.ndarray, reference_cells: int, config: LearnerConfig,
                   seed: int, progress=None, phibe: PhiBELearnerConfig | None = None) -> list[dict]:
    """One seed of Optimal-PhiBE on ``env_name``: a row per budget N (the columns of
    ``learned.learning_curve``: J(π̂_N) on the true problem, J_ratio, regret, and the fit's facts)."""
    phibe = phibe or PhiBELearnerConfig()
    env = rl_envs.make_env(env_name)
    axes = tuple(np.linspace(lo, hi, config.cells + 1) for lo, hi in zip(env.domain.lower, env.domain.upper))
    evaluate = feedback_evaluator(env.agent_sde, env.domain, env.discount_rate, axes)
    rows = []
    for i, n in enumerate(config.budgets):
        t0 = time.perf_counter()
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), i), 29)
        result, used = learn(env, config, phibe, int(n), key)
        j = float(np.mean(evaluate(feedback_table(result.policy, axes), reference_cells)(s0)))
        rows.append({"seed": seed, "x": used, "budget": int(n), "J": j, "J_ratio": j / reference.J_star,
                     "regret": reference.regret(j), "rows_used": used, "pi_iterations": phibe.iterations,
                     "pi_converged": bool(all(result.concave)), "seconds": time.perf_counter() - t0})
        if progress is not None:
            progress(f"  {OPTIMAL_PHIBE} {env_name} seed {seed} N={used}: J/J* {rows[-1]['J_ratio']:.4f}, "
                     f"regret {rows[-1]['regret']:.4f} ({rows[-1]['seconds']:.0f} s)")
    return rows


__all__ = ["PhiBELearnerConfig", "feedback_table", "initial_policy", "learn", "learning_curve"]
