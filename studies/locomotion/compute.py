"""The paper's Figure-1 grid: environment × process noise × critic × seeds, with ablations.

Every *run* of the grid is one call of :func:`rl.train_loop.run_training` (its seeds vmapped in one
process) writing into ``OUT/runs/<run key>/``; a finished run leaves ``run.json`` and is skipped
when the study is run again, and an unfinished one resumes from its last checkpoint, so a killed
grid continues where it stopped. The runs go through :mod:`studies.executor` (local by default, or a
Ray cluster).

Outputs in ``OUT`` (:func:`run`, the study contract of `studies.contract`, through the shared run grid
`studies.rungrid`): ``config.json``; per run ``runs/<key>/returns.csv`` (``x, mean, std,
n_seeds``, as in the paper's figure) with the trainer's files beside it; the tables of
:func:`make_tables`: ``runs.csv`` (one tidy row per run and seed: final return and area under the
curve), ``aggregates.csv`` and ``power.csv`` (rliable estimators, seeds for power), ``curves.csv``
(every run's ``returns.csv``), ``run_info.csv`` (throughput, wall time, the divergence message if a run diverged) and, with the critic-accuracy check,
``critic_accuracy.csv`` and ``accuracy_curves.csv``; drawn from them by `studies.locomotion_render`:
``figure1.png``/``.pdf`` laid out as the paper's Figure 1 (rows: environments, columns: noise
levels, mean ± std bands, one colour per critic), ``ablation_<name>.png``/``.pdf`` for each
ablation, ``performance_profiles`` and ``summary.md``.

Summary statistics, per run and over seeds (95 % Student-t intervals, :mod:`studies.stats`):

- *final return*: the mean episodic return over the last 10 % of the run's environment steps
  (a single last point is too noisy to compare critics);
- *AUC*: the area under the return curve divided by the steps it spans, i.e. the mean return over
  training — it rewards learning fast, which is what the paper claims for β-dTD;
- *β-dTD − TD*: the Welch interval of the difference of the two critics' per-seed values.

Ablations the paper does not report (grid options): the process noise on the physical state (the
paper) or on the observation only (the public code); the dTD target at s′ (the paper) or at s
(the public code); and the PPO settings of a β critic, its own Table-3 column (the paper) or TD's
column with only β its own (``ppo_settings="td"``), which separates the loss from the tuning: at
TD's settings, β-dTD − TD is the effect of the critic loss alone. The dTD-target and PPO-settings
ablations apply to the β critics' runs; the TD runs are shared.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hjb_toolkit.io import write_csv, write_json
from rl import envs as rl_envs
from rl import losses as rl_losses
from rl import train_loop
from rl.presets import PPO_SETTINGS, from_preset
from rl.critic_accuracy import CriticAccuracyConfig
from rl.eval_episodes import EvalConfig
from studies import resources, rungrid
from studies.chunk_hooks import make_hook
from studies.locomotion_accuracy import accuracy_curve_rows, accuracy_rows, seed_accuracy
from studies.configargs import check_names
from studies.contract import Progress, StudyResult, format_value
from studies.stats import (iqm_interval, mean_over_runs, probability_of_improvement_interval, seeds_for_power,
                           stratified_bootstrap)

STUDY = "locomotion"
FIGURE1_CRITICS = ("td", "beta-naive-dtd", "beta-dtd")
#: The default grid: the paper's three critics plus the lagged-instrument β-mixture (issue 10),
#: whose dTD half is unbiased on SDE samples where plain dTD's is not (DESIGN §4.1).
GRID_CRITICS = FIGURE1_CRITICS + ("beta-iv-dtd",)
"""The critics of the paper's Figure 1 (the default grid); any PPO critic of rl.losses can be chosen."""
CRITIC_COLORS = {"td": "tab:blue", "beta-naive-dtd": "tab:orange", "beta-dtd": "tab:green"}
FINAL_FRACTION = 0.1


def critic_color(critic: str) -> str:
    """The critic's colour in every figure: the paper's three fixed, the others from tab10."""
    if critic in CRITIC_COLORS:
        return CRITIC_COLORS[critic]
    return f"C{3 + rl_losses.critic_names().index(critic) % 7}"


@dataclass(frozen=True)
class LocomotionConfig:
    """Settings of one locomotion grid; every field but ``overrides`` is a flag of ``hjbtk study
    locomotion`` (`studies.commands.study_locomotion`)."""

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
    """K: check the critics against Monte-Carlo values every K chunks (studies.locomotion_accuracy); 0: off"""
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
        """The between-chunk checks of every run (`studies.chunk_hooks`)."""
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


