"""Figures and summary.md of the convergence study, drawn from its tables (plus its config) alone.

:func:`render` takes the tables of :func:`studies.convergence.make_tables` (or the CSVs read back by
:func:`read_tables`) and writes

- ``error_<problem>``: log ‖e(t)‖/‖e(0)‖ from V(0) = 0 and the random-start envelope against
  e^{−rate·t} of each bound, one panel per γ (table ``trajectories``);
- ``rates_vs_gamma``: every rate against γ, one panel per problem, the threshold b²/α dotted;
- ``worst_case``: the worst-case decay ‖exp(−tA)‖_M on the small meshes against e^{−(c/γ)t}
  (table ``worst_case``);
- ``dynamics_<problem>``: the per-loss expected dynamics (:func:`plot_dynamics`);
- ``summary.md``: the rates table, a statement per problem, the verdict table and the per-loss
  dynamics table (:func:`dynamics_markdown`).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Mapping, Sequence

import studies.runtime.figures  # noqa: F401  (the one place that sets the matplotlib backend)

import matplotlib.pyplot as plt  # noqa: E402  (after studies.runtime.figures)
import numpy as np  # noqa: E402

from hjb_toolkit import problems  # noqa: E402
from hjb_toolkit.io import save_figure, write_text  # noqa: E402
from pde_solvers.rates import VERDICTS  # noqa: E402
from studies.runtime.contract import format_value, parse_cell  # noqa: E402

TABLES = ("rates", "trajectories", "worst_case", "dynamics")

_BOUNDS = (("paper_rate", "paper c/γ", "tab:red", ":"), ("l2_bound_rate", "(γ−b²/α)/γ", "tab:orange", "-."),
           ("numerical_abscissa", "numerical abscissa", "tab:green", "--"),
           ("spectral_abscissa", "spectral abscissa", "tab:blue", "-"))


# ---------------------------------------------------------------------------------------------
# Reading the tables back


def read_tables(out: str | Path) -> dict[str, list[dict]]:
    """The study's CSVs in ``out`` as tables (values parsed; a missing table is left out)."""
    tables = {}
    for name in TABLES:
        path = Path(out) / f"{name}.csv"
        if path.is_file():
            with open(path, newline="") as f:
                tables[name] = [{k: parse_cell(v) for k, v in row.items()} for row in csv.DictReader(f)]
    return tables


# ---------------------------------------------------------------------------------------------
# summary.md


