"""Hyperparameter tuning of PPO critics with DEHB, the paper's method (§6, appendix Table 2).

DEHB (Awad, Mallik & Hutter 2021) is differential evolution inside Hyperband: configurations are
first tried on a small *fidelity* and the best are promoted to larger ones (factor ``eta``). Here
the fidelity is the number of **environment steps per seed** of one training run, between
``budget_min`` and ``budget_max``.

Each trial is one `rl.train_loop.run_training` call (``num_seeds`` seeds vmapped, 1 by default;
every trial uses the same base seed, so trials differ only in their hyperparameters), run through
a `studies.executor` backend: in sequence in this process, or ``executor.parallelism`` at a time
on a Ray cluster. Its **fitness** (DEHB minimises) is

- ``objective="final"`` (default): − the final return, the mean over seeds of the mean return in
  the last 10 % of the run's steps;
- ``objective="auc"``: − the area under the return curve divided by the steps it spans (the mean
  return over training; it rewards learning fast as well as learning well).

Both are the statistics the locomotion study reports (`studies.locomotion.curve_statistics`). A
trial that diverged (non-finite numbers) or finished no episode scores ``FAILED_FITNESS``.

The search space is Table 2 of the paper (64 parallel environments): environment steps per update
∈ {8, 16, 32}, epochs per update ∈ range(5, 20), minibatch ∈ {256, 512}, learning rate
log-uniform in [1e-6, 5e-3], normalise advantage ∈ {True, False}, GAE λ ∈ [0.8, 0.9999], clip
range ∈ [0, 0.9], entropy coefficient ∈ [0, 0.3], value-loss weight ∈ [0, 1] and, for the β-critics
only, β ∈ [0, 1]. Any of them can be fixed (removed from the search) through ``overrides``, which
also set the PPOConfig fields that are not searched (e.g. ``num_envs``, ``noise``).

On the study contract (`studies.contract`): :class:`TuneConfig` (``TuneConfig.quick()``: a tiny
preset) and :func:`run`, which returns a `StudyResult` (the trials as its table; the incumbent's
trial, fitness, fidelity and hyperparameters as its headline). :func:`tune` is the same run with a
pluggable trial function, returning the :class:`TuneResult`.

Outputs in ``out``: ``config.json`` (the tuning settings), ``trials.csv`` (one row per finished
trial: id, bracket, fidelity, steps run, fitness, final return, AUC, seconds, and every searched
hyperparameter; rewritten after each trial), ``incumbent.json`` (the best trial among those run at
the largest fidelity reached, as a preset file: every `rl.ppo.PPOConfig` field except the run
controls ``seed``, ``num_seeds`` and ``updates_per_chunk``, with ``total_timesteps = budget_max``;
`hjbtk train --env E --critic C --preset out/incumbent.json` and `rl.presets.from_preset` load it),
``result.json`` (which trial is the incumbent, its fitness and numbers), ``trials/<id>/`` (each
trial's run folder) and ``dehb/`` (DEHB's own state). Every file is written atomically.

Cost: the continuous hyperparameters (learning rate, GAE λ, clip range, entropy and value
weights, β) and the normalise-advantage flag are runtime inputs of the compiled PPO chunk
(`rl.ppo.RUNTIME_FIELDS`), and the trainer cache keys on the shapes only (`rl.ppo.compile_key`),
so in one process trials compile once per (steps/update, minibatch, epochs) shape and fidelity
shorter than one chunk; the rest reuse the program (``compile_seconds`` 0 in trials.csv). Fix
those three with ``--set`` and a tuning run compiles once (tests/studies/test_tune.py counts
it). Ray workers are separate processes, each with its own cache. On a multi-node Ray cluster ``out`` must be on a shared
filesystem for the trials' run folders to land there (trials.csv and the preset are written by
this process either way).

References:
  Awad, Mallik, Hutter (2021), DEHB: Evolutionary Hyperband for Scalable, Robust and Efficient
  Hyperparameter Optimization, IJCAI. The paper, appendix "Hyperparameters" (Tables 2 and 3).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hjb_toolkit.io import write_csv, write_json
from rl import losses as rl_losses
from rl import presets
from rl.ppo import PPOConfig
from rl.train_loop import run_training
from studies import outdir
from studies.contract import Progress, StudyResult, format_value, resolve_progress
from studies.executor import LocalExecutor
from studies.locomotion import curve_statistics

STUDY = "tune"
OBJECTIVES = ("final", "auc")
FAILED_FITNESS = 1e9
"""Fitness of a trial that diverged or finished no episode (finite: DEHB mishandles inf)."""

# Table 2, in PPOConfig field names: (kind, values or (low, high), log scale).
_TABLE2: dict[str, tuple] = {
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
TUNABLE = tuple(_TABLE2)
TABLE2_NUM_ENVS = 64
PAPER_BUDGET = presets.COMMON["total_timesteps"]
"""The paper's environment steps per run (2.5M): the default largest fidelity."""
DEFAULT_FEVALS = 30
"""Trials when neither fevals nor brackets is given."""
# Run controls, not hyperparameters: left out of the incumbent preset.
_NOT_IN_PRESET = ("seed", "num_seeds", "updates_per_chunk")


