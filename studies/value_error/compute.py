"""Study: how close do model-free critics get to the exact V^π, and which of them are unbiased?

Every registered critic loss can be swept (rl.losses.LOSSES; the default: TD, naive-dTD, dTD,
β-dTD, the unbiased iv-dTD and ds-dTD, the oracle-dTD diagnostic and β-iv-dTD). For each problem
the learned value (rl.evaluation.fit_grid, Algorithm 1) is compared with the exact value by
hjb_toolkit.errors (the one error module):

- ``relative``: ‖V_θ − V^π‖/‖V^π‖;
- ``centred``: the error of the shape, each function's own mean removed, over the centred norm
  ‖V^π − mean V^π‖ under the same weights (a flat V_θ scores 1; dTD cannot learn the level);
- ``h1``: ‖∇V_θ − ∇V^π‖/‖∇V^π‖ (dTD claims to learn ∇V);

each on the uniform evaluation grid (suffix ``_grid``) and weighted by the training-state
distribution (``_train``: a sample of the states the fit was trained on, restricted to where the
exact value is valid). Exact values:

- linear-quadratic problems (``spec.lq`` present): the whole-space closed form sᵀPs + c (∇ = 2Ps),
  compared on the INNER HALF of the box, where the reflecting walls do not matter (DESIGN.md §3);
- other problems: the P2 FEM solution on the box (pde_solvers.solve_fem), its gradient by central
  differences well inside each element.

Both come from :func:`pde_solvers.reference.exact_reference` (an
:class:`~pde_solvers.reference.ExactReference`; :data:`Reference` here is that class).

Sweeps (each at the reference values of the others): Δt (10⁻¹ … 10⁻³), noise level c (D → c²D),
β of β-dTD, and the number of transitions (paths). Every row reports its number of transitions:
the dTD family's gradient signal-to-noise ratio per sample falls like Δt (against √Δt for TD),
so compare losses at equal counts. Every cell is ``seeds`` independent seeds, vmapped in one
jitted program; errors are summarised by their geometric mean with a 95 % t-interval computed on
the log scale (so it stays positive). Seed k of every loss is fitted from PRNGKey(k) (same initial
states, transitions, network initialisation and minibatches), so dTD-vs-TD comparisons are paired:
ratios of geometric means with paired log-ratio intervals, Holm-corrected over the summary's family
(:func:`studies.value_error.tables.td_comparisons`, studies.runtime.stats).

Measured against predicted (issue 11, item 4): every cell is also PREDICTED by the exact
expected-dynamics analyser (:func:`rl.expected.analyse`): the fixed point of the same loss's
expected semi-gradient (same β, Δt and noise level, the options fit_value passes it) with
polynomial features, ν = the states fit_value trains on (seed 0, thinned), and infinite samples.
Its fixed point V_θ* is measured exactly as a fit is (:func:`value_metrics`, the same exact value,
grid and training weighting), so predicted and measured numbers differ only by what differs
between the two learners: a network instead of a linear class, finite samples and a finite
optimisation. :func:`disagreement` says by how much (measured/predicted, and whether the
prediction lies inside the measured 95 % interval). The comparison is a step of this study, not a
separate one reading two CSVs, because only here are the cell's exact value, metric and ν at hand:
a comparison rebuilt from files could silently compare different references. The analyser is
cheap next to the fits (one compilation per loss).

Computation is here; figures and summary.md are drawn from the tables alone by
:mod:`studies.value_error.render`. Measured numbers are in docs/results/value-error/ and the README.

Outputs in ``out``: config.json, results.csv (one row per seed), summary.csv (one row per cell),
values.csv (the value figure's curves: the exact V and each loss's seed-0 fit at the reference cell),
figures (PNG + PDF) error_vs_dt_<problem> (relative and H¹ side by side, log-log),
error_vs_noise_<problem>, error_vs_beta_<problem>, error_vs_samples_<problem>, value_<problem>, and
summary.md (tables and the findings); with ``predict``: predicted.csv (one row per distinct
problem × loss × β × Δt × noise: the analyser's rate, largest stable step, null space and the
errors of its fixed point), comparison.csv (one row per cell and metric: predicted, measured with
its interval, ratio, verdict), predicted_vs_dt_<problem> (measured points with intervals over the
predicted lines) and a "Measured against predicted" section of summary.md.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from hjb_toolkit import io, problems
from pde_solvers.reference import ExactReference
from rl.evaluation import Cell, FitConfig, fit_grid
from studies.runtime import outdir
from studies.runtime.contract import Progress, Render, StudyResult, resolve_progress
from studies.runtime.executor import Executor, resolve_executor
from studies.runtime.figures import value_points
from studies.runtime.values import COLUMNS, Reference, reference, value_metrics, with_noise
from studies.value_error.config import (AGREEMENT_VERDICTS, PREDICTION_SETTINGS, STUDY, SWEEPS, TABLES, TIMING_COLUMNS, ValueErrorConfig,
                                        beta_of, cell_key, preflight)
from studies.value_error.predicted import predict, predict_cells, predicted_degree
from studies.value_error.tables import compare, disagreement, headline, label, summarise, value_table


# ----------------------------------------------------------------------------- the cells


def _cells(config: ValueErrorConfig) -> list[dict]:
    """Every (problem, sweep, loss, β, Δt, noise, n_paths) cell, in sweep order (a setting shared by
    two sweeps is a cell of each)."""
    cells = []
    for prob in config.problems:
        base = dict(problem=prob, dt=config.dt, noise=1.0, n_paths=config.fit.n_paths)
        if "dt" in config.sweeps:
            cells += [dict(base, sweep="dt", loss=l, beta=beta_of(config, l), dt=d)
                      for d in config.dts for l in config.losses]
        if "noise" in config.sweeps:
            cells += [dict(base, sweep="noise", loss=l, beta=beta_of(config, l), noise=c)
                      for c in config.noise_levels for l in config.losses]
        if "beta" in config.sweeps:
            cells += [dict(base, sweep="beta", loss="beta-dtd", beta=b) for b in config.betas]
        if "samples" in config.sweeps:
            cells += [dict(base, sweep="samples", loss=l, beta=beta_of(config, l), n_paths=n)
                      for n in config.n_paths_sweep for l in config.losses]
    return cells


def _groups(cells: list[dict]) -> dict[tuple, list[tuple]]:
    """(problem, loss, β) → its distinct settings: one compiled, vmapped program each."""
    groups: dict[tuple, list[tuple]] = {}
    for key in dict.fromkeys(cell_key(c) for c in cells):
        groups.setdefault(key[:3], []).append(key)
    return groups


@functools.lru_cache(maxsize=8)
def _reference(problem: str, noise: float, cells: int, grid_points: int) -> ExactReference:
    """:func:`studies.runtime.values.reference` of a registered problem, once per process (the study
    and, on a local executor, its groups share it; a Ray worker builds its own)."""
    return reference(problems.spec(problem), noise, cells, grid_points)


def _references(config: ValueErrorConfig, cells: list[dict]) -> dict[tuple, ExactReference]:
    """(problem, noise) → its exact reference, for every problem and noise level of ``cells``."""
    pairs = dict.fromkeys((c["problem"], c["noise"]) for c in cells)
    return {(p, c): _reference(p, c, config.fem_cells, config.grid_points) for p, c in pairs}


# ----------------------------------------------------------------------------- the study

def run(config: ValueErrorConfig, out: str | Path, *, progress: Progress | bool | None = None,
        executor=None, render: Render | None = None) -> StudyResult:
    """Run the study into ``out``; returns the tables, figures and headline.

    The unit of work is a (problem, loss, β) group of cells, fitted in one vmapped program; each
    group's rows (and the seed-0 learned value that the value figure draws, tabulated on the
    figure's points) are recorded in ``out/cells`` as it finishes (:class:`studies.runtime.outdir.Cells`).
    A rerun with the same settings skips finished groups and writes the same tables; a folder of
    another grid is refused (studies.runtime.outdir). The groups run
    through ``executor`` (a `studies.runtime.executor.Executor`; None: local, one after another, each
    group already vmapping its seeds); local and Ray give the same tables.
    ``render(tables, out, config, seconds=)`` (`studies.value_error.render.render`, passed in by
    `studies.value_error.run`: compute never imports render) draws the figures and summary.md; None:
    tables only.
    """
    log = resolve_progress(progress)
    preflight(config)  # memory, before the folder is claimed: a refused run changes nothing in it
    ex = resolve_executor(executor)
    with outdir.claim(out, STUDY, asdict(config), free=PREDICTION_SETTINGS) as folder:
        return _run(config, folder, log, ex, render)


def _run(config: ValueErrorConfig, out: Path, log: Progress, executor: Executor, render: Render | None = None
         ) -> StudyResult:
    t_start = time.perf_counter()
    cells = _cells(config)
    refs = _references(config, cells)
    rows, curves = _fit_all(config, out, cells, log, executor)
    tables = {"results": rows, "summary": summarise(cells, rows), "values": value_table(config, refs, curves)}
    if config.predict:
        tables["predicted"] = predict_cells(config, cells, refs, log)
        tables["comparison"] = compare(tables["summary"], tables["predicted"])
    for name, table in tables.items():
        io.write_csv(out / f"{name}.csv", table)
    figures = render(tables, out, config, seconds=time.perf_counter() - t_start) if render else []
    return StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                       summary=out / "summary.md" if render else None)


def _fit_all(config: ValueErrorConfig, out: Path, cells: list[dict], log: Progress, executor: Executor
             ) -> tuple[list[dict], dict[tuple, tuple]]:
    """Fit (or read back) every group, the unfinished ones through ``executor`` (one task each,
    recorded in ``out/cells`` as it finishes): the per-seed rows in group order, and {reference key:
    (points, seed-0 values)} of the reference cells for the value figure."""
    groups = _groups(cells)
    done = outdir.Cells(out)
    finished = sum(g in done for g in groups)
    if finished:
        log(f"value-error: {finished} of {len(groups)} groups already finished in {out}, skipped")
    seeds = list(range(config.seeds))
    max_paths = max((config.fit.n_paths, *config.n_paths_sweep))
    fc = replace(config.fit, n_paths=max_paths, log_every=min(config.fit.log_every, config.fit.n_updates))
    order = list(groups)
    records = {group: done.read(group) for group in order if group in done}
    todo = [group for group in order if group not in records]
    tasks = [{"config": config, "group": group, "keys": groups[group], "seeds": seeds, "fit": fc} for group in todo]

    def finished_group(i: int, record: dict) -> None:
        group = todo[i]
        done.write_object(group, record)
        records[group] = record
        prob, loss, beta = group
        log(f"[{order.index(group) + 1}/{len(groups)}] {prob} {loss}{'' if beta is None else f' β={beta:g}'}: "
            f"{len(groups[group])} settings × {len(seeds)} seeds in {record['seconds']:.1f} s")

    if tasks:
        executor.map(fit_group_task, tasks, on_result=finished_group,
                     names=[f"{g[0]} {g[1]}{'' if g[2] is None else f' β={g[2]:g}'}" for g in todo])
    rows, curves = [], {}
    for group in order:
        rows += records[group]["rows"]
        curves.update(records[group]["values"])
    return rows, curves


def fit_group_task(task: dict) -> dict:
    """One (problem, loss, β) group as an executor task (module-level, picklable): :func:`_fit_group`
    with the exact references of its settings."""
    config, (prob, loss, beta), keys = task["config"], task["group"], task["keys"]
    refs = {(prob, k[4]): _reference(prob, k[4], config.fem_cells, config.grid_points) for k in keys}
    return _fit_group(config, prob, loss, beta, keys, refs, task["seeds"], task["fit"])


def _fit_group(config: ValueErrorConfig, prob: str, loss: str, beta, keys: list[tuple], refs: dict, seeds: list[int],
               fc: FitConfig) -> dict:
    """Fit one (problem, loss, β) group: {"rows": per-seed rows, "values": {reference key: (points,
    seed-0 values)} for the value figure, "seconds"}."""
    problem = refs[(prob, keys[0][4])].problem
    grid = [Cell(dt=k[3], noise=k[4], n_paths=k[5]) for k in keys]
    t0 = time.perf_counter()
    results = fit_grid(problem, loss, grid, beta=beta, seeds=seeds, config=fc)
    seconds = time.perf_counter() - t0
    rows, values = [], {}
    for key, res in zip(keys, results):
        ref = refs[(prob, key[4])]
        for r in res:
            rows.append(dict(problem=prob, loss=loss, beta=beta if beta is not None else "", dt=key[3],
                             noise=key[4], n_paths=key[5], n_transitions=key[5] * config.fit.n_steps, seed=r.seed,
                             **value_metrics(r, ref), final_loss=float(r.history["loss"][-1]),
                             seconds_per_fit=seconds / (len(keys) * len(seeds)), exact=ref.method))
        if key == (prob, loss, beta, config.dt, 1.0, config.fit.n_paths):
            points = value_points(ref.region)
            values[key] = (points, np.asarray(res[0].value(points), np.float64))
    return {"rows": rows, "values": values, "seconds": seconds}


__all__ = ["AGREEMENT_VERDICTS", "COLUMNS", "Reference", "STUDY", "SWEEPS", "TABLES", "TIMING_COLUMNS",
           "ValueErrorConfig", "compare", "disagreement", "headline", "label", "predict",
           "predict_cells", "predicted_degree", "reference", "run", "summarise", "value_metrics",
           "value_table", "with_noise"]
