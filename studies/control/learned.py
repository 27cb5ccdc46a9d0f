"""Model-based control learned from data: fit the controlled SDE from N env steps, solve its HJB, run the feedback.

The classic comparison against model-free PPO at equal samples (issue 19, item 4). For a budget of
N environment steps:

1. **collect**: episodes of the env (initial states from its initial-state distribution, the
   env's own reflected Euler–Maruyama step at its Δt) under a behaviour policy with exploration
   noise, a = clip(m(s)/scale) + N(0, std²) in agent units, m the registry's policy (LQ: its PD
   gain, not the optimum); the transitions record the applied control u = scale·clip(a, −1, 1);
2. **fit** μ̂(s, u), D̂(s, u) by `hjb_toolkit.identify.fit_drift_diffusion` (order 1, which is
   unbiased on Euler–Maruyama data; reflected end points mirrored back, every row kept): the
   linear-Gaussian class for LQ problems, polynomials of total degree ``degree`` in (s, u)
   otherwise; the reward rate ρ(s, u) is given exactly (``reward="exact"``) or fitted from the
   data (``reward="fitted"``: least squares of r/Δt on the monomials of total degree
   ``reward_degree`` in (s, u), :func:`fit_reward`);
3. **solve**: policy iteration (`pde_solvers.policy_iteration`) on the fitted SDE in agent units
   (u = scale·clip(a), a ∈ [−1, 1]) on the env's box: the learned feedback π̂_N;
4. **evaluate** π̂_N exactly on the TRUE problem (FEM on the reference grid,
   `pde_solvers.optimal.feedback_evaluator`): J(π̂_N), J(π̂_N)/J* and the normalised regret
   (J* − J)/(J* − J_ref) of `studies.control.Reference`, the same quantities as PPO's curves, so
   the two families share the axes (regret against environment steps).

The budgets of a seed are NESTED: one data stream per seed (episodes of the env's length, or PPO's
rollouts), and the fit at budget N uses its first N env steps, so each budget's data contain the
smaller budgets' and a seed's points form a learning curve (:func:`budget_prefix`).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from hjb_toolkit import GaussianPolicy
from hjb_toolkit.sde import ParametricSDE
from hjb_toolkit.simulate import Transitions, make_kernel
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
    """At least ``n_steps`` env steps (⌈N/T⌉ episodes of T = the episode length) under ``policy``;
    the Transitions' action is the applied control u = scale·clip(a)."""
    steps = int(env.episode_length)
    paths = int(math.ceil(n_steps / steps))
    k0, k1 = jax.random.split(key)
    with jax.enable_x64(True):
        s0 = jnp.asarray(env.initial_states(k0, (paths,)), jnp.float64)
        tr = make_kernel(env.agent_sde, steps, policy=policy, domain=env.domain)(k1, s0, env.dt, 1.0,
                                                                                 static_dt=env.dt)
        return dataclasses.replace(tr, action=env.action_scale * jnp.clip(tr.action, -1.0, 1.0))


def budget_prefix(tr: Transitions, n: int) -> Transitions:
    """The first ``n`` env steps of a stream, in the order they were taken (path by path, step by
    step: ``obs`` (P, T, ·) flattened path-major), as n one-step paths (the order-1 fit needs single
    steps). A smaller budget's rows are a prefix of a larger one's."""
    def first(x):
        x = np.asarray(x)
        flat = x.reshape((-1,) + x.shape[2:])
        if flat.shape[0] < n:
            raise ValueError(f"the stream has {flat.shape[0]} steps, fewer than the budget {n}")
        return flat[:n].reshape((n, 1) + x.shape[2:])

    return Transitions(obs=first(tr.obs), action=first(tr.action), reward=first(tr.reward),
                       next_obs=first(tr.next_obs), reflected=None if tr.reflected is None else first(tr.reflected),
                       dt=tr.dt)


