"""The tune study's settings (docs/DESIGN.md §5): the search space of the paper's Table 2 (`TABLE2`),
the tuning run (`TuneConfig`) and the ``--set`` overrides."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from rl import losses as rl_losses
from rl import presets
from rl.ppo import PPOConfig


STUDY = "tune"


OBJECTIVES = ("final", "auc")


FAILED_FITNESS = 1e9
"""Fitness of a trial that diverged or finished no episode (finite: DEHB mishandles inf)."""


# Table 2, in PPOConfig field names: (kind, values or (low, high), log scale).
TABLE2: dict[str, tuple] = {
    "num_steps": ("ordinal", (8, 16, 32), False),
    "num_epochs": ("int", (5, 19), False),  # range(5, 20)
    "minibatch_size": ("ordinal", (256, 512), False),
    "learning_rate": ("float", (1e-6, 5e-3), True),
    "normalize_advantage": ("categorical", (True, False), False),
    "gae_lambda": ("float", (0.8, 0.9999), False),
    "clip_range": ("float", (0.0, 0.9), False),
    "ent_coef": ("float", (0.0, 0.3), False),
    "vf_coef": ("float", (0.0, 1.0), False),
    "beta": ("float", (0.0, 1.0), False),
}


TUNABLE = tuple(TABLE2)


TABLE2_NUM_ENVS = 64


PAPER_BUDGET = presets.COMMON["total_timesteps"]
"""The paper's environment steps per run (2.5M): the default largest fidelity."""


DEFAULT_FEVALS = 30
"""Trials when neither fevals nor brackets is given."""


# Run controls, not hyperparameters: left out of the incumbent preset.
NOT_IN_PRESET = ("seed", "num_seeds", "updates_per_chunk")


def searched(critic: str, overrides: dict | None = None) -> tuple[str, ...]:
    """The Table-2 hyperparameters searched for ``critic``: β only for β-critics, minus overrides."""
    overrides = overrides or {}
    return tuple(n for n in TUNABLE
                 if n not in overrides and (n != "beta" or critic in rl_losses.beta_names()))


