"""Figures and summary.md of the locomotion study (`studies.locomotion`), drawn from its tables alone.

:func:`render` takes the tables of :func:`studies.locomotion.make_tables` (or the CSVs read back by
:func:`read_tables`) and the config, and writes

- ``figure1``: the paper's Figure 1 (rows: environments, columns: noise levels, mean ± std over seeds
  per critic, from ``curves.csv``); ``ablation_<axis>`` per ablation axis with two values;
- ``performance_profiles`` (rliable) from the per-seed AUCs of ``runs.csv``;
- ``critic_accuracy`` from ``accuracy_curves.csv`` when the runs checked their critics;
- ``summary.md``: per run the final return and AUC, β critics − TD, the ablations, the aggregates,
  the power table and the critic accuracy.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from hjb_toolkit.io import save_figure, write_text
from rl import losses as rl_losses
from studies.locomotion.config import ABLATIONS, POWER_EFFECTS, Run, paper_elsewhere
from studies.locomotion.tables import paired_power_rows
from studies.runtime.contract import format_value
from studies.runtime.rungrid import FINAL_FRACTION, mean_text, read_table
from studies.runtime.stats import holm, paired_difference_interval, performance_profile

TABLES = ("runs", "aggregates", "power", "critic_accuracy", "curves", "accuracy_curves", "run_info")
_RUN_FIELDS = tuple(f.name for f in dataclasses.fields(Run))


def read_tables(out: str | Path) -> dict[str, list[dict]]:
    """The tables of a finished study folder (those it has)."""
    return {name: read_table(Path(out) / f"{name}.csv") for name in TABLES if (Path(out) / f"{name}.csv").is_file()}


def run_of(row: Mapping) -> Run:
    """The grid's run of a table row (its run fields)."""
    return Run(**{k: (float(row[k]) if k == "noise" else row[k]) for k in _RUN_FIELDS})


def per_run(tables: Mapping) -> dict[str, dict]:
    """{run key: {"final_return": per seed, "auc": per seed, "steps_per_second"}} from ``runs.csv`` and
    ``run_info.csv``."""
    done: dict[str, dict] = {}
    for r in tables["runs"]:
        d = done.setdefault(run_of(r).key, {"final_return": [], "auc": []})
        d["final_return"].append(float(r["final_return"]))
        d["auc"].append(float(r["auc"]))
    for r in tables.get("run_info", ()):
        d = done.setdefault(run_of(r).key, {})
        d["steps_per_second"] = float(r["steps_per_second"])
        d["diverged"] = r.get("diverged") or ""
    return done


def _noise(x) -> str:
    return format_value(float(x))


# ----------------------------------------------------------------------------- figures

