"""Study: the paper's exponential-convergence bound against the discretised operator, and what
each critic loss's expected dynamics do (issues 3 and 11).

Part 1, the idealised dynamics ∂V/∂t = TV − V. For every registry problem and a sweep of discount
rates γ (including values where the paper's condition γ > b²/α fails), on a P1/Q1 finite-element
mesh (:mod:`pde_solvers.rates`):

- the paper's λ = c/γ and the L² estimate (γ − b²/α)/γ;
- ω, the numerical abscissa (worst-case instantaneous L²(M) rate). The paper's bound has
  prefactor 1 and holds for all t, so it is judged against ω: a **verdict** per row — *bound
  holds* (λ ≤ ω), *bound fails* (λ > ω), *condition fails* (γ ≤ b²/α: the paper claims nothing)
  — and the **tightness** ω/λ;
- the **worst-case decay curve** sup_{e(0)} ‖e(t)‖/‖e(0)‖ = ‖exp(−tA)‖_M on a small mesh, plotted
  against e^{−λt} (figure ``worst_case``); its peak > 1 shows an error that really grows;
- the asymptotic rate (spectral abscissa), labelled **structural**: by construction the constant
  mode decays at exactly rate 1 (L1 = 0 under Neumann; K1 = γM1), so measuring it checks the
  discretisation, not the paper; the **shape rate**, the second eigenvalue, is the rate of every
  error without a component along that mode;
- the empirical decay rate of ‖V(t) − V^π‖_M from V(0) = 0, and the largest stable step η of the
  discrete iteration V ← V + η(TV − V) on the row's mesh (:func:`pde_solvers.rates.step_bound_from_matrices`).

Each problem is assembled once and its coercivity constants computed once: B depends on γ only
through γ∫Vv, so K at another γ is K + (γ − γ₀)M exactly, and α, b do not depend on γ.

Part 2, per-algorithm dynamics (:mod:`studies.convergence.dynamics`, :mod:`rl.expected`): every registered
critic loss × Δt, the exact expected semi-gradient's rate, largest stable step and fixed-point bias.

:func:`run` follows the study contract (:mod:`studies.runtime.contract`). Its tables, written as CSV in
``out``: ``rates`` (one row per problem × γ, with ``verdict``, ``tightness``, ``structural_rate``,
``shape_rate``, ``worst_*``, ``eta_max_iteration``), ``trajectories``, ``worst_case`` (problem, γ, t,
worst case, e^{−λt}, e^{−ωt}) and ``dynamics`` (one row per problem × loss × Δt); besides them
``config.json``, ``cells/`` (one file per finished problem × γ cell and one for the dynamics sweep:
a rerun resumes) and, from the tables alone (:mod:`studies.convergence.render`), ``summary.md`` and
the figures (PNG + PDF) ``error_<problem>``, ``rates_vs_gamma``, ``worst_case``, ``dynamics_<problem>``.
Timings and measured results are not quoted in this module: they are in the output folder (summary.md) and,
where recorded, under docs/results/.
"""

from __future__ import annotations

import dataclasses
import platform
import time
from pathlib import Path

import numpy as np

from hjb_toolkit import problems, theory
from hjb_toolkit.io import write_csv
from pde_solvers.fem import assemble_fem
from pde_solvers.rates import convergence_rates, step_bound_from_matrices, symmetric_spectrum, worst_case_decay
from studies.convergence import dynamics
from studies.convergence.config import FULL_DISCOUNT_RATES, QUICK_DISCOUNT_RATES, STUDY, TABLES, ConvergenceStudyConfig
from studies.convergence.tables import WorstCase, co_dim, headline, make_tables
from studies.runtime import outdir
from studies.runtime.contract import Progress, Render, StudyResult, resolve_progress
from studies.runtime.executor import Executor, resolve_executor


def worst_case(system, problem, discount_rate: float, paper_rate: float, condition_holds: bool, cells: int,
               times: np.ndarray) -> WorstCase:
    """:class:`WorstCase` from a small mesh's ``system`` (assembled at the problem's own γ)."""
    K = system.K + (discount_rate - problem.discount_rate) * system.M
    curve = worst_case_decay(K, system.M, discount_rate, times)
    omega = float(symmetric_spectrum(K, system.M, discount_rate, n_eigs=1)[0])
    excess = float(np.max(curve * np.exp(paper_rate * times))) if condition_holds else float("nan")
    return WorstCase(cells=cells, dofs=int(system.dofs), times=times, curve=curve, numerical_abscissa=omega,
                     excess=excess)


# ---------------------------------------------------------------------------------------------
# The study


def run(config: ConvergenceStudyConfig, out: str | Path, *, progress: Progress | bool | None = None,
        executor=None, render: Render | None = None) -> StudyResult:
    """Run the study into ``out``; returns its tables, figures and headline.

    Each problem × γ cell (and the dynamics sweep, as one cell) is recorded in ``out/cells`` as it
    finishes (:class:`studies.runtime.outdir.Cells`); a rerun with the same settings skips the finished
    cells and writes the same tables; another grid into the same folder is refused. The cells run
    through ``executor`` (a `studies.runtime.executor.Executor`; None: local, one after another): one
    task per problem and one for the dynamics sweep; local and Ray give the same tables. ``render(tables, out,
    config=, seconds=)`` (`studies.convergence.render.render`, passed in by `studies.convergence.run`:
    compute never imports render) draws the figures and summary.md; None: tables only.
    """
    return _run(config, out, resolve_progress(progress), render, executor)[0]