@dataclass(frozen=True)
class TuneConfig:
    """Settings of one DEHB tuning run (`hjbtk tune`)."""

    env: str
    """Environment with a paper preset (rl.envs registry, rl.presets Table 3)."""
    critic: str
    """Critic loss: a PPO critic of the rl.losses registry (rl.losses.critic_names())."""
    budget_min: int | None = None
    """Smallest fidelity: environment steps per seed of the cheapest trials (> 0; None: budget_max // 27)."""
    budget_max: int = PAPER_BUDGET
    """Largest fidelity: environment steps per seed of a full trial (> budget_min; the paper: 2.5M)."""
    fevals: int | None = None
    """Stop after this many trials (exclusive with brackets; neither: DEFAULT_FEVALS trials)."""
    brackets: int | None = None
    """Stop after this many Hyperband brackets ("iterations" in DEHB's terms)."""
    eta: int = 3
    """Hyperband's promotion factor (>= 2): fidelities budget_max·eta^-k."""
    seed: int = 0
    """Seed of DEHB and base seed of every trial's training."""
    num_seeds: int = 1
    """Seeds per trial (vmapped in one training run); the fitness averages over them."""
    objective: str = "final"
    """final (− final return) or auc (− mean return over training)."""
    overrides: dict = field(default_factory=dict)
    """PPOConfig fields set for every trial; a Table-2 name here is fixed (not searched)."""

    @classmethod
    def quick(cls, **overrides) -> "TuneConfig":
        """The demo/CI preset (about a minute on 2 cores, one compile): β-dTD on hopper, 3 trials at
        fidelities 128 and 384 steps of a tiny trainer (8 envs × 8 steps, 1 epoch, 16-16 networks,
        10-step episodes, positional backend)."""
        kw = dict(env="hopper", critic="beta-dtd", budget_min=128, budget_max=384, fevals=3,
                  overrides={"num_envs": 8, "num_steps": 8, "minibatch_size": 64, "num_epochs": 1,
                             "hidden_sizes": [16, 16], "episode_length": 10, "backend": "positional"})
        kw.update(overrides)
        return cls(**kw)

    def __post_init__(self):
        presets.paper_preset(self.env, self.critic)  # ValueError naming the valid envs / critics
        if self.budget_min is None and isinstance(self.budget_max, int) and not isinstance(self.budget_max, bool):
            # Hyperband's three promotions at eta = 3: budget_max / 3³.
            object.__setattr__(self, "budget_min", max(1, self.budget_max // 27))
        for name in ("budget_max", "budget_min"):
            value = getattr(self, name)
            if value is None or isinstance(value, bool) or int(value) != value or value <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be a positive integer (environment steps), "
                                 f"got {value!r}")
        if self.budget_min >= self.budget_max:
            raise ValueError(f"--budget-min ({self.budget_min}) must be < --budget-max ({self.budget_max}): "
                             f"DEHB needs at least two fidelities")
        if self.fevals is not None and self.brackets is not None:
            raise ValueError("give --fevals or --brackets, not both")
        for name in ("fevals", "brackets", "num_seeds"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        if isinstance(self.eta, bool) or int(self.eta) != self.eta or self.eta < 2:
            raise ValueError(f"--eta must be an integer >= 2, got {self.eta!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {self.objective!r}; valid: {', '.join(OBJECTIVES)}")
        known = {f.name for f in dataclasses.fields(PPOConfig)}
        owned = {"env", "critic", "total_timesteps", "seed", "num_seeds"}
        bad = sorted(set(self.overrides) - (known - owned))
        if bad:
            raise ValueError(f"--set: {', '.join(bad)} cannot be set; settable PPOConfig fields: "
                             f"{', '.join(sorted(known - owned))}")
        if "beta" in self.overrides and self.critic not in rl_losses.beta_names():
            raise ValueError(f"--set beta applies only to the critics {', '.join(rl_losses.beta_names())}")
        self._check_every_shape()

    def _check_every_shape(self) -> None:
        """Build a PPOConfig for every (steps/update, minibatch) choice, so that a bad override
        (e.g. a num_envs for which minibatches do not divide the batch) fails now, not in trial 7."""
        shape_values = {n: (self.overrides[n],) if n in self.overrides else TABLE2[n][1]
                        for n in ("num_steps", "minibatch_size")}
        for steps in shape_values["num_steps"]:
            for mb in shape_values["minibatch_size"]:
                beta = {"beta": 0.5} if self.critic in rl_losses.beta_names() and "beta" not in self.overrides else {}
                try:
                    self.base_config(num_steps=steps, minibatch_size=mb, total_timesteps=self.budget_min, **beta)
                except ValueError as e:
                    raise ValueError(f"the search space does not fit the fixed settings at num_steps={steps}, "
                                     f"minibatch_size={mb}: {e}") from None

    def base_config(self, **hyper):
        """The PPOConfig of one trial: paper preset ← overrides ← ``hyper`` (sampled values)."""
        fields = {"num_envs": TABLE2_NUM_ENVS, **self.overrides, "seed": self.seed, "num_seeds": self.num_seeds,
                  **hyper}
        return presets.from_preset("paper", env=self.env, critic=self.critic, **fields)

    @property
    def budget_kind(self) -> tuple[str, int]:
        if self.brackets is not None:
            return "brackets", self.brackets
        return "fevals", DEFAULT_FEVALS if self.fevals is None else self.fevals

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def parse_overrides(pairs: list[str] | None) -> dict:
    """``["FIELD=VALUE", ...]`` (the ``--set`` flags) → dict; VALUE is JSON if it parses, else a string."""
    out: dict = {}
    for pair in pairs or []:
        name, sep, text = pair.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--set expects FIELD=VALUE, got {pair!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        if name in TABLE2 and TABLE2[name][0] != "categorical" and isinstance(value, str):
            raise ValueError(f"--set {name}: expected a number, got {text!r}")
        if isinstance(value, list):
            value = tuple(value)
        out[name] = value
    return out


__all__ = ["DEFAULT_FEVALS", "FAILED_FITNESS", "NOT_IN_PRESET", "OBJECTIVES", "PAPER_BUDGET", "parse_overrides",
           "searched", "STUDY", "TABLE2", "TABLE2_NUM_ENVS", "TUNABLE", "TuneConfig"]
