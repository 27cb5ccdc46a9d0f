"""Model-free against model-based control on the same SDEs: PPO where V^π and the optimum are known.

PPO trains on an ``sde:<problem>`` environment (`rl.sde_env`); after every chunk (K =
``updates_per_chunk`` updates) :class:`ExactEvaluation`, the ``on_chunk`` hook of
`rl.train_loop.run_training`, evaluates the learner's current policy π_k exactly:

1. the actor becomes a `hjb_toolkit.GaussianPolicy` in the raw state coordinates (mean and std of
   the network through the observation normaliser, in the agent's action units a; the env applies
   u = scale·clip(a)), and the environment's SDE in those units (`rl.sde_env.action_sde`) is
   averaged under it by Gauss–Hermite quadrature (``method="quadrature"``, exact for what the
   simulator runs, clipping included);
2. V^{π_k} is solved by FEM (`pde_solvers.solve_fem`, P1, ``cells`` per axis) and its gradient
   taken by central differences of the nodal values;
3. recorded per seed (columns of ``returns_seed<k>.csv``, :data:`EXACT_COLUMNS`):
   - ``critic_{relative,centred,h1}_{grid,onpolicy}``: the critic's error against V^{π_k}
     (`hjb_toolkit.errors.value_errors`) on the FEM nodes of the inner half of the box (uniform)
     and on the on-policy states (the states of Monte-Carlo episodes of π_k, drawn as PPO draws
     its batches: episodes from the initial-state distribution, every step);
   - ``J`` = E_{s0}[V^{π_k}(s0)] over fixed draws of the initial-state distribution; ``J_star``
     the optimum of the SAME problem (:func:`reference`: policy iteration on the env's box, with its
     reflection and its action clipping |a| ≤ 1; the whole-space LQR stays as a cross-check in the
     interior), ``J_ratio`` = J/J* (≥ 1 for these cost problems) and the shift-invariant
     normalised ``regret`` = (J* − J)/(J* − J_ref), J_ref the :data:`BASELINE` policy (0 =
     optimal, 1 = no better than no control; the ratio is not invariant under adding a constant to
     the reward, and the state noise alone sets a large part of J*);
   - ``J_mean``, ``regret_mean``: the same for π_k's mean action run deterministically (the
     feedback PPO would deploy; the cost of the action noise itself is :func:`exploration_cost`,
     J of N(a*, std²) against a*, reported per run);
   - ``J_env`` ± ``J_env_se``: the value of the chain the env runs AT ITS Δt (reflected
     Euler–Maruyama, actions held for Δt, r = ρΔt), by Monte Carlo with a martingale control
     variate (:func:`chain_value`), and ``dt_gap`` = (J_env − J)/|J|, its O(Δt) distance to the
     continuous-time value: the study's Δt values make it a Δt sweep;
   - ``action_gap``: the on-policy RMS ‖μ_k(s) − a*(s)‖ in control units u, and
     ``action_gap_rel`` = that / RMS ‖a*(s)‖.

The critic estimates the discrete value Σ_k γ_d^k r_k with r = ρΔt, which approximates V^π in
continuous units to O(Δt): the two are compared directly.

Beside PPO, Optimal-PhiBE (`studies.control.phibe_learner`, model-free policy iteration with PhiBE
evaluation and a quadratic Q-function, from the same budgets) and the model-based learner
(`studies.control.learned`) learn from N env steps; the model-based one fits the controlled SDE from N env
steps, solves the fitted HJB by policy iteration and is evaluated exactly on the true problem:
regret against env steps on the same axes.

:func:`run` is ``hjbtk study control`` (the study contract, `studies.runtime.contract`): problems × Δt ×
(critics + the learner), each run ``seeds`` seeds (PPO's vmapped), through the shared run grid
(`studies.runtime.rungrid`: resumable runs, a local or Ray executor); tables (:func:`make_tables`:
``curves.csv`` against environment steps, per-seed ``final.csv``, ``steps_to_threshold.csv`` — the
env steps each learner needs to reach a regret of ``threshold``, median over seeds, bootstrap
interval, censored at the budget —, ``run_info.csv`` and ``references.csv``); figures of regret,
critic error and action gap on log axes with log-scale bands and a summary that compares each critic
with TD seed by seed (seed k of every critic shares seed k's keys: paired log-ratios of the regret and
the critic error, Holm over the summary's family), drawn from the tables by `studies.control.render`. ``hjbtk train --env sde:P`` records the same columns through
:class:`PeriodicEvaluation` (``--exact-every K``). Measured numbers live in the committed results
(docs/results/control/), not here.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import RegularGridInterpolator

from hjb_toolkit import Coefficients, FixedPolicyProblem, GaussianPolicy
from hjb_toolkit.errors import value_errors
from hjb_toolkit.io import read_json, write_csv, write_json
from hjb_toolkit.sde import gauss_hermite
from hjb_toolkit.simulate import make_kernel, reflect
from pde_solvers import policy_iteration, solve_fem
from pde_solvers.optimal import feedback_evaluator
from pde_solvers.reference import nodal_gradient, node_grid
from rl import envs as rl_envs
from rl import networks as nets
from rl import sde_env, train_loop
from rl.presets import from_preset
from studies.control.config import (BASELINE, DEFAULT_CRITICS, LEARNER, LEARNER_VARIANTS, LEARNERS, OPTIMAL_PHIBE, STUDY,
                                    ControlConfig, EvaluationConfig, LearnerConfig, Run)
from studies.control.tables import (curve_rows, final_rows, format_log, format_ratio, headline, info_row, log_interval,
                                    median_interval, steps_text, steps_to_threshold, threshold_rows)
from studies.runtime import resources, rungrid
from studies.runtime.contract import Progress, Render, StudyResult
from studies.runtime.rungrid import FINAL_FRACTION


# ----------------------------------------------------------------------------- the reference


@dataclass(frozen=True)
class Reference:
    """The optimum of the problem the environment poses, on the fixed initial states.

    Fields:
      J_star: E_{s0}[V*(s0)], V* by policy iteration on the env's box, reflection and action
        clipping (agent actions a ∈ [−1, 1], u = scale·a).
      action: a*(s) in control units u (jax function (n,) → (k,)).
      agent_action: a*(s) in the agent's units, in [−1, 1].
      value: V* (a ValueSolution), axes: the policy-iteration grid, table: a* (agent units) on it.
      J_ref: E_{s0}[V^{ref}(s0)] of the baseline policy :data:`BASELINE`.
      J_lqr, lqr_interior_gap: LQ problems only (else nan): the whole-space discounted-LQR J on the
        same s0, and max|V* − V_LQR| / max|V_LQR| over the nodes of the inner third of the box.
      method, seconds: how J* was found, and the time it took.
    """

    J_star: float
    action: object
    agent_action: object
    value: object
    axes: tuple
    table: np.ndarray
    J_ref: float
    J_lqr: float
    lqr_interior_gap: float
    method: str
    seconds: float

    def regret(self, j: float) -> float:
        """The normalised regret (J* − J)/(J* − J_ref): 0 at the optimum, 1 at the baseline;
        invariant under adding a constant to the reward rate (unlike J/J*)."""
        return (self.J_star - j) / (self.J_star - self.J_ref)


def _initial_guess(env: sde_env.SDEEnv) -> GaussianPolicy:
    """The first policy of the box policy iteration, in agent units: the registry's policy (LQ:
    the LQR gain) divided by the action scale and clipped, deterministic."""
    ps, scale, k = env.spec, env.action_scale, env.action_size
    if ps.lq is not None:
        gain = jnp.asarray(ps.lq.optimal().K)
        mean = lambda s: jnp.clip(-(gain @ s) / scale, -1.0, 1.0)  # noqa: E731
    else:
        mean = lambda s: jnp.clip(ps.policy.mean(s) / scale, -1.0, 1.0)  # noqa: E731
    return GaussianPolicy(mean_fn=mean, std_fn=lambda s: jnp.zeros((k,)) + 0.0 * s[0])


@lru_cache(maxsize=8)
def reference(problem: str, initial_key: tuple, reference_cells: int) -> Reference:
    """The optimum of the problem ``sde:<problem>`` poses (any Δt: the continuous-time problem),
    by policy iteration on its box with its action bounds, cached. ``initial_key`` = (seed, count)
    of the initial-state draws J* averages over."""
    t0 = time.perf_counter()
    env = rl_envs.make_env(sde_env.env_name(problem))
    s0 = initial_states(env, *initial_key)
    with jax.enable_x64(True):
        result = policy_iteration(env.agent_sde, _initial_guess(env), env.domain, env.discount_rate,
                                  reference_cells, action_bounds=(-1.0, 1.0), tol=1e-6, averaging="quadrature")
        agent = result.feedback()
        scale = env.action_scale

        def action(s):
            return scale * jnp.clip(agent(s), -1.0, 1.0)

        evaluate = feedback_evaluator(env.agent_sde, env.domain, env.discount_rate, result.axes)
        zero = evaluate(np.zeros_like(result.actions), reference_cells)
    j_lqr = gap = math.nan
    if env.spec.lq is not None:
        opt = env.spec.lq.optimal()
        j_lqr = float(np.mean(opt.value(s0)))
        _, nodes = node_grid(env.domain, reference_cells)
        inner = nodes[env.domain.shrink(1.0 / 3.0).contains(nodes)]
        v_lqr = np.asarray(opt.value(inner))
        gap = float(np.max(np.abs(result.value(inner) - v_lqr)) / np.max(np.abs(v_lqr)))
    return Reference(J_star=float(np.mean(result.value(s0))), action=action, agent_action=agent, value=result.value,
                     axes=result.axes, table=np.asarray(result.actions), J_ref=float(np.mean(zero(s0))),
                     J_lqr=j_lqr, lqr_interior_gap=gap,
                     method=f"policy iteration on the box, |a| <= 1 ({result.iterations} evaluations, "
                            f"{reference_cells} cells)", seconds=time.perf_counter() - t0)


def policy_J(env: sde_env.SDEEnv, policy: GaussianPolicy, cells: int, s0: np.ndarray) -> float:
    """E_{s0}[V^π(s0)] of a Gaussian policy in agent units (clipped by the env), by FEM of the
    exactly averaged problem (Gauss–Hermite quadrature over the action)."""
    with jax.enable_x64(True):
        problem = env.agent_sde.averaged(policy, env.discount_rate, env.domain, method="quadrature")
        return float(np.mean(solve_fem(problem, cells)(s0)))


def exploration_cost(env: sde_env.SDEEnv, ref: Reference, std, cells: int, s0: np.ndarray) -> dict[str, float]:
    """What the action noise alone costs: J of N(a*(s), diag(std²)) (agent units, clipped as the
    env clips) against the deterministic a* (both by FEM, ``cells`` per axis), as J_explore and
    as a regret (exploration_regret = regret(J_explore) − regret(J_det): the share of J* − J_ref
    that the noise costs)."""
    k = env.action_size
    std = np.broadcast_to(np.asarray(std, np.float64), (k,))
    j = policy_J(env, GaussianPolicy(mean_fn=ref.agent_action, std_fn=lambda s: jnp.asarray(std) + 0.0 * s[0]),
                 cells, s0)
    det = _deterministic_optimum_J(env.problem, ref, cells, s0.tobytes())
    return {"J_explore": j, "J_deterministic_optimum": det, "exploration_regret": ref.regret(j) - ref.regret(det)}


_DETERMINISTIC: dict = {}


def _deterministic_optimum_J(problem: str, ref: Reference, cells: int, key: bytes) -> float:
    """J of the deterministic a* on ``cells`` (cached: one solve per problem and mesh)."""
    if (problem, cells, key) not in _DETERMINISTIC:
        env = rl_envs.make_env(sde_env.env_name(problem))
        s0 = np.frombuffer(key).reshape(-1, env.domain.dim)
        with jax.enable_x64(True):
            evaluate = feedback_evaluator(env.agent_sde, env.domain, env.discount_rate, ref.axes)
            _DETERMINISTIC[(problem, cells, key)] = float(np.mean(evaluate(ref.table, cells)(s0)))
    return _DETERMINISTIC[(problem, cells, key)]


# ----------------------------------------------------------------------------- the value at the env's Δt

@dataclass(frozen=True)
class SmoothValue:
    """A polynomial V(s) = Σ_e c_e Π_i (s_i/scale_i)^{e_i} (total degree ≤ d): the control
    variate's V. Any V keeps :func:`chain_value` unbiased; a smooth one makes the Gauss–Hermite
    expectation of a step exact, and one close to V^π makes the variance small."""

    exponents: np.ndarray
    scale: np.ndarray
    coef: np.ndarray

    @staticmethod
    def fit(nodes: np.ndarray, values: np.ndarray, degree: int) -> "SmoothValue":
        """Least squares on nodal values (N, n) → (N,)."""
        n = nodes.shape[1]
        scale = np.maximum(np.max(np.abs(nodes), axis=0), 1e-12)
        exps = np.array([e for e in np.ndindex(*([degree + 1] * n)) if sum(e) <= degree])
        coef = np.linalg.lstsq(_monomials(nodes / scale, exps), values, rcond=None)[0]
        return SmoothValue(exps, scale, coef)

    def __call__(self, s, coef=None):
        """V at one state (n,) (jax); ``coef`` overrides the coefficients (a traced argument)."""
        c = self.coef if coef is None else coef
        return jnp.dot(jnp.prod((s / jnp.asarray(self.scale))[None, :] ** jnp.asarray(self.exponents), axis=-1), c)


def _monomials(x: np.ndarray, exps: np.ndarray) -> np.ndarray:
    return np.prod(x[:, None, :] ** exps[None], axis=-1)


def value_degree(dim: int) -> int:
    """Degree of the control variate's polynomial V: 6 in 1-D, 4 in 2-D, 2 beyond."""
    return {1: 6, 2: 4}.get(dim, 2)