def _num(x, digits: int = 4) -> str:
    """A number of a table cell via :func:`studies.runtime.contract.format_value`; "–" where there is none (None, NaN)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format_value(x, digits)


def _range(values, digits: int = 4) -> str:
    """min–max of ``values``; one number where both print the same."""
    lo, hi = _num(min(values), digits), _num(max(values), digits)
    return lo if lo == hi else f"{lo}–{hi}"


def _yes_no(x) -> str:
    return "–" if x is None else ("yes" if x else "no")


def _gammas(rows) -> str:
    return ", ".join(_num(r["discount_rate"]) for r in rows)


_VERDICT_INTRO = (
    "The bound ‖e(t)‖ ≤ e^{−λt}‖e(0)‖ (λ = c/γ) has prefactor 1 and holds for all t, so it holds for every "
    "initial error iff λ ≤ ω, the numerical abscissa (worst-case instantaneous L²(M) rate). Verdict: "
    "*condition fails* where γ ≤ b²/α (the paper claims nothing), else *bound holds* iff λ ≤ ω, else "
    "*bound fails*. Tightness = ω/λ (1 = tight). ω < 0: some error grows at first. The structural rate "
    "(spectral abscissa) is the constant mode's rate 1 (L1 = 0), evidence of nothing; the shape rate is the "
    "second eigenvalue, the rate of every error orthogonal to the slowest mode. worst excess = "
    "max_t ‖exp(−tA)‖_M·e^{λt} on the small mesh (≤ 1 iff the bound holds there); worst peak = "
    "max_t ‖exp(−tA)‖_M (> 1: some error really grows for a while; figure `worst_case`). η_max = the largest "
    "stable step of V ← V + η(TV − V) on the row's mesh (→ 0 like h²). On a Galerkin subspace ω_h ≥ ω of "
    "the operator, so ω_h < 0 proves that some error grows, *bound fails* would refute the theorem, and "
    "*bound holds* is what it predicts (a finer mesh can only lower ω_h).")


def verdict_table(rates: Sequence[Mapping]) -> list[str]:
    """Per problem and γ: the paper's λ = c/γ, ω, the verdict and the tightness ω/λ, then the counts."""
    lines = ["## The paper's bound judged by the numerical abscissa", "", _VERDICT_INTRO, "",
             "| problem | γ | b²/α | λ = c/γ | ω | verdict | tightness ω/λ | ω < 0 | structural | shape | "
             "worst excess | worst peak | η_max iteration |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rates:
        lines.append(f"| {r['problem']} | {_num(r['discount_rate'])} | {_num(r['threshold'])} | "
                     f"{_num(r['paper_rate'])} | {_num(r['numerical_abscissa'])} | {r['verdict']} | "
                     f"{_num(r['tightness'], 3)} | {_yes_no(r['errors_grow'])} | {_num(r['structural_rate'], 6)} | "
                     f"{_num(r['shape_rate'])} | {_num(r['worst_excess'])} | {_num(r['worst_peak'])} | "
                     f"{_num(r['eta_max_iteration'], 3)} |")
    return lines + ["", verdict_counts(rates), ""]


def verdict_counts(rates: Sequence[Mapping]) -> str:
    """The verdicts counted, the tightness range where the bound holds, and how often errors grow."""
    counts = {v: sum(r["verdict"] == v for r in rates) for v in VERDICTS}
    holds = [r for r in rates if r["verdict"] == "bound holds"]
    fails = [r for r in rates if r["verdict"] == "condition fails"]
    text = f"Verdicts over {len(rates)} rows: " + ", ".join(f"{v} {n}" for v, n in counts.items()) + ". "
    if holds:
        tight = [r["tightness"] for r in holds]
        text += f"Where the bound holds it is {_num(min(tight), 3)}× to {_num(max(tight), 3)}× below ω. "
    if fails:
        grow = [r for r in fails if r["errors_grow"]]
        peaks = [r for r in fails if r["worst_peak"] is not None and r["worst_peak"] > 1.0 + 1e-9]
        where = ", ".join(f"{r['problem']} γ={_num(r['discount_rate'])}" for r in grow)
        text += (f"Where the condition fails, some error really grows (ω < 0) in {len(grow)} of {len(fails)} rows"
                 + (f" ({where})" if grow else "")
                 + f"; on the small meshes the worst-case error rises above its initial size in {len(peaks)} of "
                   f"the {len(fails)}.")
    return text


_RATES_INTRO = (
    "All rates are in the time t of ∂V/∂t = TV − V (divided by γ). paper_rate = c/γ with "
    "c = min(γ − b²/α, α/4) (paper, Proposition 2 / appendix A.3); l2_bound_rate = (γ − b²/α)/γ; "
    "numerical abscissa = min eig(½(K+Kᵀ), M)/γ (worst-case instantaneous L² rate); spectral "
    "abscissa = min Re eig(K, M)/γ (asymptotic rate); empirical = fitted decay rate of ‖V(t) − V^π‖_M "
    "from V(0) = 0 over the second half of [0, t_final] (L-stable SDIRK2, bias-corrected). "
    "The exact continuous answer is e(t) = e^{−t}·e^{(t/γ)L}e(0): asymptotic rate 1 for every γ (DESIGN.md §2).")

_READING = (
    "Reading the columns: the ordering paper ≤ l2_bound ≤ numerical ≤ spectral ≈ empirical ≤ 1 holds "
    "row by row (tests/pde_solvers/test_rates.py checks why). A numerical abscissa below 1 (or below 0) "
    "means some initial errors decay more slowly than e^{−t} (or grow) for a while in L²; the "
    "asymptotic rate is still 1, by structure.")


def rates_table(rates: Sequence[Mapping]) -> list[str]:
    """One line per problem × γ: the threshold, the condition, every rate and empirical/paper."""
    lines = ["| problem | γ | b²/α | condition γ > b²/α | paper_rate | l2_bound_rate | numerical abscissa | "
             "spectral abscissa | empirical rate | empirical / paper |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['problem']} | {_num(r['discount_rate'])} | {_num(r['threshold'])} | "
              f"{_yes_no(r['paper_condition_holds'])} | {_num(r['paper_rate'])} | {_num(r['l2_bound_rate'])} | "
              f"{_num(r['numerical_abscissa'])} | {_num(r['spectral_abscissa'], 6)} | "
              f"{_num(r['empirical_rate'], 6)} | {_num(r['ratio_empirical_to_paper'])} |" for r in rates]
    return lines


def markdown(tables: Mapping[str, Sequence[Mapping]], config, seconds: float | None = None) -> str:
    """summary.md: the rates table, a statement per problem, the verdict table and the per-loss dynamics."""
    rates = list(tables.get("rates", ()))
    total = "" if seconds is None else f"; total {_num(seconds, 3)} s"
    lines = ["# Convergence rates of ∂V/∂t = TV − V: the paper's bound against the discretised operator", "",
             _RATES_INTRO, "",
             f"Meshes: P{config.order}/Q{config.order}, cells per axis 1-D {config.cells_1d}, 2-D {config.cells_2d}, "
             f"3-D {config.cells_3d}; {config.n_random} random initial errors per case{total}.", ""]
    lines += rates_table(rates)
    lines += ["", "## Per problem: how far the paper's rate is below the measured one", ""]
    for name in dict.fromkeys(r["problem"] for r in rates):
        lines.append("- " + problem_statement(name, [r for r in rates if r["problem"] == name]))
    lines += ["", _READING, ""]
    lines += verdict_table(rates)
    if tables.get("dynamics"):
        lines += dynamics_markdown(list(tables["dynamics"]))
    return "\n".join(lines)


def problem_statement(name: str, rows: Sequence[Mapping]) -> str:
    """The rates of one problem over γ: measured against the paper's, where its condition holds and fails."""
    emp = [r["empirical_rate"] for r in rows]
    spec = [r["spectral_abscissa"] for r in rows]
    holds = [r for r in rows if r["paper_condition_holds"]]
    fails = [r for r in rows if not r["paper_condition_holds"]]
    first = rows[0]
    text = (f"**{name}** (α = {_num(first['alpha'])}, b = {_num(first['b'])}, threshold b²/α = "
            f"{_num(first['threshold'])}): measured (empirical) rate {_range(emp, 5)} and spectral abscissa "
            f"{_range(spec, 5)} over γ ∈ {{{_gammas(rows)}}}. ")
    if holds:
        ratios = [r["ratio_empirical_to_paper"] for r in holds]
        best = max(holds, key=lambda r: r["paper_rate"])
        text += (f"Where the paper's condition holds (γ ∈ {{{_gammas(holds)}}}) its rate c/γ is "
                 f"{_range([r['paper_rate'] for r in holds])}, i.e. "
                 f"{_num(min(ratios), 3)}× to {_num(max(ratios), 3)}× below the measured rate (best case γ = "
                 f"{_num(best['discount_rate'])}: {_num(best['paper_rate'])} vs {_num(best['empirical_rate'], 5)}). ")
    else:
        text += "The paper's condition holds for none of these γ. "
    low = [r for r in rows if r["spectral_abscissa"] < 1.0 - 1e-6]
    if low:
        text += (f"The spectral abscissa is below 1 at γ ∈ {{{_gammas(low)}}} (down to "
                 f"{_num(min(r['spectral_abscissa'] for r in low), 5)}): a Galerkin artefact of this mesh (cell "
                 f"Péclet number too high; spurious eigenvalues of −L_h with negative real part), not of the "
                 f"operator, whose asymptotic rate is 1; it disappears on a finer mesh (`hjbtk rates {name} --cells N`). ")
    if fails:
        text += (f"Where it fails (γ ∈ {{{_gammas(fails)}}}) the paper gives no rate (c/γ ≤ 0, down to "
                 f"{_num(min(r['paper_rate'] for r in fails))}), yet the error still decays at rate "
                 f"{_num(min(r['empirical_rate'] for r in fails), 5)} or faster.")
    return text


# ---------------------------------------------------------------------------------------------
# Figures


def _series(rows: Sequence[Mapping], problem: str, discount_rate: float, *columns: str) -> list[np.ndarray]:
    """Columns of the rows of one problem × γ, as float arrays."""
    sel = [r for r in rows if r["problem"] == problem and r["discount_rate"] == discount_rate]
    return [np.array([np.nan if r[c] is None else r[c] for r in sel], dtype=float) for c in columns]


def draw_error_panel(ax, row: Mapping, t: np.ndarray, rel: np.ndarray, envelope: np.ndarray) -> None:
    """log ‖e(t)‖/‖e(0)‖ from V(0) = 0, the random-start envelope, and e^{−rate·t} per bound of ``row``."""
    lo = max(float(np.min(rel[rel > 0])) if np.any(rel > 0) else 1e-300, 1e-300)
    ax.semilogy(t, rel, color="k", lw=2.0, label="‖V(t)−V^π‖/‖V(0)−V^π‖ (V(0)=0)")
    if np.isfinite(envelope).any():
        ax.semilogy(t, envelope, color="0.5", lw=1.2, label="envelope, random V(0)")
    for attr, label, color, style in _BOUNDS:
        rate = row[attr]
        if rate is not None and math.isfinite(rate):
            # clipped to the visible range: e^{+400 t} of a negative paper rate overflows the log axis
            ax.semilogy(t, np.exp(np.clip(-rate * t, -690.0, np.log(100.0))), color=color, ls=style, lw=1.2,
                        label=f"e^(−{label}·t), rate {rate:.3g}")
    ax.set_ylim(lo * 0.1, 10.0)
    ax.set_title(f"γ = {row['discount_rate']:g}: {row['verdict']}", fontsize=9)
    ax.set_xlabel("t")
    ax.grid(alpha=0.3, which="both")


def _error_figure(name: str, panels: list, path_stem) -> list[Path]:
    """``panels``: (rate row, t, relative error, envelope) per γ."""
    k = len(panels)
    ncol = min(k, 3)
    nrow = math.ceil(k / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.6 * nrow), squeeze=False, layout="constrained")
    for ax, panel in zip(axs.ravel(), panels):
        draw_error_panel(ax, *panel)
    for ax in axs.ravel()[k:]:
        ax.set_visible(False)
    axs[0, 0].set_ylabel("relative L² (M-norm) error")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    fig.legend(handles, [lab.split(", rate")[0] for lab in labels], loc="outside lower center", ncol=3, fontsize=8)
    first = panels[0][0]
    fig.suptitle(f"{name}: error of ∂V/∂t = TV − V against the bounds (cells={first['cells']}, dofs={first['dofs']})")
    return save_figure(fig, path_stem)


