"""The paper's Figure-1 grid: environment × process noise × critic × seeds, with ablations.

Every *run* of the grid is one call of :func:`rl.train_loop.run_training` (its seeds vmapped in one
process) writing into ``OUT/runs/<run key>/``; a finished run leaves ``run.json`` and is skipped
when the study is run again, and an unfinished one resumes from its last checkpoint, so a killed
grid continues where it stopped. The runs go through :mod:`studies.runtime.executor` (local by default, or a
Ray cluster).

Outputs in ``OUT`` (:func:`run`, the study contract of `studies.runtime.contract`, through the shared run grid
`studies.runtime.rungrid`): ``config.json``; per run ``runs/<key>/returns.csv`` (``x, mean, std,
n_seeds``, as in the paper's figure) with the trainer's files beside it; the tables of
:func:`make_tables`: ``runs.csv`` (one tidy row per run and seed: final return and area under the
curve), ``aggregates.csv`` and ``power.csv`` (rliable estimators, seeds for power), ``curves.csv``
(every run's ``returns.csv``), ``run_info.csv`` (throughput, wall time, the divergence message if a run diverged) and, with the critic-accuracy check,
``critic_accuracy.csv`` and ``accuracy_curves.csv``; drawn from them by `studies.locomotion.render`:
``figure1.png``/``.pdf`` laid out as the paper's Figure 1 (rows: environments, columns: noise
levels, mean ± std bands, one colour per critic), ``ablation_<name>.png``/``.pdf`` for each
ablation, ``performance_profiles`` and ``summary.md``.

Summary statistics, per run and over seeds (95 % Student-t intervals, :mod:`studies.runtime.stats`):

- *final return*: the mean episodic return over the last 10 % of the run's environment steps
  (a single last point is too noisy to compare critics);
- *AUC*: the area under the return curve divided by the steps it spans, i.e. the mean return over
  training — it rewards learning fast, which is what the paper claims for β-dTD;
- *β-dTD − TD*: the paired t interval of the per-seed differences (seed k of every run of the grid
  shares seed k's keys: the same ``--seed``), Bonferroni-corrected over each summary table's family
  with Holm-adjusted p-values (`studies.locomotion.render`).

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
from pathlib import Path

import numpy as np

from hjb_toolkit.io import write_csv, write_json
from rl import train_loop
from rl.critic_accuracy import CriticAccuracyConfig
from rl.eval_episodes import EvalConfig
from rl.presets import from_preset
from studies.locomotion.accuracy import accuracy_curve_rows, accuracy_rows, seed_accuracy
from studies.locomotion.config import OPTIONAL_TABLES, STUDY, LocomotionConfig, Run
from studies.locomotion.tables import aggregate_rows, headline, power_rows, run_fields
from studies.runtime import resources, rungrid
from studies.runtime.chunk_hooks import make_hook
from studies.runtime.contract import Progress, Render, StudyResult
from studies.runtime.rungrid import curve_statistics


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


# ----------------------------------------------------------------------------- the grid

def _task(config: LocomotionConfig, run: Run, d: Path, verbose: bool) -> dict:
    return {**dataclasses.asdict(run), "dir": str(d), **config.shared(),
            "overrides": [tuple(kv) for kv in config.overrides], "progress": verbose}


def grid(config: LocomotionConfig) -> rungrid.Grid:
    """The study's run grid (`studies.runtime.rungrid`)."""
    return rungrid.Grid(study=STUDY, settings=config.to_dict(), runs=config.runs(),
                        task=lambda run, d, verbose: _task(config, run, d, verbose), worker=train_run,
                        detail=f"{config.seeds} seeds × {config.steps} steps each",
                        report=lambda s: f"final return {rungrid.mean_text(s['final_return'])}",
                        preflight=lambda run: check_run(config, run))


