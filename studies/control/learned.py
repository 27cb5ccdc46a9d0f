"""Model-based control learned from data: fit the controlled SDE from N env steps, solve its HJB, run the feedback.

The classic comparison against model-free PPO at equal samples (issue 19, item 4). For a budget of
N environment steps:

1. **collect**: episodes of the env (initial states from its initial-state distribution, the
   env's own reflected Euler–Maruyama step at its Δt) under a behaviour policy with exploration
   noise, a = clip(m(s)/scale) + N(0, std²) in agent units, m the registry's policy (LQ: its PD
   gain, not the optimum); the transitions record the applied control u = scale·clip(a, −1, 1);
2. **fit** μ̂(s, u), D̂(s, u) by `hjb_toolkit.identify.fit_drift_diffusion` (order 1, which is
   unbiased on Euler–Maruyama data; reflected and near-wall rows dropped): the linear-Gaussian
   class for LQ problems, polynomials of total degree ``degree`` in (s, u) otherwise; the reward
   rate ρ(s, u) is known;
3. **solve**: policy iteration (`pde_solvers.policy_iteration`) on the fitted SDE in agent units
   (u = scale·clip(a), a ∈ [−1, 1]) on the env's box: the learned feedback π̂_N;
4. **evaluate** π̂_N exactly on the TRUE problem (FEM on the reference grid,
   `pde_solvers.optimal.feedback_evaluator`): J(π̂_N), J(π̂_N)/J* and the normalised regret
   (J* − J)/(J* − J_ref) of `studies.control.Reference`, the same quantities as PPO's curves, so
   the two families share the axes (regret against environment steps).

Every budget of a seed is an independent collection (its own key), so the points of a curve are
independent draws of the learner at that N.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import GaussianPolicy
from hjb_toolkit.simulate import make_kernel
from pde_solvers import policy_iteration
from pde_solvers.optimal import feedback_evaluator
from rl import envs as rl_envs
from rl import sde_env
from studies.control.config import LEARNER, LearnerConfig


def behaviour_policy(env: sde_env.SDEEnv, std: float) -> GaussianPolicy:
    """a ~ N(clip(m(s)/scale, −1, 1), std²) in agent units, m the registry's policy mean (LQ: −Ks
    with the registry's PD gain K)."""
    ps, scale, k = env.spec, env.action_scale, env.action_size
    if ps.lq is not None:
        gain = jnp.asarray(ps.lq.K)
        mean = lambda s: jnp.clip(-(gain @ s) / scale, -1.0, 1.0)  # noqa: E731
    else:
        mean = lambda s: jnp.clip(ps.policy.mean(s) / scale, -1.0, 1.0)  # noqa: E731
    return GaussianPolicy(mean_fn=mean, std_fn=lambda s: jnp.full((k,), float(std)) + 0.0 * s[0])


def collect(env: sde_env.SDEEnv, policy: GaussianPolicy, n_steps: int, key):
    """About ``n_steps`` env steps (⌈N/T⌉ episodes of T = min(N, episode length) steps) under
    ``policy``; the Transitions' action is the applied control u = scale·clip(a)."""
    steps = int(min(n_steps, env.episode_length))
    paths = int(math.ceil(n_steps / steps))
    k0, k1 = jax.random.split(key)
    with jax.enable_x64(True):
        s0 = jnp.asarray(env.initial_states(k0, (paths,)), jnp.float64)
        tr = make_kernel(env.agent_sde, steps, policy=policy, domain=env.domain)(k1, s0, env.dt, 1.0,
                                                                                 static_dt=env.dt)
        return dataclasses.replace(tr, action=env.action_scale * jnp.clip(tr.action, -1.0, 1.0))


def fit(env: sde_env.SDEEnv, transitions, degree: int):
    """μ̂, D̂ of ``transitions`` (module doc, step 2)."""
    from hjb_toolkit.identify import fit_drift_diffusion  # the identification issue's module

    model_class = "linear-gaussian" if env.spec.lq is not None else "polynomial"
    return fit_drift_diffusion(transitions, model_class=model_class, degree=degree, order=1, domain=env.domain)


def learned_feedback(env: sde_env.SDEEnv, model, config: LearnerConfig):
    """Policy iteration on the fitted model in agent units: the PolicyIterationResult of π̂."""
    fitted = sde_env.action_sde(model.controlled_sde(env.sde.reward_rate), env.action_scale)
    k = env.action_size
    start = behaviour_policy(env, config.behaviour_std)
    first = GaussianPolicy(mean_fn=start.mean, std_fn=lambda s: jnp.zeros((k,)) + 0.0 * s[0])
    axes = [np.linspace(lo, hi, config.cells + 1) for lo, hi in zip(env.domain.lower, env.domain.upper)]
    nodes = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=-1)
    with jax.enable_x64(True):
        table = np.asarray(jax.vmap(start.mean)(jnp.asarray(nodes))).reshape(tuple(len(a) for a in axes) + (k,))
    return policy_iteration(fitted, first, env.domain, env.discount_rate, config.cells, action_bounds=(-1.0, 1.0),
                            tol=config.tol, max_iterations=config.max_iterations, initial_actions=table)


def learning_curve(env_name: str, reference, s0: np.ndarray, reference_cells: int, config: LearnerConfig,
                   seed: int, progress=None) -> list[dict]:
    """One seed of the learner on ``env_name``: a row per budget N with J(π̂_N) on the true
    problem, J_ratio, regret and the fit's and solve's facts."""
    env = rl_envs.make_env(env_name)
    axes = tuple(np.linspace(lo, hi, config.cells + 1) for lo, hi in zip(env.domain.lower, env.domain.upper))
    evaluate = feedback_evaluator(env.agent_sde, env.domain, env.discount_rate, axes)
    behaviour = behaviour_policy(env, config.behaviour_std)
    rows = []
    for i, n in enumerate(config.budgets):
        t0 = time.perf_counter()
        key = jax.random.fold_in(jax.random.PRNGKey(seed), i)
        tr = collect(env, behaviour, int(n), key)
        model = fit(env, tr, config.degree)
        result = learned_feedback(env, model, config)
        j = float(np.mean(evaluate(np.clip(result.actions, -1.0, 1.0), reference_cells)(s0)))
        rows.append({"seed": seed, "x": int(tr.obs.shape[0] * tr.obs.shape[1]), "budget": int(n), "J": j,
                     "J_ratio": j / reference.J_star, "regret": reference.regret(j),
                     "rows_used": model.n_rows_used, "pi_iterations": result.iterations,
                     "pi_converged": result.converged, "seconds": time.perf_counter() - t0})
        if progress is not None:
            progress(f"  {LEARNER} {env_name} seed {seed} N={rows[-1]['x']}: J/J* {rows[-1]['J_ratio']:.4f}, "
                     f"regret {rows[-1]['regret']:.4f} ({rows[-1]['seconds']:.0f} s)")
    return rows


__all__ = ["LEARNER", "LearnerConfig", "behaviour_policy", "collect", "fit", "learned_feedback", "learning_curve"]