def plot_error(name: str, rates: Sequence[Mapping], trajectories: Sequence[Mapping], path_stem) -> list[Path]:
    """Figure ``error_<problem>`` from the ``rates`` and ``trajectories`` rows of problem ``name``."""
    panels = []
    for row in (r for r in rates if r["problem"] == name):
        t, rel, env = _series(trajectories, name, row["discount_rate"], "t", "error_relative", "envelope")
        panels.append((row, t, rel, env))
    return _error_figure(name, panels, path_stem)


def plot_error_results(name: str, results: Sequence, path_stem) -> list[Path]:
    """The same figure from :class:`pde_solvers.rates.ConvergenceRates` (every time step; ``hjbtk rates``)."""
    keys = ("problem", "discount_rate", "cells", "dofs", "verdict") + tuple(a for a, *_ in _BOUNDS)
    panels = [({k: getattr(r, k) for k in keys}, r.times, r.error / r.error[0], r.envelope) for r in results]
    return _error_figure(name, panels, path_stem)


def plot_worst_case(rates: Sequence[Mapping], worst: Sequence[Mapping], path_stem) -> list[Path]:
    """sup_{e(0)} ‖e(t)‖/‖e(0)‖ = ‖exp(−tA)‖_M on the small meshes (solid, one colour per γ) against
    the paper's e^{−(c/γ)t} where c > 0 (dotted) and the structural e^{−t} (grey): one panel per problem."""
    names = list(dict.fromkeys(r["problem"] for r in rates))
    gammas = sorted({r["discount_rate"] for r in rates})
    colors = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, len(gammas)))
    ncol = min(len(names), 4)
    nrow = math.ceil(len(names) / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.0 * ncol, 3.2 * nrow), squeeze=False, layout="constrained")
    for ax, name in zip(axs.ravel(), names):
        for g, color in zip(gammas, colors):
            r = next((x for x in rates if x["problem"] == name and x["discount_rate"] == g), None)
            t, curve = _series(worst, name, g, "t", "worst_case")
            if r is None or not t.size:
                continue
            ax.semilogy(t, curve, color=color, lw=1.8, label=f"γ = {g:g}: {r['verdict']}")
            if r["paper_rate"] > 0:
                ax.semilogy(t, np.exp(-r["paper_rate"] * t), color=color, ls=":", lw=1.2)
        t = np.linspace(0.0, max((w["t"] for w in worst if w["problem"] == name), default=1.0), 50)
        ax.semilogy(t, np.exp(-t), color="0.6", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("t")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    for ax in axs.ravel()[len(names):]:
        ax.set_visible(False)
    axs[0, 0].set_ylabel("worst case ‖exp(−tA)‖_M")
    fig.suptitle("Worst-case decay of ∂V/∂t = TV − V on small meshes (solid) against the paper's e^(−(c/γ)t) "
                 "(dotted, where c > 0) and e^(−t) (grey)", fontsize=10)
    return save_figure(fig, path_stem)


def _rates_panel(ax, name: str, rows: list[Mapping]) -> None:
    series = _BOUNDS + (("empirical_rate", "empirical", "k", "none"),)
    g = np.array([r["discount_rate"] for r in rows], dtype=float)
    for attr, label, color, style in series:
        y = np.array([r[attr] for r in rows], dtype=float)
        ax.plot(g, y, color=color, ls=style, marker="o" if attr == "empirical_rate" else ".", ms=4, label=label)
    threshold = rows[0]["threshold"]
    ax.axvline(threshold, color="0.4", lw=0.8, ls=":")
    ax.axhline(1.0, color="0.7", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=1e-2)
    lowest = min(min(r[a] for r in rows) for a, *_ in series)
    ax.set_ylim(min(-0.02, 2.0 * lowest), 2.0)  # explicit: symlog autoscaling overflows on ±10³ data
    ax.set_title(f"{name} (b²/α = {threshold:.3g}, dotted)", fontsize=9)
    ax.set_xlabel("γ")
    ax.grid(alpha=0.3, which="both")


def plot_rates_vs_gamma(rates: Sequence[Mapping], path_stem) -> list[Path]:
    """Every rate against γ, one panel per problem (the ``rates`` table)."""
    names = list(dict.fromkeys(r["problem"] for r in rates))
    ncol = min(len(names), 4)
    nrow = math.ceil(len(names) / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False, layout="constrained")
    for ax, name in zip(axs.ravel(), names):
        _rates_panel(ax, name, sorted((r for r in rates if r["problem"] == name), key=lambda r: r["discount_rate"]))
    for ax in axs.ravel()[len(names):]:
        ax.set_visible(False)
    axs[0, 0].set_ylabel("rate (symlog)")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=5, fontsize=8)
    fig.suptitle("Rates of ∂V/∂t = TV − V against γ: the paper's bound and what the operator does")
    return save_figure(fig, path_stem)


