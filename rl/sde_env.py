"""The registry's controlled SDEs as RL environments: ``sde:<problem>`` (``sde:<problem>@dt=<Δt>``).

:class:`SDEEnv` has the interface of the Brax wrapper `rl.envs.NoisyEnv` (``reset(rng)``,
``step(state, action)``, ``dt``, ``observation_size``, ``action_size``; the same
``state.info`` flags), so PPO, its critics, presets, checkpoints, resume, vmapped seeds, CSVs and
plots use it unchanged. One step is the simulator's own reflected Euler–Maruyama step
(`hjb_toolkit.simulate`, the kernel's step function and `reflect`), with the SDE's own noise:

    s′ = reflect(s + μ(s, u)Δt + σ(s, u)√Δt ξ),   r = ρ(s, u)Δt,   u = action_scale · clip(a, −1, 1),

where a is the agent's action (PPO clips it to [−1, 1] already; the env clips again, so a raw
Gaussian action means the same thing here and in :func:`action_sde`). The observation is the raw
state s (float32). There is no termination: an episode is truncated after ``episode_length``
steps and the next episode starts from a fresh draw of the initial-state distribution, uniform on
the concentric box ``domain.shrink(initial_fraction)`` (default: the inner half, where the box's
Neumann values agree with the whole-space LQ closed forms, DESIGN.md §3).

:func:`action_sde` is the controlled SDE *in the agent's action coordinates*, u = scale·clip(a):
averaging it under the agent's Gaussian policy (``method="quadrature"``: clip is piecewise linear,
so the autodiff structure check would wrongly pass) gives the exact averaged dynamics that the
simulator runs, which is what `studies.control` solves by FEM.

Per-problem defaults (:data:`DEFAULTS`): Δt = 0.05 for all (γ = 1, so γ_d = e^{−0.05} ≈ 0.951 and
the discount's horizon 1/(γΔt) = 20 steps); the action scale covers the optimal control where
the policy spends its time (LQ: |K*s| ≤ 0.96 on lq2d's inner half, so scale 1 — a larger scale
makes PPO's initial unit action noise cost more than the optimum's whole value; ≤ 2.8 on lq3d's,
≤ 2 on ou1d's; the pendulum's torque 2·tanh(u/2) saturates beyond |u| ≈ 4); an episode lasts 10/γ time units (200 steps at Δt = 0.05,
e^{−10} of the discounted weight left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hjb_toolkit import ControlledSDE, problems
from hjb_toolkit.domain import Box
from hjb_toolkit.simulate import step_fn, check_dt, reflect

PREFIX = "sde:"
"""Environment names of this family start with it: ``sde:<problem>``."""


@dataclass(frozen=True)
class SDEDefaults:
    """Defaults of one problem's environment: Δt, the action scale (u = scale·a, |a| ≤ 1) and the
    half-width fraction of the box the initial states are drawn from (uniformly)."""

    dt: float
    action_scale: float
    initial_fraction: float = 0.5


#: The problems that are environments (each built from a ControlledSDE), with their defaults.
DEFAULTS: dict[str, SDEDefaults] = {
    "lq2d": SDEDefaults(dt=0.05, action_scale=1.0),
    "lq3d": SDEDefaults(dt=0.05, action_scale=3.0),
    "ou1d": SDEDefaults(dt=0.05, action_scale=3.0),
    "pendulum": SDEDefaults(dt=0.05, action_scale=4.0),
    "doublewell1d": SDEDefaults(dt=0.05, action_scale=3.0),
}

HORIZON = 10.0
"""Episode length in units of 1/γ (see `default_episode_length`)."""


def problem_names() -> tuple[str, ...]:
    """The problems with an ``sde:`` environment."""
    return tuple(DEFAULTS)


def env_name(problem: str, dt: float | None = None) -> str:
    """``sde:<problem>``, or ``sde:<problem>@dt=<Δt>`` for a Δt other than the default."""
    _check_problem(problem)
    if dt is None or float(dt) == DEFAULTS[problem].dt:
        return f"{PREFIX}{problem}"
    return f"{PREFIX}{problem}@dt={check_dt(dt):g}"


def parse_name(name: str) -> tuple[str, float]:
    """(problem, Δt) of an ``sde:`` name.

    Raises:
        ValueError: not of the form ``sde:<problem>`` or ``sde:<problem>@dt=<Δt>``, an unknown
            problem (the message lists the valid ones) or a Δt that is not a finite number > 0.
    """
    if not name.startswith(PREFIX):
        raise ValueError(f"an SDE environment name starts with {PREFIX!r}, got {name!r}")
    body = name[len(PREFIX):]
    problem, _, params = body.partition("@")
    _check_problem(problem)
    dt = DEFAULTS[problem].dt
    if params:
        key, _, value = params.partition("=")
        if key != "dt" or not value:
            raise ValueError(f"env {name!r}: the only parameter is dt (sde:{problem}@dt=0.02), got {params!r}")
        try:
            dt = float(value)
        except ValueError:
            raise ValueError(f"env {name!r}: dt must be a number > 0, got {value!r}") from None
        dt = check_dt(dt)
    return problem, dt


def _check_problem(problem: str) -> None:
    if problem not in DEFAULTS:
        raise ValueError(f"no SDE environment for problem {problem!r}; valid: {', '.join(DEFAULTS)} "
                         f"(each env is {PREFIX}<problem>)")


def controlled_sde(problem: str) -> ControlledSDE:
    """The problem's controlled SDE: ``spec.lq.controlled_sde()`` for LQ problems, else ``spec.sde``."""
    _check_problem(problem)
    ps = problems.spec(problem)
    return ps.lq.controlled_sde() if ps.lq is not None else ps.sde


