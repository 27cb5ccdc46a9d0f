"""The locomotion study's settings (docs/DESIGN.md §5): the grid (`LocomotionConfig`), one run (`Run`),
the ablation axes and the names the tables use."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from rl import envs as rl_envs
from rl import losses as rl_losses
from rl.critic_accuracy import CriticAccuracyConfig
from rl.eval_episodes import EvalConfig
from rl.presets import PPO_SETTINGS
from studies.runtime.contract import check_names


STUDY = "locomotion"


FIGURE1_CRITICS = ("td", "beta-naive-dtd", "beta-dtd")


#: The default grid: the paper's three critics plus the lagged-instrument β-mixture (issue 10),
#: whose dTD half is unbiased on SDE samples where plain dTD's is not (DESIGN §4.1).
GRID_CRITICS = FIGURE1_CRITICS + ("beta-iv-dtd",)
"""The critics of the paper's Figure 1 (the default grid); any PPO critic of rl.losses can be chosen."""


@dataclass(frozen=True)
class LocomotionConfig:
    """Settings of one locomotion grid; every field but ``overrides`` is a flag of ``hjbtk study
    locomotion`` (`studies.cli.commands.study_locomotion`)."""

    envs: tuple[str, ...] = field(default_factory=rl_envs.names)
    """Brax environments (rows of Figure 1)"""
    noise_levels: tuple[float, ...] = (0.0, 0.01, 0.05)
    """process-noise coefficients (columns of Figure 1), each ≥ 0"""
    critics: tuple[str, ...] = GRID_CRITICS
    """critic losses of PPO, one colour each"""
    seeds: int = 5
    """seeds per run (vmapped inside one training call)"""
    timesteps: int = 2_500_000
    """environment steps per seed at budget 1 (the paper: 2.5M)"""
    budget: float = 1.0
    """a factor on timesteps (e.g. 0.1 for a tenth of the paper's budget)"""
    preset: str = "paper"
    """'paper' (Table 3) or the path of a preset JSON file (e.g. from hjbtk tune)"""
    noise_targets: tuple[str, ...] = ("state",)
    """ablation: 'state' (the paper) and/or 'obs' (the public code)"""
    dtd_targets: tuple[str, ...] = ("next",)
    """ablation: the dTD target at 'next' (the paper) and/or 'current' (the public code)"""
    ppo_settings: tuple[str, ...] = ("own",)
    """ablation: 'own' (the paper: each critic its Table-3 column) and/or 'td' (TD's column for the β
    critics, β their own), which separates the loss from the tuning"""
    ablation_critics: tuple[str, ...] = ()
    """the β critics that get the dtd-targets/ppo-settings variants (default: every β critic)"""
    overrides: tuple[tuple[str, object], ...] = field(default_factory=tuple)
    """extra PPOConfig fields applied to every run (e.g. smaller num_envs), (name, value) pairs"""
    critic_accuracy_every: int = 0
    """K: check the critics against Monte-Carlo values every K chunks (studies.locomotion.accuracy); 0: off"""
    critic_accuracy_states: int = 16
    """M states per seed of the critic-accuracy check"""
    critic_accuracy_rollouts: int = 8
    """R rollouts per state of the critic-accuracy check"""
    eval_every: int = 0
    """deterministic evaluation episodes every K chunks; 0: off"""
    eval_episodes: int = 8
    """episodes per evaluation"""

    @classmethod
    def quick(cls, **overrides) -> "LocomotionConfig":
        """A tiny grid for CI and the demo: hopper, noise 0, the paper's three critics, 2 seeds, 4096 steps."""
        kw = dict(envs=("hopper",), noise_levels=(0.0,), critics=FIGURE1_CRITICS, seeds=2, timesteps=4096,
                  overrides=(("num_envs", 16), ("num_steps", 16), ("num_epochs", 2), ("minibatch_size", 64),
                             ("updates_per_chunk", 4)))
        kw.update(overrides)
        return cls(**kw)

    def __post_init__(self):
        self.checks()  # validates them
        check_names("envs", self.envs, rl_envs.names())
        check_names("critics", self.critics, rl_losses.critic_names())
        check_names("noise_targets", self.noise_targets, rl_envs.NOISE_TARGETS)
        check_names("dtd_targets", self.dtd_targets, rl_losses.TARGET_STATES)
        check_names("ppo_settings", self.ppo_settings, PPO_SETTINGS)
        if self.ablation_critics:
            check_names("ablation_critics", self.ablation_critics, self.critics)
        if not self.noise_levels:
            raise ValueError("noise_levels must name at least one noise coefficient (the grid would be empty)")
        for x in self.noise_levels:
            if not (np.isfinite(x) and x >= 0):
                raise ValueError(f"noise_levels must be finite and >= 0, got {x!r}")
        if int(self.seeds) < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds!r}")
        if int(self.timesteps) < 1:
            raise ValueError(f"timesteps must be >= 1, got {self.timesteps!r}")
        if not (np.isfinite(self.budget) and self.budget > 0):
            raise ValueError(f"budget must be a finite factor > 0, got {self.budget!r}")

    @property
    def steps(self) -> int:
        """Environment steps per seed of every run."""
        return max(1, int(round(self.timesteps * self.budget)))

    def runs(self) -> list["Run"]:
        out: list[Run] = []
        seen = set()
        for env in self.envs:
            for noise in self.noise_levels:
                for critic in self.critics:
                    for nt in self.noise_targets:
                        # The dTD target and the PPO-settings column exist only for the β-critics:
                        # one TD run per noise target.
                        takes = rl_losses.LOSSES[critic].takes_beta
                        n = None if not self.ablation_critics or critic in self.ablation_critics else 1
                        dts = self.dtd_targets[:n] if takes else rl_losses.TARGET_STATES[:1]
                        pss = self.ppo_settings[:n] if takes else PPO_SETTINGS[:1]
                        for dt in dts:
                            for ps in pss:
                                run = Run(env, float(noise), critic, nt, dt, ps)
                                if run.key not in seen:
                                    seen.add(run.key)
                                    out.append(run)
        return out

    def checks(self) -> tuple[EvalConfig, CriticAccuracyConfig]:
        """The between-chunk checks of every run (`studies.runtime.chunk_hooks`)."""
        return (EvalConfig(every=self.eval_every, episodes=self.eval_episodes),
                CriticAccuracyConfig(every=self.critic_accuracy_every, states=self.critic_accuracy_states,
                                     rollouts=self.critic_accuracy_rollouts))

    def shared(self) -> dict:
        """Settings every run depends on: a rerun into the same folder must keep them."""
        return {"seeds": int(self.seeds), "steps": self.steps, "preset": str(self.preset),
                "overrides": [list(kv) for kv in self.overrides],
                "checks": [dataclasses.asdict(c) for c in self.checks()]}

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["steps"] = self.steps
        return d


