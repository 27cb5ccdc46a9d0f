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

Part 2, per-algorithm dynamics (:mod:`studies.dynamics`, :mod:`rl.expected`): every registered
critic loss × Δt, the exact expected semi-gradient's rate, largest stable step and fixed-point bias.

:func:`run` follows the study contract (:mod:`studies.contract`). Its tables, written as CSV in
``out``: ``rates`` (one row per problem × γ, with ``verdict``, ``tightness``, ``structural_rate``,
``shape_rate``, ``worst_*``, ``eta_max_iteration``), ``trajectories``, ``worst_case`` (problem, γ, t,
worst case, e^{−λt}, e^{−ωt}) and ``dynamics`` (one row per problem × loss × Δt); besides them
``config.json``, ``cells/`` (one file per finished problem × γ cell and one for the dynamics sweep:
a rerun resumes) and, from the tables alone (:mod:`studies.convergence_render`), ``summary.md`` and
the figures (PNG + PDF) ``error_<problem>``, ``rates_vs_gamma``, ``worst_case``, ``dynamics_<problem>``.
Timings and measured results are not quoted in this module: they are in the output folder (summary.md) and,
where recorded, under docs/results/.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hjb_toolkit import check_discount_rate, problems, theory
from hjb_toolkit.io import write_csv
from pde_solvers.fem import assemble_fem
from pde_solvers.rates import (_WORST_CASE_MAX_DOFS, VERDICTS, convergence_rates, step_bound_from_matrices,
                               symmetric_spectrum, worst_case_decay)
from studies import dynamics, outdir, resources
from studies.contract import Progress, StudyResult, resolve_progress

STUDY = "convergence"
#: The tables of :func:`run`, each written as ``<name>.csv`` (worst_case and dynamics only when not empty).
TABLES = ("rates", "trajectories", "worst_case", "dynamics")

FULL_DISCOUNT_RATES = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
QUICK_DISCOUNT_RATES = (0.3, 1.0, 10.0, 1000.0)

_POSITIVE_INTS = ("cells_1d", "cells_2d", "cells_3d", "n_random", "n_eigs", "trajectory_points", "worst_cells_1d",
                  "worst_cells_2d", "worst_cells_3d", "worst_points")