def _chain_paths(env: sde_env.SDEEnv, policy, v_fn, key, s_paths, steps: int, order: int):
    """(G, Y, V(s0)) per path: the plain discounted return and the control-variate one
    (:func:`chain_value`); jax, traceable in the policy's and V's parameters."""
    dt, gd = env.dt, env.discount()
    lo, hi = jnp.asarray(env.domain.lower), jnp.asarray(env.domain.upper)
    nodes_z, weights = (jnp.asarray(x) for x in gauss_hermite(order, env.domain.dim))
    sde = env.agent_sde
    tr = make_kernel(sde, steps, policy=policy, domain=env.domain)(key, s_paths, dt, 1.0, static_dt=dt)

    def expected_next(s, a):
        mean = s + sde.drift(s, a) * dt
        sig = sde.diffusion(s, a) * math.sqrt(dt)
        return jnp.dot(weights, jax.vmap(v_fn)(reflect(mean[None, :] + nodes_z @ sig.T, lo, hi)))

    paths = s_paths.shape[0]
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    ev = jax.vmap(expected_next)(flat(tr.obs), flat(tr.action)).reshape(paths, steps)
    vn = jax.vmap(v_fn)(flat(tr.next_obs)).reshape(paths, steps)
    disc = gd ** jnp.arange(steps)
    g = jnp.sum(disc * tr.reward, axis=1)
    y = g - jnp.sum(gd * disc * (vn - ev), axis=1)
    return g, y, jax.vmap(v_fn)(s_paths), tr.obs


