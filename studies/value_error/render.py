"""Figures and summary.md of the value-error study, drawn from its tables alone (plus the config).

:func:`render` takes the tables of :func:`studies.value_error.run` (results, summary, values and,
with the prediction, predicted and comparison) and writes

- ``error_vs_<sweep>_<problem>``: relative L² and H¹ errors (grid) against the swept setting, one
  line per loss (geometric mean over seeds, 95 % log-scale interval);
- ``value_<problem>``: the exact V and each loss's seed-0 fit at the reference cell (the values table);
- ``predicted_vs_dt_<problem>``: measured errors (points, intervals) over the predicted ones (lines);
- ``summary.md``: the setup, the findings, measured against predicted, the per-sweep tables and
  where a dTD variant beats TD: paired log-ratios of the per-seed errors (variant / TD), Holm over the
  table's family (:func:`studies.value_error.tables.td_comparisons`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from studies.runtime.figures import plot_value, tabulated  # sets the Agg backend before pyplot is imported

import matplotlib.pyplot as plt  # noqa: E402

from hjb_toolkit import Box, io, problems  # noqa: E402
from studies.runtime.contract import format_value  # noqa: E402
from studies.value_error.config import AGREEMENT_VERDICTS  # noqa: E402
from studies.value_error.tables import ALPHA, PAIRING, label, td_comparisons  # noqa: E402

#: Significant digits of the numbers in summary.md.
DIGITS = 3
#: The metrics of the markdown comparison table (comparison.csv has every COLUMNS metric).
COMPARED = ("relative_grid", "centred_grid")
_METRIC_NAMES = {"relative_grid": "relative error", "centred_grid": "centred error"}
_SWEEP_AXIS = {"dt": ("dt", "Δt", True), "noise": ("noise", "noise level c (D → c²D)", True),
               "beta": ("beta", "β", False), "samples": ("n_transitions", "transitions", True)}
_STEMS = {"dt": "error_vs_dt", "noise": "error_vs_noise", "beta": "error_vs_beta", "samples": "error_vs_samples"}
_PANELS = (("relative_grid", "relative L² error"), ("h1_grid", "relative H¹-seminorm error"))
_COMPARISON_PANELS = (("relative_grid", "relative L² error"), ("centred_grid", "centred error"),
                      ("h1_grid", "H¹ error"))
_TABLES = (("relative_grid", "Relative L² error on the evaluation grid"),
           ("centred_grid", "Centred error (each function's mean removed, over the centred norm), grid"),
           ("h1_grid", "H¹-seminorm error ‖∇V_θ − ∇V^π‖/‖∇V^π‖, grid"),
           ("relative_train", "Relative L² error weighted by the training states"),
           ("centred_train", "Centred error weighted by the training states"),
           ("h1_train", "H¹-seminorm error weighted by the training states"))


def _num(x) -> str:
    return format_value(float(x), DIGITS)


def _interval(m, lo, hi) -> str:
    return f"{_num(m)} [{_num(lo)}, {_num(hi)}]"


def render(tables: Mapping[str, Sequence[Mapping]], out: Path, config, *, seconds: float | None = None,
           computed: int | None = None, skipped: int | None = None) -> list[Path]:
    """Write every figure and summary.md into ``out`` from ``tables``; returns the figure paths. The
    contract's render signature (`studies.runtime.contract.Render`); ``computed`` and ``skipped``
    (cells) are not shown here."""
    seconds = float("nan") if seconds is None else seconds
    out = Path(out)
    summary, comparison = tables["summary"], tables.get("comparison", [])
    figures = []
    for prob in config.problems:
        for sweep in config.sweeps:
            rows = [r for r in summary if r["problem"] == prob and r["sweep"] == sweep]
            if rows:
                figures += sweep_figure(rows, prob, sweep, config.seeds, out)
        curves = [r for r in tables.get("values", ()) if r["problem"] == prob]
        if curves:
            figures += value_figure(curves, prob, config.dt, out)
        rows = [r for r in comparison if r["problem"] == prob and r["sweep"] == "dt"]
        if rows:
            figures += comparison_figure(rows, prob, config, out)
    io.write_text(out / "summary.md", markdown(config, tables, seconds))
    return figures


# ----------------------------------------------------------------------------- a finished folder

def read_tables(out: str | Path) -> dict[str, list[dict]]:
    """The tables of a finished study folder, those it has (its CSVs, values parsed)."""
    from studies.runtime.rungrid import read_table

    names = ("results", "summary", "values", "predicted", "comparison")
    return {n: read_table(Path(out) / f"{n}.csv") for n in names if (Path(out) / f"{n}.csv").is_file()}


def read_config(out: str | Path):
    """The :class:`~studies.value_error.config.ValueErrorConfig` of a study folder's config.json."""
    import json

    from rl.evaluation import FitConfig
    from studies.value_error.config import ValueErrorConfig

    settings = json.loads((Path(out) / "config.json").read_text())
    settings.pop("study", None)
    tuples = lambda d: {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}  # noqa: E731
    return ValueErrorConfig(fit=FitConfig(**tuples(settings.pop("fit"))), **tuples(settings))


