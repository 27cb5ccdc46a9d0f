"""The control study's settings (docs/DESIGN.md §5): the grid (`ControlConfig`), the exact evaluation
(`EvaluationConfig`), the model-based learner (`LearnerConfig`) and the names the tables use."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from rl import losses as rl_losses
from rl import sde_env
from studies.runtime.contract import check_names

LEARNER = "model-based"
"""The learner's name in the study's tables and figures: PD-plus-noise behaviour data, exact reward."""

LEARNER_VARIANTS = {
    LEARNER: ("pd", "exact"),
    "model-based-ppo-data": ("ppo", "exact"),
    "model-based-fitted-reward": ("pd", "fitted"),
}
"""The model-based learners, name → (behaviour, reward): the data from the registry's hand-tuned PD
controller plus noise or PPO's own first N env steps (`studies.control.learned.ppo_stream`), the
reward rate given exactly or fitted from the data (`studies.control.learned.fit_reward`)."""

OPTIMAL_PHIBE = "optimal-phibe"
"""Optimal-PhiBE's name in the tables (`studies.control.phibe_learner`): model-free policy iteration
from the same budgets of env steps as the model-based learner."""

LEARNERS = tuple(LEARNER_VARIANTS) + (OPTIMAL_PHIBE,)
"""The learners fitted from budgets of env steps (not PPO runs): rows of ``learned.csv``."""


@dataclass(frozen=True)
class LearnerConfig:
    """The model-based learner.

    Fields:
      budgets: N, environment steps of data per fit, nested: one stream per seed, budget N its first
        N steps.
      behaviour_std: exploration noise of the behaviour policy, agent units (|a| ≤ 1 after clip).
      degree: total degree of the polynomial class (non-LQ problems).
      cells: FEM cells per axis of the policy iteration on the fitted model.
      tol: policy iteration's stopping tolerance (relative value change).
      max_iterations: policy iteration's most evaluations.
      reward_degree: total degree in (s, u) of the fitted reward rate (model-based-fitted-reward).
      variants: the learners run (names of :data:`LEARNER_VARIANTS`).
      ppo_critic: the PPO run whose first N env steps feed model-based-ppo-data (same env, seed,
        preset and overrides as the study's PPO runs; its first steps depend on the critic only
        after PPO's first update).
    """

    budgets: tuple[int, ...] = (1_000, 4_000, 16_000)
    behaviour_std: float = 0.5
    degree: int = 3
    cells: int = 24
    tol: float = 1e-4
    max_iterations: int = 10
    reward_degree: int = 4
    variants: tuple[str, ...] = LEARNERS
    ppo_critic: str = "td"

    def __post_init__(self):
        if not self.budgets:
            raise ValueError("budgets must name at least one number of env steps")
        for n in self.budgets:
            if isinstance(n, bool) or int(n) != n or n < 2:
                raise ValueError(f"budgets must be integers >= 2 (env steps), got {n!r}")
        if not (math.isfinite(self.behaviour_std) and self.behaviour_std > 0):
            raise ValueError(f"behaviour_std must be finite and > 0, got {self.behaviour_std!r}")
        check_names("variants", tuple(self.variants), LEARNERS)
        check_names("ppo_critic", (self.ppo_critic,), rl_losses.critic_names())
        for name, low in (("degree", 1), ("cells", 2), ("max_iterations", 1), ("reward_degree", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if not (math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"tol must be finite and > 0, got {self.tol!r}")


STUDY = "control"


DEFAULT_CRITICS = tuple(c for c in ("td", "beta-dtd", "beta-iv-dtd", "beta-naive-dtd") if c in rl_losses.critic_names())
"""The critics of the study: td, beta-dtd, beta-iv-dtd (where registered), beta-naive-dtd. Final values
are means over the last ``FINAL_FRACTION`` of a run's steps (`studies.locomotion`)."""


@dataclass(frozen=True)
class EvaluationConfig:
    """How the current policy is evaluated between chunks.

    Fields:
      cells: FEM cells per axis (P1) for V^{π_k}; 3-D problems use ``cells_3d``.
      cells_3d: cells per axis in 3-D.
      initial_states: fixed draws of the initial-state distribution for J.
      mc_paths: Monte-Carlo episodes for J_mc and the on-policy states (one per initial state
        draw, cycled).
      onpolicy_points: the on-policy states the errors and the action gap are weighted by: the
        Monte-Carlo episodes' states, thinned evenly to at most this many.
      reference_cells: cells per axis of the policy iteration for J* on non-LQ problems.
      seed: seed of the initial-state draws and the Monte-Carlo noise.
    """

    cells: int = 32
    cells_3d: int = 12
    initial_states: int = 256
    mc_paths: int = 256
    onpolicy_points: int = 2048
    reference_cells: int = 48
    seed: int = 0

    def __post_init__(self):
        for name in ("cells", "cells_3d", "initial_states", "mc_paths", "onpolicy_points", "reference_cells"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 2:
                raise ValueError(f"{name} must be an integer >= 2, got {value!r}")

    def cells_for(self, dim: int) -> int:
        return self.cells_3d if dim >= 3 else self.cells


@dataclass(frozen=True)
class ControlConfig:
    """``hjbtk study control``: problems × critics × Δt, ``seeds`` seeds each (vmapped); every field
    but ``evaluation``, ``overrides`` and ``learner`` is a flag (`studies.cli.commands.study_control`)."""

    problems: tuple[str, ...] = ("lq2d", "pendulum", "doublewell1d")
    """problems with an sde env (rl.sde_env.problem_names())"""
    critics: tuple[str, ...] = DEFAULT_CRITICS
    """PPO critics (rl.losses.critic_names())"""
    dts: tuple[float | None, ...] = (0.01, 0.05, 0.1)
    """Δt values; None entries are the problem's default"""
    seeds: int = 5
    """seeds per run (≥ 2 for intervals)"""
    timesteps: int = 200_000
    """environment steps per seed of every run"""
    eval_every: int = 20
    """K: PPO updates between two exact evaluations (the chunk length)"""
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    """the EvaluationConfig of the exact evaluation"""
    overrides: tuple[tuple[str, object], ...] = field(default_factory=tuple)
    """extra PPOConfig fields for every run, (name, value) pairs (hashable)"""
    learner: LearnerConfig | None = field(default_factory=LearnerConfig)
    """the model-based learner (studies.control.learned.LearnerConfig) and Optimal-PhiBE (its budgets)
    run beside PPO on every problem and Δt, ``seeds`` seeds; None: PPO only"""
    threshold: float = 0.05
    """the regret the summary reports env steps to: the first evaluation after which the regret stays at or
    below it to the end of the run (and, beside it, the first touch)"""

    @classmethod
    def quick(cls, **overrides) -> "ControlConfig":
        """One problem (lq2d at its default Δt), td and beta-dtd, three seeds, 81 920 steps, no
        model-based learner: the demo's share."""
        kw = dict(problems=("lq2d",), critics=("td", "beta-dtd"), dts=(None,), seeds=3, timesteps=81_920,
                  eval_every=20, evaluation=EvaluationConfig(cells=24, initial_states=128, mc_paths=128,
                                                             reference_cells=32), learner=None)
        kw.update(overrides)
        return cls(**kw)

    def __post_init__(self):
        refs = [name for name in self.problems if isinstance(name, str) and ":" in name]
        if refs:  # a user factory is policy-averaged: it has no controlled SDE for PPO to act on
            raise ValueError(f"problems: control trains PPO on a controlled SDE (rl.sde_env) and {refs[0]!r} is a "
                             f"factory of a policy-averaged problem; valid: {', '.join(sde_env.problem_names())} "
                             f"(the other studies take file.py:function references)")
        check_names("problems", self.problems, sde_env.problem_names())
        check_names("critics", self.critics, rl_losses.critic_names())
        if not self.dts:
            raise ValueError("dts must name at least one Δt (None: the problem's default)")
        for dt in self.dts:
            if dt is not None and not (np.isfinite(dt) and dt > 0):
                raise ValueError(f"dts must be finite and > 0 (or None), got {dt!r}")
        for name in ("seeds", "timesteps", "eval_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if isinstance(self.evaluation, dict):
            object.__setattr__(self, "evaluation", EvaluationConfig(**self.evaluation))
        if isinstance(self.learner, dict):
            object.__setattr__(self, "learner", LearnerConfig(**{k: tuple(v) if isinstance(v, list) else v
                                                                 for k, v in self.learner.items()}))
        if not (math.isfinite(self.threshold) and 0 < self.threshold < 1):
            raise ValueError(f"threshold must be a regret in (0, 1), got {self.threshold!r}")

    def runs(self) -> list["Run"]:
        learners = tuple(self.learner.variants) if self.learner is not None else ()
        return [Run(p, c, sde_env.env_name(p, dt)) for p in self.problems for dt in self.dts
                for c in self.critics + learners]

    def shared(self) -> dict:
        """Settings every run depends on: a rerun into the same folder must keep them."""
        return {"seeds": int(self.seeds), "timesteps": int(self.timesteps), "eval_every": int(self.eval_every),
                "evaluation": dataclasses.asdict(self.evaluation), "overrides": [list(kv) for kv in self.overrides],
                "learner": None if self.learner is None else dataclasses.asdict(self.learner)}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Run:
    problem: str
    critic: str
    env: str

    @property
    def key(self) -> str:
        return f"{self.env.removeprefix(sde_env.PREFIX).replace('@dt=', '-dt')}-{self.critic}"


BASELINE = "zero action"
"""J_ref of the normalised regret: the policy a ≡ 0 (no control), evaluated on the same box."""


__all__ = ["BASELINE", "ControlConfig", "DEFAULT_CRITICS", "EvaluationConfig", "LEARNER", "LEARNERS", "LEARNER_VARIANTS",
           "LearnerConfig", "OPTIMAL_PHIBE", "Run",
           "STUDY"]