def _chain_summary(g, y, v0, v0_all: float) -> dict[str, float]:
    g, y, v0 = (np.asarray(x, np.float64) for x in (g, y, v0))
    resid, n = y - v0, g.size
    return {"J_env": float(resid.mean() + v0_all), "J_env_se": float(resid.std(ddof=1) / math.sqrt(n)),
            "J_plain": float(g.mean()), "J_plain_se": float(g.std(ddof=1) / math.sqrt(n))}


def chain_value(env: sde_env.SDEEnv, policy: GaussianPolicy, s0: np.ndarray, v_fn, key, paths: int,
                steps: int | None = None, order: int = 4) -> dict[str, float]:
    """The value of the chain the env runs (reflected Euler–Maruyama at the env's Δt, actions
    a ~ π held for Δt, u = scale·clip(a), r = ρΔt), E[Σ_{k<N} γ_d^k r_k] averaged over ``s0``
    (N = the episode length), by Monte Carlo through the env's own step with a martingale
    control variate:

        Y = Σ_k γ_d^k r_k − Σ_k γ_d^{k+1} (V(s_{k+1}) − E[V(s_{k+1}) | s_k, a_k]),

    E[·| s_k, a_k] by Gauss–Hermite over the step's noise (``order`` nodes per axis; exact for a
    polynomial V of degree ≤ 2·order − 1 away from the walls). The correction has mean zero for
    any V, so E[Y] = E[G]; with V ≈ V^π, Var Y ≪ Var G. The estimate subtracts V(s0) path by path
    and adds back its mean over all of ``s0`` (paths cycle through ``s0``).

    Returns: J_env (the estimate) and J_env_se; J_plain and J_plain_se (no control variate)."""
    steps = env.episode_length if steps is None else int(steps)
    with jax.enable_x64(True):
        s_paths = jnp.asarray(np.resize(s0, (paths, env.domain.dim)))
        g, y, v0, _ = jax.jit(lambda k, sp: _chain_paths(env, policy, v_fn, k, sp, steps, order))(key, s_paths)
        v0_all = float(np.mean(np.asarray(jax.vmap(v_fn)(jnp.asarray(s0)))))
    return _chain_summary(g, y, v0, v0_all)