def render(tables: Mapping[str, Sequence[Mapping]], out: str | Path, config=None, *, seconds: float | None = None,
           computed: int | None = None, skipped: int | None = None) -> list[Path]:
    """Write summary.md and the figures into ``out`` from the tables; returns the figure paths (PNG and
    PDF). The contract's render signature (`studies.runtime.contract.Render`); ``computed`` and
    ``skipped`` (cells) are not shown here."""
    out = Path(out)
    rates = list(tables.get("rates", ()))
    write_text(out / "summary.md", markdown(tables, config, seconds))
    figures: list[Path] = []
    for name in dict.fromkeys(r["problem"] for r in rates):
        figures += plot_error(name, rates, tables.get("trajectories", ()), out / f"error_{problems.file_label(name)}")
    figures += plot_rates_vs_gamma(rates, out / "rates_vs_gamma")
    if tables.get("worst_case"):
        figures += plot_worst_case(rates, tables["worst_case"], out / "worst_case")
    dyn = list(tables.get("dynamics", ()))
    for name in dict.fromkeys(r["problem"] for r in dyn):
        figures += plot_dynamics(name, dyn, out / f"dynamics_{problems.file_label(name)}")
    return figures


_STYLES = {"td": ("k", "o"), "naive-dtd": ("tab:green", "s"), "dtd": ("tab:red", "^"),
           "beta-dtd": ("tab:purple", "v"), "beta-naive-dtd": ("tab:olive", "D")}


