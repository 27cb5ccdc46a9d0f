"""Figures and summary.md of the sample-efficiency study, drawn from its tables alone.

:func:`render` takes the tables of :func:`studies.sample_efficiency.make_tables` (or the CSVs read back
by :func:`read_tables`) and writes

- ``error_vs_n_<problem>``: relative L² and H¹ errors (grid) against N, log-log, one panel per Δt, one
  line per method (geometric mean over seeds, 95 % log-scale interval), with an N^{−1/2} guide;
- ``error_vs_dt_<problem>``: relative error against Δt, one panel per N (PhiBE's trade-off);
- ``summary.md``: the setup, the winners, the slopes next to PhiBE's predictions, the best Δt per N.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from hjb_toolkit import io, problems
from studies.runtime.figures import pyplot
from studies.sample_efficiency.tables import headline as make_headline

TABLES = ("results", "summary", "n_slopes", "dt_slopes", "tradeoff", "winners")
_FAMILY_STYLE = {"network": ":", "least-squares": "-", "model-based": "--"}
_PANELS = (("relative_grid", "relative L² error (grid)"), ("h1_grid", "relative H¹ error (grid)"))


def _parse(value: str):
    if value in ("True", "False"):
        return value == "True"
    try:
        f = float(value)
    except ValueError:
        return value
    return int(f) if f.is_integer() and "." not in value and "e" not in value.lower() and "n" not in value else f


def read_tables(out: str | Path) -> dict[str, list[dict]]:
    """The study's CSVs in ``out`` as tables (numbers parsed; missing tables empty)."""
    tables = {}
    for name in TABLES:
        path = Path(out) / f"{name}.csv"
        if not path.is_file():
            tables[name] = []
            continue
        with open(path, newline="") as f:
            tables[name] = [{k: _parse(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return tables


def _g(x) -> str:
    if isinstance(x, str):
        return x
    x = float(x)
    return f"{x:.3g}" if math.isfinite(x) else "–"


def _n(n) -> str:
    n = int(n)
    e = int(round(math.log10(n))) if n > 0 else 0
    return f"10^{e}" if 10**e == n else f"{n:,}"


def _methods(rows) -> list[str]:
    return list(dict.fromkeys(r["method"] for r in rows))


def _style(rows, name):
    fam = next(r["family"] for r in rows if r["method"] == name)
    return _FAMILY_STYLE.get(fam, "-")


def _colors(names) -> dict[str, str]:
    return {m: f"C{i % 10}" for i, m in enumerate(names)}


def figure_error_vs_n(summary: Sequence[Mapping], problem: str, out: Path) -> list[Path]:
    rows = [r for r in summary if r["problem"] == problem]
    dts = sorted({r["dt"] for r in rows}, reverse=True)
    names = _methods(rows)
    colors = _colors(names)
    fig, axes = pyplot().subplots(len(_PANELS), len(dts), figsize=(4.6 * len(dts), 3.8 * len(_PANELS)), squeeze=False,
                             layout="constrained")
    for j, dt in enumerate(dts):
        for i, (col, label) in enumerate(_PANELS):
            ax = axes[i, j]
            for name in names:
                rs = sorted((r for r in rows if r["method"] == name and r["dt"] == dt), key=lambda r: r["n_transitions"])
                if not rs:
                    continue
                x = np.array([r["n_transitions"] for r in rs], float)
                y = np.array([r[f"{col}_gmean"] for r in rs], float)
                lo = np.array([r[f"{col}_low"] for r in rs], float)
                hi = np.array([r[f"{col}_high"] for r in rs], float)
                ax.errorbar(x, y, yerr=[np.maximum(y - lo, 0), np.maximum(hi - y, 0)], color=colors[name],
                            ls=_style(rows, name), marker="o", ms=3, capsize=2, label=name)
            xs = sorted({r["n_transitions"] for r in rows if r["dt"] == dt})
            ys = [r[f"{col}_gmean"] for r in rows if r["dt"] == dt and r["n_transitions"] == xs[0]] if xs else []
            ys = [y for y in ys if np.isfinite(y) and y > 0]
            if len(xs) > 1 and ys:
                y0 = float(np.exp(np.median(np.log(ys))))
                ax.plot(xs, [y0 * (x / xs[0]) ** -0.5 for x in xs], color="0.5", lw=1, ls="-.", label="∝ N^(−1/2)")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.set_xlabel("transitions N")
            ax.set_ylabel(label)
            ax.set_title(f"Δt = {dt:g}")
    _legend(fig, axes)
    fig.suptitle(f"{problem}: error against N (geometric mean over seeds, 95 % log-scale interval; "
                 "solid: least squares, dashed: model-based, dotted: networks)", fontsize=10)
    return [Path(p) for p in io.save_figure(fig, out / f"error_vs_n_{problems.file_label(problem)}")]


def figure_error_vs_dt(summary: Sequence[Mapping], problem: str, out: Path) -> list[Path]:
    rows = [r for r in summary if r["problem"] == problem]
    sizes = sorted({r["n_transitions"] for r in rows})
    if len({r["dt"] for r in rows}) < 2:
        return []
    names = _methods(rows)
    colors = _colors(names)
    fig, axes = pyplot().subplots(1, len(sizes), figsize=(4.2 * len(sizes), 3.8), squeeze=False, layout="constrained")
    for ax, n in zip(axes[0], sizes):
        for name in names:
            rs = sorted((r for r in rows if r["method"] == name and r["n_transitions"] == n), key=lambda r: r["dt"])
            if len(rs) < 2:
                continue
            x = np.array([r["dt"] for r in rs], float)
            y = np.array([r["relative_grid_gmean"] for r in rs], float)
            lo = np.array([r["relative_grid_low"] for r in rs], float)
            hi = np.array([r["relative_grid_high"] for r in rs], float)
            ax.errorbar(x, y, yerr=[np.maximum(y - lo, 0), np.maximum(hi - y, 0)], color=colors[name],
                        ls=_style(rows, name), marker="o", ms=3, capsize=2, label=name)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlabel("Δt")
        ax.set_ylabel("relative L² error (grid)")
        ax.set_title(f"N = {_n(n)}")
    _legend(fig, axes)
    fig.suptitle(f"{problem}: error against Δt at fixed N (PhiBE's trade-off: the best Δt should not grow with N)",
                 fontsize=10)
    return [Path(p) for p in io.save_figure(fig, out / f"error_vs_dt_{problems.file_label(problem)}")]


def _legend(fig, axes) -> None:
    """One legend for the whole figure: every method of any panel, once."""
    entries = {}
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(lab, h)
    fig.legend(list(entries.values()), list(entries), loc="outside right upper", fontsize=7)


def _table(caption: str, header: str, align: str, rows: Sequence, row: Callable[..., str]) -> list[str]:
    """A captioned markdown table's lines: the caption, a blank line, the header and alignment rows,
    ``row(r)`` for each of ``rows``, a blank line; none when ``rows`` is empty."""
    return [caption, "", header, align, *map(row, rows), ""] if rows else []


def _ci(m, lo, hi) -> str:
    return f"{_g(m)} [{_g(lo)}, {_g(hi)}]"


def run_settings(config, **run) -> dict:
    """What the setup lines of summary.md read: the config's fields and the run's facts that are given
    (empty without a config)."""
    if config is None:
        return {}
    fields = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    return {**fields, **{k: v for k, v in run.items() if v is not None}}


def markdown(tables: Mapping[str, Sequence[Mapping]], settings: Mapping | None = None,
             headline: Mapping[str, str] | None = None) -> str:
    """summary.md from the tables (``settings``: the run's config and timing, for the setup lines)."""
    settings = dict(settings or {})
    summary = tables.get("summary", [])
    headline = make_headline(tables) if headline is None else headline
    lines = ["# Sample efficiency: networks, least squares with features, and learning the model", ""]
    lines += _setup_lines(tables, settings)
    lines += ["## Headline: the winner per problem and Δt at the largest N (relative L² error on the whole box)", "",
              *[f"- **{k}**: {v}" for k, v in headline.items()], ""]
    lines += _PREDICTIONS
    for prob in dict.fromkeys(r["problem"] for r in summary):
        lines += _problem_lines(tables, prob)
    if summary:
        lines += _cost_lines(summary)
    return "\n".join(lines)


def _setup_lines(tables: Mapping[str, Sequence[Mapping]], settings: dict) -> list[str]:
    """What is compared and how, the run's settings, and the command for the whole grid."""
    results, summary = tables.get("results", []), tables.get("summary", [])
    steps = results[0]["steps_per_path"] if results else settings.get("steps_per_path", "?")
    seeds = max((r["n_seeds"] for r in summary), default=0)
    lines = [
        "Given the same N transitions at step Δt, which is more accurate: learning V directly (TD and the "
        "dTD family as networks), least squares with polynomial features (LSTD, PhiBE-1/2), or learning "
        "the drift and diffusion and solving the fitted HJB by FEM (model-based)? "
        f"Data: seed k gives N/{steps} paths of {steps} Euler–Maruyama steps started uniformly in the box, "
        "the same transitions for every method of a cell (ds-dTD also gets a second successor of each "
        "state). Error: relative L² error against the exact V^π (P2 FEM on the box, for every problem) on "
        "the uniform grid of the WHOLE box — the headline's and the winners' region; the inner half of the box "
        "is beside it in every table (`*_inner`, `*_train_inner`; every metric — centred, H¹, "
        "training-weighted — is in results.csv and summary.csv); geometric mean over "
        f"{seeds} seeds with a 95 % t-interval on the log scale in brackets.", ""]
    if settings:
        lines += _settings_lines(settings)
    if settings and (set(settings.get("network_problems") or ()) < set(settings.get("problems") or ())
                     or set(settings.get("network_dts") or ()) < set(settings.get("dts") or ())):
        lines += ["The networks ran on a subset of the grid (above); the whole grid for them too: `hjbtk study "
                  "sample-efficiency --network-problems " + " ".join(settings.get("problems") or ())
                  + " --network-dts " + " ".join(f"{d:g}" for d in settings.get("dts") or ())
                  + " --network-sizes " + " ".join(str(n) for n in settings.get("sizes") or ())
                  + " --out OUT2` (into a new folder: a folder holds one grid; the same command again resumes it).", ""]
    return lines


def _settings_lines(settings: dict) -> list[str]:
    nets = settings.get("network_problems") or ()
    return [f"Settings: features of degree {settings.get('feature_degree_1d')} (1-D) / "
            f"{settings.get('feature_degree_2d')} (2-D); model class polynomials of degree "
            f"{settings.get('identify_degree')} (and linear-Gaussian for LQ problems), walls "
            f"{settings.get('identify_walls', 'drop')!r} (hjb_toolkit.identify); masked reflected rows: "
            f"{settings.get('mask_reflected')}; ridge {settings.get('ridge')}; networks "
            f"{', '.join(settings.get('network_methods') or ())} on {', '.join(nets) or 'none'} at Δt "
            f"{', '.join(f'{d:g}' for d in settings.get('network_dts') or ())}, MLP "
            f"{tuple(settings.get('network_hidden') or ())}, {settings.get('network_updates')} Adam updates of "
            f"batch {settings.get('network_batch')}. This run: {settings.get('computed', '?')} cells computed, "
            f"{settings.get('skipped', '?')} finished earlier, {float(settings.get('seconds', math.nan)):.0f} s.",
            ""]


_PREDICTIONS = [
    "What PhiBE (Zhu, arXiv 2405.12535) predicts, and what is compared: (1) at fixed Δt the error "
    "falls like N^{−1/2} while the sample error dominates, to a floor O(Δt) for first-order methods "
    "(LSTD, PhiBE-1, model order 1, the networks) and O(Δt²) for second order (PhiBE-2, model order 2), "
    "plus the class's misspecification — compared: the fitted slope of log error on log N per seed, "
    "t-interval over seeds, against −½; (2) the sample error scales like (NΔt)^{−1/2} (sample "
    "complexity O(Δt^{−1}) against O(Δt^{−4}) of earlier continuous-time methods): at fixed N the slope "
    "of log error on log Δt is −½ where sampling dominates and +order at the floor; (3) the best Δt "
    "for a fixed N, Δt* ∝ N^{−1/(2·order+1)}, should not grow with N.", ""]


def _problem_lines(tables: Mapping[str, Sequence[Mapping]], prob: str) -> list[str]:
    """The section of one problem: its figure, winners, N-slopes, Δt-slopes and best Δt."""
    inner = {(r["method"], r["dt"], r["n_transitions"]): r.get("relative_inner_gmean", math.nan)
             for r in _rows(tables, "summary", prob)}
    ws = [dict(w, inner=inner.get((w["winner"], w["dt"], w["n_transitions"]), math.nan),
               runner_up_inner=inner.get((w["runner_up"], w["dt"], w["n_transitions"]), math.nan))
          for w in sorted(_rows(tables, "winners", prob), key=lambda w: (-w["dt"], w["n_transitions"]))]
    return [f"## {prob}", "", f"![error vs N](error_vs_n_{problems.file_label(prob)}.png)", "",
            *_table("Winner per Δt and N on the whole box (ratio = runner-up/winner, 95 % interval; best of each "
                    "family), and the same two methods' errors on the inner half of the box:",
                    "| Δt | N | winner | error (box) | runner-up | ratio | resolved | best per family | winner, "
                    "runner-up (inner half) |",
                    "|---:|---:|---|---:|---|---:|---|---|---|", ws, _winner_row),
            *_table("Slope of log error on log N (predicted −½ where sampling dominates):",
                    "| method | Δt | N range | slope [95 %] | verdict | error at min N → max N |",
                    "|---|---:|---|---:|---|---|", _rows(tables, "n_slopes", prob), _n_slope_row),
            *_dt_lines(tables, prob)]


def _dt_lines(tables: Mapping[str, Sequence[Mapping]], prob: str) -> list[str]:
    """One problem's Δt-slopes (with the error-vs-Δt figure) and best Δt per method and N."""
    ds, to = _rows(tables, "dt_slopes", prob), _rows(tables, "tradeoff", prob)
    lines = [f"![error vs Δt](error_vs_dt_{problems.file_label(prob)}.png)", ""] if ds else []
    lines += _table("Slope of log error on log Δt at fixed N (−½: sample-dominated; +order: the discretisation "
                    "floor):", "| method | order | N | slope [95 %] | verdict |", "|---|---:|---:|---:|---|",
                    ds, _dt_slope_row)
    if to:
        lines += _table("Best Δt per method and N (resolved: its interval lies below every other Δt's):",
                        "| method | N | best Δt | error | runner-up Δt (error) | resolved |",
                        "|---|---:|---:|---:|---|---|", to, _tradeoff_row) + [_tradeoff_sentence(to), ""]
    return lines


def _rows(tables: Mapping[str, Sequence[Mapping]], name: str, prob: str) -> list[Mapping]:
    """The rows of table ``name`` for problem ``prob``."""
    return [r for r in tables.get(name, []) if r["problem"] == prob]


def _winner_row(w: Mapping) -> str:
    return (f"| {w['dt']:g} | {_n(w['n_transitions'])} | {w['winner']} | {_g(w['error'])} | {w['runner_up']} | "
            f"{_ci(w['ratio'], w['ratio_low'], w['ratio_high'])} | {'yes' if w['resolved'] else 'no'} | "
            f"{w['best_per_family']} | {_g(w.get('inner', math.nan))}, {_g(w.get('runner_up_inner', math.nan))} |")


def _n_slope_row(r: Mapping) -> str:
    return (f"| {r['method']} | {r['dt']:g} | {_n(r['n_min'])}–{_n(r['n_max'])} | "
            f"{_ci(r['slope'], r['slope_low'], r['slope_high'])} | {r['verdict']} | "
            f"{_g(r['error_at_n_min'])} → {_g(r['error_at_n_max'])} |")


def _dt_slope_row(r: Mapping) -> str:
    return (f"| {r['method']} | {r['order']} | {_n(r['n_transitions'])} | "
            f"{_ci(r['slope'], r['slope_low'], r['slope_high'])} | {r['verdict']} |")


def _tradeoff_row(r: Mapping) -> str:
    return (f"| {r['method']} | {_n(r['n_transitions'])} | {r['best_dt']:g} | {_ci(r['error'], r['low'], r['high'])} | "
            f"{r['runner_up_dt']:g} ({_g(r['runner_up_error'])}) | {'yes' if r['resolved'] else 'no'} |")


def _cost_lines(summary: Sequence[Mapping]) -> list[str]:
    cost = {}
    for r in summary:
        cost.setdefault((r["problem"], r["family"], r["n_transitions"]), []).append(r["seconds_per_fit"])
    return ["## Cost", "", *_table("Mean seconds per fit (one seed) by problem, family and N:",
                                   "| problem | family | N | seconds per fit |", "|---|---|---:|---:|",
                                   sorted(cost.items()), _cost_row)]


def _cost_row(item) -> str:
    (p, f, n), v = item
    return f"| {p} | {f} | {_n(n)} | {np.mean(v):.3g} |"


def _tradeoff_sentence(rows) -> str:
    """Per method: the best Δt as N grows, and whether it never grows (PhiBE's trade-off)."""
    parts = []
    for name in dict.fromkeys(r["method"] for r in rows):
        rs = sorted((r for r in rows if r["method"] == name), key=lambda r: r["n_transitions"])
        seq = [r["best_dt"] for r in rs]
        monotone = all(b <= a for a, b in zip(seq, seq[1:]))
        parts.append(f"{name} {' → '.join(f'{d:g}' for d in seq)}" + ("" if monotone else " (grows)"))
    return "Best Δt as N grows: " + "; ".join(parts) + "."


def render(tables: Mapping[str, Sequence[Mapping]], out: str | Path, config=None, *, seconds: float | None = None,
           computed: int | None = None, skipped: int | None = None) -> list[Path]:
    """Write the figures and summary.md into ``out`` from the tables; returns the figure paths (PNG and
    PDF). The contract's render signature (`studies.runtime.contract.Render`): the config (a
    `SampleEfficiencyConfig` or its dict; None: no setup lines) and this run's wall time and cells
    computed / finished earlier go into the setup lines of summary.md."""
    out = Path(out)
    settings = run_settings(config, seconds=seconds, computed=computed, skipped=skipped)
    summary = tables.get("summary", [])
    figures: list[Path] = []
    for prob in dict.fromkeys(r["problem"] for r in summary):
        figures += figure_error_vs_n(summary, prob, out)
        figures += figure_error_vs_dt(summary, prob, out)
    pyplot().close("all")
    io.write_text(out / "summary.md", markdown(tables, settings))
    return figures


__all__ = ["figure_error_vs_dt", "figure_error_vs_n", "markdown", "read_tables", "render", "run_settings", "TABLES"]