@dataclass(frozen=True)
class ConvergenceStudyConfig:
    """What the convergence study runs (field by field; validated on construction)."""

    problems: tuple[str, ...] = ()
    """Registry names or module:function / file.py:function references to your own factories (empty: every
    registered problem); on the command line the per-loss dynamics then run on these too."""
    discount_rates: tuple[float, ...] = FULL_DISCOUNT_RATES
    """The γ sweep (default: 0.1 ... 3000; --quick: 0.3 1 10 1000); it should reach below the smallest and
    above the largest threshold b²/α so that the paper's condition both fails and holds for every problem."""
    cells_1d: int = 128
    """Cells of the 1-D meshes."""
    cells_2d: int = 32
    """Cells per axis of the 2-D meshes."""
    cells_3d: int = 12
    """Cells per axis of the 3-D meshes."""
    order: int = 1
    """Finite-element order (1 or 2)."""
    n_random: int = 8
    """Random initial errors per case for the sampled envelope (0: none)."""
    seed: int = 0
    """Seed of the random initial errors."""
    step_size: float = 0.05
    """Target time step τ of the SDIRK integrator (the fitted rate is bias-corrected for τ)."""
    n_eigs: int = 6
    """Eigenvalues per spectrum."""
    trajectory_points: int = 200
    """At most this many points per case in trajectories.csv."""
    worst_cells_1d: int = 48
    """Cells of the small 1-D mesh of the (dense) worst-case decay curve ‖exp(−tA)‖_M."""
    worst_cells_2d: int = 12
    """... per axis in 2-D."""
    worst_cells_3d: int = 5
    """... per axis in 3-D."""
    worst_t_final: float = 4.0
    """End of the worst-case curve's time grid [0, worst_t_final]."""
    worst_points: int = 41
    """Equally spaced times of the worst-case curve (>= 2)."""
    step_bound: bool = True
    """Compute the discrete iteration's largest stable η on each row's mesh."""
    dynamics: dynamics.DynamicsConfig | None = field(default_factory=dynamics.DynamicsConfig)
    """The per-loss expected-dynamics sweep (studies.dynamics.DynamicsConfig), or None to skip it."""

    def __post_init__(self):
        for name in self.problems:
            problems.spec(name)  # ValueError listing the valid names
        if not self.discount_rates:
            raise ValueError("discount_rates must hold at least one γ > 0")
        for g in self.discount_rates:
            check_discount_rate(g)
        for fname in _POSITIVE_INTS:
            v = getattr(self, fname)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if fname == "n_random" else 1):
                raise ValueError(f"{fname} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {self.order!r}")
        if not (math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"step_size must be > 0, got {self.step_size!r}")
        if not (math.isfinite(self.worst_t_final) and self.worst_t_final > 0):
            raise ValueError(f"worst_t_final must be > 0, got {self.worst_t_final!r}")
        if self.worst_points < 2:
            raise ValueError(f"worst_points must be >= 2, got {self.worst_points!r}")
        self._check_meshes()
        if self.dynamics is not None:
            self.dynamics.validate()

    def _check_meshes(self) -> None:
        """Refuse, before any work, a mesh of the problems' dimensions that would not fit in memory, and a
        small mesh too large for the dense worst-case curve."""
        for dim in sorted({problems.spec(name).dim for name in (self.problems or problems.names())}):
            resources.check_mesh(self.cells_for(dim), dim, self.order, what="rates", flag=f"--cells-{dim}d")
            w_dofs = resources.mesh_dofs(self.worst_cells_for(dim), dim, self.order)
            if w_dofs > _WORST_CASE_MAX_DOFS:
                best = resources.largest(lambda c: resources.mesh_dofs(c, dim, self.order) <= _WORST_CASE_MAX_DOFS)
                raise ValueError(f"worst_cells_{dim}d={self.worst_cells_for(dim)} gives {w_dofs} unknowns; the "
                                 f"worst-case curve is dense and takes at most {_WORST_CASE_MAX_DOFS}: the largest "
                                 f"worst_cells_{dim}d is {best}")

    @classmethod
    def quick(cls, **changes) -> "ConvergenceStudyConfig":
        """The demo/CI preset: small meshes, four γ per problem, the per-loss dynamics on ou1d only."""
        kw = dict(discount_rates=QUICK_DISCOUNT_RATES, cells_1d=48, cells_2d=20, cells_3d=6, n_random=4,
                  step_size=0.2, n_eigs=4, trajectory_points=120, worst_cells_1d=32, worst_cells_2d=8,
                  worst_cells_3d=3, worst_points=11, dynamics=dynamics.DynamicsConfig.quick(problems=("ou1d",)))
        kw.update(changes)
        return cls(**kw)

    def worst_cells_for(self, dim: int) -> int:
        return {1: self.worst_cells_1d, 2: self.worst_cells_2d, 3: self.worst_cells_3d}[dim]

    def worst_times(self) -> np.ndarray:
        return np.linspace(0.0, self.worst_t_final, self.worst_points)

    def cells_for(self, dim: int) -> int:
        return {1: self.cells_1d, 2: self.cells_2d, 3: self.cells_3d}[dim]


@dataclass(frozen=True, eq=False)
class WorstCase:
    """The worst-case decay curve ‖exp(−tA)‖_M of one problem × γ on a small mesh.

    Fields: cells, dofs, times (k,), curve (k,), numerical_abscissa ω of that mesh (the curve is
    ≤ e^{−ωt}), excess = max_t curve(t)·e^{(c/γ)t} (≤ 1 iff the paper's bound holds for every
    initial error at these times; NaN where the condition fails), peak = max_t curve(t) (> 1:
    some error really grows for a while).
    """

    cells: int
    dofs: int
    times: np.ndarray
    curve: np.ndarray
    numerical_abscissa: float
    excess: float

    @property
    def peak(self) -> float:
        return float(np.max(self.curve))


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
        executor=None) -> StudyResult:
    """Run the study into ``out`` and render it; returns its tables, figures and headline.

    Each problem × γ cell (and the dynamics sweep, as one cell) is recorded in ``out/cells`` as it
    finishes (:class:`studies.outdir.Cells`); a rerun with the same settings skips the finished
    cells and writes the same tables; another grid into the same folder is refused. ``executor`` is
    accepted for the study contract; the cells run here one after another.
    """
    return _run(config, out, resolve_progress(progress))[0]


def _run(config: ConvergenceStudyConfig, out, log: Progress) -> tuple[StudyResult, list]:
    from studies import convergence_render as render  # pyplot only when something is drawn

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
        results, constants, extras = [], {}, {}
        for name in names:
            constants[name], done = _problem_cells(name, config, cells, log)
            for r, extra in done:
                results.append(r)
                extras[(r.problem, r.discount_rate)] = extra
        tables = make_tables(results, constants, extras, _dynamics_cell(config, cells, log), config.trajectory_points)
        for name, rows in tables.items():
            write_csv(out / f"{name}.csv", rows)
        figures = render.render(tables, out, config=config, seconds=time.perf_counter() - t_start)
    result = StudyResult(study=STUDY, out=out, tables=tables, figures=figures, headline=headline(tables),
                         summary=out / "summary.md")
    return result, results


