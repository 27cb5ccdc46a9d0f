"""One run grid for the PPO studies (`studies.control`, `studies.locomotion`).

A study builds a list of *runs* (any frozen record with a ``key``: problem/env × noise/Δt ×
critic × …); each run trains all its seeds (vmapped) in one call of a module-level worker, in
``OUT/runs/<key>/``, and writes ``run.json`` there last, which marks it finished. :func:`run_grid`

- refuses a wrong folder before starting an executor (`studies.runtime.outdir.check`), then claims it
  (`studies.runtime.outdir.claim`: ``config.json``, the lock, the resume rules);
- skips the finished runs (their ``run.json`` is read back), reports the grid and each run as it
  finishes through a `studies.runtime.contract.Progress`;
- dispatches the others to the executor it is given (`studies.runtime.executor`: local or Ray);
- calls the study's ``finish(out, done)`` inside the claim (tables, figures, summary).

:func:`read_seed_curves` is the one reader of a run's per-seed curves (the trainer's
``returns_seed<k>.csv``, one column per recorded quantity), :func:`read_long_curves` the one for a
long table with a ``seed`` and an ``x`` column (the model-based learner's ``learned.csv``).
:func:`curve_statistics` is the one reduction of a training curve to per-seed final return and AUC
(the final values: the last :data:`FINAL_FRACTION` of the steps), shared by locomotion, control and
tune.
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from hjb_toolkit.io import read_json
from studies.runtime import outdir
from studies.runtime.contract import Progress, format_value, parse_cell, resolve_progress
from studies.runtime.executor import Executor, LocalExecutor, resolve_executor
from studies.runtime.stats import mean_interval

MARKER = "run.json"
"""The file a finished run leaves in its folder (written last)."""


def run_dir(out: str | Path, run) -> Path:
    """``OUT/runs/<run.key>``: the folder of one run."""
    return Path(out) / "runs" / run.key


def split_finished(out: str | Path, runs: Sequence) -> tuple[list, dict[str, dict]]:
    """(the runs still to do, {key: run.json} of the finished ones), in grid order."""
    todo, done = [], {}
    for run in runs:
        marker = run_dir(out, run) / MARKER
        if marker.exists():
            done[run.key] = read_json(marker)
        else:
            todo.append(run)
    return todo, done


@dataclass(frozen=True)
class Grid:
    """What :func:`run_grid` needs of a study.

    Fields:
      study: the study's name (``config.json``'s ``study``).
      settings: the JSON-able settings a rerun into the same folder must repeat.
      runs: the runs, in grid order (each with a ``key``).
      task: (run, its folder, whether the worker prints its own progress) → the worker's task dict.
      worker: the module-level function that trains one run and returns its ``run.json``.
      detail: what each run is (e.g. "5 seeds × 200000 steps"), in the first progress line.
      report: a finished run's summary → what its progress line says (before the wall time).
      names: pass the run keys to the executor as task names.
      preflight: a run → None, or raises (a `studies.runtime.resources.ResourceError`) for a run the machine
        cannot hold; called for every run still to do, before anything is written or started.
    """

    study: str
    settings: dict
    runs: Sequence
    task: Callable[[Any, Path, bool], dict]
    worker: Callable[[dict], dict]
    detail: str
    report: Callable[[dict], str]
    names: bool = False
    preflight: Callable[[Any], None] | None = None


def run_grid(grid: Grid, out: str | Path, finish: Callable[[Path, dict], Any], *,
             progress: Progress | bool | None = None, executor: Executor | None = None):
    """Run (or resume) ``grid`` into ``out`` and return ``finish(out, done)`` (module doc); ``executor``
    as `studies.runtime.executor.resolve_executor` takes it (None: local)."""
    log = resolve_progress(progress)
    ex = resolve_executor(executor)
    outdir.check(out, grid.study, grid.settings)  # refuse a wrong folder before anything is written
    for run in split_finished(out, grid.runs)[0] if grid.preflight is not None else ():
        grid.preflight(run)  # the runs still to do (a finished grid renders again whatever today's checks)
    with outdir.claim(out, grid.study, grid.settings) as out:
        todo, done = split_finished(out, grid.runs)
        log(f"{grid.study}: {len(grid.runs)} runs, {len(done)} already finished, {len(todo)} to run "
            f"({grid.detail}, executor={ex.kind})")
        verbose = progress not in (None, False) and isinstance(ex, LocalExecutor)
        tasks = [grid.task(run, run_dir(out, run), verbose) for run in todo]

        def finished(i: int, summary: dict) -> None:
            done[todo[i].key] = summary
            log(f"  [{len(done)}/{len(grid.runs)}] {todo[i].key}: {grid.report(summary)} "
                f"({summary['wall_seconds']:.0f} s)")

        if tasks:
            names = {"names": [r.key for r in todo]} if grid.names else {}
            ex.map(grid.worker, tasks, on_result=finished, **names)
        return finish(out, done)


# ----------------------------------------------------------------------------- per-seed curves

def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{str(path)!r} holds no rows")
    return rows


def seed_files(d: str | Path, prefix: str = "returns_seed") -> list[Path]:
    """A run folder's ``<prefix><k>.csv`` files, by seed k."""
    return sorted(Path(d).glob(f"{prefix}*.csv"), key=lambda p: int(p.stem.removeprefix(prefix)))