"""The quick preset as a constant: `studies.demo` uses it (prefer :meth:`LocomotionConfig.quick`)."""


# ----------------------------------------------------------------------------- one run

def train_run(task: dict) -> dict:
    """Train one run (all its seeds) and summarise it; a module-level function for Ray.

    ``task``: the run's fields, ``dir``, ``seeds``, ``steps``, ``preset``, ``overrides``,
    ``progress``. Resumes from a checkpoint in ``dir`` when one exists. Writes ``dir/run.json``
    last, which marks the run finished.
    """
    d = Path(task["dir"])
    cfg = run_config(task)
    resume = train_loop.has_checkpoint(d)
    t0 = time.perf_counter()
    checks = task.get("checks")
    hook = make_hook(EvalConfig(**checks[0]), CriticAccuracyConfig(**checks[1])) if checks else None
    result = train_loop.run_training(cfg, d, resume=resume, progress=task.get("progress", True), on_chunk=hook)
    x, per_seed = read_seed_curves(d)
    final, auc = curve_statistics(x, per_seed)
    summary = {"run": {k: task[k] for k in ("env", "noise", "critic", "noise_target", "dtd_target", "ppo_settings")},
               "seeds": task["seeds"], "steps": task["steps"], "final_return": final.tolist(),
               "auc": auc.tolist(), "steps_per_second": float(result.steps_per_second),
               "wall_seconds": time.perf_counter() - t0, "resumed": resume,
               "diverged": result.diverged, **seed_accuracy(d)}
    write_json(d / "run.json", summary)
    return summary


def run_config(task: dict):
    """The `rl.ppo.PPOConfig` of a run task (see :func:`train_run`)."""
    return from_preset(
        task["preset"], env=task["env"], critic=task["critic"], noise=task["noise"],
        noise_target=task["noise_target"], dtd_target_state=task["dtd_target"],
        ppo_settings=task["ppo_settings"],
        num_seeds=task["seeds"], total_timesteps=task["steps"], **dict(task["overrides"]))


def read_seed_curves(d: Path) -> tuple[np.ndarray, np.ndarray]:
    """(x (k,), returns (seeds, k)) from the trainer's ``returns_seed<i>.csv`` files."""
    curves = rungrid.read_seed_curves(d)
    return curves["x"], curves["return"]


def curve_statistics(x: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per seed: (final return = mean over the last 10 % of steps, AUC = mean return over training).

    The training return is NaN until a seed's first episode ends (halfcheetah's 1000-step episodes:
    the first 64k steps at 64 envs); the AUC is the mean return over the steps where it is defined,
    from the first finished episode to the end (NaN when fewer than two points are). A curve that
    is finite throughout (hopper, ant) gets the plain mean over training."""
    x = np.asarray(x, float)
    ys = np.asarray(ys, float)
    if x.size == 1:
        return ys[:, 0].copy(), ys[:, 0].copy()
    last = x >= x[-1] - FINAL_FRACTION * (x[-1] - x[0])
    with warnings.catch_warnings():  # a diverged seed's last chunks can all be NaN: its final is NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        final = np.nanmean(ys[:, last], axis=1)
    auc = np.full(ys.shape[0], np.nan)
    for k, y in enumerate(ys):
        ok = np.isfinite(y)
        if ok.sum() >= 2:
            auc[k] = np.trapezoid(y[ok], x[ok]) / (x[ok][-1] - x[ok][0])
    return final, auc


# ----------------------------------------------------------------------------- the grid

def _task(config: LocomotionConfig, run: Run, d: Path, verbose: bool) -> dict:
    return {**dataclasses.asdict(run), "dir": str(d), **config.shared(),
            "overrides": [tuple(kv) for kv in config.overrides], "progress": verbose}


def grid(config: LocomotionConfig) -> rungrid.Grid:
    """The study's run grid (`studies.rungrid`)."""
    return rungrid.Grid(study=STUDY, settings=config.to_dict(), runs=config.runs(),
                        task=lambda run, d, verbose: _task(config, run, d, verbose), worker=train_run,
                        detail=f"{config.seeds} seeds × {config.steps} steps each",
                        report=lambda s: f"final return {rungrid.mean_text(s['final_return'])}",
                        preflight=lambda run: check_run(config, run))