def _problem_cells(name: str, config: ConvergenceStudyConfig, cells: outdir.Cells, log: Progress):
    """The coercivity constants of problem ``name`` and its (ConvergenceRates, extra) per γ, measuring
    the cells not finished earlier (each recorded before its progress line)."""
    base = problems.get(name)
    co = theory.coercivity(base)
    cells_n, w_cells = config.cells_for(base.dim), config.worst_cells_for(base.dim)
    system = small = None
    if any((name, g) not in cells for g in config.discount_rates):
        system = assemble_fem(base, cells_n, config.order)
        small = assemble_fem(base, w_cells, config.order)
    done = []
    for g in config.discount_rates:
        if (name, g) in cells:
            r, extra = cells.read((name, g))
            done.append((r, extra))
            continue
        r = convergence_rates(base, cells_n, config.order, discount_rate=g, step_size=config.step_size,
                              n_random=config.n_random, seed=config.seed, n_eigs=config.n_eigs,
                              system=system, coercivity=co)
        wc = worst_case(small, base, g, r.paper_rate, bool(r.paper_condition_holds), w_cells, config.worst_times())
        eta = (step_bound_from_matrices(system.K + (g - base.discount_rate) * system.M, system.M, g).eta_max
               if config.step_bound else float("nan"))
        extra = {"worst": wc, "eta_max_iteration": eta}
        cells.write_object((name, g), (r, extra))
        log(f"{name:13s} γ={g:<7g} paper {r.paper_rate:+.4g}  ω {r.numerical_abscissa:+.4g}  "
            f"{r.verdict:15s} tightness {r.tightness:.3g}  structural {r.spectral_abscissa:.4f}  "
            f"shape {r.shape_rate:.4g}  η_max {eta:.3g}  ({r.seconds['total']:.1f} s)")
        done.append((r, extra))
    return co, done


def _dynamics_cell(config: ConvergenceStudyConfig, cells: outdir.Cells, log: Progress) -> list[dict]:
    """The per-loss dynamics rows: recorded as one cell, read back on a rerun."""
    if config.dynamics is None:
        return []
    if "dynamics" in cells:
        log("convergence: the per-loss dynamics already finished, skipped")
        return cells.read("dynamics")
    rows = dynamics.run_dynamics(config.dynamics, progress=log)
    cells.write_object("dynamics", rows)
    return rows


# ---------------------------------------------------------------------------------------------
# Tables (pure functions of the measurements)


def _plain(value):
    """A NumPy scalar as the Python scalar (NaN stays a float), anything else as it is."""
    return value.item() if isinstance(value, np.generic) else value


def _plain_rows(rows) -> list[dict]:
    return [{k: _plain(v) for k, v in row.items()} for row in rows]


def make_tables(results: list, constants: dict, extras: dict, dynamics_rows: list, trajectory_points: int
                ) -> dict[str, list[dict]]:
    """The study's tables from its measurements: the rows of rates.csv, trajectories.csv and, where
    not empty, worst_case.csv and dynamics.csv."""
    tables = {
        "rates": [_row(r, constants[r.problem], extras.get((r.problem, r.discount_rate))) for r in results],
        "trajectories": [row for r in results for row in _trajectory_rows(r, trajectory_points)],
        "worst_case": [row for r in results if (r.problem, r.discount_rate) in extras
                       for row in _worst_rows(r, extras[(r.problem, r.discount_rate)]["worst"])],
        "dynamics": list(dynamics_rows or ()),
    }
    return {name: _plain_rows(rows) for name, rows in tables.items() if rows or name in ("rates", "trajectories")}


def headline(tables) -> dict[str, object]:
    """The numbers the demo quotes, from the ``rates`` table: how many problems, γ and rows; in how many
    the paper's condition holds; the verdict counts; the range of the tightness ω/(c/γ) where the
    condition holds; in how many rows where it fails some error grows (ω < 0); the range of the
    structural (asymptotic) rate."""
    rows = list(tables.get("rates", ()))
    holds = [r for r in rows if r["paper_condition_holds"] is True]
    fails = [r for r in rows if r["paper_condition_holds"] is not True]
    tight = [float(r["tightness"]) for r in holds]
    structural = [float(r["structural_rate"]) for r in rows]
    out: dict[str, object] = {
        "problems": len({r["problem"] for r in rows}),
        "discount_rates": len({r["discount_rate"] for r in rows}),
        "rows": len(rows),
        "condition_holds": len(holds),
    }
    out.update({v.replace(" ", "_"): sum(r["verdict"] == v for r in rows) for v in VERDICTS})
    out.update({
        "tightness_min": min(tight, default=math.nan),
        "tightness_max": max(tight, default=math.nan),
        "errors_grow_where_condition_fails": sum(float(r["numerical_abscissa"]) < 0 for r in fails),
        "structural_rate_min": min(structural, default=math.nan),
        "structural_rate_max": max(structural, default=math.nan),
    })
    return out