def action_sde(sde: ControlledSDE, action_scale: float) -> ControlledSDE:
    """``sde`` with the agent's action a in place of u = action_scale·clip(a, −1, 1) (module doc)."""
    scale = float(action_scale)

    def u(a):
        return scale * jnp.clip(a, -1.0, 1.0)

    return ControlledSDE(drift=lambda s, a: sde.drift(s, u(a)), diffusion=lambda s, a: sde.diffusion(s, u(a)),
                         reward_rate=lambda s, a: sde.reward_rate(s, u(a)))


def default_episode_length(problem: str, dt: float) -> int:
    """HORIZON/γ time units in steps of Δt (200 at γ = 1, Δt = 0.05)."""
    _check_problem(problem)
    return max(1, int(round(HORIZON / (problems.spec(problem).discount_rate * check_dt(dt)))))


class _HeldAction:
    """The "policy" of one step: the agent's action, held over Δt (what `step_fn` samples)."""

    def __init__(self, action):
        self.action = action

    def sample(self, key, s):
        return self.action


@struct.dataclass
class SDEState:
    """One environment's state (a pytree, the fields `rl.ppo` reads from a Brax state)."""

    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict


class SDEEnv:
    """A controlled SDE of the problem registry as an environment (see the module doc).

    Args:
        problem: a name of :data:`DEFAULTS`.
        dt: Δt > 0 (default: the problem's).
        episode_length: steps per episode (truncation); ≥ 1.
        action_scale: u = action_scale·clip(a, −1, 1); > 0 (default: the problem's).
        initial_fraction: initial states uniform on ``domain.shrink(initial_fraction)``, in (0, 1].
        name: the registry name (for messages).
    """

    def __init__(self, problem: str, dt: float | None = None, episode_length: int | None = None,
                 action_scale: float | None = None, initial_fraction: float | None = None, name: str | None = None):
        _check_problem(problem)
        d = DEFAULTS[problem]
        self.problem = problem
        self.spec = problems.spec(problem)
        self._dt = check_dt(d.dt if dt is None else dt)
        self.episode_length = default_episode_length(problem, self._dt) if episode_length is None else episode_length
        if isinstance(self.episode_length, bool) or int(self.episode_length) != self.episode_length \
                or self.episode_length < 1:
            raise ValueError(f"episode_length must be an integer >= 1, got {episode_length!r}")
        self.action_scale = float(d.action_scale if action_scale is None else action_scale)
        if not (math.isfinite(self.action_scale) and self.action_scale > 0):
            raise ValueError(f"action_scale must be finite and > 0, got {action_scale!r}")
        self.initial_fraction = float(d.initial_fraction if initial_fraction is None else initial_fraction)
        if not (0.0 < self.initial_fraction <= 1.0):
            raise ValueError(f"initial_fraction must be in (0, 1], got {initial_fraction!r}")
        self.name = name or f"{PREFIX}{problem}"
        self.domain: Box = self.spec.domain
        self.initial_box: Box = self.domain.shrink(self.initial_fraction)
        self.discount_rate = float(self.spec.discount_rate)
        self.sde = controlled_sde(problem)
        self.agent_sde = action_sde(self.sde, self.action_scale)
        probe = jax.eval_shape(self.sde.drift, jax.ShapeDtypeStruct((self.domain.dim,), jnp.float32),
                               jax.ShapeDtypeStruct((self._action_dim(),), jnp.float32))
        if probe.shape != (self.domain.dim,):
            raise ValueError(f"problem {problem!r}: drift has shape {probe.shape}, expected ({self.domain.dim},)")

    def _action_dim(self) -> int:
        if self.spec.lq is not None:
            return int(self.spec.lq.action_dim)
        return int(np.shape(jax.eval_shape(self.spec.policy.mean, jax.ShapeDtypeStruct((self.domain.dim,),
                                                                                         jnp.float32)))[0])

    @property
    def dt(self) -> float:
        """Seconds of simulated time per environment step (Δt; γ_d = e^{−γΔt})."""
        return self._dt

    @property
    def observation_size(self) -> int:
        return int(self.domain.dim)

    @property
    def action_size(self) -> int:
        return self._action_dim()

    def discount(self) -> float:
        """γ_d = e^{−γΔt}, the per-step discount matching the problem's discount rate."""
        return math.exp(-self.discount_rate * self._dt)

    def initial_states(self, key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
        """Draws of the initial-state distribution, shape ``shape + (n,)`` (float32)."""
        lo = jnp.asarray(self.initial_box.lower, jnp.float32)
        hi = jnp.asarray(self.initial_box.upper, jnp.float32)
        return lo + (hi - lo) * jax.random.uniform(key, shape + (self.domain.dim,), jnp.float32)

    # -- the Brax API ------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> SDEState:
        rng, key = jax.random.split(rng)
        s0 = self.initial_states(key)
        zero = jnp.zeros((), jnp.float32)
        info = dict(rng=rng, steps=zero, episode_return=zero, terminated=zero, truncated=zero, autoreset=zero,
                    final_obs=s0)
        return SDEState(obs=s0, reward=zero, done=zero, info=info)

    def step(self, state: SDEState, action: jax.Array) -> SDEState:
        info = dict(state.info)
        rng, key_step, key_reset = jax.random.split(info["rng"], 3)
        s = state.obs
        a = jnp.asarray(action, s.dtype)
        _, r, s_next = step_fn(self.agent_sde, _HeldAction(a))(key_step, s, self._dt, 1.0)
        s_next = reflect(s_next, jnp.asarray(self.domain.lower, s.dtype), jnp.asarray(self.domain.upper, s.dtype))
        reward = jnp.asarray(r, jnp.float32)
        steps = info["steps"] + 1.0
        zero = jnp.zeros((), jnp.float32)
        truncated = jnp.where(steps >= self.episode_length, 1.0, 0.0).astype(jnp.float32)
        done = truncated
        episode_return = info["episode_return"] * (1.0 - state.done) + reward
        info.update(rng=rng, steps=jnp.where(done > 0, 0.0, steps).astype(jnp.float32),
                    episode_return=episode_return, terminated=zero, truncated=truncated, autoreset=done,
                    final_obs=s_next)
        obs = jnp.where(done > 0, self.initial_states(key_reset), s_next)
        return SDEState(obs=obs, reward=reward, done=done, info=info)


__all__ = ["DEFAULTS", "HORIZON", "PREFIX", "SDEDefaults", "SDEEnv", "SDEState", "action_sde", "controlled_sde",
           "default_episode_length", "env_name", "parse_name", "problem_names"]
