"""The fixed-policy critic study's settings (issue 28 item 1; docs/DESIGN.md §4.4, §5): which
environments, critics, PPO settings, noise levels and seeds, validated before anything runs.

Environments are named two ways:

* ``lq:d=D`` — the random linear-quadratic system ``lq:d=D`` (seed 0) of hjb_toolkit.highdim, run
  as the closed-loop chain of its own linear-Gaussian policy (exact V^π, studies.fixed_policy.sde);
  its PPO settings are Table 3's column of the Brax env with the same observation size
  (:data:`LOCOMOTION_DIMS`: 11 hopper, 17 halfcheetah, 27 ant; any other d: hopper's);
* a Brax env of rl.envs (hopper, halfcheetah, ant), held at the policy of a TD-PPO checkpoint
  named in :attr:`FixedPolicyConfig.policies` (``env=folder``), against Monte-Carlo V^π.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from studies.runtime.contract import check_names

STUDY = "fixed-policy"

CRITICS = ("td", "beta-dtd", "beta-iv-dtd", "beta-naive-dtd")
"""The PPO critics of rl.losses compared (td is the reference of every paired comparison)."""
SETTINGS = ("own", "td")
"""Table 3's column for a β critic's PPO settings: its own or TD's (rl.presets.PPO_SETTINGS)."""
LOCOMOTION_DIMS = {11: "hopper", 17: "halfcheetah", 27: "ant"}
"""Observation size → the Brax env whose Table-3 column an ``lq:d`` env uses."""
BRAX_ENVS = ("hopper", "halfcheetah", "ant")
LQ_PREFIX = "lq:d="
DEFAULT_POLICY = "docs/results/fixed-policy/hopper-policy"
"""The committed TD-PPO hopper checkpoint (its command: docs/results/fixed-policy/README.md)."""


def lq_dim(env: str) -> int | None:
    """d of an ``lq:d=D`` name (None for any other name).

    Raises:
        ValueError: ``lq:d=`` followed by anything but an integer in [1, 200]."""
    if not env.startswith(LQ_PREFIX):
        return None
    text = env[len(LQ_PREFIX):]
    if not text.isdigit() or not 1 <= int(text) <= 200:
        raise ValueError(f"envs: {env!r} must be lq:d=D with an integer D in [1, 200]")
    return int(text)


def table3_env(env: str) -> str:
    """The Brax env whose Table-3 column gives ``env``'s PPO settings."""
    d = lq_dim(env)
    return env if d is None else LOCOMOTION_DIMS.get(d, "hopper")


def policy_map(policies) -> dict[str, str]:
    """``("hopper=path", ...)`` → {"hopper": "path"}.

    Raises:
        ValueError: an entry that is not ``env=folder`` with env one of :data:`BRAX_ENVS`."""
    out = {}
    for item in policies:
        env, sep, path = str(item).partition("=")
        if not sep or env not in BRAX_ENVS or not path:
            raise ValueError(f"policies: {item!r} must be env=folder with env one of {', '.join(BRAX_ENVS)}")
        out[env] = path
    return out


def _count(name: str, v, low: int = 1) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")