def _row(r, co, extra: dict | None = None) -> dict:
    extra = extra or {}
    wc = extra.get("worst")
    return {
        "problem": r.problem, "dim": co_dim(r), "cells": r.cells, "order": r.order, "dofs": r.dofs, "h": r.h,
        "discount_rate": r.discount_rate, "alpha": co.alpha, "b": co.b, "threshold": r.threshold,
        "paper_condition_holds": r.paper_condition_holds, "paper_rate": r.paper_rate,
        "l2_bound_rate": r.l2_bound_rate, "numerical_abscissa": r.numerical_abscissa,
        "spectral_abscissa": r.spectral_abscissa, "empirical_rate": r.empirical_rate,
        "ratio_empirical_to_paper": r.ratio_empirical_to_paper,
        "second_eigenvalue_real": float(r.eigenvalues[1].real) if r.eigenvalues.size > 1 else float("nan"),
        "envelope_max": float(np.nanmax(r.envelope)) if np.isfinite(r.envelope).any() else float("nan"),
        "envelope_excess": _envelope_excess(r),
        "fit_t_start": r.fit_window[0], "fit_t_end": r.fit_window[1], "t_final": r.t_final, "steps": r.steps,
        "verdict": r.verdict, "tightness": r.tightness, "errors_grow": r.errors_grow,
        "structural_rate": r.structural_rate, "shape_rate": r.shape_rate,
        "eta_max_iteration": extra.get("eta_max_iteration", float("nan")),
        "worst_cells": wc.cells if wc else None, "worst_dofs": wc.dofs if wc else None,
        "worst_numerical_abscissa": wc.numerical_abscissa if wc else float("nan"),
        "worst_excess": wc.excess if wc else float("nan"),
        "worst_peak": wc.peak if wc else float("nan"),
        "seconds": r.seconds.get("total", float("nan")),
    }


def _worst_rows(r, wc: WorstCase) -> list[dict]:
    return [{"problem": r.problem, "discount_rate": r.discount_rate, "cells": wc.cells, "t": float(t),
             "worst_case": float(c), "paper_bound": float(math.exp(min(-r.paper_rate * t, 700.0))),
             "omega_bound": float(math.exp(min(-wc.numerical_abscissa * t, 700.0)))}
            for t, c in zip(wc.times, wc.curve)]


def co_dim(r) -> int:
    """The dimension of the box of a measurement on a tensor mesh: the length of ``cells`` when it
    is a tuple, else n with (order·cells + 1)ⁿ = dofs (``cells`` an int per axis); −1 without a mesh."""
    if r.cells is None:
        return -1
    if np.size(r.cells) > 1:
        return int(np.size(r.cells))
    per_axis = int(r.order) * int(np.ravel(r.cells)[0]) + 1
    return int(round(math.log(r.dofs) / math.log(per_axis)))


def _envelope_excess(r) -> float:
    """max_t envelope(t)·e^{t}: how far the worst sampled error rises above the e^{−t} of the
    slowest mode (> 1 where some errors decay more slowly at first, as a numerical abscissa below
    1 allows)."""
    if not np.isfinite(r.envelope).any():
        return float("nan")
    return float(np.nanmax(r.envelope * np.exp(np.minimum(r.times, 700.0))))


def _trajectory_rows(r, max_points: int) -> list[dict]:
    idx = np.unique(np.linspace(0, r.times.size - 1, min(max_points, r.times.size)).round().astype(int))
    e0 = r.error[0]
    return [{"problem": r.problem, "discount_rate": r.discount_rate, "t": float(r.times[i]),
             "error_relative": float(r.error[i] / e0), "envelope": float(r.envelope[i])} for i in idx]


__all__ = ["ConvergenceStudyConfig", "FULL_DISCOUNT_RATES", "QUICK_DISCOUNT_RATES", "STUDY", "TABLES", "WorstCase",
           "co_dim", "headline", "make_tables", "run", "worst_case"]