def searched(critic: str, overrides: dict | None = None) -> tuple[str, ...]:
    """The Table-2 hyperparameters searched for ``critic``: β only for β-critics, minus overrides."""
    overrides = overrides or {}
    return tuple(n for n in TUNABLE
                 if n not in overrides and (n != "beta" or critic in rl_losses.beta_names()))


def search_space(critic: str, overrides: dict | None = None, seed: int | None = None):
    """Table 2 as a ``ConfigSpace.ConfigurationSpace`` (names = PPOConfig fields).

    Raises:
        ValueError: every hyperparameter is fixed by ``overrides`` (nothing left to tune).
    """
    CS = _require("ConfigSpace")
    names = searched(critic, overrides)
    if not names:
        raise ValueError("every Table-2 hyperparameter is fixed by --set; nothing left to tune")
    cs = CS.ConfigurationSpace(seed=seed)
    hps = []
    for name in names:
        kind, values, log = _TABLE2[name]
        if kind == "ordinal":
            hps.append(CS.OrdinalHyperparameter(name, list(values)))
        elif kind == "categorical":
            hps.append(CS.CategoricalHyperparameter(name, list(values)))
        elif kind == "int":
            hps.append(CS.UniformIntegerHyperparameter(name, values[0], values[1], log=log))
        else:
            hps.append(CS.UniformFloatHyperparameter(name, values[0], values[1], log=log))
    cs.add(hps)
    return cs


def _require(module: str):
    """Import one of the optional tuning dependencies, or say how to install them."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"hjbtk tune needs {module}: pip install 'hjb-toolkit[tune]'") from None


def _python_value(name: str, value: Any) -> Any:
    """ConfigSpace hands back NumPy scalars; PPOConfig and JSON want Python ones."""
    kind = _TABLE2[name][0]
    if kind == "categorical":
        return bool(value)
    if kind in ("ordinal", "int"):
        return int(value)
    return float(value)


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
        shape_values = {n: (self.overrides[n],) if n in self.overrides else _TABLE2[n][1]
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


@dataclass(frozen=True)
class TuneResult:
    """What a tuning run produced: the incumbent, every trial, and the files."""

    incumbent: dict
    """The incumbent trial's row (as in trials.csv)."""
    preset: dict
    """The PPOConfig fields written to incumbent.json."""
    trials: list
    """Every finished trial's row, in finishing order."""
    out: Path
    wall_seconds: float


# ----------------------------------------------------------------------------- one trial