def _style(name: str, i: int):
    colors = ("tab:blue", "tab:orange", "tab:brown", "tab:pink", "tab:cyan", "tab:gray")
    return _STYLES.get(name, (colors[i % len(colors)], "x"))


def plot_dynamics(pname: str, rows: list[dict], path_stem) -> list:
    """Rate of the expected flow against Δt, and the fixed point's bias against Δt, one line per loss."""
    rs = [r for r in rows if r["problem"] == pname]
    fig, (ax_rate, ax_bias) = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    for i, name in enumerate(dict.fromkeys(r["loss"] for r in rs)):
        sel = sorted((r for r in rs if r["loss"] == name), key=lambda r: r["dt"])
        dt = np.array([r["dt"] for r in sel])
        color, marker = _style(name, i)
        rate = np.array([r["rate"] for r in sel])
        ax_rate.loglog(dt, np.where(rate > 0, rate, np.nan), color=color, marker=marker, label=name)
        if np.any(rate <= 0):
            ax_rate.loglog(dt[rate <= 0], np.abs(rate[rate <= 0]), color=color, marker=marker, ls="none", mfc="none")
        ax_bias.loglog(dt, [r["error_relative"] for r in sel], color=color, marker=marker, label=f"{name} relative")
        ax_bias.loglog(dt, [r["error_centred"] for r in sel], color=color, marker=marker, ls=":", mfc="none")
    floor = sorted({(r["dt"], r["projection_relative"]) for r in rs})
    if floor:
        ax_bias.loglog([f[0] for f in floor], [f[1] for f in floor], color="0.6", lw=3, alpha=0.5,
                       label="best in the span (L²(ν) projection)")
    ax_rate.set_xlabel("Δt")
    ax_rate.set_ylabel("rate of the expected flow (1/simulated time)")
    ax_rate.set_title("rate: min Re eig(G⁻¹A)/Δt (hollow: |rate| of an unstable flow)", fontsize=9)
    ax_bias.set_xlabel("Δt")
    ax_bias.set_ylabel("fixed-point error against V^π on ν")
    ax_bias.set_title("bias: relative (solid), centred (dotted)", fontsize=9)
    for ax in (ax_rate, ax_bias):
        ax.grid(alpha=0.3, which="both")
    ax_rate.legend(fontsize=7)
    ax_bias.legend(fontsize=6)
    feats = rs[0]["features"] if rs else ""
    fig.suptitle(f"{pname}: expected dynamics of each critic loss ({feats}, ν = fit_value's states)")
    return save_figure(fig, path_stem)