def _curves(curves: Sequence[Mapping]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{run key: (x, mean, std)} of ``curves.csv``."""
    out: dict[str, list] = {}
    for r in curves:
        out.setdefault(run_of(r).key, []).append((float(r["x"]), float(r["mean"]), float(r["std"])))
    return {k: tuple(np.asarray(c) for c in zip(*v)) for k, v in out.items()}


def figure_grid(curves: Mapping, runs: list[Run], config, stem: Path, title: str) -> list[Path]:
    envs = [e for e in config.envs if any(c.env == e for c in runs)]
    noises = sorted({c.noise for c in runs})
    fig = Figure(figsize=(3.6 * len(noises), 2.8 * len(envs)))
    axes = fig.subplots(len(envs), len(noises), squeeze=False, sharex=True)
    for r, env in enumerate(envs):
        for k, noise in enumerate(noises):
            ax = axes[r][k]
            for run in (c for c in runs if c.env == env and c.noise == noise):
                x, m, s = curves[run.key]
                color = critic_color(run.critic)
                ax.plot(x, m, color=color, label=run.label)
                ax.fill_between(x, m - s, m + s, color=color, alpha=0.2, linewidth=0)
            if r == 0:
                ax.set_title(f"noise coef = {_noise(noise)}")
            if k == 0:
                ax.set_ylabel(f"{env}\nepisodic return")
            if r == len(envs) - 1:
                ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{title} — mean ± std over {config.seeds} seeds")
    fig.tight_layout()
    return save_figure(fig, stem)


def figure_ablation(curves: Mapping, runs: list[Run], attr: str, stem: Path) -> list[Path]:
    """One panel per (env, noise, β critic) that has the alternative of ``attr``: both variants, and
    the TD run(s) of the same cell as reference (not for the dTD target, which TD does not have)."""
    other = ABLATIONS[attr][1]
    groups = sorted({(c.env, c.noise, c.critic) for c in runs if c.critic != "td" and getattr(c, attr) == other})
    fig = Figure(figsize=(3.8 * max(1, len(groups)), 3))
    axes = fig.subplots(1, max(1, len(groups)), squeeze=False)
    for ax, (env, noise, critic) in zip(axes[0], groups):
        for run in runs:
            if (run.env, run.noise) != (env, noise) or not paper_elsewhere(run, attr):
                continue
            if run.critic == critic or (run.critic == "td" and attr != "dtd_target"):
                x, m, s = curves[run.key]
                label = run.label if attr == "ppo_settings" else f"{run.critic}, {attr}={getattr(run, attr)}"
                ax.plot(x, m, label=label)
                ax.fill_between(x, m - s, m + s, alpha=0.15, linewidth=0)
        ax.set_title(f"{env}, noise {_noise(noise)}, {critic}", fontsize=9)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, stem)


def figure_profiles(runs: list[Run], done: Mapping, stem: Path) -> list[Path]:
    """Performance profiles (rliable): per (env, noise), the fraction of runs whose AUC exceeds τ,
    one line per critic."""
    cells = sorted({(c.env, c.noise) for c in runs if c.key in done})
    fig = Figure(figsize=(3.6 * len(cells), 2.8))
    axes = fig.subplots(1, len(cells), squeeze=False)
    for ax, (env, noise) in zip(axes[0], cells):
        cell = [c for c in runs if (c.env, c.noise) == (env, noise) and c.key in done]
        allv = np.concatenate([np.asarray(done[c.key]["auc"], float) for c in cell])
        tau = np.linspace(np.nanmin(allv) - 1e-9, np.nanmax(allv), 200)
        for c in cell:
            ax.step(tau, performance_profile(np.asarray(done[c.key]["auc"], float), tau), where="post",
                    color=critic_color(c.critic), label=c.label)
        ax.set_title(f"{env}, noise {_noise(noise)}", fontsize=9)
        ax.set_xlabel("AUC threshold τ")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("fraction of runs with AUC > τ")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, stem)


def figure_accuracy(rows: Sequence[Mapping], stem: Path) -> list[Path]:
    """The critics' relative error against Monte-Carlo values against environment steps, one panel per
    (env, noise), mean ± std over seeds per run (``accuracy_curves.csv``); [] without rows."""
    if not rows:
        return []
    curves = _curves(rows)
    runs = list({run_of(r).key: run_of(r) for r in rows}.values())
    cells = sorted({(r.env, r.noise) for r in runs})
    fig = Figure(figsize=(3.6 * len(cells), 2.8))
    axes = fig.subplots(1, len(cells), squeeze=False)
    for ax, (env, noise) in zip(axes[0], cells):
        for run in (r for r in runs if (r.env, r.noise) == (env, noise)):
            x, m, s = curves[run.key]
            ax.plot(x, m, color=critic_color(run.critic), label=run.label, marker=".")
            ax.fill_between(x, m - s, m + s, color=critic_color(run.critic), alpha=0.2, linewidth=0)
        ax.set_title(f"{env}, noise {_noise(noise)}", fontsize=9)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("‖V − V_MC‖ / ‖V_MC‖")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, stem)


# ----------------------------------------------------------------------------- summary.md

ALPHA = 0.05
"""Family-wise level of each summary table's comparisons."""


def _verdict(iv, p_holm: float) -> str:
    if iv.n < 2:
        return "one seed: no interval"
    if not p_holm < ALPHA:
        return "no significant difference"
    return "better than TD" if iv.mean > 0 else "worse than TD"


def _family_rows(pairs: list[tuple[str, Mapping, Mapping]], verdict: bool) -> list[str]:
    """Table rows of paired differences a − b of final return and AUC, one per (prefix, a, b): seed k
    of a and of b share seed k's keys (the grid's runs all use the same ``--seed``). The family is the
    table's 2·len(pairs) comparisons: intervals at Bonferroni's 1 − α/m, p-values Holm-adjusted."""
    m = 2 * len(pairs)
    ivs = [[paired_difference_interval(a[q], b[q], 1 - ALPHA, family_size=m) for q in ("final_return", "auc")]
           for _, a, b in pairs]
    adjusted = holm([iv.p for pair in ivs for iv in pair]).reshape(len(pairs), 2) if pairs else []
    rows = []
    for (prefix, _, _), (dfin, dauc), (pfin, pauc) in zip(pairs, ivs, adjusted):
        row = f"{prefix} | {_paired_text(dfin, pfin)} | {_paired_text(dauc, pauc)} |"
        rows.append(row + f" {_verdict(dauc, pauc)} |" if verdict else row)
    return rows


def _paired_text(iv, p_holm: float) -> str:
    """``effect [low, high], p_Holm`` of a paired interval (``effect (n=1)`` for one seed)."""
    if iv.n < 2:
        return f"{format_value(iv.mean, 3)} (n={iv.n})"
    return (f"{format_value(iv.mean, 3)} [{format_value(iv.low, 3)}, {format_value(iv.high, 3)}], "
            f"p_Holm {format_value(p_holm, 2)}")


def _family_note(m: int) -> str:
    return (f"Paired differences over seeds (seed k of both runs shares seed k's keys); the family is this "
            f"table's {m} comparisons: intervals at the Bonferroni level 1 − 0.05/{m}, p-values Holm-adjusted, "
            "verdict at family-wise α = 0.05.")


def _runs_section(config, runs: list[Run], done: Mapping) -> list[str]:
    lines = [f"# Locomotion study: {len(runs)} runs, {config.seeds} seeds × {config.steps} environment steps", "",
             f"Preset: `{config.preset}`. Final return = mean return over the last "
             f"{format_value(round(100 * FINAL_FRACTION))}% of the steps; AUC = mean return over training (area "
             "under the curve / steps). Intervals: 95 % Student t over seeds; differences: paired over seeds, "
             "corrected over each table's family (Holm).",
             "", "![Figure 1](figure1.png)", "",
             "| env | noise | noise target | critic | dTD target | PPO settings | final return | AUC | steps/s (all seeds) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in runs:
        s = done[c.key]
        beta = c.critic != "td"
        sps = float(s.get("steps_per_second", math.nan))
        lines.append(f"| {c.env} | {_noise(c.noise)} | {c.noise_target} | {c.critic} | "
                     f"{c.dtd_target if beta else '—'} | {c.ppo_settings if beta else '—'} | "
                     f"{mean_text(s['final_return'])} | {mean_text(s['auc'])} | "
                     f"{format_value(round(sps)) if math.isfinite(sps) else 'nan'} |")
    diverged = [(c, done[c.key]["diverged"]) for c in runs if done[c.key].get("diverged")]
    if diverged:
        lines += ["", "**Diverged** (the run stopped there; its numbers are those of its last good chunk):", ""]
        lines += [f"- {c.key}: {why}" for c, why in diverged]
    pairs = []
    for c in runs:
        if c.critic == "td" or not paper_elsewhere(c, "noise_target"):
            continue
        td = Run(c.env, c.noise, "td", c.noise_target)
        if td.key in done:
            pairs.append((f"| {c.env} | {_noise(c.noise)} | {c.noise_target} | {c.critic}", done[c.key], done[td.key]))
    lines += ["", "## β critics − TD (each at its own Table-3 settings)", "", _family_note(2 * len(pairs)), "",
              "| env | noise | noise target | critic | Δ final return | Δ AUC | verdict (AUC) |",
              "|---|---|---|---|---|---|---|"]
    return lines + _family_rows(pairs, verdict=True)


def _ablation_section(runs: list[Run], done: Mapping, attr: str, text: str) -> list[str]:
    paper, other, _ = ABLATIONS[attr]
    pairs, alts = [], []
    for c in runs:
        if getattr(c, attr) != paper or not paper_elsewhere(c, attr) or (c.critic == "td" and attr != "noise_target"):
            continue
        alt = dataclasses.replace(c, **{attr: other})
        if alt.key in done:
            alts.append(alt)
            pairs.append((f"| {c.env} | {_noise(c.noise)} | {c.critic}", done[c.key], done[alt.key]))
    lines = ["", f"## Ablation: {text}", "", f"![ablation](ablation_{attr}.png)", "", _family_note(2 * len(pairs)), "",
             f"| env | noise | critic | Δ final return ({paper} − {other}) | Δ AUC |", "|---|---|---|---|---|"]
    lines += _family_rows(pairs, verdict=False)
    if attr == "ppo_settings":
        loss = []
        for alt in alts:
            td = Run(alt.env, alt.noise, "td", alt.noise_target)
            if td.key in done:
                loss.append((f"| {alt.env} | {_noise(alt.noise)} | {alt.critic}", done[alt.key], done[td.key]))
        lines += ["", "The loss alone, every critic at TD's PPO settings (β critic − TD). " + _family_note(2 * len(loss)),
                  "", "| env | noise | critic | Δ final return | Δ AUC | verdict (AUC) |", "|---|---|---|---|---|---|"]
        lines += _family_rows(loss, verdict=True)
    return lines


def summary_markdown(config, runs: list[Run], done: Mapping, ablations) -> str:
    """The runs, β critics − TD and ablation sections; ``done``: {run key: {"final_return", "auc" (per
    seed), "steps_per_second"}} (:func:`per_run`), ``ablations``: (axis, description) pairs."""
    lines = _runs_section(config, runs, done)
    for attr, text in ablations:
        lines += _ablation_section(runs, done, attr, text)
    return "\n".join(lines) + "\n"


def _bootstrap(r: Mapping, k: str) -> str:
    return f"{format_value(r[k], 3)} [{format_value(r[k + '_low'], 3)}, {format_value(r[k + '_high'], 3)}]"


def _power_lines(power: Sequence[Mapping], paired: Sequence[Mapping] = ()) -> list[str]:
    lines = ["", "### Power: seeds per critic to detect a difference in AUC", "",
             "From the measured seed spread (AUC standard deviation pooled over the cell's critics), the seeds "
             "per critic that a two-sided two-sample t-test at α = 0.05 needs to detect an AUC difference of "
             "the given fraction of TD's mean AUC with 80 % power: what a design with independent seeds "
             "needs (this grid's seeds are paired: the table after this one).", "",
             "| env | noise | TD mean AUC | pooled sd | "
             + " | ".join(f"seeds for {format_value(round(100 * e))}%" for e in POWER_EFFECTS) + " |",
             "|---|---|---|---|" + "---|" * len(POWER_EFFECTS)]
    for env, noise in sorted({(r["env"], float(r["noise"])) for r in power}):
        cell = {float(r["effect"]): r for r in power if (r["env"], float(r["noise"])) == (env, noise)}
        first = next(iter(cell.values()))
        lines.append(f"| {env} | {_noise(noise)} | {format_value(float(first['td_mean_auc']), 4)} | "
                     f"{format_value(float(first['pooled_sd_auc']), 3)} | "
                     + " | ".join(str(cell[e]["seeds_needed"]) if e in cell else "—" for e in POWER_EFFECTS) + " |")
    return lines + _paired_power_lines(paired)


def _paired_power_lines(paired: Sequence[Mapping]) -> list[str]:
    """The paired design's power table (:func:`studies.locomotion.tables.paired_power_rows`)."""
    if not paired:
        return []
    lines = ["", "Paired, as this grid runs them: seed k of every critic shares seed k's keys with TD's seed k, so a "
             "critic is compared with TD seed by seed. From the spread of the paired log-ratios "
             "log(AUC_critic,k / AUC_TD,k), pooled over the cell's critics, the seeds (pairs) that a two-sided "
             "paired t-test at α = 0.05 needs to detect an AUC ratio of 1 + the given fraction with 80 % power "
             "(scale 'difference': an AUC ≤ 0 in the cell, so paired differences against the fraction of TD's "
             "mean AUC). The sd comes from few pairs per critic and is itself uncertain.", "",
             "| env | noise | scale | paired sd | critics × pairs | "
             + " | ".join(f"pairs for {format_value(round(100 * e))}%" for e in POWER_EFFECTS) + " |",
             "|---|---|---|---|---|" + "---|" * len(POWER_EFFECTS)]
    for env, noise in sorted({(r["env"], float(r["noise"])) for r in paired}):
        cell = {float(r["effect"]): r for r in paired if (r["env"], float(r["noise"])) == (env, noise)}
        first = next(iter(cell.values()))
        lines.append(f"| {env} | {_noise(noise)} | {first['scale']} | {format_value(float(first['paired_sd']), 3)} | "
                     f"{first['critics_paired']} × {first['pairs_per_critic']} | "
                     + " | ".join(str(cell[e]["pairs_needed"]) if e in cell else "—" for e in POWER_EFFECTS) + " |")
    return lines


def aggregates_markdown(rows: Sequence[Mapping], power: Sequence[Mapping], paired: Sequence[Mapping] = ()) -> str:
    """The aggregates section of summary.md, from ``aggregates.csv`` and ``power.csv`` (and the paired power rows,
    :func:`studies.locomotion.tables.paired_power_rows` of ``runs.csv``)."""
    if not rows:
        return ""
    lines = ["", "## Aggregates over seeds (rliable estimators)", "",
             "IQM = interquartile mean (with fewer than 4 seeds nothing is trimmed: it equals the mean); intervals "
             "are nominal-95 % percentile stratified-bootstrap intervals over seeds. With 3 seeds they cover about "
             "75 % (measured by simulation, tests/studies/test_stats.py), so read them as rough ranges, not as "
             "tests; no family correction is applied to them. P(β > TD) = probability that a run of the β critic "
             "beats a run of TD (Mann–Whitney U/(n·m), unpaired as in rliable).", "",
             "![performance profiles](performance_profiles.png)", "",
             "| env | noise | critic | quantity | IQM | mean | P(β > TD) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        p = "—" if r["critic"] == "td" else _bootstrap(r, "p_improvement")
        lines.append(f"| {r['env']} | {_noise(r['noise'])} | {r['critic']} | {r['quantity']} | {_bootstrap(r, 'iqm')} | "
                     f"{_bootstrap(r, 'mean')} | {p} |")
    return "\n".join(lines + (_power_lines(power, paired) if power else [])) + "\n"


def accuracy_markdown(rows: Sequence[Mapping]) -> str:
    """The critic-accuracy section of summary.md, from ``critic_accuracy.csv`` alone."""
    if not rows:
        return ""
    iv = lambda r, k: (f"{format_value(r[k], 3)} [{format_value(r[k + '_low'], 3)}, "  # noqa: E731
                       f"{format_value(r[k + '_high'], 3)}]" if math.isfinite(float(r.get(k, math.nan))) else "—")

    def ratio(r, k):
        if not math.isfinite(float(r[k])):
            return "—"
        if int(r[k + "_n"]) < 2:
            return f"{format_value(r[k], 3)} (n={int(r[k + '_n'])})"
        return f"{iv(r, k)}, p_Holm {format_value(r[k + '_p_holm'], 2)} (n={int(r[k + '_n'])})"

    def floor(r):
        inside = int(r.get("inside_floor", 0))
        return f"{iv(r, 'mc_beyond_noise_final')}" + (f" ({inside} of {int(r['seeds'])} inside floor)" if inside else "")

    family = int(rows[0].get("family", 0))
    lines = ["", "## Critic accuracy against Monte-Carlo values of the policy", "",
             "Relative error ‖V − V_MC‖/‖V_MC‖ of each critic at the snapshot states (rl.critic_accuracy) at the last "
             "check and averaged over all checks, and the error beyond the Monte-Carlo noise, "
             "sqrt((rel² − floor²)/(1 − floor²)), an estimate of ‖V − V^π‖/‖V^π‖ (E‖V − V_MC‖² = ‖V − V^π‖² + "
             "‖s.e.‖² and E‖V_MC‖² = ‖V^π‖² + ‖s.e.‖²; a seed whose error is inside its floor has no estimate and "
             "is left out of that column and, pairwise, of its ratio). Errors, RMSE and noise floor: geometric means "
             "with 95 % log-scale t intervals over seeds; Spearman: Fisher z; bias and return: 95 % t intervals. "
             "RMSE = ‖V − V_MC‖/√M in reward units (— where the runs did not record it). β/TD: the ratio of "
             "geometric means from paired log-ratios (seed k of every critic shares seed k's keys); < 1: the β "
             f"critic is closer to V^π. Family: the table's {family} β/TD ratios (last-check error and error beyond "
             f"noise), intervals at the Bonferroni level 1 − 0.05/{family}, p-values Holm-adjusted. The noise floor "
             "is the Monte-Carlo standard error relative to ‖V_MC‖.", "", "![critic accuracy](critic_accuracy.png)", "",
             "| env | noise | critic | rel. error (last) | rel. error (mean) | beyond noise (last) | β/TD error | "
             "β/TD beyond noise | RMSE (last) | bias (last) | Spearman (last) | noise floor | eval return (last) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['env']} | {_noise(r['noise'])} | {r['critic']} | {iv(r, 'mc_relative_final')} | "
                     f"{iv(r, 'mc_relative_mean')} | {floor(r)} | {ratio(r, 'ratio_td')} | {ratio(r, 'ratio_td_bn')} | "
                     f"{iv(r, 'mc_rmse_final')} | {iv(r, 'mc_bias_final')} | "
                     f"{iv(r, 'mc_spearman_final')} | {format_value(r['mc_relative_se_final'], 2)} | "
                     f"{iv(r, 'eval_return_final')} |")
    return "\n".join(lines) + "\n"


def ablation_axes(config) -> list[tuple[str, str]]:
    """(axis, description) of the config's ablation axes with two values."""
    grid_axes = {"noise_target": config.noise_targets, "dtd_target": config.dtd_targets,
                 "ppo_settings": config.ppo_settings}
    return [(attr, ABLATIONS[attr][2]) for attr, values in grid_axes.items() if len(values) > 1]


def render(tables: Mapping[str, Sequence[Mapping]], out: str | Path, config, *, seconds: float | None = None,
           computed: int | None = None, skipped: int | None = None) -> list[Path]:
    """Write the figures and ``summary.md`` into ``out``; returns the figure paths. The contract's
    render signature (`studies.runtime.contract.Render`); the run's wall time and counts are not
    shown here (``run_info.csv`` has each run's)."""
    out = Path(out)
    runs, done, curves = config.runs(), per_run(tables), _curves(tables["curves"])
    main = [c for c in runs if c.is_paper] or runs
    figures: list[Path] = []
    if tables.get("aggregates"):
        figures += figure_profiles(main, done, out / "performance_profiles")
    figures += figure_grid(curves, main, config, out / "figure1",
                           title="PPO critics under process noise (cf. paper Figure 1)")
    ablations = ablation_axes(config)
    for attr, _ in ablations:
        figures += figure_ablation(curves, runs, attr, out / f"ablation_{attr}")
    if tables.get("critic_accuracy"):
        figures += figure_accuracy(tables.get("accuracy_curves", ()), out / "critic_accuracy")
    text = (summary_markdown(config, runs, done, ablations)
            + aggregates_markdown(tables.get("aggregates", ()), tables.get("power", ()), paired_power_rows(runs, done))
            + accuracy_markdown(tables.get("critic_accuracy", ())))
    write_text(out / "summary.md", text)
    return figures


__all__ = ["TABLES", "ablation_axes", "accuracy_markdown", "aggregates_markdown", "figure_ablation",
           "figure_accuracy", "figure_grid", "figure_profiles", "per_run", "read_tables", "render", "run_of",
           "summary_markdown"]


CRITIC_COLORS = {"td": "tab:blue", "beta-naive-dtd": "tab:orange", "beta-dtd": "tab:green"}


def critic_color(critic: str) -> str:
    """The critic's colour in every figure: the paper's three fixed, the others from tab10."""
    if critic in CRITIC_COLORS:
        return CRITIC_COLORS[critic]
    return f"C{3 + rl_losses.critic_names().index(critic) % 7}"