def initial_states(env: sde_env.SDEEnv, seed: int, count: int) -> np.ndarray:
    """``count`` fixed draws (float64) of the environment's initial-state distribution."""
    box = env.initial_box
    return np.random.default_rng(seed).uniform(box.lower, box.upper, size=(count, box.dim))


# ----------------------------------------------------------------------------- exact evaluation

def actor_policy(trainer, params: dict, normalizer) -> GaussianPolicy:
    """PPO's actor of one seed as a GaussianPolicy of the raw state (agent's action units)."""
    norm = normalizer if trainer.config.normalize_obs else None

    def mean(s):
        m, _ = trainer.actor.apply(params["actor"], nets.normalize(norm, s))
        return m

    def std(s):
        _, log_std = trainer.actor.apply(params["actor"], nets.normalize(norm, s))
        return jnp.exp(log_std) + 0.0 * s[0]

    return GaussianPolicy(mean_fn=mean, std_fn=std)


def _seed(tree, k: int):
    return jax.tree.map(lambda x: x[k], tree)


class _Holder:
    """The actor parameters that the coefficient functions of :class:`_PolicyProblem` read at trace
    time: set inside the jitted evaluator, so one compilation serves every π_k of a run."""

    def __init__(self, trainer, params, normalizer):
        self.trainer = trainer
        self.set(params, normalizer)

    def set(self, params, normalizer) -> None:
        self.policy = actor_policy(self.trainer, params, normalizer)


class _PolicyProblem(FixedPolicyProblem):
    """π_k's averaged problem: the coefficients of ``ControlledSDE.averaged`` under the actor,
    evaluated by one jitted function of the actor's parameters (``fast(params, normalizer,
    points)``), compiled once per run instead of once per evaluation."""

    def __init__(self, averaged: FixedPolicyProblem, holder: _Holder, fast, params, normalizer):
        self._fast, self._args = fast, (params, normalizer)
        holder.set(params, normalizer)  # concrete parameters for the constructor's shape checks
        super().__init__(averaged.domain, averaged.drift, averaged.diffusion, averaged.reward_rate,
                         averaged.discount_rate, name=averaged.name)

    def coefficients(self, points, check: bool = True) -> Coefficients:
        p = np.asarray(points, dtype=np.float64)
        with jax.enable_x64(True):
            mu, d, div, rho = (np.asarray(a, dtype=np.float64) for a in self._fast(*self._args, jnp.asarray(p)))
        c = Coefficients(points=p, drift=mu, diffusion=d, div_diffusion=div, reward_rate=rho)
        if check and not all(np.all(np.isfinite(a)) for a in (mu, d, div, rho)):
            raise FloatingPointError(f"{self.name}: non-finite averaged coefficients (the policy diverged?)")
        return c