def _cell(x) -> str:
    return format_value(x if isinstance(x, (str, bool)) else float(x), 3)


def dynamics_markdown(rows: list[dict]) -> list[str]:
    """The per-loss table for summary.md."""
    lines = ["## Per-loss expected dynamics (rl.expected)", "",
             "Exact expected semi-gradient Aθ − b of each registered loss (Gauss–Hermite in the increment, "
             "through the simulator's reflection), polynomial features, ν = the states fit_value trains on. "
             "rate = min Re eig(G⁻¹A)/Δt, per unit of simulated time with one unit-step update per transition "
             "(loss in the paper's discrete units); eta_max = largest stable step of expected SGD on θ; "
             "contraction = e-folds per update at eta_max/2; errors of the fixed point against the P2 FEM V^π on ν; "
             "null = dimension of A's null space (dTD: the level of V, which no gradient moves); floor = the "
             "relative error of the L²(ν) projection of V^π onto the features (what no loss can beat).", "",
             "| problem | loss | Δt | rate | eta_max | contraction | relative | centred | h1 | floor | null |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        beta = f" (β={r['beta']:g})" if r.get("beta") is not None else ""
        lines.append(f"| {r['problem']} | {r['loss']}{beta} | {_cell(r['dt'])} | {_cell(r['rate'])} | "
                     f"{_cell(r['eta_max'])} | {_cell(r['contraction'])} | {_cell(r['error_relative'])} | "
                     f"{_cell(r['error_centred'])} | {_cell(r['error_h1'])} | {_cell(r['projection_relative'])} | "
                     f"{r['null_dim']} |")
    return lines + [""]


__all__ = ["draw_error_panel", "dynamics_markdown", "markdown", "plot_dynamics", "plot_error", "plot_error_results",
           "plot_rates_vs_gamma", "plot_worst_case", "problem_statement", "rates_table", "read_tables", "render",
           "TABLES", "verdict_counts", "verdict_table"]
