"""Study: the paper's exponential-convergence rate against the discretised operator (issue 3).

For every registry problem and a sweep of discount rates γ (including values where the paper's
condition γ > b²/α fails), measure on a P1/Q1 finite-element mesh the rates of the idealised
dynamics ∂V/∂t = TV − V (:mod:`pde_solvers.rates`): the paper's c/γ, the L² estimate
(γ − b²/α)/γ, the numerical abscissa (worst-case instantaneous L² rate), the spectral abscissa
(asymptotic rate) and the empirical decay rate of ‖V(t) − V^π‖_M from V(0) = 0.

Each problem is assembled once and its coercivity constants computed once: B depends on γ only
through γ∫Vv, so K at another γ is K + (γ − γ₀)M exactly, and α, b do not depend on γ
(``convergence_rates(..., discount_rate=γ)``, ``hjb_toolkit.theory.Coercivity.at``).

Outputs in ``out_dir``: ``config.json``, ``rates.csv`` (one row per problem × γ),
``trajectories.csv`` (tidy: problem, γ, t, relative error, envelope), ``summary.md`` (the table
and, per problem, how far the paper's rate is below the measured one), and figures (PNG + PDF):
``error_<problem>`` (log error against t with each bound as a line, one panel per γ) and
``rates_vs_gamma``.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

FULL_DISCOUNT_RATES = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
QUICK_DISCOUNT_RATES = (0.3, 1.0, 10.0, 1000.0)


@dataclass(frozen=True)
class ConvergenceStudyConfig:
    """What the convergence study runs.

    Fields:
      problems: registry names (empty: every registered problem).
      discount_rates: the γ sweep; it should reach below the smallest and above the largest
        threshold b²/α so that the paper's condition both fails and holds for every problem.
      cells_1d, cells_2d, cells_3d: cells per axis by problem dimension.
      order: finite-element order (1 or 2).
      n_random: random initial errors per case for the worst-case envelope.
      seed: their seed.
      step_size: target time step τ of the SDIRK integrator (the fitted rate is bias-corrected for τ).
      n_eigs: eigenvalues per spectrum.
      trajectory_points: at most this many points per case in ``trajectories.csv``.
    """

    problems: tuple[str, ...] = ()
    discount_rates: tuple[float, ...] = FULL_DISCOUNT_RATES
    cells_1d: int = 128
    cells_2d: int = 32
    cells_3d: int = 12
    order: int = 1
    n_random: int = 8
    seed: int = 0
    step_size: float = 0.05
    n_eigs: int = 6
    trajectory_points: int = 200

    @classmethod
    def quick(cls, **changes) -> "ConvergenceStudyConfig":
        """Small meshes and four γ per problem: under a minute on a 2-core machine."""
        kw = dict(discount_rates=QUICK_DISCOUNT_RATES, cells_1d=48, cells_2d=20, cells_3d=6, n_random=4,
                  step_size=0.2, n_eigs=4, trajectory_points=120)
        kw.update(changes)
        return cls(**kw)

    def cells_for(self, dim: int) -> int:
        return {1: self.cells_1d, 2: self.cells_2d, 3: self.cells_3d}[dim]

    def validate(self) -> "ConvergenceStudyConfig":
        from hjb_toolkit import check_discount_rate, problems

        for name in self.problems:
            problems.spec(name)  # ValueError listing the valid names
        if not self.discount_rates:
            raise ValueError("discount_rates must hold at least one γ > 0")
        for g in self.discount_rates:
            check_discount_rate(g)
        for fname in ("cells_1d", "cells_2d", "cells_3d", "n_random", "n_eigs", "trajectory_points"):
            v = getattr(self, fname)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if fname == "n_random" else 1):
                raise ValueError(f"{fname} must be a positive integer, got {v!r}")
        if self.order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {self.order!r}")
        if not (math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"step_size must be > 0, got {self.step_size!r}")
        return self


def run_study(config: ConvergenceStudyConfig, out_dir, progress: Callable[[str], None] | None = print) -> list:
    """Run the study and write its files into ``out_dir``; returns the :class:`ConvergenceRates`."""
    from hjb_toolkit import problems, theory
    from pde_solvers.fem import assemble_fem
    from pde_solvers.rates import convergence_rates
    from studies import outdir

    config = config.validate()
    names = list(config.problems) or problems.names()
    t_start = time.perf_counter()
    out = outdir.claim(out_dir, "convergence", {**dataclasses.asdict(config), "problems": names,
                                     "machine": platform.platform(), "python": platform.python_version(),
                                     "started": time.strftime("%Y-%m-%d %H:%M:%S")})
    results, constants = [], {}
    for name in names:
        base = problems.get(name)
        cells = config.cells_for(base.dim)
        system = assemble_fem(base, cells, config.order)
        co = theory.coercivity(base)
        constants[name] = co
        for g in config.discount_rates:
            r = convergence_rates(base, cells, config.order, discount_rate=g, step_size=config.step_size,
                                  n_random=config.n_random, seed=config.seed, n_eigs=config.n_eigs, system=system,
                                  coercivity=co)
            results.append(r)
            if progress:
                progress(f"{name:13s} γ={g:<7g} paper {r.paper_rate:+.4g}  l2 {r.l2_bound_rate:+.4g}  "
                         f"numerical {r.numerical_abscissa:+.4g}  spectral {r.spectral_abscissa:.4f}  "
                         f"empirical {r.empirical_rate:.4f}  ({r.seconds['total']:.1f} s)")
    write_outputs(results, constants, config, out, seconds=time.perf_counter() - t_start)
    return results


# ---------------------------------------------------------------------------------------------
# Outputs


def _row(r, co) -> dict:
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
        "seconds": r.seconds.get("total", float("nan")),
    }


def co_dim(r) -> int:
    return int(np.size(r.cells)) if r.cells is not None else -1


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


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    x = float(x)
    if not math.isfinite(x):
        return "–"
    return f"{x:.{digits}g}"


def summary_markdown(results: list, constants: dict, config: ConvergenceStudyConfig, seconds: float) -> str:
    """The summary table and a per-problem statement of how far the paper's rate is below the measured one."""
    lines = [
        "# Convergence rates of ∂V/∂t = TV − V: the paper's bound against the discretised operator",
        "",
        "All rates are in the time t of ∂V/∂t = TV − V (divided by γ). paper_rate = c/γ with "
        "c = min(γ − b²/α, α/4) (paper, Proposition 2 / appendix A.3); l2_bound_rate = (γ − b²/α)/γ; "
        "numerical abscissa = min eig(½(K+Kᵀ), M)/γ (worst-case instantaneous L² rate); spectral "
        "abscissa = min Re eig(K, M)/γ (asymptotic rate); empirical = fitted decay rate of ‖V(t) − V^π‖_M "
        "from V(0) = 0 over the second half of [0, t_final] (L-stable SDIRK2, bias-corrected). "
        "The exact continuous answer is e(t) = e^{−t}·e^{(t/γ)L}e(0): asymptotic rate 1 for every γ (DESIGN.md §2).",
        "",
        f"Meshes: P{config.order}/Q{config.order}, cells per axis 1-D {config.cells_1d}, 2-D {config.cells_2d}, "
        f"3-D {config.cells_3d}; {config.n_random} random initial errors per case; total {seconds:.1f} s.",
        "",
        "| problem | γ | b²/α | condition γ > b²/α | paper_rate | l2_bound_rate | numerical abscissa | "
        "spectral abscissa | empirical rate | empirical / paper |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(f"| {r.problem} | {_fmt(r.discount_rate)} | {_fmt(r.threshold)} | {_fmt(r.paper_condition_holds)} | "
                     f"{_fmt(r.paper_rate)} | {_fmt(r.l2_bound_rate)} | {_fmt(r.numerical_abscissa)} | "
                     f"{_fmt(r.spectral_abscissa, 6)} | {_fmt(r.empirical_rate, 6)} | {_fmt(r.ratio_empirical_to_paper)} |")
    lines += ["", "## Per problem: how far the paper's rate is below the measured one", ""]
    for name in dict.fromkeys(r.problem for r in results):
        rs = [r for r in results if r.problem == name]
        lines.append("- " + problem_statement(name, rs, constants[name]))
    lines += ["", "Reading the columns: the ordering paper ≤ l2_bound ≤ numerical ≤ spectral ≈ empirical ≤ 1 holds "
              "row by row (tests/pde_solvers/test_rates.py checks why). A numerical abscissa below 1 (or below 0) "
              "means some initial errors decay more slowly than e^{−t} (or grow) for a while in L²; the "
              "asymptotic rate is still 1.", ""]
    return "\n".join(lines)