class ExactEvaluation:
    """The ``on_chunk`` hook that evaluates the current policy of every seed exactly (module doc).

    Args:
      env_name: the run's ``sde:`` environment.
      evaluation: an :class:`EvaluationConfig`.
    """

    def __init__(self, env_name: str, evaluation: EvaluationConfig = EvaluationConfig()):
        if rl_envs.spec(env_name).family != "sde":
            raise ValueError(f"the exact evaluation needs an {sde_env.PREFIX}<problem> env, got {env_name!r}")
        self.env = rl_envs.make_env(env_name)
        self.config = evaluation
        env = self.env
        self.s0 = initial_states(env, evaluation.seed, evaluation.initial_states)
        self.reference = reference(env.problem, (evaluation.seed, evaluation.initial_states),
                                   evaluation.reference_cells)
        self.cells = evaluation.cells_for(env.domain.dim)
        self.axes, self.nodes = node_grid(env.domain, self.cells)
        self._smooth = SmoothValue.fit(self.nodes, np.zeros(len(self.nodes)), value_degree(env.domain.dim))
        self._features = _monomials(self.nodes / self._smooth.scale, self._smooth.exponents)
        self.inner = env.domain.shrink(0.5).contains(self.nodes)
        self.seconds: dict[str, float] = {"fem": 0.0, "monte_carlo": 0.0, "other": 0.0}
        self.evaluations = 0
        self._trainer = None

    def _build(self, trainer, params, normalizer) -> None:
        """The jitted pieces of one run (its actor and critic modules): built at the first call."""
        env, cfg = self.env, self.config
        holder = _Holder(trainer, params, normalizer)
        policy = GaussianPolicy(mean_fn=lambda s: holder.policy.mean(s), std_fn=lambda s: holder.policy.std(s))
        averaged = env.agent_sde.averaged(policy, env.discount_rate, env.domain, method="quadrature",
                                          name=f"{env.problem}-pi_k")

        sde = env.agent_sde

        def mean_diffusion(s):
            sig = sde.diffusion(s, holder.policy.mean(s))
            return sig @ sig.T

        # μ_k run deterministically: the feedback PPO would deploy, comparable with the learned one
        deterministic = FixedPolicyProblem(env.domain, lambda s: sde.drift(s, holder.policy.mean(s)), mean_diffusion,
                                           lambda s: sde.reward_rate(s, holder.policy.mean(s)), env.discount_rate,
                                           name=f"{env.problem}-mu_k")

        def pointwise_of(problem):
            def pointwise(s):
                jac = jax.jacfwd(problem.diffusion)(s)
                return problem.drift(s), problem.diffusion(s), jnp.einsum("iji->j", jac), problem.reward_rate(s)

            return pointwise

        def coefficients_of(problem):
            def coefficients(params, normalizer, points):
                holder.set(params, normalizer)
                return jax.vmap(pointwise_of(problem))(points)

            return coefficients

        n_steps = trainer.env.episode_length  # the run's episodes, as PPO samples them

        smooth = self._smooth

        def monte_carlo(params, normalizer, coef, key, s0):
            return _chain_paths(env, actor_policy(trainer, params, normalizer), lambda s: smooth(s, coef), key, s0,
                                n_steps, 4)

        def diagnostics(params, normalizer, grid, visited):
            norm = normalizer if trainer.config.normalize_obs else None
            value = jax.vmap(jax.value_and_grad(lambda s: trainer.critic.apply(params["critic"],
                                                                                nets.normalize(norm, s))))
            mean = jax.vmap(actor_policy(trainer, params, normalizer).mean)(visited)
            return value(grid), value(visited), env.action_scale * jnp.clip(mean, -1.0, 1.0), \
                jax.vmap(self.reference.action)(visited)

        self._averaged, self._deterministic, self._holder = averaged, deterministic, holder
        self._coefficients = jax.jit(coefficients_of(averaged))
        self._coefficients_mean = jax.jit(coefficients_of(deterministic))
        self._monte_carlo = jax.jit(monte_carlo)
        self._diagnostics = jax.jit(diagnostics)
        self._s_mc = jnp.asarray(np.resize(self.s0, (cfg.mc_paths, env.domain.dim)), jnp.float32)
        self._smooth_at_s0 = _monomials(self.s0 / self._smooth.scale, self._smooth.exponents)
        self._trainer = trainer

    def __call__(self, trainer, state, chunk: int) -> dict[str, np.ndarray]:
        out: dict[str, list[float]] = {}
        for k in range(trainer.config.num_seeds):
            for name, value in self.evaluate(trainer, _seed(state.params, k), _seed(state.normalizer, k)).items():
                out.setdefault(name, []).append(value)
        self.evaluations += 1
        return {k: np.asarray(v) for k, v in out.items()}

    def evaluate(self, trainer, params: dict, normalizer) -> dict[str, float]:
        """Every recorded quantity (module doc) of one seed's policy."""
        if self._trainer is not trainer:
            self._build(trainer, params, normalizer)
        env, cfg = self.env, self.config
        t0 = time.perf_counter()
        solution = solve_fem(_PolicyProblem(self._averaged, self._holder, self._coefficients, params, normalizer), self.cells)
        j_mean = float(np.mean(solve_fem(_PolicyProblem(self._deterministic, self._holder, self._coefficients_mean, params,
                                                        normalizer), self.cells)(self.s0)))
        t1 = time.perf_counter()
        v_nodes = solution(self.nodes)
        coef = np.linalg.lstsq(self._features, v_nodes, rcond=None)[0]
        g, y, v0, visited = self._monte_carlo(params, normalizer, jnp.asarray(coef, jnp.float32),
                                              jax.random.PRNGKey(cfg.seed), self._s_mc)
        v0_all = float(np.mean(self._smooth_at_s0 @ coef))
        chain = _chain_summary(g, y, v0, v0_all)
        visited = np.asarray(visited, np.float64).reshape(-1, env.domain.dim)
        stride = max(1, math.ceil(visited.shape[0] / cfg.onpolicy_points))
        visited = np.clip(visited[::stride], env.domain.lower, env.domain.upper)
        t2 = time.perf_counter()

        shape = tuple(len(a) for a in self.axes)
        g_nodes = nodal_gradient(v_nodes.reshape(shape), self.axes)
        v_visited = solution(visited)
        g_visited = np.stack([RegularGridInterpolator(self.axes, g_nodes[:, i].reshape(shape))(visited)
                              for i in range(env.domain.dim)], axis=-1)
        (c_nodes, cg_nodes), (c_visited, cg_visited), mean_u, a_star = (
            jax.tree.map(lambda x: np.asarray(x, np.float64), out) for out in self._diagnostics(
                params, normalizer, jnp.asarray(self.nodes[self.inner], jnp.float32),
                jnp.asarray(visited, jnp.float32)))
        row: dict[str, float] = {}
        for where, (v, g, cv, cg) in {"grid": (v_nodes[self.inner], g_nodes[self.inner], c_nodes, cg_nodes),
                                      "onpolicy": (v_visited, g_visited, c_visited, cg_visited)}.items():
            for metric, e in value_errors(cv, v, value_grad=cg, exact_grad=g).items():
                row[f"critic_{metric}_{where}"] = e
        j = float(np.mean(solution(self.s0)))
        ref = self.reference
        row.update(J=j, J_star=ref.J_star, J_ratio=j / ref.J_star, regret=ref.regret(j), J_ref=ref.J_ref,
                   J_mean=j_mean, regret_mean=ref.regret(j_mean),
                   J_env=chain["J_env"], J_env_se=chain["J_env_se"], J_plain_se=chain["J_plain_se"],
                   dt_gap=(chain["J_env"] - j) / abs(j))
        gap = math.sqrt(float(np.mean(np.sum((mean_u - a_star) ** 2, axis=1))))
        row["action_gap"] = gap
        row["action_gap_rel"] = gap / max(1e-12, math.sqrt(float(np.mean(np.sum(a_star ** 2, axis=1)))))
        row["policy_std"] = float(np.mean(np.exp(np.asarray(params["actor"]["params"]["log_std"]))))
        t3 = time.perf_counter()
        self.seconds["fem"] += t1 - t0
        self.seconds["monte_carlo"] += t2 - t1
        self.seconds["other"] += t3 - t2
        return row