@dataclass(frozen=True)
class Run:
    env: str
    noise: float
    critic: str
    noise_target: str = "state"
    dtd_target: str = "next"
    ppo_settings: str = "own"

    @property
    def key(self) -> str:
        key = f"{self.env}-noise{self.noise:g}-{self.critic}-{self.noise_target}-{self.dtd_target}"
        return key if self.ppo_settings == "own" else f"{key}-{self.ppo_settings}settings"

    @property
    def is_paper(self) -> bool:
        """The paper's variant on every ablation axis (the runs of the main figure)."""
        return all(getattr(self, attr) == paper for attr, (paper, _, _) in ABLATIONS.items())

    @property
    def label(self) -> str:
        return self.critic if self.ppo_settings == "own" else f"{self.critic} ({self.ppo_settings} settings)"


#: Ablation axes: Run attribute -> (the paper's value, the alternative, what the comparison shows).
ABLATIONS = {
    "noise_target": ("state", "obs", "noise on the state (paper) vs on the observation only (public code)"),
    "dtd_target": ("next", "current", "dTD target at s′ (paper) vs at s (public code)"),
    "ppo_settings": ("own", "td", "a β critic's own Table-3 PPO settings (paper) vs TD's settings"),
}


#: The tables written only when they have rows (the others always are).
OPTIONAL_TABLES = ("aggregates", "power", "critic_accuracy", "accuracy_curves")


#: Effects (fractions of TD's mean AUC) whose seed count at 80 % power the summary states.
POWER_EFFECTS = (0.1, 0.2)


def paper_elsewhere(run: Run, attr: str) -> bool:
    """Whether ``run`` has the paper's value on every ablation axis except ``attr``."""
    return all(getattr(run, a) == paper for a, (paper, _, _) in ABLATIONS.items() if a != attr)


__all__ = ["ABLATIONS", "FIGURE1_CRITICS", "GRID_CRITICS", "LocomotionConfig", "OPTIONAL_TABLES", "paper_elsewhere",
           "POWER_EFFECTS", "Run", "STUDY"]
