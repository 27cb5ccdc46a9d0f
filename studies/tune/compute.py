"""Hyperparameter tuning of PPO critics with DEHB, the paper's method (§6, appendix Table 2).

DEHB (Awad, Mallik & Hutter 2021) is differential evolution inside Hyperband: configurations are
first tried on a small *fidelity* and the best are promoted to larger ones (factor ``eta``). Here
the fidelity is the number of **environment steps per seed** of one training run, between
``budget_min`` and ``budget_max``.

Each trial is one `rl.train_loop.run_training` call (``num_seeds`` seeds vmapped, 1 by default;
every trial uses the same base seed, so trials differ only in their hyperparameters), run through
a `studies.runtime.executor` backend: in sequence in this process, or ``executor.parallelism`` at a time
on a Ray cluster. Its **fitness** (DEHB minimises) is

- ``objective="final"`` (default): − the final return, the mean over seeds of the mean return in
  the last 10 % of the run's steps;
- ``objective="auc"``: − the area under the return curve divided by the steps it spans (the mean
  return over training; it rewards learning fast as well as learning well).

Both are the statistics the locomotion study reports (`studies.runtime.rungrid.curve_statistics`). A
trial that diverged (non-finite numbers) or finished no episode scores ``FAILED_FITNESS``.

The search space is Table 2 of the paper (64 parallel environments): environment steps per update
∈ {8, 16, 32}, epochs per update ∈ range(5, 20), minibatch ∈ {256, 512}, learning rate
log-uniform in [1e-6, 5e-3], normalise advantage ∈ {True, False}, GAE λ ∈ [0.8, 0.9999], clip
range ∈ [0, 0.9], entropy coefficient ∈ [0, 0.3], value-loss weight ∈ [0, 1] and, for the β-critics
only, β ∈ [0, 1]. Any of them can be fixed (removed from the search) through ``overrides``, which
also set the PPOConfig fields that are not searched (e.g. ``num_envs``, ``noise``).

On the study contract (`studies.runtime.contract`): :class:`TuneConfig` (``TuneConfig.quick()``: a tiny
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
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from hjb_toolkit.io import write_csv, write_json
from rl.ppo import PPOConfig
from rl.train_loop import run_training
from studies.runtime import outdir
from studies.runtime.contract import Progress, Render, StudyResult, resolve_progress
from studies.runtime.executor import resolve_executor
from studies.runtime.rungrid import curve_statistics, read_table
from studies.tune.config import FAILED_FITNESS, OBJECTIVES, STUDY, TUNABLE, TuneConfig, parse_overrides, searched
from studies.tune.search import Search, python_value, require, search_space
from studies.tune.tables import TuneResult, incumbent_preset, rank, study_result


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
            hyper = {n: python_value(n, job["config"][n]) for n in names}
            fidelity = int(round(float(job["fidelity"])))
            ppo = self.config.base_config(**hyper, total_timesteps=fidelity)
            items.append({"trial": trial_id, "bracket": int(job["bracket_id"]), "fidelity": fidelity,
                          "hyper": hyper, "config": ppo.to_dict(), "objective": self.config.objective,
                          "out_dir": str(self.out / "trials" / f"{trial_id:04d}")})
        return items

    def resume(self, rows: list[dict]) -> None:
        """Take the rows of an interrupted run's trials.csv as finished trials; the folders of the
        trials it had started but not finished are removed (they run again, from the start)."""
        for row in rows:
            self.rows.append(row)
            if self.best is None or rank(row) > rank(self.best):
                self.best = row
        started = self.out / "trials"
        for folder in sorted(started.iterdir()) if started.is_dir() else ():
            if folder.is_dir() and folder.name.isdigit() and int(folder.name) >= len(rows):
                shutil.rmtree(folder)

    def record(self, item: dict, res: dict) -> None:
        """Add the trial's row, rewrite trials.csv, update the incumbent and say so."""
        row = {"trial": item["trial"], "bracket": item["bracket"], "fidelity": item["fidelity"],
               "steps": res.get("steps"), "fitness": float(res["fitness"]),
               "final_return": res.get("final_return"), "auc": res.get("auc"),
               "seconds": res.get("seconds"), "compile_seconds": res.get("compile_seconds"),
               "diverged": res.get("diverged") or "", **item["hyper"]}
        self.rows.append(row)
        write_csv(self.out / "trials.csv", self.rows)
        if self.best is None or rank(row) > rank(self.best):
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
        out: output folder: new, empty, or an earlier run of the same settings, which resumes: its
            recorded trials (trials.csv) are asked and told to a new DEHB again, in order (DEHB is
            seeded: the same jobs come back when the trials ran one at a time), the trials that had
            not finished run again, and the search goes on within the same budget.
        executor: a `studies.runtime.executor.Executor` (default: a local one); trials run
            ``executor.parallelism`` at a time, DEHB answering each batch before the next.
        trial_fn: the task function ``item -> {"fitness", ...}`` (default `run_trial`; tests pass a
            cheap synthetic one). Must be module-level for Ray.
        progress: one line per finished trial: True prints it on stderr, False/None is silent, a
            callable (`studies.runtime.contract.Progress`) receives it.

    Raises:
        ValueError: ``out`` holds another study or a tuning run of other settings, or trials that
            do not replay (a run with several trials at a time).
    """
    t_start = time.perf_counter()
    out = Path(out)
    cs = search_space(config.critic, config.overrides, seed=config.seed)
    require("dehb")  # before anything is written
    executor = resolve_executor(executor)
    log = _stderr if progress is True else resolve_progress(progress)
    names = searched(config.critic, config.overrides)
    settings = {**config.to_dict(), "searched": list(names), "executor": executor.describe()}
    with outdir.claim(out, STUDY, settings) as out:
        search = Search(cs, config, out / "dehb")
        trials = _Trials(config, out, log, search.fevals)
        earlier = read_table(out / "trials.csv") if (out / "trials.csv").is_file() else []
        if earlier:
            search.replay(earlier, names)
            trials.resume(earlier)
            log(f"[tune {config.env}/{config.critic}] {len(earlier)} trials finished earlier in {out}, replayed")
        while jobs := search.ask(len(trials.rows), executor.parallelism):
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
        executor=None, render: Render | None = None) -> StudyResult:
    """The study contract (`studies.runtime.contract`): :func:`tune` with real trials, as a `StudyResult`.

    ``tables["trials"]`` holds the rows of trials.csv; the headline names the incumbent (its trial,
    fitness, fidelity and searched hyperparameters), the number of trials and the wall time; the
    preset ``incumbent.json`` is the product. ``progress`` as the contract takes it (``True``
    prints on stdout; ``hjbtk tune`` prints on stderr). ``render(tables, out, config, seconds=)``
    (`studies.tune.render.render`, passed in by `studies.tune.run`) writes summary.md; None: none."""
    result = study_result(config, tune(config, out, executor=executor, progress=resolve_progress(progress)))
    if render is None:
        return result
    figures = render(result.tables, result.out, config, seconds=result.headline["wall seconds"])
    return dataclasses.replace(result, figures=figures, summary=result.out / "summary.md")


__all__ = ["TuneConfig", "TuneResult", "run", "study_result", "tune", "run_trial", "search_space",
           "searched", "incumbent_preset", "parse_overrides", "TUNABLE", "OBJECTIVES", "FAILED_FITNESS"]