def rerender_summary(out: str | Path) -> Path:
    """Write ``out/summary.md`` again from the folder's CSVs and config.json, with this code: nothing is fitted
    and no figure is drawn (a committed folder keeps no per-group records, so a rerun would fit it again). The
    total time is the one the previous summary.md states (NaN without one)."""
    import re

    out = Path(out)
    old = (out / "summary.md").read_text() if (out / "summary.md").is_file() else ""
    found = re.search(r"Total (\S+) s\.", old)
    seconds = float(found.group(1)) if found else float("nan")
    io.write_text(out / "summary.md", markdown(read_config(out), read_tables(out), seconds))
    return out / "summary.md"


# ----------------------------------------------------------------------------- figures

def _series(rows, col):
    """x-sorted (gmean, low, high) of ``col`` over ``rows``."""
    return tuple(np.array([r[f"{col}_{k}"] for r in rows], float) for k in ("gmean", "low", "high"))


def sweep_figure(rows: Sequence[Mapping], prob: str, sweep: str, seeds: int, out: Path) -> list[Path]:
    """Relative and H¹ errors against the swept setting, one line per loss."""
    xkey, xlabel, logx = _SWEEP_AXIS[sweep]
    name = (lambda r: r["loss"]) if sweep == "beta" else label
    fig, axes = plt.subplots(1, len(_PANELS), figsize=(11, 4))
    for ax, (col, ylabel) in zip(axes, _PANELS):
        for lab in dict.fromkeys(name(r) for r in rows):
            rs = [r for r in rows if name(r) == lab]
            x = np.array([r[xkey] for r in rs], float)
            y, lo, hi = _series(rs, col)
            order = np.argsort(x)
            ax.errorbar(x[order], y[order], yerr=[(y - lo)[order], (hi - y)[order]], marker="o", capsize=3,
                        label=lab)
        if logx:
            ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{prob}: error vs {xlabel} (geometric mean, 95 % log-scale CI, {seeds} seeds)")
    return [Path(p) for p in io.save_figure(fig, out / f"{_STEMS[sweep]}_{problems.file_label(prob)}")]


def value_figure(curves: Sequence[Mapping], prob: str, dt: float, out: Path) -> list[Path]:
    """Learned against exact V at the reference cell, seed 0, one curve per loss (the values table)."""
    dims = sorted((k for k in curves[0] if k.startswith("s") and k[1:].isdigit()), key=lambda k: int(k[1:]))
    fns, region = {}, None
    for name in dict.fromkeys(r["curve"] for r in curves):
        rs = [r for r in curves if r["curve"] == name]
        points = np.array([[r[d] for d in dims] for r in rs], np.float64)
        fns[name] = tabulated(points, np.array([r["value"] for r in rs], np.float64))
        region = region or Box(points.min(axis=0), points.max(axis=0))  # value_points span the region
    return [Path(p) for p in plot_value(fns, region, out / f"value_{problems.file_label(prob)}",
                                         title=f"{prob}: learned vs exact V (Δt={dt:g}, seed 0)") or []]


def _comparison_panel(ax, rs, col, ylabel) -> None:
    rs = [r for r in rs if r["metric"] == col]
    for i, lab in enumerate(dict.fromkeys(label(r) for r in rs)):
        sel = sorted((r for r in rs if label(r) == lab), key=lambda r: r["dt"])
        x = np.array([r["dt"] for r in sel], float)
        pred = np.array([r["predicted"] for r in sel], float)
        m, lo, hi = (np.array([r[k] for r in sel], float) for k in ("measured", "measured_low", "measured_high"))
        stable = np.array([bool(r["stable"]) for r in sel])
        color = f"C{i % 10}"
        ax.plot(x, pred, color=color, lw=1.5, label=f"{lab}")
        ax.plot(x[~stable], pred[~stable], color=color, marker="s", mfc="none", ls="none")
        ax.errorbar(x * 1.04, m, yerr=[m - lo, hi - m], color=color, marker="o", ls="none", capsize=3)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Δt")
    ax.set_ylabel(ylabel + " (grid)")
    ax.grid(True, which="both", alpha=0.3)