def problem_statement(name: str, rs: list, co) -> str:
    emp = np.array([r.empirical_rate for r in rs])
    spec = np.array([r.spectral_abscissa for r in rs])
    holds = [r for r in rs if r.paper_condition_holds]
    fails = [r for r in rs if not r.paper_condition_holds]
    gammas = lambda xs: ", ".join(_fmt(r.discount_rate) for r in xs)  # noqa: E731
    text = (f"**{name}** (α = {_fmt(co.alpha)}, b = {_fmt(co.b)}, threshold b²/α = {_fmt(co.threshold)}): "
            f"measured (empirical) rate {emp.min():.4f}–{emp.max():.4f} and spectral abscissa "
            f"{spec.min():.4f}–{spec.max():.4f} over γ ∈ {{{gammas(rs)}}}. ")
    if holds:
        ratios = np.array([r.ratio_empirical_to_paper for r in holds])
        best = max(holds, key=lambda r: r.paper_rate)
        text += (f"Where the paper's condition holds (γ ∈ {{{gammas(holds)}}}) its rate c/γ is "
                 f"{_fmt(min(r.paper_rate for r in holds))}–{_fmt(best.paper_rate)}, i.e. "
                 f"{_fmt(ratios.min(), 3)}× to {_fmt(ratios.max(), 3)}× below the measured rate "
                 f"(best case γ = {_fmt(best.discount_rate)}: {_fmt(best.paper_rate)} vs {best.empirical_rate:.4f}). ")
    else:
        text += "The paper's condition holds for none of these γ. "
    low = [r for r in rs if r.spectral_abscissa < 1.0 - 1e-6]
    if low:
        text += (f"The spectral abscissa is below 1 at γ ∈ {{{gammas(low)}}} (down to "
                 f"{min(r.spectral_abscissa for r in low):.4f}): a Galerkin artefact of this mesh (cell Péclet "
                 f"number too high; spurious eigenvalues of −L_h with negative real part), not of the operator, "
                 f"whose asymptotic rate is 1; it disappears on a finer mesh (`hjbtk rates {name} --cells N`). ")
    if fails:
        text += (f"Where it fails (γ ∈ {{{gammas(fails)}}}) the paper gives no rate (c/γ ≤ 0, down to "
                 f"{_fmt(min(r.paper_rate for r in fails))}), yet the error still decays at rate "
                 f"{min(r.empirical_rate for r in fails):.4f} or faster.")
    return text