def check_run(config: LocomotionConfig, run: Run) -> None:
    """Before the grid writes or starts anything, refuse a run whose seeds would not fit in memory
    (`studies.resources.ResourceError`, naming --seeds), and checks that some run would never make:
    the critics' presets differ in chunk size, so "every K chunks" can exceed one critic's chunks
    (ant at 250k steps: TD has 49 chunks, β-dTD 13) and leave that critic without a single check."""
    cfg = run_config(_task(config, run, Path("."), False))
    resources.check_ppo(cfg, envs_flag=False, what=run.key)
    for flag, every in (("--critic-accuracy-every", config.critic_accuracy_every), ("--eval-every", config.eval_every)):
        if every > cfg.num_chunks:
            raise ValueError(f"{flag} {every} exceeds the {cfg.num_chunks} chunks of {run.key} "
                             f"({cfg.steps_per_chunk} steps each): that run would never be checked; "
                             f"use {flag} <= {cfg.num_chunks} (0: off)")


#: The tables written only when they have rows (the others always are).
OPTIONAL_TABLES = ("aggregates", "power", "critic_accuracy", "accuracy_curves")


def run(config: LocomotionConfig, out: str | Path, *, progress: Progress | bool | None = None, executor=None,
        ray_address: str | None = None) -> StudyResult:
    """Run (or resume) the grid into ``out`` (``executor``: "local", "ray" or a `studies.executor`
    executor; ``ray_address`` for "ray"), write its tables, figures and summary; return them."""
    from studies import locomotion_render

    g = grid(config)

    def finish(out: Path, done: dict) -> StudyResult:
        tables = make_tables(out, g.runs, {key: with_curve_statistics(out, summary) for key, summary in done.items()})
        for name, rows in tables.items():
            if rows or name not in OPTIONAL_TABLES:
                write_csv(out / f"{name}.csv", rows)
        figures = locomotion_render.render(tables, out, config)
        return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                           summary=out / "summary.md")

    return rungrid.run_grid(g, out, finish, progress=progress, executor=executor, ray_address=ray_address)


def with_curve_statistics(out: Path, summary: dict) -> dict:
    """A run's summary with its final return and AUC computed again from its curves by today's
    :func:`curve_statistics` (run.json keeps those of the code that trained it: before 2026-12-18
    a curve that began with NaN, halfcheetah's, had a NaN AUC)."""
    d = rungrid.run_dir(out, Run(**summary["run"]))
    final, auc = curve_statistics(*read_seed_curves(d))
    return {**summary, "final_return": final.tolist(), "auc": auc.tolist()}


def _fields(run: Run) -> dict:
    return dataclasses.asdict(run)


def curve_rows(out: Path, run: Run) -> list[dict]:
    """``curves.csv`` rows of one run: its ``returns.csv`` (x, mean, std, n_seeds over seeds)."""
    rows = rungrid.read_table(rungrid.run_dir(out, run) / "returns.csv")
    return [{**_fields(run), "x": r["x"], "mean": float(r["mean"]), "std": float(r["std"]), "n_seeds": r["n_seeds"]}
            for r in rows]


def make_tables(out: Path, runs: list[Run], done: dict) -> dict[str, list[dict]]:
    """The study's tables from its finished run folders (each written as ``<name>.csv``)."""
    main = [c for c in runs if c.is_paper] or runs
    tables = {"runs": [{**_fields(run), "seed": i, "final_return": f, "auc": a} for run in runs
                       for i, (f, a) in enumerate(zip(done[run.key]["final_return"], done[run.key]["auc"]))],
              "aggregates": aggregate_rows(runs, done), "power": power_rows(runs, done),
              "critic_accuracy": accuracy_rows(main, done),
              "curves": [row for run in runs for row in curve_rows(out, run)],
              "accuracy_curves": accuracy_curve_rows(out, main),
              "run_info": [{**_fields(run), "seeds": done[run.key]["seeds"],
                            "steps_per_second": done[run.key].get("steps_per_second", float("nan")),
                            "wall_seconds": done[run.key].get("wall_seconds", float("nan")),
                            "diverged": done[run.key].get("diverged") or ""} for run in runs]}
    return tables


def headline(tables) -> dict[str, float]:
    """``final_return <critic>``: the mean final return over the seeds (and runs) of each critic, from
    ``runs.csv`` (``final_return <env> noise <noise> <critic>`` when the grid has several cells)."""
    rows = list(tables["runs"])
    several = len({(r["env"], r["noise"]) for r in rows}) > 1
    groups: dict[str, list[float]] = {}
    for r in rows:
        name = f"{r['env']} noise {format_value(float(r['noise']))} {r['critic']}" if several else r["critic"]
        groups.setdefault(f"final_return {name}", []).append(float(r["final_return"]))
    return {k: sum(v) / len(v) for k, v in groups.items()}