def comparison_figure(rows: Sequence[Mapping], prob: str, config, out: Path) -> list[Path]:
    """Measured errors (points, 95 % interval bars) over the predicted ones (lines) against Δt, one
    colour per loss; hollow markers where the predicted flow is unstable."""
    fig, axes = plt.subplots(1, len(_COMPARISON_PANELS), figsize=(15, 4.2), layout="constrained")
    for ax, (col, ylabel) in zip(axes, _COMPARISON_PANELS):
        _comparison_panel(ax, rows, col, ylabel)
    axes[0].plot([], [], color="0.4", lw=1.5, label="line: predicted (rl.expected)")
    axes[0].errorbar([], [], yerr=[], color="0.4", marker="o", ls="none", capsize=3,
                     label=f"points: measured (network, {config.seeds} seeds, 95 % CI)")
    axes[0].plot([], [], color="0.4", marker="s", mfc="none", ls="none", label="predicted flow unstable")
    axes[0].legend(fontsize=7)
    feats = rows[0]["features"]
    fig.suptitle(f"{prob}: measured (MLP {config.fit.hidden}) against predicted ({feats}, ν = fit_value's states)")
    return [Path(p) for p in io.save_figure(fig, out / f"predicted_vs_dt_{problems.file_label(prob)}")]


# ----------------------------------------------------------------------------- summary.md

def markdown(config, tables: Mapping[str, Sequence[Mapping]], seconds: float) -> str:
    """summary.md from the tables."""
    fc = config.fit
    summary = tables["summary"]
    lines = ["# Value-error study: learned critics against the exact V^π", "",
             f"Errors by hjb_toolkit.errors: geometric mean over {config.seeds} seeds with a **95 % t-interval "
             "computed on the log scale** in brackets (so it stays positive). LQ problems against the closed form on "
             "the inner half of the box, others against P2 FEM on the box. Fits: "
             f"{fc.n_updates} Adam updates, batch {fc.batch_size}, {fc.n_paths} paths × {fc.n_steps} steps "
             f"(reference), MLP {fc.hidden} {fc.activation}. Every table gives the transitions per fit. "
             f"Total {format_value(float(seconds), 3)} s.", ""]
    lines += findings(config, summary)
    lines += comparison_markdown(config, tables.get("comparison", []))
    for prob in config.problems:
        for sweep in config.sweeps:
            rs = [r for r in summary if r["problem"] == prob and r["sweep"] == sweep]
            if not rs:
                continue
            xkey, xlabel, _ = _SWEEP_AXIS[sweep]
            lines += [f"## {prob}: {xlabel} sweep", ""]
            for col, title in _TABLES:
                lines += [f"{title}:", ""] + sweep_table(rs, col, xkey, xlabel)
    lines += beats_td_markdown(summary, tables["results"])
    return "\n".join(lines)


def sweep_table(rs, col, xkey, xlabel) -> list[str]:
    """One row per swept value, one column per loss: ``col``'s geometric mean [interval]."""
    labels = list(dict.fromkeys(label(r) for r in rs))
    xs = list(dict.fromkeys(r[xkey] for r in rs))
    lines = ["| " + xlabel + " | transitions | " + " | ".join(labels) + " |", "|---:|---:|" + "---:|" * len(labels)]
    for x in xs:
        cells, counts = [], set()
        for lab in labels:
            m = [r for r in rs if r[xkey] == x and label(r) == lab]
            if m:
                counts.add(m[0]["n_transitions"])
            cells.append(_interval(m[0][f"{col}_gmean"], m[0][f"{col}_low"], m[0][f"{col}_high"]) if m else "")
        lines.append(f"| {x:g} | {', '.join(str(c) for c in sorted(counts))} | " + " | ".join(cells) + " |")
    return lines + [""]