def write_outputs(results: list, constants: dict, config: ConvergenceStudyConfig, out: Path, seconds: float) -> None:
    from hjb_toolkit.io import write_csv, write_text

    write_csv(out / "rates.csv", [_row(r, constants[r.problem]) for r in results])
    write_csv(out / "trajectories.csv", [row for r in results for row in _trajectory_rows(r, config.trajectory_points)])
    write_text(out / "summary.md", summary_markdown(results, constants, config, seconds))
    for name in dict.fromkeys(r.problem for r in results):
        plot_error(name, [r for r in results if r.problem == name], out / f"error_{name}")
    plot_rates_vs_gamma(results, constants, out / "rates_vs_gamma")


# ---------------------------------------------------------------------------------------------
# Figures


_BOUNDS = (("paper_rate", "paper c/γ", "tab:red", ":"), ("l2_bound_rate", "(γ−b²/α)/γ", "tab:orange", "-."),
           ("numerical_abscissa", "numerical abscissa", "tab:green", "--"),
           ("spectral_abscissa", "spectral abscissa", "tab:blue", "-"))


def draw_error_panel(ax, r) -> None:
    """log ‖e(t)‖/‖e(0)‖ from V(0) = 0, the random-start envelope, and e^{−rate·t} per bound."""
    t = r.times
    rel = r.error / r.error[0]
    lo = max(float(np.min(rel[rel > 0])) if np.any(rel > 0) else 1e-300, 1e-300)
    ax.semilogy(t, rel, color="k", lw=2.0, label="‖V(t)−V^π‖/‖V(0)−V^π‖ (V(0)=0)")
    if np.isfinite(r.envelope).any():
        ax.semilogy(t, r.envelope, color="0.5", lw=1.2, label="envelope, random V(0)")
    for attr, label, color, style in _BOUNDS:
        rate = getattr(r, attr)
        if math.isfinite(rate):
            # clipped to the visible range: e^{+400 t} of a negative paper rate overflows the log axis
            ax.semilogy(t, np.exp(np.clip(-rate * t, -690.0, np.log(100.0))), color=color, ls=style, lw=1.2,
                        label=f"e^(−{label}·t), rate {rate:.3g}")
    ax.set_ylim(lo * 0.1, 10.0)
    cond = "holds" if r.paper_condition_holds else "fails"
    ax.set_title(f"γ = {r.discount_rate:g} (γ > b²/α {cond})", fontsize=9)
    ax.set_xlabel("t")
    ax.grid(alpha=0.3, which="both")