def check_run(config: LocomotionConfig, run: Run) -> None:
    """Before the grid writes or starts anything, refuse a run whose seeds would not fit in memory
    (`studies.runtime.resources.ResourceError`, naming --seeds), and checks that some run would never make:
    the critics' presets differ in chunk size, so "every K chunks" can exceed one critic's chunks
    (ant at 250k steps: TD has 49 chunks, β-dTD 13) and leave that critic without a single check."""
    cfg = run_config(_task(config, run, Path("."), False))
    resources.check_ppo(cfg, envs_flag=False, what=run.key)
    for flag, every in (("--critic-accuracy-every", config.critic_accuracy_every), ("--eval-every", config.eval_every)):
        if every > cfg.num_chunks:
            raise ValueError(f"{flag} {every} exceeds the {cfg.num_chunks} chunks of {run.key} "
                             f"({cfg.steps_per_chunk} steps each): that run would never be checked; "
                             f"use {flag} <= {cfg.num_chunks} (0: off)")


def run(config: LocomotionConfig, out: str | Path, *, progress: Progress | bool | None = None, executor=None,
        render: Render | None = None) -> StudyResult:
    """Run (or resume) the grid into ``out`` (``executor``: a `studies.runtime.executor.Executor`, e.g.
    ``make_executor("ray", address=...)``; None: local) and write its tables; ``render(tables, out, config)`` (the
    study's `studies.locomotion.render.render`, passed in by `studies.locomotion.run`: compute never
    imports render) draws the figures and summary.md. None: tables only."""
    g = grid(config)

    def finish(out: Path, done: dict) -> StudyResult:
        tables = make_tables(out, g.runs, {key: with_curve_statistics(out, summary) for key, summary in done.items()})
        for name, rows in tables.items():
            if rows or name not in OPTIONAL_TABLES:
                write_csv(out / f"{name}.csv", rows)
        figures = render(tables, out, config) if render is not None else []
        return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                           summary=out / "summary.md" if render is not None else None)

    return rungrid.run_grid(g, out, finish, progress=progress, executor=executor)


def with_curve_statistics(out: Path, summary: dict) -> dict:
    """A run's summary with its final return, AUC and critic-accuracy fields computed again from its
    per-seed curves by today's :func:`curve_statistics` and :func:`seed_accuracy` (run.json keeps
    those of the code that trained it: before 2026-12-18 a curve that began with NaN, halfcheetah's,
    had a NaN AUC; before issue 28 there was no error beyond noise)."""
    d = rungrid.run_dir(out, Run(**summary["run"]))
    final, auc = curve_statistics(*read_seed_curves(d))
    return {**summary, "final_return": final.tolist(), "auc": auc.tolist(), **seed_accuracy(d)}


def curve_rows(out: Path, run: Run) -> list[dict]:
    """``curves.csv`` rows of one run: its ``returns.csv`` (x, mean, std, n_seeds over seeds)."""
    rows = rungrid.read_table(rungrid.run_dir(out, run) / "returns.csv")
    return [{**run_fields(run), "x": r["x"], "mean": float(r["mean"]), "std": float(r["std"]), "n_seeds": r["n_seeds"]}
            for r in rows]


def make_tables(out: Path, runs: list[Run], done: dict) -> dict[str, list[dict]]:
    """The study's tables from its finished run folders (each written as ``<name>.csv``)."""
    main = [c for c in runs if c.is_paper] or runs
    tables = {"runs": [{**run_fields(run), "seed": i, "final_return": f, "auc": a} for run in runs
                       for i, (f, a) in enumerate(zip(done[run.key]["final_return"], done[run.key]["auc"]))],
              "aggregates": aggregate_rows(runs, done), "power": power_rows(runs, done),
              "critic_accuracy": accuracy_rows(main, done),
              "curves": [row for run in runs for row in curve_rows(out, run)],
              "accuracy_curves": accuracy_curve_rows(out, main),
              "run_info": [{**run_fields(run), "seeds": done[run.key]["seeds"],
                            "steps_per_second": done[run.key].get("steps_per_second", float("nan")),
                            "wall_seconds": done[run.key].get("wall_seconds", float("nan")),
                            "diverged": done[run.key].get("diverged") or ""} for run in runs]}
    return tables


__all__ = ["check_run", "curve_rows", "grid", "make_tables", "read_seed_curves", "run", "run_config", "train_run",
           "with_curve_statistics"]