def findings(config, summary) -> list[str]:
    """Per problem: each loss's relative and H¹ error at the largest and smallest Δt of the sweep."""
    rows = [r for r in summary if r["sweep"] == "dt"]
    if not rows:
        return []
    lines = ["## Findings", "",
             "What the expected updates' fixed points are (exact least squares on simulated transitions, ou1d with "
             "quadratic features): README.md (what the normal equations say) and tests/rl/test_fixed_points.py; "
             "MLP fits at larger budgets: docs/results/value-error/ and tests/studies/test_unbiased_dtd_fits.py.", "",
             "Measured here (relative / H¹ error on the grid, geometric mean over "
             f"{config.seeds} seeds, at the largest and the smallest Δt of the sweep, with the transitions used):", ""]
    for prob in config.problems:
        rs = [r for r in rows if r["problem"] == prob]
        if not rs:
            continue
        lo, hi = min(r["dt"] for r in rs), max(r["dt"] for r in rs)
        parts = []
        for lab in dict.fromkeys(label(r) for r in rs):
            a = [r for r in rs if label(r) == lab and r["dt"] == hi][0]
            b = [r for r in rs if label(r) == lab and r["dt"] == lo][0]
            parts.append(f"{lab} {_num(a['relative_grid_gmean'])} / {_num(a['h1_grid_gmean'])} at Δt={hi:g} → "
                         f"{_num(b['relative_grid_gmean'])} / {_num(b['h1_grid_gmean'])} at Δt={lo:g}")
        lines.append(f"- **{prob}** ({rs[0]['n_transitions']} transitions per fit): " + "; ".join(parts) + ".")
    return lines + [""]


def _setting(r) -> tuple:
    return (r["problem"], r["loss"], r["beta"], r["dt"], r["noise"], r["n_paths"])


def _p(p: float) -> str:
    return "—" if not math.isfinite(p) else format_value(float(p), 2)


def family_text(comparisons) -> str:
    """The family of the variant-against-TD comparisons in words: how many, of which variants and settings."""
    variants = list(dict.fromkeys(label(c) for c in comparisons))
    settings = list(dict.fromkeys((c["problem"], c["dt"], c["noise"], c["n_paths"]) for c in comparisons))
    problems_ = list(dict.fromkeys(c["problem"] for c in comparisons))
    return (f"{len(comparisons)} comparisons: {len(variants)} variants ({', '.join(variants)}) against TD at "
            f"{len(settings)} settings of {', '.join(problems_)} (every setting of the sweeps with a TD fit, each once; "
            "the β sweep has no TD)")


def beats_td_markdown(summary, rows) -> list[str]:
    """Where does a dTD variant beat TD? The paired log-ratio per setting (each once), Holm over the
    table's family (:func:`studies.value_error.tables.td_comparisons`)."""
    comparisons = td_comparisons(summary, rows)
    lines = ["## Where does a dTD variant beat TD?", ""]
    if not comparisons:
        return lines + ["No setting has both a TD fit and a variant's.", ""]
    m = comparisons[0]["family"]
    lines += [f"Ratio of geometric means of the relative L² error on the grid, variant / TD (below 1: the variant "
              f"is closer to V^π), paired by seed: {PAIRING}. Interval: the paired t interval of the log-ratios, "
              f"mapped back by exp, at the Bonferroni level 1 − {ALPHA:g}/{m} of the family; p_Holm: the paired "
              f"t-test's p-value, Holm-adjusted over the family. The family: the {family_text(comparisons)}. "
              f"'better' / 'worse' when p_Holm < {ALPHA:g} (family-wise), else 'no difference resolved' (Holm's later "
              "steps are less strict than Bonferroni, so a Holm-significant ratio may have an interval that "
              "touches 1).", "",
              "| problem | sweep | setting | variant | seeds | variant / TD | p | p_Holm | verdict |",
              "|---|---|---|---|---:|---:|---:|---:|---|"]
    tally = {"better": 0, "worse": 0, "no difference resolved": 0, "fewer than 2 seeds": 0}
    for c in comparisons:
        tally[c["verdict"]] += 1
        setting = f"Δt={c['dt']:g}, noise={c['noise']:g}, transitions={c['n_transitions']}"
        lines.append(f"| {c['problem']} | {c['sweep']} | {setting} | {label(c)} | {c['pairs']} | "
                     f"{_interval(c['ratio'], c['low'], c['high'])} | {_p(c['p'])} | {_p(c['p_holm'])} | "
                     f"{c['verdict']} |")
    counts = ", ".join(f"{n} {v}" if v != "no difference resolved" else f"{n} not resolved"
                       for v, n in tally.items() if n or v != "fewer than 2 seeds")
    return lines + ["", f"Verdicts over the family of {m}: {counts}.", ""]