@dataclass(frozen=True)
class FixedPolicyConfig:
    """The fixed-policy critic study (field by field).

    Default (the committed run, docs/results/fixed-policy/README.md): lq:d=11, 17, 27 and hopper;
    the four critics at their own Table-3 settings and at TD's; noise 0, 0.01, 0.05, 0.1; 10 seeds;
    every fit sees 64 envs × 128 steps = 8,192 transitions of π (one set per env, noise and seed,
    shared by every critic: paired), cut into updates of the preset's num_steps (hopper's column: 4
    updates), with 64-64 critics instead of Table 3's 256-256; hopper's V_MC at 16 states × 16
    rollouts × 460 steps. Sized to the shared 2-core machine it ran on (about an hour there, most of it
    compilation and hopper's simulation); the larger runs: ``hjbtk study fixed-policy --plan``.
    """

    envs: tuple[str, ...] = ("lq:d=11", "lq:d=17", "lq:d=27", "hopper")
    """Environments: lq:d=D (exact V^π) and Brax envs with a policy checkpoint in policies (Monte-Carlo V^π)."""
    critics: tuple[str, ...] = CRITICS
    """Critics (rl.losses): td, beta-dtd, beta-iv-dtd, beta-naive-dtd; td must be among them (the reference)."""
    settings: tuple[str, ...] = SETTINGS
    """Table 3's column of a β critic's PPO settings: own, td (td itself has one)."""
    noises: tuple[float, ...] = (0.0, 0.01, 0.05, 0.1)
    """Process-noise coefficients η in the physical state (Brax: x ← x + η|x|ξ; lq: s ← s + ηςξ, module sde)."""
    seeds: int = 10
    """Seeds per cell, vmapped; seed k has the same transitions and critic initialisation for every critic (paired)."""
    seed: int = 0
    """Base seed of every key (data, initialisation, held-out states, Monte Carlo)."""
    num_envs: int = 64
    """Parallel environments per seed (Table 3: 64)."""
    steps_per_env: int = 128
    """Environment steps per env per fit: num_envs·steps_per_env transitions, cut into updates of the preset's num_steps."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden widths of the critic MLP (Table 3: 256 256; tanh)."""
    lq_dt: float = 0.01
    """Δt of the lq:d envs (γ = 1, so γ_d = e^{-γΔt} ≈ 0.990, Table 3's 0.99)."""
    held_out: int = 1000
    """lq:d envs: held-out states from the policy's stationary law at each noise level (the rollout distribution)."""
    mc_states: int = 16
    """Brax envs: held-out states, snapshots of π's own rollouts (uniform over the first mc_warmup steps of episodes)."""
    mc_rollouts: int = 16
    """Brax envs: R Monte-Carlo rollouts per held-out state."""
    mc_horizon: int = 460
    """Brax envs: H steps per rollout (γ_d^H = 0.0098 at γ_d = 0.99: the tail is below 1 % of the weight)."""
    mc_warmup: int = 300
    """Brax envs: the held-out snapshots are taken at a step uniform in [0, mc_warmup) of π's rollouts."""
    policies: tuple[str, ...] = (f"hopper={DEFAULT_POLICY}",)
    """env=folder of a TD-PPO checkpoint (hjbtk train --out folder) per Brax env."""

    def __post_init__(self):
        if not self.envs:
            raise ValueError("envs must name at least one environment (lq:d=D or a Brax env)")
        pol = policy_map(self.policies)
        for env in self.envs:
            if lq_dim(env) is None:
                if env not in BRAX_ENVS:
                    raise ValueError(f"envs: {env!r} is neither lq:d=D nor one of {', '.join(BRAX_ENVS)}")
                if env not in pol:
                    raise ValueError(f"envs: {env!r} needs a policy checkpoint: policies {env}=FOLDER")
        check_names("critics", self.critics, CRITICS)
        if "td" not in self.critics or len(self.critics) < 2:
            raise ValueError("critics must hold td (the reference) and at least one β critic")
        check_names("settings", self.settings, SETTINGS)
        if not self.settings:
            raise ValueError("settings must hold own and/or td")
        if not self.noises:
            raise ValueError("noises must hold at least one noise level in [0, 1]")
        for v in self.noises:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v <= 1.0):
                raise ValueError(f"noises must lie in [0, 1], got {v!r}")
        if len(set(self.noises)) != len(self.noises):
            raise ValueError(f"noises must be distinct, got {self.noises}")
        _count("seeds", self.seeds, 2)
        _count("seed", self.seed, 0)
        for name in ("num_envs", "steps_per_env", "held_out", "mc_horizon"):
            _count(name, getattr(self, name))
        _count("mc_states", self.mc_states, 2)
        _count("mc_rollouts", self.mc_rollouts, 2)
        _count("mc_warmup", self.mc_warmup, 1)
        if not self.hidden_sizes or not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1
                                            for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must hold integers >= 1, got {self.hidden_sizes!r}")
        if isinstance(self.lq_dt, bool) or not (math.isfinite(self.lq_dt) and 0 < self.lq_dt <= 0.1):
            raise ValueError(f"lq_dt must be in (0, 0.1], got {self.lq_dt!r}")

    @classmethod
    def quick(cls, **overrides) -> "FixedPolicyConfig":
        """The demo/CI preset (a few minutes on 2 cores): lq:d=11 only, td and beta-dtd at their own
        settings, noise 0 and 0.1, 3 seeds, 64 steps per env, 16-16 networks."""
        kw = dict(envs=("lq:d=11",), critics=("td", "beta-dtd"), settings=("own",), noises=(0.0, 0.1), seeds=3,
                  num_envs=16, steps_per_env=64, hidden_sizes=(16, 16), held_out=200)
        kw.update(overrides)
        return cls(**kw)

    def variants(self) -> list[tuple[str, str]]:
        """(critic, settings) of every fit: td once (its settings are TD's either way), each β critic
        at every entry of ``settings``."""
        out = [("td", "own")]
        for c in self.critics:
            if c != "td":
                out += [(c, s) for s in self.settings]
        return out

    def shared(self) -> dict:
        return asdict(self)


__all__ = ["BRAX_ENVS", "CRITICS", "DEFAULT_POLICY", "FixedPolicyConfig", "LOCOMOTION_DIMS", "SETTINGS", "STUDY",
           "lq_dim", "policy_map", "table3_env"]