def ppo_stream(env_name: str, seeds: int, n_steps: int, preset_task: dict):
    """PPO's own first ``n_steps`` env steps of each of ``seeds`` seeds, as Transitions (seed, steps
    in time order, ·) with the applied control u and the reflection marks.

    The run is the control study's PPO run of ``preset_task`` (`studies.control.compute.run_config`)
    with one update per chunk: before each update the rollout PPO is about to collect is replayed
    with PPO's own key (`rl.ppo.update` splits ``ts.rng`` into (rng, k_roll, k_sgd)), params,
    normaliser and env states, then the update runs. The replay also records whether each step's
    Euler point left the box (the env's step key is ``split(info["rng"], 3)[1]``)."""
    from hjb_toolkit.simulate import step_fn
    from rl import networks as nets
    from rl import ppo
    from studies.control.compute import run_config

    cfg = run_config({**preset_task, "env": env_name, "seeds": seeds, "timesteps": n_steps, "eval_every": 1})
    trainer = ppo.make_trainer(cfg)
    env, actor = trainer.env, trainer.actor
    base = rl_envs.make_env(env_name)
    sde = base.agent_sde
    lo, hi = jnp.asarray(base.domain.lower, jnp.float32), jnp.asarray(base.domain.upper, jnp.float32)

    def replay_one(ts):
        _, k_roll, _ = jax.random.split(ts.rng, 3)
        norm = ts.normalizer if cfg.normalize_obs else None

        def env_step(env_state, key):
            obs = env_state.obs
            mean, log_std = actor.apply(ts.params["actor"], nets.normalize(norm, obs))
            action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
            clipped = jnp.clip(action, -1.0, 1.0)

            def free(state, a):
                _, k_step, _ = jax.random.split(state.info["rng"], 3)
                return step_fn(sde, sde_env._HeldAction(a))(k_step, state.obs, base.dt, 1.0)[2]

            s_free = jax.vmap(free)(env_state, clipped)
            nxt = jax.vmap(env.step)(env_state, clipped)
            out = {"obs": obs, "action": clipped, "reward": nxt.reward, "next_obs": nxt.info["final_obs"],
                   "reflected": jnp.any((s_free < lo) | (s_free > hi), axis=-1)}
            return nxt, out

        return jax.lax.scan(env_step, ts.env_state, jax.random.split(k_roll, cfg.num_steps))[1]

    replay = jax.jit(jax.vmap(replay_one))
    hparams = ppo.hyperparameters(cfg)
    ts = trainer.init(trainer.seed_keys())
    parts = []
    for _ in range(int(math.ceil(n_steps / (cfg.num_steps * cfg.num_envs)))):
        parts.append(jax.tree.map(np.asarray, replay(ts)))  # (seeds, T, E, ·) time-major
        ts, _ = trainer.chunk(ts, hparams)
    cat = {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}  # (seeds, updates·T, E, ·)
    flat = {k: v.reshape((v.shape[0], -1) + v.shape[3:])[:, :n_steps] for k, v in cat.items()}
    return Transitions(obs=flat["obs"].astype(np.float64), action=base.action_scale * flat["action"].astype(np.float64),
                       reward=flat["reward"].astype(np.float64), next_obs=flat["next_obs"].astype(np.float64),
                       reflected=flat["reflected"], dt=base.dt)


@dataclasses.dataclass(frozen=True)
class FittedReward:
    """ρ̂(s, u) = ψ(s, u)·coef, ψ the monomials ``exponents`` (q, n + k) in (s, u): a jnp function
    (s, u) → scalar; ``coef`` may be a tracer (a compiled program's argument)."""

    exponents: np.ndarray
    coef: object

    def __call__(self, s, a):
        z = jnp.concatenate([jnp.atleast_1d(s), jnp.atleast_1d(a)])
        return jnp.dot(jnp.prod(z[None, :] ** jnp.asarray(self.exponents), axis=-1), self.coef)


def fit_reward(transitions: Transitions, degree: int) -> FittedReward:
    """ρ̂(s, u) = ψ(s, u)·c: least squares of r/Δt on the monomials ψ of total degree ``degree`` in
    (s, u) (the env's r = ρ(s, u)Δt exactly, so a ρ in the class is recovered to round-off)."""
    from hjb_toolkit.identify import monomial_exponents

    s = np.asarray(transitions.obs, np.float64).reshape(-1, transitions.obs.shape[-1])
    u = np.asarray(transitions.action, np.float64).reshape(s.shape[0], -1)
    x = np.concatenate([s, u], axis=1)
    exps = monomial_exponents(x.shape[1], int(degree))
    phi = np.prod(x[:, None, :] ** exps[None], axis=-1)
    y = np.asarray(transitions.reward, np.float64).reshape(-1) / float(transitions.dt)
    return FittedReward(exps, np.linalg.lstsq(phi, y, rcond=None)[0])


