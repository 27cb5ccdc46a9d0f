"""Figures and summary.md of the dimension study, from its tables only (studies.dimension.tables).

- ``error_vs_d_<family>.png``: the geometric-mean relative L² error against d (log-log), one panel per
  (Δt, N), one line per method, with the log-scale intervals as error bars;
- ``n_to_target_<family>.png``: N* to reach 5 % against d, per Δt (methods that never reach it on the
  grid are left out of the panel and listed in summary.md);
- ``seconds_vs_d_<family>.png``: the median wall time per fit against d (log-log), per method;
- ``summary.md``: the headline, the winners table with the paired intervals and Holm, the crossover,
  the cost and the refusals.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

from studies.dimension.config import METHODS, TARGET_ERROR
from studies.dimension.tables import headline
from studies.runtime.contract import format_value
from hjb_toolkit.io import save_figure

_STYLE = {"least-squares": "-", "model-based": "--", "network": ":"}


def _plt():
    from studies.runtime.figures import pyplot

    return pyplot()


def _color(m: str) -> str:
    """One colour per method in every figure."""
    return f"C{list(METHODS).index(m) % 10}"


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)


def _by(rows, *keys):
    out = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def _error_vs_d(summary, out: Path) -> list[Path]:
    plt = _plt()
    figs = []
    for (prob,), rs in _by(summary, "problem").items():
        panels = sorted({(r["dt"], r["n_transitions"]) for r in rs})
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False, sharey=True)
        for ax, (dt, n) in zip(axes[0], panels):
            for (m,), ms in _by([r for r in rs if r["dt"] == dt and r["n_transitions"] == n], "method").items():
                ms = sorted((r for r in ms if math.isfinite(r["error"])), key=lambda r: r["d"])
                if not ms:
                    continue
                d = [r["d"] for r in ms]
                e = [r["error"] for r in ms]
                lo = [max(r["error"] - r["error_low"], 0) if math.isfinite(r["error_low"]) else 0 for r in ms]
                hi = [max(r["error_high"] - r["error"], 0) if math.isfinite(r["error_high"]) else 0 for r in ms]
                ax.errorbar(d, e, yerr=[lo, hi], marker="o", ms=3, capsize=2, label=m, color=_color(m),
                            linestyle=_STYLE.get(METHODS[m].family, "-"))
            ax.axhline(TARGET_ERROR, color="grey", lw=0.6)
            if len({r["d"] for r in rs}) > 1:
                ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{prob}: Δt={dt:g}, N={n:.0e}", fontsize=9)
            ax.set_xlabel("d")
        axes[0][0].set_ylabel("relative L² error (held-out)")
        _legend(max(axes[0], key=lambda a: len(a.get_legend_handles_labels()[0])))
        figs += save_figure(fig, out / f"error_vs_d_{prob}")
    return figs


def _n_to_target(table, out: Path) -> list[Path]:
    plt = _plt()
    figs = []
    for (prob,), rs in _by(table, "problem").items():
        dts = sorted({r["dt"] for r in rs})
        fig, axes = plt.subplots(1, len(dts), figsize=(4.5 * len(dts), 3.6), squeeze=False, sharey=True)
        for ax, dt in zip(axes[0], dts):
            for (m,), ms in _by([r for r in rs if r["dt"] == dt and r["reached"]], "method").items():
                ms = sorted(ms, key=lambda r: r["d"])
                ax.plot([r["d"] for r in ms], [r["n_star"] for r in ms], marker="o", ms=3, label=m, color=_color(m),
                        linestyle=_STYLE.get(METHODS[m].family, "-"))
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{prob}: N to {TARGET_ERROR:.0%} error, Δt={dt:g}", fontsize=9)
            ax.set_xlabel("d")
        axes[0][0].set_ylabel("N*")
        _legend(axes[0][-1])
        figs += save_figure(fig, out / f"n_to_target_{prob}")
    return figs


def _seconds_vs_d(cost, out: Path) -> list[Path]:
    plt = _plt()
    figs = []
    for (prob,), rs in _by(cost, "problem").items():
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for (m,), ms in _by(rs, "method").items():
            ms = sorted((r for r in ms if math.isfinite(r["median_seconds"])), key=lambda r: r["d"])
            if ms:
                ax.plot([r["d"] for r in ms], [r["median_seconds"] for r in ms], marker="o", ms=3, label=m, color=_color(m),
                        linestyle=_STYLE.get(METHODS[m].family, "-"))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("d")
        ax.set_ylabel("median wall seconds per fit")
        ax.set_title(f"{prob}: cost against d", fontsize=9)
        _legend(ax)
        figs += save_figure(fig, out / f"seconds_vs_d_{prob}")
    return figs


def _f(v) -> str:
    return format_value(v, 3)


def _summary_md(tables, out: Path, settings: dict) -> Path:
    lines = ["# Dimension study", ""]
    if settings.get("partial"):
        lines += [f"**Partial:** {settings['partial']} cells of the grid in config.json were not computed "
                  f"(a run stopped early; tables from the finished cells only).", ""]
    lines += ["## Headline", ""] + [f"- {k}: {_f(v)}" for k, v in headline(tables).items()] + [""]
    lines += ["## Winners (geometric mean over seeds; ratio runner-up/winner, paired 95 % t-interval on the "
              "per-seed log-ratios; Holm over every row of this table)", "",
              "| family | d | Δt | N | winner | error | runner-up | ratio [95 %] | Holm p | resolved |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in tables.get("winners", []):
        lines.append(f"| {r['problem']} | {r['d']} | {r['dt']:g} | {r['n_transitions']} | {r['winner']} | "
                     f"{_f(r['error'])} | {r['runner_up']} | {_f(r['ratio'])} [{_f(r['ratio_low'])}, "
                     f"{_f(r['ratio_high'])}] | {_f(r['holm_p'])} | {r['resolved']} |")
    lines += ["", "## Model-free against model-based (best of each; ratio > 1: model-free better; Holm over "
              "this table)", "",
              "| family | Δt | N | d | best model-free | error | best model-based | error | ratio [95 %] | Holm p | "
              "crossover d |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(tables.get("crossover", []), key=lambda r: (r["problem"], r["dt"], r["n_transitions"], r["d"])):
        lines.append(f"| {r['problem']} | {r['dt']:g} | {r['n_transitions']} | {r['d']} | {r['best_model_free']} | "
                     f"{_f(r['model_free_error'])} | {r['best_model_based']} | {_f(r['model_based_error'])} | "
                     f"{_f(r['ratio_based_over_free'])} [{_f(r['ratio_low'])}, {_f(r['ratio_high'])}] | "
                     f"{_f(r['holm_p'])} | {r['crossover_d'] if r['crossover_d'] != '' else 'none'} |")
    lines += ["", f"## N to reach {TARGET_ERROR:.0%} (N*: log-log interpolation on the grid; ≤: reached at its smallest N)", "",
              "| family | d | Δt | method | reached | N* | smallest error |", "|---|---|---|---|---|---|---|"]
    for r in tables.get("n_to_target", []):
        lines.append(f"| {r['problem']} | {r['d']} | {r['dt']:g} | {r['method']} | {r['reached']} | "
                     f"{'≤ ' if r.get('at_smallest_n') else ''}{_f(r['n_star'])} | {_f(r['smallest_error'])} |")
    lines += ["", "## Cost per fit (wall seconds and peak resident MB above the method's start, medians)", "",
              "| family | d | method | fits | median s | max s | median peak MB | refused cells |",
              "|---|---|---|---|---|---|---|---|"]
    for r in tables.get("cost", []):
        lines.append(f"| {r['problem']} | {r['d']} | {r['method']} | {r['fits']} | {_f(r['median_seconds'])} | "
                     f"{_f(r['max_seconds'])} | {_f(r['median_peak_mb'])} | {r['refused']} |")
    reasons = sorted({(r["problem"], r["d"], r["method"], r["failure"]) for r in tables.get("results", [])
                      if r.get("failure")})
    if reasons:
        lines += ["", "## Failures and refusals (first reason per family, d, method)", ""]
        seen = set()
        for p, d, m, why in reasons:
            if (p, d, m) not in seen:
                seen.add((p, d, m))
                lines.append(f"- {p} d={d} {m}: {why}")
    lines += ["", f"Run: {_f(settings.get('seconds', math.nan))} s, {settings.get('computed', '?')} cells computed, "
              f"{settings.get('skipped', '?')} finished earlier.", ""]
    path = out / "summary.md"
    path.write_text("\n".join(lines))
    return path


def render(tables, out, config=None, *, seconds=None, computed=None, skipped=None) -> list[Path]:
    """Figures (PNG and PDF) and summary.md into ``out`` from the tables (module docstring)."""
    out = Path(out)
    missing = tables.get("missing", [{}])[0].get("missing_cells", 0) if tables.get("missing") else 0
    settings = dict(seconds=seconds if seconds is not None else math.nan, computed=computed, skipped=skipped,
                    partial=missing)
    figs = []
    figs += _error_vs_d(tables.get("summary", []), out)
    figs += _n_to_target(tables.get("n_to_target", []), out)
    figs += _seconds_vs_d(tables.get("cost", []), out)
    _summary_md(tables, out, settings)
    return [f for f in figs if str(f).endswith(".png")]


__all__ = ["render"]