def read_seed_curves(d: str | Path, prefix: str = "returns_seed") -> dict[str, np.ndarray]:
    """{"x": (P,), column: (seeds, P)} of every column of a run's ``<prefix><k>.csv`` files (float64;
    the x of seed 0)."""
    files = seed_files(d, prefix)
    if not files:
        raise ValueError(f"no {prefix}*.csv in {str(d)!r}")
    columns = []
    for f in files:
        rows = _rows(f)
        columns.append({k: np.asarray([float(r[k]) for r in rows], dtype=float) for k in rows[0]})
    out = {"x": columns[0]["x"]}
    for name in columns[0]:
        if name != "x":
            out[name] = np.stack([c[name] for c in columns])
    return out


def read_long_curves(path: str | Path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """{"x": (B,), column: (seeds, B)} of a long table with ``seed`` and ``x`` columns (one row per
    seed and x; seeds and x sorted)."""
    rows = _rows(Path(path))
    seeds = sorted({int(r["seed"]) for r in rows})
    xs = sorted({int(r["x"]) for r in rows})
    at: dict[tuple[int, int], dict] = {}
    for r in rows:
        at.setdefault((int(r["seed"]), int(r["x"])), r)  # the first row of a (seed, x)
    out = {"x": np.asarray(xs, float)}
    for c in columns:
        out[c] = np.array([[float(at[(k, x)][c]) for x in xs] for k in seeds])
    return out


# ----------------------------------------------------------------------------- shared by the renders

def parse(value: str):
    """A CSV cell back as the value written (`studies.runtime.contract.parse_cell`; an empty cell stays '')."""
    return parse_cell(value, empty="")


def read_table(path: str | Path) -> list[dict]:
    """The rows of a CSV table written by `hjb_toolkit.io.write_csv`, values parsed (:func:`parse`)."""
    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def interval_text(iv, digits: int = 3) -> str:
    """A `studies.runtime.stats.Interval` as ``mean ± half-width`` (``mean (n=1)`` for one value)."""
    if iv.n < 2:
        return f"{format_value(iv.mean, digits)} (n={iv.n})"
    return f"{format_value(iv.mean, digits)} ± {format_value(iv.half_width, digits)}"


def mean_text(values, digits: int = 3) -> str:
    """The Student-t mean ± half-width of ``values`` (one per seed)."""
    return interval_text(mean_interval(np.asarray(values, float)), digits)


__all__ = ["Grid", "MARKER", "interval_text", "mean_text", "parse", "read_long_curves", "read_seed_curves",
           "read_table", "run_dir", "run_grid", "seed_files", "split_finished"]


FINAL_FRACTION = 0.1
"""The share of a run's steps its final values are averaged over (the last 10 %)."""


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