def run_trial(item: dict) -> dict:
    """Train one configuration; the executor's task function (module-level, picklable).

    ``item``: ``config`` (PPOConfig.to_dict()), ``out_dir`` and ``objective``. Returns the
    trial's numbers: fitness, final_return, auc, steps (per seed actually run), seconds,
    compile_seconds, diverged.
    """
    t0 = time.perf_counter()
    config = PPOConfig.from_dict(item["config"])
    result = run_training(config, item["out_dir"], progress=False)
    final = auc = float("nan")
    if result.steps.size:
        per_seed_final, per_seed_auc = curve_statistics(result.steps, result.returns)
        final, auc = _nanmean(per_seed_final), _nanmean(per_seed_auc)
    value = final if item["objective"] == "final" else auc
    fitness = -value if math.isfinite(value) and result.diverged is None else FAILED_FITNESS
    return {"fitness": fitness, "final_return": final, "auc": auc,
            "steps": int(result.steps[-1]) if result.steps.size else 0,
            "seconds": time.perf_counter() - t0, "compile_seconds": float(result.compile_seconds),
            "diverged": result.diverged}


def _nanmean(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


# ----------------------------------------------------------------------------- DEHB

def _make_dehb(cs, config: TuneConfig, state_dir: Path):
    DEHB = _require("dehb").DEHB
    logger = _require("loguru").logger

    # dehb logs every ask/tell at INFO to stdout and adds a log file per instance; our progress
    # lines say what matters.
    logger.disable("dehb")

    class QuietDEHB(DEHB):
        def _setup_logger(self, kwargs):
            self.output_path = Path(kwargs["output_path"])
            self.output_path.mkdir(parents=True, exist_ok=True)
            self.logger = logger
            self.log_filename = None

    return QuietDEHB(cs=cs, f=None, min_fidelity=config.budget_min, max_fidelity=config.budget_max,
                     eta=config.eta, n_workers=1, output_path=str(state_dir), seed=config.seed,
                     save_freq="end")


DEHB_PRIVATE = ("_is_run_budget_exhausted", "_get_next_bracket")
"""The private DEHB methods :class:`_Search` calls (tests/studies/test_tune.py checks they exist)."""


class _Search:
    """DEHB's ask/tell under the run budget of ``DEHB.run`` (``fevals`` or ``brackets``).

    DEHB's public interface is ``ask``/``tell`` and ``run(fevals=..., brackets=...)``; ``run``
    evaluates with DEHB's own workers (its objective ``f``, Dask), not a `studies.executor` backend,
    and nothing public says whether the budget is spent or to which bracket the next job would belong.
    So this class, and only it, calls the two private methods ``run`` uses (:data:`DEHB_PRIVATE`),
    exactly as ``run`` does. dehb is pinned (``dehb==0.1.1`` in pyproject.toml's ``tune`` extra and
    requirements/lock-all.txt); tests/studies/test_tune.py fails loudly if those methods go.
    """

    def __init__(self, cs, config: TuneConfig, state_dir: Path):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb = _make_dehb(cs, config, state_dir)
        kind, budget = config.budget_kind
        self.fevals = budget if kind == "fevals" else None
        self.brackets = budget if kind == "brackets" else None

    def exhausted(self) -> bool:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return self.dehb._is_run_budget_exhausted(self.fevals, self.brackets, None)

    def ask(self, done: int, parallelism: int) -> list[dict]:
        """Up to ``parallelism`` jobs within the budget (``done`` trials finished so far)."""
        jobs = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            while len(jobs) < parallelism:
                if self.fevals is not None and done + len(jobs) >= self.fevals:
                    break
                if self.brackets is not None and self.dehb._get_next_bracket(only_id=True) >= self.brackets:
                    break
                jobs.append(self.dehb.ask())
        return jobs

    def tell(self, job: dict, result: dict) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb.tell(job, {"fitness": float(result["fitness"]), "cost": float(result.get("seconds", 0.0))})

    def save(self) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.dehb.save()


@dataclass
class _Trials:
    """The finished trials of one tuning run: their rows (trials.csv) and the incumbent so far."""

    config: TuneConfig
    out: Path
    log: Progress
    fevals: int | None
    rows: list = field(default_factory=list)
    best: dict | None = None

    def items(self, jobs: list[dict]) -> list[dict]:
        """The executor's task items of DEHB's ``jobs``: PPOConfig, fidelity and run folder of each."""
        names = searched(self.config.critic, self.config.overrides)
        items = []
        for job in jobs:
            trial_id = len(self.rows) + len(items)
            hyper = {n: _python_value(n, job["config"][n]) for n in names}
            fidelity = int(round(float(job["fidelity"])))
            ppo = self.config.base_config(**hyper, total_timesteps=fidelity)
            items.append({"trial": trial_id, "bracket": int(job["bracket_id"]), "fidelity": fidelity,
                          "hyper": hyper, "config": ppo.to_dict(), "objective": self.config.objective,
                          "out_dir": str(self.out / "trials" / f"{trial_id:04d}")})
        return items

    def record(self, item: dict, res: dict) -> None:
        """Add the trial's row, rewrite trials.csv, update the incumbent and say so."""
        row = {"trial": item["trial"], "bracket": item["bracket"], "fidelity": item["fidelity"],
               "steps": res.get("steps"), "fitness": float(res["fitness"]),
               "final_return": res.get("final_return"), "auc": res.get("auc"),
               "seconds": res.get("seconds"), "compile_seconds": res.get("compile_seconds"),
               "diverged": res.get("diverged") or "", **item["hyper"]}
        self.rows.append(row)
        write_csv(self.out / "trials.csv", self.rows)
        if self.best is None or _rank(row) > _rank(self.best):
            self.best = row
        best, total = self.best, f"/{self.fevals}" if self.fevals is not None else ""
        self.log(f"[tune {self.config.env}/{self.config.critic}] {len(self.rows)}{total} done: trial {row['trial']} "
                 f"(bracket {row['bracket']}, {row['fidelity']} steps) fitness {row['fitness']:.4g} "
                 f"in {row['seconds'] or 0:.0f} s; incumbent: trial {best['trial']} "
                 f"(fitness {best['fitness']:.4g} at {best['fidelity']} steps)")


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def tune(config: TuneConfig, out: str | Path, *, executor=None, trial_fn: Callable[[dict], dict] = run_trial,
         progress: Progress | bool | None = True) -> TuneResult:
    """Run DEHB over Table 2 for ``config``; write the files listed in the module docstring.

    Args:
        config: the tuning settings.
        out: output folder; must be new, empty, or hold nothing but an unfinished claim of this
            study (a tuning run does not resume: DEHB's state depends on every earlier answer).
        executor: a `studies.executor.Executor` (default: a local one); trials run
            ``executor.parallelism`` at a time, DEHB answering each batch before the next.
        trial_fn: the task function ``item -> {"fitness", ...}`` (default `run_trial`; tests pass a
            cheap synthetic one). Must be module-level for Ray.
        progress: one line per finished trial: True prints it on stderr, False/None is silent, a
            callable (`studies.contract.Progress`) receives it.

    Raises:
        ValueError: ``out`` holds another study or an earlier tuning run's trials.
    """
    t_start = time.perf_counter()
    out = Path(out)
    cs = search_space(config.critic, config.overrides, seed=config.seed)
    _require("dehb")  # before anything is written
    if (out / "trials.csv").exists() or (out / "trials").exists():
        raise ValueError(f"--out {str(out)!r} already holds a tuning run's trials; use another folder "
                         f"(nothing was overwritten)")
    executor = executor if executor is not None else LocalExecutor()
    log = _stderr if progress is True else resolve_progress(progress)
    settings = {**config.to_dict(), "searched": list(searched(config.critic, config.overrides)),
                "executor": executor.describe()}
    with outdir.claim(out, STUDY, settings) as out:
        search = _Search(cs, config, out / "dehb")
        trials = _Trials(config, out, log, search.fevals)
        while not search.exhausted():
            jobs = search.ask(len(trials.rows), executor.parallelism)
            if not jobs:  # DEHB has nothing more to hand out within the budget
                break
            items = trials.items(jobs)

            def finished(i: int, res: dict, jobs=jobs, items=items) -> None:
                search.tell(jobs[i], res)
                trials.record(items[i], res)

            executor.map(trial_fn, items, on_result=finished, names=[f"trial {it['trial']}" for it in items])
        search.save()
        return _write_incumbent(config, out, trials, time.perf_counter() - t_start)


def _write_incumbent(config: TuneConfig, out: Path, trials: _Trials, wall: float) -> TuneResult:
    """incumbent.json and result.json of a finished search."""
    best = trials.best
    if best is None:
        raise ValueError("the tuning budget allowed no trial")
    preset = incumbent_preset(config, best)
    write_json(out / "incumbent.json", preset)
    write_json(out / "result.json", {"incumbent": best, "objective": config.objective, "trials": len(trials.rows),
                                     "fidelities": sorted({r["fidelity"] for r in trials.rows}),
                                     "wall_seconds": wall, "preset": "incumbent.json"})
    return TuneResult(incumbent=best, preset=preset, trials=trials.rows, out=out, wall_seconds=wall)


def run(config: TuneConfig, out: str | Path, *, progress: Progress | bool | None = None,
        executor=None) -> StudyResult:
    """The study contract (`studies.contract`): :func:`tune` with real trials, as a `StudyResult`.

    ``tables["trials"]`` holds the rows of trials.csv; the headline names the incumbent (its trial,
    fitness, fidelity and searched hyperparameters), the number of trials and the wall time. No
    figures and no summary.md: the preset ``incumbent.json`` is the product. ``progress`` as in
    :func:`tune` (``True`` prints on stderr, as ``hjbtk tune`` always has)."""
    return study_result(config, tune(config, out, executor=executor, progress=progress))


def study_result(config: TuneConfig, result: TuneResult) -> StudyResult:
    """A `TuneResult` as the study contract's `StudyResult` (see :func:`run`)."""
    inc = result.incumbent
    best_config = ", ".join(f"{n}={format_value(inc[n])}" for n in searched(config.critic, config.overrides))
    headline = {"best trial": inc["trial"], "best fitness": inc["fitness"], "objective": config.objective,
                "best fidelity": inc["fidelity"], "best config": best_config, "trials": len(result.trials),
                "wall seconds": result.wall_seconds}
    return StudyResult(study=STUDY, out=result.out, tables={"trials": result.trials}, headline=headline)


def _rank(row: dict) -> tuple:
    """Incumbent order: a trial that worked, at the largest fidelity, with the lowest fitness."""
    return (row["fitness"] < FAILED_FITNESS, row["fidelity"], -row["fitness"])


def incumbent_preset(config: TuneConfig, row: dict) -> dict:
    """The preset file's content for the trial ``row``: PPOConfig fields (see module docstring)."""
    ppo = config.base_config(**{n: row[n] for n in searched(config.critic, config.overrides)},
                             total_timesteps=config.budget_max)
    fields = ppo.to_dict()
    for name in _NOT_IN_PRESET:
        fields.pop(name)
    return fields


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
        if name in _TABLE2 and _TABLE2[name][0] != "categorical" and isinstance(value, str):
            raise ValueError(f"--set {name}: expected a number, got {text!r}")
        if isinstance(value, list):
            value = tuple(value)
        out[name] = value
    return out


__all__ = ["DEHB_PRIVATE", "TuneConfig", "TuneResult", "run", "study_result", "tune", "run_trial", "search_space",
           "searched", "incumbent_preset", "parse_overrides", "TUNABLE", "OBJECTIVES", "FAILED_FITNESS"]