def plot_error(name: str, rs: list, path_stem) -> list:
    import matplotlib.pyplot as plt

    from hjb_toolkit.io import save_figure

    k = len(rs)
    ncol = min(k, 3)
    nrow = math.ceil(k / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.6 * nrow), squeeze=False, layout="constrained")
    for ax, r in zip(axs.ravel(), rs):
        draw_error_panel(ax, r)
    for ax in axs.ravel()[k:]:
        ax.set_visible(False)
    axs[0, 0].set_ylabel("relative L² (M-norm) error")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    fig.legend(handles, [lab.split(", rate")[0] for lab in labels], loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle(f"{name}: error of ∂V/∂t = TV − V against the bounds (cells={rs[0].cells}, dofs={rs[0].dofs})")
    return save_figure(fig, path_stem)


def plot_rates_vs_gamma(results: list, constants: dict, path_stem) -> list:
    import matplotlib.pyplot as plt

    from hjb_toolkit.io import save_figure

    names = list(dict.fromkeys(r.problem for r in results))
    ncol = min(len(names), 4)
    nrow = math.ceil(len(names) / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False, layout="constrained")
    series = _BOUNDS + (("empirical_rate", "empirical", "k", "none"),)
    for ax, name in zip(axs.ravel(), names):
        rs = sorted((r for r in results if r.problem == name), key=lambda r: r.discount_rate)
        g = np.array([r.discount_rate for r in rs])
        for attr, label, color, style in series:
            y = np.array([getattr(r, attr) for r in rs])
            ax.plot(g, y, color=color, ls=style, marker="o" if attr == "empirical_rate" else ".", ms=4, label=label)
        ax.axvline(constants[name].threshold, color="0.4", lw=0.8, ls=":")
        ax.axhline(1.0, color="0.7", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=1e-2)
        lowest = min(min(getattr(r, a) for r in rs) for a, *_ in series)
        ax.set_ylim(min(-0.02, 2.0 * lowest), 2.0)  # explicit: symlog autoscaling overflows on ±10³ data
        ax.set_title(f"{name} (b²/α = {constants[name].threshold:.3g}, dotted)", fontsize=9)
        ax.set_xlabel("γ")
        ax.grid(alpha=0.3, which="both")
    for ax in axs.ravel()[len(names):]:
        ax.set_visible(False)
    axs[0, 0].set_ylabel("rate (symlog)")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=5, fontsize=8)
    fig.suptitle("Rates of ∂V/∂t = TV − V against γ: the paper's bound and what the operator does")
    return save_figure(fig, path_stem)


__all__ = ["ConvergenceStudyConfig", "run_study", "summary_markdown",
           "problem_statement", "plot_error", "plot_rates_vs_gamma", "draw_error_panel",
           "FULL_DISCOUNT_RATES", "QUICK_DISCOUNT_RATES"]