# ----------------------------------------------------------------------------- aggregates (rliable)

#: Effects (fractions of TD's mean AUC) whose seed count at 80 % power the summary states.
POWER_EFFECTS = (0.1, 0.2)


def power_rows(runs: list[Run], done: dict) -> list[dict]:
    """Per (env, noise) with a TD run and ≥ 2 seeds: from the AUC's standard deviation pooled over the
    cell's paper-variant critics, the seeds per critic that a two-sided two-sample t-test at α = 0.05
    needs to detect an AUC difference of each fraction in POWER_EFFECTS of TD's mean AUC at 80 %
    power (studies.stats.seeds_for_power). One row per (env, noise, effect)."""
    rows = []
    main = [c for c in runs if c.is_paper and c.key in done]
    for env, noise in sorted({(c.env, c.noise) for c in main}):
        cell = [c for c in main if (c.env, c.noise) == (env, noise)]
        td = next((c for c in cell if c.critic == "td"), None)
        aucs = [np.asarray(done[c.key]["auc"], float) for c in cell]
        dof = sum(a.size - 1 for a in aucs)
        if td is None or dof < 1:
            continue
        sd = float(np.sqrt(sum(((a - a.mean()) ** 2).sum() for a in aucs) / dof))
        td_mean = float(np.mean(done[td.key]["auc"]))
        for effect in POWER_EFFECTS:
            n = seeds_for_power(sd, effect * abs(td_mean)) if sd > 0 else 2
            rows.append({"env": env, "noise": noise, "td_mean_auc": td_mean, "pooled_sd_auc": sd,
                         "critics_pooled": len(cell), "effect": effect, "seeds_needed": n})
    return rows


AGGREGATE_COLUMNS = ("env", "noise", "critic", "quantity", "seeds", "iqm", "iqm_low", "iqm_high", "mean", "mean_low",
                     "mean_high", "p_improvement", "p_improvement_low", "p_improvement_high")
"""The columns of ``aggregates.csv``."""


def aggregate_rows(runs: list[Run], done: dict) -> list[dict]:
    """Few-seed aggregates per (env, noise) of the paper-variant runs (studies.stats, rliable's
    estimators): for every critic the IQM and the mean of the final return and of the AUC with 95 %
    stratified-bootstrap intervals; for every β critic the probability that its AUC (and final return)
    beats TD's, with its interval. One tidy row per (env, noise, critic, quantity)."""
    rows = []
    main = [c for c in runs if c.is_paper and c.key in done]
    for env, noise in sorted({(c.env, c.noise) for c in main}):
        cell = [c for c in main if (c.env, c.noise) == (env, noise)]
        td = next((c for c in cell if c.critic == "td"), None)
        for c in cell:
            for quantity in ("final_return", "auc"):
                x = np.asarray(done[c.key][quantity], float)
                if not np.isfinite(x).any():  # every seed diverged before it had a value: no aggregate
                    rows.append({**dict.fromkeys(AGGREGATE_COLUMNS, float("nan")), "env": env, "noise": noise,
                                 "critic": c.critic, "quantity": quantity, "seeds": 0})
                    continue
                iq = iqm_interval([x])
                mean = stratified_bootstrap(mean_over_runs, [x])
                row = {"env": env, "noise": noise, "critic": c.critic, "quantity": quantity, "seeds": int(x.size),
                       "iqm": iq.estimate, "iqm_low": iq.low, "iqm_high": iq.high,
                       "mean": mean.estimate, "mean_low": mean.low, "mean_high": mean.high,
                       "p_improvement": float("nan"), "p_improvement_low": float("nan"),
                       "p_improvement_high": float("nan")}
                x_td = np.asarray(done[td.key][quantity], float) if td is not None else None
                if c.critic != "td" and x_td is not None and np.isfinite(x_td).any():
                    p = probability_of_improvement_interval([x], [x_td])
                    row.update(p_improvement=p.estimate, p_improvement_low=p.low, p_improvement_high=p.high)
                rows.append(row)
    return rows


def paper_elsewhere(run: Run, attr: str) -> bool:
    """Whether ``run`` has the paper's value on every ablation axis except ``attr``."""
    return all(getattr(run, a) == paper for a, (paper, _, _) in ABLATIONS.items() if a != attr)