EXACT_COLUMNS = tuple(f"critic_{m}_{w}" for w in ("grid", "onpolicy") for m in ("relative", "centred", "h1")) + (
    "J", "J_star", "J_ratio", "regret", "J_ref", "J_mean", "regret_mean", "J_env", "J_env_se", "J_plain_se", "dt_gap", "action_gap",
    "action_gap_rel", "policy_std")
"""The per-seed quantities :meth:`ExactEvaluation.evaluate` records (module doc)."""


class PeriodicEvaluation:
    """The ``on_chunk`` hook of ``hjbtk train --env sde:P``: :class:`ExactEvaluation` after every
    ``every``-th chunk and the last (NaN columns in between), a progress line per evaluation, and
    ``exact.json`` in ``out_dir`` (the reference and every evaluated chunk's per-seed values),
    rewritten after each evaluation.

    Args:
      env_name: the run's ``sde:`` env.
      every: K ≥ 1, chunks between two evaluations.
      out_dir: the run's folder.
      progress: print the line on stderr.
      evaluation: the :class:`EvaluationConfig`.
    """

    def __init__(self, env_name: str, every: int, out_dir: str | Path, progress: bool = True,
                 evaluation: EvaluationConfig = EvaluationConfig()):
        if isinstance(every, bool) or int(every) != every or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every!r}")
        self.exact = ExactEvaluation(env_name, evaluation)
        self.every, self.out, self.progress = int(every), Path(out_dir), progress
        path = self.out / "exact.json"
        self.chunks: list[dict] = read_json(path)["chunks"] if path.exists() else []

    def __call__(self, trainer, state, chunk: int) -> dict[str, np.ndarray]:
        seeds = trainer.config.num_seeds
        if chunk % self.every and chunk != trainer.config.num_chunks:
            return {name: np.full(seeds, np.nan) for name in EXACT_COLUMNS}
        out = self.exact(trainer, state, chunk)
        self.chunks = [c for c in self.chunks if c["chunk"] < chunk]
        self.chunks.append({"chunk": chunk, "x": chunk * trainer.config.steps_per_chunk,
                            **{k: v.tolist() for k, v in out.items()}})
        ref = self.exact.reference
        write_json(self.out / "exact.json", {
            "env": self.exact.env.name, "J_star": ref.J_star, "J_ref": ref.J_ref, "baseline": BASELINE,
            "reference": ref.method, "J_lqr": ref.J_lqr, "lqr_interior_gap": ref.lqr_interior_gap,
            "every_chunks": self.every, "evaluation": dataclasses.asdict(self.exact.config),
            "seconds": dict(self.exact.seconds), "chunks": self.chunks})
        if self.progress:
            m = {k: float(np.nanmean(v)) for k, v in out.items()}
            print(f"[{self.exact.env.name}] exact @ chunk {chunk}: J/J* {m['J_ratio']:.4f}  regret {m['regret']:.4f}"
                  f"  critic rel {m['critic_relative_onpolicy']:.3f} centred {m['critic_centred_onpolicy']:.3f}"
                  f" H1 {m['critic_h1_onpolicy']:.3f}  action gap {m['action_gap']:.3f}", file=sys.stderr, flush=True)
        return out