_COMPARISON_INTRO = (
    "Predicted (rl.expected): the fixed point of each loss's exact expected semi-gradient with linear "
    "features ({feats}), ν = the states fit_value trains on (seed 0, at most {points} of them, drawn at random), "
    "infinite samples; its errors are measured exactly as a fit's (same exact value, grid and weighting). "
    "rate: the analyser's rate of the expected flow per unit of simulated time (negative: unstable, the "
    "flow does not reach the fixed point); η_max: its largest stable step; null: dimension of its null "
    "space (dTD: the level of V, which no gradient moves; the prediction keeps θ = 0's level, so compare "
    "the centred error there). Measured: the network (MLP {hidden}, {updates} updates), "
    "geometric mean over {seeds} seeds [95 % log-scale interval]. ratio = measured/predicted; "
    "verdict: **agrees** when the prediction lies inside the measured interval, else **measured above** "
    "/ **measured below**. What can separate them: finite samples and a finite optimisation (measured "
    "above, shrinking with transitions), and the network not being a linear class (a semi-gradient "
    "method's fixed point depends on the class; it can fall either side).")


def comparison_markdown(config, comparison) -> list[str]:
    """The per-loss, per-Δt table, one sentence per disagreement, and the verdict tally."""
    if not comparison:
        return []
    intro = _COMPARISON_INTRO.format(feats=comparison[0]["features"], points=config.predicted_points,
                                     hidden=config.fit.hidden, updates=config.fit.n_updates, seeds=config.seeds)
    lines = ["## Measured against predicted", "", intro, ""]
    dt_rows = [r for r in comparison if r["sweep"] == "dt"]
    for prob in config.problems:
        rs = [r for r in dt_rows if r["problem"] == prob]
        if rs:
            lines += comparison_table(prob, rs)
    sentences = [sentence(r) for r in dt_rows if r["metric"] in COMPARED and r["verdict"] in AGREEMENT_VERDICTS[1:3]]
    if sentences:
        lines += ["Where they disagree (Δt sweep):", ""] + sentences + [""]
    lines += ["Verdicts over every compared setting (all sweeps, each setting once; comparison.csv has every "
              "metric):", ""]
    for col in COMPARED:
        # a setting shared by two sweeps (the reference Δt and paths) is one row of each: count it once
        rs = list({_setting(r): r for r in comparison if r["metric"] == col}.values())
        tally = {v: sum(r["verdict"] == v for r in rs) for v in AGREEMENT_VERDICTS}
        lines.append(f"- {_METRIC_NAMES[col]}: " + ", ".join(f"{n} {v}" for v, n in tally.items() if n)
                     + f" (of {len(rs)}).")
    return lines + [""]


def comparison_table(prob: str, rs) -> list[str]:
    """One row per loss and Δt of the Δt sweep: predicted, measured, ratio and verdict per COMPARED metric."""
    head = " | ".join(f"{_METRIC_NAMES[c]}: predicted | measured | ratio | verdict" for c in COMPARED)
    lines = [f"### {prob}: Δt sweep", "", f"| loss | Δt | transitions | rate | η_max | null | {head} |",
             "|---|---:|---:|---:|---:|---:|" + "---:|---:|---:|---|" * len(COMPARED)]
    for r in (r for r in rs if r["metric"] == COMPARED[0]):
        cells = []
        for col in COMPARED:
            c = next(x for x in rs if x["metric"] == col and _setting(x) == _setting(r))
            cells.append(f"{_num(c['predicted'])} | {_interval(c['measured'], c['measured_low'], c['measured_high'])} "
                         f"| {_num(c['ratio'])} | {c['verdict']}")
        lines.append(f"| {label(r)} | {r['dt']:g} | {r['n_transitions']} | {_num(r['rate'])} | {_num(r['eta_max'])} "
                     f"| {r['null_dim']} | " + " | ".join(cells) + " |")
    return lines + [""]


def sentence(r) -> str:
    """One disagreement of the Δt sweep in words."""
    side = "below" if r["verdict"] == "measured above" else "above"
    unstable = "" if r["stable"] else "; the predicted flow is unstable: expected SGD would not reach that fixed point"
    return (f"- {r['problem']}, {label(r)}, Δt={r['dt']:g} ({r['n_transitions']} transitions): the network's "
            f"{_METRIC_NAMES[r['metric']]} {_interval(r['measured'], r['measured_low'], r['measured_high'])} is "
            f"{_num(r['ratio'])}× the predicted {_num(r['predicted'])} (the prediction lies {side} the interval"
            f"{unstable}).")


__all__ = ["COMPARED", "beats_td_markdown", "comparison_figure", "comparison_markdown", "family_text", "findings", "markdown",
           "read_config", "read_tables", "render", "rerender_summary", "sweep_figure", "sweep_table", "value_figure"]