def _run(config: ConvergenceStudyConfig, out, log: Progress, render: Render | None = None,
         executor: Executor | None = None) -> tuple[StudyResult, list]:
    ex = resolve_executor(executor)
    names = list(config.problems) or problems.names()
    t_start = time.perf_counter()
    settings = {**dataclasses.asdict(config), "problems": names}
    info = {"machine": platform.platform(), "python": platform.python_version(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    with outdir.claim(out, STUDY, settings, info=info) as out:
        cells = outdir.Cells(out)
        grid = [(name, g) for name in names for g in config.discount_rates]
        finished = sum(key in cells for key in grid)
        if finished:
            log(f"convergence: {finished} of {len(grid)} problem × γ cells already finished in {out}, skipped")
        _compute_cells(config, names, cells, log, ex)
        results, constants, extras = [], {}, {}
        for name in names:
            constants[name] = theory.coercivity(problems.get(name))
            for g in config.discount_rates:
                r, extra = cells.read((name, g))
                results.append(r)
                extras[(r.problem, r.discount_rate)] = extra
        dynamics_rows = cells.read("dynamics") if config.dynamics is not None else []
        tables = make_tables(results, constants, extras, dynamics_rows, config.trajectory_points)
        for name, rows in tables.items():
            write_csv(out / f"{name}.csv", rows)
        figures = render(tables, out, config=config, seconds=time.perf_counter() - t_start) if render else []
    result = StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                         summary=out / "summary.md" if render else None)
    return result, results


def _compute_cells(config: ConvergenceStudyConfig, names: list[str], cells: outdir.Cells, log: Progress,
                   executor: Executor) -> None:
    """Measure the cells not finished earlier through ``executor``: one task per problem (its γ cells
    share one assembly) and one for the per-loss dynamics; each cell is recorded in ``out/cells`` as
    its task finishes, before its progress lines."""
    tasks = [{"kind": "problem", "config": config, "name": name,
              "discount_rates": [g for g in config.discount_rates if (name, g) not in cells]} for name in names]
    tasks = [task for task in tasks if task["discount_rates"]]
    if config.dynamics is not None:
        if "dynamics" in cells:
            log("convergence: the per-loss dynamics already finished, skipped")
        else:
            tasks.append({"kind": "dynamics", "config": config})

    def finished(i: int, result: dict) -> None:
        # a problem task has one progress line per γ cell: record each cell just before its line, so a
        # run stopped at a line (Ctrl-C in the progress callback) keeps exactly the cells it reported
        pairs = result["cells"]
        lines = result["lines"] if len(result["lines"]) == len(pairs) else [None] * (len(pairs) - 1) + [result["lines"]]
        for (key, value), line in zip(pairs, lines):
            cells.write_object(key, value)
            for text in ([line] if isinstance(line, str) else line or []):
                log(text)

    if tasks:
        executor.map(convergence_task, tasks, on_result=finished,
                     names=[task.get("name", "per-loss dynamics") for task in tasks])


def convergence_task(task: dict) -> dict:
    """One executor task (module-level, picklable): a problem's γ cells (``kind="problem"``) or the
    per-loss dynamics (``kind="dynamics"``). Returns {"cells": [(key, value)], "lines": progress lines}."""
    config = task["config"]
    if task["kind"] == "dynamics":
        lines: list[str] = []
        rows = dynamics.run_dynamics(config.dynamics, progress=lines.append)
        return {"cells": [("dynamics", rows)], "lines": lines}
    return _problem_cells(task["name"], config, task["discount_rates"])


def _problem_cells(name: str, config: ConvergenceStudyConfig, discount_rates: list[float]) -> dict:
    """The (ConvergenceRates, extra) of problem ``name`` at each γ of ``discount_rates``, on one
    assembly: {"cells": [((name, γ), (rates, extra))], "lines": one progress line per γ}."""
    base = problems.get(name)
    co = theory.coercivity(base)
    cells_n, w_cells = config.cells_for(base.dim), config.worst_cells_for(base.dim)
    system = assemble_fem(base, cells_n, config.order)
    small = assemble_fem(base, w_cells, config.order)
    out: dict = {"cells": [], "lines": []}
    for g in discount_rates:
        r = convergence_rates(base, cells_n, config.order, discount_rate=g, step_size=config.step_size,
                              n_random=config.n_random, seed=config.seed, n_eigs=config.n_eigs,
                              system=system, coercivity=co)
        wc = worst_case(small, base, g, r.paper_rate, bool(r.paper_condition_holds), w_cells, config.worst_times())
        eta = (step_bound_from_matrices(system.K + (g - base.discount_rate) * system.M, system.M, g).eta_max
               if config.step_bound else float("nan"))
        out["cells"].append(((name, g), (r, {"worst": wc, "eta_max_iteration": eta})))
        out["lines"].append(f"{name:13s} γ={g:<7g} paper {r.paper_rate:+.4g}  ω {r.numerical_abscissa:+.4g}  "
                            f"{r.verdict:15s} tightness {r.tightness:.3g}  structural {r.spectral_abscissa:.4f}  "
                            f"shape {r.shape_rate:.4g}  η_max {eta:.3g}  ({r.seconds['total']:.1f} s)")
    return out


__all__ = ["ConvergenceStudyConfig", "FULL_DISCOUNT_RATES", "QUICK_DISCOUNT_RATES", "STUDY", "TABLES", "WorstCase",
           "co_dim", "headline", "make_tables", "run", "worst_case"]