# ----------------------------------------------------------------------------- one run

def run_config(task: dict):
    """The `rl.ppo.PPOConfig` of a run task: the sde preset, the study's seeds/steps/K, overrides."""
    return from_preset("paper", env=task["env"], critic=task["critic"], num_seeds=task["seeds"],
                       total_timesteps=task["timesteps"], updates_per_chunk=task["eval_every"],
                       **dict(task["overrides"]))


def run_one(task: dict) -> dict:
    """Train one run (its seeds vmapped) with the exact evaluation after every chunk, or run the
    learner (critic in :data:`LEARNERS`); a module-level function for Ray. Resumes from a
    checkpoint in ``task["dir"]``; writes ``run.json`` last, which marks the run finished."""
    if task["critic"] in LEARNERS:
        return run_learner(task)
    d = Path(task["dir"])
    cfg = run_config(task)
    evaluation = EvaluationConfig(**task["evaluation"])
    hook = ExactEvaluation(task["env"], evaluation)
    resume = train_loop.has_checkpoint(d)
    t0 = time.perf_counter()
    result = train_loop.run_training(cfg, d, resume=resume, progress=task.get("progress", True), on_chunk=hook)
    record = read_json(d / "train.json")
    curves = read_curves(d)
    x = curves["x"]
    last = x >= x[-1] - FINAL_FRACTION * (x[-1] - x[0])
    final = {name: np.nanmean(values[:, last], axis=1).tolist() for name, values in curves.items() if name != "x"}
    hook_s = float(record.get("on_chunk_seconds", float("nan")))
    run_s = float(record.get("run_seconds", float("nan")))
    summary = {"run": dataclasses.asdict(Run(task["problem"], task["critic"], task["env"])), "seeds": task["seeds"],
               "timesteps": task["timesteps"], "final": final, "reference": hook.reference.method,
               "J_star": hook.reference.J_star, "train_seconds": run_s, "evaluation_seconds": hook_s,
               "evaluation_overhead": hook_s / run_s if run_s > 0 else float("nan"),
               "evaluation_parts_seconds": dict(hook.seconds), "compile_seconds": result.compile_seconds,
               "wall_seconds": time.perf_counter() - t0, "resumed": resume, "diverged": result.diverged}
    std = float(np.mean(final["policy_std"]))
    summary["exploration"] = {"policy_std": std, **exploration_cost(hook.env, hook.reference, std, hook.cells, hook.s0)}
    write_json(d / "run.json", summary)
    return summary


def run_learner(task: dict) -> dict:
    """A learner of :data:`LEARNERS` (the model-based one, or Optimal-PhiBE) on one env, ``seeds`` seeds:
    ``learned.csv`` (a row per seed and budget) and ``run.json`` (final = the largest budget's values per seed)."""
    if task["critic"] == OPTIMAL_PHIBE:
        from studies.control import phibe_learner as control_learned
    else:
        from studies.control import learned as control_learned  # fits through hjb_toolkit.identify

    d = Path(task["dir"])
    d.mkdir(parents=True, exist_ok=True)
    evaluation = EvaluationConfig(**task["evaluation"])
    learner = LearnerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in task["learner"].items()})
    behaviour, reward = LEARNER_VARIANTS.get(task["critic"], ("pd", "phibe"))  # Optimal-PhiBE: its own data
    t0 = time.perf_counter()
    env = rl_envs.make_env(task["env"])
    ref = reference(env.problem, (evaluation.seed, evaluation.initial_states), evaluation.reference_cells)
    s0 = initial_states(env, evaluation.seed, evaluation.initial_states)
    log = print if task.get("progress", True) else None
    streams = [None] * task["seeds"]
    if behaviour == "ppo":
        ppo = dict(task, critic=learner.ppo_critic, overrides=[tuple(kv) for kv in task["overrides"]])
        data = control_learned.ppo_stream(task["env"], task["seeds"], int(max(learner.budgets)), ppo)
        streams = [dataclasses.replace(data, **{f: None if getattr(data, f) is None else getattr(data, f)[k][None]
                                                for f in ("obs", "action", "reward", "next_obs", "reflected")})
                   for k in range(task["seeds"])]
    if task["critic"] == OPTIMAL_PHIBE:
        rows = [row for k in range(task["seeds"]) for row in control_learned.learning_curve(
            task["env"], ref, s0, evaluation.reference_cells, learner, k, progress=log)]
    else:
        rows = [row for k in range(task["seeds"]) for row in control_learned.learning_curve(
            task["env"], ref, s0, evaluation.reference_cells, learner, k, progress=log, behaviour=behaviour,
            reward=reward, stream=streams[k], name=task["critic"])]
    write_csv(d / "learned.csv", rows)
    top = max(r["budget"] for r in rows)
    final = {c: [r[c] for r in rows if r["budget"] == top] for c in ("J", "J_ratio", "regret")}
    summary = {"run": dataclasses.asdict(Run(task["problem"], task["critic"], task["env"])), "seeds": task["seeds"],
               "final": final, "reference": ref.method, "J_star": ref.J_star, "J_ref": ref.J_ref,
               "behaviour": behaviour, "reward": reward, "wall_seconds": time.perf_counter() - t0}
    write_json(d / "run.json", summary)
    return summary