def learner_sde(env: sde_env.SDEEnv, model, reward_rate: FittedReward | None = None) -> ParametricSDE:
    """The fitted controlled SDE in agent units, μ̂, σ̂ of ``model`` and ρ̂ = ``reward_rate`` (None:
    the env's exact ρ), as a member of the family of every fit of the same structure on this env
    (:class:`hjb_toolkit.sde.ParametricSDE`): policy iteration then compiles once per structure,
    not once per fit (issue 32; before, 18 compiles and ≈ 35 s of a pendulum fit's 40 s)."""
    exact = env.sde.reward_rate
    fitted = reward_rate is not None
    exponents = reward_rate.exponents if fitted else None

    def family(params):
        rho = FittedReward(exponents, params["reward"]) if fitted else exact
        return sde_env.action_sde(model.with_coefficients(params["model"]).controlled_sde(rho), env.action_scale)

    key = ("control-learner", env.problem, float(env.action_scale), model.structure(),
           None if not fitted else (exponents.tobytes(), exponents.shape))
    params = {"model": model.coefficients(), "reward": np.asarray(reward_rate.coef, np.float64) if fitted else ()}
    return ParametricSDE(family, params, key)


def fit(env: sde_env.SDEEnv, transitions, degree: int):
    """μ̂, D̂ of ``transitions`` (module doc, step 2)."""
    from hjb_toolkit.identify import fit_drift_diffusion  # the identification issue's module

    model_class = "linear-gaussian" if env.spec.lq is not None else "polynomial"
    # the env steps are single Euler steps: mirroring the reflected end points back is exact (identify)
    return fit_drift_diffusion(transitions, model_class=model_class, degree=degree, order=1, domain=env.domain,
                               walls="unmirror")


def learned_feedback(env: sde_env.SDEEnv, model, config: LearnerConfig, reward_rate=None, *, fitted=None):
    """Policy iteration on the fitted model in agent units: the PolicyIterationResult of π̂;
    ``reward_rate`` (s, u): the fitted ρ̂ (None: the env's exact ρ). ``fitted``: the SDE to solve in
    place of :func:`learner_sde`'s (e.g. the same fit in closure form, as a reference)."""
    fitted = learner_sde(env, model, reward_rate) if fitted is None else fitted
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
                   seed: int, progress=None, *, behaviour: str = "pd", reward: str = "exact", stream=None,
                   name: str = LEARNER) -> list[dict]:
    """One seed of the learner on ``env_name``: a row per budget N with J(π̂_N) on the true
    problem, J_ratio, regret and the fit's and solve's facts. The budgets are nested (module doc):
    one stream per seed, the PD-plus-noise behaviour's (``behaviour="pd"``) or ``stream`` (PPO's
    steps of this seed, ``behaviour="ppo"``); ``reward``: "exact" ρ or "fitted" ρ̂."""
    env = rl_envs.make_env(env_name)
    axes = tuple(np.linspace(lo, hi, config.cells + 1) for lo, hi in zip(env.domain.lower, env.domain.upper))
    evaluate = feedback_evaluator(env.agent_sde, env.domain, env.discount_rate, axes)
    top = int(max(config.budgets))
    if behaviour == "pd":
        stream = collect(env, behaviour_policy(env, config.behaviour_std), top, jax.random.PRNGKey(seed))
    elif stream is None:
        raise ValueError("behaviour='ppo' needs the seed's PPO stream (ppo_stream)")
    rows = []
    for n in sorted(int(b) for b in config.budgets):
        t0 = time.perf_counter()
        tr = budget_prefix(stream, n)
        model = fit(env, tr, config.degree)
        rho = fit_reward(tr, config.reward_degree) if reward == "fitted" else None
        result = learned_feedback(env, model, config, rho)
        j = float(np.mean(evaluate(np.clip(result.actions, -1.0, 1.0), reference_cells)(s0)))
        rows.append({"seed": seed, "x": int(tr.obs.shape[0] * tr.obs.shape[1]), "budget": int(n), "J": j,
                     "J_ratio": j / reference.J_star, "regret": reference.regret(j),
                     "rows_used": model.n_rows_used, "rows_unmirrored": model.n_unmirrored,
                     "pi_iterations": result.iterations, "pi_converged": result.converged,
                     "seconds": time.perf_counter() - t0})
        if progress is not None:
            progress(f"  {name} {env_name} seed {seed} N={rows[-1]['x']}: J/J* {rows[-1]['J_ratio']:.4f}, "
                     f"regret {rows[-1]['regret']:.4f} ({rows[-1]['seconds']:.0f} s)")
    return rows


__all__ = ["FittedReward", "LEARNER", "LearnerConfig", "behaviour_policy", "budget_prefix", "collect", "fit",
           "fit_reward", "learned_feedback", "learner_sde", "learning_curve", "ppo_stream"]