def read_learned(d: Path) -> dict[str, np.ndarray]:
    """{"x": (B,), column: (seeds, B)} of a learner run's ``learned.csv`` (x: env steps of data)."""
    return rungrid.read_long_curves(Path(d) / "learned.csv", ("J", "J_ratio", "regret"))


def read_curves(d: Path) -> dict[str, np.ndarray]:
    """{"x": (P,), column: (seeds, P)} of every column of a run's ``returns_seed<k>.csv``."""
    return rungrid.read_seed_curves(d)


def run_curves(out: Path, run: Run) -> dict[str, np.ndarray]:
    """The per-seed curves of one run of the grid (PPO's or the learner's)."""
    d = rungrid.run_dir(out, run)
    return read_learned(d) if run.critic in LEARNERS else read_curves(d)


# ----------------------------------------------------------------------------- the grid

def _task(config: ControlConfig, run: Run, d: Path, verbose: bool) -> dict:
    return {**dataclasses.asdict(run), "dir": str(d), **config.shared(),
            "overrides": [tuple(kv) for kv in config.overrides], "progress": verbose}


def _report(summary: dict) -> str:
    overhead = summary.get("evaluation_overhead")
    extra = f", evaluation overhead {100 * overhead:.0f} %" if overhead is not None else ""
    return f"J/J* {format_ratio(summary['final']['J_ratio'])}, regret {format_log(summary['final']['regret'])}{extra}"


def grid(config: ControlConfig) -> rungrid.Grid:
    """The study's run grid (`studies.runtime.rungrid`)."""
    detail = f"{config.seeds} seeds × {config.timesteps} steps, exact evaluation every {config.eval_every} updates"
    return rungrid.Grid(study=STUDY, settings=config.to_dict(), runs=config.runs(),
                        task=lambda run, d, verbose: _task(config, run, d, verbose), worker=run_one,
                        detail=detail, report=_report, names=True, preflight=lambda run: check_memory(config, run))


def check_memory(config: ControlConfig, run: Run) -> None:
    """Refuse (`studies.runtime.resources.ResourceError`, naming --seeds) a PPO run whose seeds would not fit in
    memory, before the grid writes or starts anything (the learner's fits are small)."""
    if run.critic not in LEARNERS:
        cfg = run_config(_task(config, run, Path("."), False))
        resources.check_ppo(cfg, envs_flag=False, what=run.key)


def run(config: ControlConfig, out: str | Path, *, progress: Progress | bool | None = None, executor=None,
        render: Render | None = None) -> StudyResult:
    """Run (or resume) the grid into ``out`` (``executor``: a `studies.runtime.executor.Executor`, e.g.
    ``make_executor("ray", address=...)``; None: local) and write its tables; ``render(tables, out, config)`` (the
    study's `studies.control.render.render`, passed in by `studies.control.run`: compute never imports
    render) draws the figures and summary.md. None: tables only."""
    g = grid(config)

    def finish(out: Path, done: dict) -> StudyResult:
        tables = make_tables(config, out, g.runs, done)
        for name, rows in tables.items():
            write_csv(out / f"{name}.csv", rows)
        figures = render(tables, out, config) if render is not None else []
        return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                           summary=out / "summary.md" if render is not None else None)

    return rungrid.run_grid(g, out, finish, progress=progress, executor=executor)


# ----------------------------------------------------------------------------- tables (from the run folders)


def reference_rows(config: ControlConfig, runs: list[Run], done: dict) -> list[dict]:
    """``references.csv``: per problem J*, J_ref and (LQ problems) the whole-space LQR cross-check."""
    ev, rows = config.evaluation, []
    for problem in config.problems:
        first = next(q for q in runs if q.problem == problem)
        ref = reference(problem, (ev.seed, ev.initial_states), ev.reference_cells)
        rows.append({"problem": problem, "J_star": ref.J_star, "J_ref": ref.J_ref, "baseline": BASELINE,
                     "J_lqr": ref.J_lqr, "lqr_interior_gap": ref.lqr_interior_gap,
                     "method": done[first.key].get("reference", ref.method)})
    return rows


def make_tables(config: ControlConfig, out: Path, runs: list[Run], done: dict) -> dict[str, list[dict]]:
    """The study's tables from its finished run folders (each written as ``<name>.csv``)."""
    tables: dict[str, list[dict]] = {"curves": [], "final": [], "steps_to_threshold": [], "run_info": []}
    for r in runs:
        curves = run_curves(out, r)
        tables["curves"] += curve_rows(r, curves)
        tables["final"] += final_rows(r, done[r.key])
        tables["steps_to_threshold"] += threshold_rows(r, curves, config.threshold)
        tables["run_info"].append(info_row(r, done[r.key]))
    tables["references"] = reference_rows(config, runs, done)
    return tables


__all__ = ["BASELINE", "ControlConfig", "DEFAULT_CRITICS", "EXACT_COLUMNS", "EvaluationConfig", "ExactEvaluation",
           "PeriodicEvaluation", "Reference", "Run", "SmoothValue", "actor_policy", "chain_value",
           "exploration_cost", "grid", "headline", "initial_states", "log_interval", "make_tables",
           "median_interval", "policy_J", "read_curves", "read_learned", "reference", "run", "run_config",
           "run_learner", "run_one", "steps_text", "steps_to_threshold"]
